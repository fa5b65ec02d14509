"""qbrobotics codec: byte-exact worked examples, reply round trips, and a fuzzed streaming parser."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gentlegrasp.hand import qbproto as qb
from gentlegrasp.hand.qbproto import Cmd, Frame, FrameParser

# -- worked examples from the protocol reference ------------------------------------------------


def test_activate_worked_example() -> None:
    assert qb.activate(1, True) == bytes.fromhex("3A 3A 01 03 80 03 83")


def test_set_inputs_worked_example() -> None:
    assert qb.set_inputs(1, 19000, 0) == bytes.fromhex("3A 3A 01 06 82 4A 38 00 00 F0")


def test_ping_worked_example() -> None:
    assert qb.ping(1) == bytes.fromhex("3A 3A 01 02 00 00")


def test_worked_examples_parse_back() -> None:
    p = FrameParser()
    frames = p.feed(bytes.fromhex("3A3A0103800383 3A3A0106824A380000F0 3A3A01020000"))
    assert frames == [
        Frame(1, Cmd.ACTIVATE, b"\x03"),
        Frame(1, Cmd.SET_INPUTS, bytes.fromhex("4A380000")),
        Frame(1, Cmd.PING, b""),
    ]
    assert qb.decode_set_inputs_request(frames[1]) == (19000, 0)
    assert p.bad_frames == 0 and p.garbage_bytes == 0


def test_bare_commands_have_len_2() -> None:
    for build, cmd in [
        (qb.get_activate, Cmd.GET_ACTIVATE),
        (qb.get_inputs, Cmd.GET_INPUTS),
        (qb.get_measurements, Cmd.GET_MEASUREMENTS),
        (qb.get_currents, Cmd.GET_CURRENTS),
        (qb.get_curr_and_meas, Cmd.GET_CURR_AND_MEAS),
    ]:
        assert build(1) == bytes((0x3A, 0x3A, 1, 2, cmd, cmd))


def test_other_requests() -> None:
    assert qb.activate(1, False) == bytes.fromhex("3A3A01038000 80")
    assert qb.get_info(1) == bytes.fromhex("3A3A0104 06 0000 06")
    # set inputs ack: same payload as 130, command 147 (0x93)
    assert qb.set_inputs_ack(1, 19000) == bytes.fromhex("3A3A0106 93 4A380000 E1")
    # watchdog: 100 cs -> byte 50 (0x32)
    assert qb.set_watchdog(1, 100) == bytes.fromhex("3A3A0103 8F 32 BD")
    with pytest.raises(ValueError):
        qb.set_watchdog(1, 501)


def test_int16_is_signed_big_endian() -> None:
    f = qb.decode_frame(qb.set_inputs(2, -1, 300))
    assert f.payload == bytes.fromhex("FFFF 012C")
    assert qb.decode_set_inputs_request(f) == (-1, 300)
    with pytest.raises(ValueError):
        qb.set_inputs(1, 40000)


# -- replies --------------------------------------------------------------------------------


def _one(data: bytes) -> Frame:
    frames = FrameParser().feed(data)
    assert len(frames) == 1
    return frames[0]


def test_curr_and_meas_reply_len_12() -> None:
    data = qb.curr_and_meas_reply(1, (351, -20), (12000, 11990, 12010))
    assert data[3] == 12 and len(data) == 16
    cm = qb.decode_curr_and_meas(_one(data))
    assert cm.currents_ma == (351, -20) and cm.positions == (12000, 11990, 12010)


def test_measurements_reply_len_8() -> None:
    data = qb.measurements_reply(1, (1, 2, 3))
    assert data[3] == 8
    assert qb.decode_measurements(_one(data)) == (1, 2, 3)


def test_other_replies_round_trip() -> None:
    assert qb.decode_currents(_one(qb.currents_reply(1, (100, 90)))) == (100, 90)
    assert qb.decode_inputs(_one(qb.inputs_reply(1, 5000))) == (5000, 0)
    assert qb.decode_activate(_one(qb.activate_reply(1, True))) is True
    assert _one(qb.activate_reply(1, True)).payload == b"\x03"
    assert qb.decode_activate(_one(qb.activate_reply(1, False))) is False
    qb.decode_ping(_one(qb.ping_reply(1)))
    assert qb.decode_set_inputs_ack(_one(qb.set_inputs_ack_reply(1))) is True
    assert qb.decode_set_inputs_ack(_one(qb.ack_reply(1, True))) is True
    assert qb.decode_set_inputs_ack(_one(qb.ack_reply(1, False))) is False
    assert qb.ack_reply(1, True) == bytes.fromhex("3A3A01020101")


def test_replies_saturate_to_int16() -> None:
    cm = qb.decode_curr_and_meas(_one(qb.curr_and_meas_reply(1, (99999, 0), (-99999, 0, 0))))
    assert cm.currents_ma[0] == 32767 and cm.positions[0] == -32768


def test_decoders_reject_wrong_command_or_length() -> None:
    with pytest.raises(qb.ProtocolError):
        qb.decode_curr_and_meas(Frame(1, Cmd.GET_MEASUREMENTS, bytes(6)))
    with pytest.raises(qb.ProtocolError):
        qb.decode_currents(Frame(1, Cmd.GET_CURRENTS, bytes(3)))
    with pytest.raises(qb.ProtocolError):
        qb.decode_activate(Frame(1, Cmd.GET_ACTIVATE, b""))
    with pytest.raises(qb.ProtocolError):
        qb.decode_ping(Frame(1, Cmd.GET_ACTIVATE, b""))


def test_decode_frame_rejects_defects() -> None:
    good = qb.set_inputs(1, 19000)
    assert qb.decode_frame(good) == Frame(1, Cmd.SET_INPUTS, bytes.fromhex("4A380000"))
    for bad in (good[:-1] + b"\x00", good[:-1], b"::\x01\x01\x00\x00", b"xx" + good[2:]):
        with pytest.raises(qb.ProtocolError):
            qb.decode_frame(bad)


def test_decode_info() -> None:
    assert qb.decode_info(b"SoftHand\r\nID: 1\r\n\x00") == "SoftHand\r\nID: 1"


def test_ping_reply_with_and_without_serial_number() -> None:
    assert qb.decode_ping(_one(bytes.fromhex("3A3A01020000"))) is None  # legacy, the SoftHand firmwares
    serial = qb.encode_frame(1, Cmd.PING, (20240517).to_bytes(4, "big"))  # qbrobotics firmware 7.1+
    assert qb.decode_ping(_one(serial)) == 20240517
    with pytest.raises(qb.ProtocolError):
        qb.decode_ping(Frame(1, Cmd.PING, b"\x01\x02"))


# The start of a SoftHand PRO firmware's GET_INFO text (prepare_generic_info layout), motor 1 then 2.
INFO = (
    "\r\nFirmware version: SoftHand PRO firmware v. 2.0.1\r\n\r\nDEVICE INFO\r\nID: 3\r\n"
    "Device: SOFTHAND PRO\r\nHand side: LEFT\r\n\r\nMOTOR 1 INFO\r\nMotor reference - Position: 0 \r\n"
    "Motor enabled: NO\r\nPWM rescaling activation: NO\nPWM Limit: 100\r\n"
    "Position limit active: 1\r\nPosition limit motor: inf -> 0  sup -> 16000\r\n"
    "Max step pos and neg: 0 0\r\nCurrent limit: 1500\r\n\r\nMOTOR 2 INFO\r\n"
    "Position limit active: 0\r\nPosition limit motor: inf -> 0  sup -> 19000\r\nCurrent limit: 2500\r\n"
)


def test_parse_info_reads_model_and_motor_1_limits() -> None:
    info = qb.parse_info(INFO)
    assert info.firmware == "SoftHand PRO firmware v. 2.0.1" and info.device == "SOFTHAND PRO"
    assert info.device_id == 3 and info.motor_enabled is False
    assert info.position_limit_active is True and info.position_limits == (0, 16000)
    assert info.current_limit_ma == 1500
    empty = qb.parse_info("qbrobotics hand\r\n")
    assert empty.firmware == "" and empty.position_limits is None and empty.current_limit_ma is None


def test_hand_limits_from_the_device_the_model_or_an_error() -> None:
    from gentlegrasp.hand.model import LimitsError, resolve_limits

    pro = resolve_limits(qb.parse_info(INFO))
    assert (pro.model, pro.min_ticks, pro.max_ticks, pro.firmware_current_limit_ma) == ("softhand-pro", 0, 16000, 1500)
    capped = resolve_limits(qb.parse_info(INFO), max_ticks=12000)
    assert capped.max_ticks == 12000 and not capped.notes
    wide = resolve_limits(qb.parse_info(INFO), model="generic", max_ticks=19000)
    assert wide.max_ticks == 16000 and len(wide.notes) == 2  # the hand's range wins; both disagreements noted
    assert resolve_limits(None, "generic").max_ticks == 19000
    assert resolve_limits(None, "softhand-pro").firmware_current_limit_ma == 1500
    with pytest.raises(LimitsError, match="hand_model"):
        resolve_limits(qb.parse_info("qbrobotics hand"))
    with pytest.raises(LimitsError, match="unknown hand model"):
        resolve_limits(None, "softhand-2")


# -- streaming parser ------------------------------------------------------------------------


def test_parser_skips_garbage_and_split_frames() -> None:
    p = FrameParser()
    data = b"\x00\xff:x" + qb.curr_and_meas_reply(1, (1, 2), (3, 4, 5))
    out = []
    for b in data:  # byte by byte
        out += p.feed(bytes([b]))
    assert [f.command for f in out] == [Cmd.GET_CURR_AND_MEAS]
    assert p.garbage_bytes == 4 and p.pending == 0


def test_parser_counts_bad_checksum_and_keeps_next_frame() -> None:
    p = FrameParser()
    bad = bytearray(qb.set_inputs(1, 1000))
    bad[-1] ^= 0x55
    out = p.feed(bytes(bad) + qb.ping(1))
    assert out == [Frame(1, Cmd.PING)]
    assert p.bad_checksum == 1


def test_parser_resyncs_on_bad_len() -> None:
    p = FrameParser()
    out = p.feed(b"::\x01\x00" + b"::\x01\xff" + b"::\x01\x01" + qb.ping(3))
    assert out == [Frame(3, Cmd.PING)]
    assert p.bad_length == 3


def test_false_header_does_not_swallow_real_frame() -> None:
    # garbage "::" with LEN 10 directly before a real 6-byte frame: the checksum fails, the window
    # slides, and the real frame is still found once enough bytes are in.
    p = FrameParser()
    out = p.feed(b"::\x01\x0a" + qb.ping(1) + bytes(4))
    assert out == [Frame(1, Cmd.PING)]


def test_expire_releases_a_reply_behind_a_long_false_header() -> None:
    p = FrameParser()
    assert p.feed(b"::\x01\x7f" + qb.ping(1)) == []  # waits for 127 bytes that never come
    assert p.expire() == [Frame(1, Cmd.PING)]


def test_parser_never_raises_on_non_bytes() -> None:
    assert FrameParser().feed("text") == []  # type: ignore[arg-type]


# -- fuzzing ----------------------------------------------------------------------------------

frames_st = st.builds(
    Frame,
    device_id=st.integers(0, 255),
    command=st.integers(0, 255),
    payload=st.binary(max_size=qb.MAX_LEN - 2),
)

# Frames whose id, command, payload and checksum contain no ':' and no LEN equal to ':' (58): the only "::"
# in a stream of them are real headers, so recovery after a corruption is deterministic.
COLON = 0x3A
clean_frames_st = st.builds(
    Frame,
    device_id=st.integers(0, 255).filter(lambda b: b != COLON),
    command=st.integers(0, 255).filter(lambda b: b != COLON),
    payload=st.binary(max_size=40).map(lambda b: b.replace(b":", b";")),
).filter(lambda f: f.encode()[-1] != COLON)  # nor a ':' checksum, which could pair with the next header


def _is_valid_substring(frame: Frame, stream: bytes) -> bool:
    return frame.encode() in stream


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600), st.lists(st.integers(1, 64), max_size=20))
def test_fuzz_random_bytes_never_raise(data: bytes, cuts: list[int]) -> None:
    p = FrameParser()
    out: list[Frame] = []
    pos = 0
    for c in cuts:
        out += p.feed(data[pos : pos + c])
        pos += c
    out += p.feed(data[pos:])
    out += p.expire()
    for f in out:  # every accepted frame is really in the input with a valid checksum
        assert _is_valid_substring(f, data)
        assert qb.decode_frame(f.encode()) == f


@settings(max_examples=300, deadline=None)
@given(st.lists(frames_st, min_size=1, max_size=8), st.binary(max_size=20), st.integers(1, 17))
def test_fuzz_valid_frames_with_garbage_prefix_all_recovered(
    frames: list[Frame], junk: bytes, chunk: int
) -> None:
    junk = junk.replace(b":", b"")  # a prefix without ':' cannot start a false header
    data = junk + b"".join(f.encode() for f in frames)
    p = FrameParser()
    out: list[Frame] = []
    for i in range(0, len(data), chunk):
        out += p.feed(data[i : i + chunk])
    assert out == frames
    assert p.bad_frames == 0


@settings(max_examples=500, deadline=None)
@given(
    st.lists(clean_frames_st, min_size=2, max_size=6),
    st.data(),
)
def test_fuzz_corrupted_frame_never_accepted_others_recovered(
    frames: list[Frame], data: st.DataObject
) -> None:
    victim = data.draw(st.integers(0, len(frames) - 1))
    enc = [bytearray(f.encode()) for f in frames]
    # corrupt one byte of the checksummed region (command, payload) or the checksum itself
    k = data.draw(st.integers(4, len(enc[victim]) - 1))
    flip = data.draw(st.integers(1, 255).filter(lambda x: (enc[victim][k] ^ x) != COLON))
    enc[victim][k] ^= flip
    stream = b"".join(bytes(e) for e in enc)
    p = FrameParser()
    out = p.feed(stream)
    assert frames[victim] not in out or frames.count(frames[victim]) > 1
    expected = [f for i, f in enumerate(frames) if i != victim]
    assert out == expected
    assert p.bad_checksum >= 1


@settings(max_examples=300, deadline=None)
@given(st.lists(frames_st, min_size=1, max_size=5), st.data())
def test_fuzz_mutated_anywhere_never_raises_and_only_real_frames(
    frames: list[Frame], data: st.DataObject
) -> None:
    stream = bytearray(b"".join(f.encode() for f in frames))
    for _ in range(data.draw(st.integers(1, 4))):
        op = data.draw(st.sampled_from(["flip", "drop", "insert"]))
        i = data.draw(st.integers(0, max(0, len(stream) - 1)))
        if op == "flip" and stream:
            stream[i] ^= data.draw(st.integers(1, 255))
        elif op == "drop" and stream:
            del stream[i]
        else:
            stream.insert(i, data.draw(st.integers(0, 255)))
    p = FrameParser()
    out = p.feed(bytes(stream)) + p.expire()
    for f in out:
        assert _is_valid_substring(f, bytes(stream))
