"""The adaptive option (``mpc.adapt``): the two frictions estimated online from what the MPC sees.

Each call updates a posterior over a grid of values of each friction from the transition between
the previous call's observation and this one's (the command of the previous call acting for
``mpc.control_dt`` s in between), with exponential forgetting so that it follows a friction that
changes; the MPC then gives the estimate to its model (:meth:`pushjax.models.base.PushModel.with_physics`)
and, with ``mpc.robust`` on, draws its worlds from the posterior.

* Both, while the block rides the bumper and the car moves: the block's observed slide along the
  bumper against the slide the model predicts under each pair of frictions
  (:meth:`pushjax.models.stable.StableModel.slide_rate`: its slip law, which a fit on randomized
  data makes depend on both frictions, and the quasi-static friction slide beyond the bumper's
  friction cone, none inside it, so a block-bumper friction above what the steering needed is only
  bounded from below).
* Block-ground friction, while the block slides free ahead of the bumper (more than ``FREE_GAP``
  ahead of the nearest it has been seen to the car, as when the car brakes harder than the ground
  friction can stop it): the block's travel in a period against its travel in the period before
  minus the deceleration ``mu g``.

On the bumper, each pair of frictions runs its own scalar Kalman filter of the block's offset (pose
noise ``slide_noise``, unexplained slide ``slide_process`` per period) and is scored by its
innovations, so a slow creep shows over a long stretch; the free slide is Gaussian in the observed
travel (``travel_noise``). A transition without information (the same slide predicted by every
friction, no free slide) adds nothing. The posterior is joint, on a ``(G, G)`` grid (block-bumper
x block-ground), a few kB per loop, so a batch of loops estimates in the same jitted step.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import jax.scipy.special
import numpy as np
from flax import struct

from pushjax import se2
from pushjax.config import ConfigError, Validated, param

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
        0.002, lo=0.0, lo_open=True, hi=1.0, doc="m, std of the observed offset along the bumper (the pose's noise)"
    )
    slide_process: float = param(
        0.0003,
        lo=0.0,
        lo_open=True,
        hi=1.0,
        doc="m, std per period of the slide along the bumper that no friction explains (the model's error)",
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

    log_joint: jnp.ndarray  # (G, G) log-posterior of (block-bumper, block-ground) friction, up to a constant
    offset: jnp.ndarray  # (G, G) m the block's offset along the bumper, filtered under each pair of frictions
    offset_var: jnp.ndarray  # () m^2 its variance (the same for every pair)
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
        log_joint=jnp.zeros((g, g), jnp.float32),
        offset=jnp.zeros((g, g), jnp.float32),
        offset_var=jnp.full((), config.slide_noise**2, jnp.float32),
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


def update(config: AdaptConfig, est: FrictionEstimate, rel, car, dt: float, model) -> FrictionEstimate:
    """The estimate after observing the block at ``rel (3,)`` in the car frame of the car at ``car (3,)``
    (world), ``dt`` s after the previous call, whose command ``est.command`` acted in between;
    ``model`` (a :class:`~pushjax.models.stable.StableModel`) predicts the slide along the bumper
    under each pair of frictions. Non-finite poses add nothing."""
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
    # One scalar Kalman filter of the offset per pair of frictions: the observed offset's noise does
    # not add up over periods, so the slide a friction predicts is judged over the whole stretch on
    # the bumper, not period by period (which would drown a creep of 0.1 mm per period in 2 mm of noise).
    predicted = est.offset + model.slide_rate(steer, est.rel, grid[:, None], grid[None, :]) * speed * dt  # (G, G)
    var = est.offset_var + config.slide_process**2
    innovation_var = var + config.slide_noise**2
    bumper = jnp.where(on_bumper, -0.5 * (rel[1] - predicted) ** 2 / innovation_var, 0.0)
    gain = var / innovation_var
    offset = jnp.where(
        on_bumper, predicted + gain * (rel[1] - predicted), jnp.where(jnp.isfinite(rel[1]), rel[1], est.offset)
    )
    offset_var = jnp.where(on_bumper, var * (1.0 - gain), config.slide_noise**2)
    # Ground: a free slide's travel shrinks by mu g dt^2 per period (down to rest).
    travel = jnp.linalg.norm(block[:2] - est.block[:2])
    free = ok & (gap > FREE_GAP) & (gap_before > FREE_GAP) & (est.travel > MOVING)
    expected = jnp.maximum(est.travel - grid * GRAVITY * dt**2, 0.0)
    ground = jnp.where(free, _gauss(travel, expected, config.travel_noise), 0.0)[None, :]
    log_p = config.forgetting * est.log_joint + bumper + ground
    return est.replace(
        log_joint=log_p - jnp.max(log_p),
        offset=offset.astype(jnp.float32),
        offset_var=offset_var.astype(jnp.float32),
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
    return {name: value(config, log_posterior(est, name)) for name in ESTIMATED}


def log_posterior(est: FrictionEstimate, name: str):
    """The estimate's (G,) marginal log-posterior of friction ``name`` (one of :data:`ESTIMATED`)."""
    axis = 1 if name == "friction_block_bumper" else 0  # (the other friction summed out)
    return jax.scipy.special.logsumexp(est.log_joint, axis=axis)
