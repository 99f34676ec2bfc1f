"""The codecs' checks one byte at a time: the VESC CRC over both of its bytes, the frame
boundaries, the SCIP character range and the status / line checksums. Every property test
names its decisive cases with @example, so no bug is found only at a lucky seed."""
import struct

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from hardware import hokuyo, vesc

GET_VALUES = bytes.fromhex("02 01 04 40 84 03")  # payload 04, CRC 0x4084, stop 03


# ------------------------------------------------------------------------------------ VESC
@pytest.mark.parametrize("index, name", [(3, "high"), (4, "low")])
def test_a_frame_with_one_wrong_crc_byte_is_rejected(index, name):
    bad = bytearray(GET_VALUES)
    bad[index] ^= 0x01
    dec = vesc.FrameDecoder()
    assert dec.feed(bytes(bad)) == [] and dec.flush() == [], name
    assert dec.crc_errors == 1 and dec.frames == 0
    assert dec.feed(GET_VALUES) == [b"\x04"] and dec.frames == 1  # the good one still passes


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=1, max_size=40), st.sampled_from([-3, -2]), st.integers(1, 255))
@example(b"\x04", -3, 0x01)   # the high CRC byte, lowest bit
@example(b"\x04", -3, 0x80)   # the high CRC byte, highest bit
@example(b"\x04", -2, 0x01)   # the low CRC byte
def test_any_change_to_either_crc_byte_is_rejected(payload, offset, xor):
    f = bytearray(vesc.frame(payload))
    f[offset] ^= xor
    dec = vesc.FrameDecoder()
    assert payload not in dec.feed(bytes(f)) + dec.flush()
    assert dec.crc_errors >= 1


def test_crc16_is_xmodem_big_endian_on_the_wire():
    assert vesc.crc16(b"") == 0 and vesc.crc16(b"\x04") == 0x4084
    f = vesc.frame(b"123456789")
    assert f[-3:] == bytes((0x31, 0xC3, 0x03))  # the check value 0x31C3, high byte first


@pytest.mark.parametrize("n, head", [(1, b"\x02\x01"), (255, b"\x02\xff"), (256, b"\x03\x01\x00"),
                                     (512, b"\x03\x02\x00")])
def test_short_and_long_frame_boundary(n, head):
    payload = bytes(range(256)) * 2
    f = vesc.frame(payload[:n])
    assert f[:len(head)] == head and len(f) == len(head) + n + 3
    assert vesc.FrameDecoder().feed(f) == [payload[:n]]


def test_frame_length_limits():
    assert len(vesc.frame(bytes(65535))) == 3 + 65535 + 3
    for n in (0, 65536):
        with pytest.raises(vesc.VescProtocolError, match="1..65535"):
            vesc.frame(bytes(n))
    # the decoder takes the firmware's limit, 512 bytes, and drops longer announced lengths
    dec = vesc.FrameDecoder()
    assert dec.feed(vesc.frame(bytes(513))) == [] and dec.flush() == []
    assert dec.frames == 0 and dec.crc_errors == 0
    assert vesc.FrameDecoder(max_payload=513).feed(vesc.frame(bytes(513))) == [bytes(513)]


def test_a_wrong_stop_byte_or_zero_length_is_not_a_frame():
    bad = bytearray(GET_VALUES)
    bad[-1] = 0x02
    dec = vesc.FrameDecoder()
    assert dec.feed(bytes(bad)) + dec.flush() == [] and dec.crc_errors == 0
    dec = vesc.FrameDecoder()
    assert dec.feed(b"\x02\x00\x00\x00\x03") + dec.flush() == [] and dec.dropped == 5


def test_decoder_waits_for_an_incomplete_frame_and_counts_what_it_drops():
    dec = vesc.FrameDecoder()
    assert dec.feed(b"\x55\x02") == [] and dec.dropped == 1 and bytes(dec.buf) == b"\x02"
    assert dec.feed(GET_VALUES[1:4]) == [] and len(dec.buf) == 4  # body incomplete: kept
    assert dec.feed(GET_VALUES[4:]) == [b"\x04"] and not dec.buf
    dec = vesc.FrameDecoder()
    assert dec.feed(b"\x03\x00") == [] and bytes(dec.buf) == b"\x03\x00"  # long header partial
    two = vesc.alive() + GET_VALUES
    assert vesc.FrameDecoder().feed(two) == [bytes((vesc.ALIVE,)), b"\x04"]


