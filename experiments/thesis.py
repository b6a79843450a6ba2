"""The thesis' experiments (chapter 5): Tables 5.1-5.4 with the thesis' numbers beside ours, the
best-controller goals of issue 6, and the thesis' plots.

* Experiment 1: semicircles of radius 3, 5 and 7 m at 0.5 m/s.
* Experiment 2: planner references: straight, S-turn, left turn.
* Experiment 3: the experiment-2 references with initial lateral displacements of -3, -1, 1, 3 cm
  (one batched closed loop per reference), plus ``--extra-offsets`` (default -5, 5 cm) for the goal
  "success up to +-5 cm" (reported apart from Table 5.4).
* Model errors (Tables 5.1 and 5.2): read from ``--model-eval FILE.json`` (``pushjax evaluate --json``
  or ``experiments.models_gpu``), else computed with :mod:`pushjax.models.evaluate` on ``--data DIR``
  for the checkpoints in ``--models DIR`` (``DIR/lstm``, ``DIR/gp``, ``DIR/transformer``), else read
  from ``DIR/*/evaluation.json``, else skipped with a note.
* Plots: trajectories per experiment and controller, slide along the bumper against steering with the
  stable-push limits (Figs. 5.4/5.5), multi-step block predictions of GP against LSTM over held-out
  trajectories (Fig. 5.2, needs ``--models`` and ``--data``).

Modes (the device picks the default):

    python -m experiments.thesis --out results/thesis --models DIR --data DIR   # GPU: every controller, wheeled car
    python -m experiments.thesis --small --out results/thesis_small             # 2-core CPU: planar car, stable only
    python -m experiments.thesis --quick --out /tmp/q                           # seconds: one short path each (tests)
    python -m experiments.thesis --merge A B --out results/thesis               # one report from runs A and B

A device that limits each call to minutes can run one controller per call (``--controllers lstm
--out A``, ``--controllers mjx --out B``) and ``--merge`` them afterwards; ``--merge`` with ``--models``
and ``--data`` (or ``--model-eval``) adds the model errors and Fig. 5.2 then, e.g. on a CPU. The
report is rewritten after every controller, so a run cut short keeps the controllers it finished.

On a GPU all loops of a controller (3 + 3 + 3 x 6) run as one batch, one reference and time limit
per loop (``--batch all``): a GPU step is latency-bound, so 24 loops cost about as much as one. On a
CPU (``--batch path``) each experiment and path is its own batch, since a batch runs until its
longest loop ends.

Without a GPU and without ``--full`` the script runs ``--small``. ``--preset best`` adds the settings
found to lower DFC (see PRESETS). Results are deterministic for a seed (``--seed S``, the MPC's seed).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from experiments import _common
from experiments import thesis_report as report
from pushjax import config as config_lib
from pushjax import metrics, registry
from pushjax.closed_loop import ClosedLoop, default_max_time, score
from pushjax.controllers import SHIPPED, build_mpc
from pushjax.paths import Reference, arc, semicircle, straight
from pushjax.settings import Settings
from pushjax.sim.env import PushEnv

PLANNED_GOALS = {"straight": (4.0, 0.0), "s-turn": (4.0, 1.0), "left turn": (3.0, 3.0)}
OFFSETS_CM = (-3.0, -1.0, 1.0, 3.0)
EXTRA_OFFSETS_CM = (-5.0, 5.0)
SMALL_OVERRIDES = ("scene.car_model=planar", "mpc.samples=256")
# The same shapes as tests/test_closed_loop.py, so the test suite compiles these programs once (cache).
QUICK_OVERRIDES = ("scene.car_model=planar", "mpc.samples=64", "run.chunk=25")
# Per-controller overrides on top of the mode's (in every mode): the MJX oracle simulates K x H x
# (step_dt / physics dt) physics steps per control step (1024 x 12 x 60 by default), too many. With
# 64 candidates, 6 steps and its own physics at 0.01 s (the plant keeps 0.002 s) a control step is 72
# sequential physics steps of 64 worlds per loop. In all of these a --set of the same field wins.
CONTROLLER_OVERRIDES = {"mjx": ("mpc.samples=64", "mpc.horizon=6", "mpc.oracle_timestep=0.01")}
# On a CPU the oracle replans every 5 control periods (10 Hz) and holds its command in between: at 50 Hz
# one loop takes an hour there.
CPU_CONTROLLER_OVERRIDES = {"mjx": ("mpc.control_dt=0.1",)}
# In every mode: the LSTM carries its state between periods (one cell per period, not its window); on
# held-out data the shipped model's predictions agree with the windowed ones to < 1e-5 cm (BENCHMARKS.md).
ALWAYS_OVERRIDES = {"lstm": ("mpc.stream_history=true",)}
# Fig. 5.2 draws the learned models' open-loop rollouts beside the model of the default controller (stable push).
FIG_5_2_BASELINE = registry.controller(registry.DEFAULT_CONTROLLER).model


def controller_overrides(name: str, user_set: list[str], *, cpu: bool) -> list[str]:
    """The per-controller overrides of ``name``, less any field the user's ``--set`` names (a --set wins)."""
    given = {item.partition("=")[0].strip() for item in user_set}
    extra = (
        list(ALWAYS_OVERRIDES.get(name, ()))
        + list(CONTROLLER_OVERRIDES.get(name, ()))
        + list(CPU_CONTROLLER_OVERRIDES.get(name, ()) if cpu else ())
    )
    return [o for o in extra if o.partition("=")[0] not in given]


