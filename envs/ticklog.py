"""Every control tick on record: a run log in MCAP with ROS 2 message types.

    log = envs.log_ticks(env, "runs/<run>")     # runs/<run>/ticks-000.mcap (next free number)
    ...                                         # env.step / env.reset record every tick
    env.close()                                 # stops the car, then finishes the log
    run = envs.ticklog.read_log("runs/<run>/ticks-000.mcap")   # numpy arrays, one row a tick

The MDP (envs/mdp.py) calls ``TickLog.record`` once per reading: the seeded start, the fresh
reading after each pause, every learner step and every tick the base policy drives in the
reset-free reset. One tick is written as (all with the same MCAP sequence number, the tick):

    /drive           ackermann_msgs/msg/AckermannDriveStamped  the command applied (Eq. 3)
    /drive/base      ackermann_msgs/msg/AckermannDriveStamped  the base policy's action
    /drive/learner   ackermann_msgs/msg/AckermannDriveStamped  the learner's action, as it gave
                     it (a correction in residual mode; absent in the reset phase)
    /scan            sensor_msgs/msg/LaserScan   the full 1081-beam UST-20LX scan of the reading
    /imu             sensor_msgs/msg/Imu         yaw rate and the two accelerations of the reading
    /tick            rfr_msgs/msg/Tick           the rest (speed, steering, I(d), override, reward,
                     loop timing, episode counters, deadman / takeover)
    /events          rfr_msgs/msg/Event          log start, episode starts and ends, close

(no command topics on a start or resume reading: nothing was sent). The message definitions are
written below as ros2msg text, so no ROS installation is needed to write or read the file; ROS 2
(``ros2 bag play``) and Foxglove open it. ``rfr_msgs`` is this project's own package: Foxglove
decodes it from the schema in the file; ``ros2 bag play`` skips its two topics with a warning.

Crash safety: the file is chunked (about one second of driving a chunk, and a chunk closes at
every episode end) and each chunk reaches the disk (fsync) when it is written, so a run killed at
any point leaves a file that reads up to its last chunk (``python -m envs.ticklog recover LOG``
rewrites it as a complete file, index and footer, for tools that need them).

Cost: the control thread only copies the tick's values onto a queue; a writer thread encodes,
compresses and writes (benchmarks/bench_ticklog.py measures both). A writer that fails (a full
disk) stops logging with one warning; it never stops the car.
"""
from __future__ import annotations

import atexit
import datetime
import json
import math
import os
import queue
import struct
import sys
import threading
import time
from dataclasses import asdict, dataclass, field, is_dataclass

import numpy as np

from mppi import SCAN_ANGLES, SCAN_BEAMS

PERIOD = 0.02                # s, the control period
CHUNK_BYTES = 256 * 1024     # about 1 s of ticks (a scan is 4.3 kB): what a kill can lose
QUEUE_TICKS = 3000           # 60 s of ticks waiting for the writer before ticks are dropped
PHASES = ("start", "resume", "learner", "reset")

# --- the message definitions (ros2msg text: the main type, then each dependency) -------------
_SEP = "=" * 80 + "\n"
_TIME = "int32 sec\nuint32 nanosec\n"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"


def _msgdef(main: str, *deps: tuple[str, str]) -> str:
    return main + "".join(f"{_SEP}MSG: {name}\n{text}" for name, text in deps)


_HDR_DEPS = (("std_msgs/Header", _HEADER), ("builtin_interfaces/Time", _TIME))
LASER_SCAN = ("sensor_msgs/msg/LaserScan", _msgdef(
    "std_msgs/Header header\n"
    "float32 angle_min\nfloat32 angle_max\nfloat32 angle_increment\n"
    "float32 time_increment\nfloat32 scan_time\nfloat32 range_min\nfloat32 range_max\n"
    "float32[] ranges\nfloat32[] intensities\n", *_HDR_DEPS))
