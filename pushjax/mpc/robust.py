"""The robust option (``mpc.robust``): every candidate scored under M sampled worlds, by a risk.

Each step rolls every candidate out M times, once per variant of the world, and scores it by a
risk-aware blend of the M costs (:func:`risk_cost`)::

    cost_k = (1 - weight) * mean_m cost_mk + weight * CVaR_alpha(cost_k)     (risk="cvar")

``CVaR_alpha`` is the mean of the worst ``ceil(alpha M)`` of the M costs. The variants are

* physical: the model's own parameters (:attr:`pushjax.models.base.PushModel.physics`, e.g. the
  stable model's block-bumper friction) drawn by stratified sampling over the configured ranges
  (:func:`physics_samples`; each range split into M equal strata, one value in the middle of each,
  the strata of different parameters paired by a seeded permutation); with ``mpc.adapt`` on, from
  the estimate's posterior instead (:mod:`pushjax.mpc.adaptation`);
* and, for every model (the learned ones, which take no parameters, included), slip scenarios: the
  block slides along the bumper by an extra ``-c d`` per metre driven at steering ``d`` rad, with
  ``c`` at M normal quantiles of standard deviation ``slide_std`` (the slip law of
  :mod:`pushjax.models.stable`, as an uncertainty of the model's prediction).

The M rollouts run in the same jitted step (one more ``vmap``), on the XLA evaluator
(:class:`pushjax.mpc.evaluators.Robust`).
"""

from __future__ import annotations

import dataclasses
import math
from statistics import NormalDist

import jax.numpy as jnp
import numpy as np

from pushjax.config import ConfigError, Validated, param
from pushjax.sim.physics import BOUNDS, PHYSICS, Range, check_ranges

RISKS = ("cvar", "mean", "worst")


def _physics_range(name: str, default):
    lo, lo_open, hi, what = BOUNDS[name]
    within = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"
    return param(
        default, doc=f"[lo, hi] within {within} sampled for models that take it: {what}; None: the model's own value"
    )


@dataclasses.dataclass(frozen=True)
class RobustConfig(Validated):
    """``mpc.robust``: M sampled worlds per candidate and the risk that scores them (``samples=0``: off)."""

    samples: int = param(0, lo=0, hi=256, doc="M, worlds per candidate; 0: off (one world, the model's)")
    risk: str = param("cvar", choices=RISKS, doc="cvar: (1 - weight) mean + weight CVaR_alpha; mean; worst")
    alpha: float = param(0.25, lo=0.0, hi=1.0, lo_open=True, doc="CVaR's tail: the worst fraction of the M costs")
    weight: float = param(0.5, lo=0.0, hi=1.0, doc="CVaR's share of the cvar risk (0: the mean)")
    slide_std: float = param(
        0.0,
        lo=0.0,
        hi=5.0,
        doc="std of the extra slip c (m along the bumper per m driven per rad of steering) of the slip "
        "scenarios, for every model; 0: none",
    )
    seed: int = param(0, lo=0, hi=2**32 - 1, doc="the stratified sample's pairing")
    friction_block_ground: Range = _physics_range("friction_block_ground", (0.3, 0.8))
    friction_block_bumper: Range = _physics_range("friction_block_bumper", (0.3, 0.8))
    mass_scale: Range = _physics_range("mass_scale", (0.5, 2.0))
    car_mass_scale: Range = _physics_range("car_mass_scale", None)
    tyre_friction: Range = _physics_range("tyre_friction", None)

    def _check(self):
        check_ranges(self, PHYSICS)

    @property
    def enabled(self) -> bool:
        return self.samples > 0

    def sampled(self, model) -> tuple[str, ...]:
        """The physics the variants vary for ``model``: its own parameters with a range here."""
        return tuple(n for n in PHYSICS if n in model.physics and getattr(self, n) is not None)

    def check_model(self, model, adapted: tuple[str, ...] = ()) -> None:
        """ConfigError where the variants would all be one world for ``model`` (nothing to sample)."""
        if self.enabled and not self.sampled(model) and not adapted and self.slide_std == 0:
            takes = ", ".join(model.physics) or "no physical parameters"
            raise ConfigError(
                f"mpc.robust.samples={self.samples}: the {model.name} model takes {takes}, so with these ranges "
                f"every world is the same; give mpc.robust.slide_std > 0 (slip scenarios, any model)"
                + (" or a range of " + ", ".join(f"mpc.robust.{n}" for n in model.physics) if model.physics else "")
            )


def strata(m: int) -> np.ndarray:
    """(M,) the middles of M equal strata of [0, 1]: ``(i + 0.5) / M``."""
    return (np.arange(m) + 0.5) / m


def physics_samples(config: RobustConfig, names: tuple[str, ...]) -> dict[str, np.ndarray]:
    """``{name: (M,) values}``: each range's M strata middles, paired across names by a permutation
    from ``config.seed`` (the first name in order, so one name gives sorted values)."""
    m, rng = config.samples, np.random.default_rng(config.seed)
    out = {}
    for j, name in enumerate(names):
        lo, hi = getattr(config, name)
        u = strata(m) if j == 0 else rng.permutation(strata(m))
        out[name] = (lo + (hi - lo) * u).astype(np.float32)
    return out


def slip_scenarios(config: RobustConfig) -> np.ndarray:
    """(M,) extra slip coefficients: normal quantiles at the strata middles, times ``slide_std``
    (symmetric about 0; a permutation pairs them with the physics draws)."""
    z = np.array([NormalDist().inv_cdf(u) for u in strata(config.samples)])
    return (config.slide_std * np.random.default_rng(config.seed + 1).permutation(z)).astype(np.float32)


def tail_count(m: int, alpha: float) -> int:
    """How many of M costs CVaR_alpha averages: ``ceil(alpha M)``, at least 1."""
    return max(1, math.ceil(alpha * m - 1e-9))


def risk_cost(costs, risk: str = "cvar", alpha: float = 0.25, weight: float = 0.5):
    """``(K,)`` risk of the costs ``(M, K)`` of K candidates in M worlds (``inf`` stays ``inf``)."""
    if risk == "mean":
        return jnp.mean(costs, axis=0)
    if risk == "worst":
        return jnp.max(costs, axis=0)
    if risk != "cvar":
        raise ValueError(f"risk={risk!r}; expected one of {RISKS}")
    n = tail_count(costs.shape[0], alpha)
    tail = jnp.mean(jnp.sort(costs, axis=0)[-n:], axis=0)
    if weight == 1.0:  # (no 0 * inf where a world's cost is inf)
        return tail
    return (1.0 - weight) * jnp.mean(costs, axis=0) + weight * tail if weight else jnp.mean(costs, axis=0)
