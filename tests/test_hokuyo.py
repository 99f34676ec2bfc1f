"""SCIP 2.0 codec against the spec's examples, reply framing under arbitrary TCP splits, and
the TCP client against the emulated UST-20LX (PP/BM/MD/QT, checksums, reconnects)."""
import socket
import threading
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import envs
from hardware import DeviceLost, RealCarUnavailable, hokuyo
from hardware.emulate import EmulatedCar, UstEmulator

FAST = settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def test_spec_examples():
    assert hokuyo.checksum(b"00") == ord("P")
    assert hokuyo.checksum(b"99") == ord("b")
    assert hokuyo.decode(b"CB") == 1234
    assert hokuyo.decode(b"1Dh") == 5432
    assert hokuyo.encode(1234, 2) == b"CB" and hokuyo.encode(5432, 3) == b"1Dh"
    assert list(hokuyo.decode_array(b"1DhCB0", 3)) == [5432, 1234 << 6]
    with pytest.raises(hokuyo.ScipError):
        hokuyo.decode(b"\x20")


@given(st.lists(st.integers(0, (1 << 18) - 1), max_size=50))
def test_encode_decode_round_trip(values):
    assert list(hokuyo.decode_array(hokuyo.encode_array(np.array(values, dtype=np.int64)))) \
        == values
    for v in values[:5]:
        assert hokuyo.decode(hokuyo.encode(v, 3)) == v


def test_info_line_checksum_excludes_semicolon():
    kv = b"DMAX:60000"
    line = kv + b";" + bytes((hokuyo.checksum(kv),))
    block = b"PP\n00P\n" + line + b"\n\n"
    assert hokuyo.parse_params(hokuyo.parse_reply(block)) == {"DMAX": "60000"}
    bad = kv + b";" + bytes((hokuyo.checksum(kv + b";"),))
    with pytest.raises(hokuyo.ScipError):
        hokuyo.parse_params(hokuyo.parse_reply(b"PP\n00P\n" + bad + b"\n\n"))


def _scan_block(n=1081, seed=0):
    rng = np.random.default_rng(seed)
    mm = rng.integers(0, 30000, n)
    return mm, hokuyo.encode_scan(b"MD0000108001000", mm, 0xABCDEF)


def test_scan_layout_and_decoding():
    mm, block = _scan_block()
    lines = block.split(b"\n")
    assert lines[1] == b"99b" and len(lines[2]) == 5  # status, timestamp + checksum
    data = lines[3:-2]
    assert len(data) == 51 and all(len(x) == 65 for x in data[:-1])  # 3243 chars in 64s
    assert sum(len(x) - 1 for x in data) == 3243
    scan = hokuyo.parse_scan(hokuyo.parse_reply(block))
    assert scan.timestamp == 0xABCDEF and np.array_equal(scan.ranges_mm, mm)


def test_scan_checksum_corruption_is_detected():
    _, block = _scan_block()
    k = block.index(b"\n", block.index(b"\n", 20) + 1) + 5  # inside the first data line
    bad = block[:k] + (b"0" if block[k:k + 1] != b"0" else b"1") + block[k + 1:]
    with pytest.raises(hokuyo.ScipError):
        hokuyo.parse_scan(hokuyo.parse_reply(bad))


def test_error_codes_are_no_return():
    r = hokuyo.to_metres(np.array([0, 1, 19, 20, 1500, 60000, 65533]), 20, 60000)
    assert np.isnan(r[[0, 1, 2, 6]]).all() and list(r[3:6]) == [0.02, 1.5, 60.0]


@FAST
@given(st.lists(st.integers(1, 700), min_size=0, max_size=40))
def test_two_scans_split_across_arbitrary_reads(cuts):
    mm1, b1 = _scan_block(seed=1)
    mm2, b2 = _scan_block(seed=2)
    stream = b"MD0000108001000\n00P\n\n" + b1 + b2
    framer, blocks, i = hokuyo.ReplyFramer(), [], 0
    for c in cuts:
        blocks += framer.feed(stream[i:i + c])
        i += c
    blocks += framer.feed(stream[i:])
    assert len(blocks) == 3 and not framer.buf
    assert hokuyo.parse_reply(blocks[0]).status == b"00"
    assert np.array_equal(hokuyo.parse_scan(hokuyo.parse_reply(blocks[1])).ranges_mm, mm1)
    assert np.array_equal(hokuyo.parse_scan(hokuyo.parse_reply(blocks[2])).ranges_mm, mm2)


