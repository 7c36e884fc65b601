"""The serial wire protocol between the console and the robot's firmware, as pure functions.

Specified byte by byte in ``docs/protocol.md`` (keep the two in step; ``PROTOCOL_MAJOR`` changes when a
message changes shape). In short: each packet is ``type u8 | seq u16 | payload | crc16 u16`` (little-endian),
CRC-16/CCITT-FALSE over everything before it, COBS-encoded and sent between two 0x00 bytes, so a receiver
resynchronises on the next 0x00 after any garbage and never loses the packet that follows it.

``encode_packet`` / ``decode_frame`` are pure; ``StreamDecoder`` splits a byte stream into packets, never
raises on any input, and counts every frame it rejects, by kind.
"""

from __future__ import annotations

import binascii
import enum
import logging
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from device.base import StatusFlags

log = logging.getLogger(__name__)

PROTOCOL_MAJOR = 1
PROTOCOL_MINOR = 1
"""1.1: the status bits NO_SETPOINT and HELLO_NEEDED and the behaviours of docs/protocol.md section 8,
*Versions*; a 1.0 peer still works (it ignores them, and this side does not depend on them)."""
DELIMITER = 0x00
MAX_PACKET = 250
"""Largest packet (before COBS) a receiver accepts; every message here is far smaller."""
MAX_FRAME = MAX_PACKET + 3
"""Largest COBS frame (without its delimiter): a longer run of non-zero bytes is garbage."""
HEADER = struct.Struct("<BH")
_DELIM = bytes([DELIMITER])
CRC = struct.Struct("<H")


# --------------------------------------------------------------------------------------------- CRC, COBS
def crc16_ccitt_false(data: bytes) -> int:
    """CRC-16/CCITT-FALSE: polynomial 0x1021, initial 0xFFFF, no reflection, no final XOR.

    Check value: ``crc16_ccitt_false(b"123456789") == 0x29B1``. ``binascii.crc_hqx`` is this CRC (the XMODEM
    arithmetic from a given initial value) in C: a packet costs under a microsecond where the table-driven loop in
    Python cost about 19 (each side checks 250 telemetry packets a second). ``tests/device/test_wire_protocol.py``
    compares it with the bitwise definition.
    """
    return binascii.crc_hqx(data, 0xFFFF)


def cobs_encode(data: bytes) -> bytes:
    """Consistent Overhead Byte Stuffing: the output has no 0x00 byte and is at most len/254 + 1 longer.

    Each run of non-zero bytes between zeros (``bytes.split``, in C) becomes its length + 1 and the run; a run of
    254 or more is cut into blocks of 254 with code 0xFF, which implies no zero.
    """
    out = bytearray()
    for run in data.split(b"\x00"):
        while len(run) >= 254:
            out.append(0xFF)
            out += run[:254]
            run = run[254:]
        out.append(len(run) + 1)
        out += run
    return bytes(out)


class DecodeError(ValueError):
    """A frame that is not a valid packet; ``kind`` is one of ``DecodeError.KINDS``."""

    KINDS = ("cobs", "short", "crc", "length", "overlong")

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(f"{kind}: {message}")
        self.kind = kind


def cobs_decode(data: bytes) -> bytes:
    """Inverse of ``cobs_encode``; ``DecodeError('cobs')`` on a malformed frame (a 0x00 or a bad code)."""
    out = bytearray()
    i = 0
    n = len(data)
    while i < n:
        code = data[i]
        if code == 0:
            raise DecodeError("cobs", f"zero byte inside a frame at offset {i}")
        end = i + code
        if end > n:
            raise DecodeError("cobs", f"code {code} at offset {i} runs past the end of the {n}-byte frame")
        block = data[i + 1 : end]
        if 0 in block:
            raise DecodeError("cobs", "zero byte inside a frame")
        out += block
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


# --------------------------------------------------------------------------------------------- messages
class MsgType(enum.IntEnum):
    HELLO = 0x01
    HELLO_REPLY = 0x02
    SETPOINT = 0x10
    TELEMETRY = 0x20
    HEARTBEAT = 0x30
    PING = 0x31
    ESTOP = 0x40
    ESTOP_RESET = 0x41
    ACK = 0x50


