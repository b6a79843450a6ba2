"""Saving and loading models: an orbax checkpoint of ``params`` plus ``model.json``.

Layout of a model directory::

    model.json     checkpoint_version, name, config (architecture), dt, car_params, meta (free-form),
                   params_dir (the directory below holding the params)
    params-<id>/   orbax StandardCheckpointer tree of the model's params (absent for param-free models)

A save writes the params into a new directory first and then replaces ``model.json`` (atomically),
and only then removes the params of the earlier save, so a save killed at any point leaves the
earlier model or the new one, never a ``model.json`` beside params it does not describe.

Versions: 3 (written now; adds ``params_dir``), 2 and 1 (read; their params are in ``params/``).
Version 1 predates ``TransformerConfig.attention``: its Transformers were the recomputed-window
network, so a version-1 Transformer spec loads with ``attention="recompute"`` (and a default
``window``). A version-1 GP spec without ``velocity_input`` predates that option and was
first-order: it loads with ``velocity_input=False``.
Other models are unchanged. Any other version is refused with :class:`CheckpointError`.
"""

from __future__ import annotations

import json
import math
import shutil
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from pushjax import car as car_lib
from pushjax import config as config_lib
from pushjax import registry
from pushjax.data import atomic_write_bytes
from pushjax.models import factory
from pushjax.models.base import PushModel

CHECKPOINT_VERSION = 3
READABLE_VERSIONS = (1, 2, 3)
LEGACY_PARAMS_DIR = "params"  # versions 1 and 2
SPEC = "model.json"


class CheckpointError(ValueError):
    """A model directory that is missing, damaged, or of another checkpoint version."""


def model_spec(model: PushModel) -> dict:
    """JSON-ready description from which :func:`model_from_spec` rebuilds ``model``."""
    cfg = getattr(model, "config", None)
    return {
        "checkpoint_version": CHECKPOINT_VERSION,
        "name": model.name,
        "config": config_lib.to_dict(cfg) if cfg is not None else None,
        "dt": model.dt,
        "car_params": config_lib.to_dict(model.car_params),
    }


def _upgrade(spec: dict) -> dict:
    """A spec of any readable version, as version :data:`CHECKPOINT_VERSION` would write it."""
    version = spec.get("checkpoint_version")
    if version not in READABLE_VERSIONS:
        readable = " or ".join(str(v) for v in READABLE_VERSIONS)
        raise CheckpointError(
            f"model checkpoint_version is {version!r}; this pushjax reads {readable}. "
            "Retrain the model or use the pushjax version that wrote it."
        )
    spec = dict(spec)
    if version in (1, 2):
        spec.setdefault("params_dir", LEGACY_PARAMS_DIR)
    if version == 1 and spec.get("name") == "transformer" and spec.get("config") is not None:
        spec["config"] = {"attention": "recompute", **spec["config"]}
    if version == 1 and spec.get("name") == "gp" and spec.get("config") is not None:
        spec["config"] = {"velocity_input": False, **spec["config"]}
    spec["checkpoint_version"] = CHECKPOINT_VERSION
    return spec


def model_from_spec(spec: dict) -> PushModel:
    spec = _upgrade(spec)
    name = spec.get("name")
    if name not in registry.MODELS:
        raise CheckpointError(f"model name {name!r} in the checkpoint is unknown; expected one of {registry.MODELS}")
    cfg = spec.get("config")
    if cfg is not None:
        cfg = config_lib.from_dict(factory.CONFIGS[name], cfg)
    car = config_lib.from_dict(car_lib.CarParams, spec.get("car_params") or {})
    dt = spec.get("dt")
    if not (isinstance(dt, (int, float)) and not isinstance(dt, bool) and math.isfinite(dt) and dt > 0):
        raise CheckpointError(f"model dt={dt!r} must be a positive number of seconds")
    return factory.build(name, cfg, dt=float(dt), car_params=car)


def save(directory, model: PushModel, params: Any, meta: dict | None = None) -> Path:
    """Writes ``model`` and ``params`` to ``directory``, replacing an earlier save there atomically:
    a reader (or a save killed midway) sees the old model or the new one, never a mix."""
    import orbax.checkpoint as ocp  # here: orbax loads for a save or load only (pushjax.models imports this module)

    directory = Path(directory).resolve()
    directory.mkdir(parents=True, exist_ok=True)
    params_dir = None
    if params is not None:
        params_dir = f"params-{time.time_ns():x}"
        ckpt = ocp.StandardCheckpointer()
        ckpt.save(directory / params_dir, jax.tree.map(np.asarray, params))
        ckpt.wait_until_finished()
    spec = model_spec(model) | {"meta": meta or {}, "has_params": params is not None, "params_dir": params_dir}
    atomic_write_bytes(directory / SPEC, json.dumps(spec, indent=2, default=_json_default).encode())
    # model.json now names the new params: drop the earlier saves' (and any a killed save left).
    for old in [LEGACY_PARAMS_DIR, *(p.name for p in directory.glob("params-*"))]:
        if old != params_dir and (directory / old).is_dir():
            shutil.rmtree(directory / old, ignore_errors=True)
    return directory


