"""SE(2) kernels against a NumPy reference built from 3x3 homogeneous matrices."""

import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from pushjax import se2

RNG = np.random.default_rng(0)


def mat(p):
    c, s = np.cos(p[2]), np.sin(p[2])
    return np.array([[c, -s, p[0]], [s, c, p[1]], [0, 0, 1.0]])


def unmat(m):
    return np.array([m[0, 2], m[1, 2], np.arctan2(m[1, 0], m[0, 0])])


def random_poses(n):
    return np.column_stack([RNG.uniform(-5, 5, (n, 2)), RNG.uniform(-np.pi, np.pi, n)])


def assert_pose_close(a, b, atol=1e-5):
    np.testing.assert_allclose(a[..., :2], b[..., :2], atol=atol)
    np.testing.assert_allclose(np.asarray(se2.angle_diff(a[..., 2], b[..., 2])), 0, atol=atol)


def test_compose_relative_inverse_match_matrices():
    a, b = random_poses(200), random_poses(200)
    ref_c = np.array([unmat(mat(x) @ mat(y)) for x, y in zip(a, b)])
    ref_r = np.array([unmat(np.linalg.inv(mat(x)) @ mat(y)) for x, y in zip(a, b)])
    ref_i = np.array([unmat(np.linalg.inv(mat(x))) for x in a])
    assert_pose_close(np.asarray(se2.compose(jnp.asarray(a), jnp.asarray(b))), ref_c)
    assert_pose_close(np.asarray(se2.relative(jnp.asarray(a), jnp.asarray(b))), ref_r)
    assert_pose_close(np.asarray(se2.inverse(jnp.asarray(a))), ref_i)


def test_wrap_angle_range_and_equivalence():
    x = RNG.uniform(-100, 100, 1000)
    w = np.asarray(se2.wrap_angle(jnp.asarray(x)))
    assert np.all(w >= -np.pi) and np.all(w < np.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(x), atol=1e-4)
    np.testing.assert_allclose(np.sin(w), np.sin(x), atol=1e-4)


def test_exp_matches_matrix_exponential():
    from scipy.linalg import expm

    tw = np.column_stack([RNG.uniform(-2, 2, (50, 2)), RNG.uniform(-3, 3, 50)])
    tw[:5, 2] = 0.0  # the straight-line limit
    tw[5:10, 2] = 1e-7
    for t in tw:
        xi = np.array([[0, -t[2], t[0]], [t[2], 0, t[1]], [0, 0, 0]])
        assert_pose_close(np.asarray(se2.exp(jnp.asarray(t))), unmat(expm(xi)), atol=2e-5)


def test_exp_is_nan_free_with_finite_gradients_at_zero():
    import jax

    g = jax.grad(lambda w: se2.exp(jnp.array([1.0, 0.2, w])).sum())(0.0)
    assert np.isfinite(g)
    assert np.all(np.isfinite(np.asarray(se2.exp(jnp.zeros(3)))))


angles = st.floats(-3.1, 3.1)
coords = st.floats(-10, 10)


@settings(max_examples=60, deadline=None)
@given(coords, coords, angles, coords, coords, angles)
def test_relative_then_compose_round_trip(x1, y1, t1, x2, y2, t2):
    car, block = jnp.array([x1, y1, t1]), jnp.array([x2, y2, t2])
    back = se2.compose(car, se2.relative(car, block))
    assert_pose_close(np.asarray(back), np.asarray(block), atol=1e-4)


@settings(max_examples=60, deadline=None)
@given(st.floats(-2, 2), st.floats(-2, 2), st.floats(-3.0, 3.0))
def test_log_inverts_exp(vx, vy, w):
    tw = jnp.array([vx, vy, w])
    np.testing.assert_allclose(np.asarray(se2.log(se2.exp(tw))), np.asarray(tw), atol=1e-4)
