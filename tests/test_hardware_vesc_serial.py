"""The ``vesc_serial`` adapter against a VESC emulator on a pseudo-terminal.

The emulator is written here, apart from the adapter and :mod:`hardware.vesc_uart`: it reads the
master side of a pty, frames the byte stream itself (start byte 2, length, payload, CRC16 big-endian,
end byte 3), checks every CRC with :func:`binascii.crc_hqx` (CRC-16/XMODEM), rejects malformed frames
and unknown or mis-sized commands, and records each command and keep-alive with its arrival time.
The tests check the values (ERPM = gain x speed, servo = gain x steer + offset clipped, x 1000), the
keep-alive period, the motor zeroed on silence and held zero until a stop, and the port closed.
"""

from __future__ import annotations

import binascii
import json
import os
import re
import select
import struct
import sys
import threading
import time
import tty
from pathlib import Path

import pytest

from hardware import vesc_uart
from hardware.adapters import guarded_apply, make_adapter
from hardware.confio import ConfigError
from hardware.sender import CommandSender
from hardware.testing import Proc

serial = pytest.importorskip("serial", reason="pyserial not installed: pip install 'pushjax[vesc]'")

COMMANDS = {8: ("rpm", ">i"), 12: ("servo", ">h"), 30: ("alive", "")}


def make_frame(payload: bytes, crc: int | None = None, end: int = 3) -> bytes:
    """A short VESC frame built by hand (``crc``/``end`` override the correct values)."""
    crc = binascii.crc_hqx(payload, 0) if crc is None else crc
    return bytes([2, len(payload)]) + payload + crc.to_bytes(2, "big") + bytes([end])


class VescEmulator:
    """The master side of a pty, decoding what the adapter writes to the slave (``path``)."""

    def __init__(self):
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.path = os.ttyname(slave)
        self._slave = slave  # held until the adapter opened its own: then a hang-up means it closed
        self.buf = bytearray()
        self.records: list[tuple[float, str, int | None]] = []
        self.rejected: list[str] = []
        self._last_byte = 0.0
        self.closed = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def release_slave(self) -> None:
        os.close(self._slave)

    def _run(self) -> None:
        while not self._stop.is_set():
            if not select.select([self.master], [], [], 0.05)[0]:
                continue
            try:
                data = os.read(self.master, 4096)
            except OSError:  # EIO: no process holds the slave side open any more
                self.closed.set()
                return
            self.feed(data, time.monotonic())

    def feed(self, data: bytes, t: float) -> None:
        with self._lock:
            if self.buf and t - self._last_byte > 0.1:  # like the firmware: a stalled frame is dropped
                self.rejected.append(f"incomplete frame of {len(self.buf)} bytes")
                self.buf.clear()
            self._last_byte = t
            self.buf += data
            buf = self.buf
            while buf:
                if buf[0] != 2:
                    self._reject(f"start byte {buf[0]}")
                    continue
                if len(buf) < 2:
                    break
                n = buf[1]
                if n == 0:
                    self._reject("empty payload")
                    continue
                if len(buf) < n + 5:
                    break
                payload, crc, end = bytes(buf[2 : 2 + n]), int.from_bytes(buf[2 + n : 4 + n], "big"), buf[4 + n]
                if end != 3:
                    self._reject(f"end byte {end}")
                elif binascii.crc_hqx(payload, 0) != crc:
                    self._reject("crc")
                elif payload[0] not in COMMANDS or len(payload) != 1 + struct.calcsize(COMMANDS[payload[0]][1]):
                    self._reject(f"command {payload[0]} of {len(payload)} bytes")
                else:
                    name, fmt = COMMANDS[payload[0]]
                    value = struct.unpack(fmt, payload[1:])[0] if fmt else None
                    self.records.append((t, name, value))
                    del buf[: n + 5]

    def _reject(self, why: str) -> None:
        self.rejected.append(why)
        del self.buf[0]  # resynchronise on the next byte

    def of(self, name: str, since: float = 0.0, until: float = float("inf")) -> list[tuple[float, int | None]]:
        with self._lock:
            return [(t, v) for t, n, v in self.records if n == name and since <= t < until]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        os.close(self.master)
        try:
            os.close(self._slave)
        except OSError:
            pass


@pytest.fixture
def vesc():
    emulator = VescEmulator()
    yield emulator
    emulator.close()