# Named settings presets (``--preset``), from sweeps with experiments.tune_stable of the stable MPC on
# the planar car (K=256), semicircle R=3 m, mean DFC (cm): default 3.38; mppi.steer_std=0.05 with
# steer_set=stable 2.95; mppi.steer_std=0.03 with mppi.temperature=1.0 2.52 (left turn 3.19 -> 2.46, PTE
# ~0.4 -> ~0.7 cm); horizon=24 3.79; cost.w_smooth=2, scheme=lattice and cost.reference_mode=lookahead
# (the thesis' single waypoint) lost the block. None reaches DFC < 1 cm: in MuJoCo's soft contact the
# block slips along the bumper by a fixed amount per metre that grows faster than the steering and with
# its jitter (experiments.creep_study); a constant-steering push along this semicircle has DFC 2.2 cm.
# Quieter sampling removes only the jitter's share.
PRESETS: dict[str, tuple[str, ...]] = {
    "thesis": ("mpc.cost.reference_mode=lookahead",),  # the thesis' cost: one lookahead waypoint
    "best": ("mpc.mppi.steer_std=0.03", "mpc.mppi.temperature=1.0"),  # lowest DFC of the sweeps (still above 1 cm)
    # The stable model with the slip law fitted to the default dataset (wheeled car, default scene) by
    # `pushjax train stable --data DATA --out DIR`; refit it for another scene. Only the stable MPC reads it.
    "slip": ("model.stable.slip=[0.0526,-0.1997,3.601]",),
    # The slip law growing as the block-bumper friction falls (c = slip (1 + 0.75 (1/mu_b - 1/0.5))), with
    # the friction estimated online and a cautious quantile of the estimate (issue 26; BENCHMARKS).
    "adaptive": (
        "model.stable.slip=[0.0526,-0.1997,3.601]",
        "model.stable.slip_bumper=[0.03945,-0.1498,2.701]",
        "mpc.adapt.enabled=true",
        "mpc.adapt.quantile=0.25",
        "mpc.adapt.grid_lo=0.2",
        "mpc.adapt.grid_hi=1.0",
    ),
}


class Budget:
    """Wall-clock budget of the whole script. No closed loop starts past it (a new loop may first
    compile for minutes), and a running one is stopped at its next chunk (its runs count as skipped)."""

    def __init__(self, minutes):
        self.deadline = None if not minutes else time.monotonic() + 60.0 * float(minutes)

    def left(self) -> float:
        return float("inf") if self.deadline is None else self.deadline - time.monotonic()

    def spent(self) -> bool:
        return self.left() <= 0


def planned_paths(settings) -> dict[str, np.ndarray]:
    """Experiment 2's references: the planner's block paths to ``PLANNED_GOALS``."""
    from pushjax.planning.planner import plan_from_origin

    out = {}
    for name, goal in PLANNED_GOALS.items():
        plan = plan_from_origin(settings, goal)
        if not plan.found:
            raise RuntimeError(f"planner found no path for {name} to {goal}: {plan.message}")
        out[name] = plan.block_path
    return out


def experiment_paths(settings, quick: bool) -> tuple[dict, dict]:
    """(experiments 1-2 {name: {label: path}}, the experiment-3 references {label: path})."""
    if quick:  # one short path each: the whole pipeline in seconds (tests)
        exps = {
            "1: semicircles": {"arc R=3 m, 1 m (quick)": arc(3.0, 1.0 / 3.0)},
            "2: planner references": {"straight 1 m (quick)": straight(1.0)},
        }
        return exps, exps["2: planner references"]
    planned = planned_paths(settings)
    exps = {
        "1: semicircles": {f"semicircle R={r} m": semicircle(float(r)) for r in (3, 5, 7)},
        "2: planner references": planned,
    }
    return exps, planned


