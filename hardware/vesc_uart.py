"""The VESC motor controller's UART packet format and the three commands the car sends (stdlib only).

A packet is ``start, length, payload, crc16, end``: start byte 2 with a one-byte length for payloads
under 256 bytes, start byte 3 with a two-byte big-endian length up to 65535; the CRC is CRC-16/XMODEM
(polynomial 0x1021, initial value 0, the one :func:`binascii.crc_hqx` computes) of the payload,
big-endian; the end byte is 3. A payload starts with its command id:

* ``COMM_SET_RPM`` (8): int32 big-endian electrical RPM (ERPM);
* ``COMM_SET_SERVO_POS`` (12): int16 big-endian servo position x 1000 (position in [0, 1]);
* ``COMM_ALIVE`` (30): no data; resets the firmware's command timeout.

Written here rather than taken from PyVESC: its last release (1.0.5, 2017) ships only a source archive
and depends on PyCRC, which is unmaintained too; the format is a few lines with ``binascii``.
"""

from __future__ import annotations

import binascii
import math
import struct

COMM_SET_RPM = 8
COMM_SET_SERVO_POS = 12
COMM_ALIVE = 30

INT32_MAX = 2**31 - 1
MAX_PAYLOAD = 65535


def crc16(payload: bytes) -> int:
    """CRC-16/XMODEM of ``payload`` (0x31C3 for ``b"123456789"``)."""
    return binascii.crc_hqx(payload, 0)


def frame(payload: bytes) -> bytes:
    """One packet around ``payload`` (1 to 65535 bytes)."""
    n = len(payload)
    if not 1 <= n <= MAX_PAYLOAD:
        raise ValueError(f"VESC payload of {n} bytes; allowed 1..{MAX_PAYLOAD}")
    head = struct.pack(">BB", 2, n) if n < 256 else struct.pack(">BH", 3, n)
    return head + payload + struct.pack(">HB", crc16(payload), 3)


def set_rpm(erpm: float) -> bytes:
    """The packet that sets the motor's speed to ``erpm`` (rounded to an integer, refused when
    non-finite or beyond int32)."""
    if not math.isfinite(erpm) or abs(erpm) > INT32_MAX:
        raise ValueError(f"set_rpm: ERPM {erpm!r} is not a finite int32")
    return frame(struct.pack(">Bi", COMM_SET_RPM, round(erpm)))


def set_servo(position: float) -> bytes:
    """The packet that moves the steering servo to ``position`` in [0, 1] (sent as milli-units)."""
    if not (math.isfinite(position) and 0.0 <= position <= 1.0):
        raise ValueError(f"set_servo: position {position!r} is outside [0, 1]")
    return frame(struct.pack(">Bh", COMM_SET_SERVO_POS, round(position * 1000.0)))


def alive() -> bytes:
    """The keep-alive packet."""
    return frame(bytes([COMM_ALIVE]))