def test_the_emulator_rejects_malformed_frames():
    """The checker must be able to fail: bad CRC, bad end byte, unknown or mis-sized commands and
    stray bytes are rejected, and a good frame after them still decodes."""
    emu = VescEmulator()
    try:
        rpm = bytes([8]) + struct.pack(">i", -1750)
        bad = [
            make_frame(rpm, crc=binascii.crc_hqx(rpm, 0) ^ 1),
            make_frame(rpm, end=4),
            make_frame(bytes([99, 1, 2])),
            make_frame(bytes([8, 0, 1])),
            b"\x55\xaa",
        ]
        for i, frame in enumerate(bad):  # a stray 2 inside a bad frame may start a false frame:
            emu.feed(frame, float(i))  # its remainder is dropped by the next, later, feed
        emu.feed(make_frame(rpm), 10.0)
        assert emu.records == [(10.0, "rpm", -1750)]
        assert {"crc", "end byte 4", "command 99 of 3 bytes", "command 8 of 3 bytes"} <= set(emu.rejected)
        assert "start byte 85" in emu.rejected
    finally:
        emu.close()


def test_vesc_uart_frames():
    assert vesc_uart.crc16(b"123456789") == 0x31C3  # the CRC-16/XMODEM check value
    assert vesc_uart.set_rpm(-1750.4) == make_frame(bytes([8]) + struct.pack(">i", -1750))
    assert vesc_uart.set_servo(0.645) == make_frame(bytes([12]) + struct.pack(">h", 645))
    assert vesc_uart.alive() == make_frame(bytes([30]))
    long = vesc_uart.frame(bytes(300))
    assert long[:3] == bytes([3, 1, 44]) and long[-3:] == binascii.crc_hqx(bytes(300), 0).to_bytes(2, "big") + b"\x03"
    for bad in (lambda: vesc_uart.set_rpm(float("nan")), lambda: vesc_uart.set_rpm(2.0**31)):
        with pytest.raises(ValueError, match="int32"):
            bad()
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        vesc_uart.set_servo(1.2)
    with pytest.raises(ValueError, match="payload"):
        vesc_uart.frame(b"")


GAIN, OFFSET, SERVO_GAIN, SERVO_OFFSET = -3500.0, 0.0, 0.95, 0.55  # the project's default mapping


def expected_rpm(speed: float, max_erpm: float = 3250.0) -> int:
    return round(max(-max_erpm, min(max_erpm, GAIN * speed + (OFFSET if speed else 0.0))))


def expected_servo(steer: float) -> int:
    return round(1000 * min(0.85, max(0.15, SERVO_GAIN * steer + SERVO_OFFSET)))


def _drive(adapter, speed, steer, stopped=False, ticks=10, hz=100.0):
    for _ in range(ticks):
        assert guarded_apply(adapter, speed, steer, stopped)
        time.sleep(1.0 / hz)