def choose_mode(args, backend: str) -> tuple[str, list[str]]:
    """(mode, notes): quick | small | full. Without a GPU the default is small."""
    if args.quick:
        return "quick", []
    if args.small:
        return "small", []
    if backend == "cpu" and not args.full:
        return "small", ["no GPU found: running the --small configuration (pass --full to force the full run)"]
    return "full", []


def available_controllers(args, mode: str) -> tuple[list[str], list[str]]:
    if args.controllers:
        return [c for c in args.controllers.split(",") if c], []
    if mode in ("quick", "small"):
        return [registry.DEFAULT_CONTROLLER], []
    names, notes = [], []
    for c in registry.CONTROLLERS:  # the thesis' run order: the cheap controllers first, the MJX oracle last
        if needs_checkpoint(c):
            d = Path(args.models) / c if args.models else None
            if d is not None and d.exists():
                names.append(c)
            elif c in SHIPPED:
                names.append(c)
                notes.append(f"{c}: no {c}/ under --models, using the shipped checkpoint {SHIPPED[c]}")
            else:
                notes.append(f"{c}: skipped, no checkpoint (pass --models DIR with DIR/{c})")
        else:
            names.append(c)
    return names, notes


def needs_checkpoint(name: str) -> bool:
    """Whether controller ``name`` runs a learned model (an unknown name is left to ``build_mpc`` to refuse)."""
    return name in registry.CONTROLLERS and registry.controller(name).checkpoint


def model_dir_for(args, name: str):
    if needs_checkpoint(name) and args.models and (Path(args.models) / name).exists():
        return str(Path(args.models) / name)
    return None


def stable_limits(settings, points: int = 41) -> dict:
    """Offset-dependent stable-push steering limits of the scene: {name: (slides m, delta_min, delta_max)}."""
    import jax
    import jax.numpy as jnp

    from pushjax import mechanics

    s = settings.scene
    half = 0.5 * s.bumper_length if settings.sim.slide_limit is None else settings.sim.slide_limit
    slides = np.linspace(-half, half, points)
    fn = jax.vmap(
        lambda o: mechanics.stable_push_set(
            s.friction_block_bumper,
            s.block_side,
            s.car.rear_to_origin + s.bumper_offset,
            s.car.wheelbase,
            offset=o,
            bumper_length=s.bumper_length,
        )
    )
    out = fn(jnp.asarray(slides))
    lim = s.car.max_steer
    return {
        name: (
            slides,
            np.maximum(np.asarray(out[name]["delta_min"]), -lim),
            np.minimum(np.asarray(out[name]["delta_max"]), lim),
        )
        for name in ("ellipsoid", "stable")
    }


EXP3, EXP3_EXTRA = "3: initial displacement", "3+: extra displacements"


def run_plan(exps: dict, exp3_paths: dict, offsets_thesis, offsets_extra) -> list[tuple]:
    """Every closed loop of one controller: ``(experiment, path label, path, offset cm)``."""
    plan = [(exp, label, path, 0.0) for exp, paths in exps.items() for label, path in paths.items()]
    offsets = list(offsets_thesis) + [o for o in offsets_extra if o not in offsets_thesis]
    plan += [(EXP3, label, path, float(off)) for label, path in exp3_paths.items() for off in offsets]
    return plan


def group_plan(plan: list[tuple], batch: str) -> list[list[tuple]]:
    """Loops run together. ``all``: one batch (a GPU is latency-bound: 24 loops cost about one);
    ``path``: one batch per experiment and path (a CPU pays per loop, and a batch runs until its
    longest loop ends)."""
    if batch == "all":
        return [plan]
    groups: dict = {}
    for item in plan:
        groups.setdefault(item[:2], []).append(item)
    return list(groups.values())


def run_group(loop, group, speed: float, stop) -> list[dict]:
    """Logs of one group of loops, one batched run (a single loop runs unbatched), each with the
    default time limit of its path at ``speed``."""
    refs = [Reference.from_points(path) for _, _, path, _ in group]
    limits = [default_max_time(ref, speed) for ref in refs]
    if len(group) == 1:
        return loop.run(refs[0], offset=group[0][3] / 100.0, max_time=limits[0], stop=stop)
    return loop.run(refs, batch_offsets=np.array([g[3] for g in group]) / 100.0, max_time=limits, stop=stop)


