"""Metrics of thesis section 5.1: success, path tracking error (PTE), distance from centre (DFC).

* success: the block ends within ``tolerance`` (3 cm) of the goal without losing the bumper contact,
  having followed the path to its end (a path that ends where it starts, or passes by its own end, is
  not done by staying there);
* PTE: mean over time of the distance from the block's centre to the reference path, m;
* DFC: mean over time of |offset of the block's centre along the bumper from its centre|, m.

Each run also gets the standard deviation over time of both (``pte_std_m``, ``dfc_std_m``);
:func:`aggregate` gives means and standard deviations over runs (thesis Tables 5.1-5.4).
"""

from __future__ import annotations

import numpy as np

from pushjax.cyclelog import read_log
from pushjax.paths import END_LAG

TRACK_BACK, TRACK_AHEAD = 0.25, 1.0  # m: the window of :func:`path_progress`, as the MPC tracks its own
TRACK_SPACING = 0.01  # m: path_progress resamples finer paths to this, and skips smaller moves


def _path(path) -> np.ndarray:
    path = np.asarray(path, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] < 2 or len(path) < 2:
        raise ValueError(f"path must be (M, 2+) with at least two points, got shape {path.shape}")
    return path


def _arc_lengths(path: np.ndarray) -> np.ndarray:
    """(M,) arc length (m) at each vertex of the polyline ``path (M, 2+)``."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path[:, :2], axis=0), axis=-1))])


def _nearest_on_segments(p: np.ndarray, a: np.ndarray, ab: np.ndarray, ab2: np.ndarray):
    """(t, distance) of points ``p (..., 1, 2)`` to segments ``a + t ab`` (``(S, 2)``; ``ab2 = |ab|^2``),
    t in [0, 1], per point and segment: ``(..., S)`` each."""
    t = np.clip(np.sum((p - a) * ab, -1) / ab2, 0.0, 1.0)
    return t, np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def distance_to_path(points: np.ndarray, path: np.ndarray, chunk: int = 256) -> np.ndarray:
    """Distance (m) of each of ``points (T, 2)`` to the polyline ``path (M, 2+)``, M >= 2. Points go
    ``chunk`` at a time, so memory stays ``chunk x M`` however long the log (an arc sampled every
    2 mm has ~8000 points)."""
    path = _path(path)
    a, b = path[:-1, :2], path[1:, :2]
    ab = b - a
    ab2 = np.maximum(np.sum(ab * ab, -1), 1e-12)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    out = np.empty(len(pts))
    for lo in range(0, len(pts), chunk):
        out[lo : lo + chunk] = np.min(_nearest_on_segments(pts[lo : lo + chunk, None, :], a, ab, ab2)[1], axis=1)
    return out


def path_progress(points: np.ndarray, path: np.ndarray) -> float:
    """Arc length (m) along the polyline ``path (M, 2+)`` that ``points (T, 2)``, in time order, reach.

    Tracked as the MPC tracks its own progress: each point moves the progress to its nearest place on
    the path between ``TRACK_BACK`` m behind and ``TRACK_AHEAD`` m (plus the point's distance from
    the one before, for sparse logs) ahead of the progress so far, which never decreases. Where the
    path passes near itself (a loop closing on its start, a U-turn), a point is so credited with the
    stretch it is following, not with the one it happens to be near."""
    path = _path(path)[:, :2]
    cum = _arc_lengths(path)
    if cum[-1] > 0 and len(path) > cum[-1] / TRACK_SPACING:  # finer than needed: resampled, for speed
        grid = np.linspace(0.0, cum[-1], int(np.ceil(cum[-1] / TRACK_SPACING)) + 1)
        path = np.column_stack([np.interp(grid, cum, path[:, 0]), np.interp(grid, cum, path[:, 1])])
    a, b = path[:-1], path[1:]
    ab = b - a
    seg = np.linalg.norm(ab, axis=-1)
    start = np.concatenate([[0.0], np.cumsum(seg)])[:-1]  # (M-1,) arc length where each segment starts
    ab2 = np.maximum(seg**2, 1e-12)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    pts = pts[np.isfinite(pts).all(axis=1)]
    progress, last = 0.0, None
    for k, p in enumerate(pts):
        step = 0.0 if last is None else float(np.hypot(*(p - last)))
        if last is not None and step < TRACK_SPACING and k < len(pts) - 1:  # too small a move to search
            continue
        ahead = TRACK_AHEAD + step
        last = p
        lo = max(int(np.searchsorted(start, progress - TRACK_BACK, side="right")) - 1, 0)
        hi = int(np.searchsorted(start, progress + ahead, side="right"))
        t, d = _nearest_on_segments(p, a[lo:hi], ab[lo:hi], ab2[lo:hi])
        i = int(np.argmin(d))
        s = np.clip(start[lo + i] + t[i] * seg[lo + i], progress - TRACK_BACK, progress + ahead)
        progress = max(progress, float(s))
    return progress


def episode_metrics(
    block_xy: np.ndarray, slide: np.ndarray, path: np.ndarray, lost: bool, tolerance: float = 0.03
) -> dict:
    """Metrics of one closed-loop run: ``block_xy (T, 2)``, ``slide (T,)`` m, reference ``path (M, 2+)``.
    ``reached_end``: the block's :func:`path_progress` came within ``tolerance`` + 0.25 m of the path's
    length (the margin a tracker may lag by); success needs it, besides ending near the goal."""
    block_xy, path = np.asarray(block_xy, dtype=np.float64), _path(path)
    if block_xy.ndim != 2 or block_xy.shape[1] != 2 or len(block_xy) < 1:
        raise ValueError(f"block_xy must be (T, 2) with T >= 1, got shape {block_xy.shape}")
    slide = np.asarray(slide, dtype=np.float64)
    if slide.shape != (len(block_xy),):
        raise ValueError(f"slide must be ({len(block_xy)},), one value per block position, got shape {slide.shape}")
    goal_error = float(np.linalg.norm(block_xy[-1] - path[-1, :2]))
    reached_end = path_progress(block_xy, path) >= _arc_lengths(path)[-1] - (tolerance + END_LAG)
    track, off_centre = distance_to_path(block_xy, path), np.abs(slide)
    return {
        "success": bool(goal_error <= tolerance and not lost and reached_end),
        "reached_end": bool(reached_end),
        "pte_m": float(np.mean(track)),
        "pte_std_m": float(np.std(track)),
        "dfc_m": float(np.mean(off_centre)),
        "dfc_std_m": float(np.std(off_centre)),
        "goal_error_m": goal_error,
        "lost_contact": bool(lost),
    }


def aggregate(runs: list[dict]) -> dict:
    """Success count and rate, and mean / std of PTE and DFC over runs (thesis Tables 5.3-5.4)."""
    out = {"runs": len(runs), "successes": int(sum(r["success"] for r in runs))}
    out["success_rate"] = out["successes"] / max(len(runs), 1)
    for k in ("pte_m", "dfc_m", "goal_error_m"):
        v = np.array([r[k] for r in runs], dtype=float)
        out[k] = {"mean": float(v.mean()) if len(v) else None, "std": float(v.std()) if len(v) else None}
    return out


def score_cycle_log(path, reference: np.ndarray | None = None, tolerance: float = 0.03) -> dict:
    """Thesis metrics of an onboard control-loop log (:mod:`pushjax.cyclelog`, JSON lines or CSV).

    Rows without a fresh pose are skipped. ``reference (M, 2+)`` defaults to the straight segment from
    the block's first logged position to the logged goal. Adds ``cycles``, ``overruns`` and the
    cycle-time percentiles (ms) to :func:`episode_metrics`.
    """
    rows = read_log(path)
    keys = ("car_x", "car_y", "car_theta", "block_x", "block_y", "block_theta")
    posed = [r for r in rows if all(r.get(k) not in (None, "") for k in keys)]
    if not posed:
        raise ValueError(f"cycle log {path} holds no rows with car and block poses")
    car = np.array([[float(r[k]) for k in keys[:3]] for r in posed])
    block = np.array([[float(r[k]) for k in keys[3:]] for r in posed])
    c, s = np.cos(car[:, 2]), np.sin(car[:, 2])
    d = block[:, :2] - car[:, :2]
    slide = -s * d[:, 0] + c * d[:, 1]
    if reference is None:
        goal = np.array([float(posed[-1]["goal_x"]), float(posed[-1]["goal_y"])])
        reference = np.stack([block[0, :2], goal])
    lost = any(str(r.get("status")) == "lost" for r in rows)
    out = episode_metrics(block[:, :2], slide, np.asarray(reference, float), lost, tolerance)
    times = np.array([float(r["cycle_time"]) for r in rows if r.get("cycle_time") not in (None, "")]) * 1e3
    out.update(
        cycles=len(rows),
        overruns=int(sum(str(r.get("overrun")).lower() in ("true", "1") for r in rows)),
        cycle_ms_p50=float(np.percentile(times, 50)) if len(times) else None,
        cycle_ms_p99=float(np.percentile(times, 99)) if len(times) else None,
    )
    return out