def test_vesc_serial_adapter_sends_mapped_commands_keepalives_and_stops_on_silence(vesc):
    timeout, keepalive = 0.25, 0.05
    adapter = make_adapter({"kind": "vesc_serial", "port": vesc.path, "timeout": timeout, "keepalive": keepalive})
    vesc.release_slave()
    closed = False
    try:
        commands = [(0.3, 0.0), (0.5, 0.2), (-0.4, -0.1), (0.6, 0.38), (0.6, -0.5), (1.2, 0.1), (0.0, 0.0)]
        t0 = time.monotonic()
        for speed, steer in commands:
            _drive(adapter, speed, steer)
        _drive(adapter, 0.7, 0.05, stopped=True, ticks=3)
        _drive(adapter, 0.45, 0.15, ticks=20)
        t_last = time.monotonic()
        time.sleep(timeout + 0.4)
        t_latched = time.monotonic()
        _drive(adapter, 0.6, -0.2, ticks=5)
        _drive(adapter, 0.0, -0.2, stopped=True, ticks=2)
        t_rearmed = time.monotonic()
        _drive(adapter, 0.35, 0.05, ticks=5)
        adapter.close()
        closed = True
        assert vesc.closed.wait(5.0), "the port was not closed"
    finally:
        if not closed:
            adapter.close()
    assert vesc.rejected == []
    rpm, servo = vesc.of("rpm"), vesc.of("servo")
    assert len(rpm) == len(servo) == 10 * 7 + 3 + 20 + 5 + 2 + 5 + 2  # + the stop on silence and on close
    driven = [(expected_servo(st), expected_rpm(sp)) for sp, st in commands]
    sent = [(s[1], r[1]) for s, r in zip(servo, rpm)]  # each command: servo first, then RPM
    assert sent[:70] == [pair for pair in driven for _ in range(10)]
    assert sent[70:73] == [(expected_servo(0.05), 0)] * 3  # a stop: RPM 0, the steering as commanded
    assert (850, -2100) in sent and (150, -2100) in sent and expected_rpm(1.2) == -3250  # clipped
    assert sent[73:93] == [(expected_servo(0.15), expected_rpm(0.45))] * 20

    # keep-alives at their period while commands flow, none once they stop
    alive = [t for t, _ in vesc.of("alive", t0, t_last)]
    gaps = sorted(b - a for a, b in zip(alive, alive[1:]))
    assert len(alive) >= 0.6 * (t_last - t0) / keepalive
    assert keepalive * 0.8 <= gaps[len(gaps) // 2] <= keepalive * 1.4 and gaps[-1] < 4 * keepalive
    stop = vesc.of("rpm", t_last, t_latched)
    assert len(stop) == 1 and stop[0][1] == 0
    assert timeout - 0.02 <= stop[0][0] - t_last <= timeout + 0.15
    assert vesc.of("servo", t_last, t_latched)[0][1] == expected_servo(0.15)  # steering held
    assert vesc.of("alive", stop[0][0], t_latched) == []
    # after the trip, moving commands stay at 0 (servo held) until a stop re-arms
    assert sent[94:99] == [(expected_servo(0.15), 0)] * 5
    assert sent[99:101] == [(expected_servo(-0.2), 0)] * 2
    assert sent[101:106] == [(expected_servo(0.05), expected_rpm(0.35))] * 5
    assert sent[-1] == (expected_servo(0.05), 0)  # close() leaves it stopped, steering held
    assert vesc.of("rpm", t_rearmed)[-1][1] == 0 and vesc.of("alive", t_rearmed)


def test_car_process_drives_the_vesc_over_serial(vesc, tmp_path):
    """The car config selects the adapter; the receiver's own watchdog zeroes the motor when the
    commands stop, and SIGTERM closes the port after a stop."""
    cfg = tmp_path / "car.json"
    cfg.write_text(json.dumps({"port": 0, "adapter": {"kind": "vesc_serial", "port": vesc.path}}))
    car = Proc(["-m", "hardware.car", "--config", str(cfg)])
    try:
        port = car.wait_event("listening", 60)["port"]
        vesc.release_slave()
        sender = CommandSender("127.0.0.1", port)
        end = time.monotonic() + 0.6
        while time.monotonic() < end:
            sender.send(0.5, 0.1)
            time.sleep(0.02)
        t_quiet = time.monotonic()
        time.sleep(0.5)
        sender.close()
        assert car.terminate() == 0
        assert vesc.closed.wait(5.0)
    finally:
        car.kill()
    assert vesc.rejected == []
    driving = [v for _, v in vesc.of("rpm", 0, t_quiet)]
    assert expected_rpm(0.5) in driving  # after the receiver's slew limit
    after = vesc.of("rpm", t_quiet)
    zero = [t for t, v in after if v == 0]
    assert zero and zero[0] - t_quiet <= 0.2 + 0.15  # the receiver's 0.2 s watchdog
    assert all(v == 0 for t, v in after if t >= zero[0])
    assert [v for _, v in vesc.of("servo")][-1] == expected_servo(0.1)
    assert vesc.of("alive")


def test_the_example_config_opens_the_port(vesc):
    spec = json.loads((Path(__file__).resolve().parents[1] / "hardware/examples/car_vesc_serial.json").read_text())
    assert spec["adapter"]["port"] == "/dev/ttyACM0"
    adapter = make_adapter({**spec["adapter"], "port": vesc.path})
    vesc.release_slave()
    adapter.apply(0.5, 0.1, False)
    adapter.close()
    assert vesc.closed.wait(5.0)
    assert [v for _, v in vesc.of("rpm")] == [expected_rpm(0.5), 0] and vesc.rejected == []


def test_vesc_serial_config_errors(vesc, monkeypatch):
    for spec, field in (
        ({"port": ""}, "adapter.port"),
        ({"baudrate": 115200.5}, "adapter.baudrate"),
        ({"timeout": 5.0}, "adapter.timeout"),
        ({"keepalive": 0.0}, "adapter.keepalive"),
        ({"max_erpm": -1.0}, "adapter.max_erpm"),
        ({"mapping": {"steer_to_servo_gain": 0.0}}, "adapter.mapping.steer_to_servo_gain"),
        ({"mapping": [1, 2]}, "adapter.mapping"),
        ({"rate": 50}, "adapter.rate"),
    ):
        with pytest.raises(ConfigError, match=re.escape(field)):
            make_adapter({"kind": "vesc_serial", "port": vesc.path, **spec})
    with pytest.raises(OSError, match="adapter.port: cannot open '/dev/no-such-vesc'"):
        make_adapter({"kind": "vesc_serial", "port": "/dev/no-such-vesc"})
    first = make_adapter({"kind": "vesc_serial", "port": vesc.path})
    try:
        with pytest.raises(OSError, match="cannot open"):  # exclusive: one owner of the VESC
            make_adapter({"kind": "vesc_serial", "port": vesc.path})
    finally:
        first.close()
    monkeypatch.setitem(sys.modules, "serial", None)  # as if pyserial were not installed
    with pytest.raises(ConfigError, match=re.escape("pip install 'pushjax[vesc]'")):
        make_adapter({"kind": "vesc_serial", "port": vesc.path})
