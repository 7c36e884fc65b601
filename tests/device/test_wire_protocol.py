"""The wire protocol: CRC, COBS, byte-exact packets, and a decoder that survives any byte string."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from device import protocol
from device.base import StatusFlags
from device.protocol import (
    Ack,
    AckResult,
    DecodeError,
    EStop,
    EStopReason,
    EStopReset,
    Heartbeat,
    Hello,
    HelloReply,
    Ping,
    Setpoint,
    StreamDecoder,
    Telemetry,
    cobs_decode,
    cobs_encode,
    crc16_ccitt_false,
    decode_frame,
    encode_packet,
)

SETTINGS = settings(derandomize=True, deadline=None, max_examples=300)

f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
messages = st.one_of(
    st.builds(Hello, major=st.integers(0, 255), minor=st.integers(0, 255)),
    st.builds(
        HelloReply,
        major=st.integers(0, 255),
        minor=st.integers(0, 255),
        telemetry_hz=st.integers(0, 65535),
        firmware=st.text(alphabet="abcdefgh-/.0123456789", max_size=16),
    ),
    st.builds(Setpoint, motor_angles_rad=st.tuples(f32, f32, f32, f32, f32, f32)),
    st.builds(
        Telemetry,
        device_time_us=st.integers(0, 2**64 - 1),
        motor_angles_rad=st.tuples(f32, f32, f32, f32, f32, f32),
        imu_quat_xyzw=st.tuples(f32, f32, f32, f32),
        force_n=f32,
        status=st.integers(0, 0x1FF).map(StatusFlags),
        last_setpoint_seq=st.integers(0, 65535),
    ),
    st.builds(Heartbeat, time_us=st.integers(0, 2**64 - 1)),
    st.builds(Ping, token=st.integers(0, 2**32 - 1)),
    st.builds(EStop, reason=st.sampled_from(EStopReason)),
    st.just(EStopReset()),
    st.builds(Ack, acked_type=st.integers(0, 255), acked_seq=st.integers(0, 65535), result=st.sampled_from(AckResult)),
)


def _same(a: protocol.Message, b: protocol.Message) -> bool:
    return type(a) is type(b) and a.pack() == b.pack()


def test_crc_check_value() -> None:
    assert crc16_ccitt_false(b"123456789") == 0x29B1
    assert crc16_ccitt_false(b"") == 0xFFFF


def _crc_bitwise(data: bytes) -> int:
    """CRC-16/CCITT-FALSE by its definition, a bit at a time."""
    crc = 0xFFFF
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def _cobs_bytewise(data: bytes) -> bytes:
    """COBS a byte at a time, as a firmware writes it (the encoder this side had before it used bytes.split)."""
    out = bytearray([0])
    code_index, code = 0, 1
    for b in data:
        if b == 0:
            out[code_index] = code
            code_index, code = len(out), 1
            out.append(0)
        else:
            out.append(b)
            code += 1
            if code == 0xFF:
                out[code_index] = code
                code_index, code = len(out), 1
                out.append(0)
    out[code_index] = code
    return bytes(out)


@SETTINGS
@given(st.binary(max_size=700) | st.lists(st.sampled_from([0, 1, 255]), max_size=600).map(bytes))
def test_crc_and_cobs_are_their_definitions(data: bytes) -> None:
    assert crc16_ccitt_false(data) == _crc_bitwise(data)
    assert cobs_encode(data) == _cobs_bytewise(data)


@pytest.mark.parametrize("n", [253, 254, 255, 508, 509])
def test_cobs_runs_at_the_block_length(n: int) -> None:
    for data in (b"\x07" * n, b"\x07" * n + b"\x00", b"\x00" + b"\x07" * n):
        assert cobs_encode(data) == _cobs_bytewise(data)
        assert cobs_decode(cobs_encode(data)) == data


@SETTINGS
@given(st.binary(max_size=700))
def test_cobs_round_trip_without_zeros(data: bytes) -> None:
    enc = cobs_encode(data)
    assert 0 not in enc
    assert len(enc) <= len(data) + len(data) // 254 + 1
    assert cobs_decode(enc) == data


@SETTINGS
@given(messages, st.integers(0, 65535))
def test_every_message_round_trips(msg: protocol.Message, seq: int) -> None:
    wire = encode_packet(msg, seq)
    assert wire[0] == 0 and wire[-1] == 0 and 0 not in wire[1:-1]
    packet = decode_frame(wire[1:-1])
    assert packet.seq == seq
    assert _same(packet.message, msg)


# Byte-exact examples, also printed in docs/protocol.md for firmware authors.
GOLDEN = [
    (Hello(), 0, "00 02 01 01 05 01 01 4d 98 00"),  # version 1.1
    (Hello(major=1, minor=0), 0, "00 02 01 01 02 01 03 6c 88 00"),  # a 1.0 host's
    (Ping(token=5), 7, "00 03 31 07 02 05 01 01 03 26 64 00"),
    (
        Setpoint(motor_angles_rad=(0.0, 0.1, -0.1, 0.5, 1.0, -1.0)),
        258,
        "00 04 10 02 01 01 01 01 09 cd cc cc 3d cd cc cc bd 01 01 02 3f 01 03 80 3f 01 05 80 bf 54 96 00",
    ),
    (Heartbeat(time_us=1_000_000), 9, "00 03 30 09 04 40 42 0f 01 01 01 01 03 9a 80 00"),
    (Ack(acked_type=0x10, acked_seq=258, result=AckResult.OK), 3, "00 03 50 03 04 10 02 01 03 4f 93 00"),
    (EStopReset(), 0xFFFF, "00 06 41 ff ff 0e fb 00"),
    (EStop(reason=EStopReason.OPERATOR), 5, "00 03 40 05 01 03 ac 01 00"),
    (
        HelloReply(telemetry_hz=250, firmware="carotid-sim/1.1"),
        0,
        "00 02 02 01 04 01 01 fa 10 63 61 72 6f 74 69 64 2d 73 69 6d 2f 31 2e 31 03 39 99 00",
    ),
    (
        HelloReply(major=1, minor=0, telemetry_hz=250, firmware="carotid-sim/1.0"),
        0,
        "00 02 02 01 02 01 02 fa 10 63 61 72 6f 74 69 64 2d 73 69 6d 2f 31 2e 30 03 17 74 00",
    ),
    (
        Telemetry(
            device_time_us=2_500_000,
            motor_angles_rad=(0.1,) * 6,
            imu_quat_xyzw=(0.0, 0.0, 0.0, 1.0),
            force_n=7.5,
            status=StatusFlags.MOVING,
            last_setpoint_seq=258,
        ),
        1000,
        "00 07 20 e8 03 a0 25 26 01 01 01 01 19 cd cc cc 3d cd cc cc 3d cd cc cc 3d cd cc cc 3d cd cc cc 3d cd cc cc"
        " 3d 01 01 01 01 01 01 01 01 01 01 01 01 01 03 80 3f 01 03 f0 40 06 01 02 01 23 9b 00",
    ),
]


def test_golden_packets_match_the_protocol_document() -> None:
    """docs/protocol.md prints these examples for firmware authors: it must not drift from the code."""
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[2] / "docs" / "protocol.md").read_text()
    flat = " ".join(doc.split())
    for _, _, hexbytes in GOLDEN:
        assert hexbytes in flat, hexbytes


@pytest.mark.parametrize(("msg", "seq", "hexbytes"), GOLDEN)
def test_golden_packets_are_byte_exact(msg: protocol.Message, seq: int, hexbytes: str) -> None:
    assert encode_packet(msg, seq) == bytes.fromhex(hexbytes)


def test_telemetry_layout() -> None:
    msg = Telemetry(
        device_time_us=123456789,
        motor_angles_rad=(0.1, 0.2, 0.3, -0.1, -0.2, -0.3),
        imu_quat_xyzw=(0.0, 0.0, 0.0, 1.0),
        force_n=7.5,
        status=StatusFlags.ESTOP | StatusFlags.ESTOP_HOST,
        last_setpoint_seq=42,
    )
    payload = msg.pack()
    assert len(payload) == 56
    assert payload[:8] == (123456789).to_bytes(8, "little")
    assert payload[-4:] == bytes([0x03, 0x00, 42, 0x00])
    back = Telemetry.unpack(payload)
    assert back.status == StatusFlags.ESTOP | StatusFlags.ESTOP_HOST
    assert np.allclose(back.motor_angles_rad, msg.motor_angles_rad, atol=1e-7)


@pytest.mark.parametrize(
    ("frame", "kind"),
    [
        (b"\x05\x01", "cobs"),
        (cobs_encode(b"\x01"), "short"),
        (cobs_encode(b"\x31\x07\x00\x05\x00\x00\x00\x00\x00"), "crc"),
        (encode_packet(Ping(token=1), 1)[1:-1].replace(b"\x31", b"\x7f", 1), "crc"),
        (b"\xff" * 300, "overlong"),
    ],
)
def test_decode_errors_by_kind(frame: bytes, kind: str) -> None:
    with pytest.raises(DecodeError) as info:
        decode_frame(frame)
    assert info.value.kind == kind


def _frame_for(body: bytes) -> bytes:
    return cobs_encode(body + crc16_ccitt_false(body).to_bytes(2, "little"))


def test_a_short_payload_is_rejected() -> None:
    """C18: a payload shorter than its type's is a length error (dropped and counted)."""
    with pytest.raises(DecodeError) as info:
        decode_frame(_frame_for(b"\x31\x01\x00\x01\x02"))  # PING with a 2-byte payload
    assert info.value.kind == "length"


