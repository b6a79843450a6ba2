"""The stable-push model: the block stays glued to the bumper (thesis section 5, stable-push MPC).

Under a stable push the block does not move relative to the car, so its relative pose is constant
and its world pose follows the car's bicycle arc. It is exact whenever the steering stays inside
the stable set of :mod:`pushjax.mechanics`, which the MPC enforces through its steering bounds.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from pushjax import car as car_lib
from pushjax import se2
from pushjax.models.base import History, MarkovCarry, PushModel


@dataclasses.dataclass(frozen=True)
class StableModel(PushModel):
    name: str = "stable"

    def init(self, params, history: History) -> MarkovCarry:
        return MarkovCarry(block_rel=jnp.asarray(history.current, jnp.float32),
                           car=jnp.asarray(history.car, jnp.float32))

    def step(self, params, carry: MarkovCarry, car_pose, control):
        car = self.move_car(jnp.asarray(car_pose, jnp.float32), control)
        return carry.replace(car=car), carry.block_rel

    def rollout_world(self, params, carry: MarkovCarry, car_pose, controls):
        """(car (H, 3), block_rel (H, 3)) in O(log H) depth: the car's pose after step t is
        ``car_pose * exp(xi_1) * ... * exp(xi_t)`` and SE(2) composition is associative, so a parallel
        prefix (``associative_scan``) replaces the sequential scan; this matters on GPUs, where each
        step of a scan costs a kernel launch."""
        twists = car_lib.body_twist(controls, self.car_params) * self.dt
        steps = se2.exp(twists)
        prefix = jax.lax.associative_scan(se2.compose, steps, axis=-2)
        cars = se2.compose(jnp.asarray(car_pose, jnp.float32)[..., None, :], prefix)
        return cars, jnp.broadcast_to(carry.block_rel, cars.shape)
