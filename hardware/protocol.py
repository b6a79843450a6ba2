"""Binary packets of the car link: commands to the car and poses from motion capture.

Layout (little endian), version 2 (``hardware/README.md``, "Packet format", is the full description a
client in another language needs)::

    command: magic b"PJXC" | version u8 | flags u8 | car_id u16 | session u64 | seq u64 |
             send_time f64 | speed f64 | steer f64                          -> 48 bytes
    pose:    magic b"PJXP" | version u8 | flags u8 | reserved u16 (0) | seq u64 | time f64 |
             car x, y, theta f64 | block x, y, theta f64                    -> 72 bytes

Units: ``send_time`` / ``time`` are seconds of the sender's wall clock (Unix epoch, ``time.time()``);
speed m/s (forward positive); steer rad (left positive); poses m and rad in the world frame.

Every packet ends in a trailer over all the bytes before it: with a shared key the ``FLAG_AUTH`` bit
is set and the trailer is the 32-byte HMAC-SHA256 tag; without one it is the CRC-32 of
:func:`zlib.crc32` as a little-endian u32, so a bit flipped on an unauthenticated link is dropped too
(a CRC only detects accidents: it is no defence against anyone who can send packets).

Decoding never raises: it returns a :class:`Decoded` whose ``packet`` is ``None`` and whose
``reason`` says why (one of :data:`REASONS`). Decoding checks the structure, the trailer, the flag
combinations and a non-zero session; car identity, sessions, sequence, freshness, finiteness and
limits are the receiver's job. Version 1 packets (no trailer without a key, no session) are refused
as ``old_version``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import struct
import zlib

from hardware.keys import check_key_bytes

VERSION = 2
COMMAND_MAGIC = b"PJXC"
POSE_MAGIC = b"PJXP"

FLAG_AUTH = 0x01  # the trailer is a 32-byte HMAC-SHA256 tag (clear: a 4-byte CRC-32)
FLAG_ARM = 0x02  # the sender asks the car to arm; honoured once per session, from disarmed only
FLAG_STOP = 0x04  # the sender asks for a stop that stays latched until the next arm
FLAG_OPEN = 0x08  # the first packets of a session (with FLAG_STOP): the car takes the session
KNOWN_FLAGS = FLAG_AUTH | FLAG_ARM | FLAG_STOP | FLAG_OPEN

TAG_BYTES = 32
CRC_BYTES = 4
_HEADER = struct.Struct("<4sBBH")  # magic, version, flags, car_id (commands) / reserved (poses)
_COMMAND_BODY = struct.Struct("<QQddd")  # session, seq, send_time, speed, steer
_POSE_BODY = struct.Struct("<Qd6d")
_CRC = struct.Struct("<I")
COMMAND_BYTES = _HEADER.size + _COMMAND_BODY.size  # 48, without the trailer
POSE_BYTES = _HEADER.size + _POSE_BODY.size  # 72, without the trailer
MAX_SEQ = 2**64 - 1
MAX_SESSION = 2**64 - 1
MAX_CAR_ID = 2**16 - 1

OK = "ok"
REASONS = (
    "ok",
    "not_bytes",
    "bad_length",
    "bad_magic",
    "old_version",
    "bad_version",
    "bad_reserved",
    "bad_flags",
    "auth_missing",
    "auth_unexpected",
    "auth_bad",
    "bad_crc",
    "bad_session",
)


@dataclasses.dataclass(frozen=True)
class Command:
    """A decoded command. ``seq``: the session's sequence number (from 1); ``send_time`` s (sender
    wall clock); ``speed`` m/s; ``steer`` rad; ``flags``: bit set of ``FLAG_*``; ``session``: the
    sender session's random non-zero id; ``car_id``: the car it is meant for."""

    seq: int
    send_time: float
    speed: float
    steer: float
    flags: int = 0
    session: int = 1
    car_id: int = 0

    @property
    def arm(self) -> bool:
        return bool(self.flags & FLAG_ARM)

    @property
    def stop(self) -> bool:
        return bool(self.flags & FLAG_STOP)

    @property
    def open(self) -> bool:
        return bool(self.flags & FLAG_OPEN)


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


def _check_uint(name: str, value: int, hi: int, lo: int = 0) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or not lo <= value <= hi:
        raise ValueError(f"{name}={value!r} must be an integer in [{lo}, {hi}]")


def _flags_conflict(flags: int) -> bool:
    """True for combinations no sender sends: an opening that is not a stop, an arming stop."""
    opening_not_stop = bool(flags & FLAG_OPEN) and not flags & FLAG_STOP
    return opening_not_stop or (bool(flags & FLAG_ARM) and bool(flags & FLAG_STOP))


def trailer(data: bytes, key: bytes | None) -> bytes:
    """The trailer of the packet bytes ``data``: HMAC-SHA256 under ``key``, or the CRC-32 without."""
    if key is not None:
        return hmac.new(bytes(key), data, hashlib.sha256).digest()
    return _CRC.pack(zlib.crc32(data))