class AckResult(enum.IntEnum):
    OK = 0
    REFUSED_ESTOP = 1  # setpoint refused: e-stop latched
    CLIPPED = 2  # setpoint accepted after clipping to motor limits
    BAD_VERSION = 3  # HELLO with a major version the firmware does not speak
    BAD_REQUEST = 4  # well-formed packet, meaningless values (e.g. NaN angles)


class EStopReason(enum.IntEnum):
    OPERATOR = 0
    SAFETY_ENVELOPE = 1
    LINK_LOST = 2
    FORCE_LIMIT = 3
    SHUTDOWN = 4


@dataclass(frozen=True, kw_only=True)
class Message:
    TYPE: ClassVar[MsgType]
    FORMAT: ClassVar[struct.Struct]

    def pack(self) -> bytes:
        raise NotImplementedError

    @classmethod
    def unpack(cls, payload: bytes) -> Message:
        raise NotImplementedError


@dataclass(frozen=True, kw_only=True)
class Hello(Message):
    """Host -> device: the protocol version the host speaks. Answered by HELLO_REPLY (or ACK BAD_VERSION)."""

    TYPE: ClassVar[MsgType] = MsgType.HELLO
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<BB")
    major: int = PROTOCOL_MAJOR
    minor: int = PROTOCOL_MINOR

    def pack(self) -> bytes:
        return self.FORMAT.pack(self.major, self.minor)

    @classmethod
    def unpack(cls, payload: bytes) -> Hello:
        major, minor = cls.FORMAT.unpack(payload)
        return cls(major=major, minor=minor)


@dataclass(frozen=True, kw_only=True)
class HelloReply(Message):
    """Device -> host: the device's protocol version, telemetry rate and firmware identity."""

    TYPE: ClassVar[MsgType] = MsgType.HELLO_REPLY
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<BBH16s")
    major: int = PROTOCOL_MAJOR
    minor: int = PROTOCOL_MINOR
    telemetry_hz: int = 0
    firmware: str = ""

    def pack(self) -> bytes:
        fw = self.firmware.encode("ascii", "replace")[:16]
        return self.FORMAT.pack(self.major, self.minor, self.telemetry_hz, fw)

    @classmethod
    def unpack(cls, payload: bytes) -> HelloReply:
        major, minor, hz, fw = cls.FORMAT.unpack(payload)
        return cls(
            major=major, minor=minor, telemetry_hz=hz, firmware=fw.rstrip(b"\0").decode("ascii", "replace")
        )


@dataclass(frozen=True, kw_only=True, eq=False)
class Setpoint(Message):
    """Host -> device: six motor-angle setpoints (rad). Answered by ACK."""

    TYPE: ClassVar[MsgType] = MsgType.SETPOINT
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<6f")
    motor_angles_rad: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.motor_angles_rad) != 6:
            raise ValueError(f"Setpoint needs 6 motor angles, got {len(self.motor_angles_rad)}")

    def pack(self) -> bytes:
        return self.FORMAT.pack(*self.motor_angles_rad)

    @classmethod
    def unpack(cls, payload: bytes) -> Setpoint:
        return cls(motor_angles_rad=cls.FORMAT.unpack(payload))


@dataclass(frozen=True, kw_only=True, eq=False)
class Telemetry(Message):
    """Device -> host, at the telemetry rate: what the device measures."""

    TYPE: ClassVar[MsgType] = MsgType.TELEMETRY
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<Q6f4ffHH")
    device_time_us: int
    motor_angles_rad: tuple[float, ...]
    imu_quat_xyzw: tuple[float, float, float, float]
    force_n: float
    status: StatusFlags = StatusFlags.NONE
    last_setpoint_seq: int = 0

    def pack(self) -> bytes:
        return self.FORMAT.pack(
            self.device_time_us,
            *self.motor_angles_rad,
            *self.imu_quat_xyzw,
            self.force_n,
            int(self.status) & 0xFFFF,
            self.last_setpoint_seq & 0xFFFF,
        )

    @classmethod
    def unpack(cls, payload: bytes) -> Telemetry:
        v = cls.FORMAT.unpack(payload)
        return cls(
            device_time_us=v[0],
            motor_angles_rad=tuple(v[1:7]),
            imu_quat_xyzw=(v[7], v[8], v[9], v[10]),
            force_n=v[11],
            status=StatusFlags(v[12]),
            last_setpoint_seq=v[13],
        )


