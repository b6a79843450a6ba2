"""Model names, their configs, and a factory: ``build(name, config) -> PushModel``.

The names and each model's class and config come from :mod:`pushjax.registry` (written there once).
Learned models (``lstm``, ``gp``, ``transformer``) take their architecture config, ``stable`` its
slip law (:class:`~pushjax.models.stable.StableConfig`; default: the glued block), ``constant_velocity``
none; ``mjx`` needs ``env=PushEnv(...)``. ``ModelConfig`` is the ``model`` section of
:class:`pushjax.settings.Settings`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from pushjax import car as car_lib
from pushjax import registry
from pushjax.config import Validated, param
from pushjax.models.base import PushModel
from pushjax.models.gp import GPConfig
from pushjax.models.lstm import LSTMConfig
from pushjax.models.stable import StableConfig
from pushjax.models.transformer import TransformerConfig

LEARNED = registry.LEARNED
TRAINABLE = registry.TRAINABLE  # `pushjax train`: the networks and GP learn, the stable model fits its slip
NETWORKS = registry.NETWORKS  # trained by gradient steps: train.* applies, a run resumes
NAMES = registry.MODELS
# name: architecture config class, for the models that have one (classes of the modules imported above)
CONFIGS = {n: registry.resolve(registry.model(n).config) for n in NAMES if registry.model(n).config}


@dataclasses.dataclass(frozen=True)
class ModelConfig(Validated):
    """Architecture of each learned model (``--set model.lstm.hidden=128``) and the stable model's
    slip law (``--set model.stable.slip=[c1,c2,c3]``)."""

    lstm: LSTMConfig = param(LSTMConfig())
    gp: GPConfig = param(GPConfig())
    transformer: TransformerConfig = param(TransformerConfig())
    stable: StableConfig = param(StableConfig())


def model_config(name: str, config: Any = None):
    """The architecture config of model ``name``: ``config`` itself, its section of a ModelConfig,
    or the default."""
    if name not in CONFIGS:
        return None
    cls = CONFIGS[name]
    if config is None:
        return cls()
    if isinstance(config, ModelConfig):
        return getattr(config, name)
    if not isinstance(config, cls):
        raise ValueError(f"model {name!r} takes a {cls.__name__} (or ModelConfig), got {type(config).__name__}")
    return config


def build(
    name: str, config: Any = None, *, dt: float = 0.02, car_params: car_lib.CarParams = car_lib.CarParams(), env=None
) -> PushModel:
    """A model by name. ``dt``: control period (s) of the data; ``car_params``: the car's kinematics."""
    if name not in NAMES:
        raise ValueError(f"model name {name!r} is unknown; expected one of {', '.join(NAMES)}")
    if not dt > 0:
        raise ValueError(f"dt={dt} must be positive (the control period, s)")
    common = {"dt": float(dt), "car_params": car_params}
    if name == "mjx" and env is None:
        raise ValueError("model 'mjx' needs env=PushEnv(...) (the scene to simulate)")
    # Resolved by name: the MJX model's module loads the simulator (mujoco), the others' are loaded already.
    cls = registry.resolve(registry.model(name).model)
    if name in CONFIGS:
        return cls(config=model_config(name, config), **common)
    if name == "mjx":
        return cls(env=env, **common)
    return cls(**common)
