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

Beyond the bumper's friction cone the block slides for real: with ``StableConfig.friction`` (or a
friction that the MPC's robust and adaptive options give the carry, :meth:`StableModel.with_physics`)
the block's centre, which a glued block would move at ``(vx, vy) = (1 - k y, k a)`` per unit
rear-axle speed (``k`` the rear axle's curvature 1/m, ``y`` the block's offset, ``a`` the rear axle
to the block's centre, m), moves at most at the cone's edge ``|vy| <= mu vx`` (quasi-static, with
the ellipsoidal limit surface the ground's friction force points along the centre's velocity, so
the bumper's force does, and it must lie in the cone). The difference slides the block along the
bumper, to the outside of the turn, by :func:`friction_slide` per metre driven.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import jax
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

    slip_bumper: tuple[float, float, float] = param(
        (0.0, 0.0, 0.0),
        doc="how (c1, c2, c3) grow per unit of 1/mu_b - 1/mu_b0 (block-bumper friction mu_b; fit: "
        "pushjax train stable on randomized data)",
    )
    slip_ground: tuple[float, float, float] = param(
        (0.0, 0.0, 0.0), doc="how (c1, c2, c3) grow per unit of 1/mu_g - 1/mu_g0 (block-ground friction mu_g)"
    )
    slip_reference: tuple[float, float] = param(
        (0.5, 0.5), doc="(mu_b0, mu_g0): the frictions at which `slip` holds (the scene's of the fit)"
    )
    friction: float | None = param(
        None,
        lo=0.0,
        hi=5.0,
        lo_open=True,
        doc="block-bumper friction the model assumes: steering beyond its friction cone slides the "
        "block along the bumper (quasi-static), and the slip law takes it; None: the block never "
        "leaves the cone (the thesis) and the slip law holds at slip_reference",
    )
    ground_friction: float | None = param(
        None, lo=0.0, hi=5.0, lo_open=True, doc="block-ground friction the slip law takes; None: slip_reference's"
    )

    def _check(self):
        for name in ("slip", "slip_bumper", "slip_ground"):
            if not all(math.isfinite(c) for c in getattr(self, name)):
                raise ConfigError(f"StableConfig.{name}={getattr(self, name)} must be finite")
        if not all(math.isfinite(m) and m > 0 for m in self.slip_reference):
            raise ConfigError(f"StableConfig.slip_reference={self.slip_reference} must be two frictions > 0")

    @property
    def friction_slip(self) -> bool:
        """Whether the slip law depends on the frictions."""
        return any(self.slip_bumper) or any(self.slip_ground)


class StableCarry(MarkovCarry):
    """The stable model's carry: :class:`MarkovCarry` and the frictions it assumes (``()`` each; None:
    block-bumper: glued, no friction slide; either: the slip law at ``slip_reference``)."""

    friction: jax.Array | None = None  # block-bumper
    ground: jax.Array | None = None  # block-ground


def slip_coefficients(config: StableConfig, friction=None, ground=None):
    """(c1, c2, c3) of the slip law at block-bumper ``friction`` and block-ground ``ground`` (None:
    the reference's), each an array of their broadcast shape."""
    out = [jnp.asarray(c, jnp.float32) for c in config.slip]
    for mu, mu0, gain in (
        (friction, config.slip_reference[0], config.slip_bumper),
        (ground, config.slip_reference[1], config.slip_ground),
    ):
        if mu is not None and any(gain):
            inv = 1.0 / jnp.asarray(mu, jnp.float32) - 1.0 / mu0
            out = [c + g * inv for c, g in zip(out, gain)]
    return tuple(out)


def friction_slide(steer, offset, axle_to_centre, friction, wheelbase):
    """Slide (m) of the block along the bumper per metre the rear axle drives, at steering ``steer``
    rad, for a block whose centre sits ``offset`` m left of the car's axis and ``axle_to_centre`` m
    ahead of the rear axle, with block-bumper ``friction``: 0 inside the friction cone, negative
    (to the car's right) for a left turn beyond it. Any broadcastable shapes."""
    kappa = jnp.tan(steer) / wheelbase
    vx, vy = 1.0 - kappa * offset, kappa * axle_to_centre
    reach = friction * jnp.maximum(vx, 0.0)
    return jnp.where(jnp.isfinite(friction), jnp.clip(vy, -reach, reach) - vy, 0.0)


def slide_per_metre(steer, slip):
    """The block's slide (m) along the bumper per metre driven at steering ``steer`` rad (any shape)."""
    c1, c2, c3 = slip
    return -(c1 * steer + c2 * steer * jnp.abs(steer) + c3 * steer**3)


@dataclasses.dataclass(frozen=True)
class StableModel(PushModel):
    config: StableConfig = StableConfig()
    name: str = "stable"
    physics = ("friction_block_bumper", "friction_block_ground")  # what with_physics sets

    @property
    def fused_cost(self) -> bool:
        """The MPC's fused kernels (:mod:`pushjax.mpc.evaluators`) compute the glued block's
        closed-form motion; a slip law, a friction or a subclass that changes the motion must not use them."""
        return (
            type(self).rollout_world is StableModel.rollout_world
            and not any(self.config.slip)
            and self.config.friction is None
            and not self.config.friction_slip
        )

    def with_physics(self, params, carry: StableCarry, values):
        """``(params, carry)`` assuming the frictions of ``values`` (either key may be missing: the
        carry's stays; traced values welcome)."""
        friction, ground = getattr(carry, "friction", None), getattr(carry, "ground", None)
        if "friction_block_bumper" in values:
            friction = jnp.asarray(values["friction_block_bumper"], jnp.float32)
        if "friction_block_ground" in values:
            ground = jnp.asarray(values["friction_block_ground"], jnp.float32)
        return params, StableCarry(block_rel=carry.block_rel, car=carry.car, friction=friction, ground=ground)

    def slide_rate(self, steer, rel, friction=None, ground=None):
        """Slide (m) along the bumper per metre driven at steering ``steer`` rad with the block at
        ``rel (3,)`` in the car frame, under the frictions (None: glued / the slip law's reference):
        the slip law plus the friction slide; None where both are zero. Broadcasts over all inputs."""
        cfg = self.config
        out = None
        if any(cfg.slip) or cfg.friction_slip:
            out = slide_per_metre(steer, slip_coefficients(cfg, friction, ground))
        if friction is not None:
            slide = friction_slide(
                steer, rel[1], rel[0] + self.car_params.rear_to_origin, friction, self.car_params.wheelbase
            )
            out = slide if out is None else out + slide
        return out

    def _slides(self, controls, carry: StableCarry):
        """Slide increments (m) along the bumper for ``controls (..., 2)``, one per control period
        (the block's offset held at its value in ``carry``: over one rollout it changes the friction
        slide by under 1 %); None where the block stays glued."""
        # (a plain MarkovCarry has no frictions: glued, the slip law at its reference)
        rate = self.slide_rate(
            controls[..., 1], carry.block_rel, getattr(carry, "friction", None), getattr(carry, "ground", None)
        )
        return None if rate is None else rate * controls[..., 0] * self.dt

    def init(self, params, history: History) -> StableCarry:
        cfg = self.config
        return StableCarry(
            block_rel=jnp.asarray(history.current, jnp.float32),
            car=jnp.asarray(history.car, jnp.float32),
            friction=None if cfg.friction is None else jnp.asarray(cfg.friction, jnp.float32),
            ground=None if cfg.ground_friction is None else jnp.asarray(cfg.ground_friction, jnp.float32),
        )

    def step(self, params, carry: StableCarry, car_pose, control):
        car = self.move_car(jnp.asarray(car_pose, jnp.float32), control)
        slides = self._slides(jnp.asarray(control, jnp.float32), carry)
        rel = carry.block_rel if slides is None else carry.block_rel.at[1].add(slides)
        return carry.replace(car=car, block_rel=rel), rel

    def rollout_world(self, params, carry: StableCarry, car_pose, controls):
        """(car (H, 3), block_rel (H, 3)) without a sequential loop (see :func:`pushjax.car.rollout`):
        the block rides along, sliding by the running sum of its slip."""
        cars = car_lib.rollout(car_pose, controls, self.dt, self.car_params)
        rel = jnp.broadcast_to(carry.block_rel, cars.shape)
        slides = self._slides(controls, carry)
        if slides is not None:
            rel = rel.at[..., 1].add(jnp.cumsum(slides, axis=-1))
        return cars, rel


def slip_regression(
    trajectories: Sequence, reference: tuple[float, float] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``(x (N, 3), y (N,))``: the slip law's three terms times the signed distance driven ``v dt``, and
    the change of the block's offset along the bumper (m), for every control period of
    ``trajectories`` (:class:`pushjax.data.Trajectory`) that starts and ends in bumper contact.

    With ``reference = (mu_b0, mu_g0)``, ``x`` is ``(N, 9)``: the three terms, then each times
    ``1/mu_b - 1/mu_b0`` and times ``1/mu_g - 1/mu_g0`` of the trajectory's drawn frictions
    (``Trajectory.physics``; the reference's where a trajectory has none): the rows of the
    friction-dependent law (``slip``, ``slip_bumper``, ``slip_ground`` of :class:`StableConfig`)."""
    width = 3 if reference is None else 9
    rows, target = [np.zeros((0, width))], [np.zeros(0)]
    for t in trajectories:
        rel = np.asarray(t.block_rel, np.float64)
        control = np.asarray(t.control, np.float64)
        keep = np.asarray(t.contact[:-1], bool) & np.asarray(t.contact[1:], bool)
        steer, dist = control[:, 1], control[:, 0] * t.dt
        terms = -np.stack([steer, steer * np.abs(steer), steer**3], axis=1) * dist[:, None]
        if reference is not None:
            drawn = t.physics or {}
            inv_b = 1.0 / drawn.get("friction_block_bumper", reference[0]) - 1.0 / reference[0]
            inv_g = 1.0 / drawn.get("friction_block_ground", reference[1]) - 1.0 / reference[1]
            terms = np.concatenate([terms, terms * inv_b, terms * inv_g], axis=1)
        rows.append(terms[keep])
        target.append(np.diff(rel[:, 1])[keep])
    return np.concatenate(rows), np.concatenate(target)


def fit_slip(trajectories: Sequence, min_transitions: int = 10) -> tuple[float, float, float]:
    """(c1, c2, c3) of :class:`StableConfig` by least squares over :func:`slip_regression`.

    Raises ValueError with fewer than ``min_transitions`` control periods in contact.
    """
    return solve_slip(*slip_regression(trajectories), min_transitions=min_transitions)


def solve_slip(x: np.ndarray, y: np.ndarray, min_transitions: int = 10) -> tuple[float, ...]:
    """The least-squares coefficients for the rows ``x (N, 3 or 9)``, ``y (N,)`` of :func:`slip_regression`."""
    if len(y) < min_transitions:
        raise ValueError(f"fit_slip needs at least {min_transitions} control periods in contact, got {len(y)}")
    coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    return tuple(float(c) for c in coef)