def test_command_payload_bytes():
    # ids and big-endian values as the firmware reads them
    assert vesc.set_current(-3.25)[2:7] == bytes((6,)) + struct.pack(">i", -3250)
    assert vesc.set_rpm(-0.6)[2:7] == bytes((8,)) + struct.pack(">i", -1)  # rounded, not cut
    assert vesc.get_imu_data(0x1234)[2:5] == bytes((65, 0x12, 0x34))
    assert vesc.fw_version() == vesc.frame(b"\x00")
    assert vesc.parse_command(vesc.frame(struct.pack(">Bi", 5, 12345))[2:-3]) == ("SET_DUTY", 0.12345)
    assert vesc.parse_command(struct.pack(">Bi", 9, 2_500_000)) == ("SET_POS", 2.5)
    with pytest.raises(vesc.VescProtocolError, match="too short"):
        vesc.parse_command(bytes((8, 0, 0, 0)))  # SET_RPM needs 4 value bytes
    assert vesc.parse_command(bytes((8, 0, 0, 0, 7))) == ("SET_RPM", 7.0)
    with pytest.raises(vesc.VescProtocolError, match="unknown command id 99"):
        vesc.parse_command(bytes((99,)))


def test_reply_dispatch_and_ids():
    assert vesc.parse_reply(vesc.encode_fw_version(5, 2, "410"))[0] == vesc.FW_VERSION
    with pytest.raises(vesc.VescProtocolError, match="unexpected reply id 8"):
        vesc.parse_reply(bytes((8, 0)))
    for parse, good_len in ((vesc.parse_values, 73), (vesc.parse_imu, 3)):
        with pytest.raises(vesc.VescProtocolError):
            parse(bytes((1,)) + bytes(good_len - 1))  # the right length, a wrong id
    assert vesc.parse_values(bytes((4,)) + bytes(72)).status is None  # 73 bytes: no status
    assert vesc.parse_imu(bytes((65, 0, 0))).mask == 0  # no fields requested


def test_fw_version_without_nul_and_with_a_long_uuid():
    fw = vesc.parse_fw_version(bytes((0, 3, 40)) + b"HW")
    assert (fw.major, fw.minor, fw.hw_name, fw.uuid) == (3, 40, "HW", b"")
    p = vesc.encode_fw_version(6, 5, "60", bytes(range(20)))
    assert p == bytes((0, 6, 5)) + b"60\x00" + bytes(range(12)) + b"\x00"
    with pytest.raises(vesc.VescProtocolError):
        vesc.parse_fw_version(bytes((0, 6)))


def test_conversions_with_offsets_sign_and_dead_band():
    assert vesc.speed_to_erpm(2.0, gain=1000.0, offset=50.0) == 2050.0
    assert vesc.erpm_to_speed(2050.0, gain=1000.0, offset=50.0) == 2.0
    assert vesc.erpm_to_speed(1000.0, gain=1000.0, sign=-1.0) == -1.0
    assert vesc.erpm_to_speed(50.0, gain=1000.0, deadband=0.05) == 0.05  # at the band: kept
    assert vesc.erpm_to_speed(-49.0, gain=1000.0, deadband=0.05) == 0.0
    assert vesc.steering_to_servo(0.1, gain=-1.0, offset=0.5) == pytest.approx(0.4)
    assert vesc.servo_to_steering(0.4, gain=-1.0, offset=0.5) == pytest.approx(0.1)


