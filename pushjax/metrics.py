"""Metrics of thesis section 5.1: success, path tracking error (PTE), distance from centre (DFC).

* success: the block ends within ``tolerance`` (3 cm) of the goal without losing the bumper contact;
* PTE: mean over time of the distance from the block's centre to the reference path, m;
* DFC: mean over time of |offset of the block's centre along the bumper from its centre|, m.
"""

from __future__ import annotations

import numpy as np


def distance_to_path(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance (m) of each of ``points (T, 2)`` to the polyline ``path (M, 2+)``."""
    a, b = path[:-1, :2], path[1:, :2]
    ab = b - a
    p = np.asarray(points, dtype=np.float64)[:, None, :]
    t = np.clip(np.sum((p - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-12), 0.0, 1.0)
    return np.min(np.linalg.norm(p - (a + t[..., None] * ab), axis=-1), axis=1)


def episode_metrics(block_xy: np.ndarray, slide: np.ndarray, path: np.ndarray, lost: bool,
                    tolerance: float = 0.03) -> dict:
    """Metrics of one closed-loop run: ``block_xy (T, 2)``, ``slide (T,)`` m, reference ``path (M, 2+)``."""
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
