"""VESC motor controller: the frame codec, the commands and replies the car needs (pure
functions, no I/O), the F1TENTH speed/steering conversions, and a serial transport on pyserial.

Frame (shared/reference/hardware-protocols.md): short 0x02 len payload crc16 0x03 (len 1..255),
long 0x03 len_hi len_lo payload crc16 0x03; CRC-16/XMODEM over the payload, big-endian. The
first payload byte is the command id; integers are big-endian.
"""
from __future__ import annotations

import binascii
import math
import os
import select
import struct
import threading
import time
from dataclasses import dataclass

from . import DeviceLost, RealCarUnavailable

# command ids
FW_VERSION = 0
GET_VALUES = 4
SET_DUTY = 5
SET_CURRENT = 6
SET_CURRENT_BRAKE = 7
SET_RPM = 8
SET_POS = 9
SET_SERVO_POS = 12
ALIVE = 30
GET_VALUES_SELECTIVE = 50
GET_IMU_DATA = 65

MOTOR_COMMANDS = (SET_DUTY, SET_CURRENT, SET_CURRENT_BRAKE, SET_RPM, SET_POS, ALIVE)
"""the commands that reset the firmware's app timeout (SET_SERVO_POS and GET_* do not)"""

MAX_PAYLOAD = 512  # the firmware's packet limit; longer announced lengths are noise


class VescProtocolError(ValueError):
    """A payload that is not a valid VESC command or reply (the codec's only error)."""


def crc16(data: bytes) -> int:
    """CRC-16/XMODEM (poly 0x1021, init 0): crc16(b"123456789") == 0x31C3."""
    return binascii.crc_hqx(data, 0)


def frame(payload: bytes) -> bytes:
    """Wrap a payload into a short (<= 255 bytes) or long frame."""
    n = len(payload)
    if not 1 <= n <= 65535:
        raise VescProtocolError(f"payload length must be 1..65535, got {n}")
    head = bytes((0x02, n)) if n <= 255 else bytes((0x03, n >> 8, n & 0xFF))
    return head + bytes(payload) + crc16(payload).to_bytes(2, "big") + b"\x03"


class FrameDecoder:
    """Streaming decoder: ``feed`` bytes as they arrive, get complete payloads back.

    A bad start byte, bad stop byte or bad CRC drops one byte and resynchronises, so a frame
    after garbage is still found. ``flush`` is called when the line has gone idle: a partial
    frame left at the head then is noise (a false start announcing a long length) and is
    dropped byte by byte. Neither method raises; errors are counted."""

    def __init__(self, max_payload: int = MAX_PAYLOAD):
        self.max_payload = max_payload
        self.buf = bytearray()
        self.frames = 0
        self.crc_errors = 0           # framed correctly (start, length, stop) but CRC wrong
        self.consecutive_crc_errors = 0
        self.dropped = 0              # bytes discarded while resynchronising

    def feed(self, data: bytes) -> list[bytes]:
        self.buf += data
        return self._parse()

    def flush(self) -> list[bytes]:
        out = self._parse()
        while self.buf:
            del self.buf[0]
            self.dropped += 1
            out += self._parse()
        return out

    def _parse(self) -> list[bytes]:
        buf, out, i, n = self.buf, [], 0, len(self.buf)
        while i < n:
            start = buf[i]
            if start == 0x02 and n - i >= 2:
                plen, hdr = buf[i + 1], 2
            elif start == 0x03 and n - i >= 3:
                plen, hdr = (buf[i + 1] << 8) | buf[i + 2], 3
            elif start in (0x02, 0x03):
                break  # header incomplete: wait for more bytes
            else:
                i += 1
                self.dropped += 1
                continue
            if plen == 0 or plen > self.max_payload:
                i += 1
                self.dropped += 1
                continue
            end = i + hdr + plen + 3
            if end > n:
                break  # body incomplete: wait for more bytes
            if buf[end - 1] != 0x03:
                i += 1
                self.dropped += 1
                continue
            payload = bytes(buf[i + hdr:end - 3])
            if crc16(payload) != (buf[end - 3] << 8) | buf[end - 2]:
                self.crc_errors += 1
                self.consecutive_crc_errors += 1
                i += 1
                self.dropped += 1
                continue
            out.append(payload)
            self.frames += 1
            self.consecutive_crc_errors = 0
            i = end
        del buf[:i]
        return out


