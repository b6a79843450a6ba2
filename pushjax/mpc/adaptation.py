"""The adaptive option (``mpc.adapt``): the two frictions estimated online from what the MPC sees.

Each call updates a posterior over a grid of values of each friction from the transition between
the previous call's observation and this one's (the command of the previous call acting for
``mpc.control_dt`` s in between), with exponential forgetting so that it follows a friction that
changes; the MPC then gives the estimate to its model (:meth:`pushjax.models.base.PushModel.with_physics`)
and, with ``mpc.robust`` on, draws its worlds from the posterior.

* Block-bumper friction, while the block rides the bumper and the car moves: the block's observed
  slide along the bumper against the quasi-static slide each friction predicts
  (:func:`pushjax.models.stable.friction_slide`; none inside the friction cone, so a friction above
  what the steering needed is only bounded from below).
* Block-ground friction, while the block slides free ahead of the bumper (more than ``FREE_GAP``
  ahead of the nearest it has been seen to the car, as when the car brakes harder than the ground
  friction can stop it): the block's travel in a period against its travel in the period before
  minus the deceleration ``mu g``.

Both likelihoods are Gaussian in the observed length (``slide_noise``, ``travel_noise`` m), so a
transition without information (no slide predicted by any friction, no free slide) adds nothing.
Everything is a few ``(G,)`` vectors per loop, so a batch of loops estimates in the same jitted step.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
from flax import struct

from pushjax import se2
from pushjax.config import ConfigError, Validated, param
from pushjax.models.stable import friction_slide

GRAVITY = 9.81  # m/s^2
CONTACT_DRIFT = 0.005  # m: the block moved less than this along the push in one period: still on the bumper
FREE_GAP = 0.01  # m: the block this far ahead of the nearest it has been to the car: free of the bumper
MOVING = 0.002  # m: a free block that travelled less in a period may be at rest (its travel says little)
ESTIMATED = ("friction_block_bumper", "friction_block_ground")


@dataclasses.dataclass(frozen=True)
class AdaptConfig(Validated):
    """``mpc.adapt``: online estimates of the block-bumper and block-ground friction."""

    enabled: bool = param(False, doc="estimate both frictions online and give the estimate to the model")
    grid_lo: float = param(0.1, lo=0.0, lo_open=True, hi=5.0, doc="lowest friction on the estimate's grid")
    grid_hi: float = param(1.2, lo=0.0, lo_open=True, hi=5.0, doc="highest friction on the grid")
    grid_points: int = param(23, lo=2, hi=1000, doc="G, grid values per friction")
    forgetting: float = param(
        0.995, lo=0.0, hi=1.0, lo_open=True, doc="per call, of the log-likelihood so far (1: never forget)"
    )
    slide_noise: float = param(
        0.002, lo=0.0, lo_open=True, hi=1.0, doc="m, std of an observed slide along the bumper in one period"
    )
    travel_noise: float = param(
        0.003, lo=0.0, lo_open=True, hi=1.0, doc="m, std of the block's observed free travel in one period"
    )
    min_speed: float = param(0.05, lo=0.0, hi=10.0, doc="m/s: slower commands say nothing about the bumper")
    quantile: float | None = param(
        None,
        lo=0.0,
        hi=1.0,
        lo_open=True,
        hi_open=True,
        doc="the estimate given to the model: None the posterior mean; q that quantile (q < 0.5: cautious)",
    )

    def _check(self):
        if self.grid_lo >= self.grid_hi:
            raise ConfigError(f"grid_lo={self.grid_lo} must be below grid_hi={self.grid_hi}")

    @property
    def grid(self) -> np.ndarray:
        """(G,) the friction values the posterior weighs."""
        return np.linspace(self.grid_lo, self.grid_hi, self.grid_points, dtype=np.float32)


class FrictionEstimate(struct.PyTreeNode):
    """The estimator's state in :class:`pushjax.mpc.MPCState` (``estimate``)."""

    log_bumper: jnp.ndarray  # (G,) log-posterior of the block-bumper friction, up to a constant
    log_ground: jnp.ndarray  # (G,) log-posterior of the block-ground friction
    rel: jnp.ndarray  # (3,) the previous call's observed block pose in the car frame
    block: jnp.ndarray  # (3,) the previous call's block pose in the world
    travel: jnp.ndarray  # () m the block moved in the world in the period before that call
    contact_x: jnp.ndarray  # () m the nearest the block has been seen to the car, along the push (its contact)
    command: jnp.ndarray  # (2,) the previous call's command
    seen: jnp.ndarray  # () int calls so far (the first has no transition)
    informative: jnp.ndarray  # (2,) int transitions that informed (bumper, ground)


