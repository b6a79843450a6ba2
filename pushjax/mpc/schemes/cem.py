"""The cross-entropy method: a Gaussian over plans, refitted to its cheapest samples a few times.

Each iteration draws ``samples`` plans from ``N(mean, diag(std))`` (the first is the mean itself),
keeps the ``elites`` cheapest finite ones and refits mean and std to them. The command is the
better of the final mean and the warm start, so CEM never sends a plan it did not roll out.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from pushjax.config import ConfigError, Validated, param
from pushjax.mpc.schemes.base import Plan, Scheme, register


@dataclasses.dataclass(frozen=True)
class CEMConfig(Validated):
    """The ``cem`` scheme's iterations and its initial spread."""

    iterations: int = param(3, lo=1, hi=50)
    elites: int = param(64, lo=1, doc="the cheapest samples each refit uses (at most mpc.samples)")
    speed_std: float = param(0.0, lo=0.0, hi=5.0, doc="initial speed spread, m/s (floored at 1e-3)")
    steer_std: float = param(0.12, lo=0.0, hi=2.0, doc="initial steering spread, rad")


@register
class CEM(Scheme):
    """Cross-entropy method over ``samples`` candidates per iteration."""

    name = "cem"
    Config = CEMConfig

    @classmethod
    def check(cls, config) -> None:
        if config.cem.elites > config.samples:
            raise ConfigError(f"cem.elites={config.cem.elites} exceeds samples={config.samples}")

    @property
    def fixed_speed(self) -> bool:
        return self.settings.speed_std == 0

    def update(self, evaluator, nominal, key, state) -> Plan:
        c, s = self.config, self.settings
        cap = evaluator.speed_cap

        def iteration(dist, k):
            mean, std = dist
            noisy = mean[None] + std[None] * jax.random.normal(k, (c.samples, c.horizon, 2))
            cands = self.cap_speeds(self.clip(noisy), cap)
            cands = cands.at[0].set(mean)
            costs, _ = evaluator.costs(cands)
            order = jnp.argsort(costs)[: s.elites]
            # Only finite rollouts are elites; with none, the distribution stays as it was.
            ok = jnp.isfinite(costs[order]).astype(cands.dtype)[:, None, None]
            n = ok.sum()
            elite = cands[order]
            new_mean = jnp.sum(elite * ok, 0) / jnp.maximum(n, 1.0)
            new_std = jnp.sqrt(jnp.sum(ok * (elite - new_mean) ** 2, 0) / jnp.maximum(n, 1.0))
            return (jnp.where(n > 0, new_mean, mean), jnp.where(n > 0, jnp.maximum(new_std, 1e-3), std)), None

        std0 = jnp.tile(jnp.array([max(s.speed_std, 1e-3), s.steer_std], jnp.float32), (c.horizon, 1))
        (mean, _), _ = jax.lax.scan(iteration, (nominal, std0), jax.random.split(key, s.iterations))
        cands = jnp.concatenate([mean[None], nominal[None]], axis=0)
        costs, pick = evaluator.costs(cands)
        best = jnp.argmin(costs)  # the mean, unless the warm start rolls out better (or only it is finite)
        return Plan(cands[best], costs, best, pick)