@dataclass(frozen=True, kw_only=True)
class Heartbeat(Message):
    """Both ways, periodically: 'I am alive', with the sender's clock (µs)."""

    TYPE: ClassVar[MsgType] = MsgType.HEARTBEAT
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<Q")
    time_us: int

    def pack(self) -> bytes:
        return self.FORMAT.pack(self.time_us)

    @classmethod
    def unpack(cls, payload: bytes) -> Heartbeat:
        return cls(time_us=cls.FORMAT.unpack(payload)[0])


@dataclass(frozen=True, kw_only=True)
class Ping(Message):
    """Host -> device: answered by ACK at once; measures the round trip."""

    TYPE: ClassVar[MsgType] = MsgType.PING
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<I")
    token: int

    def pack(self) -> bytes:
        return self.FORMAT.pack(self.token & 0xFFFFFFFF)

    @classmethod
    def unpack(cls, payload: bytes) -> Ping:
        return cls(token=cls.FORMAT.unpack(payload)[0])


@dataclass(frozen=True, kw_only=True)
class EStop(Message):
    """Host -> device: latch the emergency stop. Answered by ACK."""

    TYPE: ClassVar[MsgType] = MsgType.ESTOP
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<B")
    reason: EStopReason = EStopReason.OPERATOR

    def pack(self) -> bytes:
        return self.FORMAT.pack(int(self.reason))

    @classmethod
    def unpack(cls, payload: bytes) -> EStop:
        code = cls.FORMAT.unpack(payload)[0]
        try:
            reason = EStopReason(code)
        except ValueError:
            reason = EStopReason.OPERATOR  # an unknown reason still stops
        return cls(reason=reason)


@dataclass(frozen=True, kw_only=True)
class EStopReset(Message):
    """Host -> device: release the e-stop (motors hold where they are). Answered by ACK."""

    TYPE: ClassVar[MsgType] = MsgType.ESTOP_RESET
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<")

    def pack(self) -> bytes:
        return b""

    @classmethod
    def unpack(cls, payload: bytes) -> EStopReset:
        cls.FORMAT.unpack(payload)
        return cls()


@dataclass(frozen=True, kw_only=True)
class Ack(Message):
    """Device -> host: the outcome of the packet with sequence number ``acked_seq``.

    ``result`` is an ``AckResult`` when this side knows the code, else the raw code (an int): a device of a
    newer minor version may add codes, and its ACK must still reach the host, which treats any code it does
    not know as "not OK" (docs/protocol.md, forward compatibility).
    """

    TYPE: ClassVar[MsgType] = MsgType.ACK
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<BHB")
    acked_type: int
    acked_seq: int
    result: AckResult | int = AckResult.OK

    def pack(self) -> bytes:
        return self.FORMAT.pack(self.acked_type, self.acked_seq & 0xFFFF, int(self.result) & 0xFF)

    @property
    def known_result(self) -> bool:
        return isinstance(self.result, AckResult)

    @classmethod
    def unpack(cls, payload: bytes) -> Ack:
        t, s, r = cls.FORMAT.unpack(payload)
        result: AckResult | int
        try:
            result = AckResult(r)
        except ValueError:
            result = r  # a code from a newer minor version: kept raw, never dropped
        return cls(acked_type=t, acked_seq=s, result=result)


def result_name(result: AckResult | int) -> str:
    """``OK``, ``CLIPPED``, ... or ``unknown result 7`` for a code this side does not know."""
    return result.name if isinstance(result, AckResult) else f"unknown result {int(result)}"