# ------------------------------------------------------------------------------------ SCIP
@settings(max_examples=300, deadline=None)
@given(st.integers(0, 255))
@example(0x2F)  # one below the range
@example(0x30)  # the lowest character, value 0
@example(0x6F)  # the highest character, value 63
@example(0x70)  # one above the range
def test_scip_character_range_is_0x30_to_0x6f(c):
    inside = 0x30 <= c <= 0x6F
    for fn in (hokuyo.decode, lambda b: int(hokuyo.decode_array(b, 1)[0])):
        if inside:
            assert fn(bytes((c,))) == c - 0x30
        else:
            with pytest.raises(hokuyo.ScipError, match="0x30..0x6F"):
                fn(bytes((c,)))


def test_scip_values_are_big_endian_six_bit_groups():
    assert hokuyo.decode(b"o0") == 63 << 6 and hokuyo.decode(b"0o") == 63
    assert hokuyo.encode(63, 1) == b"o" and hokuyo.encode(64, 2) == b"10"
    assert hokuyo.encode((1 << 24) - 1, 4) == b"oooo"
    for value, width in ((64, 1), (-1, 3), (1 << 18, 3)):
        with pytest.raises(hokuyo.ScipError, match="does not fit"):
            hokuyo.encode(value, width)
    assert hokuyo.encode_array(np.array([0, 63, (1 << 18) - 1]), 3) == b"00000oooo"
    for bad in ([-1], [1 << 18]):
        with pytest.raises(hokuyo.ScipError, match="do not fit"):
            hokuyo.encode_array(np.array(bad), 3)
    assert hokuyo.decode_array(b"", 3).size == 0
    with pytest.raises(hokuyo.ScipError, match="multiple of 3"):
        hokuyo.decode_array(b"0000", 3)


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=1, max_size=80).map(lambda b: bytes(0x30 + x % 0x40 for x in b)))
@example(b"00")        # 'P', the spec's example
@example(b"o" * 64)    # a full data line, the sum far beyond 6 bits
def test_line_checksum_is_the_low_six_bits_of_the_sum_plus_0x30(line):
    c = hokuyo.checksum(line)
    assert c == (sum(line) % 64) + 0x30 and 0x30 <= c <= 0x6F
    assert hokuyo.strip_checksum(line + bytes((c,))) == line
    wrong = 0x30 + (c - 0x30 + 1) % 64
    with pytest.raises(hokuyo.ScipError, match="checksum mismatch"):
        hokuyo.strip_checksum(line + bytes((wrong,)))


@pytest.mark.parametrize("status, ok", [(b"00P", b"00"), (b"99b", b"99"), (b"0E", b"0E"),
                                        (b"00Q", None), (b"99a", None), (b"0", None),
                                        (b"00P0", None)])
def test_status_line_checksum(status, ok):
    block = b"MD0000108001000\n" + status + b"\n\n"
    if ok is None:
        with pytest.raises(hokuyo.ScipError):
            hokuyo.parse_reply(block)
    else:
        reply = hokuyo.parse_reply(block)
        assert reply.status == ok and reply.echo == b"MD0000108001000" and reply.lines == []
        assert reply.command == b"MD"


def test_reply_framing_errors():
    with pytest.raises(hokuyo.ScipError, match="LF LF"):
        hokuyo.parse_reply(b"BM\n00P\n")
    with pytest.raises(hokuyo.ScipError, match="status line"):
        hokuyo.parse_reply(b"BM\n\n")
    with pytest.raises(hokuyo.ScipError, match="too short"):
        hokuyo.strip_checksum(b"0")
    assert hokuyo.parse_reply(b"GD0000108001;tag7\n00P\n\n").command == b"GD"


def test_scan_timestamp_line_and_data_line_checksums():
    mm, stamp = np.array([20, 1500, 60000]), 0x123456
    block = hokuyo.encode_scan(b"MD0000000201000", mm, stamp)
    scan = hokuyo.parse_scan(hokuyo.parse_reply(block))
    assert scan.timestamp == stamp and scan.ranges_mm.tolist() == [20, 1500, 60000]
    lines = block.split(b"\n")
    lines[2] = lines[2][:3] + bytes((lines[2][3] ^ 0x01,)) + lines[2][4:]  # timestamp digit
    with pytest.raises(hokuyo.ScipError, match="checksum"):
        hokuyo.parse_scan(hokuyo.parse_reply(b"\n".join(lines)))
    short = b"MD0000000201000\n99b\n" + hokuyo.data_line(b"123") + b"\n"
    with pytest.raises(hokuyo.ScipError, match="4 chars"):
        hokuyo.parse_scan(hokuyo.parse_reply(short))
    with pytest.raises(hokuyo.ScipError, match="timestamp"):
        hokuyo.parse_scan(hokuyo.parse_reply(b"MD0000000201000\n99b\n\n"))
    assert hokuyo.encode_scan(b"MD", np.array([1]), 1 << 24 | 5).split(b"\n")[2][:4] == \
        hokuyo.encode(5, 4)  # the 24-bit counter wraps


