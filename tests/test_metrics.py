"""The fast searches of pushjax.metrics (pruned distance to a polyline, progress in runs) against
brute force and the point-by-point definition: random paths and points, self-approaching paths
(U-turns, loops), points far from the path, zero-length segments and the dense arcs of real paths."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pushjax import metrics
from pushjax.paths import parse

TOL = 1e-9  # m: what the fast searches may differ by (they give the same numbers to the bit)


def brute_distance(points, path):
    """Distance of each point to every segment of the polyline, the minimum: the definition."""
    p = np.asarray(points, float)[:, None, :]
    a, b = path[:-1, :2], path[1:, :2]
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-12), 0.0, 1.0)
    return np.min(np.linalg.norm(p - (a + t[..., None] * ab), axis=-1), axis=1)


def serial_progress(points, path):
    """metrics.path_progress point by point, as it was written before the runs (the definition)."""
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


def shape(kind: str, rng, n: int) -> np.ndarray:
    """A random path of ``n`` points: a random walk, a U-turn (two stretches 2-20 cm apart), a loop
    closing on its start, a dense arc, or a path with repeated vertices (zero-length segments)."""
    if kind == "walk":
        return np.cumsum(rng.normal(0, rng.uniform(0.005, 0.5), (n, 2)), axis=0)
    if kind == "uturn":
        gap = rng.uniform(0.02, 0.2)
        x = np.linspace(0, rng.uniform(0.5, 5), n // 2 + 1)
        return np.concatenate([np.column_stack([x, 0 * x]), np.column_stack([x[::-1], gap + 0 * x])])
    if kind == "loop":
        t = np.linspace(0, 2 * np.pi, n)
        r = rng.uniform(0.3, 5)
        return np.column_stack([r * np.sin(t), r * (1 - np.cos(t))])
    if kind == "arc":
        t = np.linspace(0, rng.uniform(0.5, 3.2), n)
        r = rng.uniform(1, 8)
        return np.column_stack([r * np.sin(t), r * (1 - np.cos(t))])
    pts = np.cumsum(rng.normal(0, 0.1, (n, 2)), axis=0)
    return np.repeat(pts, rng.integers(1, 3, n), axis=0)  # "repeats"


def follow(path, rng, noise, count):
    """``count`` positions along ``path`` in order (start still, then moving), ``noise`` m off it."""
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path[:, :2], axis=0).T))])
    s = np.sort(rng.uniform(0, cum[-1], count)) if count > 2 else np.linspace(0, cum[-1], count)
    s[: count // 10] = 0.0  # a block that has not moved yet
    xy = np.column_stack([np.interp(s, cum, path[:, 0]), np.interp(s, cum, path[:, 1])])
    return xy + rng.normal(0, noise, xy.shape)


KINDS = ("walk", "uturn", "loop", "arc", "repeats")


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**32 - 1),
    kind=st.sampled_from(KINDS),
    n=st.integers(2, 3000),
    far=st.sampled_from([0.001, 0.05, 1.0, 100.0]),
)
def test_distance_to_path_is_the_brute_force(seed, kind, n, far):
    rng = np.random.default_rng(seed)
    path = shape(kind, rng, n)
    pts = np.concatenate([follow(path, rng, far, 300), rng.normal(path.mean(0), far + path.std(), (100, 2))])
    fast = metrics.distance_to_path(pts, path)
    np.testing.assert_allclose(fast, brute_distance(pts, path), rtol=0, atol=TOL)
    np.testing.assert_array_equal(fast, metrics.distance_to_path(pts, path, chunk=3))  # chunking changes nothing


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**32 - 1),
    kind=st.sampled_from(KINDS),
    n=st.integers(2, 2000),
    noise=st.sampled_from([0.0, 0.003, 0.03, 0.5]),
    count=st.integers(1, 700),
)
def test_path_progress_is_the_point_by_point_search(seed, kind, n, noise, count):
    rng = np.random.default_rng(seed)
    path = shape(kind, rng, n)
    pts = follow(path, rng, noise, count)
    if count > 5 and seed % 3 == 0:  # a block that stops, goes astray or is lost (NaN) on the way
        pts[count // 2 :] = pts[count // 2] + rng.normal(0, 2.0 if seed % 2 else 1e-3, (count - count // 2, 2))
        pts[count // 3] = np.nan
    assert metrics.path_progress(pts, path) == pytest.approx(serial_progress(pts, path), abs=TOL)


@pytest.mark.parametrize("spec", ["semicircle:4", "s-turn:1.5"])
def test_scores_of_real_paths_and_logs_are_unchanged(spec):
    """A block following the dense path of a real spec at 1 cm per period, a few cm off it, then
    straying: every metric equals the definitions'."""
    rng = np.random.default_rng(1)
    path = parse(spec)
    xy = follow(path, rng, 0.02, 1500)
    lost = np.concatenate([xy[:800], xy[800] + np.cumsum(rng.normal(0, 0.02, (400, 2)), axis=0)])
    for log in (xy, lost):
        np.testing.assert_allclose(metrics.distance_to_path(log, path), brute_distance(log, path), rtol=0, atol=TOL)
        assert metrics.path_progress(log, path) == pytest.approx(serial_progress(log, path), abs=TOL)
