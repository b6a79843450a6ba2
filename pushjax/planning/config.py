"""Configuration of the lattice planner (``Settings.planner``)."""

from __future__ import annotations

import dataclasses

from pushjax.config import ConfigError, Validated, param


@dataclasses.dataclass(frozen=True)
class PlannerConfig(Validated):
    """x-y-theta lattice, motion primitives and search. Defaults follow the thesis where it has one."""

    resolution: float = param(0.05, lo=0.005, hi=1.0, doc="lattice cell size, m")
    num_headings: int = param(16, lo=8, hi=64, doc="heading bins; a multiple of 4 (turns need at least 8)")
    steer_source: str = param(
        "thesis",
        choices=("thesis", "ellipsoid", "stable", "fixed"),
        doc="steering limit: thesis 0.15 rad, the mechanics bounds, or steer_limit",
    )
    steer_limit: float = param(0.15, lo=0.0, hi=0.6, lo_open=True, doc="rad; used when steer_source=fixed")
    primitive_length: float = param(1.0, lo=0.05, hi=5.0, doc="target length of the long primitives, m")
    turn_steps: tuple[int, ...] = param((1,), doc="heading-bin changes of the turning primitives (each +-)")
    turn_cost_mult: int = param(2, lo=1, hi=100, doc="additionalactioncostmult of turns (SBPL pushing: 2)")
    short_primitives: bool = param(
        True,
        doc="add short straight primitives of each heading: one of "
        "short_length and the shortest one (so every cell ahead can be reached)",
    )
    short_length: float = param(0.15, lo=0.0, hi=2.0, doc="target length of the short primitives, m")
    reconfiguration: bool = param(False, doc="add +-90 deg re-approach primitives (car leaves, pushes another face)")
    reconfig_cost_mult: int = param(3, lo=1, hi=1000, doc="cost multiplier of a re-approach")
    rotate_cost_m_per_rad: float = param(
        1.0, lo=0.0, lo_open=True, doc="length charged per rad for a primitive that does not move the block, m"
    )
    samples_per_cell: int = param(2, lo=1, hi=10, doc="intermediate poses per cell length of a primitive")
    goal_tolerance: float = param(0.03, lo=0.0, hi=1.0, doc="block goal tolerance, m")
    path_spacing: float = param(0.05, lo=0.001, hi=1.0, doc="spacing of the output reference path, m")
    footprint: str = param(
        "car+block",
        choices=("car+block", "point"),
        doc="what is inflated into the map: the car and block outline, or the block centre only",
    )

    def _check(self):
        if self.num_headings % 4:
            raise ConfigError(f"num_headings={self.num_headings} must be a multiple of 4")
        for s in self.turn_steps:
            if not 1 <= s < self.num_headings // 4:
                raise ConfigError(f"turn_steps={self.turn_steps}: each must be in [1, {self.num_headings // 4 - 1}]")
