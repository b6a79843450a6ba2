"""The original work's fixed library: every candidate rolled out, the cheapest one sent.

The library holds ``steer_levels ** blocks`` sequences at the nominal speed, each a run of
``blocks`` constant-steer blocks, optionally pruned to ``keep`` by dispersion, plus a stop sequence;
the warm start (the last plan, shifted) joins them each step (thesis: 9 levels x 3 blocks of 4
steps = 729 sequences, pruned to 30).
"""

from __future__ import annotations

import dataclasses
import itertools

import jax.numpy as jnp
import numpy as np

from pushjax import car as car_lib
from pushjax.config import ConfigError, Validated, param
from pushjax.mpc.schemes.base import Plan, Scheme, register

MAX_LATTICE = 1 << 20  # sequences in a lattice library, as for mpc.samples


@dataclasses.dataclass(frozen=True)
class LatticeConfig(Validated):
    """The library of the ``lattice`` scheme."""

    steer_levels: int = param(9, lo=1, hi=101, doc="steering values in [-max, max]")
    blocks: int = param(3, lo=1, hi=100, doc="constant-steer blocks per sequence (the horizon must divide evenly)")
    keep: int = param(0, lo=0, doc="keep this many sequences by dispersion (0 = all)")


@register
class Lattice(Scheme):
    """Searches the fixed library and the warm start; sends the cheapest (its first control)."""

    name = "lattice"
    Config = LatticeConfig

    def __init__(self, config, bounds):
        super().__init__(config, bounds)
        self.library = jnp.asarray(lattice_library(config, bounds))  # (K - 1, H, 2)

    @classmethod
    def check(cls, config) -> None:
        s = config.lattice
        if config.horizon % s.blocks:
            raise ConfigError(f"horizon={config.horizon} must be a multiple of lattice.blocks={s.blocks}")
        if s.steer_levels**s.blocks > MAX_LATTICE:
            raise ConfigError(
                f"lattice.steer_levels={s.steer_levels} ** lattice.blocks={s.blocks} = "
                f"{float(s.steer_levels) ** s.blocks:.3g} sequences; at most {MAX_LATTICE:,} "
                f"(the cap of mpc.samples)"
            )

    @property
    def num_candidates(self) -> int:
        return int(self.library.shape[0] + 1)

    def update(self, evaluator, nominal, key, state) -> Plan:
        # With mpc.landing the library's speeds slow down with the profile too.
        cands = self.cap_speeds(jnp.concatenate([self.library, nominal[None]], axis=0), evaluator.speed_cap)
        costs, pick = evaluator.costs(cands)
        best = jnp.argmin(costs)
        return Plan(cands[best], costs, best, pick)


def lattice_library(config, bounds) -> np.ndarray:
    """The library of ``config`` (an :class:`~pushjax.mpc.MPCConfig`) within the steering
    ``bounds`` (min, max) rad: ``steer_levels ** blocks`` constant-steer-block sequences at
    ``config.speed``, pruned to ``keep`` by dispersion, plus a stop sequence. (K, H, 2) float32."""
    s = config.lattice
    levels = np.linspace(bounds[0], bounds[1], s.steer_levels)
    if s.steer_levels == 1:  # one level: drive straight (or as near as the bounds allow)
        levels = np.array([np.clip(0.0, bounds[0], bounds[1])])
    block = config.horizon // s.blocks
    steer = np.array([np.repeat(np.array(c), block) for c in itertools.product(levels, repeat=s.blocks)])
    lib = np.stack([np.full_like(steer, config.speed), steer], axis=-1)
    if s.keep and s.keep < len(lib):
        lib = lib[_disperse(lib, config.step_dt, s.keep)]
    stop = np.zeros((1, config.horizon, 2))
    return np.concatenate([lib, stop]).astype(np.float32)


def _disperse(lib: np.ndarray, step_dt: float, keep: int) -> np.ndarray:
    """Indices of ``keep`` sequences of ``lib (K, H, 2)`` by greedy farthest-point selection on
    their car paths (bicycle model, ``step_dt`` s per step), starting from the straightest."""
    paths = np.asarray(car_lib.rollout(jnp.zeros(3), jnp.asarray(lib), step_dt))[..., :2].reshape(len(lib), -1)
    chosen = [int(np.argmin(np.abs(lib[:, :, 1]).sum(1)))]
    d = np.linalg.norm(paths - paths[chosen[0]], axis=1)
    while len(chosen) < keep:
        i = int(np.argmax(d))
        chosen.append(i)
        d = np.minimum(d, np.linalg.norm(paths - paths[i], axis=1))
    return np.array(sorted(chosen))
