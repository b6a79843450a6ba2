"""The stable-push model: the block stays glued to the bumper (thesis section 5, stable-push MPC).

Under a stable push the block does not move relative to the car, so its relative pose is constant
and its world pose follows the car's bicycle arc. It is exact whenever the steering stays inside
the stable set of :mod:`pushjax.mechanics`, which the MPC enforces through its steering bounds.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from pushjax import car as car_lib
from pushjax.models.base import History, MarkovCarry, PushModel


@dataclasses.dataclass(frozen=True)
class StableModel(PushModel):
    name: str = "stable"

    @property
    def fused_cost(self) -> bool:
        """The MPC's fused kernels (:mod:`pushjax.models.stable_kernel`) compute this class's closed-form
        motion; a subclass that changes it must not use them."""
        return type(self).rollout_world is StableModel.rollout_world

    def init(self, params, history: History) -> MarkovCarry:
        return MarkovCarry(block_rel=jnp.asarray(history.current, jnp.float32),
                           car=jnp.asarray(history.car, jnp.float32))

    def step(self, params, carry: MarkovCarry, car_pose, control):
        car = self.move_car(jnp.asarray(car_pose, jnp.float32), control)
        return carry.replace(car=car), carry.block_rel

    def rollout_world(self, params, carry: MarkovCarry, car_pose, controls):
        """(car (H, 3), block_rel (H, 3)) without a sequential loop (see :func:`pushjax.car.rollout`):
        the block rides along, so only the car moves."""
        cars = car_lib.rollout(car_pose, controls, self.dt, self.car_params)
        return cars, jnp.broadcast_to(carry.block_rel, cars.shape)
