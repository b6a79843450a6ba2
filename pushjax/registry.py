"""One registry of pushjax's dynamics models and controllers: each name is written here once.

Every tool reads its names from here: the command line's choices, the closed loop's
``run.controller``, the onboard loop's ``mpc_<name>`` controllers, training and the experiments.
Importing this module loads no JAX (the car side of the onboard loop reads it), so classes are
named as ``"module:attribute"`` strings and imported on demand by :func:`resolve`, as Gymnasium's
entry points are::

    from pushjax import registry
    registry.CONTROLLERS            # ('stable', 'lstm', 'gp', 'transformer', 'mjx')
    registry.model("lstm").learned  # True
    LSTMModel = registry.resolve(registry.model("lstm").model)

A new model is one entry in :data:`_MODELS` (and a new MPC controller over it one in
:data:`_CONTROLLERS`); a new MPC scheme registers in :mod:`pushjax.mpc.schemes`.
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any


@dataclasses.dataclass(frozen=True)
class ModelEntry:
    """A dynamics model. ``model`` / ``config``: ``"module:Class"`` of its
    :class:`~pushjax.models.base.PushModel` and of its architecture config (None: it has none);
    ``learned``: it has params fitted to data (a checkpoint); ``trainable``: ``pushjax train NAME``
    fits it (the networks and the GP learn, the stable model fits its slip law); ``network``: it
    trains by gradient steps (optax), so the ``train.*`` settings apply and a run resumes."""

    name: str
    summary: str
    model: str
    config: str | None = None
    learned: bool = False
    trainable: bool = False
    network: bool = False


@dataclasses.dataclass(frozen=True)
class ControllerEntry:
    """A sampling MPC over the dynamics model ``model`` (a :data:`MODELS` name).
    ``checkpoint``: it needs trained params (``run.model_dir`` or a checkpoint shipped with the
    package)."""

    name: str
    summary: str
    model: str
    checkpoint: bool = False


_MODELS = (
    ModelEntry(
        "lstm",
        "LSTM over the pose history (thesis ch. 4)",
        "pushjax.models.lstm:LSTMModel",
        "pushjax.models.lstm:LSTMConfig",
        learned=True,
        trainable=True,
        network=True,
    ),
    ModelEntry(
        "gp",
        "Gaussian process, first-order Markov",
        "pushjax.models.gp:GPModel",
        "pushjax.models.gp:GPConfig",
        learned=True,
        trainable=True,
    ),
    ModelEntry(
        "transformer",
        "causal Transformer over the pose history",
        "pushjax.models.transformer:TransformerModel",
        "pushjax.models.transformer:TransformerConfig",
        learned=True,
        trainable=True,
        network=True,
    ),
    ModelEntry(
        "stable",
        "stable push: the block rides the bumper (optional fitted slip law)",
        "pushjax.models.stable:StableModel",
        "pushjax.models.stable:StableConfig",
        trainable=True,
    ),
    ModelEntry(
        "constant_velocity",
        "the block keeps its last move relative to the car (a baseline)",
        "pushjax.models.baselines:ConstantVelocityModel",
    ),
    ModelEntry("mjx", "the MJX simulator itself (an oracle)", "pushjax.models.mjx_model:MjxModel"),
)

# In the order the thesis' experiments run them: the CPU default first.
_CONTROLLERS = (
    ControllerEntry("stable", "MPC over the stable-push model, on the stable steering set (the CPU default)", "stable"),
    ControllerEntry("lstm", "MPC over the LSTM (a small one ships with the package)", "lstm", checkpoint=True),
    ControllerEntry("gp", "MPC over the GP", "gp", checkpoint=True),
    ControllerEntry("transformer", "MPC over the Transformer", "transformer", checkpoint=True),
    ControllerEntry("mjx", "MPC whose rollouts run the MJX simulator", "mjx"),
)

MODELS: tuple[str, ...] = tuple(e.name for e in _MODELS)
LEARNED: tuple[str, ...] = tuple(e.name for e in _MODELS if e.learned)
TRAINABLE: tuple[str, ...] = tuple(e.name for e in _MODELS if e.trainable)
NETWORKS: tuple[str, ...] = tuple(e.name for e in _MODELS if e.network)
CONTROLLERS: tuple[str, ...] = tuple(e.name for e in _CONTROLLERS)
DEFAULT_CONTROLLER = "stable"


def _lookup(entries, name: str, kind: str, field: str):
    for e in entries:
        if e.name == name:
            return e
    names = ", ".join(e.name for e in entries)
    raise ValueError(f"{field}={name!r} is not a known {kind}; expected one of {names}")


def model(name: str, field: str = "model") -> ModelEntry:
    """The entry of model ``name``; a ValueError naming ``field`` and the known names otherwise."""
    return _lookup(_MODELS, name, "model", field)


def controller(name: str, field: str = "controller") -> ControllerEntry:
    """The entry of controller ``name``; a ValueError naming ``field`` and the known names otherwise."""
    return _lookup(_CONTROLLERS, name, "controller", field)


def resolve(spec: str) -> Any:
    """The object a ``"module:attribute"`` string names, imported now."""
    module, _, attribute = spec.partition(":")
    return getattr(importlib.import_module(module), attribute)
