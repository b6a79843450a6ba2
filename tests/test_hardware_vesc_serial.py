"""The ``vesc_serial`` adapter against a VESC emulator on a pseudo-terminal.

The emulator is written here, apart from the adapter and :mod:`hardware.vesc_uart`: it reads the
master side of a pty, frames the byte stream itself (start byte 2, length, payload, CRC16 big-endian,
end byte 3), checks every CRC with :func:`binascii.crc_hqx` (CRC-16/XMODEM), rejects malformed frames
and unknown or mis-sized commands, and records each command and keep-alive with its arrival time.
It also plays the firmware's part where the tests need it: it answers ``COMM_FW_VERSION`` and
``COMM_GET_APPCONF`` (the app configuration's layout before and after firmware 3.50) and, given an app
timeout, judges the motor as the firmware would: at rest once no packet came for that long.
The tests check the values (ERPM = gain x speed, servo = gain x steer + offset clipped, x 1000), the
keep-alive period, the motor zeroed on silence and held zero until a stop, the port closed, the
firmware timeout check, and the faults: the car process killed, stopped, or stopped together with its
guard, the serial line closed, and the pose stream killed mid-push.
"""

from __future__ import annotations

import binascii
import json
import os
import re
import select
import signal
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

COMMANDS = {8: ("rpm", ">i"), 12: ("servo", ">h"), 30: ("alive", ""), 0: ("fw_version", ""), 17: ("get_appconf", "")}


def make_frame(payload: bytes, crc: int | None = None, end: int = 3) -> bytes:
    """A short VESC frame built by hand (``crc``/``end`` override the correct values)."""
    crc = binascii.crc_hqx(payload, 0) if crc is None else crc
    return bytes([2, len(payload)]) + payload + crc.to_bytes(2, "big") + bytes([end])


def reply_frame(payload: bytes) -> bytes:
    """A frame the firmware sends (short or long, by payload size)."""
    crc = binascii.crc_hqx(payload, 0).to_bytes(2, "big")
    head = bytes([2, len(payload)]) if len(payload) < 256 else bytes([3]) + len(payload).to_bytes(2, "big")
    return head + payload + crc + b"\x03"