# --- commands (host -> VESC) ---
def _pack(fmt: str, *values) -> bytes:
    try:
        return struct.pack(fmt, *values)
    except struct.error as e:
        raise VescProtocolError(f"value out of range for the VESC command: {e}") from None


def set_rpm(erpm: float) -> bytes:
    return frame(_pack(">Bi", SET_RPM, int(round(erpm))))


def set_current(amps: float) -> bytes:
    return frame(_pack(">Bi", SET_CURRENT, int(round(amps * 1000))))


def set_current_brake(amps: float) -> bytes:
    return frame(_pack(">Bi", SET_CURRENT_BRAKE, int(round(amps * 1000))))


def set_servo_pos(pos: float) -> bytes:
    """Servo position in 0..1."""
    return frame(_pack(">Bh", SET_SERVO_POS, int(round(pos * 1000))))


def alive() -> bytes:
    return frame(bytes((ALIVE,)))


def get_values() -> bytes:
    return frame(bytes((GET_VALUES,)))


def get_imu_data(mask: int = 0xFFFF) -> bytes:
    return frame(_pack(">BH", GET_IMU_DATA, mask))


def fw_version() -> bytes:
    return frame(bytes((FW_VERSION,)))


_COMMAND_FORMATS = {  # id -> (name, struct format after the id, scale)
    SET_DUTY: ("SET_DUTY", ">i", 1e5), SET_CURRENT: ("SET_CURRENT", ">i", 1e3),
    SET_CURRENT_BRAKE: ("SET_CURRENT_BRAKE", ">i", 1e3), SET_RPM: ("SET_RPM", ">i", 1.0),
    SET_POS: ("SET_POS", ">i", 1e6), SET_SERVO_POS: ("SET_SERVO_POS", ">h", 1e3),
    GET_IMU_DATA: ("GET_IMU_DATA", ">H", 1.0), GET_VALUES_SELECTIVE: ("GET_VALUES_SELECTIVE",
                                                                      ">I", 1.0),
    ALIVE: ("ALIVE", "", 1.0), GET_VALUES: ("GET_VALUES", "", 1.0),
    FW_VERSION: ("FW_VERSION", "", 1.0),
}


def parse_command(payload: bytes) -> tuple[str, float | None]:
    """A host command (what the emulated VESC receives): (name, scaled value or None)."""
    if not payload:
        raise VescProtocolError("empty payload")
    if payload[0] not in _COMMAND_FORMATS:
        raise VescProtocolError(f"unknown command id {payload[0]}")
    name, fmt, scale = _COMMAND_FORMATS[payload[0]]
    if not fmt:
        return name, None
    size = struct.calcsize(fmt)
    if len(payload) < 1 + size:
        raise VescProtocolError(f"{name}: payload of {len(payload)} bytes is too short")
    return name, struct.unpack_from(fmt, payload, 1)[0] / scale


# --- replies (VESC -> host) ---
_VALUES_LAYOUT = [  # (field, struct code, scale), in payload order after the id byte
    ("temp_fet", "h", 10), ("temp_motor", "h", 10), ("avg_motor_current", "i", 100),
    ("avg_input_current", "i", 100), ("avg_id", "i", 100), ("avg_iq", "i", 100),
    ("duty_now", "h", 1000), ("rpm", "i", 1), ("v_in", "h", 10), ("amp_hours", "i", 1e4),
    ("amp_hours_charged", "i", 1e4), ("watt_hours", "i", 1e4), ("watt_hours_charged", "i", 1e4),
    ("tachometer", "i", 1), ("tachometer_abs", "i", 1), ("fault_code", "B", 1),
    ("pid_pos", "i", 1e6), ("controller_id", "B", 1), ("temp_mos1", "h", 10),
    ("temp_mos2", "h", 10), ("temp_mos3", "h", 10), ("avg_vd", "i", 1000), ("avg_vq", "i", 1000),
]
_VALUES_FMT = ">" + "".join(code for _, code, _ in _VALUES_LAYOUT)
VALUES_LEN_OLD = 1 + struct.calcsize(_VALUES_FMT)  # 73: firmware 3.60-5.02
VALUES_LEN = VALUES_LEN_OLD + 1                     # 74: firmware 5.03+ (status byte)