def run_controller(
    name, settings, env, exps, exp3_paths, offsets_thesis, offsets_extra, budget, batch="path", progress=True
):
    """Rows (one per experiment) and logs {experiment: {label: (path, [(run label, log)])}} of one
    controller. Loops that the budget stopped, or that it kept from starting, count as skipped."""
    mpc = build_mpc(settings, name)
    loop = ClosedLoop(env, mpc, settings.run.goal_tolerance, settings.run.chunk, mocap=settings.run.mocap)
    tol = settings.run.goal_tolerance
    runs = {exp: [] for exp in list(exps) + [EXP3, EXP3_EXTRA]}
    skipped = dict.fromkeys(runs, 0)
    walls = dict.fromkeys(runs, 0.0)
    logs: dict = {}
    for group in group_plan(run_plan(exps, exp3_paths, offsets_thesis, offsets_extra), batch):
        t0 = time.perf_counter()
        # No group starts past the budget (a new loop may first compile for minutes).
        group_logs = (
            run_group(loop, group, settings.mpc.speed, budget.spent) if budget.left() > 0 else [None] * len(group)
        )
        wall = time.perf_counter() - t0
        for exp in {g[0] for g in group}:
            walls[exp] += wall
        for (exp, label, path, off), log in zip(group, group_logs):
            key = exp if exp != EXP3 or off in offsets_thesis else EXP3_EXTRA
            if log is None or not log["finished"]:
                skipped[key] += 1
                continue
            runs[key].append({"path": label, "offset_cm": off, **score(log, path, tol)})
            entry = logs.setdefault(exp, {}).setdefault(label, (path, []))
            entry[1].append((name if exp != EXP3 else f"{off:+.0f} cm", log))
            if progress:
                r = runs[key][-1]
                print(
                    f"  {name:>11} | exp {exp[0]} | {label:<24} {off:+.0f} cm success={r['success']!s:5} "
                    f"PTE {100 * r['pte_m']:.2f} cm DFC {100 * r['dfc_m']:.2f} cm "
                    f"{'' if r['success'] else log['lost_reason']}",
                    flush=True,
                )
    rows = [
        {
            "controller": name,
            "experiment": exp,
            "runs": runs[exp],
            "skipped": skipped[exp],
            "aggregate": metrics.aggregate(runs[exp]),
            "wall_s": walls[exp],
        }
        for exp in runs
        if exp != EXP3_EXTRA or offsets_extra
    ]
    return rows, logs


def plot_experiment(path_runs: dict, out: Path, title: str) -> Path:
    from pushjax.plots import _pyplot

    plt = _pyplot()
    n = max(1, len(path_runs))
    fig, axes = plt.subplots(1, n, figsize=(5 * n, 4.5), squeeze=False)
    for ax, (name, (path, runs)) in zip(axes[0], path_runs.items()):
        ax.plot(path[:, 0], path[:, 1], "k--", lw=1, label="reference")
        for label, log in runs:
            ax.plot(log["block"][:, 0], log["block"][:, 1], lw=1.5, label=label)
        ax.set_title(name, fontsize=9)
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_slide_steer(name, logs, settings, out: Path) -> Path:
    from pushjax.plots import plot_slide_vs_steer

    panels = {}
    for exp in ("2: planner references", "1: semicircles"):
        for label, (_, runs) in logs.get(exp, {}).items():
            panels[f"exp {exp[0]}: {label}"] = [(n, lg["command"][:, 1], lg["slide"]) for n, lg in runs]
    half = 0.5 * settings.scene.bumper_length if settings.sim.slide_limit is None else settings.sim.slide_limit
    return plot_slide_vs_steer(
        panels,
        out,
        stable_limits(settings),
        half,
        title=f"{name} MPC: slide along the bumper against steering, with the "
        "stable-push steering limits (thesis Figs. 5.4/5.5)",
    )


# ----- model evaluation (Tables 5.1/5.2, Fig. 5.2) ------------------------------------------------------


def model_checkpoints(models_dir) -> dict:
    if not models_dir:
        return {}
    return {m: Path(models_dir) / m for m in registry.LEARNED if (Path(models_dir) / m / "model.json").exists()}


