"""The fast searches of pushjax.metrics (pruned distance to a polyline, progress in runs) against
brute force and the point-by-point definition (experiments.bench_scoring, which times them): random
paths and points, self-approaching paths (U-turns, loops), points far from the path, zero-length
segments and the dense arcs of real paths."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from experiments.bench_scoring import brute_distance, serial_progress  # the definitions: the code before
from pushjax import metrics
from pushjax.paths import parse

TOL = 1e-9  # m: what the fast searches may differ by (they give the same numbers to the bit)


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
