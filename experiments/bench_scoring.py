"""Scoring speed: the thesis metrics of one closed-loop log, the searches of pushjax.metrics against
their definitions (the point-by-point code they replaced; tests/test_metrics.py checks them against
these to 1e-9 m).

    python -m experiments.bench_scoring --out results/bench_scoring
    python -m experiments.bench_scoring --paths semicircle:4 --repeats 3 --out /tmp/bs

Each log is a block pushed along the dense path of a spec at 0.5 m/s from rest (a period of 0.02 s:
1 cm per row once at speed, the rows of a real loop), 2 cm off the path in a slow wave with 1 mm of
noise. ``distance`` is the path tracking error's search (the distance of every row to the polyline),
``progress`` the arc length the block reached, ``episode`` all of
:func:`pushjax.metrics.episode_metrics`; times are the best of ``--repeats``, ms.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from experiments import _common
from pushjax import metrics
from pushjax.paths import parse


def brute_distance(points, path, chunk: int = 256) -> np.ndarray:
    """Distance of each point to every segment of the polyline, the minimum: the definition."""
    pts, path = np.asarray(points, float).reshape(-1, 2), np.asarray(path, float)
    a, b = path[:-1, :2], path[1:, :2]
    ab = b - a
    ab2 = np.maximum(np.sum(ab * ab, -1), 1e-12)
    out = np.empty(len(pts))
    for lo in range(0, len(pts), chunk):
        p = pts[lo : lo + chunk, None, :]
        t = np.clip(np.sum((p - a) * ab, -1) / ab2, 0.0, 1.0)
        out[lo : lo + chunk] = np.min(np.linalg.norm(p - (a + t[..., None] * ab), axis=-1), axis=1)
    return out


def serial_progress(points, path) -> float:
    """:func:`pushjax.metrics.path_progress` point by point: the definition."""
    path = np.asarray(path, float)[:, :2]
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=-1))])
    if cum[-1] > 0 and len(path) > cum[-1] / metrics.TRACK_SPACING:
        grid = np.linspace(0.0, cum[-1], int(np.ceil(cum[-1] / metrics.TRACK_SPACING)) + 1)
        path = np.column_stack([np.interp(grid, cum, path[:, 0]), np.interp(grid, cum, path[:, 1])])
    a, ab = path[:-1], np.diff(path, axis=0)
    seg = np.linalg.norm(ab, axis=-1)
    start = np.concatenate([[0.0], np.cumsum(seg)])[:-1]
    ab2 = np.maximum(seg**2, 1e-12)
    pts = np.asarray(points, float).reshape(-1, 2)
    pts = pts[np.isfinite(pts).all(axis=1)]
    progress, last = 0.0, None
    for k, p in enumerate(pts):
        step = 0.0 if last is None else float(np.hypot(*(p - last)))
        if last is not None and step < metrics.TRACK_SPACING and k < len(pts) - 1:
            continue
        ahead = metrics.TRACK_AHEAD + step
        last = p
        lo = max(int(np.searchsorted(start, progress - metrics.TRACK_BACK, side="right")) - 1, 0)
        hi = int(np.searchsorted(start, progress + ahead, side="right"))
        t = np.clip(np.sum((p - a[lo:hi]) * ab[lo:hi], -1) / ab2[lo:hi], 0.0, 1.0)
        d = np.linalg.norm(p - (a[lo:hi] + t[:, None] * ab[lo:hi]), axis=-1)
        i = int(np.argmin(d))
        s = np.clip(start[lo + i] + t[i] * seg[lo + i], progress - metrics.TRACK_BACK, progress + ahead)
        progress = max(progress, float(s))
    return progress


def pushed_log(path: np.ndarray, rng, speed: float = 0.5, dt: float = 0.02, accel: float = 1.0):
    """(block xy (T, 2), slide (T,)) of a block pushed along ``path`` from rest (see the docstring)."""
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path[:, :2], axis=0).T))])
    steps = int(cum[-1] / (speed * dt)) + int(speed / (accel * dt)) + 2
    s = np.cumsum(np.minimum(speed, np.arange(steps) * dt * accel) * dt)
    s = s[s <= cum[-1]]
    x, y, th = (np.interp(s, cum, path[:, k]) for k in range(3))
    lateral = 0.02 * np.sin(s / 1.3) + rng.normal(0, 0.001, len(s))
    return np.column_stack([x - np.sin(th) * lateral, y + np.cos(th) * lateral]), rng.normal(0, 0.01, len(s))


def best_ms(repeats: int, fn, *args):
    """(best wall time of ``fn(*args)`` over ``repeats`` calls, ms; its result)."""
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn(*args)
        times.append(time.perf_counter() - t)
    return 1e3 * min(times), out


@_common.clean_errors("bench_scoring")
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results/bench_scoring")
    p.add_argument("--paths", default="semicircle:4,s-turn:1.5,semicircle:7", help="comma list of path specs")
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args(argv)
    rng = np.random.default_rng(0)
    rows = []
    for spec in args.paths.split(","):
        path = parse(spec)
        xy, slide = pushed_log(path, rng)
        slow = max(1, args.repeats // 2)
        d0, old_d = best_ms(slow, brute_distance, xy, path)
        d1, new_d = best_ms(args.repeats, metrics.distance_to_path, xy, path)
        p0, old_p = best_ms(slow, serial_progress, xy, path)
        p1, new_p = best_ms(args.repeats, metrics.path_progress, xy, path)
        e1, _ = best_ms(args.repeats, metrics.episode_metrics, xy, slide, path, False)
        rows.append(
            {
                "path": spec,
                "path_points": len(path),
                "log_rows": len(xy),
                "distance_before_ms": d0,
                "distance_ms": d1,
                "progress_before_ms": p0,
                "progress_ms": p1,
                "episode_before_ms": e1 + (d0 - d1) + (p0 - p1),  # the rest of episode_metrics is unchanged
                "episode_ms": e1,
                "speedup": (e1 + (d0 - d1) + (p0 - p1)) / e1,
                "max_difference_m": max(float(np.abs(old_d - new_d).max()), abs(old_p - new_p)),
            }
        )
    _common.print_table(rows, list(rows[0]))
    _common.write_json(args.out, "bench_scoring", {"device": _common.device_info(), "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