def compute_model_eval(models_dir, data_dir, samples, starts, seed, out: Path, longest: int = 2):
    """Evaluates every checkpoint of ``models_dir`` and the baselines on the test split of ``data_dir``,
    and plots the models' rollouts over the ``longest`` held-out trajectories (thesis Fig. 5.2)."""
    import jax.numpy as jnp

    from pushjax import data as data_lib
    from pushjax import se2
    from pushjax.models import checkpoint, evaluate, factory
    from pushjax.plots import plot_block_predictions

    test = data_lib.load(data_dir).split("test")
    plan = evaluate.make_plan(test, (0.5, 4.0), samples, starts, seed)
    results, loaded, failed = {}, {}, []
    for name, d in model_checkpoints(models_dir).items():
        try:
            model, params, _ = checkpoint.load(d)
            results[name] = evaluate.evaluate(model, params, test, plan)
            loaded[name] = (model, params)
        except Exception as e:  # noqa: BLE001  (a stale or foreign checkpoint must not sink the closed-loop experiments)
            failed.append(f"{name} ({d}): {type(e).__name__}: {str(e).splitlines()[0][:200]}")
    if not loaded:
        dirs = ", ".join(f"{m}/" for m in registry.LEARNED)
        why = "; ".join(failed) or f"no checkpoints ({dirs} with model.json) under {models_dir}"
        return {}, None, why
    ref_model = next(iter(loaded.values()))[0]
    for name in _common.BASELINES:
        base = factory.build(name, dt=ref_model.dt, car_params=ref_model.car_params)
        results[name] = evaluate.evaluate(base, None, test, plan)
        loaded.setdefault(name, (base, None))
    # Fig. 5.2: whole held-out trajectories rolled out open loop from their first row (block poses placed
    # with the recorded car poses, so only the block model's error shows).
    order = np.argsort([-len(t.control) for t in test])[:longest]
    panels = {}
    for i in order:
        t = test[int(i)]
        h = min(len(t.control), 3000)
        paths = {"recorded": t.block_pose[: h + 1, :2]}
        for name in [m for m in registry.LEARNED if m in loaded] + [FIG_5_2_BASELINE]:
            model, params = loaded[name]
            _, rel = evaluate.predict_rollouts(model, params, test, np.array([[int(i), 0]]), h, chunk=1)
            world = np.asarray(se2.compose(jnp.asarray(t.car_pose[1 : h + 1]), jnp.asarray(rel[0])))
            paths[name] = np.concatenate([t.block_pose[:1, :2], world[:, :2]])
        panels[f"test trajectory {t.index}: {h} steps, {t.path_length:.1f} m"] = paths
    plot = plot_block_predictions(
        panels,
        out / "multistep_gp_vs_lstm.png",
        "open-loop block predictions fed the recorded controls (thesis Fig. 5.2)",
    )
    meta = {
        "data": str(data_dir),
        "test_trajectories": len(test),
        "samples": samples,
        "starts": starts,
        "seed": seed,
        "failed": failed,
    }
    return {"models": evaluate.strip_paths(results), "meta": meta}, plot, "; ".join(failed) or None


def model_evaluation(args, out: Path):
    """(model metrics {name: ...} or {}, json section, plots, notes)."""
    notes, plots = [], []
    section = {"source": None}
    if args.model_eval:
        evals, file_notes = report.load_model_evals(args.model_eval)
        section.update(source="files", files=file_notes)
        notes += [f"model errors read from {n}" for n in file_notes]
    elif args.models and args.data:
        t0 = time.perf_counter()
        res, plot, why = compute_model_eval(args.models, args.data, args.eval_samples, args.eval_starts, args.seed, out)
        evals = res.get("models", {})
        section.update(source="computed", meta=res.get("meta"), wall_s=time.perf_counter() - t0)
        if evals:
            notes.append(
                f"model errors of {', '.join(evals)} computed on the test split of {args.data} in "
                f"{time.perf_counter() - t0:.0f} s"
            )
        if why:
            notes.append(f"model errors not computed for: {why}")
        if plot:
            plots.append(str(plot))
    else:
        files = sorted(str(p) for p in (Path(args.models).glob("*/evaluation.json") if args.models else []))
        if files:
            evals, file_notes = report.load_model_evals(files)
            section.update(source="checkpoint evaluation.json", files=file_notes)
            notes += [f"model errors read from {n} (no --data: Fig. 5.2 not drawn)" for n in file_notes]
        else:
            evals = {}
            notes.append("model errors skipped: pass --model-eval FILE.json, or --models DIR with --data DIR")
    if args.models and not args.data:
        notes.append("multi-step prediction plot (Fig. 5.2) skipped: needs --models and --data")
    section["models"] = evals
    return evals, section, plots, notes