IMU = ("sensor_msgs/msg/Imu", _msgdef(
    "std_msgs/Header header\n"
    "geometry_msgs/Quaternion orientation\nfloat64[9] orientation_covariance\n"
    "geometry_msgs/Vector3 angular_velocity\nfloat64[9] angular_velocity_covariance\n"
    "geometry_msgs/Vector3 linear_acceleration\nfloat64[9] linear_acceleration_covariance\n",
    *_HDR_DEPS,
    ("geometry_msgs/Quaternion", "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"),
    ("geometry_msgs/Vector3", "float64 x\nfloat64 y\nfloat64 z\n")))
ACKERMANN = ("ackermann_msgs/msg/AckermannDriveStamped", _msgdef(
    "std_msgs/Header header\nAckermannDrive drive\n", *_HDR_DEPS,
    ("ackermann_msgs/AckermannDrive", "float32 steering_angle\nfloat32 steering_angle_velocity\n"
     "float32 speed\nfloat32 acceleration\nfloat32 jerk\n")))
TICK = ("rfr_msgs/msg/Tick", _msgdef(
    "# One control tick of the reset-free racing MDP (envs/mdp.py): the reading it reached.\n"
    "std_msgs/Header header   # when the reading arrived (the car's clock, anchored to UTC)\n"
    "uint64 tick              # ticks since this log file began (0 = its first reading)\n"
    "uint32 episode           # resets of the env since this log file began\n"
    "uint32 episode_step      # learner steps in this episode (0 in the reset phase)\n"
    "uint8 PHASE_START=0      # the seeded start: no command was sent\n"
    "uint8 PHASE_RESUME=1     # the fresh reading after the pause between episodes\n"
    "uint8 PHASE_LEARNER=2    # a learner step (env.step)\n"
    "uint8 PHASE_RESET=3      # the base policy drives back to a restartable state (env.reset)\n"
    "uint8 phase\n"
    "float64 car_stamp        # the reading's time on the car's own clock, s\n"
    "float64 speed            # wheel speed, m/s\n"
    "float64 steering         # steering angle, rad (left positive)\n"
    "bool collision           # the collision indicator I(d) of this reading\n"
    "bool override            # the command was the base action because I(d) was set (Eq. 3)\n"
    "bool nonfinite_action    # the learner's action was NaN/inf (the base action was sent)\n"
    "float64 reward           # Eq. (2) on this reading; NaN where no learner step led here\n"
    "bool terminated\n"
    "bool truncated\n"
    "float64 compute_time     # s from the previous reading's arrival to this command's send\n"
    "float64 step_time        # s from the command's send to this reading's arrival\n"
    "bool overrun             # missed its period (the real car's count; sim: compute > 20 ms)\n"
    "int8 deadman             # -1 the car reports no deadman, 0 released, 1 held\n"
    "bool takeover            # a human drives (false where the car reports none)\n", *_HDR_DEPS))
EVENT = ("rfr_msgs/msg/Event", _msgdef(
    "# A marker of the run: log_start, restored (a resumed run's env, as it was saved),\n"
    "# episode_start, episode_end, close.\n"
    "std_msgs/Header header\n"
    "uint64 tick     # the tick it belongs to\n"
    "uint32 episode\n"
    "string kind\n"
    "string detail   # JSON\n", *_HDR_DEPS))

# UST-20LX geometry: 1081 beams of 0.25 deg over 270 deg, 40 Hz (25 ms a turn of 1440 steps),
# 0.06 m to 20 m (datasheet)
SCAN_GEOMETRY = dict(angle_min=float(SCAN_ANGLES[0]), angle_max=float(SCAN_ANGLES[-1]),
                     angle_increment=float(SCAN_ANGLES[1] - SCAN_ANGLES[0]),
                     time_increment=0.025 / 1440, scan_time=0.025, range_min=0.06,
                     range_max=20.0)


class LogError(Exception):
    """A run log that cannot be read (the message is one line, naming the file)."""


# --- writing -----------------------------------------------------------------------------------
def _stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


# CDR (little endian) with fixed layouts: each topic's frame_id is fixed, so every field sits at
# a fixed offset and one struct.Struct packs a whole message in a few microseconds. The generic
# encoder of mcap-ros2-support takes 30 us to 1 ms a message in pure Python, and the writer
# thread's Python time is time the control thread may wait for the GIL; tests check that these
# bytes are the library's own.
_ENCAPSULATION = b"\x00\x01\x00\x00"  # CDR, little endian


