"""Packets of the car link: round trips, authentication, the CRC of unauthenticated packets, and
decoding that never raises."""

import math
import random
import struct
import zlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hardware import protocol
from hardware.protocol import Command, Pose, decode_command, decode_pose, encode_command, encode_pose

KEY = b"0123456789abcdef-test-key"


def test_command_round_trip_plain_and_authenticated():
    cmd = Command(42, 1700000000.25, 0.5, -0.2, protocol.FLAG_ARM, session=2**64 - 3, car_id=65535)
    for key in (None, KEY):
        data = encode_command(cmd, key)
        assert len(data) == protocol.COMMAND_BYTES + (protocol.TAG_BYTES if key else protocol.CRC_BYTES)
        d = decode_command(data, key)
        assert d.ok and d.reason == "ok"
        got = d.packet
        assert (got.seq, got.send_time, got.speed, got.steer) == (42, 1700000000.25, 0.5, -0.2)
        assert (got.session, got.car_id) == (2**64 - 3, 65535)
        assert got.arm and not got.stop and not got.open
        assert bool(got.flags & protocol.FLAG_AUTH) == (key is not None)


def test_pose_round_trip():
    pose = Pose(seq=7, time=12.5, car=(1.0, -2.0, 0.3), block=(1.3, -2.0, 3.1))
    for key in (None, KEY):
        d = decode_pose(encode_pose(pose, key), key)
        assert d.ok
        assert d.packet.car == (1.0, -2.0, 0.3) and d.packet.block == (1.3, -2.0, 3.1)
        assert d.packet.seq == 7 and d.packet.time == 12.5


def test_nan_is_encoded_as_is_for_the_receiver_to_reject():
    d = decode_command(encode_command(Command(1, 0.0, math.nan, math.inf)))
    assert d.ok and math.isnan(d.packet.speed) and math.isinf(d.packet.steer)


@pytest.mark.parametrize(
    "mutate, reason",
    [
        (lambda b: b[:-1], "bad_length"),
        (lambda b: b + b"x", "bad_length"),
        (lambda b: b"", "bad_length"),
        (lambda b: b"XXXX" + b[4:], "bad_magic"),
        (lambda b: b[:4] + bytes([9]) + b[5:], "bad_version"),
        (lambda b: b[:4] + bytes([1]) + b[5:], "old_version"),
        (lambda b: b[:5] + bytes([0x80]) + b[6:], "bad_flags"),
        (lambda b: b[:6] + b"\x01\x00" + b[8:], "bad_crc"),  # car_id changed after sealing
        (lambda b: b[:-4] + bytes(4), "bad_crc"),
    ],
)
def test_structural_rejections(mutate, reason):
    data = encode_command(Command(1, 2.0, 0.1, 0.1))
    assert decode_command(mutate(data)).reason == reason


def _reseal(data: bytes) -> bytes:
    """``data`` (an unauthenticated packet, maybe edited) with a correct CRC-32."""
    body = data[:-4]
    return body + struct.pack("<I", zlib.crc32(body))


@pytest.mark.parametrize(
    "flags",
    [
        protocol.FLAG_OPEN,  # an opening must be a stop
        protocol.FLAG_OPEN | protocol.FLAG_ARM,
        protocol.FLAG_ARM | protocol.FLAG_STOP,  # an arming stop contradicts itself
    ],
)
def test_contradictory_flags_are_refused_both_ways(flags):
    data = bytearray(encode_command(Command(1, 2.0, 0.0, 0.0)))
    data[5] = flags
    assert decode_command(_reseal(bytes(data))).reason == "bad_flags"
    with pytest.raises(ValueError, match="flags"):
        encode_command(Command(1, 2.0, 0.0, 0.0, flags))


def test_session_zero_and_a_pose_reserved_field_are_refused():
    data = bytearray(encode_command(Command(1, 2.0, 0.0, 0.0, session=5)))
    data[8:16] = bytes(8)
    assert decode_command(_reseal(bytes(data))).reason == "bad_session"
    pose = bytearray(encode_pose(Pose(1, 1.0, (0, 0, 0), (0, 0, 0))))
    pose[6:8] = b"\x01\x00"
    assert decode_pose(_reseal(bytes(pose))).reason == "bad_reserved"


def test_version_1_packets_fail_with_old_version():
    """A version 1 command (40 bytes, no trailer without a key) reads as ``old_version``."""
    v1 = struct.pack("<4sBBHQddd", b"PJXC", 1, protocol.FLAG_ARM, 0, 7, 1.0, 0.3, 0.0)
    assert decode_command(v1).reason == "old_version"
    assert decode_command(v1 + bytes(32), KEY).reason == "old_version"


