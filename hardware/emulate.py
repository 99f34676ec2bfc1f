"""Emulated devices for a dry run of ``--real`` on a laptop: a VESC on a pseudo-terminal and a
UST-20LX on a TCP port of 127.0.0.1, both speaking the real wire protocols and both driven by
the simulator's physics (``envs.sim.SimCar``, stepped in real time every 20 ms).

    python -m hardware.emulate            # prints the flags to pass, runs until Ctrl-C
    python sac.py --real --residual --real-car.port /dev/pts/N --real-car.lidar-host 127.0.0.1 \\
        --real-car.lidar-port P --real-car.gamepad /dev/pts/M

A gamepad is emulated too (a pty giving the kernel's joystick events); typed into the
emulator: ``d`` + Enter toggles the deadman button, ``t`` the takeover button, ``u`` unplugs
it. A status line is printed on every motor state change (rpm, brake, coast, timeout).

The emulated firmware follows the real one: SET_RPM drives the speed controller, a brake
current brakes, and if no motor command or ALIVE arrives for 1 s it coasts (timeout brake
current 0 A). The servo holds its last position. Faults can be injected for tests.
"""
from __future__ import annotations

import fcntl
import math
import os
import select
import socket
import struct
import sys
import termios
import threading
import time
import tty
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from envs.config import EnvConfig

from . import gamepad, hokuyo, vesc

GAIN, OFFSET = 4614.0, 0.0               # the emulated car's true ERPM per m/s
SERVO_GAIN, SERVO_OFFSET = -1.2135, 0.5304
FIRMWARE_TIMEOUT = 1.0                   # s, the VESC app timeout
PERIOD = 0.02                            # s, physics step (one SimCar.step)
DMIN, DMAX = 20, 60000                   # mm


def close_pty(*fds: int) -> None:
    """Close both ends of an emulated device's pty (already closed: nothing to do)."""
    for fd in fds:
        try:
            os.close(fd)
        except OSError:
            pass


class EmulatedCar:
    """The simulated car in real time, with the motor controller's command state."""

    def __init__(self, env_cfg=None, seed: int = 0):
        from envs.sim import SimCar
        self.sim = SimCar(env_cfg or EnvConfig())
        self.reading = self.sim.start(seed)
        self.lock = threading.Lock()
        self.mode, self.erpm, self.servo = "coast", 0.0, SERVO_OFFSET
        self.last_motor_cmd = -math.inf
        self.tacho = 0.0
        self.t0 = time.monotonic()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="emu-physics", daemon=True)
        self._thread.start()

    def command(self, name: str, value) -> None:
        with self.lock:
            if name in ("SET_RPM", "SET_CURRENT_BRAKE", "SET_CURRENT", "SET_DUTY", "SET_POS",
                        "ALIVE"):
                self.last_motor_cmd = time.monotonic()
            if name == "SET_RPM":
                self.mode, self.erpm = "rpm", value
            elif name == "SET_CURRENT_BRAKE":
                self.mode = "brake"
            elif name in ("SET_CURRENT", "SET_DUTY", "SET_POS"):
                self.mode = "coast"  # not used by the car; modelled as no drive torque
            elif name == "SET_SERVO_POS":
                self.servo = min(max(value, 0.0), 1.0)

    @property
    def timed_out(self) -> bool:
        return time.monotonic() - self.last_motor_cmd > FIRMWARE_TIMEOUT

    @property
    def motor(self) -> str:
        """What the motor does now: rpm, brake, coast, or timeout (coasting, no commands)."""
        return "timeout" if self.timed_out else self.mode

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            with self.lock:
                v = self.sim.state[3]
                mode = "coast" if self.timed_out else self.mode
                if mode == "rpm":
                    speed = (self.erpm - OFFSET) / GAIN
                elif mode == "brake":
                    speed = 0.0
                else:  # coast: no torque, a little rolling resistance
                    speed = 0.98 * v
                steering = (self.servo - SERVO_OFFSET) / SERVO_GAIN
                self.reading = self.sim.step(speed, steering)
                self.tacho += self.sim.state[3] * GAIN / 60.0 * PERIOD * 3  # 3 steps/rev
            next_t += PERIOD
            delay = next_t - time.monotonic()
            if delay < -0.2:  # far behind (a suspended process): do not catch up
                next_t = time.monotonic()
            self._stop.wait(max(delay, 0.0))

    @property
    def speed(self) -> float:
        with self.lock:
            return self.sim.state[3]

    def wait_still(self, tol: float = 0.06, timeout: float = 3.0) -> float:
        """Wait until |speed| < tol or timeout s pass; returns the speed then. The physics
        thread does not catch up when it falls behind (a loaded machine), so a test that asks
        whether the car stopped waits on the car, not on a fixed time."""
        deadline = time.monotonic() + timeout
        while abs(v := self.speed) >= tol and time.monotonic() < deadline:
            time.sleep(0.01)
        return v

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)