@FAST
@given(st.binary(max_size=300))
def test_parsers_raise_only_scip_error(data):
    for block in (data, data + b"\n\n", b"MD\n99b\n" + data + b"\n\n"):
        try:
            reply = hokuyo.parse_reply(block)
            hokuyo.parse_scan(reply)
            hokuyo.parse_params(reply)
        except hokuyo.ScipError:
            pass


@pytest.fixture
def ust():
    car = EmulatedCar(seed=0)
    emu = UstEmulator(car, chunk=0)
    yield emu
    emu.kill()
    car.close()


def test_client_streams_scans_and_quits(ust):
    client = hokuyo.HokuyoClient("127.0.0.1", ust.port).connect()
    assert client.params["DMAX"] == "60000" and client.dmin == 20
    seq0 = client.latest()[2] if client.latest() else 0
    time.sleep(0.5)
    scan, t, seq = client.latest()
    assert scan.shape == (1081,) and time.monotonic() - t < 0.1
    assert 15 <= seq - seq0 <= 25  # 40 Hz
    wall = envs.EnvConfig().wall_radius  # the car starts mid-way between centre and wall
    assert np.nanmin(scan) > 0.4 * wall and np.nanmax(scan) < 2 * wall  # inside the wall
    client.close()
    time.sleep(0.05)
    assert list(ust.commands)[:4] == [b"QT", b"PP", b"BM", b"MD0000108001000"]
    assert list(ust.commands)[-1] == b"QT"


def test_client_with_replies_split_into_tiny_tcp_pieces():
    car = EmulatedCar(seed=0)
    emu = UstEmulator(car, chunk=7, seed=3)  # every reply sent in pieces of 1..7 bytes
    try:
        client = hokuyo.HokuyoClient("127.0.0.1", emu.port).connect()
        assert client.wait_scan(0, 1.0) and client.wait_scan(client.latest()[2], 1.0)
        assert client.errors == 0 and client.latest()[0].shape == (1081,)
        client.close()
    finally:
        emu.kill()
        car.close()


def test_client_reconnects_after_repeated_checksum_errors(ust):
    drops = []
    client = hokuyo.HokuyoClient("127.0.0.1", ust.port, max_errors=3,
                                 on_drop=drops.append).connect()
    assert client.wait_scan(0, 1.0)
    ust.corrupt_next = 3
    deadline = time.monotonic() + 2.0
    while client.reconnections == 0 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert client.reconnections == 1 and client.errors >= 3
    assert drops == ["3 bad replies in a row"]
    seq = client.latest()[2]
    assert client.wait_scan(seq, 1.0) and client.error is None  # streaming again
    client.close()


def test_client_reports_a_lost_sensor(ust):
    lost = threading.Event()
    client = hokuyo.HokuyoClient("127.0.0.1", ust.port, on_error=lambda e: lost.set())
    client.connect()
    ust.kill()
    assert lost.wait(2.0) and isinstance(client.error, DeviceLost)
    client.close()


def test_client_refuses_no_sensor_and_a_silent_one():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(RealCarUnavailable, match="no UST-20LX"):
        hokuyo.HokuyoClient("127.0.0.1", port, timeout=0.3).connect()
    with socket.socket() as srv:  # accepts but never answers: a timeout, not a hang
        srv.bind(("127.0.0.1", 0))
        srv.listen(1)
        t = time.monotonic()
        with pytest.raises(RealCarUnavailable, match="no reply to QT"):
            hokuyo.HokuyoClient("127.0.0.1", srv.getsockname()[1], timeout=0.3).connect()
        assert time.monotonic() - t < 1.5


class Session:
    """A bare SCIP client on one connection: raw reply blocks, for byte-exact checks."""

    def __init__(self, port):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=2.0)
        self.framer, self.blocks = hokuyo.ReplyFramer(), []

    def ask(self, line: bytes, replies: int = 1) -> list[bytes]:
        self.sock.sendall(line + b"\n")
        return self.read(replies)

    def read(self, replies: int, timeout: float = 5.0) -> list[bytes]:
        deadline = time.monotonic() + timeout
        while len(self.blocks) < replies:
            self.sock.settimeout(max(0.01, deadline - time.monotonic()))
            data = self.sock.recv(65536)
            assert data, "connection closed"
            self.blocks += self.framer.feed(data)
        out, self.blocks = self.blocks[:replies], self.blocks[replies:]
        return out

    def idle(self, seconds: float) -> bytes:
        """Whatever arrives within ``seconds`` (nothing, when the sensor is quiet)."""
        self.sock.settimeout(seconds)
        try:
            return self.sock.recv(65536)
        except socket.timeout:
            return b""