def test_authentication_reasons():
    cmd = Command(5, 1.0, 0.2, 0.0)
    assert decode_command(encode_command(cmd), KEY).reason == "auth_missing"
    assert decode_command(encode_command(cmd, KEY), None).reason == "auth_unexpected"
    assert decode_command(encode_command(cmd, b"another-key-0123456"), KEY).reason == "auth_bad"
    tagged = bytearray(encode_command(cmd, KEY))
    tagged[20] ^= 0x01  # body changed after signing
    assert decode_command(bytes(tagged), KEY).reason == "auth_bad"
    # A pose packet is not a command, whatever its tag.
    assert decode_command(encode_pose(Pose(1, 1.0, (0, 0, 0), (0, 0, 0)), KEY), KEY).reason == "bad_magic"


@pytest.mark.parametrize("key", [KEY, None])
def test_every_single_bit_flip_is_rejected_signed_or_not(key):
    """With a key the HMAC catches it; on an unauthenticated link the CRC-32 does (it detects every
    error of up to 32 consecutive bits), so a flipped sign bit of speed never drives the car backwards."""
    data = encode_command(Command(9, 3.0, 0.3, 0.1, protocol.FLAG_ARM), key)
    for i in range(len(data) * 8):
        buf = bytearray(data)
        buf[i // 8] ^= 1 << (i % 8)
        assert not decode_command(bytes(buf), key).ok, i
    for data in (encode_pose(Pose(9, 3.0, (1, 2, 3), (4, 5, 6)), key),):
        for i in range(len(data) * 8):
            buf = bytearray(data)
            buf[i // 8] ^= 1 << (i % 8)
            assert not decode_pose(bytes(buf), key).ok, i


def test_random_multi_bit_damage_of_unauthenticated_packets_is_rejected():
    rng = random.Random(5)
    data = encode_command(Command(9, 3.0, 0.3, 0.1), None)
    for _ in range(5000):
        buf = bytearray(data)
        for _ in range(rng.randint(2, 6)):
            i = rng.randrange(len(buf) * 8)
            buf[i // 8] ^= 1 << (i % 8)
        if bytes(buf) != data:
            assert not decode_command(bytes(buf)).ok


def test_decoding_non_bytes_returns_a_reason():
    for junk in (None, 12, "text", [1, 2], object()):
        assert decode_command(junk).reason == "not_bytes"
        assert decode_pose(junk, KEY).reason == "not_bytes"


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200), st.booleans())
def test_garbage_never_raises(data, keyed):
    key = KEY if keyed else None
    for decode in (decode_command, decode_pose):
        d = decode(data, key)
        assert d.reason in protocol.REASONS
        assert (d.packet is not None) == d.ok


def test_random_mutations_never_raise():
    rng = random.Random(0)
    seeds = [encode_command(Command(1, 1.0, 0.1, 0.1), KEY), encode_pose(Pose(1, 1.0, (0, 0, 0), (1, 1, 1)))]
    for _ in range(3000):
        buf = bytearray(rng.choice(seeds))
        for _ in range(rng.randint(1, 4)):
            op = rng.random()
            if op < 0.4 and buf:
                buf[rng.randrange(len(buf))] = rng.randrange(256)
            elif op < 0.7:
                buf = buf[: rng.randrange(len(buf) + 1)]
            else:
                buf += bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
        for key in (None, KEY):
            assert decode_command(bytes(buf), key).reason in protocol.REASONS
            assert decode_pose(bytes(buf), key).reason in protocol.REASONS


def test_encode_rejects_bad_fields():
    with pytest.raises(ValueError, match="seq"):
        encode_command(Command(-1, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="seq"):
        encode_command(Command(2**64, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="flags"):
        encode_command(Command(1, 0.0, 0.0, 0.0, flags=0x40))
    with pytest.raises(ValueError, match="session"):
        encode_command(Command(1, 0.0, 0.0, 0.0, session=0))
    with pytest.raises(ValueError, match="car_id"):
        encode_command(Command(1, 0.0, 0.0, 0.0, car_id=65536))
    with pytest.raises(ValueError, match="key"):
        encode_command(Command(1, 0.0, 0.0, 0.0), key=b"")
    with pytest.raises(ValueError, match="pose.car"):
        encode_pose(Pose(1, 0.0, (0.0, 0.0), (0.0, 0.0, 0.0)))


def test_layout_is_little_endian_and_versioned():
    data = encode_command(Command(0x0102030405060708, 0.0, 0.0, 0.0, session=0x1112131415161718, car_id=0x2122))
    assert data[:4] == b"PJXC" and data[4] == protocol.VERSION == 2
    assert struct.unpack_from("<H", data, 6)[0] == 0x2122
    assert struct.unpack_from("<QQ", data, 8) == (0x1112131415161718, 0x0102030405060708)
    assert struct.unpack_from("<I", data, 48)[0] == zlib.crc32(data[:48])
