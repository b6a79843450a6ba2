"""Test tools for the car link: a recording adapter and bounded subprocess helpers (loopback only)."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time

from hardware.adapters.base import Adapter

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class RecordingAdapter(Adapter):
    """Keeps every applied ``(mono s, speed m/s, steer rad, stopped)``; ``non_finite`` counts NaN/inf
    values that reached it (must stay 0)."""

    name = "recording"

    def __init__(self):
        self.calls: list[tuple[float, float, float, bool]] = []
        self.non_finite = 0
        self.closed = False
        self._lock = threading.Lock()

    def apply(self, speed: float, steer: float, stopped: bool) -> None:
        if not (math.isfinite(speed) and math.isfinite(steer)):
            self.non_finite += 1
        with self._lock:
            self.calls.append((time.monotonic(), speed, steer, stopped))

    def snapshot(self) -> list[tuple[float, float, float, bool]]:
        with self._lock:
            return list(self.calls)

    def close(self) -> None:
        self.closed = True


class Proc:
    """A child Python process (``python -m module ...``; ``python``: the interpreter, this one by
    default) whose stdout JSON lines are collected by a reader thread. Always ended by :meth:`kill`
    (use it in ``finally``)."""

    def __init__(self, args: list[str], env: dict | None = None, pass_fds=(), python: str = sys.executable):
        env = {**os.environ, **(env or {})}
        # the child finds this checkout's hardware package even when it is not installed
        env["PYTHONPATH"] = os.pathsep.join(p for p in (_ROOT, env.get("PYTHONPATH")) if p)
        self.popen = subprocess.Popen(
            [python, *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            pass_fds=pass_fds,
        )
        self.events: list[dict] = []
        self.lines: list[str] = []
        self._cv = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.popen.stdout:
            with self._cv:
                self.lines.append(line)
                try:
                    self.events.append(json.loads(line))
                except json.JSONDecodeError:
                    pass
                self._cv.notify_all()

    def wait_event(self, name: str, timeout: float) -> dict:
        """The first stdout event ``{"event": name, ...}``; raises TimeoutError after ``timeout`` s."""
        end = time.monotonic() + timeout
        with self._cv:
            while True:
                for e in self.events:
                    if e.get("event") == name:
                        return e
                left = end - time.monotonic()
                if left <= 0 or (self.popen.poll() is not None and not self._reader.is_alive()):
                    raise TimeoutError(f"no '{name}' event from {self.popen.args[1:3]}; stderr: {self.stderr()}")
                self._cv.wait(min(left, 0.1))

    def stderr(self) -> str:
        if self.popen.poll() is None:
            return "(running)"
        return self.popen.stderr.read()[-2000:] if self.popen.stderr else ""

    def terminate(self, timeout: float = 10.0, sig: int = signal.SIGTERM) -> int:
        """``sig`` (SIGTERM), then wait (SIGKILL after ``timeout`` s); returns the exit code."""
        if self.popen.poll() is None:
            self.popen.send_signal(sig)
        try:
            return self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            return self.popen.wait(5.0)

    def kill(self) -> None:
        """SIGKILL if still running, and reap."""
        if self.popen.poll() is None:
            self.popen.kill()
        try:
            self.popen.wait(5.0)
        except subprocess.TimeoutExpired:
            pass
        self._reader.join(timeout=2.0)