@dataclass(frozen=True, kw_only=True, eq=False)
class UnknownMessage(Message):
    """A packet with a valid CRC whose type this side does not know (a newer minor version's addition, or a
    type meant for the other direction's newer peer): decoded so that it is counted and its sequence number
    tracked, then ignored by every receiver here. Never sent."""

    TYPE: ClassVar[MsgType] = MsgType.HELLO  # unused: ``type_code`` is the real type
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<")
    type_code: int
    payload: bytes = b""

    def pack(self) -> bytes:
        raise TypeError("an UnknownMessage is only ever received, never sent")


MESSAGES: dict[int, type[Message]] = {
    cls.TYPE: cls for cls in (Hello, HelloReply, Setpoint, Telemetry, Heartbeat, Ping, EStop, EStopReset, Ack)
}


@dataclass(frozen=True, kw_only=True, eq=False)
class Packet:
    seq: int
    message: Message
    extra_bytes: int = 0
    """Payload bytes beyond what this side knows of the type (appended by a newer minor version), ignored."""


# --------------------------------------------------------------------------------------------- pure coding
def encode_packet(message: Message, seq: int) -> bytes:
    """The bytes on the wire for ``message`` with sequence number ``seq`` (mod 2**16).

    The frame is delimited on both sides (``00 | COBS(packet) | 00``): the leading delimiter ends any garbage
    the receiver holds, so the packet after line noise is never lost with it; the receiver ignores the empty
    frame two packets in a row make.
    """
    return encode_raw(int(message.TYPE), seq, message.pack())


def encode_raw(type_code: int, seq: int, payload: bytes) -> bytes:
    """The bytes on the wire for a packet of any type code and payload, as ``encode_packet`` frames them: for
    types and payload lengths no ``Message`` has (a newer version's, or a malformed one, in a conformance
    check)."""
    body = HEADER.pack(type_code, seq & 0xFFFF) + payload
    body += CRC.pack(crc16_ccitt_false(body))
    return _DELIM + cobs_encode(body) + _DELIM


def decode_frame(frame: bytes) -> Packet:
    """Decode one frame (the bytes between two delimiters, delimiter excluded) into a ``Packet``.

    Raises ``DecodeError`` with ``kind`` 'overlong', 'cobs', 'short', 'crc' or 'length' (a payload shorter
    than its type's). A type this side does not know decodes to ``UnknownMessage`` and a longer payload to
    its known prefix (``Packet.extra_bytes``): minor versions only add, and a peer ignores what it does not
    know (docs/protocol.md, section 8).
    """
    if len(frame) > MAX_FRAME:
        raise DecodeError("overlong", f"{len(frame)}-byte frame exceeds {MAX_FRAME} bytes")
    body = cobs_decode(frame)
    if len(body) < HEADER.size + CRC.size:
        raise DecodeError("short", f"{len(body)}-byte packet is shorter than header and CRC")
    (crc,) = CRC.unpack_from(body, len(body) - CRC.size)
    if crc != crc16_ccitt_false(body[: -CRC.size]):
        raise DecodeError("crc", "CRC mismatch")
    msg_type, seq = HEADER.unpack_from(body)
    payload = body[HEADER.size : -CRC.size]
    cls = MESSAGES.get(msg_type)
    if cls is None:
        # Forward compatibility: a newer minor version may add message types; a receiver ignores them.
        return Packet(seq=seq, message=UnknownMessage(type_code=msg_type, payload=payload))
    if len(payload) < cls.FORMAT.size:
        raise DecodeError(
            "length", f"{cls.__name__} payload is {len(payload)} bytes, expected {cls.FORMAT.size}"
        )
    # A newer minor version may append fields to a message: the known prefix is read, the rest ignored.
    extra = len(payload) - cls.FORMAT.size
    try:
        message = cls.unpack(payload[: cls.FORMAT.size])
    except (struct.error, ValueError) as exc:
        if isinstance(exc, DecodeError):
            raise
        raise DecodeError("length", f"{cls.__name__}: {exc}") from exc
    return Packet(seq=seq, message=message, extra_bytes=extra)