def test_an_unknown_type_is_decoded_to_be_ignored() -> None:
    """C21/H4: a newer minor version may add types: a valid packet of an unknown type is decoded (its seq
    tracked, counted), not rejected as an error."""
    packet = decode_frame(_frame_for(b"\x7e\x01\x00\xaa\xbb"))
    assert isinstance(packet.message, protocol.UnknownMessage)
    assert packet.message.type_code == 0x7E and packet.message.payload == b"\xaa\xbb" and packet.seq == 1
    dec = StreamDecoder()
    got = dec.feed(b"\x00" + _frame_for(b"\x7e\x01\x00") + b"\x00" + encode_packet(Ping(token=3), 2))
    assert [type(p.message) for p in got] == [protocol.UnknownMessage, Ping]
    assert dec.stats.frames_bad == 0 and dec.stats.unknown_types == 1


def test_a_longer_payload_is_read_to_its_known_prefix() -> None:
    """C21/H4: a newer minor version may append fields: the known prefix is read, the rest ignored."""
    packet = decode_frame(_frame_for(b"\x31\x02\x00" + (5).to_bytes(4, "little") + b"\x01\x02"))
    assert isinstance(packet.message, Ping) and packet.message.token == 5 and packet.extra_bytes == 2
    dec = StreamDecoder()
    dec.feed(b"\x00" + _frame_for(b"\x31\x02\x00" + bytes(6)) + b"\x00")
    assert dec.stats.extended == 1 and dec.stats.frames_bad == 0


