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

from pushjax.cyclelog import POSE_COLUMNS, goal_error, has_pose, reached_goal, read_log, row_tolerance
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
    """(t, distance) of points ``p (..., 1, 2)`` to segments ``a + t ab`` (``(..., S, 2)``; ``ab2 = |ab|^2``),
    t in [0, 1], per point and segment: ``(..., S)`` each. Every search of this module measures a
    point and a segment with this one formula, so a pruned search gives the brute force's numbers bit
    for bit. Written per coordinate: a reduction over an axis of two is several times slower (and
    sums the two in the same order)."""
    dx, dy = p[..., 0] - a[..., 0], p[..., 1] - a[..., 1]
    t = np.clip((dx * ab[..., 0] + dy * ab[..., 1]) / ab2, 0.0, 1.0)
    ex, ey = p[..., 0] - (a[..., 0] + t * ab[..., 0]), p[..., 1] - (a[..., 1] + t * ab[..., 1])
    return t, np.sqrt(ex * ex + ey * ey)


def _segments(path: np.ndarray):
    """(a, ab, ab2): the segments ``a + t ab`` of the polyline ``path (M, 2+)`` and ``|ab|^2`` (at least 1e-12)."""
    a = path[:-1, :2]
    ab = path[1:, :2] - a
    return a, ab, np.maximum(np.sum(ab * ab, -1), 1e-12)