@dataclass
class Values:
    """GET_VALUES reply in physical units (rpm is electrical RPM)."""
    temp_fet: float = 0.0
    temp_motor: float = 0.0
    avg_motor_current: float = 0.0
    avg_input_current: float = 0.0
    avg_id: float = 0.0
    avg_iq: float = 0.0
    duty_now: float = 0.0
    rpm: float = 0.0
    v_in: float = 0.0
    amp_hours: float = 0.0
    amp_hours_charged: float = 0.0
    watt_hours: float = 0.0
    watt_hours_charged: float = 0.0
    tachometer: float = 0.0
    tachometer_abs: float = 0.0
    fault_code: int = 0
    pid_pos: float = 0.0
    controller_id: int = 0
    temp_mos1: float = 0.0
    temp_mos2: float = 0.0
    temp_mos3: float = 0.0
    avg_vd: float = 0.0
    avg_vq: float = 0.0
    status: int | None = None  # bit0 timeout active, bit1 kill switch (firmware 5.03+)


def parse_values(payload: bytes) -> Values:
    """Either layout (73 or 74+ bytes, trailing extra bytes ignored)."""
    if len(payload) < VALUES_LEN_OLD or payload[0] != GET_VALUES:
        raise VescProtocolError(f"GET_VALUES reply must start with id {GET_VALUES} and hold at "
                                f"least {VALUES_LEN_OLD} bytes, got {len(payload)}")
    raw = struct.unpack_from(_VALUES_FMT, payload, 1)
    v = Values(**{name: (r / scale if scale != 1 else r)
                  for (name, _, scale), r in zip(_VALUES_LAYOUT, raw)})
    if len(payload) >= VALUES_LEN:
        v.status = payload[VALUES_LEN_OLD]
    return v


def encode_values(v: Values, layout: int = VALUES_LEN) -> bytes:
    """GET_VALUES reply payload (the emulator's side); layout 73 or 74 bytes."""
    if layout not in (VALUES_LEN_OLD, VALUES_LEN):
        raise VescProtocolError(f"layout must be {VALUES_LEN_OLD} or {VALUES_LEN} bytes")
    raw = [int(round(getattr(v, name) * scale)) for name, _, scale in _VALUES_LAYOUT]
    body = bytes((GET_VALUES,)) + _pack(_VALUES_FMT, *raw)
    if layout == VALUES_LEN:
        body += bytes(((v.status or 0) & 0xFF,))
    return body


IMU_FIELDS = ("roll", "pitch", "yaw", "acc_x", "acc_y", "acc_z", "gyro_x", "gyro_y", "gyro_z",
              "mag_x", "mag_y", "mag_z", "q0", "q1", "q2", "q3")


@dataclass
class Imu:
    """GET_IMU_DATA reply: angles rad, accelerations g, rates deg/s; NaN = not requested."""
    roll: float = math.nan
    pitch: float = math.nan
    yaw: float = math.nan
    acc_x: float = math.nan
    acc_y: float = math.nan
    acc_z: float = math.nan
    gyro_x: float = math.nan
    gyro_y: float = math.nan
    gyro_z: float = math.nan
    mag_x: float = math.nan
    mag_y: float = math.nan
    mag_z: float = math.nan
    q0: float = math.nan
    q1: float = math.nan
    q2: float = math.nan
    q3: float = math.nan
    mask: int = 0


def parse_imu(payload: bytes) -> Imu:
    """id, u16 mask, one big-endian float32 per set bit (bit order = IMU_FIELDS); a trailing
    controller id (firmware 6.05+) or other extra bytes are ignored."""
    if len(payload) < 3 or payload[0] != GET_IMU_DATA:
        raise VescProtocolError(f"GET_IMU_DATA reply must start with id {GET_IMU_DATA} and a "
                                f"mask, got {len(payload)} bytes")
    mask = (payload[1] << 8) | payload[2]
    names = [n for bit, n in enumerate(IMU_FIELDS) if mask >> bit & 1]
    if len(payload) < 3 + 4 * len(names):
        raise VescProtocolError(f"GET_IMU_DATA reply of {len(payload)} bytes is too short for "
                                f"mask 0x{mask:04x} ({len(names)} floats)")
    vals = struct.unpack_from(f">{len(names)}f", payload, 3)
    return Imu(mask=mask, **dict(zip(names, vals)))


