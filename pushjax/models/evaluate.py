"""Prediction errors of pushing models on held-out trajectories (thesis section 5.1, Tables 5.1/5.2).

Every error is the Euclidean distance, in cm, between the predicted and the recorded block
*position* (x, y). Models predict the block pose relative to the car; the error is taken in the car
frame, ``|xy(p_rel_pred(t)) - xy(p_rel_true(t))|``. A rotation keeps lengths, so this equals the
world-frame block position error when the predicted block is placed with the *recorded* car pose
(thesis eq. 4.4 with the car's own motion known): it scores the learned part of the model alone.

* **single-step error** (Table 5.1, "average single-step error"): at ``samples`` random rows ``t``
  of the test trajectories the model gets the recorded history up to row ``t``
  (``model.history_size`` rows) and the recorded control ``u_t``; the error of its prediction of row
  ``t + 1``, averaged over the rows (``single_step_cm``; median ``single_step_median_cm``).
* **multi-step error over D m** (Table 5.1, "average multi-step error", 0.5 m rollouts; key
  ``"0.5"``; also ``"4"`` by default): open-loop rollouts start at up to ``starts_per_traj`` random
  rows ``t0`` of each test trajectory that still has at least ``D`` m of block travel ahead. The
  model gets the recorded history up to ``t0`` and is fed the recorded controls, with no further
  correction, until row ``t1``, the first row where the recorded block has travelled ``D`` m (path
  length) since ``t0``. The multi-step error of one rollout is the error averaged over its
  predicted rows ``t0 + 1 .. t1``; ``mean_cm`` / ``sd_cm`` are the mean / standard deviation of it
  over the rollouts (the thesis' "(mean, sd)"). ``final_cm`` / ``median_cm`` = mean / median error
  at the last row ``t1`` alone.
* **multi-step error over trajectories of D m or more** (Table 5.2, key ``"4+"`` for D = 4 m): one
  rollout per whole test trajectory whose recorded block path is at least ``D`` m long, from its
  first row (history: that row only) to its last row, fed all its recorded controls (thesis Fig. 5.2
  shows such whole-trajectory rollouts). ``mean_cm`` (the Table 5.2 number, and the target "< 0.4 cm
  over 4 m or more"), ``sd_cm`` and ``final_cm`` as above.
* ``world_mean_cm`` / ``world_final_cm``: the same rollouts scored in the world frame when the car
  too is moved by the model's bicycle kinematics from the recorded start pose (it adds the car
  model's own error, the same for every block model). ``steps`` = mean rows per rollout,
  ``metres`` = mean recorded block travel per rollout.

All models are scored on the same sampled rows (``EvalPlan``), so baselines and learned models
compare rollout by rollout.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from pushjax import data as data_lib
from pushjax import registry, se2
from pushjax.data import Trajectory
from pushjax.models import checkpoint, factory
from pushjax.models.base import History, PushModel
from pushjax.plots import _pyplot, save_figure


@dataclasses.dataclass
class EvalPlan:
    """Rows to evaluate: ``single (n, 2)`` (trajectory, row); per distance ``rollouts[D] (n, 3)``
    (traj, t0, t1) of D-metre windows and ``full[D] (n, 3)`` of whole trajectories of D m or more."""

    single: np.ndarray
    rollouts: dict[float, np.ndarray]
    full: dict[float, np.ndarray] = dataclasses.field(default_factory=dict)

    def groups(self) -> dict[str, np.ndarray]:
        """Rollout groups keyed as in the results: ``"0.5"``, ``"4"`` (windows), ``"4+"`` (whole trajectories)."""
        out = {f"{d:g}": picks for d, picks in self.rollouts.items()}
        out.update({f"{d:g}+": picks for d, picks in self.full.items()})
        return out


def _travel(t: Trajectory) -> np.ndarray:
    """Cumulative block path length (m) at each row ``(T+1,)``."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(t.block_pose[:, :2], axis=0), axis=-1))])


