"""SE(2) poses as arrays ``(..., 3)`` = (x m, y m, theta rad), with frame changes and wrapping.

All functions are pure ``jax.numpy`` and broadcast over leading axes, so they jit and vmap.
Convention: ``compose(a, b)`` is ``a * b`` (pose ``b`` expressed in frame ``a``, mapped to the world);
``relative(a, b) = inverse(a) * b`` is pose ``b`` seen from frame ``a``. The block pose relative to
the car (thesis ``p^{b->c}``) is ``relative(car, block)``; the world pose back is ``compose(car, rel)``.
"""

from __future__ import annotations

import jax.numpy as jnp

_SMALL_ANGLE = 1e-4  # below this |theta|, use Taylor series in exp/log (no 0/0)


def wrap_angle(theta):
    """Wraps angles (rad) to [-pi, pi)."""
    return (theta + jnp.pi) % (2.0 * jnp.pi) - jnp.pi


def angle_diff(a, b):
    """Smallest signed difference a - b (rad), in [-pi, pi)."""
    return wrap_angle(a - b)


def rotate(theta, xy):
    """Rotates vectors ``xy (..., 2)`` by ``theta (...)`` rad."""
    c, s = jnp.cos(theta), jnp.sin(theta)
    x, y = xy[..., 0], xy[..., 1]
    return jnp.stack([c * x - s * y, s * x + c * y], axis=-1)


def compose(a, b):
    """``a * b``: pose ``b (..., 3)`` given in frame ``a (..., 3)``, expressed in the world."""
    xy = a[..., :2] + rotate(a[..., 2], b[..., :2])
    return jnp.concatenate([xy, wrap_angle(a[..., 2] + b[..., 2])[..., None]], axis=-1)


def inverse(a):
    """Inverse pose: ``compose(a, inverse(a)) == identity``."""
    xy = -rotate(-a[..., 2], a[..., :2])
    return jnp.concatenate([xy, wrap_angle(-a[..., 2])[..., None]], axis=-1)


def relative(a, b):
    """Pose ``b`` seen from frame ``a``: ``inverse(a) * b``. Block relative to car: ``relative(car, block)``."""
    xy = rotate(-a[..., 2], b[..., :2] - a[..., :2])
    return jnp.concatenate([xy, wrap_angle(b[..., 2] - a[..., 2])[..., None]], axis=-1)


def _sinc_terms(theta):
    """(sin t / t, (1 - cos t) / t), NaN-free at t = 0 (Taylor series near zero)."""
    small = jnp.abs(theta) < _SMALL_ANGLE
    t = jnp.where(small, 1.0, theta)  # keep the unused branch finite so gradients stay finite too
    t2 = theta * theta
    a = jnp.where(small, 1.0 - t2 / 6.0, jnp.sin(t) / t)
    b = jnp.where(small, theta / 2.0 - theta * t2 / 24.0, (1.0 - jnp.cos(t)) / t)
    return a, b


def exp(twist):
    """Exponential map: body twist ``(vx, vy, omega) * dt (..., 3)`` to the pose it reaches from identity.

    Constant body twist for unit time traces an exact circular arc (a line when omega = 0).
    """
    vx, vy, w = twist[..., 0], twist[..., 1], twist[..., 2]
    a, b = _sinc_terms(w)
    x = a * vx - b * vy
    y = b * vx + a * vy
    return jnp.stack([x, y, wrap_angle(w)], axis=-1)


def log(pose):
    """Inverse of :func:`exp` for |theta| < pi: the body twist that reaches ``pose`` in unit time."""
    x, y, w = pose[..., 0], pose[..., 1], pose[..., 2]
    a, b = _sinc_terms(w)
    det = a * a + b * b
    vx = (a * x + b * y) / det
    vy = (-b * x + a * y) / det
    return jnp.stack([vx, vy, w], axis=-1)


def transform_points(pose, points):
    """Maps points ``(..., N, 2)`` given in frame ``pose (..., 3)`` to the world."""
    return pose[..., None, :2] + rotate(pose[..., None, 2], points)
