"""Training of the learned pushing models: dataset windows, losses, optax loops, checkpoints.

Networks (LSTM, Transformer) learn from windows of ``W = model.history_size`` rows:

* **teacher forcing** (thesis): the true relative poses ``p_s .. p_{s+W-1}`` and controls go in, and
  the normalised change ``p_{t+1} - p_t`` of every row is scored with the smooth L1 loss;
* **rollout loss** (``train.rollout_weight > 0``): the model's own ``init`` on the recorded history
  up to a random row ``t0``, then ``rollout`` over ``rollout_steps`` recorded controls; the smooth L1
  of ``(p_pred - p_true) / delta_std`` over the rollout. It trains what the MPC uses.

The loss is ``tf + rollout_weight * rollout``, optimised by AdamW with warm-up and cosine decay and
gradient clipping. Batches come from ``numpy.random.default_rng((seed, step))``, so an interrupted run
resumed from its last checkpoint (``out/train_state``, orbax) continues exactly. The GP instead fits
its hyperparameters (:meth:`pushjax.models.gp.GPModel.fit`).

An output directory holds the model (``model.json`` + ``params-<id>/``, see
:mod:`pushjax.models.checkpoint`), ``train_log.json``, ``loss_curve.png``, ``train_state/`` and
``train_run.json`` (the dataset and optimiser settings it trains with: a resume on another dataset
or with other ``train.*`` values is refused).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import shutil
import time
import warnings
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from pushjax import car as car_lib
from pushjax import config as config_lib
from pushjax import data as data_lib
from pushjax import registry
from pushjax.config import Validated, param
from pushjax.data import Trajectory
from pushjax.models import checkpoint, common, factory
from pushjax.models.base import History, PushModel
from pushjax.models.stable import StableConfig, slip_regression, solve_slip
from pushjax.plots import _pyplot, save_figure
from pushjax.sim.scene import SceneConfig


@dataclasses.dataclass(frozen=True)
class TrainConfig(Validated):
    """Optimisation of the networks (defaults: minutes on one GPU with the full dataset)."""

    steps: int = param(4000, lo=1, doc="optimiser steps")
    batch: int = param(128, lo=1, doc="windows per step")
    lr: float = param(1e-3, lo=0.0, lo_open=True, doc="peak learning rate (the original: Adam 1e-4)")
    warmup: int = param(100, lo=0, doc="linear warm-up steps")
    weight_decay: float = param(0.0, lo=0.0)
    clip_norm: float = param(1.0, lo=0.0, lo_open=True, doc="global gradient norm clip")
    rollout_weight: float = param(0.5, lo=0.0, doc="weight of the multi-step rollout loss (0: teacher forcing only)")
    rollout_steps: int = param(
        50,
        lo=1,
        doc="control steps of each training rollout (1 s at 50 Hz; longer rollouts train long-horizon stability)",
    )
    rollout_batch: int = param(64, lo=1, doc="rollouts per step")
    log_every: int = param(50, lo=1, doc="steps between loss records")
    checkpoint_every: int = param(500, lo=1, doc="steps between resumable checkpoints")
    seed: int = param(0, lo=0, hi=2**32 - 1, doc="random seed (32 bits, as jax.random.key keeps)")


# ``--small``: settings that train in seconds on a CPU (applied before the user's --set): these, then
# the model's own (the ``small`` of its registry entry).
SMALL_OVERRIDES = [
    "train.steps=150",
    "train.batch=16",
    "train.rollout_batch=8",
    "train.rollout_steps=8",
    "train.log_every=25",
    "train.checkpoint_every=100",
    "train.warmup=10",
    "train.lr=3e-3",
]


def small_overrides(name: str) -> list[str]:
    return SMALL_OVERRIDES + list(registry.model(name).small if name in registry.MODELS else ())


# ----------------------------------------------------------------------------------------------------
# Windows


class FlatData:
    """Trajectories concatenated along time, for fast window sampling.

    ``rel (R, 3)``, ``ctl (R, 2)`` (zero control on each trajectory's last row), ``offset (n,)`` first row
    of each trajectory, ``steps (n,)`` controls per trajectory (``T_i``; rows ``T_i + 1``).
    """

    def __init__(self, trajs: Sequence[Trajectory]):
        trajs = [t for t in trajs if len(t.control) > 0]
        if not trajs:
            raise ValueError("training needs at least one trajectory with a control step")
        self.rel = np.concatenate([t.block_rel for t in trajs]).astype(np.float32)
        self.ctl = np.concatenate([np.concatenate([t.control, np.zeros((1, 2))]) for t in trajs]).astype(np.float32)
        self.steps = np.asarray([len(t.control) for t in trajs], np.int64)
        self.offset = np.concatenate([[0], np.cumsum(self.steps + 1)[:-1]])
        self.weights = self.steps / self.steps.sum()

    @property
    def rows(self) -> int:
        return int(self.steps.sum())

    def teacher_batch(self, rng, batch: int, window: int):
        """``(poses (B, W+1, 3), controls (B, W, 2), mask (B, W))``: windows from random rows; ``mask``
        marks rows whose control (and next pose) lie inside the trajectory."""
        traj = rng.choice(len(self.steps), size=batch, p=self.weights)
        start = (rng.random(batch) * (np.maximum(self.steps[traj] - window, 0) + 1)).astype(np.int64)
        j = np.arange(window + 1)
        local = start[:, None] + j[None, :]
        mask = local[:, :-1] < self.steps[traj][:, None]
        idx = self.offset[traj][:, None] + np.minimum(local, self.steps[traj][:, None])
        return self.rel[idx], self.ctl[idx[:, :-1]], mask

    def rollout_batch(self, rng, batch: int, history: int, horizon: int):
        """History up to a random row ``t0`` plus the next ``horizon`` controls and poses:
        ``(hist_rel (B, N, 3), hist_ctl (B, N, 2), length (B,), controls (B, H, 2), target (B, H, 3),
        mask (B, H))``."""
        traj = rng.choice(len(self.steps), size=batch, p=self.weights)
        t0 = (rng.random(batch) * self.steps[traj]).astype(np.int64)
        back = np.arange(-history + 1, 1)
        hrow = t0[:, None] + back[None, :]
        hvalid = hrow >= 0
        off, steps = self.offset[traj][:, None], self.steps[traj][:, None]
        hidx = off + np.maximum(hrow, 0)
        hist_rel = np.where(hvalid[..., None], self.rel[hidx], 0.0)
        hist_ctl = np.where((hvalid & (hrow < t0[:, None]))[..., None], self.ctl[hidx], 0.0)
        frow = t0[:, None] + np.arange(horizon)[None, :]
        mask = frow < steps
        fidx = off + np.minimum(frow, steps - 1)
        controls = np.where(mask[..., None], self.ctl[fidx], 0.0)
        target = self.rel[off + np.minimum(frow + 1, steps)]
        length = np.minimum(t0 + 1, history)
        return (
            hist_rel.astype(np.float32),
            hist_ctl.astype(np.float32),
            length.astype(np.int32),
            controls.astype(np.float32),
            target.astype(np.float32),
            mask,
        )


def transitions(trajs: Sequence[Trajectory]):
    """All one-step samples: ``(block_rel (N, 3), control (N, 2), next_rel (N, 3), last_delta (N, 3))``,
    ``last_delta = p_t - p_{t-1}`` (zero on each trajectory's first row)."""
    trajs = [t for t in trajs if len(t.control)]
    rel = [t.block_rel for t in trajs]
    last = [np.concatenate([np.zeros((1, 3)), common._np_delta(r[:-2], r[1:-1])]) for r in rel]
    return (
        np.concatenate([r[:-1] for r in rel]),
        np.concatenate([t.control for t in trajs]),
        np.concatenate([r[1:] for r in rel]),
        np.concatenate(last).astype(np.float32),
    )


# ----------------------------------------------------------------------------------------------------
# Losses


def teacher_forcing_loss(model: PushModel, params, poses, controls, mask):
    """Mean smooth L1 of normalised one-step deltas over valid rows. poses (B, W+1, 3), controls (B, W, 2)."""
    stats = params["norm"]
    pred = jax.vmap(lambda p, u: model.sequence_deltas(params, p, u))(poses[:, :-1], controls)
    target = common.norm_delta(stats, common.pose_delta(poses[:, :-1], poses[:, 1:]))
    per_row = common.smooth_l1(pred - target).sum(-1)
    return jnp.sum(per_row * mask) / jnp.maximum(mask.sum(), 1)


def rollout_loss(model: PushModel, params, hist_rel, hist_ctl, length, controls, target, mask):
    """Mean smooth L1 of ``(p_pred - p_true) / delta_std`` over open-loop rollouts (shapes: rollout_batch)."""
    stats = params["norm"]

    def one(hr, hc, n, u):
        hist = History(block_rel=hr, control=hc, length=n, car=jnp.zeros(3, jnp.float32))
        return model.rollout(params, model.init(params, hist), hist.car, u)

    pred = jax.vmap(one)(hist_rel, hist_ctl, length, controls)
    err = common.pose_delta(target, pred) / stats["delta_std"]
    per_row = common.smooth_l1(err).sum(-1)
    return jnp.sum(per_row * mask) / jnp.maximum(mask.sum(), 1)


# ----------------------------------------------------------------------------------------------------
# Loops


def _optimizer(cfg: TrainConfig):
    import optax  # here: ~2 s to import, and pushjax.settings imports this module for TrainConfig

    sched = optax.warmup_cosine_decay_schedule(
        0.0, cfg.lr, max(cfg.warmup, 1), max(cfg.steps, cfg.warmup + 1), end_value=cfg.lr * 0.05
    )
    return optax.chain(optax.clip_by_global_norm(cfg.clip_norm), optax.adamw(sched, weight_decay=cfg.weight_decay))


def _state_manager(out: Path):
    import orbax.checkpoint as ocp  # here: orbax loads for a checkpoint only (pushjax.settings imports this module)

    return ocp.CheckpointManager(
        out.resolve() / "train_state", options=ocp.CheckpointManagerOptions(max_to_keep=2, create=True)
    )


def model_for(name: str, settings, dataset: data_lib.Dataset) -> PushModel:
    """Model ``name`` with the architecture of ``settings.model`` and the dataset's dt and car."""
    car = config_lib.from_dict(car_lib.CarParams, dataset.manifest.get("config", {}).get("scene", {}).get("car", {}))
    return factory.build(name, settings.model, dt=dataset.dt, car_params=car)


def all_finite(tree) -> bool:
    """True when every array leaf of ``tree`` is finite (None leaves allowed)."""
    return all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(tree))


def raise_diverged(step: int, loss: float):
    raise ValueError(
        f"training diverged at step {step} (loss {loss}); nothing of it was saved, and an "
        f"earlier checkpoint in train_state/ is kept. Lower train.lr or train.clip_norm"
    )


def train_network(
    model: PushModel,
    train: Sequence[Trajectory],
    val: Sequence[Trajectory],
    cfg: TrainConfig,
    out: Path,
    resume: bool = True,
    progress: bool = True,
    time_limit_s: float | None = None,
):
    """Trains an LSTM or Transformer; returns ``(params, log)`` and writes ``out/train_state``.

    ``time_limit_s``: stop (and checkpoint) after the first step that ends past this many seconds of
    this call; ``log["stopped_at"]`` then records the step (a later call resumes from there).
    """
    import optax  # here: ~2 s to import, and pushjax.settings imports this module for TrainConfig
    import orbax.checkpoint as ocp  # here: orbax loads for a checkpoint only (pushjax.settings imports this module)

    flat = FlatData(train)
    flat_val = FlatData(val) if val else None
    window = model.history_size
    stats = common.dataset_stats(data_lib.iter_windows(train))
    params = model.init_params(jax.random.key(cfg.seed), stats)
    opt = _optimizer(cfg)
    opt_state = opt.init(params["net"])
    log = {"steps": [], "train_loss": [], "val_loss": [], "wall_s": 0.0}
    start = 0
    manager = _state_manager(out)
    if resume and manager.latest_step() is not None:
        step = manager.latest_step()
        target = {"net": params["net"], "opt_state": opt_state}
        mismatch = (
            f"--out {out} holds an interrupted run (train_state/) of another model or config, which "
            f"cannot resume as this {model.name}; use another directory or --fresh"
        )
        try:
            restored = manager.restore(step, args=ocp.args.StandardRestore(jax.tree.map(np.asarray, target)))
        except Exception as e:  # noqa: BLE001  (orbax and flax raise many kinds for a mismatched tree)
            reason = (str(e).splitlines() or [""])[0][:200] or type(e).__name__
            raise ValueError(
                f"--out {out}: the interrupted run's train_state/ step {step} cannot be restored: "
                f"it is damaged, or of another model or config than this {model.name} ({reason}); "
                f"use another directory or --fresh"
            ) from None
        shapes = lambda t: jax.tree.map(np.shape, t)
        if shapes(restored) != shapes(target):
            raise ValueError(mismatch)
        params, opt_state = {"norm": stats, "net": restored["net"]}, restored["opt_state"]
        prev = out / "train_log.json"
        if prev.exists():
            try:
                old = json.loads(prev.read_text())
                keep = [i for i, s in enumerate(old["steps"]) if s <= step]
                log = {
                    "steps": [old["steps"][i] for i in keep],
                    "train_loss": [old["train_loss"][i] for i in keep],
                    "val_loss": [old["val_loss"][i] for i in keep],
                    "wall_s": old.get("wall_s", 0.0),
                }
            except (ValueError, KeyError, TypeError, IndexError, UnicodeDecodeError) as e:
                raise ValueError(
                    f"{prev} (the interrupted run's loss history) cannot be read ({e}); delete it "
                    f"to resume without the earlier curve, or use --fresh"
                ) from None
        start = step

    use_rollout = cfg.rollout_weight > 0

    def loss_fn(net, tf_batch, ro_batch):
        p = {"norm": stats, "net": net}  # statistics are data, not weights: only "net" is optimised
        loss = teacher_forcing_loss(model, p, *tf_batch)
        if use_rollout:
            loss = loss + cfg.rollout_weight * rollout_loss(model, p, *ro_batch)
        return loss

    # One jitted step; the weights and optimiser state are donated (updated in place on a GPU), and the
    # running loss stays on the device, so the loop never waits for the device between log points:
    # the next batch is built on the host while the device works on this one.
    @functools.partial(jax.jit, donate_argnums=(0, 1))
    def update(net, s, total, tf_batch, ro_batch):
        loss, grad = jax.value_and_grad(loss_fn)(net, tf_batch, ro_batch)
        upd, s = opt.update(grad, s, net)
        return optax.apply_updates(net, upd), s, total + loss

    val_loss_fn = jax.jit(lambda p, b: teacher_forcing_loss(model, p, *b))
    val_batch = (
        flat_val.teacher_batch(np.random.default_rng((cfg.seed, 1 << 30)), 4 * cfg.batch, window) if flat_val else None
    )

    def batches(step):
        rng = np.random.default_rng((cfg.seed, step))
        tf = flat.teacher_batch(rng, cfg.batch, window)
        ro = flat.rollout_batch(rng, cfg.rollout_batch, window, cfg.rollout_steps) if use_rollout else ()
        return tf, ro

    net, opt_state = jax.device_put((params["net"], opt_state))
    params = {"norm": stats, "net": net}
    running, count = jnp.zeros((), jnp.float32), 0
    t_begin = t_run = time.perf_counter()
    compile_s, done = 0.0, start
    bar = tqdm(
        range(start, cfg.steps),
        initial=start,
        total=cfg.steps,
        desc=f"train {model.name}",
        disable=not progress,
        dynamic_ncols=True,
    )
    for step in bar:
        tf, ro = batches(step)
        net, opt_state, running = update(params["net"], opt_state, running, tf, ro)
        params = {"norm": stats, "net": net}
        count += 1
        done = step + 1
        if step == start:  # the first call compiles: timed on its own
            jax.block_until_ready(running)
            compile_s = time.perf_counter() - t_run
        stop = time_limit_s is not None and time.perf_counter() - t_run > time_limit_s
        if stop:
            log["stopped_at"] = done
        if done % cfg.log_every == 0 or done == cfg.steps or (stop and count):
            log["steps"].append(done)
            log["train_loss"].append(float(running) / count)
            log["val_loss"].append(float(val_loss_fn(params, val_batch)) if val_batch is not None else None)
            running, count = jnp.zeros((), jnp.float32), 0
            bar.set_postfix(
                loss=f"{log['train_loss'][-1]:.4f}",
                val=f"{log['val_loss'][-1]:.4f}" if log["val_loss"][-1] is not None else "-",
            )
            if not np.isfinite(log["train_loss"][-1]):  # once per logged loss, not every step
                raise_diverged(done, log["train_loss"][-1])
        if done % cfg.checkpoint_every == 0 or done == cfg.steps or stop:
            log["wall_s"] += time.perf_counter() - t_begin
            t_begin = time.perf_counter()
            state = jax.tree.map(np.asarray, {"net": params["net"], "opt_state": opt_state})
            if not all_finite(state["net"]):  # never checkpoint diverged weights over good ones
                raise_diverged(done, float("nan"))
            manager.save(done, args=ocp.args.StandardSave(state))
            manager.wait_until_finished()
            data_lib.atomic_write_bytes(out / "train_log.json", json.dumps(log).encode())
        if stop:
            break
    bar.close()
    log["wall_s"] += time.perf_counter() - t_begin
    run_s = time.perf_counter() - t_run
    log["steps_done"] = done
    log["compile_s"] = compile_s
    log["samples_per_s"] = (done - start) * cfg.batch * window / max(run_s, 1e-9) if done > start else None
    if done - start > 1:  # steady state: the steps after the compiling first one
        log["step_ms"] = 1e3 * (run_s - compile_s) / (done - start - 1)
    manager.close()
    return params, log


def train_gp(model, train: Sequence[Trajectory], seed: int = 0, progress: bool = True):
    """Fits the GP; returns ``(params, log)``."""
    rel, ctl, nxt, last = transitions(train)
    stats = common.dataset_stats(data_lib.iter_windows(train))
    t = time.perf_counter()
    with tqdm(total=model.config.fit_steps, desc="fit gp", disable=not progress, dynamic_ncols=True) as bar:
        params, info = model.fit(rel, ctl, nxt, stats, jax.random.key(seed), progress=bar.update, last_delta=last)
    wall = time.perf_counter() - t
    curve = info["curve"]
    steps = list(range(1, len(curve) + 1))
    points = int(params["x"].shape[0])
    fitted = min(model.config.fit_points, points)  # the hyperparameters see this many of them
    return params, {
        "steps": steps,
        "train_loss": [float(c) for c in curve],
        "val_loss": [None] * len(curve),
        "wall_s": wall,
        "lml": info["lml"],
        "points": points,
        "fit_points": fitted,
        "samples_per_s": model.config.fit_steps * fitted * model.config.restarts / wall,
    }


def train_stable(model, train: Sequence[Trajectory], reference: tuple[float, float] | None = None):
    """Fits the stable model's slip law (:func:`pushjax.models.stable.fit_slip`); returns ``(model, log)``
    with ``log["slip"]`` the coefficients and ``log["rms_m"]`` the residual per control period in contact.

    Where the trajectories drew their frictions (``data.randomize``), the law's dependence on them is
    fitted too (``slip_bumper``, ``slip_ground``), around ``reference`` = (block-bumper, block-ground)
    friction of the data's scene (default: the model's ``slip_reference``)."""
    t = time.perf_counter()
    randomized = any(
        t.physics and ("friction_block_bumper" in t.physics or "friction_block_ground" in t.physics) for t in train
    )
    reference = tuple(reference or model.config.slip_reference) if randomized else None
    x, y = slip_regression(train, reference)  # once: the fit and its residual share the rows
    coef = solve_slip(x, y)
    rms = float(np.sqrt(np.mean((x @ np.asarray(coef) - y) ** 2)))
    slip = tuple(coef[:3])
    config = StableConfig(slip=slip)
    if reference is not None:
        config = StableConfig(
            slip=slip, slip_bumper=tuple(coef[3:6]), slip_ground=tuple(coef[6:9]), slip_reference=reference
        )
    return dataclasses.replace(model, config=config), {
        "steps": [1],
        "train_loss": [rms],
        "val_loss": [None],
        "wall_s": time.perf_counter() - t,
        "slip": list(slip),
        **({} if reference is None else {"slip_bumper": list(coef[3:6]), "slip_ground": list(coef[6:9])}),
        "rms_m": rms,
        "transitions": int(len(y)),
    }


def plot_loss(log: dict, path: Path, title: str) -> Path:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(log["steps"], log["train_loss"], label="train")
    if any(v is not None for v in log["val_loss"]):
        ax.plot(log["steps"], [np.nan if v is None else v for v in log["val_loss"]], label="held-out (teacher forcing)")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    if min(log["train_loss"], default=1.0) > 0:
        ax.set_yscale("log")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    return save_figure(fig, path)


RUN_RECORD = "train_run.json"  # which dataset a run in ``out`` trains on, so a resume keeps to it


# train.* fields that pace or bound a run without changing its updates: a resume may change them.
_RESUMABLE = ("steps", "log_every", "checkpoint_every")


def _check_same_run(out: Path, data_dir, train_cfg, resuming: bool) -> None:
    """Records the dataset (path and manifest hash) and the optimiser settings a run trains with; a
    resume on another dataset or with other ``train.*`` values (learning rate, batch, seed, ...) is
    refused, since it would continue the old weights differently without saying so. ``train.steps``
    may change (the cosine schedule then spans the new count, with a warning)."""
    settings = config_lib.to_dict(train_cfg)
    record = {
        "dataset": str(Path(data_dir).resolve()),
        "manifest_sha256": data_lib.sha256(Path(data_dir) / data_lib.MANIFEST),
        "train": {k: v for k, v in settings.items() if k not in _RESUMABLE},
        "steps": settings["steps"],
    }
    path = out / RUN_RECORD
    if resuming and (out / "train_state").exists() and path.exists():
        try:
            old = json.loads(path.read_text())
        except (ValueError, OSError, UnicodeDecodeError):
            old = None
        if isinstance(old, dict):
            if (old.get("dataset"), old.get("manifest_sha256")) != (record["dataset"], record["manifest_sha256"]):
                raise ValueError(
                    f"--out {out} holds an interrupted run on another dataset ({old.get('dataset')}, "
                    f"or its manifest changed since); resume it with that --data, or use --fresh"
                )
            if "train" in old:  # runs recorded before this check kept no settings
                diffs = list(config_lib.differences(old["train"], record["train"]))
                if diffs:
                    raise ValueError(
                        f"--out {out} holds an interrupted run with other train settings: "
                        + "; ".join(diffs[:4])
                        + ". Resume with those, or use --fresh"
                    )
                if old.get("steps") != record["steps"]:
                    warnings.warn(
                        f"resuming with train.steps={record['steps']} (the run began with "
                        f"{old.get('steps')}): the learning-rate schedule now spans the new count",
                        stacklevel=3,
                    )
    data_lib.atomic_write_bytes(path, json.dumps(record, indent=2).encode())


def train(
    name: str, data_dir, out, settings, resume: bool = True, progress: bool = True, time_limit_s: float | None = None
) -> dict:
    """Trains model ``name`` on the train split of ``data_dir``; writes the model to ``out``.

    ``time_limit_s`` (networks only): stop early, keeping the weights reached, after that many
    seconds of training. Returns a summary (wall time s, samples/s, compile s, steady-state ms per
    step, steps done, final loss, paths).
    """
    if name not in registry.TRAINABLE:
        raise ValueError(f"model name {name!r} cannot be trained; expected one of {', '.join(registry.TRAINABLE)}")
    dataset = data_lib.load(data_dir)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    model = model_for(name, settings, dataset)
    fit = registry.model(name).fit  # how it is fitted: "network", "gp" or "slip"
    spec_path = out / checkpoint.SPEC
    if resume and spec_path.exists():
        old = checkpoint.read_spec(out)
        # A slip fit's result is the model's config: a refit replaces it.
        same_config = fit == "slip" or old.get("config") == checkpoint.model_spec(model)["config"]
        if old.get("name") != name or not same_config:
            what = (
                f"a {name} model of another config"
                if old.get("name") == name
                else f"a different model ({old.get('name')})"
            )
            raise ValueError(f"--out {out} holds {what}; use another directory or --fresh")
    if not resume:
        for p in (out / "train_state", out / "params"):
            if p.exists():
                shutil.rmtree(p)
    _check_same_run(out, data_dir, settings.train, resume and name in registry.NETWORKS)
    if not dataset.manifest.get("complete", True):
        warnings.warn(
            f"{data_dir} is an incomplete dataset ({len(dataset.trajectories)} trajectories so far); "
            "run `pushjax generate` on it again to finish it",
            stacklevel=2,
        )
    trn, tst = dataset.split("train"), dataset.split("test")
    if not any(len(t.control) for t in trn):
        raise ValueError(
            f"the train split of {data_dir} holds no trajectory with a control step; generate more trajectories"
        )
    if fit == "gp":
        params, log = train_gp(model, trn, seed=settings.train.seed, progress=progress)
    elif fit == "slip":
        scene = dataset.manifest.get("config", {}).get("scene", {})  # the frictions the slip law is fitted around
        nominal = SceneConfig()
        reference = (
            scene.get("friction_block_bumper", nominal.friction_block_bumper),
            scene.get("friction_block_ground", nominal.friction_block_ground),
        )
        (model, log), params = train_stable(model, trn, reference), None
    else:
        params, log = train_network(
            model, trn, tst, settings.train, out, resume=resume, progress=progress, time_limit_s=time_limit_s
        )
    final = log["train_loss"][-1] if log.get("train_loss") else None
    if (final is not None and not np.isfinite(final)) or not all_finite(params):
        raise_diverged(log.get("steps_done") or 0, final if final is not None else float("nan"))
    meta = {
        "dataset": str(data_dir),
        "dataset_seed": dataset.manifest.get("seed"),
        "scene": (dataset.manifest.get("config") or {}).get("scene"),  # what the model has seen
        "train": None if fit == "slip" else config_lib.to_dict(settings.train),
        "wall_s": log["wall_s"],
        "samples_per_s": log.get("samples_per_s"),
        "final_loss": log["train_loss"][-1] if log["train_loss"] else None,
        "compile_s": log.get("compile_s"),
        "step_ms": log.get("step_ms"),
        "steps_done": log.get("steps_done"),
        "stopped_at": log.get("stopped_at"),
    }
    checkpoint.save(out, model, params, meta)
    data_lib.atomic_write_bytes(out / "train_log.json", json.dumps(log).encode())
    plot = None if fit == "slip" else plot_loss(log, out / "loss_curve.png", f"{name} on {Path(data_dir).name}")
    keys = ("wall_s", "samples_per_s", "final_loss", "compile_s", "step_ms", "steps_done", "stopped_at")
    extra = {"slip": log["slip"], "rms_m": log["rms_m"]} if fit == "slip" else {}
    return {
        "model": name,
        "out": str(out),
        "loss_curve": str(plot) if plot else None,
        **{k: meta[k] for k in keys},
        **extra,
    }