def make_plan(
    trajs: Sequence[Trajectory],
    distances=(0.5, 4.0),
    samples: int = 2000,
    starts_per_traj: int = 8,
    seed: int = 0,
    full_min=(4.0,),
) -> EvalPlan:
    """Random evaluation rows (reproducible from ``seed``); see the module docstring.

    ``distances``: window rollouts of exactly D m of block travel; ``full_min``: whole-trajectory
    rollouts of the trajectories at least D m long (empty: none).
    """
    if not trajs:
        raise ValueError("evaluation needs at least one test trajectory")
    rng = np.random.default_rng(seed)
    rows = np.concatenate(
        [np.stack([np.full(len(t.control), i), np.arange(len(t.control))], 1) for i, t in enumerate(trajs)]
    )
    single = rows[rng.choice(len(rows), size=min(samples, len(rows)), replace=False)]
    travel = [_travel(t) for t in trajs]
    rollouts = {}
    for d in distances:
        if not d > 0:
            raise ValueError(f"distances must be positive (m), got {d}")
        picks = []
        for i, s in enumerate(travel):
            ok = np.nonzero(s[-1] - s >= d)[0]
            if len(ok) == 0:
                continue
            for t0 in rng.choice(ok, size=min(starts_per_traj, len(ok)), replace=False):
                t1 = int(np.searchsorted(s, s[t0] + d))
                picks.append((i, int(t0), max(t1, int(t0) + 1)))
        rollouts[float(d)] = np.asarray(picks, np.int64).reshape(-1, 3)
    full = {}
    for d in full_min:
        if not d > 0:
            raise ValueError(f"full_min distances must be positive (m), got {d}")
        picks = [
            (i, 0, len(t.control)) for i, (t, s) in enumerate(zip(trajs, travel)) if s[-1] >= d and len(t.control) > 0
        ]
        full[float(d)] = np.asarray(picks, np.int64).reshape(-1, 3)
    return EvalPlan(single=single, rollouts=rollouts, full=full)


def batch_history(trajs: Sequence[Trajectory], points: np.ndarray, size: int) -> History:
    """Batched, right-aligned :class:`History` ``(B, size, ...)`` up to row ``t`` of each ``(traj, t)``."""
    b = len(points)
    rel = np.zeros((b, size, 3), np.float32)
    ctl = np.zeros((b, size, 2), np.float32)
    length = np.zeros(b, np.int32)
    car = np.zeros((b, 3), np.float32)
    cache = {}
    for k, (i, t) in enumerate(points):
        if i not in cache:
            cache[i] = trajs[i].block_rel
        n = min(size, t + 1)
        rel[k, size - n :] = cache[i][t + 1 - n : t + 1]
        if n > 1:
            ctl[k, size - n : size - 1] = trajs[i].control[t + 1 - n : t]
        length[k] = n
        car[k] = trajs[i].car_pose[t]
    return History(
        block_rel=jnp.asarray(rel), control=jnp.asarray(ctl), length=jnp.asarray(length), car=jnp.asarray(car)
    )


@functools.lru_cache(maxsize=32)
def _rollout_fn(model: PushModel):
    def one(params, history, controls):
        carry = model.init(params, history)
        return model.rollout_world(params, carry, history.car, controls)

    return jax.jit(jax.vmap(one, (None, 0, 0)))


def _chunks(n, size):
    for a in range(0, n, size):
        yield slice(a, min(n, a + size))


def predict_rollouts(model: PushModel, params, trajs, starts: np.ndarray, horizon: int, chunk: int = 512):
    """(car poses (B, H, 3), block_rel (B, H, 3)) of open-loop rollouts from rows ``starts (B, 2)`` fed
    the recorded controls (zero-padded past a trajectory's end)."""
    fn = _rollout_fn(model)
    cars, rels = [], []
    n = len(starts)
    chunk = min(chunk, n)
    for sl in _chunks(n, chunk):
        pts = starts[sl]
        if len(pts) < chunk:  # keep one compiled shape: pad the last chunk by repeating a row
            pts = np.concatenate([pts, np.repeat(pts[-1:], chunk - len(pts), 0)])
        ctl = np.zeros((len(pts), horizon, 2), np.float32)
        for k, (i, t) in enumerate(pts):
            seg = trajs[i].control[t : t + horizon]
            ctl[k, : len(seg)] = seg
        c, r = fn(params, batch_history(trajs, pts, max(model.history_size, 1)), jnp.asarray(ctl))
        cars.append(np.asarray(c))
        rels.append(np.asarray(r))
    return np.concatenate(cars)[:n], np.concatenate(rels)[:n]


def single_step_errors(model, params, trajs, points) -> np.ndarray:
    """Relative-frame block position errors (m) ``(n,)`` of one-step predictions at ``points (n, 2)``."""
    _, rel = predict_rollouts(model, params, trajs, points, 1)
    true = np.stack([trajs[i].block_rel[t + 1] for i, t in points])
    return np.linalg.norm(rel[:, 0, :2] - true[:, :2], axis=-1)


