"""Saving and loading models: an orbax checkpoint of ``params`` plus ``model.json``.

Layout of a model directory::

    model.json     checkpoint_version, name, config (architecture), dt, car_params, meta (free-form)
    params/        orbax StandardCheckpointer tree of the model's params (absent for param-free models)

Versions: 2 (written now) and 1 (read). Version 1 predates ``TransformerConfig.attention``: its
Transformers were the recomputed-window network, so a version-1 Transformer spec loads with
``attention="recompute"`` (and a default ``window``). A version-1 GP spec without
``velocity_input`` predates that option and was first-order: it loads with ``velocity_input=False``.
Other models are unchanged. Any other version is refused with :class:`CheckpointError`.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import Any

import jax
import numpy as np

from pushjax import car as car_lib
from pushjax import config as config_lib
from pushjax.data import atomic_write_bytes
from pushjax.models import registry
from pushjax.models.base import PushModel

CHECKPOINT_VERSION = 2
READABLE_VERSIONS = (1, 2)
SPEC = "model.json"


class CheckpointError(ValueError):
    """A model directory that is missing, damaged, or of another checkpoint version."""


def model_spec(model: PushModel) -> dict:
    """JSON-ready description from which :func:`model_from_spec` rebuilds ``model``."""
    cfg = getattr(model, "config", None)
    return {"checkpoint_version": CHECKPOINT_VERSION, "name": model.name,
            "config": config_lib.to_dict(cfg) if cfg is not None else None,
            "dt": model.dt, "car_params": config_lib.to_dict(model.car_params)}


def _upgrade(spec: dict) -> dict:
    """A spec of any readable version, as version :data:`CHECKPOINT_VERSION` would write it."""
    version = spec.get("checkpoint_version")
    if version not in READABLE_VERSIONS:
        readable = " or ".join(str(v) for v in READABLE_VERSIONS)
        raise CheckpointError(f"model checkpoint_version is {version!r}; this pushjax reads {readable}. "
                              "Retrain the model or use the pushjax version that wrote it.")
    spec = dict(spec)
    if version == 1 and spec.get("name") == "transformer" and spec.get("config") is not None:
        spec["config"] = {"attention": "recompute", **spec["config"]}
    if version == 1 and spec.get("name") == "gp" and spec.get("config") is not None:
        spec["config"] = {"velocity_input": False, **spec["config"]}
    spec["checkpoint_version"] = CHECKPOINT_VERSION
    return spec


def model_from_spec(spec: dict) -> PushModel:
    spec = _upgrade(spec)
    name = spec.get("name")
    if name not in registry.NAMES:
        raise CheckpointError(f"model name {name!r} in the checkpoint is unknown; expected one of {registry.NAMES}")
    cfg = spec.get("config")
    if cfg is not None:
        cfg = config_lib.from_dict(registry.CONFIGS[name], cfg)
    car = config_lib.from_dict(car_lib.CarParams, spec.get("car_params") or {})
    dt = spec.get("dt")
    if not (isinstance(dt, (int, float)) and not isinstance(dt, bool) and math.isfinite(dt) and dt > 0):
        raise CheckpointError(f"model dt={dt!r} must be a positive number of seconds")
    return registry.build(name, cfg, dt=float(dt), car_params=car)


def save(directory, model: PushModel, params: Any, meta: dict | None = None) -> Path:
    """Writes ``model`` and ``params`` to ``directory`` (replacing an earlier save there)."""
    import orbax.checkpoint as ocp

    directory = Path(directory).resolve()
    directory.mkdir(parents=True, exist_ok=True)
    target = directory / "params"
    if target.exists():
        shutil.rmtree(target)
    if params is not None:
        ckpt = ocp.StandardCheckpointer()
        ckpt.save(target, jax.tree.map(np.asarray, params))
        ckpt.wait_until_finished()
    spec = model_spec(model) | {"meta": meta or {}, "has_params": params is not None}
    atomic_write_bytes(directory / SPEC, json.dumps(spec, indent=2, default=_json_default).encode())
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
    import orbax.checkpoint as ocp

    directory = Path(directory).resolve()
    spec = read_spec(directory)
    model = model_from_spec(spec)
    params = None
    if not spec.get("has_params", True) and model.name in registry.LEARNED:
        raise CheckpointError(f"{directory}: a {model.name} model needs params, but its {SPEC} says it has none")
    if spec.get("has_params", True):
        if not (directory / "params").is_dir():
            raise CheckpointError(f"{directory} lacks its params/ checkpoint")
        try:
            params = ocp.StandardCheckpointer().restore(directory / "params")
        except Exception as e:  # noqa: BLE001  (tensorstore and orbax raise many kinds for one cause)
            reason = str(e).splitlines()[0][:300] if str(e) else type(e).__name__
            raise CheckpointError(f"{directory}/params cannot be restored (damaged or incomplete): {reason}") from None
        check_params(directory, model, params)
    return model, params, spec.get("meta", {})


def check_params(directory, model: PushModel, params: Any) -> None:
    """Raises CheckpointError unless ``params`` has the tree and shapes the model's config builds
    (networks only: a GP's shapes follow its data)."""
    init = getattr(model, "init_params", None)
    if init is None:
        return
    want = jax.eval_shape(lambda k: init(k), jax.random.PRNGKey(0))
    got_shapes = jax.tree.map(lambda a: tuple(np.shape(a)), params)
    want_shapes = jax.tree.map(lambda a: tuple(a.shape), want)
    if jax.tree.structure(got_shapes) != jax.tree.structure(want_shapes) or got_shapes != want_shapes:
        flat_got = dict(_flat_shapes(got_shapes))
        diffs = [f"{k}: {flat_got.get(k)} (config says {v})" for k, v in _flat_shapes(want_shapes)
                 if flat_got.get(k) != v]
        raise CheckpointError(f"{directory}: params do not match the model's config in {SPEC}: "
                              + ("; ".join(diffs[:3]) or "different parameter trees"))


def _flat_shapes(tree) -> list[tuple[str, tuple]]:
    leaves = jax.tree_util.tree_flatten_with_path(tree, is_leaf=lambda x: isinstance(x, tuple))[0]
    return [(jax.tree_util.keystr(path), shape) for path, shape in leaves]
