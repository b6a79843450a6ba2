"""One registry of pushjax's dynamics models and controllers: each name, and what sets one model
or controller apart from the others, is written here once.

Every tool reads them from here: the command line's choices, the closed loop's ``run.controller``,
the onboard loop's ``mpc_<name>`` controllers, the ``model`` section of the settings
(:class:`pushjax.models.factory.ModelConfig`), training and the experiments. Importing this module
loads no JAX (the car side of the onboard loop reads it), so classes and functions are named as
``"module:attribute"`` strings and imported on demand by :func:`resolve`, as Gymnasium's entry
points are::

    from pushjax import registry
    registry.CONTROLLERS            # ('stable', 'lstm', 'gp', 'transformer', 'mjx')
    registry.model("lstm").learned  # True
    LSTMModel = registry.resolve(registry.model("lstm").model)

A model's entry (:class:`ModelEntry`) holds its class and architecture config (a section
``model.<name>`` of the settings), whether it has fitted params, how ``pushjax train`` fits it, the
``--small`` settings of that fit, whether it needs the simulator, and its label in tables. A
controller's entry (:class:`ControllerEntry`) holds its model, the function that builds its MPC,
and whether it needs a checkpoint (and which one ships with the package).

Adding a model is one entry in :data:`_MODELS` (plus the model's own module), and an MPC
controller over it one in :data:`_CONTROLLERS`; a new MPC scheme registers in
:mod:`pushjax.mpc.schemes`.
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any

FITS = ("network", "gp", "slip")  # how `pushjax train` fits a model: ModelEntry.fit


@dataclasses.dataclass(frozen=True)
class ModelEntry:
    """A dynamics model. ``model`` / ``config``: ``"module:Class"`` of its
    :class:`~pushjax.models.base.PushModel` and of its architecture config (None: it has none; a
    config is the section ``model.<name>`` of the settings); ``learned``: it has params fitted to
    data (a checkpoint); ``fit``: how ``pushjax train NAME`` fits it (None: it is not trained):
    ``"network"`` by gradient steps (optax), so the ``train.*`` settings apply and a run resumes;
    ``"gp"`` the GP's hyperparameters (``GPModel.fit``: of ``train.*`` only ``train.seed``
    applies); ``"slip"`` the stable model's slip law by least squares; ``small``: the ``--small``
    settings of that fit (seconds on a CPU), after the common ones of :mod:`pushjax.train`;
    ``needs_env``: it rolls out the simulator, so it is built with ``env=PushEnv(...)``;
    ``label``: its name in tables (default: the name)."""

    name: str
    summary: str
    model: str
    config: str | None = None
    learned: bool = False
    fit: str | None = None
    small: tuple[str, ...] = ()
    needs_env: bool = False
    label: str | None = None

    def __post_init__(self):
        if self.fit is not None and self.fit not in FITS:
            raise ValueError(f"model {self.name!r}: fit={self.fit!r} is not one of {', '.join(FITS)}")

    @property
    def trainable(self) -> bool:
        """``pushjax train NAME`` fits it (the networks and the GP learn, the stable model fits its slip law)."""
        return self.fit is not None

    @property
    def network(self) -> bool:
        """It trains by gradient steps (optax): the ``train.*`` settings apply and a run resumes."""
        return self.fit == "network"


@dataclasses.dataclass(frozen=True)
class ControllerEntry:
    """A sampling MPC over the dynamics model ``model`` (a :data:`MODELS` name). ``build``:
    ``"module:function"`` of the function ``(settings, name, model_dir) -> MPC`` that builds it
    (:func:`pushjax.controllers.build_mpc` calls it); ``checkpoint``: it needs trained params
    (``run.model_dir`` or a checkpoint shipped with the package); ``shipped``: the directory under
    ``pushjax/assets`` of the checkpoint shipped with the package (None: none ships)."""

    name: str
    summary: str
    model: str
    build: str
    checkpoint: bool = False
    shipped: str | None = None


_MODELS = (
    ModelEntry(
        "lstm",
        "LSTM over the pose history (thesis ch. 4)",
        "pushjax.models.lstm:LSTMModel",
        "pushjax.models.lstm:LSTMConfig",
        learned=True,
        fit="network",
        small=(
            "model.lstm.hidden=32",
            "model.lstm.pose_features=[16,16,32]",
            "model.lstm.control_features=[16,16,32]",
            "model.lstm.head_features=[32]",
            "model.lstm.history=16",
        ),
        label="LSTM",
    ),
    ModelEntry(
        "gp",
        "Gaussian process, first-order Markov",
        "pushjax.models.gp:GPModel",
        "pushjax.models.gp:GPConfig",
        learned=True,
        fit="gp",
        small=("model.gp.points=300", "model.gp.fit_points=150", "model.gp.restarts=2", "model.gp.fit_steps=100"),
        label="GP",
    ),
    ModelEntry(
        "transformer",
        "causal Transformer over the pose history",
        "pushjax.models.transformer:TransformerModel",
        "pushjax.models.transformer:TransformerConfig",
        learned=True,
        fit="network",
        small=(
            "model.transformer.d_model=32",
            "model.transformer.heads=2",
            "model.transformer.layers=1",
            "model.transformer.mlp=64",
            "model.transformer.head_features=[32]",
            "model.transformer.history=16",
        ),
        label="Transformer",
    ),
    ModelEntry(
        "stable",
        "stable push: the block rides the bumper (optional fitted slip law)",
        "pushjax.models.stable:StableModel",
        "pushjax.models.stable:StableConfig",
        fit="slip",
        label="Stable pushing",
    ),
    ModelEntry(
        "constant_velocity",
        "the block keeps its last move relative to the car (a baseline)",
        "pushjax.models.baselines:ConstantVelocityModel",
    ),
    ModelEntry(
        "mjx",
        "the MJX simulator itself (an oracle)",
        "pushjax.models.mjx_model:MjxModel",
        needs_env=True,
        label="MJX oracle",
    ),
)

# In the order the thesis' experiments run them: the CPU default first.
_CONTROLLERS = (
    ControllerEntry(
        "stable",
        "MPC over the stable-push model, on the stable steering set (the CPU default)",
        "stable",
        "pushjax.controllers:stable_mpc",
    ),
    ControllerEntry(
        "lstm",
        "MPC over the LSTM (a small one ships with the package)",
        "lstm",
        "pushjax.controllers:learned_mpc",
        checkpoint=True,
        shipped="lstm_small",
    ),
    ControllerEntry("gp", "MPC over the GP", "gp", "pushjax.controllers:learned_mpc", checkpoint=True),
    ControllerEntry(
        "transformer", "MPC over the Transformer", "transformer", "pushjax.controllers:learned_mpc", checkpoint=True
    ),
    ControllerEntry("mjx", "MPC whose rollouts run the MJX simulator", "mjx", "pushjax.controllers:mjx_mpc"),
)

MODELS: tuple[str, ...] = tuple(e.name for e in _MODELS)
LEARNED: tuple[str, ...] = tuple(e.name for e in _MODELS if e.learned)
TRAINABLE: tuple[str, ...] = tuple(e.name for e in _MODELS if e.trainable)
NETWORKS: tuple[str, ...] = tuple(e.name for e in _MODELS if e.network)
# The models without fitted params evaluated beside the learned ones (the MJX oracle is the simulator itself).
BASELINES: tuple[str, ...] = tuple(e.name for e in _MODELS if not e.learned and not e.needs_env)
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


def label(name: str) -> str:
    """The name of model or controller ``name`` in tables: its model's ``label``, else ``name``."""
    names = {e.name: e.model for e in _CONTROLLERS} | {e.name: e.name for e in _MODELS}
    if name not in names:
        return name
    return model(names[name]).label or name


def resolve(spec: str) -> Any:
    """The object a ``"module:attribute"`` string names, imported now."""
    module, _, attribute = spec.partition(":")
    return getattr(importlib.import_module(module), attribute)
