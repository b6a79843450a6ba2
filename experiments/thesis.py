"""The thesis' closed-loop experiments (chapter 5) with its metrics, in tables laid out like Tables
5.3 and 5.4, plus trajectory plots.

* Experiment 1: semicircles of radius 3, 5 and 7 m at 0.5 m/s.
* Experiment 2: planner references: straight, S-turn, left turn.
* Experiment 3: the experiment-2 references with initial lateral displacements of -3, -1, 1, 3 cm
  (one batched closed loop per reference).

    python experiments/thesis.py --out results/thesis                       # GPU: every controller
    python experiments/thesis.py --small --out results/thesis_small         # 2-core CPU: stable only

Learned controllers need checkpoints: ``--models DIR`` with ``DIR/lstm``, ``DIR/gp``, ``DIR/transformer``.
Results are deterministic for a seed (``--set mpc.seed=S``).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np

from _common import device_info, write_json
from pushjax import config as config_lib
from pushjax import metrics
from pushjax.closed_loop import ClosedLoop, score
from pushjax.controllers import build_mpc
from pushjax.paths import Reference, semicircle
from pushjax.settings import Settings
from pushjax.sim.env import PushEnv

PLANNED_GOALS = {"straight": (4.0, 0.0), "s-turn": (4.0, 1.0), "left turn": (3.0, 3.0)}
OFFSETS_CM = (-3.0, -1.0, 1.0, 3.0)


def planned_paths(settings) -> dict[str, np.ndarray]:
    from pushjax.planning.planner import planner_from_settings

    out = {}
    for name, goal in PLANNED_GOALS.items():
        res = settings.planner.resolution
        extent = (-2.0 - 0.5 * res, max(goal[0], 0) + 2.0, -2.0 - 0.5 * res, max(goal[1], 0) + 2.0)
        plan = planner_from_settings(settings, extent=extent).plan((0.0, 0.0, 0.0), goal)
        if not plan.found:
            raise RuntimeError(f"planner found no path for {name} to {goal}: {plan.message}")
        out[name] = plan.block_path
    return out


def plot_experiment(path_runs: dict, out: Path, title: str) -> Path:
    from pushjax.plots import _pyplot

    plt = _pyplot()
    n = len(path_runs)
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


def table(rows: list[dict], title: str) -> str:
    lines = [f"### {title}", "", "| controller | experiment | success | PTE (cm) | DFC (cm) |", "|---|---|---|---|---|"]
    for r in rows:
        a = r["aggregate"]
        lines.append(f"| {r['controller']} | {r['experiment']} | {a['successes']}/{a['runs']} | "
                     f"{100 * a['pte_m']['mean']:.2f} ± {100 * a['pte_m']['std']:.2f} | "
                     f"{100 * a['dfc_m']['mean']:.2f} ± {100 * a['dfc_m']['std']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results/thesis")
    p.add_argument("--controllers", default=None, help="comma list (default: all with a model; --small: stable)")
    p.add_argument("--models", default=None, help="directory with lstm/, gp/, transformer/ checkpoints")
    p.add_argument("--small", action="store_true", help="planar car, 256 samples, stable only: a 2-core CPU run")
    p.add_argument("--set", action="append", default=[])
    args = p.parse_args(argv)
    overrides = (["scene.car_model=planar", "mpc.samples=256"] if args.small else []) + args.set
    settings = config_lib.override(Settings(), overrides)
    names = (args.controllers.split(",") if args.controllers else
             ["stable"] if args.small else
             ["stable", "mjx"] + [m for m in ("lstm", "gp", "transformer") if args.models and (Path(args.models) / m).exists()])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = PushEnv(settings.scene, settings.sim)
    experiments = {"1: semicircles": {f"semicircle R={r} m": semicircle(float(r)) for r in (3, 5, 7)}}
    planned = planned_paths(settings)
    experiments["2: planner references"] = planned
    results = {"device": device_info(), "overrides": overrides, "rows": []}
    md = ["# Thesis experiments (pushjax)", "", f"settings overrides: {overrides}", ""]
    for name in names:
        run_settings = dataclasses.replace(settings, run=dataclasses.replace(
            settings.run, controller=name, model_dir=str(Path(args.models) / name) if args.models else None))
        mpc = build_mpc(run_settings)
        loop = ClosedLoop(env, mpc, settings.run.goal_tolerance, settings.run.chunk)
        for exp, paths in experiments.items():
            runs, per_path = [], {}
            t0 = time.perf_counter()
            for label, path in paths.items():
                ref = Reference.from_points(path)
                max_time = 2.0 * float(ref.length) / settings.mpc.speed + 5.0
                log = loop.run(ref, max_time=max_time)[0]
                m = score(log, path, settings.run.goal_tolerance)
                runs.append({"path": label, **m})
                per_path[label] = (path, [(name, log)])
            results["rows"].append({"controller": name, "experiment": exp, "runs": runs,
                                    "aggregate": metrics.aggregate(runs), "wall_s": time.perf_counter() - t0})
            plot_experiment(per_path, out / f"exp{exp[0]}_{name}.png", f"experiment {exp} - {name} MPC")
        # Experiment 3: initial lateral displacements, one batched loop per planner reference.
        runs, per_path = [], {}
        t0 = time.perf_counter()
        for label, path in planned.items():
            ref = Reference.from_points(path)
            max_time = 2.0 * float(ref.length) / settings.mpc.speed + 5.0
            logs = loop.run(ref, max_time=max_time, batch_offsets=np.array(OFFSETS_CM) / 100.0)
            for off, log in zip(OFFSETS_CM, logs):
                runs.append({"path": label, "offset_cm": off, **score(log, path, settings.run.goal_tolerance)})
            per_path[label] = (path, [(f"{off:+.0f} cm", log) for off, log in zip(OFFSETS_CM, logs)])
        results["rows"].append({"controller": name, "experiment": "3: initial displacement", "runs": runs,
                                "aggregate": metrics.aggregate(runs), "wall_s": time.perf_counter() - t0})
        plot_experiment(per_path, out / f"exp3_{name}.png", f"experiment 3 - {name} MPC, lateral offsets")
        print(table([r for r in results["rows"] if r["controller"] == name], f"{name} MPC"))
    md.append(table(results["rows"], "All experiments (success = within 3 cm of the goal without losing contact)"))
    md.append("\nPer run:\n\n| controller | experiment | path | offset (cm) | success | PTE (cm) | DFC (cm) | end |\n|---|---|---|---|---|---|---|---|")
    for r in results["rows"]:
        for run in r["runs"]:
            md.append(f"| {r['controller']} | {r['experiment']} | {run['path']} | {run.get('offset_cm', 0):+.0f} | "
                      f"{run['success']} | {100 * run['pte_m']:.2f} | {100 * run['dfc_m']:.2f} | {run['lost_reason']} |")
    (out / "tables.md").write_text("\n".join(md) + "\n")
    write_json(out, "thesis", results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
