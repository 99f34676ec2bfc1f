"""SCIP 2.0 codec against the spec's examples, reply framing under arbitrary TCP splits, and
the TCP client against the emulated UST-20LX (PP/BM/MD/QT, checksums, reconnects)."""
import socket
import threading
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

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
    assert np.nanmin(scan) > 0.5 and np.nanmax(scan) < 2.5  # inside the 1.5 m wall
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


def test_emulator_answers_single_shot_and_info_commands(ust):
    with socket.create_connection(("127.0.0.1", ust.port), timeout=1.0) as s:
        framer, replies = hokuyo.ReplyFramer(), []
        s.sendall(b"VV\nII\nGD0000108001;tag7\n")
        while len(replies) < 3:
            replies += [hokuyo.parse_reply(b) for b in framer.feed(s.recv(65536))]
    vv, ii, gd = replies
    assert hokuyo.parse_params(vv)["PROT"] == "SCIP 2.0"
    assert hokuyo.parse_params(ii)["LASR"] == "OFF"
    assert gd.echo == b"GD0000108001;tag7" and gd.status == b"00"
    assert hokuyo.parse_scan(gd).ranges_mm.shape == (1081,)
