"""Model names, their configs, and a factory: ``build(name, config) -> PushModel``.

Learned models (``lstm``, ``gp``, ``transformer``) take their architecture config, ``stable`` its
slip law (:class:`~pushjax.models.stable.StableConfig`; default: the glued block), ``constant_velocity``
none; ``mjx`` needs ``env=PushEnv(...)``. ``ModelConfig`` is the ``model`` section of
:class:`pushjax.settings.Settings`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from pushjax import car as car_lib
from pushjax.config import Validated, param
from pushjax.models.base import PushModel
from pushjax.models.gp import GPConfig, GPModel
from pushjax.models.lstm import LSTMConfig, LSTMModel
from pushjax.models.stable import StableConfig, StableModel
from pushjax.models.transformer import TransformerConfig, TransformerModel

LEARNED = ("lstm", "gp", "transformer")
TRAINABLE = LEARNED + ("stable",)  # `pushjax train`: the networks and GP learn, the stable model fits its slip
NAMES = LEARNED + ("stable", "constant_velocity", "mjx")
CONFIGS = {"lstm": LSTMConfig, "gp": GPConfig, "transformer": TransformerConfig, "stable": StableConfig}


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


def build(name: str, config: Any = None, *, dt: float = 0.02,
          car_params: car_lib.CarParams = car_lib.CarParams(), env=None) -> PushModel:
    """A model by name. ``dt``: control period (s) of the data; ``car_params``: the car's kinematics."""
    if name not in NAMES:
        raise ValueError(f"model name {name!r} is unknown; expected one of {', '.join(NAMES)}")
    if not dt > 0:
        raise ValueError(f"dt={dt} must be positive (the control period, s)")
    common = {"dt": float(dt), "car_params": car_params}
    if name == "lstm":
        return LSTMModel(config=model_config(name, config), **common)
    if name == "gp":
        return GPModel(config=model_config(name, config), **common)
    if name == "transformer":
        return TransformerModel(config=model_config(name, config), **common)
    if name == "stable":
        return StableModel(config=model_config(name, config), **common)
    if name == "constant_velocity":
        from pushjax.models.baselines import ConstantVelocityModel

        return ConstantVelocityModel(**common)
    from pushjax.models.mjx_model import MjxModel

    if env is None:
        raise ValueError("model 'mjx' needs env=PushEnv(...) (the scene to simulate)")
    return MjxModel(env=env, **common)