class VescEmulator:
    """The master side of a pty, decoding what the adapter writes to the slave (``path``). As the
    firmware: ``firmware`` (major, minor) and ``app_timeout_ms`` (None: no timeout) answer the queries
    (``answer=False``: it never answers), and the timeout decides :meth:`zero_at`."""

    def __init__(self, firmware=(5, 2), app_timeout_ms=None, answer=True):
        self.firmware, self.app_timeout_ms, self.answer = firmware, app_timeout_ms, answer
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
            except OSError:  # EIO: no process holds the slave side open (a new one may open it again)
                self.closed.set()
                self._stop.wait(0.01)
                continue
            self.closed.clear()
            self.feed(data, time.monotonic())

    def close_line(self) -> float:
        """Ends the line from the VESC's side (a cable pulled): the slave's writes fail from now on.
        Returns the time it closed."""
        self._stop.set()
        self._thread.join(2.0)
        os.close(self.master)
        self.master = None
        return time.monotonic()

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
                    if name in ("fw_version", "get_appconf") and self.answer:
                        os.write(self.master, reply_frame(self._reply(payload[0])))

    def _reply(self, command: int) -> bytes:
        if command == 0:  # major, minor, hardware name, UUID, pairing done
            return bytes([0, *self.firmware]) + b"410\x00" + bytes(12) + b"\x00"
        signature = b"\x1f\x2e\x3d\x4c" if tuple(self.firmware) >= (3, 50) else b""
        timeout = struct.pack(">I", self.app_timeout_ms or 0)
        brake = struct.pack(">f", 5.0)
        return bytes([17]) + signature + bytes([7]) + timeout + brake + bytes(range(256)) * 2  # a long reply

    def motor(self, t: float) -> int:
        """The ERPM the firmware drives at time ``t``: the last RPM command, or 0 once no packet came
        for the app timeout."""
        with self._lock:
            before = [(tr, n, v) for tr, n, v in self.records if tr <= t and n in ("rpm", "servo", "alive")]
        rpm = [v for _, n, v in before if n == "rpm"]
        if not rpm:
            return 0
        if self.app_timeout_ms is not None and t - before[-1][0] > self.app_timeout_ms / 1000.0:
            return 0
        return rpm[-1]

    def zero_at(self, since: float) -> float | None:
        """The first time from ``since`` at which :meth:`motor` is 0 (a stop arrived, or the app timeout
        ran out), or None."""
        with self._lock:
            times = [tr for tr, n, _ in self.records if tr >= since]
            ran_out = self.app_timeout_ms / 1000.0 + 1e-6 if self.app_timeout_ms else None
            late = [tr + ran_out for tr, _, _ in self.records] if ran_out else []
        for t in sorted([since, *times, *(x for x in late if x >= since)]):
            if self.motor(t) == 0:
                return t
        return None

    def _reject(self, why: str) -> None:
        self.rejected.append(why)
        del self.buf[0]  # resynchronise on the next byte

    def of(self, name: str, since: float = 0.0, until: float = float("inf")) -> list[tuple[float, int | None]]:
        with self._lock:
            return [(t, v) for t, n, v in self.records if n == name and since <= t < until]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        if self.master is not None:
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
    # replies, cut from a byte stream that arrives in pieces, stray bytes and a damaged frame between
    d = vesc_uart.Deframer()
    damaged = bytearray(vesc_uart.set_rpm(7))
    damaged[3] ^= 0x10
    stream = b"\x55" + bytes(damaged) + vesc_uart.set_rpm(5) + vesc_uart.frame(bytes([17]) + bytes(299))
    got = [p for i in range(0, len(stream), 7) for p in d.feed(stream[i : i + 7])]
    assert got == [bytes([8, 0, 0, 0, 5]), bytes([17]) + bytes(299)] and d.rejected >= 2
    assert vesc_uart.firmware_version(bytes([0, 5, 2]) + b"x") == (5, 2)
    conf = bytes([17, 0xAA, 0xBB, 0xCC, 0xDD, 1]) + (150).to_bytes(4, "big")
    assert vesc_uart.app_timeout_ms(conf, (5, 2)) == 150
    assert vesc_uart.app_timeout_ms(bytes([17, 1]) + (90).to_bytes(4, "big"), (3, 49)) == 90
    with pytest.raises(ValueError, match="COMM_GET_APPCONF"):
        vesc_uart.app_timeout_ms(bytes([12, 1, 2]), (5, 2))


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


def test_the_example_config_opens_the_port():
    """The example checks the VESC's own timeout (200 ms at most) before it drives."""
    spec = json.loads((Path(__file__).resolve().parents[1] / "hardware/examples/car_vesc_serial.json").read_text())
    assert spec["adapter"]["port"] == "/dev/ttyACM0" and spec["adapter"]["firmware_timeout"] == 0.2
    vesc = VescEmulator(app_timeout_ms=200)
    try:
        adapter = make_adapter({**spec["adapter"], "port": vesc.path})
        vesc.release_slave()
        adapter.apply(0.5, 0.1, False)
        adapter.close()
        assert vesc.closed.wait(5.0)
        assert [v for _, v in vesc.of("rpm")] == [expected_rpm(0.5), 0] and vesc.rejected == []
    finally:
        vesc.close()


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


