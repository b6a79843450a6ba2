"""Builds models by name: ``build(name, config) -> PushModel``, and the ``model`` section of the settings.

The names and each model's class and config come from :mod:`pushjax.registry` (written there once).
Learned models (``lstm``, ``gp``, ``transformer``) take their architecture config, ``stable`` its
slip law (:class:`~pushjax.models.stable.StableConfig`; default: the glued block), ``constant_velocity``
none; a model that rolls out the simulator (``mjx``, the registry's ``needs_env``) needs
``env=PushEnv(...)``. ``ModelConfig`` is the ``model`` section of :class:`pushjax.settings.Settings`:
one field per registry entry with a config, in the registry's order.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from pushjax import car as car_lib
from pushjax import registry
from pushjax.config import Validated, param
from pushjax.models.base import PushModel

NAMES = registry.MODELS  # the other name lists (learned, trainable, ...) are pushjax.registry's
# name: architecture config class, for the models that have one (their modules are imported here)
CONFIGS = {n: registry.resolve(registry.model(n).config) for n in NAMES if registry.model(n).config}

# One field per model with a config, its default the config's default: ``model.lstm.hidden`` etc.
ModelConfig = dataclasses.make_dataclass(
    "ModelConfig",
    [(name, cls, param(cls())) for name, cls in CONFIGS.items()],
    bases=(Validated,),
    frozen=True,
    namespace={
        "__module__": __name__,
        "__doc__": """Architecture of each learned model (``--set model.lstm.hidden=128``) and the stable model's
    slip law (``--set model.stable.slip=[c1,c2,c3]``).""",
    },
)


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
    entry = registry.model(name)
    kwargs = {"dt": float(dt), "car_params": car_params}
    if entry.needs_env:
        if env is None:
            raise ValueError(f"model {name!r} needs env=PushEnv(...) (the scene to simulate)")
        kwargs["env"] = env
    if name in CONFIGS:
        kwargs["config"] = model_config(name, config)
    # Resolved by name: the MJX model's module loads the simulator (mujoco), the others' are loaded already.
    return registry.resolve(entry.model)(**kwargs)
