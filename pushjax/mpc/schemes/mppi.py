"""MPPI: Gaussian samples around the warm start, averaged with weights ``exp(-cost / lambda)``.

Candidate 0 is the warm start itself; the others are ``clip(nominal + N(0, diag(std)))``, drawn
from the counter-based noise of :mod:`pushjax.noise` (the same numbers in XLA and inside the fused
kernels, which may draw them themselves: :meth:`Evaluator.sample_costs`). With ``mpc.landing`` the
warm start's speeds are capped by the landing profile, so with ``speed_std = 0`` (the default) every
candidate drives at the capped speeds; with speed noise a candidate may exceed the cap, and the
plan sent is capped. ``lambda`` is
``temperature`` times the spread (standard deviation) of the finite costs, so one setting holds
across cost scales.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from pushjax import noise
from pushjax.config import Validated, param
from pushjax.mpc.schemes.base import Plan, Scheme, register


@dataclasses.dataclass(frozen=True)
class MPPIConfig(Validated):
    """The ``mppi`` scheme's sampling and weighting."""

    temperature: float = param(0.05, lo=0.0, lo_open=True, doc="lambda, in units of the cost's spread")
    speed_std: float = param(0.0, lo=0.0, hi=5.0, doc="speed noise, m/s (0 = fixed speed)")
    steer_std: float = param(0.12, lo=0.0, hi=2.0, doc="steering noise, rad")


@register
class MPPI(Scheme):
    """Model predictive path integral control over ``samples`` candidates."""

    name = "mppi"
    Config = MPPIConfig

    @property
    def fixed_speed(self) -> bool:
        return self.settings.speed_std == 0

    @property
    def sampling(self) -> noise.Sampling:
        c, s = self.config, self.settings
        return noise.Sampling(
            speed_std=s.speed_std,
            steer_std=s.steer_std,
            speed_bounds=(c.speed_min, c.speed_max),
            steer_bounds=tuple(self.bounds),
        )

    def update(self, evaluator, nominal, key, state) -> Plan:
        costs, pick, weighted_sum = evaluator.sample_costs(
            nominal, noise.seed_words(key), self.config.samples, self.sampling
        )
        best = jnp.argmin(costs)
        finite = jnp.isfinite(costs)
        spread = jnp.maximum(jnp.std(jnp.where(finite, costs, costs[best])), 1e-6)
        w = jnp.where(finite, jnp.exp(-(costs - costs[best]) / (self.settings.temperature * spread)), 0.0)
        return Plan(weighted_sum(w) / jnp.maximum(w.sum(), 1e-12), costs, best, pick)
