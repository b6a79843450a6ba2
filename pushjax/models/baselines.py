"""Trivial baselines that every learned model must beat.

* :class:`ConstantVelocityModel`: the block keeps its last change relative to the car
  (``p_{t+1} - p_t = p_t - p_{t-1}``, from the last two history rows; zero with one row).
* The stable-push model (:class:`pushjax.models.stable.StableModel`) is the other baseline: the block
  stays fixed relative to the car.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from pushjax.models import common
from pushjax.models.base import History, PushModel


class VelocityCarry(struct.PyTreeNode):
    block_rel: jax.Array  # (3,)
    delta: jax.Array  # (3,) change per control period
    car: jax.Array  # (3,)


@dataclasses.dataclass(frozen=True)
class ConstantVelocityModel(PushModel):
    name: str = "constant_velocity"
    history_size: int = 2

    def init(self, params, history: History) -> VelocityCarry:
        delta = (
            common.pose_delta(history.block_rel[-2], history.block_rel[-1])
            if history.block_rel.shape[0] > 1
            else jnp.zeros(3)
        )
        delta = jnp.where(history.length > 1, delta, 0.0)
        return VelocityCarry(block_rel=history.current, delta=delta, car=jnp.asarray(history.car, jnp.float32))

    def step(self, params, carry: VelocityCarry, car_pose, control):
        rel = common.apply_delta(carry.block_rel, carry.delta)
        car = self.move_car(jnp.asarray(car_pose, jnp.float32), control)
        return carry.replace(block_rel=rel, car=car), rel