@pytest.fixture
def still():
    """The emulated UST over a car that stands still without LiDAR noise: a fixed scan."""
    from envs.config import EnvConfig
    car = EmulatedCar(EnvConfig(lidar_noise=0.0), seed=0)
    emu = UstEmulator(car)
    yield emu, Session(emu.port)
    emu.kill()
    car.close()


# status line checksums, by hand: (sum of the two chars & 0x3F) + 0x30
#   "00" 0x60 -> 'P', "01" -> 'Q', "02" -> 'R', "03" -> 'S', "04" -> 'T', "05" -> 'U',
#   "06" -> 'V', "07" -> 'W', "10" 0x61 -> 'Q', "0D" 0x74 -> 'd', "0E" 0x75 -> 'e',
#   "0G" 0x77 -> 'g', "0H" 0x78 -> 'h', "99" 0x72 -> 'b'


def test_info_commands_and_unknown_ones(still):
    emu, s = still
    vv, ii, pp = s.ask(b"VV"), s.ask(b"II;t1"), s.ask(b"PP")
    assert hokuyo.parse_params(hokuyo.parse_reply(vv[0]))["PROT"] == "SCIP 2.0"
    ii = hokuyo.parse_reply(ii[0])
    assert ii.echo == b"II;t1" and hokuyo.parse_params(ii)["LASR"] == "OFF"
    assert hokuyo.parse_params(hokuyo.parse_reply(pp[0]))["AMAX"] == "1080"
    assert s.ask(b"XY") == [b"XY\n0Ee\n\n"]
    assert s.ask(b"GD00001080") == [b"GD00001080\n0Hh\n\n"]  # too short
    assert s.ask(b"BM;" + b"x" * 17) == [b"BM;" + b"x" * 17 + b"\n0Gg\n\n"]  # tag too long


def test_laser_state_sleep_and_wake(still):
    emu, s = still
    assert s.ask(b"%ST") == [b"%ST\n00P\n000@\n\n"]  # standby ("000": 0x90 & 0x3F + 0x30 -> '@')
    assert s.ask(b"BM") == [b"BM\n00P\n\n"]
    assert s.ask(b"BM") == [b"BM\n02R\n\n"]  # already on
    assert s.ask(b"%ST") == [b"%ST\n00P\n003C\n\n"]  # single scan state (0x93 -> 'C')
    assert s.ask(b"%SL") == [b"%SL\n00P\n\n"]
    assert s.ask(b"%ST") == [b"%ST\n00P\n005E\n\n"]  # sleep
    assert s.ask(b"GD0000108001") == [b"GD0000108001\n10Q\n\n"]  # asleep: laser off
    assert s.ask(b"BM") == [b"BM\n00P\n\n"]  # wakes it
    assert s.ask(b"QT") == [b"QT\n00P\n\n"]
    assert s.ask(b"%ST") == [b"%ST\n00P\n000@\n\n"]


def test_time_sync_follows_the_adjust_mode(still):
    emu, s = still
    assert s.ask(b"TM1") == [b"TM1\n04T\n\n"]  # not in adjust mode
    assert s.ask(b"TM2") == [b"TM2\n03S\n\n"]  # already off
    assert s.ask(b"TM7") == [b"TM7\n01Q\n\n"]  # invalid control code
    assert s.ask(b"BM") == [b"BM\n00P\n\n"]
    assert s.ask(b"TM0") == [b"TM0\n00P\n\n"]
    assert s.ask(b"TM0") == [b"TM0\n02R\n\n"]  # already on
    assert s.ask(b"GD0000108001") == [b"GD0000108001\n10Q\n\n"]  # only TM & co. served
    assert s.ask(b"%ST") == [b"%ST\n00P\n002B\n\n"]  # time adjustment state
    t = time.monotonic()
    (tm1,) = s.ask(b"TM1;sync")
    lines = tm1.split(b"\n")
    assert lines[:2] == [b"TM1;sync", b"00P"] and tm1.endswith(b"\n\n") and len(lines) == 5
    stamp = hokuyo.decode(hokuyo.strip_checksum(lines[2]))  # 4 chars + checksum
    assert len(lines[2]) == 5
    assert abs(stamp - 1000 * (t - emu.t0)) < 200  # the sensor's ms timer
    assert s.ask(b"TM2") == [b"TM2\n00P\n\n"]
    assert s.ask(b"GD0000108001") == [b"GD0000108001\n10Q\n\n"]  # TM0 put the laser off
    assert s.ask(b"RS") == [b"RS\n00P\n\n"]  # RS: the timer restarts at 0
    s.ask(b"TM0")
    (tm1,) = s.ask(b"TM1")
    assert hokuyo.decode(hokuyo.strip_checksum(tm1.split(b"\n")[2])) < 200
    s.ask(b"TM2")


