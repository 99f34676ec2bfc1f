"""hardware/gamepad.py on a pseudo-terminal: the reader thread's state, callbacks, the event
kinds it keeps and drops, the axis scale, and a device that goes away."""
import os
import pty
import time
import tty

import pytest

from hardware import DeviceLost, RealCarUnavailable, gamepad
from hardware.gamepad import AXIS, BUTTON, INIT, Gamepad, encode_event


@pytest.fixture
def pad():
    master, slave = pty.openpty()
    tty.setraw(slave)  # bytes pass through unchanged
    changes, errors = [], []
    g = Gamepad(os.ttyname(slave), on_change=lambda *a: changes.append(a),
                on_error=errors.append).connect()
    yield g, master, changes, errors
    g.close()
    for fd in (master, slave):
        try:
            os.close(fd)
        except OSError:
            pass


def wait(cond, timeout=2.0):
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.005)


def test_buttons_axes_and_callbacks(pad):
    g, master, changes, errors = pad
    assert not g.button(5) and g.axis(1) == 0.0  # nothing reported yet
    os.write(master, encode_event(1, 1, BUTTON | INIT, 5) + encode_event(3, 7, 0x04, 9)
             + encode_event(2, -32767, AXIS, 1))  # a kind it does not know: dropped, not more
    wait(lambda: g.events == 2)
    assert g.button(5) and not g.button(4) and g.axis(1) == -1.0
    assert changes == [(BUTTON, 5, 1), (AXIS, 1, -32767)]
    # an event split across two reads still counts once; the axis scale and its clamp
    data = encode_event(4, 16384, AXIS, 3) + encode_event(5, -32768, AXIS, 2)
    os.write(master, data[:5])
    time.sleep(0.1)
    assert g.events == 2
    os.write(master, data[5:] + encode_event(6, 0, BUTTON, 5))
    wait(lambda: g.events == 5)
    assert g.axis(3) == pytest.approx(16384 / 32767) and g.axis(2) == -1.0
    assert not g.button(5) and g.buttons == {5: 0} and g.axes == {1: -32767, 3: 16384, 2: -32768}
    assert changes[-1] == (BUTTON, 5, 0) and errors == [] and g.error is None


def test_a_device_that_goes_away_is_lost_once_and_holds_nothing(pad):
    g, master, changes, errors = pad
    os.write(master, encode_event(1, 1, BUTTON, 5))
    wait(lambda: g.button(5))
    os.close(master)  # the pty's other side closes: the stream ends
    wait(lambda: g.error is not None)
    assert isinstance(g.error, DeviceLost) and errors == [g.error]
    assert str(g.error) == f"the gamepad {g.path} is gone (its event stream closed)"
    assert not g.button(5) and g.buttons == {} and g.axes == {}
    time.sleep(0.1)
    assert len(errors) == 1
    g.close()
    g.close()  # idempotent


def test_a_missing_device_is_a_clear_error(tmp_path):
    with pytest.raises(RealCarUnavailable, match=r"cannot open the gamepad .*js9 \("):
        Gamepad(str(tmp_path / "js9")).connect()


def test_the_event_codec_round_trips_the_time_and_sign():
    data = encode_event(2**32 + 5, -1, AXIS, 255)  # the time wraps at 32 bits
    assert gamepad.decode_events(data) == ([(5, -1, AXIS, 255)], b"")
    assert gamepad.decode_events(data[:7]) == ([], data[:7])


def test_a_read_error_is_lost_with_its_reason(pad):
    g, master, changes, errors = pad
    os.close(g._fd)  # the descriptor goes bad under the reader (as an unplugged device's read)
    wait(lambda: g.error is not None)
    assert str(g.error) == f"the gamepad {g.path} is gone (Bad file descriptor)"
    assert errors == [g.error]
    g.close()  # closing the bad descriptor again is no error


def test_the_reader_is_a_non_blocking_daemon_and_close_ends_it_at_once(pad):
    import fcntl
    g, master, changes, errors = pad
    assert fcntl.fcntl(g._fd, fcntl.F_GETFL) & os.O_NONBLOCK
    assert g._thread.daemon and g._thread.is_alive()
    fd, t0 = g._fd, time.monotonic()
    g.close()
    assert time.monotonic() - t0 < 0.5 and not g._thread.is_alive()  # within a select period
    assert g._fd is None
    with pytest.raises(OSError):
        os.fstat(fd)  # the device was closed
    Gamepad("/nonexistent").close()  # never connected: nothing to close, no error
