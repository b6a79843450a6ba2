"""The thesis' data-collection policies (section 4.2.1) as tables of piecewise-constant controls.

Every trajectory's controls are drawn from ``numpy.random.default_rng((seed, index))``, so a
trajectory's controls depend only on the seed and its index: never on batch size, shard or device
count. Its simulated poses depend on them too, up to float32 rounding: XLA may order a batch's sums
differently at another batch size, and contacts amplify the rounding to a few millimetres over a
long trajectory (BENCHMARKS.md and ``tests/test_generate.py`` measure it).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from pushjax.config import ConfigError, Validated, param
from pushjax.sim.physics import RANDOMIZED, RandomizeConfig
from pushjax.sim.physics import draw as draw_physics

POLICIES = ("straight", "curved", "random")


@dataclasses.dataclass(frozen=True)
class DataConfig(Validated):
    """Dataset generation (defaults: thesis section 4.2.1 and the original work's collection code)."""

    trajectories: int = param(536, lo=1, doc="number of trajectories")
    seed: int = param(0, lo=0, hi=2**32 - 1, doc="random seed (32 bits, as the other seeds)")
    policy_weights: tuple[float, float, float] = param((1.0, 1.0, 1.0), doc="straight, curved, random")
    speed_min: float = param(0.3, lo=0.0, lo_open=True, doc="m/s")
    speed_max: float = param(1.0, lo=0.0, lo_open=True, doc="m/s")
    steer_min: float = param(-0.3, lo=-1.2, hi=1.2, doc="rad")
    steer_max: float = param(0.3, lo=-1.2, hi=1.2, doc="rad")
    redraw_every: int = param(200, lo=1, doc="random policy: physics steps between new draws")
    offset_noise: float = param(0.005, lo=0.0, hi=0.1, doc="std of the block's start offset along the bumper, m")
    yaw_noise: float = param(0.03, lo=0.0, hi=0.5, doc="std of the block's start yaw relative to the car, rad")
    test_fraction: float = param(0.2, lo=0.0, hi=1.0, hi_open=True, doc="held-out share, by trajectory")
    shard_size: int = param(64, lo=1, doc="trajectories per shard (= simulated together)")
    chunk_steps: int = param(50, lo=1, doc="control steps per device call (stops early when all are done)")
    randomize: RandomizeConfig = param(RandomizeConfig())  # physics and timing drawn per trajectory

    def _check(self):
        if self.speed_min > self.speed_max:
            raise ConfigError(f"speed_min={self.speed_min} exceeds speed_max={self.speed_max}")
        if self.steer_min > self.steer_max:
            raise ConfigError(f"steer_min={self.steer_min} exceeds steer_max={self.steer_max}")
        w = self.policy_weights
        if any(x < 0 or not np.isfinite(x) for x in w) or sum(w) <= 0:
            raise ConfigError(f"policy_weights={w} must be non-negative with a positive sum")


def halton(index: np.ndarray, base: int = 2) -> np.ndarray:
    """Radical-inverse (Halton / van der Corput) values in [0, 1) of integer ``index`` >= 0."""
    index = np.asarray(index, dtype=np.int64).copy()
    out = np.zeros(index.shape, dtype=np.float64)
    f = 1.0 / base
    while np.any(index > 0):
        out += f * (index % base)
        index //= base
        f /= base
    return out


@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
    """Start pose and control table of a batch of episodes (numpy arrays, leading axis B)."""

    index: np.ndarray  # (B,) trajectory index in the dataset
    policy: np.ndarray  # (B,) int, index into POLICIES
    heading: np.ndarray  # (B,) car heading at reset, rad (Halton over 2 pi)
    offset: np.ndarray  # (B,) block offset along the bumper, m
    yaw_offset: np.ndarray  # (B,) block yaw relative to the car, rad
    segments: np.ndarray  # (B, S, 2) (speed m/s, steer rad), segment j holds from physics step j * redraw_every
    # (B,) per name of the drawn physics and timing parameters (cfg.randomize's given ranges; empty: none)
    physics: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)


def episode_specs(cfg: DataConfig, indices, max_steps: int, physics_dt: float | None = None) -> EpisodeSpec:
    """Policies and start poses for trajectories ``indices`` (ints), reproducible from ``cfg.seed``,
    and each one's physics and timing drawn from ``cfg.randomize``'s ranges
    (:func:`pushjax.sim.physics.draw`: a stream of its own, so the other draws never change; command
    delays in whole physics steps of ``physics_dt`` s)."""
    indices = np.asarray(indices, dtype=np.int64)
    n_seg = -(-max_steps // cfg.redraw_every)
    weights = np.asarray(cfg.policy_weights, dtype=np.float64)
    weights = weights / weights.sum()
    policy = np.zeros(len(indices), np.int32)
    offset = np.zeros(len(indices))
    yaw = np.zeros(len(indices))
    segments = np.zeros((len(indices), n_seg, 2))
    for row, idx in enumerate(indices):
        rng = np.random.default_rng((cfg.seed, int(idx)))
        kind = int(rng.choice(3, p=weights))
        policy[row] = kind
        offset[row] = cfg.offset_noise * rng.standard_normal()
        yaw[row] = cfg.yaw_noise * rng.standard_normal()
        speed = rng.uniform(cfg.speed_min, cfg.speed_max)
        if kind == 0:
            segments[row] = (speed, 0.0)
        elif kind == 1:
            segments[row] = (speed, rng.uniform(cfg.steer_min, cfg.steer_max))
        else:
            segments[row, :, 0] = rng.uniform(cfg.speed_min, cfg.speed_max, n_seg)
            segments[row, :, 1] = rng.uniform(cfg.steer_min, cfg.steer_max, n_seg)
    drawn = [draw_physics(cfg.randomize, cfg.seed, int(idx), physics_dt) for idx in indices]
    physics = {
        name: np.array([d[name] for d in drawn], np.float64) for name in RANDOMIZED if name in cfg.randomize.given
    }
    heading = 2.0 * np.pi * halton(indices + 1)
    heading = (heading + np.pi) % (2.0 * np.pi) - np.pi
    return EpisodeSpec(
        index=indices, policy=policy, heading=heading, offset=offset, yaw_offset=yaw, segments=segments, physics=physics
    )