def rollout_errors(model, params, trajs, picks: np.ndarray) -> np.ndarray:
    """Mean relative-frame block position error (m) ``(n,)`` of each open-loop rollout ``picks (n, 3)``
    (traj, t0, t1), averaged over its predicted rows ``t0 + 1 .. t1`` (``mean_cm`` of
    :func:`multi_step_errors` is their mean, in cm)."""
    if len(picks) == 0:
        return np.zeros(0)
    _, rels = predict_rollouts(model, params, trajs, picks[:, :2], int((picks[:, 2] - picks[:, 1]).max()))
    return np.array([_rel_error(rels[k], trajs[i], t0, t1).mean() for k, (i, t0, t1) in enumerate(picks)])


def _rel_error(rel: np.ndarray, traj: Trajectory, t0: int, t1: int) -> np.ndarray:
    """Per-row errors (m) ``(t1 - t0,)`` of one rollout's predicted relative poses ``rel (H, 3)``."""
    return np.linalg.norm(rel[: t1 - t0, :2] - traj.block_rel[t0 + 1 : t1 + 1, :2], axis=-1)


def multi_step_errors(model, params, trajs, picks: np.ndarray, keep: int = 0) -> dict:
    """Errors of rollouts ``picks (n, 3)`` (traj, t0, t1); see the module docstring. ``keep`` = number of
    rollouts whose predicted world block paths are returned under ``"paths"`` (for plots)."""
    keys = ("mean_cm", "sd_cm", "final_cm", "median_cm", "world_mean_cm", "world_final_cm")
    if len(picks) == 0:
        return {"n": 0, **{k: None for k in keys}, "steps": 0, "metres": 0.0}
    horizon = int((picks[:, 2] - picks[:, 1]).max())
    cars, rels = predict_rollouts(model, params, trajs, picks[:, :2], horizon)
    # World block poses in one call each (per-rollout calls compile per length): moved with the model's
    # car for the scores; placed with the recorded car (zero-padded past a rollout's end) for the
    # ``keep`` plotted paths.
    world_blocks = np.asarray(se2.compose(jnp.asarray(cars), jnp.asarray(rels)))
    recorded_cars = np.zeros_like(cars[:keep])
    for k, (i, t0, t1) in enumerate(picks[:keep]):
        recorded_cars[k, : t1 - t0] = trajs[i].car_pose[t0 + 1 : t1 + 1]
    placed_blocks = np.asarray(se2.compose(jnp.asarray(recorded_cars), jnp.asarray(rels[:keep])))
    mean, final, wmean, wfinal, metres, paths = [], [], [], [], [], []
    for k, (i, t0, t1) in enumerate(picks):
        h = t1 - t0
        err = _rel_error(rels[k], trajs[i], t0, t1)
        mean.append(err.mean())
        final.append(err[-1])
        werr = np.linalg.norm(world_blocks[k, :h, :2] - trajs[i].block_pose[t0 + 1 : t1 + 1, :2], axis=-1)
        wmean.append(werr.mean())
        wfinal.append(werr[-1])
        s = _travel(trajs[i])
        metres.append(s[t1] - s[t0])
        if k < keep:
            paths.append(
                {
                    "traj": int(i),
                    "t0": int(t0),
                    "true": trajs[i].block_pose[t0 : t1 + 1, :2],
                    "pred": np.concatenate([trajs[i].block_pose[t0 : t0 + 1, :2], placed_blocks[k, :h, :2]]),
                }
            )
    cm = 100.0
    out = {
        "n": len(picks),
        "mean_cm": float(np.mean(mean) * cm),
        "sd_cm": float(np.std(mean) * cm),
        "final_cm": float(np.mean(final) * cm),
        "median_cm": float(np.median(final) * cm),
        "world_mean_cm": float(np.mean(wmean) * cm),
        "world_final_cm": float(np.mean(wfinal) * cm),
        "steps": float(np.mean(picks[:, 2] - picks[:, 1])),
        "metres": float(np.mean(metres)),
    }
    if keep:
        out["paths"] = paths
    return out


