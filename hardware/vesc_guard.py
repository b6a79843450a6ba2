"""The serial VESC's guard: a process of its own that is the one writer of the VESC's serial line.

The ``vesc_serial`` adapter opens the serial device and starts this module as a child process with the
open line as an inherited file descriptor (``--fd``) and its settings as one JSON argument
(``--settings``: ``timeout`` s, ``keepalive`` s, ``write_timeout`` s). Each stdin line is one command of
the car process, already mapped: ``{"erpm": ERPM, "servo": [0, 1], "stopped": bool}``. The guard writes
``COMM_SET_SERVO_POS`` and ``COMM_SET_RPM`` for it, and ``COMM_ALIVE`` every ``keepalive`` s while
commands are fresh (:mod:`hardware.vesc_uart`).

The VESC keeps its last command, so the guard zeroes the motor itself (:mod:`hardware.silence`):
``timeout`` s after the last line (the car process hung or stalled, even under SIGSTOP: the guard is
another process) it writes RPM 0 with the servo held and stops its keep-alives, so a firmware timeout
configured on the VESC acts as well; it holds the stop until a stop command arrives. End of input
(the car process ended, however it ended, SIGKILL included), SIGTERM, SIGINT and SIGHUP write the
same stop, wait until it is on the wire, and end the guard. A line that fails to write (the device
vanished, a write blocked for ``write_timeout`` s) ends it with status 3, after one line on stderr;
the car process then fails its next command and stops too. What no process can do: stop a motor whose
line is gone, or act while the whole machine is frozen; only the VESC's own app timeout covers those.

One line on stdout, ``{"event": "ready", ...}``, tells the adapter the guard is up; its reports go to
stderr (JSON lines ``{"event": "vesc_guard", ...}``). Standard library only.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import select
import signal
import sys
import termios
import time

from hardware import vesc_uart
from hardware.silence import SilenceGuard

EXIT_SETTINGS = 2
EXIT_WRITE = 3


def _emit(**event) -> None:
    print(json.dumps({"event": "vesc_guard", **event}), file=sys.stderr, flush=True)


def parse_command(line: bytes):
    """(erpm, servo, stopped) from one stdin line; None when malformed, non-finite or out of range
    (the caller stops for it)."""
    try:
        c = json.loads(line)
        erpm, servo, stopped = float(c["erpm"]), float(c["servo"]), c["stopped"]
    except (ValueError, TypeError, KeyError):
        return None
    if not isinstance(stopped, bool) or not (math.isfinite(erpm) and abs(erpm) <= vesc_uart.INT32_MAX):
        return None
    if not (math.isfinite(servo) and 0.0 <= servo <= 1.0):
        return None
    return erpm, servo, stopped


class Line:
    """The serial line (file descriptor ``fd``, non-blocking or not): whole frames, each written by one
    call where the device takes it, within ``write_timeout`` s or an OSError."""

    def __init__(self, fd: int, write_timeout: float):
        self.fd, self.write_timeout = fd, write_timeout
        self.servo: float | None = None  # the servo position last written: a stop holds it
        self.commands = self.keepalives = 0

    def _write(self, data: bytes) -> None:
        end = time.monotonic() + self.write_timeout
        view = memoryview(data)
        while view:
            try:
                n = os.write(self.fd, view)
            except BlockingIOError:
                n = 0
            view = view[n:]
            if view:
                left = end - time.monotonic()
                if left <= 0:
                    raise OSError(f"write to the VESC blocked for {self.write_timeout:g} s")
                select.select([], [self.fd], [], left)

    def command(self, erpm: float, servo: float) -> None:
        self._write(vesc_uart.set_servo(servo) + vesc_uart.set_rpm(erpm))
        self.servo = servo
        self.commands += 1

    def stop(self) -> bool:
        """RPM 0 with the servo held; False (nothing written) before any command."""
        if self.servo is None:
            return False
        self.command(0.0, self.servo)
        return True

    def alive(self) -> None:
        self._write(vesc_uart.alive())
        self.keepalives += 1

    def drain(self) -> None:
        try:
            termios.tcdrain(self.fd)  # the stop is on the wire before the guard ends
        except termios.error:
            pass


def run(fd: int, wake_fd: int, line: Line, guard: SilenceGuard, keepalive: float, stopping) -> int:
    """Reads commands from ``fd`` until end of input or a stop signal (``stopping()``, woken through
    ``wake_fd``); writes each one, or a stop when ``guard`` says so, and keep-alives while commands are
    fresh. Returns the exit status; the caller writes the final stop."""
    buf = b""
    counts = {"lines": 0, "replaced": 0, "malformed": 0}
    next_alive = time.monotonic()
    try:
        while not stopping():
            deadline = guard.deadline()  # None: silent or tripped, so no keep-alive either
            now = time.monotonic()
            wake = now + 0.5 if deadline is None else min(deadline, max(next_alive, now))
            readable, _, _ = select.select([fd, wake_fd], [], [], max(0.0, wake - now) + 1e-4)
            now = time.monotonic()
            if guard.expired(now):  # before this read: a burst after a stall still finds it tripped
                line.stop()
                _emit(state="tripped", reason="silence", timeout=guard.timeout)
            if wake_fd in readable:
                os.read(wake_fd, 512)
            if fd in readable:
                chunk = os.read(fd, 65536)
                if not chunk:
                    _emit(state="input_closed")
                    return 0
                *lines, buf = (buf + chunk).split(b"\n")
                for raw in lines:
                    cmd = parse_command(raw)
                    if cmd is None:
                        counts["malformed"] += 1
                        guard.trip()
                        line.stop()
                        continue
                    erpm, servo, stopped = cmd
                    counts["lines"] += 1
                    moving = not stopped and erpm != 0.0
                    if guard.command(now, moving):
                        line.command(0.0 if stopped else erpm, servo)
                    else:  # tripped: zero, servo held, until the car sends a stop
                        counts["replaced"] += 1
                        line.command(0.0, line.servo if line.servo is not None else servo)
            if guard.deadline() is not None and now >= next_alive:
                line.alive()
                next_alive = now + keepalive
        return 0
    finally:
        _emit(state="final", trips=guard.trips, commands=line.commands, keepalives=line.keepalives, **counts)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="hardware.vesc_guard", description=__doc__.splitlines()[0])
    p.add_argument("--fd", type=int, required=True, help="the open serial line (inherited)")
    p.add_argument("--settings", required=True, help="JSON object (written by the vesc_serial adapter)")
    args = p.parse_args(argv)
    control = os.fdopen(os.dup(1), "w")  # fd 1 is the adapter's, for the ready line only
    os.dup2(2, 1)
    try:
        settings = json.loads(args.settings)
        guard = SilenceGuard(float(settings["timeout"]))
        keepalive, write_timeout = float(settings["keepalive"]), float(settings["write_timeout"])
        os.fstat(args.fd)
    except (ValueError, TypeError, KeyError, OSError) as e:
        print(f"vesc guard: error: bad settings or descriptor: {e}", file=sys.stderr)
        return EXIT_SETTINGS
    line = Line(args.fd, write_timeout)
    stop = []
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)  # a signal wakes the select at once
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, lambda *_: stop.append(True))
    control.write(json.dumps({"event": "ready", "pid": os.getpid()}) + "\n")
    control.close()
    code = 0
    try:
        code = run(sys.stdin.fileno(), wake_r, line, guard, keepalive, lambda: bool(stop))
    except OSError as e:
        print(f"vesc guard: error: the serial line failed: {e}", file=sys.stderr)
        code = EXIT_WRITE
    finally:
        try:
            if line.stop():
                line.drain()
        except OSError:  # the line is gone: nothing more can reach the VESC
            code = EXIT_WRITE
    return code


if __name__ == "__main__":
    sys.exit(main())