class VescEmulator:
    """A VESC on a pseudo-terminal: decodes host frames, feeds the car, answers GET_*."""

    def __init__(self, car: EmulatedCar, layout: int = vesc.VALUES_LEN, fw=(6, 5),
                 seed: int = 0):
        self.car, self.layout, self.fw = car, layout, fw
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.port = os.ttyname(self.slave)
        self.decoder = vesc.FrameDecoder()
        self.log: deque = deque(maxlen=200_000)  # (time.monotonic(), name, value)
        self.log_lock = threading.Lock()
        self.rng = np.random.default_rng(seed)
        self.corrupt_next = 0     # corrupt the CRC of this many replies
        self.then_mute = False    # after those, answer nothing (a cable going bad)
        self.freeze_imu = False   # repeat the last IMU reply bit for bit (a dead IMU)
        self.mute = False         # answer nothing (telemetry lost, port still open)
        self.ignore: set[str] = set()  # requests it does not answer ("GET_IMU_DATA": no IMU)
        self.nan_imu = False      # IMU replies with non-finite readings (a broken IMU)
        self._last_imu: vesc.Imu | None = None
        self._stop = threading.Event()
        self.unplugged = False
        self._thread = threading.Thread(target=self._run, name="emu-vesc", daemon=True)
        self._thread.start()

    def commands(self, names=None) -> list:
        with self.log_lock:
            return [e for e in self.log if names is None or e[1] in names]

    def unplug(self) -> None:
        """Close the pty: for the host it is a USB cable pulled out."""
        self.unplugged = True
        self._stop.set()
        self._thread.join(timeout=1.0)
        close_pty(self.master, self.slave)

    close = unplug

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self.master], [], [], 0.05)
                if not ready:
                    continue
                data = os.read(self.master, 4096)
            except OSError:
                return
            for payload in self.decoder.feed(data):
                try:
                    name, value = vesc.parse_command(payload)
                except vesc.VescProtocolError:
                    continue
                now = time.monotonic()
                with self.log_lock:
                    self.log.append((now, name, value))
                self.car.command(name, value)
                reply = None if name in self.ignore else self._reply(name, value)
                if reply is not None and not self.mute:
                    frame = vesc.frame(reply)
                    if self.corrupt_next > 0:
                        self.corrupt_next -= 1
                        self.mute = self.then_mute and self.corrupt_next == 0
                        frame = frame[:-3] + bytes((frame[-3] ^ 0x5A,)) + frame[-2:]
                    try:
                        os.write(self.master, frame)
                    except OSError:
                        return

    def _reply(self, name: str, value) -> bytes | None:
        car = self.car
        if name == "FW_VERSION":
            return vesc.encode_fw_version(self.fw[0], self.fw[1], "60")
        with car.lock:
            _, _, _, v, yaw, r, _ = car.sim.state
            reading = car.reading
            mode, tacho, timed_out = car.mode, car.tacho, car.timed_out
        if name == "GET_VALUES":
            erpm = v * GAIN + OFFSET
            vals = vesc.Values(temp_fet=31.5, temp_motor=28.0, v_in=16.4, rpm=round(erpm),
                               duty_now=max(-1.0, min(1.0, erpm / 60000)),
                               avg_motor_current=-5.0 if mode == "brake" and abs(v) > 0.05
                               else 0.0, tachometer=round(tacho),
                               tachometer_abs=round(abs(tacho)), controller_id=0,
                               status=int(timed_out))
            return vesc.encode_values(vals, self.layout)
        if name == "GET_IMU_DATA":
            if self.freeze_imu and self._last_imu is not None:
                imu = self._last_imu
            else:
                n = self.rng.normal(0.0, 1.0, 6)
                imu = vesc.Imu(roll=0.001 * n[0], pitch=0.001 * n[1], yaw=yaw,
                               acc_x=reading.accel_x / 9.81 + 0.003 * n[2],
                               acc_y=reading.accel_y / 9.81 + 0.003 * n[3],
                               acc_z=1.0 + 0.003 * n[4], gyro_x=0.05 * n[5], gyro_y=0.0,
                               gyro_z=math.degrees(r) + 0.05 * n[0], mag_x=0.0, mag_y=0.0,
                               mag_z=0.0, q0=math.cos(yaw / 2), q1=0.0, q2=0.0,
                               q3=math.sin(yaw / 2))
                self._last_imu = imu
            if self.nan_imu:
                imu = replace(imu, acc_x=math.nan, gyro_z=math.nan)
            cid = 0 if self.fw >= (6, 5) else None
            return vesc.encode_imu(imu, int(value), cid)
        return None