def evaluate(model: PushModel, params, trajs: Sequence[Trajectory], plan: EvalPlan, keep_paths: int = 0) -> dict:
    """Single-step and multi-step errors (cm) of one model on ``plan``'s rows of ``trajs``.

    ``multi_step`` is keyed ``"0.5"``, ``"4"`` (D-metre windows) and ``"4+"`` (whole trajectories of
    4 m or more); ``keep_paths`` rollouts of the longest group are kept for :func:`plot_rollouts`.
    """
    for t in trajs[:1]:
        if abs(t.dt - model.dt) > 1e-9:
            raise ValueError(f"dataset dt={t.dt} s differs from the model's dt={model.dt} s (control period)")
    e = single_step_errors(model, params, trajs, plan.single) * 100.0
    out = {
        "single_step_cm": float(e.mean()),
        "single_step_median_cm": float(np.median(e)),
        "single_step_n": len(e),
        "multi_step": {},
    }
    groups = plan.groups()
    nonempty = [k for k, v in groups.items() if len(v)]
    plotted = max(nonempty, key=lambda k: float(np.mean(groups[k][:, 2] - groups[k][:, 1]))) if nonempty else None
    for key, picks in groups.items():
        out["multi_step"][key] = multi_step_errors(model, params, trajs, picks, keep_paths if key == plotted else 0)
    return out


def summary_rows(results: dict[str, dict]) -> list[dict]:
    """Table rows (one per model) of :func:`evaluate` results keyed by model name: the single-step
    error and each group's multi-step ``mean_cm`` (the thesis' number) and ``final_cm``."""
    rows = []
    for name, r in results.items():
        row = {"model": name, "single_cm": r["single_step_cm"]}
        for d, m in r["multi_step"].items():
            row[f"{d}m_mean_cm"] = m["mean_cm"]
            row[f"{d}m_final_cm"] = m["final_cm"]
            row[f"{d}m_n"] = m["n"]
        rows.append(row)
    return rows


def strip_paths(results: dict) -> dict:
    """``results`` without the plotted paths (JSON-ready)."""
    out = {}
    for name, r in results.items():
        r = dict(r)
        r["multi_step"] = {d: {k: v for k, v in m.items() if k != "paths"} for d, m in r["multi_step"].items()}
        out[name] = r
    return out


def plot_rollouts(results: dict[str, dict], path, max_panels: int = 6) -> Path | None:
    """PNG of true (black) vs predicted (coloured, one per model) block paths of the kept rollouts."""
    first = next((m for r in results.values() for m in r["multi_step"].values() if m.get("paths")), None)
    if first is None:
        return None
    n = min(max_panels, len(first["paths"]))
    plt = _pyplot()
    cols = min(3, n)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.5 * cols, 4.5 * rows), squeeze=False)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k in range(n):
        ax = axes[k // cols][k % cols]
        ax.plot(*first["paths"][k]["true"].T, "k-", lw=2, label="recorded")
        for j, (name, r) in enumerate(results.items()):
            m = next((m for m in r["multi_step"].values() if m.get("paths")), None)
            if m is not None and k < len(m["paths"]):
                ax.plot(*m["paths"][k]["pred"].T, "--", color=colors[j % len(colors)], lw=1.2, label=name)
        p = first["paths"][k]
        ax.set_title(f"test traj {p['traj']} from row {p['t0']}", fontsize=9)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        if k == 0:
            ax.legend(fontsize=7)
    for k in range(n, rows * cols):
        axes[k // cols][k % cols].axis("off")
    fig.suptitle("open-loop block rollouts (recorded car poses), x/y in m")
    return save_figure(fig, path)


def evaluate_dir(
    model_dir,
    data_dir,
    distances=(0.5, 4.0),
    samples=2000,
    starts=8,
    seed=0,
    baselines=registry.BASELINES,
    plot=None,
    keep_paths=6,
    full_min=(4.0,),
) -> dict:
    """Evaluates the model saved in ``model_dir`` and the baselines on the test split of ``data_dir``.

    Returns ``{"models": {name: metrics}, "plot": path or None, ...}`` (see
    :mod:`pushjax.models.evaluate` for the definitions).
    """
    model, params, meta = checkpoint.load(model_dir)
    dataset = data_lib.load(data_dir)
    test = dataset.split("test")
    plan = make_plan(test, distances, samples, starts, seed, full_min=full_min)
    # A fitted stable model sits beside the glued baseline of the same name.
    key = f"{model.name}-fitted" if model.name in baselines else model.name
    results = {key: evaluate(model, params, test, plan, keep_paths)}
    for name in baselines:
        base = factory.build(name, dt=model.dt, car_params=model.car_params)
        results[name] = evaluate(base, None, test, plan, keep_paths)
    path = plot_rollouts(results, plot) if plot else None
    return {
        "model_dir": str(model_dir),
        "data": str(data_dir),
        "test_trajectories": len(test),
        "distances_m": list(distances),
        "full_min_m": list(full_min),
        "definitions": __doc__.split("\n\n", 1)[1].strip(),
        "models": strip_paths(results),
        "plot": str(path) if path else None,
    }
