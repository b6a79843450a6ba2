"""Direct VESC adapter: the car process drives the motor controller over its serial line, no ROS.

Speed and steering go through the MuSHR mapping (:class:`hardware.adapters.mushr.MushrMapping`) to
``COMM_SET_RPM`` and ``COMM_SET_SERVO_POS`` packets (:mod:`hardware.vesc_uart`) on a serial device
such as ``/dev/ttyACM0`` (pyserial: ``pip install 'pushjax[vesc]'``). The ERPM is clipped to
``max_erpm`` (the MuSHR VESC driver's ``speed_max`` of 3250), the limit the ROS driver would apply.

The adapter opens the port and hands it to a guard process of its own (:mod:`hardware.vesc_guard`),
the one writer of the line, which gets one line per command over a pipe. The guard sends
``COMM_ALIVE`` every ``keepalive`` s while commands are fresh, zeroes the motor (servo held) once no
command came for ``timeout`` s, and zeroes it when its input closes: a car process that hangs, is
stopped (SIGSTOP) or killed (SIGKILL) cannot leave the motor running, which the car's own receiver
could not promise. Keep-alives stop with the commands, so they never keep the firmware's own timeout
(where one is configured) from acting on a frozen guard or machine. After such a stop the guard sends
RPM 0 until a command of ERPM 0 arrives (:mod:`hardware.silence`).

``firmware_timeout`` (s, or None): at start, ask the VESC for its firmware version and app
configuration (read only) and refuse to run unless its own command timeout is on and at most this
long. The adapter never writes the configuration (that is VESC Tool's job: App Settings > General >
Timeout, then "write app configuration").
"""

from __future__ import annotations

import json
import os
import select
import subprocess
import sys
import time
from pathlib import Path

from hardware import vesc_uart
from hardware.adapters.base import Adapter
from hardware.adapters.mushr import load_mapping
from hardware.confio import ConfigError, in_range, require

# This checkout first on the guard's sys.path: the guard must run the code the adapter belongs to.
_ROOT = str(Path(__file__).resolve().parents[2])
_BOOT = "import sys; sys.path.insert(0, sys.argv.pop(1)); from hardware.vesc_guard import main; sys.exit(main())"
FIRMWARE_REPLY_S = 1.0  # how long a VESC may take to answer a query


class VescGuardError(OSError):
    """The guard process did not start, or ended while the car still drove through it."""


def read_firmware_timeout(port, wait: float = FIRMWARE_REPLY_S) -> dict:
    """Asks the VESC on the open pyserial ``port`` for its firmware version and app command timeout:
    ``{"firmware": "major.minor", "app_timeout_ms": int}`` (0: off). Raises OSError without an answer."""
    deframer = vesc_uart.Deframer()
    port.reset_input_buffer()

    def ask(command: int) -> bytes:
        port.write(vesc_uart.request(command))
        end = time.monotonic() + wait
        while time.monotonic() < end:
            for payload in deframer.feed(port.read(4096)):
                if payload[0] == command:
                    return payload
            time.sleep(0.005)
        raise OSError(f"adapter.firmware_timeout: the VESC did not answer command {command} within {wait:g} s")

    version = vesc_uart.firmware_version(ask(vesc_uart.COMM_FW_VERSION))
    timeout_ms = vesc_uart.app_timeout_ms(ask(vesc_uart.COMM_GET_APPCONF), version)
    return {"firmware": f"{version[0]}.{version[1]}", "app_timeout_ms": timeout_ms}


