"""Hokuyo UST-20LX over SCIP 2.0: the byte codec (pure functions, no I/O) and a TCP client.

A reply is: echo line, status line (2 chars + checksum), data lines (each + checksum), then an
empty line, so every reply ends in LF LF. Checksum char = (sum of the line's bytes & 0x3F) +
0x30. Values are 6-bit characters (char - 0x30) concatenated big-endian: 3 chars per distance
in mm, 4 per timestamp. Data blocks are cut into 64-char lines; values straddle lines.
"""
from __future__ import annotations

import math
import socket
import threading
import time
from dataclasses import dataclass

import numpy as np

from . import DeviceLost, RealCarUnavailable

DEFAULT_HOST, DEFAULT_PORT = "192.168.0.10", 10940
LINE_CHARS = 64
STAMP_WRAP = 1 << 24   # the sensor's ms counter is 24 bits (wraps after 4.66 h)
CLOCK_DRIFT = 1e-3     # s/s: how fast the sensor-to-host clock offset may grow (1000 ppm)


class ScipError(ValueError):
    """A reply that does not follow SCIP 2.0 (bad checksum, bad framing, bad characters)."""


# --- codec ---
def checksum(line: bytes) -> int:
    """The checksum character of a line (as a byte value): checksum(b"00") == ord("P")."""
    return (sum(line) & 0x3F) + 0x30


def decode(chars: bytes) -> int:
    """6-bit character decoding: decode(b"CB") == 1234, decode(b"1Dh") == 5432."""
    value = 0
    for c in chars:
        if not 0x30 <= c <= 0x6F:
            raise ScipError(f"character {c!r} outside the SCIP range 0x30..0x6F")
        value = (value << 6) | (c - 0x30)
    return value


def encode(value: int, width: int) -> bytes:
    if not 0 <= value < 1 << (6 * width):
        raise ScipError(f"{value} does not fit in {width} SCIP characters")
    return bytes(((value >> (6 * (width - 1 - k))) & 0x3F) + 0x30 for k in range(width))


def decode_array(data: bytes, width: int = 3) -> np.ndarray:
    """Decode a joined data block (checksums stripped) of ``width``-char values, vectorised."""
    if len(data) % width:
        raise ScipError(f"data block of {len(data)} chars is not a multiple of {width}")
    a = np.frombuffer(data, dtype=np.uint8).astype(np.int64) - 0x30
    if a.size and (a.min() < 0 or a.max() > 0x3F):
        raise ScipError("data block holds characters outside the SCIP range 0x30..0x6F")
    a = a.reshape(-1, width)
    out = np.zeros(len(a), dtype=np.int64)
    for k in range(width):
        out = (out << 6) | a[:, k]
    return out


def encode_array(values: np.ndarray, width: int = 3) -> bytes:
    v = np.asarray(values, dtype=np.int64)
    if v.size and (v.min() < 0 or v.max() >= 1 << (6 * width)):
        raise ScipError(f"values do not fit in {width} SCIP characters")
    chars = np.stack([((v >> (6 * (width - 1 - k))) & 0x3F) + 0x30 for k in range(width)], 1)
    return chars.astype(np.uint8).tobytes()


def data_line(data: bytes) -> bytes:
    """A data/status line with its checksum and LF."""
    return data + bytes((checksum(data),)) + b"\n"


def block_lines(data: bytes, width: int = LINE_CHARS) -> bytes:
    """A data block cut into 64-char lines, each with checksum and LF."""
    return b"".join(data_line(data[i:i + width]) for i in range(0, len(data), width))


def strip_checksum(line: bytes, info: bool = False) -> bytes:
    """Verify and remove a line's checksum char. ``info``: a ``KEY:VALUE;S`` line (VV/PP/II)
    whose sum excludes the ';'."""
    if len(line) < 2:
        raise ScipError(f"line {line!r} is too short to carry a checksum")
    body, got = line[:-1], line[-1]
    summed = body[:-1] if info and body.endswith(b";") else body
    if checksum(summed) != got:
        raise ScipError(f"checksum mismatch on line {line[:20]!r}")
    return body[:-1] if info and body.endswith(b";") else body