def encode_imu(imu: Imu, mask: int = 0xFFFF, controller_id: int | None = None) -> bytes:
    names = [n for bit, n in enumerate(IMU_FIELDS) if mask >> bit & 1]
    body = _pack(">BH", GET_IMU_DATA, mask)
    body += _pack(f">{len(names)}f", *[getattr(imu, n) for n in names])
    return body + (bytes((controller_id,)) if controller_id is not None else b"")


@dataclass
class FwVersion:
    major: int
    minor: int
    hw_name: str
    uuid: bytes


def parse_fw_version(payload: bytes) -> FwVersion:
    if len(payload) < 3 or payload[0] != FW_VERSION:
        raise VescProtocolError("FW_VERSION reply must hold an id and two version bytes")
    nul = payload.find(b"\x00", 3)
    name_end = nul if nul >= 0 else len(payload)
    hw = payload[3:name_end].decode("ascii", errors="replace")
    uuid = payload[name_end + 1:name_end + 13] if nul >= 0 else b""
    return FwVersion(payload[1], payload[2], hw, bytes(uuid))


def encode_fw_version(major: int, minor: int, hw_name: str, uuid: bytes = bytes(12)) -> bytes:
    return (bytes((FW_VERSION, major, minor)) + hw_name.encode("ascii") + b"\x00"
            + bytes(uuid[:12]).ljust(12, b"\x00") + b"\x00")


_REPLY_PARSERS = {GET_VALUES: parse_values, GET_IMU_DATA: parse_imu, FW_VERSION: parse_fw_version}


def parse_reply(payload: bytes):
    """(command id, parsed reply) for the replies the car uses; VescProtocolError otherwise."""
    if not payload:
        raise VescProtocolError("empty payload")
    parser = _REPLY_PARSERS.get(payload[0])
    if parser is None:
        raise VescProtocolError(f"unexpected reply id {payload[0]}")
    return payload[0], parser(payload)


# --- F1TENTH conversions (vesc_ackermann / vesc_to_odom) ---
def speed_to_erpm(speed: float, gain: float = 4614.0, offset: float = 0.0) -> float:
    return gain * speed + offset


def erpm_to_speed(erpm: float, gain: float = 4614.0, offset: float = 0.0, sign: float = 1.0,
                  deadband: float = 0.05) -> float:
    """Wheel speed m/s from electrical RPM; ``sign`` follows the motor wiring; |v| below the
    dead band reads 0 (the stock odometry's rule)."""
    v = sign * (erpm - offset) / gain
    return 0.0 if abs(v) < deadband else v


def steering_to_servo(steering: float, gain: float = -1.2135, offset: float = 0.5304) -> float:
    return gain * steering + offset


def servo_to_steering(servo: float, gain: float = -1.2135, offset: float = 0.5304) -> float:
    return (servo - offset) / gain