class VescSerialAdapter(Adapter):
    """Commands the VESC on ``port`` at ``baudrate`` (8N1; a USB VESC ignores the rate) through the
    guard process. ``timeout``: s of silence before the guard zeroes the motor; ``keepalive``: s
    between keep-alives; ``max_erpm``: |ERPM| ceiling; ``write_timeout``: s a write may block before
    it fails; ``mapping``: the MuSHR gains; ``firmware_timeout``: the longest app timeout (s) the VESC
    must have set, checked at start (None: not checked); ``start_timeout``: s to wait for the guard.
    ``firmware`` holds what the check read; ``dropped`` counts commands the guard was too slow to take
    (its pipe was full)."""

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
        firmware_timeout: float | None = None,
        start_timeout: float = 10.0,
    ):
        require(isinstance(port, str) and port.strip() != "", "adapter.port", f"expected a device path, got {port!r}")
        require(isinstance(baudrate, int) and not isinstance(baudrate, bool), "adapter.baudrate", "expected an integer")
        in_range("adapter.baudrate", baudrate, 1200, 4_000_000)
        in_range("adapter.timeout", timeout, 0.02, 2.0)
        in_range("adapter.keepalive", keepalive, 0.01, 1.0)
        in_range("adapter.max_erpm", max_erpm, 0.0, 100_000.0, lo_open=True)
        in_range("adapter.write_timeout", write_timeout, 0.0, 1.0, lo_open=True)
        if firmware_timeout is not None:
            in_range("adapter.firmware_timeout", firmware_timeout, 0.001, 60.0)
        in_range("adapter.start_timeout", start_timeout, 0.0, 120.0, lo_open=True)
        self.mapping = load_mapping(mapping)
        self.max_erpm = float(max_erpm)
        self.dropped = 0
        self.firmware: dict | None = None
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
        self._proc = None
        try:
            if firmware_timeout is not None:
                self.firmware = self._check_firmware(float(firmware_timeout))
            settings = {"timeout": float(timeout), "keepalive": float(keepalive), "write_timeout": float(write_timeout)}
            fd = self._port.fileno()
            self._proc = subprocess.Popen(
                [sys.executable, "-c", _BOOT, _ROOT, "--fd", str(fd), "--settings", json.dumps(settings)],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                bufsize=0,
                pass_fds=(fd,),
                start_new_session=True,  # a Ctrl-C meant for the car must not end it before the car's stop
            )
            self.ready = self._wait_ready(float(start_timeout))
        except BaseException:
            self.close()
            raise
        self._in = self._proc.stdin.fileno()
        os.set_blocking(self._in, False)  # a stuck guard makes the car drop lines, never stall

    def _check_firmware(self, most: float) -> dict:
        try:
            found = read_firmware_timeout(self._port)
        except (ValueError, OSError) as e:  # no answer, or not the reply expected (not a VESC?)
            raise OSError(f"adapter.firmware_timeout: cannot read the VESC's app timeout: {e}") from None
        ms = found["app_timeout_ms"]
        if not 0 < ms <= most * 1000.0:
            state = "off (0 ms)" if ms == 0 else f"{ms} ms"
            raise ConfigError(
                f"adapter.firmware_timeout: the VESC's own command timeout (firmware {found['firmware']}) is "
                f"{state}; set it to at most {most * 1000.0:g} ms in VESC Tool (App Settings > General > "
                f"Timeout, then write the app configuration), or set firmware_timeout to null"
            )
        return found

    def _wait_ready(self, timeout: float) -> dict:
        """The guard's ready event; raises VescGuardError when it exits or stays silent for ``timeout`` s."""
        out, buf, end = self._proc.stdout, b"", time.monotonic() + timeout
        try:
            while b"\n" not in buf:
                left = end - time.monotonic()
                if left <= 0:
                    raise VescGuardError(f"adapter: the VESC guard was not ready within {timeout:g} s")
                if select.select([out], [], [], left)[0]:
                    chunk = os.read(out.fileno(), 4096)
                    if not chunk:
                        code = self._proc.wait(5.0)
                        raise VescGuardError(f"adapter: the VESC guard exited with status {code} (its error is above)")
                    buf += chunk
        finally:
            out.close()  # the guard writes nothing else there
        event = json.loads(buf.split(b"\n")[0])
        if event.get("event") != "ready":
            raise VescGuardError(f"adapter: unexpected first line from the VESC guard: {event!r}")
        return event

    def _erpm(self, speed: float) -> float:
        erpm = self.mapping.erpm(speed)
        return max(-self.max_erpm, min(self.max_erpm, erpm))

    def apply(self, speed: float, steer: float, stopped: bool) -> None:
        erpm = 0.0 if stopped else self._erpm(speed)
        line = json.dumps({"erpm": erpm, "servo": self.mapping.servo(steer), "stopped": stopped}).encode() + b"\n"
        try:
            os.write(self._in, line)  # below PIPE_BUF: written whole or not at all
        except BlockingIOError:
            self.dropped += 1
        except BrokenPipeError:
            raise VescGuardError(f"adapter: the VESC guard ended (status {self._proc.poll()})") from None

    def close(self) -> None:
        """Closes the guard's input (it writes the stop and waits until it is on the wire), waits for
        the guard, then closes the port."""
        try:
            if self._proc is not None:
                if self._proc.stdin and not self._proc.stdin.closed:
                    self._proc.stdin.close()
                for sig, wait in ((None, 3.0), ("terminate", 2.0), ("kill", 5.0)):
                    if sig is not None:
                        getattr(self._proc, sig)()
                    try:
                        self._proc.wait(wait)
                        break
                    except subprocess.TimeoutExpired:
                        continue
        finally:
            self._port.close()