def test_an_ack_with_an_unknown_result_code_is_kept_with_its_code() -> None:
    """H4: a 1.1 device may add ACK result codes; the ACK is decoded with the raw code, not dropped."""
    packet = decode_frame(_frame_for(b"\x50\x03\x00\x10\x02\x01\x07"))
    ack = packet.message
    assert isinstance(ack, protocol.Ack)
    assert ack.acked_type == 0x10 and ack.acked_seq == 258 and ack.result == 7 and not ack.known_result
    assert protocol.result_name(ack.result) == "unknown result 7"
    assert decode_frame(encode_packet(ack, 3)[1:-1]).message.result == 7  # type: ignore[attr-defined]


@SETTINGS
@given(st.binary(max_size=2000))
def test_decoder_never_crashes_on_any_bytes(data: bytes) -> None:
    dec = StreamDecoder()
    for i in range(0, len(data), 37):  # in chunks, as a serial port delivers them
        dec.feed(data[i : i + 37])
    s = dec.stats
    assert s.frames_bad == sum(s.errors.values())
    assert s.frames_ok + s.frames_bad <= data.count(0) + 1 + len(data) // protocol.MAX_FRAME


@SETTINGS
@given(st.binary(min_size=1, max_size=600), messages, st.integers(0, 65535))
def test_decoder_recovers_on_the_next_good_packet(garbage: bytes, msg: protocol.Message, seq: int) -> None:
    dec = StreamDecoder()
    packets = dec.feed(garbage) + dec.feed(encode_packet(msg, seq))
    assert packets and _same(packets[-1].message, msg) and packets[-1].seq == seq
    # Garbage that is not all delimiters is rejected and counted (a random frame passing the CRC is 2^-16).
    if garbage.strip(b"\x00"):
        assert dec.stats.frames_bad >= 1


