"""Plans held between MPC calls, and a planner thread that never blocks the control loop.

A :class:`Plan` is an MPC's control sequence with its time base: ``commands (H, 2)`` (speed m/s,
steer rad), command ``j`` acting from ``t0 + j * step_dt`` s, where ``t0`` is the time of the
observation the plan started from (plus the MPC's ``command_delay``, the time it planned ahead).
Between MPC calls the loop sends :meth:`Plan.command_at` its own time, so it walks along the plan
instead of holding the first command; a plan older than the caller's limit is not used (the car
stops).

The planners run ``plan_fn(request) -> Plan``, with the same two calls: :meth:`submit` (hand over a
request) and :meth:`latest` (the newest finished plan, or None):

* :class:`InlinePlanner` runs it inside ``submit``, on the caller's thread (the loop waits for it);
* :class:`PlannerThread` runs it on a thread of its own. ``submit`` never waits: a request while one
  is being planned is refused (and counted), and the loop keeps the plan it has. An exception in
  ``plan_fn`` stops the thread and is raised in the loop's thread by its next ``latest`` call, as
  :class:`PlannerError`, so the loop stops the car and ends.

Standard library and NumPy only.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from hardware import confio

MODES = ("inline", "async")


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """When and where an MPC controller of the loop plans (``controller.params.planner``).

    ``mode``: ``inline`` runs the MPC on the loop's thread (each planning cycle lasts as long as the
    step); ``async`` on a thread of its own (:class:`PlannerThread`), so no cycle waits for it.
    ``every``: cycles from one plan request to the next (1: every cycle); between plans the loop
    sends the newest plan's command for its time. ``max_age``: s; a plan older than this (from its
    observation to the cycle's) is not used: the car stops until a fresh one comes."""

    mode: str = "inline"
    every: int = 1
    max_age: float = 0.3

    def check(self, path: str = "planner.") -> None:
        confio.require(self.mode in MODES, f"{path}mode", f"{self.mode!r} is not one of {', '.join(MODES)}")
        whole = isinstance(self.every, int) and not isinstance(self.every, bool)
        confio.require(whole, f"{path}every", f"{self.every!r} must be a whole number of cycles")
        confio.in_range(f"{path}every", self.every, 1, 1000)
        confio.in_range(f"{path}max_age", self.max_age, 0.0, 10.0, lo_open=True)


class PlannerError(Exception):
    """The planner's ``plan_fn`` raised (the original exception is its ``__cause__``). Not a
    RuntimeError: the control loop's command line prints its traceback (exit status 1) rather than
    one line for a setup failure."""


@dataclasses.dataclass(frozen=True)
class Plan:
    """``commands (H, 2)``: speed m/s and steer rad; command ``j`` acts on ``[t0 + j step_dt, t0 +
    (j + 1) step_dt)`` s. ``t_obs``: time (s) of the observation it was planned from; ``info``: what
    else the planner found (the MPC's info, read only when needed); ``seq``: 1 for a planner's first
    plan, then counting up."""

    t0: float
    step_dt: float
    commands: np.ndarray
    t_obs: float
    info: Any = None
    seq: int = 0

    def index_at(self, t: float) -> int | None:
        """The command acting at ``t`` s: ``floor((t - t0) / step_dt)``, 0 before ``t0`` (the plan
        arrived before its first command is due), None past the plan's last step."""
        j = max(0, math.floor((t - self.t0) / self.step_dt + 1e-9))
        return j if j < len(self.commands) else None

    def command_at(self, t: float) -> tuple[float, float] | None:
        """``(speed m/s, steer rad)`` acting at ``t`` s, or None past the plan's end."""
        j = self.index_at(t)
        if j is None:
            return None
        return float(self.commands[j, 0]), float(self.commands[j, 1])

    def age(self, t: float) -> float:
        """Seconds from the plan's observation to ``t``."""
        return t - self.t_obs


