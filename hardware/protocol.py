"""Binary packets of the car link: commands to the car and poses from motion capture.

Layout (little endian), version 1::

    command: magic b"PJXC" | version u8 | flags u8 | reserved u16 (0) | seq u64 | send_time f64 |
             speed f64 | steer f64                                          -> 40 bytes
    pose:    magic b"PJXP" | version u8 | flags u8 | reserved u16 (0) | seq u64 | time f64 |
             car x, y, theta f64 | block x, y, theta f64                    -> 72 bytes

Units: ``send_time`` / ``time`` are seconds of the sender's wall clock (Unix epoch, ``time.time()``);
speed m/s (forward positive); steer rad (left positive); poses m and rad in the world frame.

With a shared key the ``FLAG_AUTH`` bit is set and a 32-byte HMAC-SHA256 tag over all preceding bytes
follows the body. Decoding never raises: it returns a :class:`Decoded` whose ``packet`` is ``None``
and whose ``reason`` says why (one of :data:`REASONS`). Decoding checks structure and the tag only;
sequence, freshness, finiteness and limits are the receiver's job.
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import struct

from hardware.keys import check_key_bytes

VERSION = 1
COMMAND_MAGIC = b"PJXC"
POSE_MAGIC = b"PJXP"

FLAG_AUTH = 0x01  # a 32-byte HMAC-SHA256 tag follows the body
FLAG_ARM = 0x02  # the sender asks the car to (re-)arm; honoured only on an accepted packet
FLAG_STOP = 0x04  # the sender asks for a stop that stays latched until the next arm
KNOWN_FLAGS = FLAG_AUTH | FLAG_ARM | FLAG_STOP

TAG_BYTES = 32
_HEADER = struct.Struct("<4sBBH")
_COMMAND_BODY = struct.Struct("<Qddd")
_POSE_BODY = struct.Struct("<Qd6d")
COMMAND_BYTES = _HEADER.size + _COMMAND_BODY.size
POSE_BYTES = _HEADER.size + _POSE_BODY.size
MAX_SEQ = 2**64 - 1

OK = "ok"
REASONS = (
    "ok",
    "not_bytes",
    "bad_length",
    "bad_magic",
    "bad_version",
    "bad_reserved",
    "bad_flags",
    "auth_missing",
    "auth_unexpected",
    "auth_bad",
)


@dataclasses.dataclass(frozen=True)
class Command:
    """A decoded command. ``seq``: sender's sequence number; ``send_time`` s (sender wall clock);
    ``speed`` m/s; ``steer`` rad; ``flags``: bit set of ``FLAG_*``."""

    seq: int
    send_time: float
    speed: float
    steer: float
    flags: int = 0

    @property
    def arm(self) -> bool:
        return bool(self.flags & FLAG_ARM)

    @property
    def stop(self) -> bool:
        return bool(self.flags & FLAG_STOP)


@dataclasses.dataclass(frozen=True)
class Pose:
    """A decoded motion-capture sample: ``time`` s (capture wall clock); ``car`` and ``block`` are
    SE(2) poses ``(x m, y m, theta rad)`` in the world frame."""

    seq: int
    time: float
    car: tuple[float, float, float]
    block: tuple[float, float, float]
    flags: int = 0


@dataclasses.dataclass(frozen=True)
class Decoded:
    """Result of decoding: ``packet`` is ``None`` unless ``reason == "ok"``."""

    packet: Command | Pose | None
    reason: str

    @property
    def ok(self) -> bool:
        return self.reason == OK


def _check_seq(seq: int) -> None:
    if not isinstance(seq, int) or isinstance(seq, bool) or not 0 <= seq <= MAX_SEQ:
        raise ValueError(f"seq={seq!r} must be an integer in [0, 2**64 - 1]")


def _seal(header_flags: int, magic: bytes, body: bytes, key: bytes | None) -> bytes:
    check_key_bytes(key)
    if header_flags & ~KNOWN_FLAGS:
        raise ValueError(f"flags={header_flags:#x} holds unknown bits; known bits {KNOWN_FLAGS:#x}")
    flags = (header_flags | FLAG_AUTH) if key is not None else (header_flags & ~FLAG_AUTH)
    data = _HEADER.pack(magic, VERSION, flags, 0) + body
    if key is not None:
        data += hmac.new(bytes(key), data, hashlib.sha256).digest()
    return data


def encode_command(cmd: Command, key: bytes | None = None) -> bytes:
    """Bytes of ``cmd``; tagged with HMAC-SHA256 under ``key`` when one is given. Non-finite speed or
    steer values are encoded as they are (the receiver must reject them), so tests can send them."""
    _check_seq(cmd.seq)
    body = _COMMAND_BODY.pack(cmd.seq, float(cmd.send_time), float(cmd.speed), float(cmd.steer))
    return _seal(cmd.flags, COMMAND_MAGIC, body, key)


def encode_pose(pose: Pose, key: bytes | None = None) -> bytes:
    """Bytes of ``pose``; tagged with HMAC-SHA256 under ``key`` when one is given."""
    _check_seq(pose.seq)
    if len(pose.car) != 3 or len(pose.block) != 3:
        raise ValueError("pose.car and pose.block must each hold (x, y, theta)")
    body = _POSE_BODY.pack(pose.seq, float(pose.time), *(float(v) for v in pose.car), *(float(v) for v in pose.block))
    return _seal(pose.flags, POSE_MAGIC, body, key)


def _open(data, magic: bytes, size: int, key: bytes | None) -> tuple[bytes | None, int, str]:
    """Checks the header and the tag; returns (body bytes, flags, reason)."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        return None, 0, "not_bytes"
    data = bytes(data)
    if len(data) < _HEADER.size:
        return None, 0, "bad_length"
    got_magic, version, flags, reserved = _HEADER.unpack_from(data, 0)
    if got_magic != magic:
        return None, 0, "bad_magic"
    if version != VERSION:
        return None, 0, "bad_version"
    if reserved != 0:
        return None, 0, "bad_reserved"
    if flags & ~KNOWN_FLAGS:
        return None, 0, "bad_flags"
    tagged = bool(flags & FLAG_AUTH)
    if len(data) != size + (TAG_BYTES if tagged else 0):
        return None, 0, "bad_length"
    if key is None:
        if tagged:
            return None, 0, "auth_unexpected"
    else:
        if not tagged:
            return None, 0, "auth_missing"
        want = hmac.new(bytes(key), data[:size], hashlib.sha256).digest()
        if not hmac.compare_digest(want, data[size:]):
            return None, 0, "auth_bad"
    return data[_HEADER.size : size], flags, OK