def _seal(header_flags: int, magic: bytes, word: int, body: bytes, key: bytes | None) -> bytes:
    check_key_bytes(key)
    if header_flags & ~KNOWN_FLAGS:
        raise ValueError(f"flags={header_flags:#x} holds unknown bits; known bits {KNOWN_FLAGS:#x}")
    flags = (header_flags | FLAG_AUTH) if key is not None else (header_flags & ~FLAG_AUTH)
    data = _HEADER.pack(magic, VERSION, flags, word) + body
    return data + trailer(data, key)


def encode_command(cmd: Command, key: bytes | None = None) -> bytes:
    """Bytes of ``cmd``, sealed with HMAC-SHA256 under ``key`` or with a CRC-32 without one. Non-finite
    speed or steer values are encoded as they are (the receiver must reject them), so tests can send
    them; contradictory flags (an opening without ``FLAG_STOP``, ``FLAG_ARM`` with it) are refused."""
    _check_uint("seq", cmd.seq, MAX_SEQ)
    _check_uint("session", cmd.session, MAX_SESSION, lo=1)
    _check_uint("car_id", cmd.car_id, MAX_CAR_ID)
    if _flags_conflict(cmd.flags):
        raise ValueError(f"flags={cmd.flags:#x}: FLAG_OPEN needs FLAG_STOP, and FLAG_ARM excludes it")
    body = _COMMAND_BODY.pack(cmd.session, cmd.seq, float(cmd.send_time), float(cmd.speed), float(cmd.steer))
    return _seal(cmd.flags, COMMAND_MAGIC, cmd.car_id, body, key)


def encode_pose(pose: Pose, key: bytes | None = None) -> bytes:
    """Bytes of ``pose``, sealed like a command."""
    _check_uint("seq", pose.seq, MAX_SEQ)
    if len(pose.car) != 3 or len(pose.block) != 3:
        raise ValueError("pose.car and pose.block must each hold (x, y, theta)")
    if pose.flags & (FLAG_ARM | FLAG_STOP | FLAG_OPEN):
        raise ValueError(f"flags={pose.flags:#x}: a pose carries no command flags")
    body = _POSE_BODY.pack(pose.seq, float(pose.time), *(float(v) for v in pose.car), *(float(v) for v in pose.block))
    return _seal(pose.flags, POSE_MAGIC, 0, body, key)


def _open(data, magic: bytes, size: int, key: bytes | None) -> tuple[bytes | None, int, int, str]:
    """Checks the header and the trailer; returns (body bytes, flags, header word, reason)."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        return None, 0, 0, "not_bytes"
    data = bytes(data)
    if len(data) < _HEADER.size:
        return None, 0, 0, "bad_length"
    got_magic, version, flags, word = _HEADER.unpack_from(data, 0)
    if got_magic != magic:
        return None, 0, 0, "bad_magic"
    if version != VERSION:
        return None, 0, 0, "old_version" if version < VERSION else "bad_version"
    if flags & ~KNOWN_FLAGS:
        return None, 0, 0, "bad_flags"
    tagged = bool(flags & FLAG_AUTH)
    if len(data) != size + (TAG_BYTES if tagged else CRC_BYTES):
        return None, 0, 0, "bad_length"
    if key is None:
        if tagged:
            return None, 0, 0, "auth_unexpected"
        if data[size:] != trailer(data[:size], None):
            return None, 0, 0, "bad_crc"
    else:
        if not tagged:
            return None, 0, 0, "auth_missing"
        if not hmac.compare_digest(trailer(data[:size], key), data[size:]):
            return None, 0, 0, "auth_bad"
    return data[_HEADER.size : size], flags, word, OK


def decode_command(data, key: bytes | None = None) -> Decoded:
    """Parses a command packet. With ``key`` the tag is required and checked (constant time); without
    a key the CRC-32 is, and a tagged packet is refused (``auth_unexpected``: the two ends are
    configured differently)."""
    try:
        body, flags, car_id, reason = _open(data, COMMAND_MAGIC, COMMAND_BYTES, key)
        if body is None:
            return Decoded(None, reason)
        if _flags_conflict(flags):
            return Decoded(None, "bad_flags")
        session, seq, send_time, speed, steer = _COMMAND_BODY.unpack(body)
        if session == 0:
            return Decoded(None, "bad_session")
        return Decoded(Command(seq, send_time, speed, steer, flags, session, car_id), OK)
    except Exception:  # noqa: BLE001  (decoding must never raise on garbage)
        return Decoded(None, "bad_length")


def decode_pose(data, key: bytes | None = None) -> Decoded:
    """Parses a motion-capture pose packet; same sealing rules as :func:`decode_command`."""
    try:
        body, flags, reserved, reason = _open(data, POSE_MAGIC, POSE_BYTES, key)
        if body is None:
            return Decoded(None, reason)
        if reserved != 0:
            return Decoded(None, "bad_reserved")
        if flags & (FLAG_ARM | FLAG_STOP | FLAG_OPEN):
            return Decoded(None, "bad_flags")
        seq, t, cx, cy, ct, bx, by, bt = _POSE_BODY.unpack(body)
        return Decoded(Pose(seq, t, (cx, cy, ct), (bx, by, bt), flags), OK)
    except Exception:  # noqa: BLE001  (decoding must never raise on garbage)
        return Decoded(None, "bad_length")