# --------------------------------------------------------------------------------------------- streams
@dataclass
class DecoderStats:
    frames_ok: int = 0
    unknown_types: int = 0
    """Valid packets of a type this side does not know (counted in ``frames_ok`` too), ignored."""
    extended: int = 0
    """Valid packets with more payload than this side knows of their type (the rest ignored)."""
    frames_bad: int = 0
    bytes_dropped: int = 0
    """Bytes of garbage or overlong runs thrown away."""
    errors: dict[str, int] = field(default_factory=lambda: dict.fromkeys(DecodeError.KINDS, 0))


class StreamDecoder:
    """Split a byte stream into packets. ``feed`` never raises; every rejected frame is counted in ``stats``.

    Empty frames (two delimiters in a row, or a leading delimiter a sender uses to flush) are not errors.
    """

    def __init__(self, *, max_frame: int = MAX_FRAME) -> None:
        self._buf = bytearray()
        self._max = max_frame
        self._discarding = False
        self.stats = DecoderStats()
        self.last_error: DecodeError | None = None

    def feed(self, data: bytes) -> list[Packet]:
        return list(self.iter_feed(data))

    def iter_feed(self, data: bytes) -> Iterator[Packet]:
        start = 0
        n = len(data)
        while start < n:
            idx = data.find(b"\x00", start)
            if idx < 0:
                chunk = data[start:]
                start = n
                if self._discarding:
                    self.stats.bytes_dropped += len(chunk)
                    continue
                self._buf += chunk
                if len(self._buf) > self._max:
                    self._reject(
                        DecodeError("overlong", f"no delimiter within {self._max} bytes"), len(self._buf)
                    )
                    self._buf.clear()
                    self._discarding = True
                continue
            chunk = data[start:idx]
            start = idx + 1
            if self._discarding:
                self.stats.bytes_dropped += len(chunk)
                self._discarding = False
                continue
            self._buf += chunk
            frame = bytes(self._buf)
            self._buf.clear()
            if not frame:
                continue
            try:
                packet = decode_frame(frame)
            except DecodeError as exc:
                self._reject(exc, len(frame))
                continue
            self.stats.frames_ok += 1
            if isinstance(packet.message, UnknownMessage):
                self.stats.unknown_types += 1
            elif packet.extra_bytes:
                self.stats.extended += 1
            yield packet

    def _reject(self, exc: DecodeError, nbytes: int) -> None:
        self.stats.frames_bad += 1
        self.stats.errors[exc.kind] = self.stats.errors.get(exc.kind, 0) + 1
        self.stats.bytes_dropped += nbytes
        self.last_error = exc
        log.debug("rejected frame (%s)", exc)


class SequenceTracker:
    """Counts packets missing from a sender's sequence (u16, wrapping).

    A packet with the previous one's ``seq`` is a duplicate (the same packet twice on the wire: ``update``
    returns -1, the receiver drops it); a jump of more than ``window``, forward or back, is a restart of the
    sender (docs/protocol.md, section 4).
    """

    def __init__(self, *, window: int = 1024) -> None:
        self._last: int | None = None
        self._window = window
        self.missing = 0
        self.restarts = 0
        self.duplicates = 0

    def reset(self) -> None:
        """Forget the sender's last ``seq`` (a new session: the next packet starts the count afresh)."""
        self._last = None

    def update(self, seq: int) -> int:
        """Record ``seq``; returns how many packets were skipped just before it, -1 for a duplicate."""
        gap = 0
        if self._last is not None:
            d = (seq - self._last) & 0xFFFF
            if d == 0:
                self.duplicates += 1
                return -1
            if d > self._window:
                self.restarts += 1
            else:
                gap = d - 1
                self.missing += gap
        self._last = seq
        return gap


def f32(values: np.ndarray | tuple[float, ...] | list[float]) -> tuple[float, ...]:
    """Values rounded to IEEE-754 binary32, as they come back off the wire."""
    return tuple(float(x) for x in np.asarray(values, dtype=np.float32))
