"""Reference paths for the block: analytic shapes and a fixed-size, arc-length parametrised form.

Analytic paths start at the origin heading +x (where :class:`~pushjax.sim.env.PushEnv` puts the
block); ``Reference.from_points`` resamples any polyline to ``size`` points so a new path never
changes array shapes (and so never recompiles the controller).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import jax.numpy as jnp
import numpy as np
from flax import struct

from pushjax import se2

DEFAULT_SIZE = 1024
MAX_SHAPE_POINTS = 100_000  # an analytic piece's points: ``spacing`` apart, coarser on huge shapes
# Arcs are sampled this finely (m) because the Reference's heading is its chords' direction: the
# error is spacing / (2 R), 2 mrad on a 0.5 m radius.
ARC_SPACING = 0.002


def _positive(name: str, value: float) -> float:
    """``value`` as a float; ValueError unless it is a finite number > 0."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}={value!r} must be a number") from None
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name}={value!r} must be a finite number > 0")
    return v


def _count(length: float, spacing: float) -> int:
    """Points of a piece ``length`` m long, ``spacing`` m apart, at most MAX_SHAPE_POINTS (the
    :class:`Reference` resamples to ~1000 anyway, so a 100 km line need not hold 1e7 points)."""
    return max(2, min(MAX_SHAPE_POINTS, int(math.ceil(length / spacing)) + 1))


def straight(length: float = 3.0, spacing: float = 0.01) -> np.ndarray:
    """A straight line ``length`` m along +x from the origin."""
    length, spacing = _positive("length", length), _positive("spacing", spacing)
    n = _count(length, spacing)
    x = np.linspace(0.0, length, n)
    return np.column_stack([x, np.zeros(n), np.zeros(n)])