# --- serial transport ---
class VescSerial:
    """The VESC on a serial port. A reader thread (reads with a timeout, never a busy wait)
    decodes replies and keeps the latest of each kind with its arrival time; ``send`` is
    serialised by a lock and has a write timeout. A lost port calls ``on_error`` once with a
    DeviceLost and makes every later ``send`` raise it."""

    def __init__(self, port: str, baud: int = 115200, read_timeout: float = 0.01,
                 write_timeout: float = 0.05, on_error=None):
        import serial  # pyserial, only needed for the real car
        self._serial_mod = serial
        self.port, self.write_timeout = port, write_timeout
        try:
            self.ser = serial.Serial(port, baud, timeout=read_timeout,
                                     write_timeout=write_timeout)
        except (serial.SerialException, OSError, ValueError) as e:
            why = os.strerror(e.errno) if isinstance(getattr(e, "errno", None), int) else e
            raise RealCarUnavailable(f"cannot open the VESC serial port {port!r} ({why}); set "
                                     f"--real-car.port (a dry run without the car: python -m "
                                     f"hardware.emulate)") from None
        self.decoder = FrameDecoder()
        self.malformed = 0  # frames with a good CRC but a payload we cannot parse
        self.error: DeviceLost | None = None
        self.on_error = on_error
        self._write_lock = threading.Lock()
        self._cond = threading.Condition()
        self._latest: dict[int, tuple[object, float, int]] = {}  # id -> (reply, t, seq)
        self._seq = 0
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._read_loop, name="vesc-reader", daemon=True)
        self._thread.start()

    def send(self, data: bytes) -> None:
        if self.error is not None:  # a fresh exception: re-raising the stored one would grow
            raise DeviceLost(str(self.error)) from None  # its traceback on every brake
        try:
            with self._write_lock:
                self._write(data)
        except (self._serial_mod.SerialTimeoutException, TimeoutError):
            self._fail(DeviceLost(f"VESC on {self.port}: write timed out after "
                                  f"{self.write_timeout} s (device gone?)"))
            raise DeviceLost(str(self.error)) from None
        except (self._serial_mod.SerialException, OSError, TypeError, AttributeError) as e:
            self._fail(DeviceLost(f"VESC on {self.port} lost: {e}"))
            raise DeviceLost(str(self.error)) from None

    def _write(self, data: bytes) -> None:
        """Write all of ``data``; time out only while the port refuses bytes. (pyserial's own
        timeout counts wall time, even after the bytes went out: a thread descheduled for
        50 ms on a loaded machine got a false 'write timed out'.)"""
        fd = getattr(self.ser, "fd", None)
        if fd is None:  # not a POSIX port
            self.ser.write(data)
            return
        view, deadline = memoryview(data), None
        while view:
            try:
                n = os.write(fd, view)  # pyserial opens the port O_NONBLOCK
            except BlockingIOError:
                n = 0
            if n:
                view = view[n:]
                continue
            now = time.monotonic()
            deadline = deadline or now + self.write_timeout
            if now >= deadline or not select.select([], [fd], [], deadline - now)[1]:
                raise TimeoutError  # the kernel's buffer stayed full: nobody reads
    def latest(self, reply_id: int):
        """(reply, arrival time.monotonic(), seq) of the newest reply of that id, or None."""
        with self._cond:
            return self._latest.get(reply_id)

    @property
    def seq(self) -> int:
        with self._cond:
            return self._seq

    def wait(self, reply_ids, after_seq: int, timeout: float) -> bool:
        """Wait until every id in ``reply_ids`` has a reply newer than ``after_seq``."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                if self.error is not None:
                    return False
                if all(r in self._latest and self._latest[r][2] > after_seq for r in reply_ids):
                    return True
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)

    def request(self, data: bytes, reply_id: int, timeout: float):
        """Send a request and wait for its reply; the reply or None on timeout."""
        seq = self.seq
        self.send(data)
        if self.wait((reply_id,), seq, timeout):
            return self.latest(reply_id)[0]
        return None

    def close(self) -> None:
        self._closing.set()
        self._thread.join(timeout=1.0)
        try:
            self.ser.close()
        except Exception:  # closing a port that is already gone
            pass

    def _fail(self, err: DeviceLost) -> None:
        first = self.error is None
        if first:
            self.error = err
        with self._cond:
            self._cond.notify_all()
        if first and self.on_error is not None and not self._closing.is_set():
            self.on_error(err)

    def _read_loop(self) -> None:
        ser = self.ser
        while not self._closing.is_set():
            try:
                data = ser.read(ser.in_waiting or 1)  # blocks at most read_timeout
            except (self._serial_mod.SerialException, OSError, TypeError, AttributeError) as e:
                if not self._closing.is_set():
                    self._fail(DeviceLost(f"VESC on {self.port} lost: {e}"))
                return
            payloads = self.decoder.feed(data) if data else (
                self.decoder.flush() if self.decoder.buf else [])
            for p in payloads:
                try:
                    rid, reply = parse_reply(p)
                except VescProtocolError:
                    self.malformed += 1
                    continue
                with self._cond:
                    self._seq += 1
                    self._latest[rid] = (reply, time.monotonic(), self._seq)
                    self._cond.notify_all()

