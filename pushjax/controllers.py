"""Builds a ready MPC for each controller of :data:`pushjax.registry.CONTROLLERS` (the thesis':
stable, lstm, gp, transformer, mjx).

``build_mpc(settings, name)`` calls the builder the controller's registry entry names
(:func:`stable_mpc`, :func:`mjx_mpc`, :func:`learned_mpc`), which returns an :class:`~pushjax.mpc.MPC`
whose model and parameters match the scene: the stable-push MPC uses the stable steering set of
the mechanics (as in the thesis) and the glued block, or the slip law of ``model.stable`` or of a
``run.model_dir`` from ``pushjax train stable``, the MJX oracle rolls out the simulator itself, and
the learned models load a checkpoint (``run.model_dir``, or the small LSTM shipped with the
package). The onboard loop's binding of these MPCs is :mod:`hardware.mpc_controller` (pushjax never
imports hardware).
"""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path

from pushjax import config as config_lib
from pushjax import registry
from pushjax.config import ConfigError, whole_ratio
from pushjax.models import checkpoint
from pushjax.models.mjx_model import MjxModel
from pushjax.models.stable import StableModel
from pushjax.mpc import MPC
from pushjax.sim.env import PushEnv

ASSETS = Path(__file__).resolve().parent / "assets"
# controller name: the checkpoint shipped with the package (the registry's ``shipped``)
SHIPPED = {c: ASSETS / registry.controller(c).shipped for c in registry.CONTROLLERS if registry.controller(c).shipped}


def load_learned(name: str, model_dir: str | None = None, scene=None):
    """(model, params) of a learned model from ``model_dir`` or the shipped checkpoint.

    With ``scene`` given, a model trained on data of another scene (its ``meta.scene``) is used
    with a warning that names the differences: a robustness study may want that, a typo may not."""
    directory = Path(model_dir) if model_dir else SHIPPED.get(name)
    if model_dir and not directory.exists():
        raise ConfigError(
            f"run.model_dir={model_dir}: no such directory (a model written by `pushjax train {name} --out MODEL_DIR`)"
        )
    if directory is None or not directory.exists():
        raise ConfigError(
            f"controller '{name}' needs a trained model: run `pushjax train {name} --data DIR "
            f"--out MODEL_DIR` and pass --set run.model_dir=MODEL_DIR"
        )
    model, params, meta = checkpoint.load(directory)
    if model.name != name:
        raise ConfigError(f"run.model_dir={directory} holds a '{model.name}' model, not '{name}'")
    trained_on = meta.get("scene") if isinstance(meta, dict) else None
    if scene is not None and isinstance(trained_on, dict):
        diffs = list(config_lib.differences(trained_on, config_lib.to_dict(scene)))
        if diffs:
            warnings.warn(
                f"the {name} model in {directory} was trained on another scene than this run's: "
                + "; ".join(diffs[:4])
                + ("; ..." if len(diffs) > 4 else "")
                + ". Its predictions may not hold here.",
                stacklevel=2,
            )
    return model, params


def build_mpc(settings, name: str | None = None, model_dir: str | None = None) -> MPC:
    """The MPC for controller ``name`` (default ``settings.run.controller``) on ``settings.scene``,
    built by the function its registry entry names (``build``)."""
    name = name or settings.run.controller
    if name not in registry.CONTROLLERS:
        raise ConfigError(f"unknown controller '{name}'; expected {_names(registry.CONTROLLERS)}")
    return registry.resolve(registry.controller(name).build)(settings, name, model_dir)


def learned_mpc(settings, name: str, model_dir: str | None = None) -> MPC:
    """A learned model's MPC: its params from ``model_dir``, ``run.model_dir`` or the checkpoint
    shipped with the package."""
    model, params = load_learned(name, model_dir or settings.run.model_dir, settings.scene)
    return MPC(settings.mpc, model, params, settings.scene)


def stable_mpc(settings, name: str, model_dir: str | None = None) -> MPC:
    """The stable-push MPC, on the stable steering set, with the glued block, the slip law of
    ``model.stable`` or one fitted by ``pushjax train stable`` (``model_dir`` or ``run.model_dir``)."""
    cfg, scene = settings.mpc, settings.scene
    if cfg.steer_set == "car":  # the thesis' stable-push MPC keeps to the stable steering set
        cfg = dataclasses.replace(cfg, steer_set="ellipsoid")
    stable_cfg = settings.model.stable
    directory = model_dir or settings.run.model_dir
    if directory:  # a slip law fitted by `pushjax train stable`
        stable_cfg = load_learned(name, directory, scene)[0].config
    model = StableModel(dt=cfg.step_dt, car_params=scene.car, config=stable_cfg)
    return MPC(cfg, model, None, scene)


def mjx_mpc(settings, name: str, model_dir: str | None = None) -> MPC:
    """The MJX oracle's MPC: its rollouts run the simulator of the scene (with ``mpc.oracle_timestep``
    its own physics step); ``model_dir`` is not read."""
    cfg, scene = settings.mpc, settings.scene
    if cfg.oracle_timestep is not None:  # the oracle's own physics may step coarser than the plant's
        if whole_ratio(settings.sim.control_dt, cfg.oracle_timestep) is None:
            raise ConfigError(
                f"mpc.oracle_timestep={cfg.oracle_timestep} s must divide "
                f"sim.control_dt={settings.sim.control_dt} s a whole number of times"
            )
        scene = dataclasses.replace(scene, physics=dataclasses.replace(scene.physics, timestep=cfg.oracle_timestep))
    env = PushEnv(scene, settings.sim)
    model = MjxModel(env=env, dt=settings.sim.control_dt, car_params=scene.car)
    return MPC(cfg, model, env.mjx_model, scene)


def _names(names) -> str:
    """``a, b, c or d``."""
    return ", ".join(names[:-1]) + " or " + names[-1] if len(names) > 1 else "".join(names)