@pytest.mark.parametrize("firmware", [(5, 2), (3, 40)])  # the app configuration with and without signature
def test_the_firmware_timeout_check_reads_the_vesc(firmware):
    for app_ms, ok in ((150, True), (200, True), (0, False), (500, False)):
        emu = VescEmulator(firmware=firmware, app_timeout_ms=app_ms)
        try:
            spec = {"kind": "vesc_serial", "port": emu.path, "firmware_timeout": 0.2}
            if ok:
                adapter = make_adapter(spec)
                emu.release_slave()
                assert adapter.firmware == {"firmware": f"{firmware[0]}.{firmware[1]}", "app_timeout_ms": app_ms}
                adapter.apply(0.5, 0.0, False)
                adapter.close()
                assert [v for _, v in emu.of("rpm")] == [expected_rpm(0.5), 0]
            else:
                with pytest.raises(ConfigError, match=r"adapter.firmware_timeout: .*App Settings > General > Timeout"):
                    make_adapter(spec)
            assert [n for _, n, _ in emu.records][:2] == ["fw_version", "get_appconf"] and emu.rejected == []
        finally:
            emu.close()
    silent = VescEmulator(answer=False)
    try:
        with pytest.raises(OSError, match="did not answer"):
            make_adapter({"kind": "vesc_serial", "port": silent.path, "firmware_timeout": 0.2})
    finally:
        silent.close()


# --- faults mid-push: the car process (receiver timeout 0.2 s) and its guard drive the emulator -------

TIMEOUT = 0.2  # the receiver's watchdog and the guard's silence timeout
MARGIN = 0.02  # the bound: the motor is at zero within TIMEOUT + MARGIN
KEY_ENV = {"PUSHJAX_TEST_KEY": "vesc-fault-test-key-0123456789"}


def _free_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _car(tmp_path, vesc, port, name="car"):
    cfg = tmp_path / f"{name}.json"
    adapter = {"kind": "vesc_serial", "port": vesc.path, "timeout": TIMEOUT}
    cfg.write_text(json.dumps({"port": port, "key_env": "PUSHJAX_TEST_KEY", "adapter": adapter}))
    car = Proc(["-m", "hardware.car", "--config", str(cfg)], env=KEY_ENV)
    car.wait_event("listening", 60)
    return car


class Stream:
    """A sender session streaming one command at 50 Hz from a thread of this process."""

    def __init__(self, port, speed=0.5, steer=0.1):
        import threading

        self.sender = CommandSender("127.0.0.1", port, KEY_ENV["PUSHJAX_TEST_KEY"].encode())
        self.speed, self.steer = speed, steer
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.wait(0.02):
            self.sender.send(self.speed, self.steer)

    def close(self):
        self._stop.set()
        self._thread.join(2.0)
        self.sender.close()


def _wait(cond, timeout):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


def _driving(vesc, since=0.0):
    return any(v == expected_rpm(0.5) for _, v in vesc.of("rpm", since))


def _guard_pid(car: Proc) -> int:
    """The guard: the car's child that runs hardware.vesc_guard."""
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
                cmdline = Path(f"/proc/{entry}/cmdline").read_bytes()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == car.popen.pid and b"hardware.vesc_guard" in cmdline:
                return int(entry)
    raise AssertionError("no guard process")


def test_a_sigkilled_car_process_leaves_the_motor_at_zero_and_a_restart_needs_a_new_session(vesc, tmp_path):
    port = _free_port()
    car = _car(tmp_path, vesc, port)
    vesc.release_slave()
    stream = again = fresh = None
    try:
        stream = Stream(port)
        assert _wait(lambda: _driving(vesc), 10.0)
        car.popen.kill()  # SIGKILL: no stop from the car process itself
        t_kill = time.monotonic()
        assert car.popen.wait(5) == -9
        assert _wait(lambda: vesc.zero_at(t_kill) is not None, 2.0)
        assert vesc.zero_at(t_kill) - t_kill <= TIMEOUT + MARGIN, vesc.zero_at(t_kill) - t_kill
        t_zero = vesc.zero_at(t_kill)
        print(f"SIGKILL car: motor at 0 after {1e3 * (t_zero - t_kill):.1f} ms")
        # the car is restarted on the same port while the old session keeps sending
        again = _car(tmp_path, vesc, port, "again")
        time.sleep(0.6)
        assert all(v == 0 for _, v in vesc.of("rpm", t_zero)), "the restarted car followed the old session"
        assert again.popen.poll() is None
        stream.close()
        stream = None
        t_new = time.monotonic()
        fresh = Stream(port)  # an operator starts the sender again: a new session
        assert _wait(lambda: _driving(vesc, t_new), 5.0)
    finally:
        for s in (stream, fresh):
            if s is not None:
                s.close()
        for p in (car, again):
            if p is not None:
                p.kill()
    assert vesc.rejected == []


