"""One horizon step of the stable-push model and its cost, shared by the fused evaluators.

Under a stable push the block rides on the bumper, so a rollout is the car's bicycle arc per step
and the block's world pose follows from the constant relative pose (:mod:`pushjax.models.stable`).
:func:`cost_step` advances a vector of candidates by one step and adds the step's cost
(:func:`pushjax.mpc.cost.stage_cost`); the GPU kernels (:mod:`.fused_gpu`) run it in registers and
the CPU loop (:mod:`.fused_cpu`) on ``(K,)`` XLA vectors.
"""

from __future__ import annotations

import jax.numpy as jnp

from pushjax.fastmath import jnp_sincos
from pushjax.mpc.cost import CostTerms, add_stage, stage_cost, total_cost
from pushjax.se2 import _SMALL_ANGLE  # Taylor series of the arc below this |dtheta|, as se2.exp


def arc_step(x, y, c, s, th, v, phi, dt, car_params, sincos=jnp_sincos):
    """The car origin after holding (speed ``v`` m/s, steer ``phi`` rad) for ``dt`` s from
    (``x``, ``y`` m, heading ``th`` rad with cosine ``c`` and sine ``s``): ``(x, y, c, s, th)``."""
    sin_phi, cos_phi = sincos(phi)
    dth = v * sin_phi / (cos_phi * car_params.wheelbase) * dt  # omega dt, omega = v tan(phi) / L
    vx, vy = v * dt, car_params.rear_to_origin * dth
    sd, cd = sincos(dth)
    small = jnp.abs(dth) < _SMALL_ANGLE
    safe = jnp.where(small, 1.0, dth)
    a = jnp.where(small, 1.0 - dth * dth / 6.0, sd / safe)
    b = jnp.where(small, dth / 2.0 - dth * dth * dth / 24.0, (1.0 - cd) / safe)
    mx, my = a * vx - b * vy, b * vx + a * vy  # the arc in the car's frame before the step
    # The heading's cos and sin advance by a rotation, so the sequential chain has no trigonometry.
    return x + c * mx - s * my, y + s * mx + c * my, c * cd - s * sd, s * cd + c * sd, th + dth


def cost_step(carry, v, phi, ref_t, t, rel, terms: CostTerms, dt, car_params, sincos=jnp_sincos):
    """One horizon step for a vector of candidates. ``carry = (x, y, cos, sin, heading, cost,
    previous steer, this step's tracking error)``, each shaped like ``v`` and ``phi``, the step's
    controls; ``ref_t = (x, y, theta)`` the step's reference, ``rel = (x, y, theta)`` the block
    relative to the car, ``t`` the step (int)."""
    x, y, c, s, th, cost, prev_steer, _ = carry
    rx, ry, rth = rel
    x, y, c, s, th = arc_step(x, y, c, s, th, v, phi, dt, car_params, sincos)
    bx, by = x + c * rx - s * ry, y + s * rx + c * ry
    track, slide, smooth = stage_cost(terms, bx, by, th + rth, ry, ref_t, phi, prev_steer)
    if smooth is not None:  # none at the first step
        smooth = jnp.where(t > 0, smooth, 0.0)
    return x, y, c, s, th, add_stage(cost, track, slide, smooth), phi, track


def start_carry(car_pose, zero):
    """:func:`cost_step`'s carry before the first step, for the car at ``car_pose (3,)``; ``zero``
    is a zero vector shaped like the candidates' controls."""
    th0 = car_pose[2]
    return (
        zero + car_pose[0],
        zero + car_pose[1],
        zero + jnp.cos(th0),
        zero + jnp.sin(th0),
        zero + th0,
        zero,
        zero,
        zero,
    )


def final_cost(carry, terms: CostTerms):
    """The total cost after the last :func:`cost_step` (terminal term added); ``inf`` where not finite."""
    return total_cost(terms, carry[5], carry[7])
