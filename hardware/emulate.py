"""Emulated devices for a dry run of ``--real`` on a laptop: a VESC on a pseudo-terminal and a
UST-20LX on a TCP port of 127.0.0.1, both speaking the real wire protocols and both driven by
the simulator's physics (``envs.sim.SimCar``, stepped in real time every 20 ms).

    python -m hardware.emulate            # prints the flags to pass, runs until Ctrl-C
    python sac.py --real --residual --real-car.port /dev/pts/N --real-car.lidar-host 127.0.0.1 \\
        --real-car.lidar-port P

The emulated firmware follows the real one: SET_RPM drives the speed controller, a brake
current brakes, and if no motor command or ALIVE arrives for 1 s it coasts (timeout brake
current 0 A). The servo holds its last position. Faults can be injected for tests.
"""
from __future__ import annotations

import math
import os
import select
import socket
import sys
import threading
import time
import tty
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from envs.config import EnvConfig

from . import hokuyo, vesc

GAIN, OFFSET = 4614.0, 0.0               # the emulated car's true ERPM per m/s
SERVO_GAIN, SERVO_OFFSET = -1.2135, 0.5304
FIRMWARE_TIMEOUT = 1.0                   # s, the VESC app timeout
PERIOD = 0.02                            # s, physics step (one SimCar.step)
DMIN, DMAX = 20, 60000                   # mm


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
        self.freeze_imu = False   # repeat the last IMU reply bit for bit (a dead IMU)
        self.mute = False         # answer nothing (telemetry lost, port still open)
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
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass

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
                reply = self._reply(name, value)
                if reply is not None and not self.mute:
                    frame = vesc.frame(reply)
                    if self.corrupt_next > 0:
                        self.corrupt_next -= 1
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
            cid = 0 if self.fw >= (6, 5) else None
            return vesc.encode_imu(imu, int(value), cid)
        return None


class UstEmulator:
    """A UST-20LX on 127.0.0.1: SCIP 2.0 (VV, PP, II, BM, QT, RS, TM, MD, GD), 40 Hz scans of
    the simulated car's scan. One client at a time, as the sensor allows."""

    SCAN_PERIOD = 0.025

    def __init__(self, car: EmulatedCar, host: str = "127.0.0.1", port: int = 0,
                 chunk: int = 0, seed: int = 0):
        self.car = car
        self.chunk = chunk          # >0: send replies in pieces of 1..chunk bytes
        self.rng = np.random.default_rng(seed)
        self.corrupt_next = 0       # corrupt a data line checksum of this many scans
        self.stall = False          # stop sending scans, keep the connection
        self.commands: deque = deque(maxlen=10_000)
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

    def _serve(self, conn: socket.socket) -> None:
        buf = b""
        streaming: bytes | None = None  # the MD echo while streaming
        laser = False
        next_scan = time.monotonic()
        t0 = self.car.t0
        while not self._stop.is_set():
            wait = max(0.0, next_scan - time.monotonic()) if streaming else 0.1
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
                    streaming, laser = self._command(conn, line, streaming, laser, t0)
                    if streaming:
                        next_scan = time.monotonic()
                if streaming and time.monotonic() >= next_scan:
                    next_scan += self.SCAN_PERIOD
                    if time.monotonic() - next_scan > 0.2:
                        next_scan = time.monotonic()
                    if not self.stall:
                        self._send(conn, self._scan_reply(streaming, t0))
            except OSError:
                return

    def _scan_reply(self, echo: bytes, t0: float) -> bytes:
        with self.car.lock:
            ranges = self.car.reading.scan
        mm = np.where(np.isfinite(ranges), np.round(ranges * 1000.0), 1).astype(np.int64)
        mm = np.clip(mm, 1, DMAX)
        stamp = int((time.monotonic() - t0) * 1000) & 0xFFFFFF
        reply = hokuyo.encode_scan(echo, mm, stamp)
        if self.corrupt_next > 0:
            self.corrupt_next -= 1
            k = reply.index(b"\n", reply.index(b"\n", len(echo) + 1) + 1) + 10  # a data line
            reply = reply[:k] + (b"0" if reply[k:k + 1] != b"0" else b"1") + reply[k + 1:]
        return reply

    def _command(self, conn, line: bytes, streaming, laser, t0):
        cmd = line.split(b";", 1)[0]

        def reply(status: bytes, lines=()):
            body = line + b"\n" + hokuyo.data_line(status) + b"".join(lines) + b"\n"
            self._send(conn, body)

        def info(pairs):
            out = []
            for k, v in pairs:
                kv = f"{k}:{v}".encode()
                out.append(kv + b";" + bytes((hokuyo.checksum(kv),)) + b"\n")
            return out

        if cmd == b"PP":
            reply(b"00", info([("MODL", "UST-20LX (emulated)"), ("DMIN", DMIN), ("DMAX", DMAX),
                               ("ARES", 1440), ("AMIN", 0), ("AMAX", 1080), ("AFRT", 540),
                               ("SCAN", 2400)]))
        elif cmd == b"VV":
            reply(b"00", info([("VEND", "Hokuyo (emulated)"), ("PROD", "UST-20LX"),
                               ("FIRM", "emu"), ("PROT", "SCIP 2.0"), ("SERI", "EMU00001")]))
        elif cmd == b"II":
            reply(b"00", info([("MODL", "UST-20LX"), ("LASR", "ON" if laser else "OFF"),
                               ("SCSP", 2400), ("MESM", "Measuring" if streaming else "Idle"),
                               ("SBPS", "Ethernet 100 [Mbps]"),
                               ("TIME", hokuyo.encode(int((time.monotonic() - t0) * 1000)
                                                      & 0xFFFFFF, 4).decode())]))
        elif cmd == b"BM":
            reply(b"02" if laser else b"00")
            laser = True
        elif cmd in (b"QT", b"RS"):
            reply(b"00")
            streaming, laser = None, False
        elif cmd.startswith(b"TM"):
            reply(b"00")
        elif cmd.startswith(b"MD") and len(cmd) == 15:
            reply(b"00")
            streaming, laser = line, True
        elif cmd.startswith(b"GD") and len(cmd) == 12:
            reply_scan = self._scan_reply(line, t0).replace(b"\n99b\n", b"\n00P\n", 1)
            self._send(conn, reply_scan)
        else:
            reply(b"0E")
        return streaming, laser


