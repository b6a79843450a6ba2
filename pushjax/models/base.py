"""One interface for every pushing dynamics model.

A model predicts the block pose *relative to the car* (thesis eqs. 4.2-4.5) and moves the car by its
bicycle kinematics, so the block's world pose is ``compose(car, block_rel)``. Every model offers

    carry              = model.init(params, history)
    carry              = model.advance(params, carry, history)              # streaming (see below)
    carry, block_rel   = model.step(params, carry, car_pose, control)       # block_rel: (3,)
    block_rel          = model.rollout(params, carry, car_pose, controls)   # controls: (H, 2) -> (H, 3)

``params`` is a pytree (network weights, GP training data, the MJX model, ...), passed as a jit
argument. ``carry`` is a pytree whose ``car`` field is the car pose (3,) after the last step. All of
it is pure and vmaps over K candidate control sequences: ``jax.vmap(model.rollout, (None, None, None, 0))``
shares one encoded history among all K (the MPC does exactly that).

``advance`` updates the carry of the previous control period by the history's newest row instead of
encoding the whole window again. Models with ``streams = True`` (the LSTM) do that in one cell; their
carry then remembers every row seen since the start, not only the window. Every other model encodes
the window (``advance = init``), which is exact.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from pushjax import car as car_lib
from pushjax import se2

MAX_HISTORY = 500  # thesis: LSTM sequence length


class History(struct.PyTreeNode):
    """What a model may condition on, right-aligned in fixed-size arrays so shapes never change.

    Row ``N - 1`` is the current state. Rows before ``N - length`` are padding (ignored).
    """

    block_rel: jax.Array  # (N, 3) block pose in the car frame, oldest first; last row = now
    control: jax.Array  # (N, 2) control applied after each row's pose; the last row is unused
    length: jax.Array  # () int, number of valid rows (>= 1)
    car: jax.Array  # (3,) current car pose in the world
    sim_state: Any = None  # the MJX environment State, for the MJX model only

    @classmethod
    def from_arrays(cls, block_rel, control, car, size: int = 1, sim_state=None) -> History:
        """Right-aligns the last ``size`` poses of ``block_rel (T+1, 3)`` and the ``T`` controls
        between them (``control (T, 2)``) into a History of ``size`` rows.

        Built with NumPy on the host, so a control loop pays no device dispatch (and no compile for
        each new history length) before its one jitted MPC call. ``block_rel`` may be one pose
        ``(3,)``; controls older than the kept poses are ignored; too few controls, no pose, a
        ``size`` below 1 or fields of other shapes raise ValueError.
        """
        block_rel = np.asarray(block_rel, np.float32)
        if block_rel.shape == (3,):
            block_rel = block_rel[None]
        if block_rel.ndim != 2 or block_rel.shape[1] != 3 or block_rel.shape[0] < 1:
            raise ValueError(f"block_rel has shape {block_rel.shape}; expected (T+1, 3) poses, at least one")
        control = np.asarray(control, np.float32)
        if control.size == 0:
            control = np.zeros((0, 2), np.float32)
        if control.ndim != 2 or control.shape[1] != 2:
            raise ValueError(f"control has shape {control.shape}; expected (T, 2) (speed m/s, steer rad)")
        car = np.asarray(car, np.float32)
        if car.shape != (3,):
            raise ValueError(f"car has shape {car.shape}; expected (3,) = (x m, y m, theta rad)")
        if int(size) != size or size < 1:
            raise ValueError(f"size={size} must be a whole number of rows, at least 1")
        size = int(size)
        n = min(size, block_rel.shape[0])
        if control.shape[0] < n - 1:
            raise ValueError(f"{n} poses need the {n - 1} controls between them; got {control.shape[0]}")
        rel = np.zeros((size, 3), np.float32)
        rel[size - n :] = block_rel[-n:]
        ctl = np.zeros((size, 2), np.float32)
        if n > 1:
            ctl[size - n : size - 1] = control[-(n - 1) :]
        return cls(block_rel=rel, control=ctl, length=np.asarray(n, np.int32), car=car, sim_state=sim_state)

    @property
    def current(self) -> jax.Array:
        """The current block pose relative to the car (3,)."""
        return self.block_rel[-1]


@dataclasses.dataclass(frozen=True)
class PushModel:
    """Base class: subclasses implement ``init`` and ``step``; ``rollout`` scans ``step``.

    ``dt`` is the control period (s) the model was built for; ``car`` the kinematics that move the car.
    """

    dt: float = 0.02
    car_params: car_lib.CarParams = car_lib.CarParams()
    history_size: int = 1  # rows of History the model reads (1 for Markov models)
    name: str = "model"
    streams: ClassVar[bool] = False  # True where ``advance`` is cheaper than ``init``
    fused_cost: ClassVar[bool] = False  # True where the MPC's fused evaluators model it (pushjax.mpc.evaluators)
    # Physical parameters (names of pushjax.sim.physics.PHYSICS) that with_physics sets, for the MPC's
    # robust and adaptive options; () for models that take none (the learned ones infer them).
    physics: ClassVar[tuple[str, ...]] = ()

    def init(self, params, history: History):
        raise NotImplementedError

    def advance(self, params, carry, history: History):
        """The carry for ``history`` given ``carry``, the one returned for the history one control
        period earlier. Default: encode ``history`` afresh (exact for every model)."""
        del carry
        return self.init(params, history)

    def step(self, params, carry, car_pose, control):
        raise NotImplementedError

    def with_physics(self, params, carry, values):
        """``(params, carry)`` under the physical ``values`` (a dict over :attr:`physics`, scalars,
        traced ones included). Models without physics raise ValueError."""
        raise ValueError(f"the {self.name} model takes no physical parameters (it has physics = ())")

    def fused_params(self, params, precision: str = "bf16", **launch):
        """``params`` prepared for a fused GPU rollout kernel, where the model has one (the LSTM);
        unchanged otherwise."""
        del precision, launch
        return params

    def rollout_batch(self, params, carry, car_pose, controls):
        """(cars (K, H, 3), block_rel (K, H, 3)) of K control sequences ``controls (K, H, 2)`` from
        one carry: :meth:`rollout_world` vmapped (models with a fused kernel override it)."""
        return jax.vmap(self.rollout_world, (None, None, None, 0))(params, carry, car_pose, controls)

    def move_car(self, car_pose, control):
        """The car's pose after one control period (exact bicycle arc, thesis eq. 3.1)."""
        return car_lib.step_exact(car_pose, control, self.dt, self.car_params)

    def rollout(self, params, carry, car_pose, controls):
        """Block poses relative to the car after each of ``controls (H, 2)``: (H, 3)."""
        return self.rollout_world(params, carry, car_pose, controls)[1]

    def rollout_world(self, params, carry, car_pose, controls):
        """(car poses (H, 3), block poses relative to the car (H, 3)) after each control."""

        def body(c, u):
            c, rel = self.step(params, c, c.car, u)
            return c, (c.car, rel)

        carry = carry.replace(car=jnp.asarray(car_pose, jnp.float32))
        _, (cars, rels) = jax.lax.scan(body, carry, controls)
        return cars, rels


def block_world(car_poses, block_rel):
    """World block poses (..., 3) from car poses and block poses relative to the car."""
    return se2.compose(car_poses, block_rel)


class MarkovCarry(struct.PyTreeNode):
    """Carry of first-order models: the current relative block pose and the car pose."""

    block_rel: jax.Array  # (3,)
    car: jax.Array  # (3,)