@dataclass
class Reply:
    echo: bytes          # the command as echoed (tag included)
    status: bytes        # 2 chars, e.g. b"00", b"99"
    lines: list[bytes]   # remaining lines, checksums NOT yet stripped

    @property
    def command(self) -> bytes:
        return self.echo.split(b";", 1)[0][:2]


def parse_reply(block: bytes) -> Reply:
    """One reply block (through its LF LF) -> echo, verified status, raw data lines."""
    if not block.endswith(b"\n\n"):
        raise ScipError("a reply must end with an empty line (LF LF)")
    lines = block[:-2].split(b"\n")
    if len(lines) < 2:
        raise ScipError(f"reply {block[:30]!r} lacks a status line")
    status = lines[1]
    if len(status) == 3:
        status = strip_checksum(status)
    elif len(status) != 2:  # some firmwares send bare 2-char statuses for errors
        raise ScipError(f"bad status line {lines[1]!r}")
    return Reply(lines[0], status, lines[2:])


class ReplyFramer:
    """Splits a TCP byte stream into reply blocks at the LF LF boundary, keeping whatever
    follows a boundary for the next reply (no bytes lost between streamed scans)."""

    def __init__(self, max_buffer: int = 1 << 20):
        self.buf = bytearray()
        self.max_buffer = max_buffer

    def feed(self, data: bytes) -> list[bytes]:
        self.buf += data
        out = []
        while True:
            k = self.buf.find(b"\n\n")
            if k < 0:
                break
            out.append(bytes(self.buf[:k + 2]))
            del self.buf[:k + 2]
        if len(self.buf) > self.max_buffer:
            self.buf.clear()
            raise ScipError("no reply boundary in 1 MiB of data")
        return out


def parse_params(reply: Reply) -> dict[str, str]:
    """PP/VV/II info lines ``KEY:VALUE;S`` -> {KEY: VALUE} (checksums verified)."""
    out = {}
    for line in reply.lines:
        body = strip_checksum(line, info=True)
        key, sep, value = body.partition(b":")
        if not sep:
            raise ScipError(f"info line {line!r} lacks ':'")
        out[key.decode("ascii", "replace")] = value.decode("ascii", "replace")
    return out


@dataclass
class Scan:
    ranges_mm: np.ndarray  # int, one per step (error codes included)
    timestamp: int         # sensor ms counter (24 bit, wraps)


def parse_scan(reply: Reply, width: int = 3) -> Scan:
    """An MD/GD data reply: timestamp line then data lines (values straddle lines)."""
    if not reply.lines:
        raise ScipError("scan reply without a timestamp line")
    stamp = strip_checksum(reply.lines[0])
    if len(stamp) != 4:
        raise ScipError(f"timestamp line {reply.lines[0]!r} must hold 4 chars")
    data = b"".join(strip_checksum(line) for line in reply.lines[1:])
    return Scan(decode_array(data, width), decode(stamp))


def encode_scan(echo: bytes, ranges_mm: np.ndarray, timestamp: int,
                status: bytes = b"99") -> bytes:
    """A full MD/GD scan reply (the emulator's side)."""
    return (echo + b"\n" + data_line(status) + data_line(encode(timestamp & 0xFFFFFF, 4))
            + block_lines(encode_array(ranges_mm, 3)) + b"\n")


def md_command(start: int = 0, end: int = 1080, cluster: int = 1, interval: int = 0,
               count: int = 0) -> bytes:
    return f"MD{start:04d}{end:04d}{cluster:02d}{interval:01d}{count:02d}".encode()


def to_metres(ranges_mm: np.ndarray, dmin_mm: int, dmax_mm: int) -> np.ndarray:
    """mm -> m; error codes (0 .. below DMIN) and anything beyond DMAX -> NaN (no return)."""
    r = ranges_mm.astype(np.float64) / 1000.0
    r[(ranges_mm < dmin_mm) | (ranges_mm > dmax_mm)] = np.nan
    return r