def _json_default(v):
    if isinstance(v, (np.generic, np.ndarray)):
        return v.tolist()
    raise TypeError(f"cannot write {type(v).__name__} to JSON")


def read_spec(directory) -> dict:
    path = Path(directory) / SPEC
    if not path.exists():
        raise CheckpointError(f"{directory} has no {SPEC}: not a pushjax model directory")
    try:
        spec = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path} is not valid JSON: {e}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{path} cannot be read: {e}") from None
    if not isinstance(spec, dict):
        raise CheckpointError(f"{path} must hold a JSON object, got {type(spec).__name__}")
    return spec


def load(directory) -> tuple[PushModel, Any, dict]:
    """``(model, params, meta)`` from a directory written by :func:`save`."""
    import orbax.checkpoint as ocp  # here: orbax loads for a save or load only (pushjax.models imports this module)

    directory = Path(directory).resolve()
    spec = read_spec(directory)
    model = model_from_spec(spec)
    params = None
    if not spec.get("has_params", True) and model.name in registry.LEARNED:
        raise CheckpointError(f"{directory}: a {model.name} model needs params, but its {SPEC} says it has none")
    if spec.get("has_params", True):
        target = _params_path(directory, spec)
        try:
            params = ocp.StandardCheckpointer().restore(target)
        except Exception as e:  # noqa: BLE001  (tensorstore and orbax raise many kinds for one cause)
            reason = str(e).splitlines()[0][:300] if str(e) else type(e).__name__
            raise CheckpointError(f"{target} cannot be restored (damaged or incomplete): {reason}") from None
        check_params(directory, model, params)
    return model, params, spec.get("meta", {})


def _params_path(directory: Path, spec: dict) -> Path:
    """The params directory ``model.json`` names (``params/`` before version 3), checked to exist."""
    name = _upgrade(spec).get("params_dir")
    if not (isinstance(name, str) and name and Path(name).name == name and name not in (".", "..")):
        raise CheckpointError(f"{directory}/{SPEC}: params_dir={name!r} must name a directory beside it")
    target = directory / name
    if not target.is_dir():
        raise CheckpointError(f"{directory} lacks its {name}/ checkpoint")
    return target


def check_params(directory, model: PushModel, params: Any, against: str = f"the model's config in {SPEC}") -> None:
    """Raises CheckpointError unless ``params`` has the tree and shapes the model's config builds
    (a network's from its initialiser; a GP's from its config and its number of kept points), and
    unless a model without params has none."""
    init, gp_shapes = getattr(model, "init_params", None), getattr(model, "param_shapes", None)
    if init is None and gp_shapes is None:
        if params is not None and model.name not in registry.LEARNED:
            raise CheckpointError(f"{directory}: a {model.name} model has no params, but params were saved with it")
        return
    got_shapes = jax.tree.map(lambda a: tuple(np.shape(a)), params)
    if init is not None:
        want = jax.eval_shape(lambda k: init(k), jax.random.PRNGKey(0))
        want_shapes = jax.tree.map(lambda a: tuple(a.shape), want)
    else:
        x = params.get("x") if isinstance(params, dict) else None
        want_shapes = jax.tree.map(
            tuple, gp_shapes(int(np.shape(x)[0]) if np.ndim(x) == 2 else 0), is_leaf=lambda v: isinstance(v, tuple)
        )
    if jax.tree.structure(got_shapes) != jax.tree.structure(want_shapes) or got_shapes != want_shapes:
        flat_got = dict(_flat_shapes(got_shapes))
        diffs = [
            f"{k}: {flat_got.get(k)} (config says {v})" for k, v in _flat_shapes(want_shapes) if flat_got.get(k) != v
        ]
        raise CheckpointError(
            f"{directory}: params do not match {against}: " + ("; ".join(diffs[:3]) or "different parameter trees")
        )


def _flat_shapes(tree) -> list[tuple[str, tuple]]:
    leaves = jax.tree_util.tree_flatten_with_path(tree, is_leaf=lambda x: isinstance(x, tuple))[0]
    return [(jax.tree_util.keystr(path), shape) for path, shape in leaves]