class Emulators:
    """Both devices over one emulated car; ``flags`` are the script flags to pass."""

    def __init__(self, env_cfg=None, seed: int = 0, lidar_port: int = 0,
                 layout: int = vesc.VALUES_LEN, chunk: int = 0):
        self.car = EmulatedCar(env_cfg, seed)
        self.vesc = VescEmulator(self.car, layout=layout, seed=seed)
        self.ust = UstEmulator(self.car, port=lidar_port, chunk=chunk, seed=seed)

    @property
    def flags(self) -> list[str]:
        return ["--real-car.port", self.vesc.port, "--real-car.lidar-host", self.ust.host,
                "--real-car.lidar-port", str(self.ust.port)]

    def close(self) -> None:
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
    """seconds between status lines (0 = none)"""
    env: EnvConfig = field(default_factory=EnvConfig)
    """the simulated arena and car that drive the emulated devices"""


def main() -> None:
    import signal

    import tyro

    args = tyro.cli(EmulateArgs, prog="python -m hardware.emulate",  # not sys.argv[0]'s full path
                    description="Emulated VESC (pty) and UST-20LX (TCP) for a dry run of --real")
    if args.values_layout not in (73, 74):
        sys.exit(f"error: --values-layout must be 73 or 74, got {args.values_layout}")
    try:
        emu = Emulators(args.env.validate(), args.seed, args.lidar_port, args.values_layout)
    except (ValueError, OSError) as e:
        sys.exit(f"error: {e}")
    def on_term(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)
    print(f"emulated VESC on {emu.vesc.port}, emulated UST-20LX on {emu.ust.host}:{emu.ust.port}")
    print("flags: " + " ".join(emu.flags))
    print(f"dry run: python sac.py --real --residual {' '.join(emu.flags)}", flush=True)
    try:
        while True:
            time.sleep(args.status_every or 3600)
            if args.status_every:
                x, y, _, v, yaw, _, _ = emu.car.sim.state
                n = len(emu.vesc.log)
                motor = "TIMEOUT (coasting)" if emu.car.timed_out else emu.car.mode
                print(f"car x {x:+.2f} y {y:+.2f} yaw {yaw:+.2f} v {v:+.2f} m/s, "
                      f"{n} VESC commands, motor {motor}", flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        emu.close()


if __name__ == "__main__":
    main()