def test_a_stopped_car_process_is_stopped_by_its_guard(vesc, tmp_path):
    """SIGSTOP freezes the car's receiver and watchdog; the guard, a process of its own, zeroes the
    motor within its timeout, and nothing restarts it when the car wakes up in the same session."""
    port = _free_port()
    car = _car(tmp_path, vesc, port)
    vesc.release_slave()
    stream = fresh = None
    try:
        stream = Stream(port)
        assert _wait(lambda: _driving(vesc), 10.0)
        os.kill(car.popen.pid, signal.SIGSTOP)
        t_stop = time.monotonic()
        try:
            time.sleep(TIMEOUT + 0.3)
            zero = vesc.zero_at(t_stop)
            assert zero is not None and zero - t_stop <= TIMEOUT + MARGIN, zero and zero - t_stop
            print(f"SIGSTOP car: motor at 0 after {1e3 * (zero - t_stop):.1f} ms")
            moving = [t for t, v in vesc.of("rpm", 0, zero) if v != 0]
            assert zero - moving[-1] >= TIMEOUT - 0.03  # not before the guard's timeout
            assert vesc.of("alive", zero) == []  # nor does anything keep a firmware timeout at bay
        finally:
            os.kill(car.popen.pid, signal.SIGCONT)
        t_cont = time.monotonic()
        time.sleep(0.5)  # the same session goes on: the car's receiver tripped, the guard latched
        assert all(v == 0 for _, v in vesc.of("rpm", zero))
        stream.close()
        stream = None
        fresh = Stream(port)
        assert _wait(lambda: _driving(vesc, t_cont), 5.0)
    finally:
        for s in (stream, fresh):
            if s is not None:
                s.close()
        car.kill()


def test_a_frozen_car_and_guard_leave_it_to_the_firmware_timeout(tmp_path):
    """Car process and guard both stopped (a frozen machine): no process can act, only the VESC's own
    app timeout (emulated here: 200 ms); nothing keeps it alive, so the motor is at zero within it."""
    vesc = VescEmulator(app_timeout_ms=int(TIMEOUT * 1000))
    port = _free_port()
    car = stream = None
    try:
        car = _car(tmp_path, vesc, port)
        vesc.release_slave()
        guard = _guard_pid(car)
        stream = Stream(port)
        assert _wait(lambda: _driving(vesc), 10.0)
        for pid in (guard, car.popen.pid):
            os.kill(pid, signal.SIGSTOP)
        t_stop = time.monotonic()
        try:
            time.sleep(TIMEOUT + 0.3)
            zero = vesc.zero_at(t_stop)
            assert zero is not None and zero - t_stop <= TIMEOUT + MARGIN
            print(f"SIGSTOP car and guard: firmware timeout at {1e3 * (zero - t_stop):.1f} ms")
            assert vesc.of("rpm", t_stop + 0.01) == [] and vesc.of("alive", t_stop + 0.01) == []
        finally:
            for pid in (car.popen.pid, guard):
                os.kill(pid, signal.SIGCONT)
        time.sleep(0.5)  # both wake up in the same session: the guard and the receiver stay stopped
        assert all(v == 0 for _, v in vesc.of("rpm", t_stop + 0.01))
    finally:
        if stream is not None:
            stream.close()
        if car is not None:
            car.kill()
        vesc.close()


