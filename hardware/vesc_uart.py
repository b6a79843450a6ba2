"""The VESC motor controller's UART packet format: the three commands the car sends, and the two
read-only queries that check the firmware's own command timeout (stdlib only).

A packet is ``start, length, payload, crc16, end``: start byte 2 with a one-byte length for payloads
under 256 bytes, start byte 3 with a two-byte big-endian length up to 65535; the CRC is CRC-16/XMODEM
(polynomial 0x1021, initial value 0, the one :func:`binascii.crc_hqx` computes) of the payload,
big-endian; the end byte is 3. A payload starts with its command id:

* ``COMM_SET_RPM`` (8): int32 big-endian electrical RPM (ERPM);
* ``COMM_SET_SERVO_POS`` (12): int16 big-endian servo position x 1000 (position in [0, 1]);
* ``COMM_ALIVE`` (30): no data; resets the firmware's command timeout;
* ``COMM_FW_VERSION`` (0): no data; the reply holds the firmware's major and minor version (bytes 1, 2);
* ``COMM_GET_APPCONF`` (17): no data; the reply is the app configuration. Its first fields have kept
  their place since firmware 1.0: the controller id (u8) and then ``timeout_msec`` (u32 big endian),
  the app command timeout that VESC Tool sets under App Settings > General > Timeout; firmware 3.50
  (2019) and later put a u32 signature first. Any command reaching the firmware (RPM, servo, alive)
  resets that timeout; once it runs out the firmware stops the motor (with the timeout brake current).
  0 turns it off.

Written here rather than taken from PyVESC: its last release (1.0.5, 2017) ships only a source archive
and depends on PyCRC, which is unmaintained too; the format is a few lines with ``binascii``.
"""

from __future__ import annotations

import binascii
import math
import struct

COMM_FW_VERSION = 0
COMM_SET_RPM = 8
COMM_SET_SERVO_POS = 12
COMM_GET_APPCONF = 17
COMM_ALIVE = 30
APPCONF_SIGNATURE_SINCE = (3, 50)  # firmware from which the app configuration starts with a signature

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


def request(command: int) -> bytes:
    """A query without data (``COMM_FW_VERSION``, ``COMM_GET_APPCONF``)."""
    return frame(bytes([command]))


class Deframer:
    """Cuts the bytes read from the VESC into payloads: ``feed(data)`` returns the payloads of the
    packets completed so far whose CRC and end byte are right, in order. Bytes that belong to no such
    packet are skipped (``rejected`` counts them), also when they look like the start of a packet that
    would never complete: a complete valid packet further on wins."""

    MAX_BUFFER = 2 * (MAX_PAYLOAD + 6)

    def __init__(self):
        self.buf = bytearray()
        self.rejected = 0

    def _packet_at(self, i: int) -> tuple[int, bytes] | None:
        """(end index, payload) of a complete valid packet starting at ``i``, else None."""
        buf = self.buf
        head = 2 if buf[i] == 2 else 3
        if len(buf) < i + head:
            return None
        n = buf[i + 1] if head == 2 else int.from_bytes(buf[i + 1 : i + 3], "big")
        end = i + head + n + 3
        if n == 0 or len(buf) < end or buf[end - 1] != 3:
            return None
        payload = bytes(buf[i + head : i + head + n])
        if crc16(payload) != int.from_bytes(buf[end - 3 : end - 1], "big"):
            return None
        return end, payload

    def feed(self, data: bytes) -> list[bytes]:
        self.buf += data
        out = []
        i = 0
        while i < len(self.buf):
            found = self._packet_at(i) if self.buf[i] in (2, 3) else None
            if found is None:
                i += 1
                continue
            end, payload = found
            self.rejected += i
            out.append(payload)
            del self.buf[:end]
            i = 0
        if len(self.buf) > self.MAX_BUFFER:
            self.rejected += len(self.buf)
            self.buf.clear()
        return out


def firmware_version(payload: bytes) -> tuple[int, int]:
    """(major, minor) from a ``COMM_FW_VERSION`` reply."""
    if len(payload) < 3 or payload[0] != COMM_FW_VERSION:
        raise ValueError(f"not a COMM_FW_VERSION reply: {payload[:8].hex()}")
    return payload[1], payload[2]


def app_timeout_ms(payload: bytes, version: tuple[int, int]) -> int:
    """The app command timeout (ms; 0: off) from a ``COMM_GET_APPCONF`` reply of firmware ``version``."""
    offset = 1 + (4 if tuple(version) >= APPCONF_SIGNATURE_SINCE else 0) + 1  # id, signature, controller id
    if len(payload) < offset + 4 or payload[0] != COMM_GET_APPCONF:
        raise ValueError(f"not a COMM_GET_APPCONF reply: {payload[:8].hex()}")
    return struct.unpack_from(">I", payload, offset)[0]
