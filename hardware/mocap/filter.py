"""What every pose source does with a body's samples: reject jumps, re-acquire, keep statistics.

A capture system can swap two similar rigid bodies, fit a body to stray markers for a frame, or lose
it and find it again elsewhere. :class:`JumpFilter` refuses a sample whose distance from the last
accepted one exceeds what the body can move in the time between them, ``max_speed`` m/s x dt plus
``position_margin`` m (noise), or whose heading changed by more than ``max_yaw_rate`` rad/s x dt plus
``yaw_margin`` rad. A real relocation (the block picked up and put down elsewhere, the car carried back
to its start) must not be refused forever: after ``reacquire`` consecutive refused samples that are
consistent with one another (each within the same bounds of the one before), the filter takes the new
place as the truth. A sample older than the last accepted one is refused as ``old``.

:class:`BodyStats` keeps one body's counts and, over the last ``window`` s, its rate (accepted samples
per second) and latency (receive time minus capture time, where the protocol gives a capture time).

Standard library only.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import Mapping

from hardware.confio import in_range, require
from hardware.mocap.frames import wrap_angle


@dataclasses.dataclass(frozen=True)
class FilterConfig:
    """Jump bounds (see the module docstring). ``enabled: false`` accepts every finite sample."""

    enabled: bool = True
    max_speed: float = 2.0  # m/s: the MuSHR car tops out near 0.93 m/s; the block rides with it
    max_yaw_rate: float = 6.0  # rad/s
    position_margin: float = 0.05  # m
    yaw_margin: float = 0.3  # rad
    reacquire: int = 5  # consistent refused samples before a relocation is taken

    def check(self, path: str = "source.filter") -> None:
        require(isinstance(self.enabled, bool), f"{path}.enabled", f"expected true/false, got {self.enabled!r}")
        in_range(f"{path}.max_speed", self.max_speed, 0.0, 100.0, lo_open=True)
        in_range(f"{path}.max_yaw_rate", self.max_yaw_rate, 0.0, 1000.0, lo_open=True)
        in_range(f"{path}.position_margin", self.position_margin, 0.0, 10.0)
        in_range(f"{path}.yaw_margin", self.yaw_margin, 0.0, math.pi)
        require(
            isinstance(self.reacquire, int) and not isinstance(self.reacquire, bool) and 1 <= self.reacquire <= 1000,
            f"{path}.reacquire",
            f"{self.reacquire!r} is out of range; allowed an integer in [1, 1000]",
        )


def filter_config(spec: Mapping | None, path: str = "source.filter") -> FilterConfig:
    """A checked :class:`FilterConfig` from a config mapping (missing fields: defaults)."""
    require(spec is None or isinstance(spec, Mapping), path, f"expected an object, got {spec!r}")
    names = {f.name for f in dataclasses.fields(FilterConfig)}
    for key in spec or {}:
        require(key in names, f"{path}.{key}", f"unknown field; expected one of {', '.join(sorted(names))}")
    cfg = FilterConfig(**dict(spec or {}))
    cfg.check(path)
    return cfg


class JumpFilter:
    """One body's jump test. ``offer(t, pose)`` returns ``"accepted"``, ``"reacquired"`` (a
    relocation taken after ``reacquire`` consistent samples), ``"rejected"`` or ``"old"``."""

    def __init__(self, cfg: FilterConfig = FilterConfig()):
        self.cfg = cfg
        self.last: tuple[float, tuple[float, float, float]] | None = None  # (t s, pose) last accepted
        self._candidate: tuple[float, tuple[float, float, float]] | None = None
        self._candidate_n = 0

    def _consistent(self, t0: float, p0, t1: float, p1) -> bool:
        dt = max(0.0, t1 - t0)
        c = self.cfg
        step = math.hypot(p1[0] - p0[0], p1[1] - p0[1])
        turn = abs(wrap_angle(p1[2] - p0[2]))
        return step <= c.max_speed * dt + c.position_margin and turn <= c.max_yaw_rate * dt + c.yaw_margin

    def offer(self, t: float, pose: tuple[float, float, float]) -> str:
        if self.last is not None and t < self.last[0]:
            return "old"
        if not self.cfg.enabled or self.last is None or self._consistent(*self.last, t, pose):
            self.last, self._candidate, self._candidate_n = (t, pose), None, 0
            return "accepted"
        if self._candidate is not None and self._consistent(*self._candidate, t, pose):
            self._candidate_n += 1
        else:
            self._candidate_n = 1
        self._candidate = (t, pose)
        if self._candidate_n >= self.cfg.reacquire:
            self.last, self._candidate, self._candidate_n = (t, pose), None, 0
            return "reacquired"
        return "rejected"


class BodyStats:
    """One body's counts, and its rate and latency over the last ``window`` s (receive times on the
    monotonic clock). Counts: ``received`` (every sample for the body), ``accepted``, ``rejected``
    (jumps), ``reacquired``, ``old`` (older than the last accepted), ``invalid`` (tracking lost,
    non-finite values, no orientation), ``dropped`` (samples the transport knows it lost: gaps in frame
    or sequence numbers)."""

    COUNTS = ("received", "accepted", "rejected", "reacquired", "old", "invalid", "dropped")

    def __init__(self, window: float = 1.0):
        self.window = window
        self.counts = dict.fromkeys(self.COUNTS, 0)
        self._accepted: deque[float] = deque()  # receive times, monotonic s
        self._latency: deque[tuple[float, float]] = deque()  # (receive time, latency s)

    def count(self, name: str, n: int = 1) -> None:
        self.counts[name] += n

    def accepted(self, mono: float, latency: float | None) -> None:
        self.counts["accepted"] += 1
        self._accepted.append(mono)
        if latency is not None and math.isfinite(latency):
            self._latency.append((mono, latency))

    def _trim(self, now: float) -> None:
        edge = now - self.window
        while self._accepted and self._accepted[0] < edge:
            self._accepted.popleft()
        while self._latency and self._latency[0][0] < edge:
            self._latency.popleft()

    def rate(self, now: float) -> float:
        """Accepted samples per second over the last ``window`` s."""
        self._trim(now)
        return len(self._accepted) / self.window

    def latency(self, now: float) -> float | None:
        """Mean latency (s) of the accepted samples of the last ``window`` s; None without any."""
        self._trim(now)
        if not self._latency:
            return None
        return sum(lat for _, lat in self._latency) / len(self._latency)


ROLES = ("car", "block")


class BodyTracker:
    """The car's and the block's filters, statistics and last accepted ``(capture time s, pose)``:
    what every pose source keeps, the project's UDP one (:class:`hardware.poses.MocapSource`) too."""

    def __init__(self, cfg: FilterConfig = FilterConfig(), window: float = 1.0):
        self.filters = {role: JumpFilter(cfg) for role in ROLES}
        self.stats = {role: BodyStats(window) for role in ROLES}
        self.latest: dict[str, tuple[float, tuple[float, float, float]]] = {}

    def offer(self, role: str, t: float, pose, mono: float, latency: float | None) -> str:
        """Filters one finite sample captured at ``t`` (wall s); keeps it when accepted."""
        verdict = self.filters[role].offer(t, pose)
        stats = self.stats[role]
        if verdict in ("accepted", "reacquired"):
            if verdict == "reacquired":
                stats.count("reacquired")
            stats.accepted(mono, latency)
            self.latest[role] = (t, tuple(pose))
        else:
            stats.count(verdict)
        return verdict

    def fresh(self, wall_now: float, max_age: float):
        """``(older capture time, car, block)`` while both were captured within ``max_age`` s of
        ``wall_now`` (either side: a capture time from the future means a clock is off); else None."""
        if any(role not in self.latest for role in ROLES):
            return None
        (tc, car), (tb, block) = self.latest["car"], self.latest["block"]
        if not all(-max_age <= wall_now - t <= max_age for t in (tc, tb)):
            return None
        return min(tc, tb), car, block

    def log_fields(self, mono: float) -> dict:
        """The cycle log's source columns: ``pose_rate_hz`` (the slower body's accepted samples per
        second), ``pose_latency`` (s, mean over both bodies; None where the protocol gives no capture
        time), ``pose_rejected``, ``pose_dropped`` and ``pose_invalid`` (counts since the start, both
        bodies)."""
        lat = [v for v in (self.stats[r].latency(mono) for r in ROLES) if v is not None]
        total = lambda name: sum(self.stats[r].counts[name] for r in ROLES)
        return {
            "pose_rate_hz": min(self.stats[r].rate(mono) for r in ROLES),
            "pose_latency": sum(lat) / len(lat) if lat else None,
            "pose_rejected": total("rejected"),
            "pose_dropped": total("dropped"),
            "pose_invalid": total("invalid"),
        }

    def per_body(self, mono: float) -> dict:
        """Per body: its counts, rate (Hz) and latency (s) now."""
        return {
            r: {**self.stats[r].counts, "rate_hz": self.stats[r].rate(mono), "latency": self.stats[r].latency(mono)}
            for r in ROLES
        }