def _cdr_struct(frame_id: str, codes: str) -> struct.Struct:
    """The layout: header (stamp, frame_id), then the fields' struct codes (space separated,
    each aligned to its element size, offsets counted after the encapsulation header)."""
    fmt, off = f"<4siII{len(frame_id) + 1}s", 12 + len(frame_id) + 1
    for code in codes.split():
        align = struct.calcsize("<" + code[-1])
        pad = -off % align
        fmt += "x" * pad + code
        off += pad + struct.calcsize("<" + code)
    return struct.Struct(fmt)


_TICK_LAYOUT = ("tick Q", "episode I", "episode_step I", "phase B", "car_stamp d", "speed d",
                "steering d", "collision ?", "override ?", "nonfinite_action ?", "reward d",
                "terminated ?", "truncated ?", "compute_time d", "step_time d", "overrun ?",
                "deadman b", "takeover ?")
_TICK_NAMES = tuple(f.split()[0] for f in _TICK_LAYOUT)
_FRAMES = {"scan": "laser", "imu": "imu", "drive": "base_link", "tick": "base_link"}
_STRUCTS = {
    "drive": _cdr_struct(_FRAMES["drive"], "f f f f f"),
    "imu": _cdr_struct(_FRAMES["imu"], "4d 9d 3d 9d 3d 9d"),
    "tick": _cdr_struct(_FRAMES["tick"], " ".join(f.split()[1] for f in _TICK_LAYOUT)),
    "scan_head": _cdr_struct(_FRAMES["scan"], "f f f f f f f I"),
}
_NO_ORIENTATION = (0.0, 0.0, 0.0, 1.0, -1.0) + (0.0,) * 8  # REP 145: no orientation estimate


def _head(kind: str, ns: int) -> tuple:
    frame = _FRAMES[kind].encode() + b"\x00"
    return _ENCAPSULATION, ns // 1_000_000_000, ns % 1_000_000_000, len(frame), frame


def encode_drive(ns: int, command) -> bytes:
    """ackermann_msgs/msg/AckermannDriveStamped: speed and steering angle (the rest 0)."""
    return _STRUCTS["drive"].pack(*_head("drive", ns), float(command[1]), 0.0,
                                  float(command[0]), 0.0, 0.0)


def encode_imu(ns: int, yaw_rate: float, accel_x: float, accel_y: float) -> bytes:
    """sensor_msgs/msg/Imu: only the yaw rate and the planar accelerations are measured, the
    other axes are NaN; covariances 0 (unknown)."""
    nan, zeros = math.nan, (0.0,) * 9
    return _STRUCTS["imu"].pack(*_head("imu", ns), *_NO_ORIENTATION, nan, nan, yaw_rate, *zeros,
                                accel_x, accel_y, nan, *zeros)


def encode_tick(ns: int, tick: dict) -> bytes:
    """rfr_msgs/msg/Tick from a dict of its fields."""
    return _STRUCTS["tick"].pack(*_head("tick", ns), *(tick[k] for k in _TICK_NAMES))


def encode_scan(ns: int, ranges: np.ndarray) -> bytes:
    """sensor_msgs/msg/LaserScan of the full scan; no return (NaN) is +inf, as REP 117 has it."""
    r = np.asarray(ranges, dtype="<f4")
    r = np.where(np.isnan(r), np.float32(np.inf), r)
    g = SCAN_GEOMETRY
    head = _STRUCTS["scan_head"].pack(*_head("scan", ns), g["angle_min"], g["angle_max"],
                                      g["angle_increment"], g["time_increment"], g["scan_time"],
                                      g["range_min"], g["range_max"], r.size)
    return head + r.tobytes() + struct.pack("<I", 0)  # no intensities


def next_log_path(folder: str, name: str = "ticks") -> str:
    """folder/name-NNN.mcap with the first free NNN: a resumed run never rewrites a log."""
    n = 0
    while os.path.exists(os.path.join(folder, f"{name}-{n:03d}.mcap")):
        n += 1
    return os.path.join(folder, f"{name}-{n:03d}.mcap")