def distance_to_path(points: np.ndarray, path: np.ndarray, chunk: int = 256) -> np.ndarray:
    """Distance (m) of each of ``points (T, 2)`` to the polyline ``path (M, 2+)``, M >= 2: the exact
    minimum over every segment (an arc sampled every 2 mm has thousands).

    Coarse to fine: the segments go in blocks of about sqrt(M), each inside a disc around its vertices.
    A point's distance to a block is at least its distance to the disc; the block nearest by that
    bound gives an upper bound, and only the blocks whose bound lies below it are measured segment
    by segment. A point near the path so measures a block or two instead of the whole path, and the
    minimum is the brute force's to the bit (the same formula, over every segment that can hold it).
    Memory stays about ``chunk x M`` however long the log."""
    path = _path(path)
    a, ab, ab2 = _segments(path)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    n_seg = len(a)
    size = max(8, int(round(np.sqrt(n_seg))))  # segments per block
    if n_seg <= 4 * size or not np.isfinite(pts).all():  # a short path (or NaN points): every segment
        return _distance_brute(pts, a, ab, ab2, chunk)
    blocks = -(-n_seg // size)
    seg = np.minimum(np.arange(blocks * size), n_seg - 1).reshape(blocks, size)  # the last block repeats its end
    verts = path[np.minimum(np.arange(blocks)[:, None] * size + np.arange(size + 1), len(path) - 1), :2]
    centre = 0.5 * (verts.min(axis=1) + verts.max(axis=1))  # (blocks, 2)
    radius = np.linalg.norm(verts - centre[:, None], axis=-1).max(axis=1) * (1 + 1e-9)  # over rounding
    # A block is skipped only when its bound exceeds the distance found by more than rounding can.
    slack = 1e-12 * (1.0 + float(np.abs(path[:, :2]).max()) + float(np.abs(pts).max(initial=0.0)))
    out = np.empty(len(pts))
    per = max(1, (chunk * len(path)) // (blocks + size))  # points per pass
    for lo in range(0, len(pts), per):
        p = pts[lo : lo + per]
        bound = np.maximum(np.linalg.norm(p[:, None] - centre, axis=-1) - radius, 0.0)  # (P, blocks)
        first = np.argmin(bound, axis=1)
        s = seg[first]  # (P, size): the segments of each point's most promising block
        best = np.min(_nearest_on_segments(p[:, None], a[s], ab[s], ab2[s])[1], axis=1)
        # Every other block that may hold a nearer segment (a margin over rounding in the bounds).
        bound[np.arange(len(p)), first] = np.inf
        rows, cols = np.nonzero(bound <= best[:, None] * (1 + 1e-9) + slack)
        step = max(1, (chunk * len(path)) // size)  # pairs measured at once
        for i in range(0, len(rows), step):
            r, s = rows[i : i + step], seg[cols[i : i + step]]
            d = np.min(_nearest_on_segments(p[r][:, None], a[s], ab[s], ab2[s])[1], axis=1)
            np.minimum.at(best, r, d)
        out[lo : lo + per] = best
    return out


def _distance_brute(pts: np.ndarray, a: np.ndarray, ab: np.ndarray, ab2: np.ndarray, chunk: int) -> np.ndarray:
    """:func:`distance_to_path` measuring every segment, ``chunk`` points at a time."""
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
    stretch it is following, not with the one it happens to be near.

    Each point's window depends on the progress before it, so the points are taken in runs of
    :data:`_RUN`: every point of a run is first searched from the progress at the run's start, then
    from the progress the run's earlier points gave, until the two agree. Then every point's window
    was the one a point-by-point search gives it, so the result is that search's to the bit; where
    they do not agree within :data:`_ROUNDS` searches, the points before the first disagreement
    (searched from their true progress) are kept and the next run starts there."""
    track = _Track(path)
    pts, steps = track.thin(points)
    progress, k = 0.0, 0
    while k < len(pts):
        p, step = pts[k : k + _RUN], steps[k : k + _RUN]
        guess = np.full(len(p), progress)  # the progress before each point of the run
        for _ in range(_ROUNDS):
            after = np.maximum.accumulate(np.maximum(track.reach(p, step, guess), progress))
            before = np.concatenate([[progress], after[:-1]])
            wrong = np.flatnonzero(before != guess)
            if not len(wrong):
                break
            guess = before
        done = len(p) if not len(wrong) else int(wrong[0])  # >= 1: the first point's progress is known
        progress = float(after[done - 1])
        k += done
    return progress


_RUN = 64  # points of path_progress's runs
_TRACK_BLOCK = 16  # segments per block of path_progress's searches
_LAGS = 8  # point distances path_progress computes in advance (a walk past longer stays looks them up)
_ROUNDS = 4  # searches of a run before path_progress keeps its agreeing points and starts the next


class _Track:
    """The polyline of :func:`path_progress` (resampled to ``TRACK_SPACING`` where finer) and its searches."""

    def __init__(self, path):
        path = _path(path)[:, :2]
        cum = _arc_lengths(path)
        if cum[-1] > 0 and len(path) > cum[-1] / TRACK_SPACING:  # finer than needed: resampled, for speed
            grid = np.linspace(0.0, cum[-1], int(np.ceil(cum[-1] / TRACK_SPACING)) + 1)
            path = np.column_stack([np.interp(grid, cum, path[:, 0]), np.interp(grid, cum, path[:, 1])])
        self.a = path[:-1]
        self.ab = path[1:] - self.a
        self.seg = np.linalg.norm(self.ab, axis=-1)
        self.start = np.concatenate([[0.0], np.cumsum(self.seg)])[:-1]  # (S,) arc length where each segment starts
        self.ab2 = np.maximum(self.seg**2, 1e-12)
        # Discs around the vertices of each block of segments: no segment of a block is nearer than its disc.
        n = -(-len(self.a) // _TRACK_BLOCK)
        verts = path[np.minimum(np.arange(n)[:, None] * _TRACK_BLOCK + np.arange(_TRACK_BLOCK + 1), len(path) - 1)]
        self.centre = 0.5 * (verts.min(axis=1) + verts.max(axis=1))
        self.radius = np.linalg.norm(verts - self.centre[:, None], axis=-1).max(axis=1) * (1 + 1e-9)
        self.scale = 1.0 + float(np.abs(path).max())  # m: rounding in the bounds is ~1e-16 of it

    @staticmethod
    def thin(points) -> tuple[np.ndarray, np.ndarray]:
        """(the finite points that are searched, (K, 2); each one's distance from the one searched
        before it, (K,), 0 for the first): a point less than ``TRACK_SPACING`` from the last one searched
        is skipped, unless it is the last."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        pts = pts[np.isfinite(pts).all(axis=1)]
        if len(pts) < 2:
            return pts, np.zeros(len(pts))
        # The distances between points up to _LAGS apart, in one pass each: the walk then reads them.
        lags = [None] + [np.hypot(*(pts[k:] - pts[:-k]).T).tolist() for k in range(1, min(_LAGS, len(pts) - 1) + 1)]
        keep, steps, last = [0], [0.0], 0
        for k in range(1, len(pts)):
            lag = k - last
            step = lags[lag][last] if lag < len(lags) else float(np.hypot(*(pts[k] - pts[last])))
            if step < TRACK_SPACING and k < len(pts) - 1:  # too small a move to search
                continue
            keep.append(k)
            steps.append(step)
            last = k
        return pts[keep], np.asarray(steps)

    def reach(self, p: np.ndarray, step: np.ndarray, progress: np.ndarray) -> np.ndarray:
        """(P,) where points ``p (P, 2)`` put the progress, each searched in its window from ``progress (P,)``
        (the window's far edge ``step`` m further for a point that far from the one before).

        The first nearest segment of each window, as a search of the window's segments in order finds
        it, but measuring only the blocks of :data:`_TRACK_BLOCK` segments that may hold it: the
        window's block nearest by its disc's bound first, then those whose bound lies below that."""
        ahead = TRACK_AHEAD + step
        lo = np.maximum(np.searchsorted(self.start, progress - TRACK_BACK, side="right") - 1, 0)
        hi = np.searchsorted(self.start, progress + ahead, side="right")  # > lo: the window is never empty
        size = _TRACK_BLOCK
        b0, b1 = lo // size, (hi - 1) // size  # every block in between holds a segment of the window
        blocks = b0[:, None] + np.arange(int(np.max(b1 - b0)) + 1)
        bound = np.where(
            blocks <= b1[:, None],
            np.linalg.norm(p[:, None] - self.centre[np.minimum(blocks, len(self.centre) - 1)], axis=-1)
            - self.radius[np.minimum(blocks, len(self.centre) - 1)],
            np.inf,
        )
        rows = np.arange(len(p))
        first = np.argmin(bound, axis=1)
        d, j, t = self._in_blocks(p, blocks[rows, first], lo, hi)
        bound[rows, first] = np.inf
        slack = 1e-12 * (self.scale + float(np.abs(p).max()))  # a block is skipped by more than rounding
        r, c = np.nonzero(bound <= d[:, None] * (1 + 1e-9) + slack)
        if len(r):
            d2, j2, t2 = self._in_blocks(p[r], blocks[r, c], lo[r], hi[r])
            # Each point's nearest over its blocks; of equals, the first segment.
            pick = np.lexsort((np.concatenate([j, j2]), np.concatenate([d, d2]), np.concatenate([rows, r])))
            who = np.concatenate([rows, r])[pick]
            pick = pick[np.concatenate([[True], who[1:] != who[:-1]])]
            j, t = np.concatenate([j, j2])[pick], np.concatenate([t, t2])[pick]
        return np.clip(self.start[j] + t * self.seg[j], progress - TRACK_BACK, progress + ahead)

    def _in_blocks(self, p, block, lo, hi):
        """(distance, segment, t) of the first nearest segment of ``block (P,)`` within [lo, hi) to each point."""
        idx = block[:, None] * _TRACK_BLOCK + np.arange(_TRACK_BLOCK)
        valid = (idx >= lo[:, None]) & (idx < hi[:, None])
        idx = np.minimum(idx, len(self.a) - 1)
        t, d = _nearest_on_segments(p[:, None], self.a[idx], self.ab[idx], self.ab2[idx])
        d = np.where(valid, d, np.inf)
        i = np.argmin(d, axis=1)
        rows = np.arange(len(p))
        return d[rows, i], idx[rows, i], t[rows, i]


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


def score_cycle_log(path, reference: np.ndarray | None = None, tolerance: float | None = None) -> dict:
    """Thesis metrics of an onboard control-loop log (:mod:`pushjax.cyclelog`, JSON lines or CSV).

    Rows without a fresh pose are skipped. ``reference (M, 2+)`` defaults to the straight segment from
    the block's first logged position to the logged goal. ``tolerance`` (m) defaults to the one the
    loop judged with (the last posed row's ``goal_tolerance``; logs without it: the thesis' 3 cm).
    ``success`` is :func:`pushjax.cyclelog.reached_goal` of the last posed row, the loop's own
    ``reached_goal``, and the block followed the path to its end (``reached_end``); ``goal_error_m``
    is that row's block to the logged goal. Adds ``goal_tolerance_m``, ``cycles``, ``overruns`` and the
    cycle-time percentiles (ms) to :func:`episode_metrics`.
    """
    rows = read_log(path)
    posed = [r for r in rows if has_pose(r)]
    if not posed:
        raise ValueError(f"cycle log {path} holds no rows with car and block poses")
    tolerance = row_tolerance(posed[-1]) if tolerance is None else float(tolerance)
    car = np.array([[float(r[k]) for k in POSE_COLUMNS[:3]] for r in posed])
    block = np.array([[float(r[k]) for k in POSE_COLUMNS[3:]] for r in posed])
    c, s = np.cos(car[:, 2]), np.sin(car[:, 2])
    d = block[:, :2] - car[:, :2]
    slide = -s * d[:, 0] + c * d[:, 1]
    if reference is None:
        goal = np.array([float(posed[-1]["goal_x"]), float(posed[-1]["goal_y"])])
        reference = np.stack([block[0, :2], goal])
    lost = any(str(r.get("status")) == "lost" for r in rows)
    out = episode_metrics(block[:, :2], slide, np.asarray(reference, float), lost, tolerance)
    out.update(
        success=bool(reached_goal(posed[-1], lost, tolerance) and out["reached_end"]),
        goal_error_m=goal_error(posed[-1]),
        goal_tolerance_m=tolerance,
    )
    times = np.array([float(r["cycle_time"]) for r in rows if r.get("cycle_time") not in (None, "")]) * 1e3
    out.update(
        cycles=len(rows),
        overruns=int(sum(str(r.get("overrun")).lower() in ("true", "1") for r in rows)),
        cycle_ms_p50=float(np.percentile(times, 50)) if len(times) else None,
        cycle_ms_p99=float(np.percentile(times, 99)) if len(times) else None,
    )
    return out
