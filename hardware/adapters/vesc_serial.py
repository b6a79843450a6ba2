"""Direct VESC adapter: the car process drives the motor controller over its serial line, no ROS.

Speed and steering go through the MuSHR mapping (:class:`hardware.adapters.mushr.MushrMapping`) to
``COMM_SET_RPM`` and ``COMM_SET_SERVO_POS`` packets (:mod:`hardware.vesc_uart`) on a serial device
such as ``/dev/ttyACM0`` (pyserial: ``pip install 'pushjax[vesc]'``). The ERPM is clipped to
``max_erpm`` (the MuSHR VESC driver's ``speed_max`` of 3250), the limit the ROS driver would apply.

A thread of its own sends ``COMM_ALIVE`` every ``keepalive`` s while commands are fresh, and zeroes
the motor (servo held) once no command came for ``timeout`` s: the car's loop may stall in a way its
receiver cannot see, and the VESC keeps its last command. Keep-alives stop with the commands, so they
never keep the firmware's own timeout (where one is configured) from acting on a frozen process.
After such a stop the adapter sends RPM 0 until a command of ERPM 0 arrives (:mod:`hardware.silence`).
"""

from __future__ import annotations

import threading
import time

from hardware import vesc_uart
from hardware.adapters.base import Adapter
from hardware.adapters.mushr import load_mapping
from hardware.confio import ConfigError, in_range, require
from hardware.silence import SilenceGuard


class VescSerialAdapter(Adapter):
    """Commands the VESC on ``port`` at ``baudrate`` (8N1; a USB VESC ignores the rate). ``timeout``:
    s of silence before the adapter zeroes the motor; ``keepalive``: s between keep-alives;
    ``max_erpm``: |ERPM| ceiling; ``write_timeout``: s a write may block before it fails; ``mapping``:
    the MuSHR gains. ``commands`` and ``keepalives`` count the packets sent, ``guard.trips`` the stops on
    silence."""

    name = "vesc_serial"

    def __init__(
        self,
        port: str = "/dev/ttyACM0",
        baudrate: int = 115200,
        mapping: dict | None = None,
        timeout: float = 0.2,
        keepalive: float = 0.1,
        max_erpm: float = 3250.0,
        write_timeout: float = 0.05,
    ):
        require(isinstance(port, str) and port.strip() != "", "adapter.port", f"expected a device path, got {port!r}")
        require(isinstance(baudrate, int) and not isinstance(baudrate, bool), "adapter.baudrate", "expected an integer")
        in_range("adapter.baudrate", baudrate, 1200, 4_000_000)
        in_range("adapter.timeout", timeout, 0.02, 2.0)
        in_range("adapter.keepalive", keepalive, 0.01, 1.0)
        in_range("adapter.max_erpm", max_erpm, 0.0, 100_000.0, lo_open=True)
        in_range("adapter.write_timeout", write_timeout, 0.0, 1.0, lo_open=True)
        self.mapping = load_mapping(mapping)
        self.keepalive, self.max_erpm = float(keepalive), float(max_erpm)
        try:
            import serial  # optional dependency: only this adapter needs pyserial
        except ImportError:
            raise ConfigError(
                "adapter 'vesc_serial' needs pyserial: pip install 'pushjax[vesc]' (or pip install pyserial)"
            ) from None
        try:
            # exclusive: a second process (another car, a stray VESC tool) cannot open the port too
            self._port = serial.Serial(port, baudrate, timeout=0, write_timeout=write_timeout, exclusive=True)
        except (serial.SerialException, OSError, ValueError) as e:
            raise OSError(f"adapter.port: cannot open '{port}': {e}") from None
        self._lock = threading.Lock()  # the car's loop and the keep-alive thread share the port
        self.guard = SilenceGuard(timeout)
        self._servo = self.mapping.servo(0.0)  # the servo position last sent: a stop holds it
        self.commands = self.keepalives = 0
        self.error: OSError | None = None  # what ended the keep-alive thread, if anything did
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="vesc-keepalive", daemon=True)
        self._thread.start()

    def _erpm(self, speed: float) -> float:
        erpm = self.mapping.erpm(speed)
        return max(-self.max_erpm, min(self.max_erpm, erpm))

    def _write(self, data: bytes) -> None:
        self._port.write(data)  # raises on a write timeout or a vanished device (both OSErrors)

    def _send_command(self, erpm: float, servo: float) -> None:
        self._write(vesc_uart.set_servo(servo) + vesc_uart.set_rpm(erpm))
        self._servo = servo
        self.commands += 1

    def apply(self, speed: float, steer: float, stopped: bool) -> None:
        erpm = 0.0 if stopped else self._erpm(speed)
        servo = self.mapping.servo(steer)
        with self._lock:
            if not self.guard.command(time.monotonic(), moving=erpm != 0.0):
                erpm, servo = 0.0, self._servo  # tripped: zero, servo held, until the car sends a stop
            self._send_command(erpm, servo)

    def _watch(self) -> None:
        next_alive = time.monotonic()
        try:
            while not self._closing.is_set():
                with self._lock:
                    now = time.monotonic()
                    if self.guard.expired(now):
                        self._send_command(0.0, self._servo)
                    deadline = self.guard.deadline()  # None: silent or tripped, so no keep-alive either
                    if deadline is not None and now >= next_alive:
                        self._write(vesc_uart.alive())
                        self.keepalives += 1
                        next_alive = now + self.keepalive
                    wake = now + self.keepalive if deadline is None else min(next_alive, deadline)
                self._closing.wait(max(0.0, wake - time.monotonic()) + 1e-4)
        except OSError as e:  # the port failed: the next apply raises too and ends the car
            self.error = e

    def close(self) -> None:
        self._closing.set()
        self._thread.join(timeout=2.0)
        try:
            with self._lock:
                self._send_command(0.0, self._servo)
                self._port.flush()  # the stop is on the wire before the port closes
        finally:
            self._port.close()