class UstEmulator:
    """A UST-20LX on 127.0.0.1, speaking SCIP 2.0 to any client, over the simulated car's scan.
    One client at a time, as the sensor allows; a new connection starts in standby.

    Commands: VV, PP, II (info); BM (laser on), QT (laser off, stop streaming), RS / RT (reset,
    partial reset: standby, laser off, timer to 0), %SL (sleep; BM wakes it), %ST (state);
    TM0 / TM1 / TM2 (time adjust mode on, time request, off; in adjust mode only TM, II, VV,
    %ST, RS and RT are served, the rest answer status 10); GD / GE (one scan, distances /
    with intensities, status 10 while the laser is off); MD / ME (streaming: start step, end
    step, cluster count, skip interval, scan count; the echo counts down the scans left and
    the stream stops, laser off, after the last). Cluster count n > 1 merges n steps into their
    smallest valid range. Parameter errors answer the spec's status codes (01..07), an unknown
    command 0E, a wrong length 0H / 0D, a tag over 16 characters 0G. Timestamps are the
    sensor's ms timer at the time each scan was taken (scans every 25 ms)."""

    SCAN_PERIOD = 0.025
    STATES = {"standby": b"000", "adjust": b"002", "single": b"003", "multi": b"004",
              "sleep": b"005"}

    def __init__(self, car: EmulatedCar, host: str = "127.0.0.1", port: int = 0,
                 chunk: int = 0, seed: int = 0):
        self.car = car
        self.chunk = chunk          # >0: send replies in pieces of 1..chunk bytes
        self.rng = np.random.default_rng(seed)
        self.corrupt_next = 0       # corrupt a data line checksum of this many scans
        self.stall = False          # stop sending scans, keep the connection
        self.commands: deque = deque(maxlen=10_000)
        self.t0 = car.t0            # the sensor's timer origin (RS / RT set it to now)
        self.server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.server.bind((host, port))
        self.server.listen(1)
        self.server.settimeout(0.1)
        self.host, self.port = self.server.getsockname()
        self.clients: list[socket.socket] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._accept, name="emu-ust", daemon=True)
        self._thread.start()

    def drop(self) -> None:
        """The connection breaks (a loose cable, a switch reboot); the sensor stays up and
        accepts the client's reconnect."""
        for s in list(self.clients):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def kill(self) -> None:
        """The sensor is gone: close the server and every connection."""
        self._stop.set()
        for s in [self.server] + self.clients:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            s.close()
        self._thread.join(timeout=1.0)

    close = kill

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.server.accept()
            except (socket.timeout, OSError):
                continue
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.clients.append(conn)
            self._serve(conn)  # one client at a time
            self.clients.remove(conn)
            conn.close()

    def _send(self, conn: socket.socket, data: bytes) -> None:
        if not self.chunk:
            conn.sendall(data)
            return
        i = 0
        while i < len(data):
            n = int(self.rng.integers(1, self.chunk + 1))
            conn.sendall(data[i:i + n])
            i += n

    def _stamp(self, t: float) -> int:
        return int((t - self.t0) * 1000) & 0xFFFFFF

    def _serve(self, conn: socket.socket) -> None:
        buf = b""
        self.state, self.stream = "standby", None
        next_scan = time.monotonic()
        while not self._stop.is_set():
            wait = max(0.0, next_scan - time.monotonic()) if self.stream else 0.1
            try:
                ready, _, _ = select.select([conn], [], [], wait)
                if ready:
                    data = conn.recv(4096)
                    if not data:
                        return
                    buf += data
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    line = line.rstrip(b"\r")
                    self.commands.append(line)
                    was = self.stream
                    self._send(conn, self._command(line))
                    if self.stream is not None and self.stream is not was:
                        # the mirror spins on: the first scan is the next one it takes
                        now = time.monotonic()
                        next_scan = now + (-(now - self.t0)) % self.SCAN_PERIOD
                if self.stream and time.monotonic() >= next_scan:
                    taken = next_scan
                    next_scan += self.SCAN_PERIOD
                    if time.monotonic() - next_scan > 0.2:  # far behind: do not catch up
                        next_scan = time.monotonic()
                    reply = self._stream_scan(taken)
                    if reply and not self.stall:
                        self._send(conn, reply)
            except OSError:
                return

    # --- scans ---
    def _measure(self, start: int, end: int, cluster: int, intensity: bool) -> np.ndarray:
        """Ranges in mm of steps start..end (error code 1 where nothing returns), merged by
        ``cluster`` (the smallest valid range of each group); with ``intensity``, each range
        followed by its intensity."""
        with self.car.lock:
            ranges = self.car.reading.scan
        mm = np.where(np.isfinite(ranges), np.round(ranges * 1000.0), 1).astype(np.int64)
        mm = np.clip(mm, 1, DMAX)[start:end + 1]
        n = max(cluster, 1)
        if n > 1:
            groups = np.full(-(-len(mm) // n) * n, DMAX + 1, dtype=np.int64)
            groups[:len(mm)] = mm
            groups = groups.reshape(-1, n)
            valid = np.where(groups >= DMIN, groups, DMAX + 1).min(1)
            errors = np.where(groups < DMIN, groups, DMAX + 1).min(1)
            mm = np.where(valid <= DMAX, valid, errors)  # all errors: the group's error code
        if not intensity:
            return mm
        # a plausible return strength: strong up close, weaker far away, none on an error
        strength = np.where(mm >= DMIN, np.clip(12000 - 1500 * mm / 1000.0, 500, 12000), 0)
        return np.stack([mm, strength.astype(np.int64)], 1).reshape(-1)

    def _scan(self, echo: bytes, status: bytes, taken: float, p: dict) -> bytes:
        values = self._measure(p["start"], p["end"], p["cluster"], p["intensity"])
        reply = hokuyo.encode_scan(echo, values, self._stamp(taken), status)
        if self.corrupt_next > 0:
            self.corrupt_next -= 1
            k = reply.index(b"\n", reply.index(b"\n", len(echo) + 1) + 1) + 10  # a data line
            reply = reply[:k] + (b"0" if reply[k:k + 1] != b"0" else b"1") + reply[k + 1:]
        return reply

    def _stream_scan(self, taken: float) -> bytes | None:
        """The next streamed scan (None: skipped by the scan interval); the last one of a
        counted stream ends it."""
        p = self.stream
        if p["skip"] > 0:
            p["skip"] -= 1
            return None
        p["skip"] = p["interval"]
        left = 0
        if p["count"]:
            p["sent"] += 1
            left = p["count"] - p["sent"]
        echo = p["head"] + f"{left:02d}".encode() + p["tag"]
        reply = self._scan(echo, b"99", taken, p)
        if p["count"] and left == 0:  # the last scan: laser off, back to standby
            self.stream, self.state = None, "standby"
        return reply

    # --- commands ---
    def _command(self, line: bytes) -> bytes:
        cmd, sep, tag = line.partition(b";")
        code = cmd[:3] if cmd.startswith(b"%") else cmd[:2]
        body = cmd[len(code):]

        def reply(status: bytes, lines: bytes = b"") -> bytes:
            return line + b"\n" + hokuyo.data_line(status) + lines + b"\n"

        def info(pairs) -> bytes:
            out = b""
            for k, v in pairs:
                kv = f"{k}:{v}".encode()
                out += kv + b";" + bytes((hokuyo.checksum(kv),)) + b"\n"
            return out

        handlers = {b"VV": 0, b"PP": 0, b"II": 0, b"BM": 0, b"QT": 0, b"RS": 0, b"RT": 0,
                    b"%SL": 0, b"%ST": 0, b"TM": 1, b"GD": 10, b"GE": 10, b"MD": 13,
                    b"ME": 13}
        if code not in handlers:
            return reply(b"0E")
        if len(tag) > 16:
            return reply(b"0G")
        if len(body) != handlers[code]:
            return reply(b"0H" if len(body) < handlers[code] else b"0D")
        if self.state == "adjust" and code not in (b"TM", b"II", b"VV", b"%ST", b"RS", b"RT"):
            return reply(b"10")  # the time adjust mode serves nothing else
        now = time.monotonic()
        if code == b"VV":
            return reply(b"00", info([("VEND", "Hokuyo (emulated)"), ("PROD", "UST-20LX"),
                                      ("FIRM", "emu"), ("PROT", "SCIP 2.0"),
                                      ("SERI", "EMU00001")]))
        if code == b"PP":
            return reply(b"00", info([("MODL", "UST-20LX (emulated)"), ("DMIN", DMIN),
                                      ("DMAX", DMAX), ("ARES", 1440), ("AMIN", 0),
                                      ("AMAX", 1080), ("AFRT", 540), ("SCAN", 2400)]))
        if code == b"II":
            laser = self.state in ("single", "multi")
            return reply(b"00", info([("MODL", "UST-20LX"), ("LASR", "ON" if laser else "OFF"),
                                      ("SCSP", 2400),
                                      ("MESM", "Measuring" if self.stream else "Idle"),
                                      ("SBPS", "Ethernet 100 [Mbps]"),
                                      ("TIME", hokuyo.encode(self._stamp(now), 4).decode())]))
        if code == b"%ST":
            return reply(b"00", hokuyo.data_line(self.STATES[self.state]))
        if code == b"BM":
            if self.state in ("single", "multi"):
                return reply(b"02")  # already on
            self.state = "single"
            return reply(b"00")
        if code in (b"QT", b"%SL"):
            self.stream = None
            self.state = "standby" if code == b"QT" else "sleep"
            return reply(b"00")
        if code in (b"RS", b"RT"):
            self.stream, self.state, self.t0 = None, "standby", now
            return reply(b"00")
        if code == b"TM":
            control = body[:1]
            if control not in (b"0", b"1", b"2"):
                return reply(b"01")
            if control == b"0":
                if self.state == "adjust":
                    return reply(b"02")
                self.stream, self.state = None, "adjust"  # the laser goes off
                return reply(b"00")
            if self.state != "adjust":
                return reply(b"03" if control == b"2" else b"04")
            if control == b"2":
                self.state = "standby"
                return reply(b"00")
            return reply(b"00", hokuyo.data_line(hokuyo.encode(self._stamp(now), 4)))
        # GD / GE / MD / ME: start step (4), end step (4), cluster count (2)
        fields = [(body[0:4], b"01"), (body[4:8], b"02"), (body[8:10], b"03")]
        if code in (b"MD", b"ME"):
            fields += [(body[10:11], b"06"), (body[11:13], b"07")]
        for text, status in fields:
            if not text.isdigit():
                return reply(status)
        start, end, cluster = int(body[0:4]), int(body[4:8]), int(body[8:10])
        if end > 1080:
            return reply(b"04")
        if end < start:
            return reply(b"05")
        p = {"start": start, "end": end, "cluster": cluster,
             "intensity": code in (b"GE", b"ME")}
        if code in (b"GD", b"GE"):
            if self.state not in ("single", "multi"):
                return reply(b"10")  # the laser is off
            return self._scan(line, b"00", now, p)
        # MD / ME switch the laser on themselves; the scans follow, taken from now on
        p.update(interval=int(body[10:11]), count=int(body[11:13]), sent=0, skip=0,
                 head=cmd[:-2], tag=sep + tag)
        self.stream, self.state = p, "multi"
        return reply(b"00")


class EmulatedGamepad:
    """A gamepad on a pseudo-terminal: the kernel's js_event bytes (8 per change). The kernel
    reports every button and axis once (INIT events) to each process that opens the device; a
    pty cannot tell when it is opened, so the whole state is re-sent as INIT events whenever no
    byte is waiting to be read (every 0.1 s): whoever opens it next learns the state first."""

    def __init__(self, buttons: int = 11, axes: int = 8):
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # bytes pass unchanged
        self.port = os.ttyname(self.slave)
        self.t0 = time.monotonic()
        self.buttons, self.axes = [0] * buttons, [0] * axes
        self.unplugged = False
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._report()
        self._thread = threading.Thread(target=self._refresh, name="emu-gamepad", daemon=True)
        self._thread.start()

    @property
    def held(self) -> set[int]:
        return {b for b, v in enumerate(self.buttons) if v}

    def _emit(self, value: int, kind: int, number: int) -> float:
        """Write one event; returns when (time.monotonic())."""
        with self._lock:
            t = time.monotonic()
            if not self.unplugged:
                os.write(self.master, gamepad.encode_event(int(1000 * (t - self.t0)), value,
                                                           kind, number))
            return t

    def _report(self) -> None:
        for b, v in enumerate(self.buttons):
            self._emit(v, gamepad.BUTTON | gamepad.INIT, b)
        for a, v in enumerate(self.axes):
            self._emit(v, gamepad.AXIS | gamepad.INIT, a)

    def _refresh(self) -> None:
        while not self._stop.wait(0.1):
            try:
                waiting = struct.unpack("i", fcntl.ioctl(self.slave, termios.FIONREAD,
                                                         b"\0\0\0\0"))[0]
            except OSError:
                return
            if waiting == 0:
                self._report()

    def press(self, button: int) -> float:
        self.buttons[button] = 1
        return self._emit(1, gamepad.BUTTON, button)

    def release(self, button: int) -> float:
        self.buttons[button] = 0
        return self._emit(0, gamepad.BUTTON, button)

    def move(self, axis: int, value: float) -> float:
        """value -1..1 (stick up / left negative, as on the device)."""
        self.axes[axis] = int(round(max(-1.0, min(1.0, value)) * gamepad.AXIS_MAX))
        return self._emit(self.axes[axis], gamepad.AXIS, axis)

    def unplug(self) -> None:
        """Close the pty: for the host the gamepad is gone (out of range, cable pulled)."""
        self._stop.set()
        with self._lock:
            if self.unplugged:
                return
            self.unplugged = True
            close_pty(self.master, self.slave)

    close = unplug


class Emulators:
    """Both devices over one emulated car; ``flags`` are the script flags to pass."""

    def __init__(self, env_cfg=None, seed: int = 0, lidar_port: int = 0,
                 layout: int = vesc.VALUES_LEN, chunk: int = 0, lidar_host: str = "127.0.0.1"):
        self.car = EmulatedCar(env_cfg, seed)
        self.vesc = VescEmulator(self.car, layout=layout, seed=seed)
        self.ust = UstEmulator(self.car, host=lidar_host, port=lidar_port, chunk=chunk,
                               seed=seed)
        self.gamepad = EmulatedGamepad()

    @property
    def flags(self) -> list[str]:
        return ["--real-car.port", self.vesc.port, "--real-car.lidar-host", self.ust.host,
                "--real-car.lidar-port", str(self.ust.port), "--real-car.gamepad",
                self.gamepad.port]

    def close(self) -> None:
        self.gamepad.unplug()
        self.ust.kill()
        self.vesc.unplug()
        self.car.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


@dataclass
class EmulateArgs:
    seed: int = 0
    """seed of the emulated car's sensor noise (the initial pose is fixed)"""
    lidar_port: int = 10940
    """TCP port of the emulated UST-20LX on 127.0.0.1 (0 = any free port)"""
    values_layout: int = 74
    """GET_VALUES layout: 74 bytes (firmware 5.03+) or 73 (3.60-5.02)"""
    status_every: float = 5.0
    """seconds between status lines (0 = none; a line on every motor state change anyway)"""
    env: EnvConfig = field(default_factory=EnvConfig)
    """the simulated arena and car that drive the emulated devices"""


def status(emu: Emulators, why: str) -> str:
    x, y, _, v, yaw, _, _ = emu.car.sim.state
    pad = "/".join(f"button {b}" for b in sorted(emu.gamepad.held)) or "nothing"
    return (f"{why}: motor {emu.car.motor.upper()}, car x {x:+.2f} y {y:+.2f} yaw {yaw:+.2f} "
            f"v {v:+.2f} m/s, {len(emu.vesc.log)} VESC commands, gamepad holds {pad}")


def gamepad_keys(emu: Emulators, deadman: int, takeover: int) -> None:
    """Lines typed into the emulator drive its gamepad: d (deadman), t (takeover), u (unplug)."""
    for line in sys.stdin:
        key = line.strip().lower()
        if emu.gamepad.unplugged:
            print("the gamepad is unplugged", flush=True)
        elif key in ("d", "t"):
            button = deadman if key == "d" else takeover
            (emu.gamepad.release if button in emu.gamepad.held else emu.gamepad.press)(button)
            print(status(emu, f"gamepad button {button} "
                              f"{'held' if button in emu.gamepad.held else 'released'}"),
                  flush=True)
        elif key == "u":
            emu.gamepad.unplug()
            print("gamepad unplugged", flush=True)
        elif key:
            print("keys: d (toggle the deadman), t (toggle the takeover), u (unplug the "
                  "gamepad), each + Enter", flush=True)


def main() -> None:
    import signal

    import tyro

    args = tyro.cli(EmulateArgs, prog="python -m hardware.emulate",  # not sys.argv[0]'s full path
                    description="Emulated VESC (pty), UST-20LX (TCP) and gamepad (pty) for a "
                                "dry run of --real")
    if args.values_layout not in (73, 74):
        sys.exit(f"error: --values-layout must be 73 or 74, got {args.values_layout}")
    if args.status_every < 0:
        sys.exit(f"error: --status-every must be >= 0, got {args.status_every}")
    try:
        emu = Emulators(args.env.validate(), args.seed, args.lidar_port, args.values_layout)
    except (ValueError, OSError) as e:
        sys.exit(f"error: {e}")

    def on_term(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)
    # the motor state before anyone can know the ports: a car that connects (and brakes) while
    # this thread is still starting its loop is then reported as a change, not taken as the start
    motor, last = emu.car.motor, time.monotonic()
    print(f"emulated VESC on {emu.vesc.port}, emulated UST-20LX on {emu.ust.host}:{emu.ust.port}"
          f", emulated gamepad on {emu.gamepad.port}")
    print("flags: " + " ".join(emu.flags))
    print(f"dry run: python sac.py --real --residual {' '.join(emu.flags)}")
    print("gamepad: type d + Enter to hold / release the deadman (button 5), t the takeover "
          "(button 4), u to unplug it", flush=True)
    threading.Thread(target=gamepad_keys, args=(emu, 5, 4), name="emu-keys",
                     daemon=True).start()
    try:
        while True:
            time.sleep(PERIOD)
            now = time.monotonic()
            if emu.car.motor != motor:  # brake, drive, coast: visible at once
                motor = emu.car.motor
                print(status(emu, "motor changed"), flush=True)
            elif args.status_every and now - last >= args.status_every:
                last = now
                print(status(emu, "status"), flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        emu.close()


if __name__ == "__main__":
    main()