class TickLog:
    """The writer. ``record`` runs on the control thread and only queues the tick's values."""

    def __init__(self, path: str, metadata: dict | None = None, queue_ticks: int = QUEUE_TICKS):
        from mcap_ros2.writer import Writer  # imported here: only a logging run needs it
        self.path = path
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        self._file = open(path, "xb")  # exclusive: never overwrite a log
        self._writer = Writer(self._file, chunk_size=CHUNK_BYTES)  # ros2 profile, zstd chunks
        self._mcap = self._writer._writer  # the mcap Writer under it: raw CDR and flush
        self._channels: dict[str, int] = {}
        self._schemas = {name: self._writer.register_msgdef(name, text)
                         for name, text in (LASER_SCAN, IMU, ACKERMANN, TICK, EVENT)}
        self._writer.add_metadata("run", {k: str(v) for k, v in (metadata or {}).items()})
        self._queue: queue.Queue = queue.Queue(maxsize=queue_ticks)
        self.ticks = self.dropped = self.episode = 0
        self.error: str | None = None
        self._closed = False
        self._anchor = time.time_ns()  # the car's clock 0 is this UTC time
        self._offset = 0               # added when the car's clock restarts (a new seeded start)
        self._last_ns = self._anchor
        self._last_arrived: float | None = None
        self._overruns = None
        self._thread = threading.Thread(target=self._write_loop, name="ticklog", daemon=True)
        self._thread.start()
        atexit.register(self.close)
        self.event("log_start", {"file": os.path.basename(path), **(metadata or {})})

    # --- the control thread ---
    def record(self, phase: str, reading, collision: bool, sent: float, arrived: float,
               applied=None, base=None, learner=None, override: bool = False,
               nonfinite: bool = False, reward: float = math.nan, terminated: bool = False,
               truncated: bool = False, episode_step: int = 0, car=None,
               info: dict | None = None) -> None:
        """One reading and the command that led to it (none for 'start' and 'resume').
        ``sent`` / ``arrived`` are time.monotonic() of the command's send and the reading's
        arrival."""
        if self._closed:
            return
        if phase == "start" or phase == "resume":
            if phase == "resume" or self.ticks > 0:
                self.episode += 1
        ns = self._anchor + self._offset + round(reading.stamp * 1e9)
        if ns < self._last_ns:  # the car's clock restarted (the sim's seeded start)
            self._offset += self._last_ns - ns + round(PERIOD * 1e9)
            ns = self._last_ns + round(PERIOD * 1e9)
        compute = math.nan if applied is None or self._last_arrived is None else \
            sent - self._last_arrived
        overruns = getattr(car, "overruns", None)  # the real car counts its missed ticks
        if overruns is not None and self._overruns is not None and applied is not None:
            overrun = overruns > self._overruns
        else:
            overrun = bool(compute > PERIOD)
        self._overruns = overruns
        cmd_ns = self._last_ns + (0 if math.isnan(compute)
                                  else min(round(compute * 1e9), round(PERIOD * 1e9) - 1))
        info = info or {}
        deadman = info.get("deadman")
        tick = {
            "phase": PHASES.index(phase), "car_stamp": float(reading.stamp),
            "speed": float(reading.speed), "steering": float(reading.steering),
            "collision": bool(collision), "override": bool(override),
            "nonfinite_action": bool(nonfinite), "reward": float(reward),
            "terminated": bool(terminated), "truncated": bool(truncated),
            "compute_time": float(compute),
            "step_time": math.nan if applied is None else float(arrived - sent),
            "overrun": bool(overrun), "deadman": -1 if deadman is None else int(bool(deadman)),
            "takeover": bool(info.get("takeover", False)),
            "tick": self.ticks, "episode": self.episode, "episode_step": int(episode_step)}
        item = ("tick", self.ticks, ns, cmd_ns, tick, np.array(reading.scan, dtype=np.float32),
                (float(reading.yaw_rate), float(reading.accel_x), float(reading.accel_y)),
                None if applied is None else tuple(map(float, applied)),
                None if base is None else tuple(map(float, base)),
                None if learner is None else tuple(map(float, learner)))
        self._last_ns, self._last_arrived = ns, arrived
        self.ticks += 1
        self._put(item)
        if terminated or truncated:  # the learner updates now: put the episode on the disk
            self.event("episode_end", {"terminated": bool(terminated), "steps": episode_step})

    def event(self, kind: str, detail: dict | None = None) -> None:
        if not self._closed:
            self._put(("event", self.ticks, self._last_ns, kind, self.episode,
                       json.dumps(detail or {}, default=_jsonable)))

    def close(self) -> None:
        """Finish the file (summary and footer); idempotent, and at interpreter exit."""
        if self._closed:
            return
        self.event("close", {"ticks": self.ticks, "dropped_ticks": self.dropped})
        self._closed = True
        self._queue.put(("close",))
        self._thread.join(timeout=60.0)  # the car has stopped already: the disk may take long
        atexit.unregister(self.close)
        if self._thread.is_alive():
            print(f"warning: the tick log {self.path} did not finish writing within 60 s",
                  file=sys.stderr)
        if self.dropped:
            print(f"warning: the tick log {self.path} dropped {self.dropped} ticks (the disk "
                  f"was too slow)", file=sys.stderr)

    def _put(self, item) -> None:
        if self.error is not None:
            return
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    # --- the writer thread ---
    def _write_loop(self) -> None:
        try:
            while True:
                item = self._queue.get()
                if item[0] == "close":
                    break
                before = self._file.tell()
                if item[0] == "tick":
                    self._write_tick(*item[1:])
                else:
                    self._write_event(*item[1:])
                    if item[3] in ("episode_end", "log_start"):
                        self._mcap.flush()  # close the chunk now
                if self._file.tell() != before:  # a chunk was written: make it durable
                    self._sync()
            self._writer.finish()
            self._sync()
        except Exception as e:  # noqa: BLE001 - logging must never stop the car
            self.error = f"{type(e).__name__}: {e}"
            print(f"warning: the tick log {self.path} stopped ({self.error}); the run goes on",
                  file=sys.stderr)
        finally:
            try:
                self._file.close()
            except OSError:
                pass

    def _sync(self) -> None:
        self._file.flush()
        os.fsync(self._file.fileno())

    def _message(self, topic, schema, ns, seq, data: bytes) -> None:
        """An encoded message; each topic's channel is registered on first use."""
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._channels[topic] = self._mcap.register_channel(
                topic=topic, message_encoding="cdr", schema_id=self._schemas[schema].id)
        self._mcap.add_message(channel_id=channel, log_time=ns, publish_time=ns, sequence=seq,
                               data=data)

    def _write_tick(self, seq, ns, cmd_ns, tick, scan, imu, applied, base, learner) -> None:
        seq32 = seq % 2**32
        for topic, cmd in (("/drive", applied), ("/drive/base", base),
                           ("/drive/learner", learner)):
            if cmd is not None:
                self._message(topic, ACKERMANN[0], cmd_ns, seq32, encode_drive(cmd_ns, cmd))
        self._message("/scan", LASER_SCAN[0], ns, seq32, encode_scan(ns, scan))
        self._message("/imu", IMU[0], ns, seq32, encode_imu(ns, *imu))
        # last: a tick whose /tick was read has all its messages in the file
        self._message("/tick", TICK[0], ns, seq32, encode_tick(ns, tick))

    def _write_event(self, seq, ns, kind, episode, detail) -> None:
        self._writer.write_message("/events", self._schemas[EVENT[0]], {
            "header": {"stamp": _stamp(ns), "frame_id": ""}, "tick": seq, "episode": episode,
            "kind": kind, "detail": detail}, log_time=ns, publish_time=ns, sequence=seq % 2**32)