def test_single_scans_take_steps_clusters_and_intensities(still):
    emu, s = still
    assert s.ask(b"GD0000108001") == [b"GD0000108001\n10Q\n\n"]  # laser off: refused
    s.ask(b"BM")
    full = hokuyo.parse_scan(hokuyo.parse_reply(s.ask(b"GD0000108001")[0])).ranges_mm
    wall_mm = 1000 * envs.EnvConfig().wall_radius  # the car starts mid-way to the wall
    assert full.shape == (1081,) and 0.4 * wall_mm < full.min() and full.max() < 2 * wall_mm
    (part,) = s.ask(b"GD0100020001;tag")
    reply = hokuyo.parse_reply(part)
    assert reply.echo == b"GD0100020001;tag" and reply.status == b"00"
    assert np.array_equal(hokuyo.parse_scan(reply).ranges_mm, full[100:201])  # 101 steps
    # cluster count 3: 34 values (the last group holds 2 steps), each its group's minimum
    merged = hokuyo.parse_scan(hokuyo.parse_reply(s.ask(b"GD0100020003")[0])).ranges_mm
    assert len(merged) == 34 and merged[0] == full[100:103].min()
    assert merged[-1] == full[199:201].min()
    assert np.array_equal(merged, [full[k:min(k + 3, 201)].min() for k in range(100, 201, 3)])
    # GE: distance and intensity interleaved, 3 chars each
    ge = hokuyo.parse_scan(hokuyo.parse_reply(s.ask(b"GE0100020001")[0])).ranges_mm
    assert len(ge) == 2 * 101 and np.array_equal(ge[0::2], full[100:201])
    assert (ge[1::2] > 0).all()
    assert s.ask(b"GD0000200001") == [b"GD0000200001\n04T\n\n"]  # end step out of range
    assert s.ask(b"GD0200010001") == [b"GD0200010001\n05U\n\n"]  # end before start
    assert s.ask(b"GD00001080011") == [b"GD00001080011\n0Dd\n\n"]  # too long
    assert s.ask(b"GDx200010001") == [b"GDx200010001\n01Q\n\n"]  # start not numeric
    assert s.ask(b"GD00000100x1") == [b"GD00000100x1\n03S\n\n"]  # cluster not numeric


def test_md_counts_down_skips_scans_and_stops(still):
    emu, s = still
    # 3 scans of steps 540-542, every third scan (skip interval 2)
    assert s.ask(b"MD0540054201203;c") == [b"MD0540054201203;c\n00P\n\n"]
    scans = s.read(3)
    echoes = [hokuyo.parse_reply(b).echo for b in scans]
    assert echoes == [b"MD0540054201202;c", b"MD0540054201201;c", b"MD0540054201200;c"]
    parsed = [hokuyo.parse_scan(hokuyo.parse_reply(b)) for b in scans]
    assert all(len(p.ranges_mm) == 3 for p in parsed)
    stamps = np.diff([p.timestamp for p in parsed])
    assert np.all(np.abs(stamps - 75) <= 1), stamps  # taken 3 x 25 ms apart
    assert s.idle(0.3) == b""  # and then it stops
    assert s.ask(b"%ST") == [b"%ST\n00P\n000@\n\n"]  # laser off, standby
    # ME streams distances and intensities; QT stops an endless stream
    assert s.ask(b"ME0000001001000")[0] == b"ME0000001001000\n00P\n\n"
    (me,) = s.read(1)
    assert hokuyo.parse_reply(me).echo == b"ME0000001001000"  # 00: endless, stays 00
    assert len(hokuyo.parse_scan(hokuyo.parse_reply(me)).ranges_mm) == 2 * 11
    s.sock.sendall(b"QT\n")
    deadline = time.monotonic() + 5
    while True:  # scans already on their way, then the QT reply
        (b,) = s.read(1)
        if b.startswith(b"QT"):
            break
        assert time.monotonic() < deadline
    assert b == b"QT\n00P\n\n" and s.idle(0.2) == b""
    assert s.ask(b"MD0000200001000") == [b"MD0000200001000\n04T\n\n"]
    assert s.ask(b"MD00001080010x0") == [b"MD00001080010x0\n07W\n\n"]  # count
    assert s.ask(b"MD0000108001x00") == [b"MD0000108001x00\n06V\n\n"]  # interval
