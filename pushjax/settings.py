"""The root config of every ``pushjax`` command: one section per layer, each a frozen dataclass.

``pushjax config show`` prints it; ``--config FILE.json`` and ``--set section.field=value`` change it.
"""

from __future__ import annotations

import dataclasses

from pushjax.closed_loop import RunConfig
from pushjax.config import ConfigError, Validated, param
from pushjax.models.factory import ModelConfig
from pushjax.mpc import MPCConfig
from pushjax.planning.config import PlannerConfig
from pushjax.sim.env import SimConfig
from pushjax.sim.policies import DataConfig
from pushjax.sim.scene import SceneConfig
from pushjax.train import TrainConfig


@dataclasses.dataclass(frozen=True)
class Settings(Validated):
    """Everything a command can be configured with."""

    scene: SceneConfig = param(SceneConfig())
    sim: SimConfig = param(SimConfig())
    data: DataConfig = param(DataConfig())
    planner: PlannerConfig = param(PlannerConfig())
    mpc: MPCConfig = param(MPCConfig())
    run: RunConfig = param(RunConfig())
    model: ModelConfig = param(ModelConfig())
    train: TrainConfig = param(TrainConfig())

    def _check(self):
        self.data.randomize.check(
            self.scene, self.sim
        )  # delays within the delay line, masses within the scene's bounds
        half = 0.5 * self.scene.bumper_length
        if abs(self.run.offset) >= half:  # the block's centre would start beyond the bumper's end
            raise ConfigError(
                f"run.offset={self.run.offset} m puts the block off the bumper: it must lie within "
                f"+-{half:g} m (half of scene.bumper_length={self.scene.bumper_length} m)"
            )