# --- TCP client ---
class HokuyoClient:
    """UST-20LX over TCP: PP (read the real limits), BM, MD streaming in a reader thread,
    QT on close. Checksums are verified on every line; after ``max_errors`` bad replies in a
    row, or a broken connection, it calls ``on_drop`` and reconnects (``reconnects`` tries);
    if that fails it calls ``on_error`` with a DeviceLost. ``latest()`` gives the newest scan
    and when it was taken, on the host's clock.

    When a scan was taken comes from the sensor's own timestamp, not from when it was read:
    scans queued in the socket (a frozen process, a stalled reader) arrive late but carry their
    old stamps. The sensor clock maps to the host's by an offset (arrival - stamp) taken as the
    smallest seen (the least-delayed scan), allowed to grow by CLOCK_DRIFT for clock drift."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 timeout: float = 1.0, max_errors: int = 5, reconnects: int = 3,
                 on_error=None, on_drop=None):
        self.host, self.port, self.timeout = host, port, timeout
        self.max_errors, self.reconnects, self.on_error = max_errors, reconnects, on_error
        self.on_drop = on_drop  # called when the stream breaks, before reconnecting
        self.params: dict[str, str] = {}
        self.errors = 0            # bad replies seen in total
        self.reconnections = 0
        self.error: DeviceLost | None = None
        self.sock: socket.socket | None = None
        self._framer = ReplyFramer()
        self._cond = threading.Condition()
        self._scan: np.ndarray | None = None
        self._scan_t = -math.inf   # when the newest scan was taken (host clock)
        self._seq = 0
        self._clock = None         # (last raw stamp, unwrapped stamp s, offset s, arrival s)
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None

    # set up: connect, PP, BM, MD
    def connect(self) -> "HokuyoClient":
        try:
            self._open()
        except (OSError, ScipError) as e:
            self._close_socket()
            raise RealCarUnavailable(f"no UST-20LX LiDAR at {self.host}:{self.port}: {e}") from None
        self._thread = threading.Thread(target=self._read_loop, name="hokuyo-reader",
                                        daemon=True)
        self._thread.start()
        return self

    def _open(self) -> None:
        self.sock = socket.create_connection((self.host, self.port), timeout=self.timeout)
        self.sock.settimeout(self.timeout)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._framer = ReplyFramer()
        self._clock = None  # a (re)connected sensor may have restarted its clock
        self._command(b"QT")  # a previous session may have left it streaming
        pp = self._command(b"PP")
        self.params = parse_params(pp)
        try:
            self.dmin = int(self.params["DMIN"])
            self.dmax = int(self.params["DMAX"])
            amin, amax = int(self.params["AMIN"]), int(self.params["AMAX"])
            afrt, ares = int(self.params["AFRT"]), int(self.params["ARES"])
        except (KeyError, ValueError) as e:
            raise ScipError(f"PP reply lacks a usable field ({e}): {self.params}") from None
        if (amin, amax, afrt, ares) != (0, 1080, 540, 1440):
            raise ScipError(f"unexpected scan geometry AMIN {amin} AMAX {amax} AFRT {afrt} "
                            f"ARES {ares} (the UST-20LX has 0, 1080, 540, 1440)")
        self.steps = amax - amin + 1
        bm = self._command(b"BM")
        if bm.status not in (b"00", b"02"):
            raise ScipError(f"BM (laser on) refused with status {bm.status!r}")
        md = self._command(md_command(amin, amax))
        if md.status != b"00":
            raise ScipError(f"MD refused with status {md.status!r}")

    def _command(self, cmd: bytes, timeout: float | None = None) -> Reply:
        """Send a command and return its reply, skipping other replies (streamed scans)."""
        self.sock.sendall(cmd + b"\n")
        deadline = time.monotonic() + (timeout or self.timeout)
        pending: list[bytes] = []
        while True:
            for block in pending:
                try:
                    reply = parse_reply(block)
                except ScipError:
                    continue  # a corrupted streamed scan; the command's reply follows
                if reply.echo.split(b";", 1)[0] == cmd and reply.status != b"99":
                    return reply
            if time.monotonic() > deadline:
                raise ScipError(f"no reply to {cmd.decode()} within {timeout or self.timeout} s")
            try:
                data = self.sock.recv(65536)
            except socket.timeout:
                raise ScipError(f"no reply to {cmd.decode()} within {self.timeout} s") from None
            if not data:
                raise ConnectionError(f"connection closed while waiting for {cmd.decode()}")
            pending = self._framer.feed(data)

    # streaming
    def latest(self):
        """(ranges in m with NaN = no return, when taken (time.monotonic()), seq) or None."""
        with self._cond:
            if self._scan is None:
                return None
            return self._scan, self._scan_t, self._seq

    def wait_scan(self, after_seq: int, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._seq <= after_seq and self.error is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return self._seq > after_seq

    def wait_fresh(self, max_age: float, timeout: float) -> bool:
        """Wait until the newest scan was taken at most ``max_age`` s ago (after a pause: until
        the reader has drained the scans queued meanwhile and reached a live one)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while time.monotonic() - self._scan_t > max_age and self.error is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.025))
            return time.monotonic() - self._scan_t <= max_age

    def _taken(self, stamp: int, arrival: float) -> float:
        """The host time at which a scan of sensor timestamp ``stamp`` (ms) was taken."""
        if self._clock is None:
            unwrapped, offset = stamp / 1000.0, arrival - stamp / 1000.0
        else:
            raw, unwrapped, offset, last = self._clock
            unwrapped += ((stamp - raw) % STAMP_WRAP) / 1000.0
            offset = min(arrival - unwrapped, offset + CLOCK_DRIFT * (arrival - last))
        self._clock = (stamp, unwrapped, offset, arrival)
        return unwrapped + offset

    def _read_loop(self) -> None:
        bad = 0
        while not self._closing.is_set():
            try:
                data = self.sock.recv(65536)  # socket timeout: never blocks forever
                if not data:
                    raise ConnectionError("connection closed by the LiDAR")
            except socket.timeout:
                continue  # no scan within the timeout; staleness is judged by the car
            except OSError as e:
                if self._closing.is_set():
                    return
                if not self._reconnect(f"{type(e).__name__}: {e}"):
                    return
                bad = 0
                continue
            try:
                blocks = self._framer.feed(data)
            except ScipError:
                blocks, bad = [], bad + 1
            for block in blocks:
                try:
                    reply = parse_reply(block)
                    if reply.command != b"MD" or reply.status != b"99":
                        continue  # e.g. the reply to a QT, or a status report
                    scan = parse_scan(reply)
                    if len(scan.ranges_mm) != self.steps:
                        raise ScipError(f"scan of {len(scan.ranges_mm)} steps, expected "
                                        f"{self.steps}")
                except ScipError:
                    bad += 1
                    self.errors += 1
                    continue
                bad = 0
                ranges = to_metres(scan.ranges_mm, self.dmin, self.dmax)
                taken = self._taken(scan.timestamp, time.monotonic())
                with self._cond:
                    self._scan, self._scan_t = ranges, taken
                    self._seq += 1
                    self._cond.notify_all()
            if bad >= self.max_errors:
                if not self._reconnect(f"{bad} bad replies in a row"):
                    return
                bad = 0

    def _reconnect(self, why: str) -> bool:
        if self.on_drop is not None and not self._closing.is_set():
            self.on_drop(why)
        for attempt in range(self.reconnects):
            if self._closing.is_set():
                return False
            self._close_socket()
            try:
                self._open()
                self.reconnections += 1
                return True
            except (OSError, ScipError) as e:
                why = f"{why}; reconnect {attempt + 1}/{self.reconnects}: {e}"
                self._closing.wait(0.05)
        self._close_socket()
        err = DeviceLost(f"LiDAR at {self.host}:{self.port} lost ({why})")
        self.error = err
        with self._cond:
            self._cond.notify_all()
        if self.on_error is not None and not self._closing.is_set():
            self.on_error(err)
        return False

    def _close_socket(self) -> None:
        if self.sock is not None:
            try:
                self.sock.close()
            except OSError:
                pass
            self.sock = None

    def close(self) -> None:
        """QT (laser off, stop streaming), then disconnect."""
        self._closing.set()
        if self.sock is not None:
            try:
                self.sock.sendall(b"QT\n")
            except OSError:
                pass
            try:
                self.sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        if self._thread is not None:
            self._thread.join(timeout=2 * self.timeout)
        self._close_socket()