def _stats(latencies: list[float]) -> dict:
    if not latencies:
        return {"latency_ms_p50": None, "latency_ms_p95": None, "latency_ms_max": None}
    a = np.asarray(latencies) * 1e3
    return {
        "latency_ms_p50": float(np.percentile(a, 50)),
        "latency_ms_p95": float(np.percentile(a, 95)),
        "latency_ms_max": float(a.max()),
    }


class InlinePlanner:
    """Runs ``plan_fn`` in :meth:`submit`, on the caller's thread: the loop waits for every plan."""

    threaded = False

    def __init__(self, plan_fn: Callable[[Any], Plan]):
        self._fn = plan_fn
        self._plan: Plan | None = None
        self.submitted = self.refused = self.made = 0
        self.latencies: list[float] = []

    def submit(self, request) -> bool:
        self.submitted += 1
        start = time.monotonic()
        plan = self._fn(request)
        self.latencies.append(time.monotonic() - start)
        self.made += 1
        self._plan = dataclasses.replace(plan, seq=self.made)
        return True

    def latest(self) -> Plan | None:
        return self._plan

    @property
    def busy(self) -> bool:
        return False

    def stats(self) -> dict:
        return {"plans": self.made, "refused": self.refused, **_stats(self.latencies)}

    def close(self) -> None:
        pass


class PlannerThread:
    """Runs ``plan_fn`` on a daemon thread of its own; :meth:`submit` and :meth:`latest` hold a lock
    only to swap references, never while a plan is being made."""

    threaded = True

    def __init__(self, plan_fn: Callable[[Any], Plan], name: str = "planner"):
        self._fn = plan_fn
        self._cv = threading.Condition()
        self._request: Any = None
        self._pending = False
        self._busy = False
        self._closed = False
        self._plan: Plan | None = None
        self._error: BaseException | None = None
        self.submitted = self.refused = self.made = 0
        self.latencies: list[float] = []
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, request) -> bool:
        """Hands ``request`` to the thread; False (refused, nothing waits) while it is planning."""
        with self._cv:
            if self._busy or self._pending or self._closed:
                self.refused += 1
                return False
            self._request, self._pending = request, True
            self.submitted += 1
            self._cv.notify()
        return True

    def latest(self) -> Plan | None:
        """The newest finished plan (None before the first); raises :class:`PlannerError` once if
        ``plan_fn`` raised (the thread has stopped then)."""
        with self._cv:
            error, self._error = self._error, None
            plan = self._plan
        if error is not None:
            raise PlannerError(f"the planner thread failed: {type(error).__name__}: {error}") from error
        return plan

    @property
    def busy(self) -> bool:
        """Whether a request is waiting or being planned."""
        with self._cv:
            return self._busy or self._pending

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Waits until no request is waiting or being planned (True), or ``timeout`` s pass (False)."""
        end = None if timeout is None else time.monotonic() + timeout
        with self._cv:
            while self._busy or self._pending:
                left = None if end is None else end - time.monotonic()
                if left is not None and left <= 0:
                    return False
                self._cv.wait(left)
        return True

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._pending and not self._closed:
                    self._cv.wait()
                if self._closed:
                    return
                request, self._request = self._request, None
                self._pending, self._busy = False, True
            start = time.monotonic()
            try:
                plan = self._fn(request)
            except BaseException as e:  # noqa: BLE001  (handed to the loop's thread, which stops the car)
                with self._cv:
                    self._error, self._busy, self._closed = e, False, True
                    self._cv.notify_all()
                return
            latency = time.monotonic() - start
            with self._cv:
                self.made += 1
                self._plan = dataclasses.replace(plan, seq=self.made)
                self.latencies.append(latency)
                self._busy = False
                self._cv.notify_all()

    def stats(self) -> dict:
        with self._cv:
            return {"plans": self.made, "refused": self.refused, **_stats(list(self.latencies))}

    def close(self, timeout: float = 5.0) -> None:
        """Stops the thread after the plan it is making, if any (waits at most ``timeout`` s)."""
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout)
