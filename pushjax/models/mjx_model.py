"""The MJX simulator as a dynamics model: rollouts through the physics itself (an oracle).

``params`` is the MJX model (``env.mjx_model``), so it travels as a jit argument; the carry is the
environment :class:`~pushjax.sim.env.State`, which ``History.sim_state`` must supply.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from pushjax.models.base import History, PushModel
from pushjax.sim.env import PushEnv, State


class MjxCarry(struct.PyTreeNode):
    state: State
    car: jax.Array  # (3,) car pose after the last step, from the simulator


@dataclasses.dataclass(frozen=True, eq=False)
class MjxModel(PushModel):
    """Wraps a :class:`PushEnv`; ``params = env.mjx_model``."""

    env: PushEnv = None
    name: str = "mjx"

    def __post_init__(self):
        if self.env is None:
            raise ValueError("MjxModel needs env=PushEnv(...) (the scene to simulate)")

    def init(self, params, history: History) -> MjxCarry:
        if history.sim_state is None:
            raise ValueError("the MJX model needs History.sim_state (the environment state to roll out from)")
        return MjxCarry(state=history.sim_state, car=history.sim_state.obs.car)

    def step(self, params, carry: MjxCarry, car_pose, control):
        # A rollout must not freeze when the real episode would end: clear 'done' before stepping.
        state = carry.state.replace(done=jnp.zeros((), bool))
        state = self.env._step(params, state, control)
        return MjxCarry(state=state, car=state.obs.car), state.obs.block_rel

    def rollout_world(self, params, carry: MjxCarry, car_pose, controls):
        # The simulator owns the car pose: ``car_pose`` is ignored in favour of the carried state.
        def body(c, u):
            c, rel = self.step(params, c, c.car, u)
            return c, (c.car, rel)

        _, (cars, rels) = jax.lax.scan(body, carry, controls)
        return cars, rels