@SETTINGS
@given(st.lists(messages, min_size=3, max_size=8), st.data())
def test_a_corrupted_packet_is_counted_and_its_neighbours_survive(
    msgs: list[protocol.Message], data: st.DataObject
) -> None:
    wires = [encode_packet(m, i) for i, m in enumerate(msgs)]
    k = data.draw(st.integers(0, len(msgs) - 1))
    w = bytearray(wires[k])
    pos = data.draw(st.integers(1, len(w) - 2))
    w[pos] ^= data.draw(st.integers(1, 255))
    wires[k] = bytes(w)
    dec = StreamDecoder()
    got = dec.feed(b"".join(wires))
    seqs = [p.seq for p in got]
    assert [i for i in range(len(msgs)) if i != k] == [s for s in seqs if s != k]
    assert k not in seqs
    assert dec.stats.frames_bad >= 1


def test_overlong_garbage_then_a_good_packet() -> None:
    dec = StreamDecoder()
    out = dec.feed(b"\x17" * 5000) + dec.feed(encode_packet(Ping(token=9), 4))
    assert [p.seq for p in out] == [4]
    assert dec.stats.errors["overlong"] == 1
    assert dec.stats.bytes_dropped >= 5000


def test_packets_split_across_reads() -> None:
    wire = b"".join(encode_packet(Heartbeat(time_us=i), i) for i in range(50))
    dec = StreamDecoder()
    got = [p for b in wire for p in dec.feed(bytes([b]))]
    assert [p.seq for p in got] == list(range(50))
    assert dec.stats.frames_bad == 0


def test_sequence_tracker_counts_gaps_and_wraps() -> None:
    t = protocol.SequenceTracker()
    for s in (65533, 65534, 1, 2, 5):
        t.update(s)
    assert t.missing == 4  # 65535, 0, 3 and 4
    t.update(30000)
    assert t.restarts == 1


def test_a_duplicate_is_not_a_restart() -> None:
    """H6, section 4: the previous seq again is a duplicate (dropped), not a restart and not a gap."""
    t = protocol.SequenceTracker()
    assert [t.update(s) for s in (10, 11, 11, 12)] == [0, 0, -1, 0]
    assert t.duplicates == 1 and t.restarts == 0 and t.missing == 0


def test_setpoint_needs_six_angles() -> None:
    with pytest.raises(ValueError, match="6 motor angles"):
        Setpoint(motor_angles_rad=(0.0, 1.0))


def test_encode_raw_frames_any_type_as_encode_packet_does() -> None:
    """One framing for every sender: a known message through ``encode_raw`` is byte-identical to
    ``encode_packet``, and an unknown type decodes to ``UnknownMessage`` with its payload and seq."""
    msg = Ping(token=7)
    assert protocol.encode_raw(int(msg.TYPE), 0x1234, msg.pack()) == encode_packet(msg, 0x1234)
    got = StreamDecoder().feed(protocol.encode_raw(0x7E, 0x10005, b"\xaa"))
    assert len(got) == 1 and isinstance(got[0].message, protocol.UnknownMessage)
    assert got[0].message.payload == b"\xaa" and got[0].seq == 5  # seq mod 2**16
