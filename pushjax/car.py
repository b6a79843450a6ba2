"""Kinematic bicycle model of the MuSHR car.

The car pose is the pose of the body origin (between the axles, ``rear_to_origin`` m ahead of the
rear axle), as the simulator and motion capture report it. The bicycle model of the thesis is stated
for the rear axle, which moves on a circle of radius ``R = L / tan(phi)``; a point ``b`` ahead of it
moves with body twist ``(v, b * omega, omega)``, ``omega = v tan(phi) / L``. With ``b = 0`` the two
forms below are the thesis' eq. 3.1 (exact arc) and eq. 4.3 (Euler).

Note on eq. 4.3: the thesis writes ``x += v sin(theta) dt, y += v cos(theta) dt``, which measures the
heading from the y axis and contradicts its own eq. 3.1. We use the convention of eq. 3.1
(``x' = v cos(theta)``, ``y' = v sin(theta)``) throughout.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from pushjax import se2
from pushjax.config import ConfigError, Validated, param


@dataclasses.dataclass(frozen=True)
class CarParams(Validated):
    """Geometry and command limits of the MuSHR car (from its MuJoCo model and the MuSHR VESC configuration)."""

    wheelbase: float = param(0.2965, lo=0.05, hi=2.0, lo_open=True, doc="axle to axle, m")
    track: float = param(0.23, lo=0.05, hi=2.0, doc="wheel centre to wheel centre across, m")
    wheel_radius: float = param(0.0488, lo=0.005, hi=0.5, doc="m")
    rear_to_origin: float = param(0.158, lo=0.0, hi=2.0, doc="rear axle to body origin, m")
    max_steer: float = param(0.38, lo=0.0, hi=1.2, lo_open=True, doc="|steering| limit, rad")
    max_speed: float = param(1.0, lo=0.0, hi=10.0, lo_open=True, doc="|speed| limit, m/s")

    def _check(self):
        if self.rear_to_origin > self.wheelbase:
            raise ConfigError(
                f"rear_to_origin={self.rear_to_origin} must not exceed "
                f"wheelbase={self.wheelbase} (the origin lies between the axles)"
            )


def body_twist(control, params: CarParams = CarParams()):
    """Body twist ``(vx m/s, vy m/s, omega rad/s) (..., 3)`` of the car origin for ``control (..., 2)``.

    ``control`` = (speed m/s of the rear axle, steering rad). Steering is not clipped here.
    """
    v, phi = control[..., 0], control[..., 1]
    omega = v * jnp.tan(phi) / params.wheelbase
    return jnp.stack([v, params.rear_to_origin * omega, omega], axis=-1)


def step_exact(pose, control, dt, params: CarParams = CarParams()):
    """Exact arc (thesis eq. 3.1): pose after holding ``control`` for ``dt`` s; NaN-free at zero steer.

    pose: (..., 3); control: (..., 2); dt: scalar or (...,) s; returns (..., 3).
    """
    return se2.compose(pose, se2.exp(body_twist(control, params) * jnp.asarray(dt)[..., None]))


def step_euler(pose, control, dt, params: CarParams = CarParams()):
    """Forward-Euler form (thesis eq. 4.3, standard heading convention). pose (..., 3) -> (..., 3)."""
    vx, vy, w = jnp.moveaxis(body_twist(control, params), -1, 0)
    th = pose[..., 2]
    c, s = jnp.cos(th), jnp.sin(th)
    return jnp.stack(
        [pose[..., 0] + (c * vx - s * vy) * dt, pose[..., 1] + (s * vx + c * vy) * dt, se2.wrap_angle(th + w * dt)],
        axis=-1,
    )


def rollout(pose, controls, dt, params: CarParams = CarParams(), exact: bool = True):
    """Poses after each control of ``controls (..., H, 2)`` from ``pose (..., 3)``; returns (..., H, 3).

    The exact form has no sequential loop: step ``t`` moves the car by the arc ``exp(xi_t dt)`` in its
    frame, whose heading before that step is ``theta_0 + sum_{j<t} dtheta_j``, so two cumulative sums
    (headings, then world displacements) give every pose at once. On a GPU this is two kernels
    instead of ``H`` loop iterations (a ``lax.scan`` step costs ~15 us of launch and sync there).
    """
    controls = jnp.asarray(controls, jnp.float32)
    pose = jnp.broadcast_to(jnp.asarray(pose, jnp.float32), controls.shape[:-2] + (3,))
    if exact:
        return arc_rollout(pose, se2.exp(body_twist(controls, params) * jnp.asarray(dt, jnp.float32)))

    def body(p, u):
        p = step_euler(p, u, dt, params)
        return p, p

    _, poses = jax.lax.scan(body, pose, jnp.moveaxis(controls, -2, 0))
    return jnp.moveaxis(poses, 0, -2)


def arc_rollout(pose, steps):
    """World poses ``(..., H, 3)`` after composing ``pose (..., 3)`` with the body-frame motions
    ``steps (..., H, 3)`` in turn: ``pose * steps_1 * ... * steps_t`` for each ``t``."""
    dtheta = steps[..., 2]
    heading_after = pose[..., None, 2] + jnp.cumsum(dtheta, axis=-1)
    moved = se2.rotate(heading_after - dtheta, steps[..., :2])
    xy = pose[..., None, :2] + jnp.cumsum(moved, axis=-2)
    return jnp.concatenate([xy, se2.wrap_angle(heading_after)[..., None]], axis=-1)


def ackermann_angles(steer, params: CarParams = CarParams()):
    """Left and right front-wheel angles (rad) that realise the bicycle steering angle ``steer``.

    Each wheel points at the same centre of rotation on the rear-axle line.
    """
    t = jnp.tan(steer)
    half = 0.5 * params.track
    # Denominators stay positive for |steer| < atan(2 L / track) (~1.2 rad), beyond max_steer.
    left = jnp.arctan(params.wheelbase * t / (params.wheelbase - half * t))
    right = jnp.arctan(params.wheelbase * t / (params.wheelbase + half * t))
    return jnp.stack([left, right], axis=-1)