def test_a_closed_serial_line_ends_the_car_and_the_firmware_timeout_stops_the_motor(tmp_path):
    """The VESC's line goes away mid-push (a USB cable pulled): nothing can reach the motor, so its
    stop is the firmware timeout's (200 ms, after the last packet that got through); the guard's next
    write fails and the car process ends with one error line, so nothing drives on."""
    vesc = VescEmulator(app_timeout_ms=int(TIMEOUT * 1000))
    port = _free_port()
    car = stream = None
    try:
        car = _car(tmp_path, vesc, port)
        vesc.release_slave()
        stream = Stream(port)
        assert _wait(lambda: _driving(vesc), 10.0)
        t_close = vesc.close_line()
        assert car.popen.wait(5) == 3
        assert vesc.zero_at(t_close) - t_close <= TIMEOUT + MARGIN
        print(f"serial line closed: firmware timeout at {1e3 * (vesc.zero_at(t_close) - t_close):.1f} ms")
        err = car.stderr()
        assert "car: error: adapter: the VESC guard ended" in err and "the serial line failed" in err
    finally:
        if stream is not None:
            stream.close()
        if car is not None:
            car.kill()
        vesc.close()


POSE_STREAM = r"""
import sys, time
from hardware.sender import PoseSender

sender = PoseSender("127.0.0.1", int(sys.argv[1]))
print('{"event": "streaming"}', flush=True)
while True:  # the bumper 9 cm behind the block, both at rest: the controller pushes at its speed
    sender.send((-0.31, 0.0, 0.0), (0.0, 0.0, 0.0))
    time.sleep(0.01)
"""


def test_a_killed_pose_stream_stops_the_push_latched(vesc, tmp_path):
    """Pose stream -> control loop -> car process -> guard -> VESC. The pose stream is SIGKILLed
    mid-push: the loop's poses go stale after max_age (0.1 s), it sends its latched stop, and the motor
    is at zero within the watchdog timeout + 20 ms; the stream coming back restarts nothing."""
    import socket

    port = _free_port()
    car = _car(tmp_path, vesc, port)
    vesc.release_slave()
    mocap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mocap.bind(("127.0.0.1", 0))
    loop_cfg = {
        "rate_hz": 50,
        "duration_s": 30,
        "goal": [1.5, 0.0],
        "pose_wait_s": 20,
        "source": {"kind": "mocap", "fd": mocap.fileno(), "max_age": 0.1},
        "sink": {"kind": "udp", "port": port, "key_env": "PUSHJAX_TEST_KEY"},
        "controller": {"name": "pure_pursuit", "params": {"speed": 0.5}},
        "log": {"path": str(tmp_path / "loop.jsonl")},
    }
    (tmp_path / "loop.json").write_text(json.dumps(loop_cfg))
    procs = [car]
    try:
        loop = Proc(
            ["-m", "hardware.control_loop", "--config", str(tmp_path / "loop.json")],
            env=KEY_ENV,
            pass_fds=(mocap.fileno(),),
        )
        procs.append(loop)
        loop.wait_event("ready", 60)
        poses = Proc(["-c", POSE_STREAM, str(mocap.getsockname()[1])])
        procs.append(poses)
        poses.wait_event("streaming", 30)
        assert _wait(lambda: _driving(vesc), 20.0), loop.stderr()
        time.sleep(0.3)
        poses.popen.kill()
        t_kill = time.monotonic()
        final = loop.wait_event("final", 10)
        assert _wait(lambda: vesc.zero_at(t_kill) is not None, 2.0)
        zero = vesc.zero_at(t_kill)
        assert zero is not None and zero - t_kill <= TIMEOUT + MARGIN, zero and zero - t_kill
        print(f"pose stream killed: motor at 0 after {1e3 * (zero - t_kill):.1f} ms")
        assert final["final_status"] == "pose_lost" and loop.popen.wait(10) == 0
        again = Proc(["-c", POSE_STREAM, str(mocap.getsockname()[1])])
        procs.append(again)
        again.wait_event("streaming", 30)
        time.sleep(0.5)
        assert all(v == 0 for _, v in vesc.of("rpm", zero))
        assert car.popen.poll() is None
    finally:
        for p in procs:
            p.kill()
        mocap.close()