def start(config: AdaptConfig) -> FrictionEstimate:
    """The flat prior, before any observation."""
    g = config.grid_points
    return FrictionEstimate(
        log_bumper=jnp.zeros(g, jnp.float32),
        log_ground=jnp.zeros(g, jnp.float32),
        rel=jnp.zeros(3, jnp.float32),
        block=jnp.zeros(3, jnp.float32),
        travel=jnp.zeros((), jnp.float32),
        contact_x=jnp.full((), jnp.inf, jnp.float32),
        command=jnp.zeros(2, jnp.float32),
        seen=jnp.zeros((), jnp.int32),
        informative=jnp.zeros(2, jnp.int32),
    )


def _gauss(observed, predicted, std):
    return -0.5 * ((observed - predicted) / std) ** 2


def update(
    config: AdaptConfig, est: FrictionEstimate, rel, car, dt: float, rear_to_origin: float, wheelbase: float
) -> FrictionEstimate:
    """The estimate after observing the block at ``rel (3,)`` in the car frame of the car at ``car (3,)``
    (world), ``dt`` s after the previous call, whose command ``est.command`` acted in between (a car of
    ``wheelbase`` m whose pose is ``rear_to_origin`` m ahead of its rear axle). Non-finite poses add nothing."""
    grid = jnp.asarray(config.grid)
    rel = jnp.asarray(rel, jnp.float32)
    block = se2.compose(jnp.asarray(car, jnp.float32), rel)
    speed, steer = est.command[0], est.command[1]
    had = est.seen > 0
    ok = jnp.all(jnp.isfinite(rel)) & jnp.all(jnp.isfinite(block)) & had
    drift = rel[0] - est.rel[0]  # along the push, away from the bumper
    contact_x = jnp.where(jnp.isfinite(rel[0]), jnp.minimum(est.contact_x, rel[0]), est.contact_x)
    gap, gap_before = rel[0] - contact_x, est.rel[0] - contact_x
    # Bumper: the observed slide against each friction's (the car moved by the command).
    on_bumper = ok & (jnp.abs(drift) < CONTACT_DRIFT) & (gap < FREE_GAP) & (speed > config.min_speed)
    predicted = friction_slide(steer, est.rel[1], est.rel[0] + rear_to_origin, grid, wheelbase) * speed * dt
    bumper = jnp.where(on_bumper, _gauss(rel[1] - est.rel[1], predicted, config.slide_noise), 0.0)
    # Ground: a free slide's travel shrinks by mu g dt^2 per period (down to rest).
    travel = jnp.linalg.norm(block[:2] - est.block[:2])
    free = ok & (gap > FREE_GAP) & (gap_before > FREE_GAP) & (est.travel > MOVING)
    expected = jnp.maximum(est.travel - grid * GRAVITY * dt**2, 0.0)
    ground = jnp.where(free, _gauss(travel, expected, config.travel_noise), 0.0)
    f = config.forgetting
    log_b, log_g = f * est.log_bumper + bumper, f * est.log_ground + ground
    return est.replace(
        log_bumper=log_b - jnp.max(log_b),
        log_ground=log_g - jnp.max(log_g),
        rel=jnp.where(jnp.isfinite(rel), rel, est.rel),
        block=jnp.where(jnp.isfinite(block), block, est.block),
        travel=jnp.where(ok, travel, 0.0),
        contact_x=contact_x,
        seen=est.seen + 1,
        informative=est.informative + jnp.stack([on_bumper, free]).astype(jnp.int32),
    )


def sent(est: FrictionEstimate, command) -> FrictionEstimate:
    """``est`` knowing the command this call sent (it acts until the next call)."""
    return est.replace(command=jnp.asarray(command, jnp.float32))


def posterior(log_p):
    """(G,) probabilities of a log-posterior."""
    p = jnp.exp(log_p - jnp.max(log_p))
    return p / jnp.sum(p)


def quantiles(config: AdaptConfig, log_p, q):
    """The friction at the posterior's quantiles ``q (...)`` (linear between grid values)."""
    cdf = jnp.cumsum(posterior(log_p))
    grid = jnp.asarray(config.grid)
    # Each grid value holds the mass of the cell around it: interpolate the cdf at the cells' middles.
    mids = jnp.concatenate([jnp.zeros(1), cdf[:-1]]) + 0.5 * posterior(log_p)
    return jnp.interp(jnp.asarray(q, jnp.float32), mids, grid)


def value(config: AdaptConfig, log_p):
    """The estimate given to the model: the posterior mean, or ``config.quantile``."""
    if config.quantile is None:
        return jnp.sum(posterior(log_p) * jnp.asarray(config.grid))
    return quantiles(config, log_p, config.quantile)


def estimates(config: AdaptConfig, est: FrictionEstimate) -> dict:
    """``{name: ()}`` of both frictions (names of :data:`ESTIMATED`)."""
    return {
        "friction_block_bumper": value(config, est.log_bumper),
        "friction_block_ground": value(config, est.log_ground),
    }


def log_posterior(est: FrictionEstimate, name: str):
    """The estimate's (G,) log-posterior of friction ``name``."""
    return est.log_bumper if name == "friction_block_bumper" else est.log_ground
