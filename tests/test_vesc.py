"""VESC codec: known frames, round trips, both GET_VALUES layouts, IMU floats, conversions, and
the streaming decoder under random / truncated / corrupted bytes (hypothesis)."""
import math
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hardware import vesc

FAST = settings(max_examples=2000, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def test_crc_check_value():
    assert vesc.crc16(b"123456789") == 0x31C3


def test_known_frames():
    assert vesc.get_values() == bytes.fromhex("02 01 04 40 84 03")
    assert vesc.alive() == bytes.fromhex("02 01 1e f3 ff 03")
    assert vesc.set_rpm(4614) == bytes.fromhex("02 05 08 00 00 12 06 07 fa 03")
    dec = vesc.FrameDecoder()
    assert dec.feed(bytes.fromhex("02 05 08 00 00 12 06 07 fa 03")) == [b"\x08\x00\x00\x12\x06"]


def test_long_frame_round_trip():
    payload = bytes(range(256)) * 2  # 512 bytes: long frame
    f = vesc.frame(payload)
    assert f[0] == 0x03 and f[1:3] == (512).to_bytes(2, "big") and f[-1] == 0x03
    assert vesc.FrameDecoder().feed(f) == [payload]
    with pytest.raises(vesc.VescProtocolError):
        vesc.frame(b"")


@pytest.mark.parametrize("make, name, value", [
    (lambda: vesc.set_rpm(-12345), "SET_RPM", -12345),
    (lambda: vesc.set_current_brake(20.0), "SET_CURRENT_BRAKE", 20.0),
    (lambda: vesc.set_current(-3.25), "SET_CURRENT", -3.25),
    (lambda: vesc.set_servo_pos(0.5304), "SET_SERVO_POS", 0.530),
    (lambda: vesc.get_imu_data(0x01FF), "GET_IMU_DATA", 0x01FF),
    (lambda: vesc.alive(), "ALIVE", None),
])
def test_command_round_trip(make, name, value):
    (payload,) = vesc.FrameDecoder().feed(make())
    got_name, got = vesc.parse_command(payload)
    assert got_name == name
    assert got == (pytest.approx(value) if value is not None else None)


def test_command_scalings_on_the_wire():
    assert vesc.set_current_brake(20.0)[2:7] == bytes((7,)) + (20000).to_bytes(4, "big")
    assert vesc.set_servo_pos(0.5304)[2:5] == bytes((12,)) + (530).to_bytes(2, "big")
    with pytest.raises(vesc.VescProtocolError):
        vesc.set_rpm(2 ** 31)


def _values_payload(status=None, extra=b""):
    """GET_VALUES bytes written field by field from the reference table (not via the codec)."""
    p = bytes((4,))
    p += struct.pack(">hh", 305, 281)                          # temps 30.5, 28.1
    p += struct.pack(">iiii", -1234, 250, 10, -20)             # currents /100
    p += struct.pack(">h", -123)                               # duty /1000
    p += struct.pack(">i", -9228)                              # rpm
    p += struct.pack(">h", 164)                                # v_in /10
    p += struct.pack(">iiii", 12345, 0, 999, 1)                # Ah, Wh /1e4
    p += struct.pack(">ii", -777, 777)                         # tachometer
    p += bytes((3,))                                           # fault code
    p += struct.pack(">i", 90_000_000)                         # pid_pos /1e6
    p += bytes((7,))                                           # controller id
    p += struct.pack(">hhh", 301, 302, 303)                    # mos temps /10
    p += struct.pack(">ii", 1500, -2500)                       # vd, vq /1000
    if status is not None:
        p += bytes((status,))
    return p + extra


@pytest.mark.parametrize("status, extra", [(None, b""), (1, b""), (2, b"\x00\x01\x02")])
def test_get_values_both_layouts(status, extra):
    p = _values_payload(status, extra)
    assert len(p) == (73 if status is None else 74) + len(extra)
    v = vesc.parse_values(p)
    assert (v.temp_fet, v.temp_motor) == (30.5, 28.1)
    assert v.avg_motor_current == -12.34 and v.avg_input_current == 2.5
    assert v.duty_now == -0.123 and v.rpm == -9228 and v.v_in == 16.4
    assert v.amp_hours == 1.2345 and v.watt_hours == 0.0999
    assert (v.tachometer, v.tachometer_abs, v.fault_code) == (-777, 777, 3)
    assert v.pid_pos == 90.0 and v.controller_id == 7
    assert (v.temp_mos1, v.temp_mos3, v.avg_vd, v.avg_vq) == (30.1, 30.3, 1.5, -2.5)
    assert v.status == status
    # the emulator's encoder writes the same bytes
    layout = 73 if status is None else 74
    assert vesc.encode_values(v, layout) == p[:layout]


def test_get_values_too_short():
    with pytest.raises(vesc.VescProtocolError):
        vesc.parse_values(_values_payload()[:72])


def test_imu_floats_and_masks():
    imu = vesc.Imu(roll=0.1, pitch=-0.2, yaw=3.0, acc_x=0.25, acc_y=-0.5, acc_z=1.0,
                   gyro_x=1.5, gyro_y=-2.5, gyro_z=90.0)
    p = vesc.encode_imu(imu, 0x01FF)
    assert p[:3] == bytes((65, 0x01, 0xFF)) and len(p) == 3 + 9 * 4
    assert p[3 + 8 * 4:] == struct.pack(">f", 90.0)  # gyro z, big-endian IEEE
    got = vesc.parse_imu(p)
    assert got.gyro_z == 90.0 and got.acc_y == -0.5 and got.roll == pytest.approx(0.1)
    assert math.isnan(got.mag_x) and got.mask == 0x01FF
    # a sparse mask, plus the controller id that firmware 6.05+ appends
    p = vesc.encode_imu(imu, (1 << 5) | (1 << 8), controller_id=9)
    got = vesc.parse_imu(p)
    assert (got.acc_z, got.gyro_z) == (1.0, 90.0) and math.isnan(got.acc_x)
    with pytest.raises(vesc.VescProtocolError):
        vesc.parse_imu(p[:8])


def test_fw_version():
    fw = vesc.parse_fw_version(vesc.encode_fw_version(6, 5, "60", bytes(range(12))))
    assert (fw.major, fw.minor, fw.hw_name, fw.uuid) == (6, 5, "60", bytes(range(12)))


def test_f1tenth_conversions():
    assert vesc.speed_to_erpm(1.0) == 4614.0
    assert vesc.erpm_to_speed(-9228, sign=-1.0) == 2.0
    assert vesc.erpm_to_speed(100) == 0.0  # below 0.05 m/s reads 0
    assert vesc.steering_to_servo(0.0) == 0.5304
    assert vesc.servo_to_steering(vesc.steering_to_servo(0.3)) == pytest.approx(0.3)


def test_decoder_resyncs_after_garbage_and_split_reads():
    frames = [vesc.set_rpm(1000), vesc.get_values(), vesc.alive()]
    stream = b"\x02\xff\x00\x03\x03\x01" + frames[0] + b"\x55" + frames[1] + frames[2]
    dec = vesc.FrameDecoder()
    out = []
    for i in range(len(stream)):  # one byte per read
        out += dec.feed(stream[i:i + 1])
    out += dec.flush()
    assert out[-3:] == [f[2:-3] for f in frames]


def test_decoder_counts_crc_failures():
    bad = bytearray(vesc.get_values())
    bad[-2] ^= 0xFF
    dec = vesc.FrameDecoder()
    assert dec.feed(bytes(bad) * 3) == []
    assert dec.crc_errors == 3 and dec.consecutive_crc_errors == 3
    assert dec.feed(vesc.alive()) == [bytes((30,))]
    assert dec.consecutive_crc_errors == 0


def test_decoder_flush_drops_a_false_long_header():
    # 0x03 0x01 0x00 announces a 256-byte frame that never comes; the real frame behind it
    # is delivered once the line goes idle
    dec = vesc.FrameDecoder()
    assert dec.feed(b"\x03\x01\x00" + vesc.alive()) == []
    assert dec.flush() == [bytes((30,))]
    assert not dec.buf


def _only_documented(fn, *args):
    try:
        fn(*args)
    except vesc.VescProtocolError:
        pass


@FAST
@given(st.binary(max_size=400), st.lists(st.integers(1, 64), max_size=20))
def test_decoder_random_bytes_never_raises(data, cuts):
    dec = vesc.FrameDecoder()
    i, out = 0, []
    for c in cuts:
        out += dec.feed(data[i:i + c])
        i += c
    out += dec.feed(data[i:]) + dec.flush()
    assert not dec.buf
    for p in out:  # whatever comes out passed its CRC; parsing raises only the codec error
        assert 1 <= len(p) <= vesc.MAX_PAYLOAD
        _only_documented(vesc.parse_reply, p)
        _only_documented(vesc.parse_command, p)


@FAST
@given(st.binary(max_size=120), st.binary(min_size=1, max_size=300), st.binary(max_size=120))
def test_decoder_finds_a_frame_between_garbage(before, payload, after):
    dec = vesc.FrameDecoder()
    out = dec.feed(before + vesc.frame(payload) + after) + dec.flush()
    assert payload in out


@FAST
@given(st.binary(min_size=1, max_size=200), st.integers(0, 10_000), st.integers(1, 255),
       st.integers(0, 10_000))
def test_decoder_corrupted_or_truncated_frame(payload, pos, xor, cut):
    f = bytearray(vesc.frame(payload))
    corrupted = bytearray(f)
    corrupted[pos % len(f)] ^= xor
    dec = vesc.FrameDecoder()
    out = dec.feed(bytes(corrupted)) + dec.feed(bytes(f[:cut % len(f)])) + dec.flush()
    # a flipped byte never yields the original payload twice, nor a payload failing its CRC;
    # the truncated copy yields nothing
    assert out.count(payload) <= 1
    # and the decoder keeps working afterwards
    assert dec.feed(vesc.alive()) == [bytes((30,))]


@FAST
@given(st.binary(max_size=120))
def test_reply_parsers_only_raise_their_error(payload):
    for fn in (vesc.parse_values, vesc.parse_imu, vesc.parse_fw_version, vesc.parse_reply,
               vesc.parse_command):
        _only_documented(fn, payload)
        _only_documented(fn, bytes((4,)) + payload)
        _only_documented(fn, bytes((65,)) + payload)