# ----- report -----------------------------------------------------------------------------------------


def write_report(out: Path, results: dict, evals: dict, enotes=()) -> None:
    """Tables 5.1-5.4, the goals and the per-run table of ``results`` (rows of the controllers in
    ``results["ran"]``) into ``out/tables.md`` and ``out/thesis.json``."""
    rows, ran, notes, plots = results["rows"], results["ran"], results["notes"], results["plots"]
    tables, md_tables = {}, []
    for tid in ("5.1", "5.2", "5.3", "5.4"):
        if tid == "5.2":
            note = (
                report.model_table_note(evals, results["model_eval"].get("source") or "")
                if evals
                else "; ".join(n for n in enotes if "skipped" in n or "not computed" in n)
            )
            md, js = report.table_5_2(evals, note)
        else:
            md, js = report.closed_loop_table(tid, rows, ran, evals)
        tables[tid] = js
        md_tables.append(md)
    goals_md, goals_js = report.goals(rows, ran)
    results.update(tables=tables, goals=goals_js)
    tol_cm = 100 * results.get("goal_tolerance_m", 0.03)
    md = [
        "# Thesis experiments (pushjax)",
        "",
        results["summary"],
        "",
        f"settings overrides: `{results['overrides']}`"
        + "".join(f"; {n}: `{o}`" for n, o in results["controller_overrides"].items() if o),
        "",
        f"Success = block within {tol_cm:g} cm of the goal without losing contact"
        + ("" if abs(tol_cm - 3.0) < 1e-9 else " (run.goal_tolerance; **the thesis' successes use 3 cm**)")
        + "; PTE = mean distance of the block to "
        "the reference; DFC = mean |slide of the block along the bumper|. Thesis values beside ours "
        "(thesis chapter 5; its sim used CPU MuJoCo and its own MPC).",
        "",
    ]
    if notes:
        md += ["Notes:", ""] + [f"* {n}" for n in notes] + [""]
    md += md_tables + [goals_md]
    md.append(
        "\n## Per run\n\n| controller | experiment | path | offset (cm) | success | PTE (cm) | DFC (cm) | "
        "goal error (cm) | end |\n|---|---|---|---|---|---|---|---|---|"
    )
    for r in rows:
        for run in r["runs"]:
            md.append(
                f"| {r['controller']} | {r['experiment']} | {run['path']} | {run.get('offset_cm', 0):+.0f} | "
                f"{run['success']} | {100 * run['pte_m']:.2f} | {100 * run['dfc_m']:.2f} | "
                f"{100 * run['goal_error_m']:.2f} | {run['lost_reason']} |"
            )
    md += ["", f"Wall time {results['wall_s']:.0f} s. Plots: " + ", ".join(Path(p).name for p in plots)]
    out.mkdir(parents=True, exist_ok=True)
    (out / "tables.md").write_text("\n".join(md) + "\n")
    _common.write_json(out, "thesis", results)
    print("\n".join(md_tables) + "\n" + goals_md)


