"""The stable-push model: the block stays glued to the bumper (thesis section 5, stable-push MPC).

Under a stable push the block does not move relative to the car, so its relative pose is constant
and its world pose follows the car's bicycle arc. It is exact whenever the steering stays inside
the stable set of :mod:`pushjax.mechanics`, which the MPC enforces through its steering bounds.

In MuJoCo's soft contact the block still slips along the bumper inside that set, by an amount per
metre driven that grows faster than the steering (``experiments/creep_study.py``). ``StableConfig.slip``
adds that slip as a fitted law: per step the block's offset along the bumper changes by

    dy = -(c1 d + c2 d |d| + c3 d^3) * v * dt        (d: steering rad, v: speed m/s, + = car's left)

so a left turn (d > 0) slides the block toward the car's right, the outside of the turn.
:func:`fit_slip` finds (c1, c2, c3) by least squares from recorded pushes (``pushjax train stable``).
The default, all zeros, is the thesis' glued model.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np

from pushjax import car as car_lib
from pushjax.config import ConfigError, Validated, param
from pushjax.models.base import History, MarkovCarry, PushModel


@dataclasses.dataclass(frozen=True)
class StableConfig(Validated):
    """The stable model's slip law (``--set model.stable.slip=[c1,c2,c3]``)."""

    slip: tuple[float, float, float] = param(
        (0.0, 0.0, 0.0),
        doc="(c1, c2, c3): slide along the bumper per metre driven is -(c1 d + c2 d|d| + c3 d^3) "
        "for steering d rad; zeros: the glued block of the thesis (fit: pushjax train stable)",
    )

    def _check(self):
        if not all(math.isfinite(c) for c in self.slip):
            raise ConfigError(f"StableConfig.slip={self.slip} must be finite")


def slide_per_metre(steer, slip):
    """The block's slide (m) along the bumper per metre driven at steering ``steer`` rad (any shape)."""
    c1, c2, c3 = slip
    return -(c1 * steer + c2 * steer * jnp.abs(steer) + c3 * steer**3)


@dataclasses.dataclass(frozen=True)
class StableModel(PushModel):
    config: StableConfig = StableConfig()
    name: str = "stable"

    @property
    def fused_cost(self) -> bool:
        """The MPC's fused kernels (:mod:`pushjax.mpc.evaluators`) compute the glued block's
        closed-form motion; a slip law or a subclass that changes the motion must not use them."""
        return type(self).rollout_world is StableModel.rollout_world and not any(self.config.slip)

    def _slides(self, controls):
        """Slide increments (m) along the bumper for ``controls (..., 2)``, one per control period."""
        return slide_per_metre(controls[..., 1], self.config.slip) * controls[..., 0] * self.dt

    def init(self, params, history: History) -> MarkovCarry:
        return MarkovCarry(
            block_rel=jnp.asarray(history.current, jnp.float32), car=jnp.asarray(history.car, jnp.float32)
        )

    def step(self, params, carry: MarkovCarry, car_pose, control):
        car = self.move_car(jnp.asarray(car_pose, jnp.float32), control)
        rel = carry.block_rel.at[1].add(self._slides(jnp.asarray(control, jnp.float32)))
        return carry.replace(car=car, block_rel=rel), rel

    def rollout_world(self, params, carry: MarkovCarry, car_pose, controls):
        """(car (H, 3), block_rel (H, 3)) without a sequential loop (see :func:`pushjax.car.rollout`):
        the block rides along, sliding by the running sum of its slip."""
        cars = car_lib.rollout(car_pose, controls, self.dt, self.car_params)
        rel = jnp.broadcast_to(carry.block_rel, cars.shape)
        if any(self.config.slip):
            rel = rel.at[..., 1].add(jnp.cumsum(self._slides(controls), axis=-1))
        return cars, rel


def slip_regression(trajectories: Sequence) -> tuple[np.ndarray, np.ndarray]:
    """``(x (N, 3), y (N,))``: the slip law's three terms times the signed distance driven ``v dt``, and
    the change of the block's offset along the bumper (m), for every control period of
    ``trajectories`` (:class:`pushjax.data.Trajectory`) that starts and ends in bumper contact."""
    rows, target = [np.zeros((0, 3))], [np.zeros(0)]
    for t in trajectories:
        rel = np.asarray(t.block_rel, np.float64)
        control = np.asarray(t.control, np.float64)
        keep = np.asarray(t.contact[:-1], bool) & np.asarray(t.contact[1:], bool)
        steer, dist = control[:, 1], control[:, 0] * t.dt
        terms = -np.stack([steer, steer * np.abs(steer), steer**3], axis=1) * dist[:, None]
        rows.append(terms[keep])
        target.append(np.diff(rel[:, 1])[keep])
    return np.concatenate(rows), np.concatenate(target)


def fit_slip(trajectories: Sequence, min_transitions: int = 10) -> tuple[float, float, float]:
    """(c1, c2, c3) of :class:`StableConfig` by least squares over :func:`slip_regression`.

    Raises ValueError with fewer than ``min_transitions`` control periods in contact.
    """
    return solve_slip(*slip_regression(trajectories), min_transitions=min_transitions)


def solve_slip(x: np.ndarray, y: np.ndarray, min_transitions: int = 10) -> tuple[float, float, float]:
    """The least-squares (c1, c2, c3) for the rows ``x (N, 3)``, ``y (N,)`` of :func:`slip_regression`."""
    if len(y) < min_transitions:
        raise ValueError(f"fit_slip needs at least {min_transitions} control periods in contact, got {len(y)}")
    coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    return tuple(float(c) for c in coef)
