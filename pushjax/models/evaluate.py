"""Prediction errors of pushing models on held-out trajectories (thesis section 5.1, Tables 5.1/5.2).

Definitions (every error is a Euclidean distance of block *positions* in the xy plane, reported in cm):

* **single-step error**: at ``samples`` random rows ``t`` of the test trajectories, the model gets
  the recorded history up to row ``t`` (``model.history_size`` rows) and the recorded control
  ``u_t``; error = ``|xy(p_rel_pred(t+1)) - xy(p_rel_true(t+1))|``. Because a rotation keeps lengths,
  this equals the world-frame block position error when the block is placed with the recorded car
  pose (the learned part of thesis eq. 4.4 alone).
* **multi-step error over D m** (``distances``, default 0.5 m and 4 m): open-loop rollouts start at
  random rows ``t0`` of test trajectories that still have at least ``D`` m of block travel ahead; the
  model gets the recorded history up to ``t0`` and is fed the recorded controls until row ``t1``,
  the first row where the recorded block has travelled ``D`` m (path length) since ``t0``.
  ``final_cm`` = mean over rollouts of the relative-frame position error at ``t1`` (as above);
  ``along_cm`` = the same error averaged over every row of the rollout; ``world_final_cm`` = the
  world-frame error at ``t1`` when the car too is moved by the model's bicycle kinematics (it adds
  the car model's own error, identical for every block model).

All models are scored on the same sampled rows (``EvalPlan``), so baselines and learned models
compare row by row.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from pushjax import se2
from pushjax.data import Trajectory
from pushjax.models.base import History, PushModel


@dataclasses.dataclass
class EvalPlan:
    """Rows to evaluate: ``single (n, 2)`` (trajectory, row) and per distance ``(n, 3)`` (traj, t0, t1)."""

    single: np.ndarray
    rollouts: dict[float, np.ndarray]


def make_plan(trajs: Sequence[Trajectory], distances=(0.5, 4.0), samples: int = 2000,
              starts_per_traj: int = 8, seed: int = 0) -> EvalPlan:
    """Random evaluation rows (reproducible from ``seed``); see the module docstring."""
    if not trajs:
        raise ValueError("evaluation needs at least one test trajectory")
    rng = np.random.default_rng(seed)
    rows = np.concatenate([np.stack([np.full(len(t.control), i), np.arange(len(t.control))], 1)
                           for i, t in enumerate(trajs)])
    single = rows[rng.choice(len(rows), size=min(samples, len(rows)), replace=False)]
    rollouts = {}
    for d in distances:
        if not d > 0:
            raise ValueError(f"distances must be positive (m), got {d}")
        picks = []
        for i, t in enumerate(trajs):
            s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(t.block_pose[:, :2], axis=0), axis=-1))])
            ok = np.nonzero(s[-1] - s >= d)[0]
            if len(ok) == 0:
                continue
            for t0 in rng.choice(ok, size=min(starts_per_traj, len(ok)), replace=False):
                t1 = int(np.searchsorted(s, s[t0] + d))
                picks.append((i, int(t0), max(t1, int(t0) + 1)))
        rollouts[float(d)] = np.asarray(picks, np.int64).reshape(-1, 3)
    return EvalPlan(single=single, rollouts=rollouts)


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
        rel[k, size - n:] = cache[i][t + 1 - n:t + 1]
        if n > 1:
            ctl[k, size - n:size - 1] = trajs[i].control[t + 1 - n:t]
        length[k] = n
        car[k] = trajs[i].car_pose[t]
    return History(block_rel=jnp.asarray(rel), control=jnp.asarray(ctl), length=jnp.asarray(length),
                   car=jnp.asarray(car))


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
            seg = trajs[i].control[t:t + horizon]
            ctl[k, :len(seg)] = seg
        c, r = fn(params, batch_history(trajs, pts, max(model.history_size, 1)), jnp.asarray(ctl))
        cars.append(np.asarray(c))
        rels.append(np.asarray(r))
    return np.concatenate(cars)[:n], np.concatenate(rels)[:n]


def single_step_errors(model, params, trajs, points) -> np.ndarray:
    """Relative-frame block position errors (m) ``(n,)`` of one-step predictions at ``points (n, 2)``."""
    _, rel = predict_rollouts(model, params, trajs, points, 1)
    true = np.stack([trajs[i].block_rel[t + 1] for i, t in points])
    return np.linalg.norm(rel[:, 0, :2] - true[:, :2], axis=-1)


def multi_step_errors(model, params, trajs, picks: np.ndarray, keep: int = 0) -> dict:
    """Errors of rollouts ``picks (n, 3)`` (traj, t0, t1); see the module docstring. ``keep`` = number of
    rollouts whose predicted world block paths are returned under ``"paths"`` (for plots)."""
    if len(picks) == 0:
        return {"n": 0, "final_cm": None, "median_cm": None, "along_cm": None, "world_final_cm": None, "steps": 0}
    horizon = int((picks[:, 2] - picks[:, 1]).max())
    cars, rels = predict_rollouts(model, params, trajs, picks[:, :2], horizon)
    final, along, world, paths = [], [], [], []
    for k, (i, t0, t1) in enumerate(picks):
        h = t1 - t0
        true_rel = trajs[i].block_rel[t0 + 1:t1 + 1]
        err = np.linalg.norm(rels[k, :h, :2] - true_rel[:, :2], axis=-1)
        final.append(err[-1])
        along.append(err.mean())
        wb = np.asarray(se2.compose(jnp.asarray(cars[k, h - 1]), jnp.asarray(rels[k, h - 1])))
        world.append(np.linalg.norm(wb[:2] - trajs[i].block_pose[t1, :2]))
        if k < keep:
            pred = np.asarray(se2.compose(jnp.asarray(trajs[i].car_pose[t0 + 1:t1 + 1]), jnp.asarray(rels[k, :h])))
            paths.append({"traj": int(i), "t0": int(t0), "true": trajs[i].block_pose[t0:t1 + 1, :2],
                          "pred": np.concatenate([trajs[i].block_pose[t0:t0 + 1, :2], pred[:, :2]])})
    cm = 100.0
    out = {"n": len(picks), "final_cm": float(np.mean(final) * cm), "median_cm": float(np.median(final) * cm),
           "along_cm": float(np.mean(along) * cm), "world_final_cm": float(np.mean(world) * cm),
           "steps": float(np.mean(picks[:, 2] - picks[:, 1]))}
    if keep:
        out["paths"] = paths
    return out


def evaluate(model: PushModel, params, trajs: Sequence[Trajectory], plan: EvalPlan, keep_paths: int = 0) -> dict:
    """Single-step and multi-step errors (cm) of one model on ``plan``'s rows of ``trajs``."""
    for t in trajs[:1]:
        if abs(t.dt - model.dt) > 1e-9:
            raise ValueError(f"dataset dt={t.dt} s differs from the model's dt={model.dt} s (control period)")
    e = single_step_errors(model, params, trajs, plan.single) * 100.0
    out = {"single_step_cm": float(e.mean()), "single_step_median_cm": float(np.median(e)), "single_step_n": len(e),
           "multi_step": {}}
    longest = max(plan.rollouts) if plan.rollouts else None
    for d, picks in plan.rollouts.items():
        out["multi_step"][f"{d:g}"] = multi_step_errors(model, params, trajs, picks, keep_paths if d == longest else 0)
    return out


def summary_rows(results: dict[str, dict]) -> list[dict]:
    """Table rows (one per model) of :func:`evaluate` results keyed by model name."""
    rows = []
    for name, r in results.items():
        row = {"model": name, "single_cm": r["single_step_cm"]}
        for d, m in r["multi_step"].items():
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
    from pushjax.plots import _pyplot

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
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path
