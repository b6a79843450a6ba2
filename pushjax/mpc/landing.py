"""Landing: slow down and stop with the block on the goal (``mpc.landing``, issue 26).

Without it the MPC pushes at the nominal speed ``V`` (``mpc.speed``) to the end of the path and
past it. A real car must stop there, and braking harder than the block's friction on the floor
decelerates it (about ``mu_g * g``) makes the block slide on ahead of the bumper. With landing the
block follows the speed profile along the reference

    v(s) = min(V, sqrt(2 a (L - s)))        (L the reference's length, s the block's progress)

cruising at ``V`` until its braking distance ``V^2 / (2 a)`` from the goal, then decelerating at
``a`` (``mpc.landing.deceleration``) to a stop at ``s = L``. From progress ``s0`` at time 0 the
block's arc length under the profile is, in closed form,

    s(t) = s0 + V t                                    for t < t_b = max(L - s0 - V^2 / (2 a), 0) / V
    s(t) = L - max(v_b - a (t - t_b), 0)^2 / (2 a)     after, with v_b = min(V, sqrt(2 a (L - s0)))

The MPC's timed waypoints are ``s(t)`` at the horizon steps (they stop at the goal instead of going
on past it), and each horizon step's planned speed is capped by the profile's mean speed over that
step, ``(s(t_k+1) - s(t_k)) / step_dt``: the speed that carries the block from one waypoint to the
next, so the plan slows at ``a`` at most and stops at the goal. Both are computed in the step
before any evaluator runs, so every scheme and evaluator (XLA, the fused CPU loop, the GPU kernels)
gets them alike.
"""

from __future__ import annotations

import jax.numpy as jnp


def _braking(progress, length, speed: float, deceleration: float):
    """(distance to go m, time at which braking starts s, speed then m/s) from ``progress``."""
    togo = jnp.maximum(jnp.asarray(length, jnp.float32) - jnp.asarray(progress, jnp.float32), 0.0)
    braking = speed * speed / (2.0 * deceleration)  # m from the goal at which braking starts
    t_brake = jnp.maximum(togo - braking, 0.0) / speed
    v_brake = jnp.sqrt(2.0 * jnp.float32(deceleration) * jnp.minimum(togo, braking))  # <= speed
    return togo, t_brake, v_brake


def arc_lengths(progress, length, speed: float, deceleration: float, times):
    """Arc lengths ``s(t)`` m at ``times (...)`` s >= 0 of a block that starts at ``progress`` m along
    a reference ``length`` m long and follows the stopping profile (module docstring): cruise at
    ``speed`` m/s, brake at ``deceleration`` m/s^2, stop at ``length``. Never beyond ``length``."""
    t = jnp.asarray(times, jnp.float32)
    length = jnp.asarray(length, jnp.float32)
    if speed <= 0:  # nowhere to go at no speed
        return jnp.broadcast_to(jnp.minimum(jnp.asarray(progress, jnp.float32), length), t.shape)
    togo, t_brake, v_brake = _braking(progress, length, speed, deceleration)
    a = jnp.float32(deceleration)
    left = jnp.where(t < t_brake, togo - speed * t, jnp.maximum(v_brake - a * (t - t_brake), 0.0) ** 2 / (2.0 * a))
    return length - jnp.clip(left, 0.0, togo)


def speed_caps(progress, length, speed: float, deceleration: float, step_dt: float, horizon: int):
    """The most speed (m/s) each of ``horizon`` steps of ``step_dt`` s may plan: the profile's mean
    speed over the step, ``(s(t_k+1) - s(t_k)) / step_dt`` with ``t_k = k step_dt`` (``(H,)``, at most
    ``speed``, exactly ``speed`` for a step before braking starts, 0 once the block is at the goal)."""
    t = jnp.arange(horizon + 1, dtype=jnp.float32) * step_dt
    mean = jnp.clip(jnp.diff(arc_lengths(progress, length, speed, deceleration, t)) / step_dt, 0.0, speed)
    if speed <= 0:
        return mean
    _, t_brake, _ = _braking(progress, length, speed, deceleration)
    return jnp.where(t[1:] <= t_brake, jnp.float32(speed), mean)