def read_run(directory) -> dict:
    """The ``thesis.json`` of a run directory; SystemExit naming the file when it is not one."""
    f = Path(directory) / "thesis.json"
    if not f.is_file():
        raise SystemExit(f"--merge: {f} does not exist (run python -m experiments.thesis --out {directory} first)")
    try:
        part = json.loads(f.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise SystemExit(f"--merge: {f} cannot be read as JSON ({e})") from None
    rows = part.get("rows") if isinstance(part, dict) else None
    keys = ("controller", "experiment", "runs", "aggregate")
    if not (isinstance(rows, list) and all(isinstance(r, dict) and all(k in r for k in keys) for r in rows)):
        raise SystemExit(f"--merge: {f} is not a thesis.py report (it needs rows with {', '.join(keys)})")
    return part


def merge(dirs: list[str], out: Path, args=None) -> int:
    """One report from several runs (e.g. one controller per GPU call): their rows side by side.
    A controller run in more than one directory keeps the first directory's rows. With
    ``--model-eval`` or ``--models`` and ``--data`` in ``args``, the model errors (and Fig. 5.2) come
    from those, as in a run, instead of from the runs' own."""
    parts = [read_run(d) for d in dirs]
    first = parts[0]
    for d, part in zip(dirs[1:], parts[1:]):
        if part.get("mode") != first.get("mode") or part.get("car_model") != first.get("car_model"):
            raise SystemExit(
                f"--merge: {d} ran mode {part.get('mode')} on the {part.get('car_model')} car, "
                f"{dirs[0]} mode {first.get('mode')} on the {first.get('car_model')} car; their "
                "numbers do not belong in one table"
            )
    merged = {
        k: first.get(k)
        for k in (
            "device",
            "mode",
            "backend",
            "car_model",
            "overrides",
            "preset",
            "seed",
            "offsets_cm",
            "extra_offsets_cm",
            "stable_steer_limits_rad",
        )
    }
    merged.update(
        rows=[],
        ran=[],
        controllers=[],
        controller_overrides={},
        plots=[],
        wall_s=0.0,
        model_eval={"source": None, "models": {}},
        merged_from=[str(d) for d in dirs],
        summary=first.get("summary", "") + f" Merged from {len(dirs)} runs: {', '.join(map(str, dirs))}.",
        notes=[],
    )
    for d, part in zip(dirs, parts):
        new = [c for c in part.get("ran", part.get("controllers", [])) if c not in merged["ran"]]
        merged["ran"] += new
        merged["controllers"] += new
        merged["rows"] += [r for r in part["rows"] if r["controller"] in new]
        merged["controller_overrides"].update({c: part["controller_overrides"].get(c, []) for c in new})
        merged["plots"] += part.get("plots", [])
        merged["notes"] += [f"{d}: {n}" for n in part.get("notes", [])]
        merged["wall_s"] += float(part.get("wall_s", 0.0))
        if not merged["model_eval"]["models"] and part.get("model_eval", {}).get("models"):
            merged["model_eval"] = part["model_eval"]
    enotes = []
    if args is not None and (args.model_eval or (args.models and args.data)):
        _, merged["model_eval"], plots, enotes = model_evaluation(args, out)
        merged["plots"] += plots
        merged["notes"] += enotes
    write_report(out, merged, merged["model_eval"]["models"], enotes)
    return 0


# ----- main -------------------------------------------------------------------------------------------


def build_parser():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results/thesis")
    p.add_argument("--controllers", default=None, help="comma list (default: every available; small/quick: stable)")
    p.add_argument("--models", default=None, help="directory with lstm/, gp/, transformer/ checkpoints")
    p.add_argument("--data", default=None, help="dataset directory: model errors on its test split (with --models)")
    p.add_argument(
        "--model-eval",
        action="append",
        default=[],
        metavar="FILE.json",
        help="model evaluation results (pushjax evaluate --json, experiments.models_gpu); repeatable",
    )
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--small", action="store_true", help="planar car, 256 samples, stable only: a 2-core CPU run")
    mode.add_argument("--quick", action="store_true", help="one short path per experiment, few samples (tests)")
    mode.add_argument("--full", action="store_true", help="the full run even without a GPU")
    p.add_argument("--preset", default=None, choices=sorted(PRESETS), help="named settings overrides")
    p.add_argument("--seed", type=int, default=0, help="the MPC's seed (mpc.seed)")
    p.add_argument(
        "--extra-offsets",
        default=None,
        help="comma list of extra lateral displacements (cm) for the +-5 cm goal; default -5,5 "
        "(quick: none); 'none' to skip",
    )
    p.add_argument(
        "--budget-min",
        type=float,
        default=None,
        help="wall-clock budget of the closed loops, minutes; runs past it are skipped and "
        "counted as such (default: none; pass one on machines that limit a job's time)",
    )
    p.add_argument("--eval-samples", type=int, default=2000, help="single-step samples of the model errors")
    p.add_argument("--eval-starts", type=int, default=8, help="rollout starts per test trajectory and distance")
    p.add_argument(
        "--batch",
        default=None,
        choices=("all", "path"),
        help="loops per batched run: all of a controller's at once (GPU default), or one batch per "
        "experiment and path (CPU default)",
    )
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--set", action="append", default=[])
    p.add_argument(
        "--merge",
        nargs="+",
        default=None,
        metavar="DIR",
        help="write one report into --out from earlier runs' DIR/thesis.json (no closed loops)",
    )
    return p


@_common.clean_errors("thesis")
def main(argv=None) -> int:
    import jax

    parser = build_parser()
    args = parser.parse_args(argv)
    if args.budget_min is not None and not (math.isfinite(args.budget_min) and args.budget_min > 0):
        parser.error(f"--budget-min {args.budget_min}: a positive number of minutes (leave it out for no budget)")
    if args.merge:
        return merge(args.merge, Path(args.out), args)
    t_start = time.perf_counter()
    backend = jax.default_backend()
    mode, notes = choose_mode(args, backend)
    base = {"quick": QUICK_OVERRIDES, "small": SMALL_OVERRIDES, "full": ()}[mode]
    preset = PRESETS[args.preset] if args.preset else ()
    overrides = list(base) + list(preset) + [f"mpc.seed={args.seed}"] + list(args.set)
    settings = config_lib.override(Settings(), overrides)
    names, cnotes = available_controllers(args, mode)
    notes += cnotes
    if args.extra_offsets is None:
        extra = () if mode == "quick" else EXTRA_OFFSETS_CM
    elif args.extra_offsets.strip().lower() in ("none", ""):
        extra = ()
    else:
        extra = tuple(float(v) for v in args.extra_offsets.split(","))
    offsets = (-1.0, 1.0) if mode == "quick" else OFFSETS_CM
    budget = Budget(args.budget_min)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(
        f"thesis experiments: mode={mode}, backend={backend}, car={settings.scene.car_model}, "
        f"controllers={names}, overrides={overrides}",
        flush=True,
    )
    for n in notes:
        print(f"note: {n}", flush=True)

    evals, eval_section, plots, enotes = model_evaluation(args, out)
    notes += enotes
    env = PushEnv(settings.scene, settings.sim)
    exps, exp3_paths = experiment_paths(settings, mode == "quick")
    results = {
        "device": _common.device_info(),
        "mode": mode,
        "backend": backend,
        "car_model": settings.scene.car_model,
        "controllers": names,
        "overrides": overrides,
        "preset": args.preset,
        "seed": args.seed,
        "goal_tolerance_m": settings.run.goal_tolerance,
        "offsets_cm": list(offsets),
        "extra_offsets_cm": list(extra),
        "rows": [],
        "controller_overrides": {},
    }
    all_logs = {}
    batch = args.batch or ("all" if backend != "cpu" else "path")
    limits = {
        k: {"delta_min_at_centre": float(lo[len(sl) // 2]), "delta_max_at_centre": float(hi[len(sl) // 2])}
        for k, (sl, lo, hi) in stable_limits(settings).items()
    }
    summary = (
        f"mode `{mode}` on {results['device']['backend']} ({results['device']['device']}), car model "
        f"`{settings.scene.car_model}`, MPC {settings.mpc.scheme} K={settings.mpc.samples} H={settings.mpc.horizon}"
        f" x {settings.mpc.step_dt} s, reference mode `{settings.mpc.cost.reference_mode}`, seed {args.seed}, "
        f"loops batched by `{batch}`."
    )
    results.update(
        summary=summary, model_eval=eval_section, plots=plots, notes=notes, batch=batch, stable_steer_limits_rad=limits
    )

    def report_now():
        """The report so far: written after every controller, so a run cut short keeps what it did."""
        results.update(ran=[n for n in names if n in all_logs], wall_s=time.perf_counter() - t_start)
        write_report(out, results, evals, enotes)

    for name in names:
        extra_over = controller_overrides(name, args.set, cpu=backend == "cpu" and mode != "quick")
        cs = config_lib.override(settings, extra_over) if extra_over else settings
        cs = dataclasses.replace(
            cs, run=dataclasses.replace(cs.run, controller=name, model_dir=model_dir_for(args, name))
        )
        results["controller_overrides"][name] = extra_over
        if budget.left() <= 0:
            notes.append(f"{name}: not run, time budget spent")
            continue
        t0 = time.perf_counter()
        rows, logs = run_controller(name, cs, env, exps, exp3_paths, offsets, extra, budget, batch=batch)
        results["rows"] += rows
        all_logs[name] = logs
        skipped = sum(r["skipped"] for r in rows)
        if skipped:
            notes.append(f"{name}: {skipped} runs skipped, time budget spent")
        print(f"{name}: {time.perf_counter() - t0:.0f} s", flush=True)
        report_now()  # before the plots: a plot that fails must not lose the runs
        if not args.no_plots:
            for exp, per_path in logs.items():
                if per_path:
                    tag = exp.split(":")[0]
                    plots.append(
                        str(plot_experiment(per_path, out / f"exp{tag}_{name}.png", f"experiment {exp} - {name} MPC"))
                    )
            plots.append(str(plot_slide_steer(name, logs, cs, out / f"slide_steer_{name}.png")))
        report_now()
    report_now()
    return 0


if __name__ == "__main__":
    sys.exit(main())