def _jsonable(obj):
    if is_dataclass(obj):
        return asdict(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return str(obj)


def attach(env, folder: str, name: str = "ticks", **metadata) -> TickLog:
    """Record every tick of ``env`` (any wrapper of a ResetFreeEnv) to the next free
    folder/name-NNN.mcap; the env's close finishes it. ``metadata`` goes into the file."""
    base = env.unwrapped
    cfg = base.cfg
    meta = {"started_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(),
            "car": type(base.car).__name__, "residual": base.residual,
            "env_config": json.dumps(asdict(cfg)), **metadata}
    base.tick_log = TickLog(next_log_path(folder, name), meta)
    return base.tick_log


# --- reading -----------------------------------------------------------------------------------
@dataclass
class RunLog:
    """A run log as arrays, one row per tick (in tick order). Commands are NaN where none was
    sent (start / resume rows; the learner's in the reset phase)."""
    path: str
    tick: np.ndarray
    phase: np.ndarray          # index into PHASES
    episode: np.ndarray
    episode_step: np.ndarray
    car_stamp: np.ndarray
    speed: np.ndarray
    steering: np.ndarray
    yaw_rate: np.ndarray
    accel_x: np.ndarray
    accel_y: np.ndarray
    applied: np.ndarray        # (n, 2) [speed, steering]
    base: np.ndarray
    learner: np.ndarray
    collision: np.ndarray
    override: np.ndarray
    nonfinite_action: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    compute_time: np.ndarray
    step_time: np.ndarray
    overrun: np.ndarray
    deadman: np.ndarray
    takeover: np.ndarray
    log_time: np.ndarray       # ns, UTC
    scan: np.ndarray | None    # (n, 1081) float32, NaN = no return; None unless asked for
    events: list = field(default_factory=list)    # (tick, episode, kind, detail dict)
    metadata: dict = field(default_factory=dict)
    complete: bool = True      # False: no footer (a killed run), read up to the last chunk
    problem: str | None = None  # one line on where and why reading stopped early

    def __len__(self) -> int:
        return len(self.tick)


_TICK_FIELDS = ("phase", "episode", "episode_step", "car_stamp", "speed", "steering",
                "collision", "override", "nonfinite_action", "reward", "terminated",
                "truncated", "compute_time", "step_time", "overrun", "deadman", "takeover")


def read_log(path: str, scans: bool = False) -> RunLog:
    """Read a run log written by TickLog. A file that ends early (a killed run) or is damaged
    part way is read up to its last whole chunk, with ``problem`` saying where it stopped;
    LogError (one line) for a file that cannot be read at all."""
    from mcap.exceptions import EndOfFile, InvalidMagic
    from mcap.records import Channel, Footer, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap_ros2.decoder import DecoderFactory

    if not os.path.isfile(path):
        raise LogError(f"{path}: no such file")
    schemas, channels, decoders = {}, {}, {}
    rows: dict[int, dict] = {}
    events, metadata = [], {}
    complete, problem, factory = False, None, DecoderFactory()
    wanted = {"/tick", "/imu", "/drive", "/drive/base", "/drive/learner", "/events"}
    if scans:
        wanted.add("/scan")
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, validate_crcs=True, record_size_limit=1 << 28).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Metadata) and rec.name == "run":
                    metadata = dict(rec.metadata)
                elif isinstance(rec, Footer):
                    complete = True
                elif isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is None or ch.topic not in wanted:
                        continue
                    dec = decoders.get(ch.id)
                    if dec is None:
                        dec = decoders[ch.id] = factory.decoder_for(ch.message_encoding,
                                                                    schemas.get(ch.schema_id))
                    msg = dec(rec.data)
                    if ch.topic == "/events":
                        events.append((int(msg.tick), int(msg.episode), msg.kind,
                                       json.loads(msg.detail or "{}")))
                    else:
                        rows.setdefault(rec.sequence, {})[ch.topic] = (msg, rec.log_time)
        except Exception as e:  # noqa: BLE001 - any damage: keep what was read, say where
            why = "it ends mid-record (the run was killed?)" if isinstance(e, EndOfFile) else \
                f"{type(e).__name__}: {(str(e).splitlines() or [''])[0]}"
            if not (schemas or rows or events):
                raise LogError(f"{path}: " + ("not an MCAP file" if isinstance(e, InvalidMagic)
                                              else f"cannot be read, {why}")) from None
            problem = f"{path} stops at byte {f.tell()}: {why}"
    if not complete and problem is None:
        problem = f"{path} has no footer (the run was killed?)"
    whole = sorted(s for s, r in rows.items() if "/tick" in r)
    if not whole:
        raise LogError(f"{path}: holds no whole tick" + (f" ({problem})" if problem else ""))
    n = len(whole)
    out = {k: [] for k in _TICK_FIELDS}
    cmds = {t: np.full((n, 2), np.nan) for t in ("/drive", "/drive/base", "/drive/learner")}
    imu = np.full((n, 3), np.nan)
    log_time, ticks = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
    scan = np.full((n, SCAN_BEAMS), np.nan, dtype=np.float32) if scans else None
    for i, s in enumerate(whole):
        r = rows[s]
        t, log_time[i] = r["/tick"]
        ticks[i] = t.tick
        for k in _TICK_FIELDS:
            out[k].append(getattr(t, k))
        for topic, arr in cmds.items():
            if topic in r:
                d = r[topic][0].drive
                arr[i] = (d.speed, d.steering_angle)
        if "/imu" in r:
            m = r["/imu"][0]
            imu[i] = (m.angular_velocity.z, m.linear_acceleration.x, m.linear_acceleration.y)
        if scans and "/scan" in r:
            ranges = np.asarray(r["/scan"][0].ranges, dtype=np.float32)
            scan[i] = np.where(np.isposinf(ranges), np.nan, ranges)
    a = {k: np.asarray(v) for k, v in out.items()}
    return RunLog(path=path, tick=ticks, yaw_rate=imu[:, 0], accel_x=imu[:, 1],
                  accel_y=imu[:, 2], applied=cmds["/drive"], base=cmds["/drive/base"],
                  learner=cmds["/drive/learner"], log_time=log_time, scan=scan, events=events,
                  metadata=metadata, complete=complete, problem=problem, **a)


