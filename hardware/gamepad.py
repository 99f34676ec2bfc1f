"""A gamepad on the Linux joystick interface (/dev/input/js*): the event codec (pure functions)
and a reader thread.

The kernel sends one 8-byte ``struct js_event`` per change, in the machine's byte order:
u32 time (ms), s16 value, u8 type, u8 number. Type 0x01 is a button (value 1 pressed, 0
released), 0x02 an axis (-32767..32767; on most pads stick up and stick left are negative);
0x80 is or-ed in for the synthetic events that report every button and axis once on open.
Anything that yields that byte stream will do: tests and the emulator use a pseudo-terminal.
"""
from __future__ import annotations

import errno
import os
import select
import struct
import threading

from . import DeviceLost, RealCarUnavailable

EVENT = struct.Struct("=IhBB")  # time ms, value, type, number
BUTTON, AXIS, INIT = 0x01, 0x02, 0x80
AXIS_MAX = 32767


def encode_event(time_ms: int, value: int, kind: int, number: int) -> bytes:
    return EVENT.pack(time_ms & 0xFFFFFFFF, value, kind, number)


def decode_events(data: bytes) -> tuple[list[tuple[int, int, int, int]], bytes]:
    """Whole events in ``data`` as (time ms, value, type without INIT, number), and the bytes
    of an incomplete event left over."""
    n = len(data) - len(data) % EVENT.size
    events = [(t, v, kind & ~INIT, num) for t, v, kind, num in EVENT.iter_unpack(data[:n])]
    return events, data[n:]


class Gamepad:
    """The newest state of every button and axis, read by a thread. ``on_change(kind, number,
    value)`` is called from that thread after each event; ``on_error(DeviceLost)`` once, when
    the device goes away (unplugged, out of range, its stream closed)."""

    def __init__(self, path: str, on_change=None, on_error=None):
        self.path, self.on_change, self.on_error = path, on_change, on_error
        self.buttons: dict[int, int] = {}
        self.axes: dict[int, int] = {}
        self.events = 0
        self.error: DeviceLost | None = None
        self._fd: int | None = None
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None

    def connect(self) -> "Gamepad":
        try:
            # O_NOCTTY: a pty must not become our controlling terminal (its close would SIGHUP us)
            self._fd = os.open(self.path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY)
        except OSError as e:
            raise RealCarUnavailable(f"cannot open the gamepad {self.path} "
                                     f"({e.strerror})") from None
        self._thread = threading.Thread(target=self._read_loop, name="gamepad-reader",
                                        daemon=True)
        self._thread.start()
        return self

    def button(self, number: int) -> bool:
        return self.buttons.get(number, 0) != 0

    def axis(self, number: int) -> float:
        """-1..1 (0 until the axis reported)."""
        return max(-1.0, min(1.0, self.axes.get(number, 0) / AXIS_MAX))

    def _read_loop(self) -> None:
        rest = b""
        while not self._closing.is_set():
            try:
                ready, _, _ = select.select([self._fd], [], [], 0.05)
                if not ready:
                    continue
                data = os.read(self._fd, 4096)
            except BlockingIOError:
                continue
            except OSError as e:  # ENODEV: unplugged; EIO: a pty whose other side closed
                if self._closing.is_set():
                    return
                self._lost(os.strerror(e.errno or errno.EIO))
                return
            if not data:
                self._lost("its event stream closed")
                return
            events, rest = decode_events(rest + data)
            for _, value, kind, number in events:
                if kind not in (BUTTON, AXIS):
                    continue
                (self.buttons if kind == BUTTON else self.axes)[number] = value
                self.events += 1
                if self.on_change is not None:
                    self.on_change(kind, number, value)

    def _lost(self, why: str) -> None:
        self.error = DeviceLost(f"the gamepad {self.path} is gone ({why})")
        self.buttons.clear()  # nothing held any more
        self.axes.clear()
        if self.on_error is not None:
            self.on_error(self.error)

    def close(self) -> None:
        self._closing.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        if self._fd is not None:
            try:
                os.close(self._fd)
            except OSError:
                pass
            self._fd = None