def decode_command(data, key: bytes | None = None) -> Decoded:
    """Parses a command packet. With ``key`` the tag is required and checked (constant time); without
    a key a tagged packet is refused (``auth_unexpected``: the two ends are configured differently)."""
    try:
        body, flags, reason = _open(data, COMMAND_MAGIC, COMMAND_BYTES, key)
        if body is None:
            return Decoded(None, reason)
        seq, send_time, speed, steer = _COMMAND_BODY.unpack(body)
        return Decoded(Command(seq, send_time, speed, steer, flags), OK)
    except Exception:  # noqa: BLE001  (decoding must never raise on garbage)
        return Decoded(None, "bad_length")


def decode_pose(data, key: bytes | None = None) -> Decoded:
    """Parses a motion-capture pose packet; same authentication rules as :func:`decode_command`."""
    try:
        body, flags, reason = _open(data, POSE_MAGIC, POSE_BYTES, key)
        if body is None:
            return Decoded(None, reason)
        seq, t, cx, cy, ct, bx, by, bt = _POSE_BODY.unpack(body)
        return Decoded(Pose(seq, t, (cx, cy, ct), (bx, by, bt), flags), OK)
    except Exception:  # noqa: BLE001  (decoding must never raise on garbage)
        return Decoded(None, "bad_length")