def arc(radius: float, angle: float, spacing: float = ARC_SPACING, start=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Circular arc of ``radius`` m turning ``angle`` rad (+ = left, not 0) from pose ``start``."""
    radius, spacing = _positive("radius", radius), _positive("spacing", spacing)
    _positive("|angle|", abs(float(angle)))
    n = _count(abs(angle) * radius, spacing)
    phi = np.linspace(0.0, angle, n)
    sign = 1.0 if angle >= 0 else -1.0
    local = np.column_stack([radius * np.sin(np.abs(phi)), sign * radius * (1 - np.cos(phi)), phi])
    return _place(local, start)


def _place(local: np.ndarray, start) -> np.ndarray:
    x0, y0, t0 = start
    c, s = math.cos(t0), math.sin(t0)
    out = local.copy()
    out[:, 0] = x0 + c * local[:, 0] - s * local[:, 1]
    out[:, 1] = y0 + s * local[:, 0] + c * local[:, 1]
    out[:, 2] = t0 + local[:, 2]
    return out


def chain(*pieces: np.ndarray) -> np.ndarray:
    return np.concatenate([pieces[0]] + [p[1:] for p in pieces[1:]])


def semicircle(radius: float) -> np.ndarray:
    """Thesis experiment 1: a half circle of ``radius`` m to the left."""
    return arc(radius, math.pi)


def s_turn(radius: float = 3.0, angle: float = math.pi / 4, lead: float = 0.5) -> np.ndarray:
    """A straight lead, a left arc, a right arc of the same angle, a straight exit."""
    radius, lead = _positive("radius", radius), _positive("lead", lead)
    a = straight(lead)
    b = arc(radius, angle, start=a[-1])
    c = arc(radius, -angle, start=b[-1])
    d = _place(straight(lead), c[-1])
    return chain(a, b, c, d)


def left_turn(radius: float = 3.0, lead: float = 1.0) -> np.ndarray:
    """A straight lead, a quarter circle to the left, a straight exit."""
    radius, lead = _positive("radius", radius), _positive("lead", lead)
    a = straight(lead)
    b = arc(radius, math.pi / 2, start=a[-1])
    return chain(a, b, _place(straight(lead), b[-1]))


SHAPES = {"straight": straight, "semicircle": semicircle, "s-turn": s_turn, "left-turn": left_turn}


def parse(spec: str) -> np.ndarray:
    """Path from a spec ``NAME[:ARG]``: ``straight:3``, ``semicircle:5``, ``s-turn:3``, ``left-turn:3``,
    or ``file:PATH.json`` holding a list of [x, y] or [x, y, theta] points."""
    name, _, arg = spec.partition(":")
    if name == "file":
        return _load_points(spec, arg)
    if name not in SHAPES:
        raise ValueError(
            f"path {spec!r}: unknown shape {name!r}; expected one of {', '.join(SHAPES)} or file:PATH.json"
        )
    if not arg:
        if name == "semicircle":
            raise ValueError(f"path {spec!r}: a semicircle needs its radius in m, e.g. semicircle:5")
        return SHAPES[name]()
    try:
        value = float(arg)
    except ValueError:
        raise ValueError(f"path {spec!r}: argument {arg!r} must be a number (m)") from None
    if not (value > 0 and math.isfinite(value)):
        raise ValueError(f"path {spec!r}: argument must be a positive length in m")
    return SHAPES[name](value)


def _load_points(spec: str, name: str) -> np.ndarray:
    """The ``(N, 2 or 3)`` points of a ``file:PATH.json`` spec; ValueError naming the file otherwise."""
    path = Path(name)
    if not name or not path.is_file():
        raise ValueError(f"path {spec!r}: {name or '(empty)'!s} is not a file")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"path {spec!r}: cannot read {name} as JSON ({e})") from None
    rows_ok = (
        isinstance(data, list)
        and data
        and all(  # strings, booleans, nulls would convert (null to NaN)
            isinstance(row, list)
            and len(row) in (2, 3)
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in row)
            for row in data
        )
    )
    pts = np.asarray(data, dtype=float) if rows_ok and len({len(row) for row in data}) == 1 else None
    if pts is None or pts.ndim != 2 or pts.shape[1] not in (2, 3):
        raise ValueError(f"path {spec!r}: {name} must hold a list of [x, y] or [x, y, theta] points (numbers)")
    if len(pts) < 2:
        raise ValueError(f"path {spec!r}: {name} holds {len(pts)} point; a path needs at least two")
    if not np.isfinite(pts).all():
        raise ValueError(f"path {spec!r}: {name} holds NaN or infinite coordinates")
    return pts


END_LAG = 0.25  # m a tracker's progress may trail the block by when it reaches the goal


class Reference(struct.PyTreeNode):
    """A path resampled to fixed size: ``points (M, 3)`` (x m, y m, heading rad), ``s (M,)`` arc length,
    evenly spaced (build it with :meth:`from_points`; :meth:`at` relies on the even spacing)."""

    points: jnp.ndarray
    s: jnp.ndarray
    length: jnp.ndarray  # () total arc length, m

    @classmethod
    def from_points(cls, points, size: int = DEFAULT_SIZE) -> Reference:
        """Resamples ``points (N, 2 or 3)`` m uniformly in arc length to ``size`` >= 2 points. The
        heading is the path's own tangent; a third column of ``points`` is accepted and not used.
        Raises ValueError on bad input, and on coordinates beyond float32's range."""
        if (
            isinstance(size, bool)
            or not isinstance(size, (int, np.integer, float))
            or not math.isfinite(size)
            or int(size) != size
            or size < 2
        ):
            raise ValueError(f"reference size={size!r} must be a whole number of points, at least 2")
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] not in (2, 3):
            raise ValueError(f"reference points must have shape (N, 2) or (N, 3), got {pts.shape}")
        if len(pts) < 2:
            raise ValueError(f"reference needs at least two points, got {len(pts)}")
        if not np.all(np.isfinite(pts)):
            raise ValueError("reference points hold NaN or inf")
        if np.abs(pts[:, :2]).max() > 1e6:  # kilometres of path would lose float32 precision; beyond, inf
            raise ValueError(f"reference points reach {np.abs(pts[:, :2]).max():.3g} m; at most 1e6 m")
        size = int(size)
        seg = np.hypot(*np.diff(pts[:, :2], axis=0).T)
        keep = np.concatenate([[True], seg > 1e-9])
        pts, seg = pts[keep], seg[seg > 1e-9]
        if len(pts) < 2:
            raise ValueError("reference points are all at one place: the path has zero length")
        s = np.concatenate([[0.0], np.cumsum(seg)])
        grid = np.linspace(0.0, s[-1], size)
        x, y = np.interp(grid, s, pts[:, 0]), np.interp(grid, s, pts[:, 1])
        heading = np.arctan2(np.gradient(y), np.gradient(x))
        out = np.column_stack([x, y, heading])
        return cls(
            points=jnp.asarray(out, jnp.float32),
            s=jnp.asarray(grid, jnp.float32),
            length=jnp.asarray(s[-1], jnp.float32),
        )

    @property
    def goal(self):
        return self.points[-1]

    @property
    def goal_direction(self):
        """(2,) unit vector of the path's heading at the goal."""
        return jnp.stack([jnp.cos(self.goal[2]), jnp.sin(self.goal[2])])

    def near_end(self, progress, tolerance):
        """Whether ``progress`` (m along the path, a tracker's) is close enough to the end for a block
        within ``tolerance`` m of the goal to have reached it, rather than to pass near it on the way
        (a closed loop, a U-turn ending beside its start). The margin covers the block's distance
        from the goal and a tracker's lag of up to 0.25 m (one held command)."""
        return progress >= self.length - (tolerance + END_LAG)

    def at(self, s, extend: bool = False):
        """Pose ``(..., 3)`` at arc lengths ``s (...)`` m, linearly interpolated.

        Past the end, ``extend=False`` holds the goal pose; ``extend=True`` continues along the goal's
        heading, so a tracker aims to pass through the goal on the path's tangent instead of turning
        towards a point it is about to reach (the MPC's waypoints do this).

        ``from_points`` spaces the points evenly in arc length, so the segment is found by division
        rather than a search: on a GPU a search is a loop with a host round trip per iteration.
        """
        m = self.s.shape[0]
        s = jnp.asarray(s, jnp.float32)
        u = jnp.clip(s, 0.0, self.length) * ((m - 1) / jnp.maximum(self.length, 1e-12))
        i = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, m - 2)
        f = (u - i)[..., None]
        p0, p1 = self.points[i], self.points[i + 1]
        xy = p0[..., :2] + f * (p1[..., :2] - p0[..., :2])
        heading = se2.wrap_angle(p0[..., 2:] + f * se2.angle_diff(p1[..., 2:], p0[..., 2:]))
        if extend:
            xy = xy + jnp.maximum(s - self.length, 0.0)[..., None] * self.goal_direction
        return jnp.concatenate([xy, heading], axis=-1)

    def nearest(self, xy, s_lo=None, s_hi=None):
        """Arc length (m) of the point of the resampled polyline nearest to ``xy (2,)``, optionally
        within [s_lo, s_hi] (clipped to the path: a window past an end gives that end). It projects
        onto the segments, so it is exact however coarse the sampling (a window narrower than the
        spacing still finds the point inside it)."""
        a, b = self.points[:-1, :2], self.points[1:, :2]
        s0, s1 = self.s[:-1], self.s[1:]
        ab = b - a
        t = jnp.clip(jnp.sum((xy - a) * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-12), 0.0, 1.0)
        s = s0 + t * (s1 - s0)
        if s_lo is not None:
            s_lo = jnp.clip(s_lo, 0.0, self.length)
            s_hi = jnp.clip(s_hi, s_lo, self.length)
            s = jnp.clip(s, jnp.maximum(s0, s_lo), jnp.minimum(s1, s_hi))  # the part of each segment in the window
        f = ((s - s0) / jnp.maximum(s1 - s0, 1e-12))[:, None]
        d = jnp.sum((a + f * ab - xy) ** 2, axis=-1)
        if s_lo is not None:
            d = jnp.where((s1 >= s_lo) & (s0 <= s_hi), d, jnp.inf)
        return s[jnp.argmin(d)]

    def distance(self, xy):
        """Distance (m) from points ``xy (..., 2)`` to the resampled polyline."""
        a, b = self.points[:-1, :2], self.points[1:, :2]
        ab = b - a
        p = jnp.asarray(xy)[..., None, :]
        t = jnp.clip(jnp.sum((p - a) * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-12), 0.0, 1.0)
        closest = a + t[..., None] * ab
        return jnp.min(jnp.linalg.norm(p - closest, axis=-1), axis=-1)
