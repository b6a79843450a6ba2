"""Bicycle kinematics against a NumPy reference of the thesis' eq. 3.1 on the rear axle."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pushjax import car
from pushjax.config import ConfigError

P = car.CarParams()
RNG = np.random.default_rng(1)


def ref_exact(pose, u, dt, p=P):
    """Eq. 3.1 for the rear axle, then shifted to the body origin ``rear_to_origin`` ahead."""
    x, y, th = pose
    b = p.rear_to_origin
    xr, yr = x - b * np.cos(th), y - b * np.sin(th)
    v, phi = u
    th2 = th + v / p.wheelbase * np.tan(phi) * dt
    if abs(phi) < 1e-12:
        xr2, yr2 = xr + v * dt * np.cos(th), yr + v * dt * np.sin(th)
    else:
        r = p.wheelbase / np.tan(phi)
        xr2, yr2 = xr + r * (np.sin(th2) - np.sin(th)), yr + r * (-np.cos(th2) + np.cos(th))
    return np.array([xr2 + b * np.cos(th2), yr2 + b * np.sin(th2), (th2 + np.pi) % (2 * np.pi) - np.pi])


def test_exact_matches_eq_3_1_on_random_inputs():
    poses = np.column_stack([RNG.uniform(-3, 3, (300, 2)), RNG.uniform(-np.pi, np.pi, 300)])
    u = np.column_stack([RNG.uniform(-1, 1, 300), RNG.uniform(-0.38, 0.38, 300)])
    u[:20, 1] = 0.0
    dt = RNG.uniform(0.01, 0.5, 300)
    got = np.asarray(car.step_exact(jnp.asarray(poses), jnp.asarray(u), jnp.asarray(dt)))
    ref = np.array([ref_exact(p, v, d) for p, v, d in zip(poses, u, dt)])
    np.testing.assert_allclose(got[:, :2], ref[:, :2], atol=2e-5)
    np.testing.assert_allclose(np.cos(got[:, 2] - ref[:, 2]), 1.0, atol=1e-8)


def test_euler_matches_numpy_reference():
    poses = np.column_stack([RNG.uniform(-3, 3, (100, 2)), RNG.uniform(-np.pi, np.pi, 100)])
    u = np.column_stack([RNG.uniform(-1, 1, 100), RNG.uniform(-0.38, 0.38, 100)])
    dt = 0.02
    w = u[:, 0] * np.tan(u[:, 1]) / P.wheelbase
    vy = P.rear_to_origin * w
    th = poses[:, 2]
    ref = np.column_stack(
        [
            poses[:, 0] + (np.cos(th) * u[:, 0] - np.sin(th) * vy) * dt,
            poses[:, 1] + (np.sin(th) * u[:, 0] + np.cos(th) * vy) * dt,
            th + w * dt,
        ]
    )
    got = np.asarray(car.step_euler(jnp.asarray(poses), jnp.asarray(u), dt))
    np.testing.assert_allclose(got[:, :2], ref[:, :2], atol=1e-5)


def test_zero_steer_limit_is_nan_free_and_continuous():
    pose = jnp.array([0.3, -0.2, 0.7])
    at_zero = car.step_exact(pose, jnp.array([0.8, 0.0]), 0.5)
    near = car.step_exact(pose, jnp.array([0.8, 1e-6]), 0.5)
    assert np.all(np.isfinite(np.asarray(at_zero)))
    np.testing.assert_allclose(np.asarray(at_zero), np.asarray(near), atol=1e-5)
    grad = jax.jit(jax.grad(lambda s: car.step_exact(pose, jnp.stack([0.8, s]), 0.5).sum()))(0.0)
    assert np.isfinite(grad)


@settings(max_examples=50, deadline=None)
@given(st.floats(-1, 1), st.floats(-0.38, 0.38), st.floats(-3, 3))
def test_euler_agrees_with_exact_for_small_dt(v, phi, th):
    pose = jnp.array([0.0, 0.0, th])
    u = jnp.array([v, phi])
    for dt, tol in ((1e-2, 2e-4), (1e-3, 2e-6)):
        a = np.asarray(car.step_exact(pose, u, dt))
        b = np.asarray(car.step_euler(pose, u, dt))
        assert np.abs(a[:2] - b[:2]).max() < tol  # the Euler error is O(dt^2) per step


def test_rollout_chains_steps():
    u = jnp.asarray(RNG.uniform(-0.3, 0.3, (7, 2)) + [0.5, 0.0])
    poses = car.rollout(jnp.zeros(3), u, 0.1)
    p = jnp.zeros(3)
    for k in range(7):
        p = car.step_exact(p, u[k], 0.1)
        np.testing.assert_allclose(np.asarray(poses[k]), np.asarray(p), atol=1e-6)


def test_ackermann_wheels_share_one_turning_centre():
    for steer in (-0.38, -0.1, 0.05, 0.3):
        left, right = np.asarray(car.ackermann_angles(jnp.asarray(steer)))
        r = P.wheelbase / np.tan(steer)  # turning radius at the centre of the rear axle
        np.testing.assert_allclose(np.tan(left), P.wheelbase / (r - P.track / 2), rtol=1e-5)
        np.testing.assert_allclose(np.tan(right), P.wheelbase / (r + P.track / 2), rtol=1e-5)


def test_bad_params_name_the_field():
    with pytest.raises(ConfigError, match="wheelbase"):
        car.CarParams(wheelbase=-1.0)
    with pytest.raises(ConfigError, match="rear_to_origin"):
        car.CarParams(wheelbase=0.2, rear_to_origin=0.5)


def _np_arc(pose, control, dt):
    """One exact bicycle arc in float64 NumPy, from the circle geometry (independent of se2.exp)."""
    v, phi = control
    w = v * np.tan(phi) / P.wheelbase
    vx, vy = v, P.rear_to_origin * w
    a = w * dt
    if abs(a) < 1e-12:
        dx, dy = vx * dt, vy * dt
    else:
        dx = (np.sin(a) * vx - (1 - np.cos(a)) * vy) / w
        dy = ((1 - np.cos(a)) * vx + np.sin(a) * vy) / w
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return np.array([pose[0] + c * dx - s * dy, pose[1] + s * dx + c * dy, pose[2] + a])


def test_closed_form_rollout_equals_sequential_arcs_from_any_pose():
    rng = np.random.default_rng(3)
    u = rng.uniform([-1.0, -0.38], [1.0, 0.38], (3, 60, 2))
    u[0, :, 1] = 0.0  # straight lines too
    start = rng.uniform([-5, -5, -np.pi], [5, 5, np.pi], (3, 3))
    poses = np.asarray(car.rollout(jnp.asarray(start, jnp.float32), jnp.asarray(u, jnp.float32), 0.12))
    for b in range(3):
        p = start[b]
        for t in range(60):
            p = _np_arc(p, u[b, t], 0.12)
            np.testing.assert_allclose(poses[b, t, :2], p[:2], atol=2e-5)
            assert abs((poses[b, t, 2] - p[2] + np.pi) % (2 * np.pi) - np.pi) < 2e-5