def recover(src: str, dst: str) -> tuple[int, str | None]:
    """Rewrite what is readable of ``src`` (a killed run's log: no summary, no footer) as a
    complete file ``dst``, so that tools that need the index (``ros2 bag play``) open it.
    Returns (messages copied, the problem that ended the reading or None)."""
    from mcap.exceptions import EndOfFile
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import Writer

    if os.path.abspath(src) == os.path.abspath(dst):
        raise LogError(f"{dst}: recover writes a new file, not over {src}")
    schemas, channels, copied, problem = {}, {}, 0, None
    with open(src, "rb") as f, open(dst, "xb") as out:
        w = Writer(out, chunk_size=CHUNK_BYTES)
        w.start(profile="ros2", library="rfr ticklog recover")
        try:
            for rec in StreamReader(f, validate_crcs=True, record_size_limit=1 << 28).records:
                if isinstance(rec, Schema) and rec.id not in schemas:
                    schemas[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel) and rec.id not in channels:
                    channels[rec.id] = w.register_channel(rec.topic, rec.message_encoding,
                                                          schemas.get(rec.schema_id, 0),
                                                          rec.metadata)
                elif isinstance(rec, Metadata):
                    w.add_metadata(rec.name, rec.metadata)
                elif isinstance(rec, Message) and rec.channel_id in channels:
                    w.add_message(channels[rec.channel_id], rec.log_time, rec.data,
                                  rec.publish_time, rec.sequence)
                    copied += 1
        except Exception as e:  # noqa: BLE001 - the end of what can be read
            problem = "it ends mid-record" if isinstance(e, EndOfFile) else \
                f"{type(e).__name__}: {(str(e).splitlines() or [''])[0]}"
        w.finish()
    return copied, problem


if __name__ == "__main__":
    # python -m envs.ticklog recover runs/<run>/ticks-000.mcap [out.mcap]
    if len(sys.argv) not in (3, 4) or sys.argv[1] != "recover":
        sys.exit("usage: python -m envs.ticklog recover LOG [OUT]  (OUT: LOG with "
                 ".recovered.mcap)")
    src = sys.argv[2]
    dst = sys.argv[3] if len(sys.argv) == 4 else os.path.splitext(src)[0] + ".recovered.mcap"
    try:
        n, why = recover(src, dst)
    except (LogError, OSError) as e:
        sys.exit(f"error: {e}")
    print(f"{dst}: {n} messages" + (f" (the source stops: {why})" if why else ""))