def test_block_lines_cut_at_64_chars_each_with_its_checksum():
    data = bytes(0x30 + i % 64 for i in range(130))
    lines = hokuyo.block_lines(data).split(b"\n")[:-1]
    assert [len(x) for x in lines] == [65, 65, 3]
    assert all(x[-1] == hokuyo.checksum(x[:-1]) for x in lines)
    assert b"".join(x[:-1] for x in lines) == data


def test_info_lines_and_md_command():
    line = b"DMIN:20;" + bytes((hokuyo.checksum(b"DMIN:20"),))
    reply = hokuyo.Reply(b"PP", b"00", [line])
    assert hokuyo.parse_params(reply) == {"DMIN": "20"}
    nokey = b"DMIN20;" + bytes((hokuyo.checksum(b"DMIN20"),))
    with pytest.raises(hokuyo.ScipError, match="lacks ':'"):
        hokuyo.parse_params(hokuyo.Reply(b"PP", b"00", [nokey]))
    assert hokuyo.md_command() == b"MD0000108001000"
    assert hokuyo.md_command(44, 725, 2, 1, 5) == b"MD0044072502105"


def test_to_metres_limits_are_inclusive():
    r = hokuyo.to_metres(np.array([19, 20, 60000, 60001]), 20, 60000)
    assert np.isnan(r[0]) and np.isnan(r[3]) and r[1:3].tolist() == [0.02, 60.0]


def test_framer_keeps_what_follows_a_boundary_and_gives_up_on_endless_data():
    framer = hokuyo.ReplyFramer(max_buffer=16)
    assert framer.feed(b"BM\n00P\n\nQT\n") == [b"BM\n00P\n\n"] and bytes(framer.buf) == b"QT\n"
    with pytest.raises(hokuyo.ScipError, match="boundary"):
        framer.feed(b"0" * 14)
    assert not framer.buf
    held = hokuyo.ReplyFramer(max_buffer=16)
    assert held.feed(b"0" * 16) == [] and len(held.buf) == 16  # 16 bytes held: not yet
    with pytest.raises(hokuyo.ScipError, match="boundary"):
        held.feed(b"0")  # 17


def test_framer_cuts_at_every_boundary_of_one_read_the_first_first():
    framer = hokuyo.ReplyFramer()
    assert framer.feed(b"BM\n00P\n\nQT\n00P\n\nPP") == [b"BM\n00P\n\n", b"QT\n00P\n\n"]
    # a stray empty line at the start is a block of its own (parse_reply refuses it), and the
    # replies after it still come out
    assert framer.feed(b"\n\n\nBM\n00P\n\n") == [b"PP\n\n", b"\nBM\n00P\n\n"]
    assert framer.feed(b"\n\nQT\n00P\n\n") == [b"\n\n", b"QT\n00P\n\n"]


def test_info_values_keep_their_colons_and_odd_bytes_do_not_raise():
    def info(body):
        return body + b";" + bytes((hokuyo.checksum(body),))
    reply = hokuyo.Reply(b"VV", b"00", [info(b"FIRM:1.0:beta"), info(b"PROD:UST\xb0"),
                                         info(b"\xb0C:20")])
    assert hokuyo.parse_params(reply) == {"FIRM": "1.0:beta", "PROD": "UST\ufffd",
                                          "\ufffdC": "20"}


