"""The MJX simulator as a dynamics model: rollouts through the physics itself (an oracle).

``params`` is the MJX model (``env.mjx_model``), so it travels as a jit argument; the carry is the
environment :class:`~pushjax.sim.env.State`, which ``History.sim_state`` must supply.

Its physics (:attr:`MjxModel.physics`) are the two block frictions: the scene's contacts are explicit
pairs whose friction is the pair's own (no mixing of geom values), so a friction sets the sliding
coefficients of its pairs in ``params.pair_friction`` directly, traced values included, and the
robust MPC's worlds (``mpc.robust``) simulate each candidate under their own frictions.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from pushjax.models.base import History, PushModel
from pushjax.sim.env import PushEnv, State
from pushjax.sim.scene import build_mjcf


class MjxCarry(struct.PyTreeNode):
    state: State
    car: jax.Array  # (3,) car pose after the last step, from the simulator


@dataclasses.dataclass(frozen=True, eq=False)
class MjxModel(PushModel):
    """Wraps a :class:`PushEnv`; ``params = env.mjx_model``."""

    env: PushEnv = None
    name: str = "mjx"
    physics: ClassVar[tuple[str, ...]] = ("friction_block_bumper", "friction_block_ground")

    def __post_init__(self):
        if self.env is None:
            raise ValueError("MjxModel needs env=PushEnv(...) (the scene to simulate)")
        # The contact pairs each friction sets, found as MuJoCo itself compiles them: the rows of
        # pair_friction that move when the scene's value of that friction alone changes.
        base = self.env.mj_model.pair_friction
        rows = {}
        for key in self.physics:
            probe = dataclasses.replace(self.env.scene, **{key: getattr(self.env.scene, key) * 0.5 + 0.1})
            moved = np.any(mujoco.MjModel.from_xml_string(build_mjcf(probe)).pair_friction != base, axis=1)
            rows[key] = np.flatnonzero(moved)
            if not len(rows[key]):
                raise ValueError(f"the scene has no contact pair whose friction is {key}")
        object.__setattr__(self, "_pair_rows", {k: np.asarray(v) for k, v in rows.items()})

    def with_physics(self, params, carry: MjxCarry, values):
        """``(params, carry)`` with the sliding friction of each given friction's contact pairs set
        (``values``: ``friction_block_bumper`` and/or ``friction_block_ground``, traced welcome)."""
        friction = params.pair_friction
        for key, rows in self._pair_rows.items():
            if key in values:
                mu = jnp.asarray(values[key], friction.dtype)
                friction = friction.at[rows, :2].set(mu)
        return params.replace(pair_friction=friction), carry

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
