"""Metrics of thesis section 5.1: success, path tracking error (PTE), distance from centre (DFC).

* success: the block ends within ``tolerance`` (3 cm) of the goal without losing the bumper contact;
* PTE: mean over time of the distance from the block's centre to the reference path, m;
* DFC: mean over time of |offset of the block's centre along the bumper from its centre|, m.
"""

from __future__ import annotations

import numpy as np


def _path(path) -> np.ndarray:
    path = np.asarray(path, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] < 2 or len(path) < 2:
        raise ValueError(f"path must be (M, 2+) with at least two points, got shape {path.shape}")
    return path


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
        p = pts[lo: lo + chunk, None, :]
        t = np.clip(np.sum((p - a) * ab, -1) / ab2, 0.0, 1.0)
        out[lo: lo + chunk] = np.min(np.linalg.norm(p - (a + t[..., None] * ab), axis=-1), axis=1)
    return out


def episode_metrics(block_xy: np.ndarray, slide: np.ndarray, path: np.ndarray, lost: bool,
                    tolerance: float = 0.03) -> dict:
    """Metrics of one closed-loop run: ``block_xy (T, 2)``, ``slide (T,)`` m, reference ``path (M, 2+)``."""
    block_xy, path = np.asarray(block_xy, dtype=np.float64), _path(path)
    if block_xy.ndim != 2 or block_xy.shape[1] != 2 or len(block_xy) < 1:
        raise ValueError(f"block_xy must be (T, 2) with T >= 1, got shape {block_xy.shape}")
    goal_error = float(np.linalg.norm(block_xy[-1] - path[-1, :2]))
    return {"success": bool(goal_error <= tolerance and not lost),
            "pte_m": float(np.mean(distance_to_path(block_xy, path))),
            "dfc_m": float(np.mean(np.abs(slide))),
            "goal_error_m": goal_error, "lost_contact": bool(lost)}


def aggregate(runs: list[dict]) -> dict:
    """Success count and rate, and mean / std of PTE and DFC over runs (thesis Tables 5.3-5.4)."""
    out = {"runs": len(runs), "successes": int(sum(r["success"] for r in runs))}
    out["success_rate"] = out["successes"] / max(len(runs), 1)
    for k in ("pte_m", "dfc_m", "goal_error_m"):
        v = np.array([r[k] for r in runs], dtype=float)
        out[k] = {"mean": float(v.mean()) if len(v) else None, "std": float(v.std()) if len(v) else None}
    return out


def score_cycle_log(path, reference: np.ndarray | None = None, tolerance: float = 0.03) -> dict:
    """Thesis metrics of an onboard control-loop log (``hardware.cyclelog``, JSON lines or CSV).

    Rows without a fresh pose are skipped. ``reference (M, 2+)`` defaults to the straight segment from
    the block's first logged position to the logged goal. Adds ``cycles``, ``overruns`` and the
    cycle-time percentiles (ms) to :func:`episode_metrics`.
    """
    from hardware.cyclelog import read_log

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
    out.update(cycles=len(rows), overruns=int(sum(str(r.get("overrun")).lower() in ("true", "1") for r in rows)),
               cycle_ms_p50=float(np.percentile(times, 50)) if len(times) else None,
               cycle_ms_p99=float(np.percentile(times, 99)) if len(times) else None)
    return out