def test_scan_of_two_character_values():
    # SCIP's 2-char encoding (GS/MS): 12 bits a value; the timestamp keeps its 4 chars
    block = (b"GS0000000201\n00P\n" + hokuyo.data_line(hokuyo.encode(77, 4))
             + hokuyo.block_lines(hokuyo.encode_array(np.array([1234, 4095, 0]), 2)) + b"\n")
    scan = hokuyo.parse_scan(hokuyo.parse_reply(block), width=2)
    assert scan.ranges_mm.tolist() == [1234, 4095, 0] and scan.timestamp == 77


def test_decoder_drops_a_zero_length_header_as_soon_as_it_is_complete():
    dec = vesc.FrameDecoder()
    assert dec.feed(b"\x02\x00") == [] and not dec.buf and dec.dropped == 2
    dec = vesc.FrameDecoder()
    assert dec.feed(b"\x03\x00\x00") == [] and not dec.buf and dec.dropped == 3


def test_default_imu_mask_requests_all_sixteen_fields():
    assert vesc.get_imu_data()[2:5] == bytes((65, 0xFF, 0xFF))
    p = vesc.encode_imu(vesc.Imu(q3=0.5))
    assert len(p) == 3 + 16 * 4 and p[-4:] == struct.pack(">f", 0.5)
    assert vesc.encode_imu(vesc.Imu(), 0, controller_id=9) == bytes((65, 0, 0, 9))


def test_values_keep_integer_fields_integer_and_a_missing_status_is_zero():
    v = vesc.parse_values(vesc.encode_values(vesc.Values(rpm=-9228, fault_code=3, tachometer=5)))
    assert type(v.rpm) is int and type(v.fault_code) is int and type(v.tachometer) is int
    assert v.status == 0 and vesc.encode_values(vesc.Values(), 74)[-1] == 0


def test_fw_version_edge_layouts():
    fw = vesc.parse_fw_version(bytes((0, 5, 2)))  # versions only
    assert (fw.major, fw.minor, fw.hw_name, fw.uuid) == (5, 2, "", b"")
    fw = vesc.parse_fw_version(vesc.encode_fw_version(6, 5, "", bytes(range(1, 13))))
    assert fw.hw_name == "" and fw.uuid == bytes(range(1, 13))  # an empty name, then the uuid
    assert vesc.encode_fw_version(1, 2, "x", b"\x07")[5:18] == b"\x07" + bytes(12)  # zero-padded
    assert vesc.parse_fw_version(bytes((0, 1, 2)) + "é".encode() + b"\x00").hw_name == "\ufffd\ufffd"


def test_decoder_counts_every_dropped_byte_of_bad_frames_and_goes_on_in_the_same_read():
    # twice each way a frame can be bad, then a good frame: the good one comes out of the same
    # feed, and the counters add up byte by byte (a false header drops only its start byte)
    bad_stop = GET_VALUES[:-1] + b"\x00"   # 6 bytes, none of them a frame start afterwards
    dec = vesc.FrameDecoder()
    assert dec.feed(bad_stop * 2 + GET_VALUES) == [b"\x04"]
    assert dec.dropped == 12 and dec.crc_errors == 0 and not dec.buf
    bad_crc = GET_VALUES[:4] + b"\x85\x03"  # the stop byte 0x03 then reads as a long header
    dec = vesc.FrameDecoder()
    assert dec.feed(bad_crc * 2 + GET_VALUES) == [b"\x04"]
    assert dec.dropped == 12 and dec.crc_errors == 2 and dec.consecutive_crc_errors == 0
    dec = vesc.FrameDecoder()
    assert dec.feed(b"\x02\x00" * 2 + GET_VALUES * 3) == [b"\x04"] * 3
    assert dec.dropped == 4 and dec.frames == 3


def test_flush_keeps_the_frames_found_between_two_false_headers():
    dec = vesc.FrameDecoder()
    false = b"\x03\x01\x00"  # announces 256 bytes that never come
    assert dec.feed(false + vesc.alive() + false + GET_VALUES) == []
    assert dec.flush() == [bytes((vesc.ALIVE,)), b"\x04"] and not dec.buf
