"""Closed-loop subcommands: ``run`` (one controller on one path) and ``demo`` (the main job)."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from pushjax.outputs import make_out_dir


def plot_run(log: dict, path: np.ndarray, out: Path, title: str, bumper_half: float,
             steer_limits=None, control_dt: float = 0.02) -> Path:
    """Reference, block and car paths; DFC and steering against time (``control_dt`` s per logged
    row). Returns the PNG path."""
    from pushjax.plots import _pyplot, save_figure

    plt = _pyplot()
    fig = plt.figure(figsize=(11, 6))
    ax = fig.add_subplot(1, 2, 1)
    ax.plot(path[:, 0], path[:, 1], "k--", lw=1, label="reference")
    ax.plot(log["block"][:, 0], log["block"][:, 1], "-", color="tab:orange", lw=2, label="block")
    ax.plot(log["car"][:, 0], log["car"][:, 1], "-", color="tab:blue", lw=1, label="car")
    ax.plot(*path[-1, :2], "k*", ms=12, label="goal")
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=9)
    t = np.arange(len(log["slide"])) * control_dt
    ax2 = fig.add_subplot(2, 2, 2)
    ax2.plot(t, 100 * log["slide"], color="tab:orange")
    ax2.axhline(100 * bumper_half, color="r", ls=":", lw=0.8)
    ax2.axhline(-100 * bumper_half, color="r", ls=":", lw=0.8, label="bumper end")
    ax2.set_ylabel("slide along bumper (cm)")
    ax2.grid(alpha=0.3)
    ax2.legend(fontsize=8)
    ax3 = fig.add_subplot(2, 2, 4)
    ax3.plot(t, log["command"][:, 1], color="tab:blue", label="steering")
    if steer_limits is not None:
        for v in steer_limits:
            ax3.axhline(v, color="g", ls=":", lw=0.8)
    ax3.set_xlabel("time (s)")
    ax3.set_ylabel("steering (rad)")
    ax3.grid(alpha=0.3)
    fig.tight_layout()
    return save_figure(fig, out, tight=False)


def run_experiment(settings, path_points: np.ndarray, out: Path, label: str, progress: bool = True,
                   animate: bool = False) -> dict:
    """Runs ``settings.run.controller`` along ``path_points`` in MJX; writes metrics.json and push.png
    (and push.gif, a top-down animation, with ``animate``)."""
    from tqdm.auto import tqdm

    from pushjax.closed_loop import ClosedLoop, default_max_time, score
    from pushjax.controllers import build_mpc
    from pushjax.paths import Reference
    from pushjax.sim.env import PushEnv

    out = make_out_dir(out)  # before the loop: a bad --out must not cost the run
    run = settings.run
    env = PushEnv(settings.scene, settings.sim)
    mpc = build_mpc(settings)
    reference = Reference.from_points(path_points)
    max_time = run.max_time or default_max_time(reference, settings.mpc.speed)
    loop = ClosedLoop(env, mpc, run.goal_tolerance, run.chunk)
    bar = tqdm(total=int(np.ceil(max_time / settings.sim.control_dt)), desc=f"run {run.controller}",
               unit="step", disable=not progress)
    t0 = time.perf_counter()
    if run.recover:
        from pushjax.recovery import Recovery, RecoveryConfig

        recovered = Recovery(loop, settings, RecoveryConfig(max_attempts=run.recover)).run(
            np.asarray(path_points), offset=run.offset, max_time=run.max_time)  # None: each push its own
        log = recovered["log"]
        bar.update(log["steps"] if "steps" in log else len(log["block"]))
    else:
        log = loop.run(reference, offset=run.offset, max_time=max_time, progress=bar.update)[0]
    bar.close()
    wall = time.perf_counter() - t0
    if run.recover:
        result = dict(recovered["metrics"])
        result.setdefault("lost_reason", "recovered" if result.get("success") else "not recovered")
    else:
        result = score(log, np.asarray(path_points), run.goal_tolerance)
    result.update(controller=run.controller, path=label, offset_m=run.offset, wall_s=round(wall, 2),
                  sim_time_s=round(len(log["block"]) * settings.sim.control_dt, 2), mpc_candidates=mpc.num_candidates,
                  horizon=settings.mpc.horizon, scheme=settings.mpc.scheme)
    # The run's numbers first: a plot that fails (a display backend, a full disk) must not lose them.
    np.savez(out / "log.npz", **{k: v for k, v in log.items() if isinstance(v, np.ndarray)})
    (out / "metrics.json").write_text(json.dumps(result, indent=2))
    plot = plot_run(log, np.asarray(path_points), out / "push.png",
                    f"{run.controller} MPC on {label}: success={result['success']}, "
                    f"PTE {100 * result['pte_m']:.1f} cm, DFC {100 * result['dfc_m']:.1f} cm",
                    0.5 * settings.scene.bumper_length, mpc.bounds, settings.sim.control_dt)
    result["plot"] = str(plot)
    stale = out / "push.gif"
    if not animate and stale.exists():  # an earlier run's animation must not pass for this run's
        stale.unlink()
    if animate:
        from pushjax.plots import animate_push

        result["animation"] = str(animate_push(log, np.asarray(path_points), out / "push.gif", settings.scene,
                                               settings.sim.control_dt))
    (out / "metrics.json").write_text(json.dumps(result, indent=2))  # now with the plots' paths
    return result


def _print(result: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(result, indent=2))
    else:
        print(f"{result['controller']} on {result['path']}: success={result['success']} "
              f"PTE={100 * result['pte_m']:.2f}+-{100 * result['pte_std_m']:.2f} cm "
              f"DFC={100 * result['dfc_m']:.2f}+-{100 * result['dfc_std_m']:.2f} cm "
              f"goal error={100 * result['goal_error_m']:.2f} cm ({result['lost_reason']}); "
              f"wrote {result['plot']}")


def _run(args) -> int:
    from pushjax.cli import load_settings
    from pushjax.paths import parse

    settings = load_settings(args)
    run = settings.run
    if args.controller:
        run = dataclasses.replace(run, controller=args.controller)
    if args.path:
        run = dataclasses.replace(run, path=args.path)
    settings = dataclasses.replace(settings, run=run)
    result = run_experiment(settings, parse(run.path), Path(args.out), run.path, progress=not args.json,
                            animate=args.animate)
    _print(result, args.json)
    return 0


def _demo(args) -> int:
    """Plans a push to a goal with the lattice planner, then tracks it with the MPC in MJX."""
    from pushjax.cli import load_settings
    from pushjax.planning.planner import plan_from_origin

    settings = load_settings(args)
    goal = tuple(args.goal)
    out = make_out_dir(args.out)
    plan = plan_from_origin(settings, goal)
    if not plan.found:
        print(f"pushjax demo: the planner found no path to {goal}: {plan.message}")
        return 1
    if not plan.moves:
        print(f"pushjax demo: nothing to push to {goal}: {plan.message} (the block starts at the origin; "
              f"planner.resolution {settings.planner.resolution} m, goal_tolerance {settings.planner.goal_tolerance} m)")
        return 1
    result = run_experiment(settings, plan.block_path, out, f"planned path to ({goal[0]}, {goal[1]})",
                            animate=not args.no_animation)
    result.update(plan_cost_m=plan.cost, plan_time_s=plan.plan_time_s, goal=list(goal))
    (out / "metrics.json").write_text(json.dumps(result, indent=2))
    _print(result, args.json)
    return 0


def register(sub, common) -> None:
    p = sub.add_parser("run", parents=[common], help="run one MPC controller on a reference path in MJX")
    p.add_argument("--controller", choices=("lstm", "gp", "transformer", "stable", "mjx"), default=None,
                   help="default: run.controller (stable)")
    p.add_argument("--path", default=None, help="straight:L | semicircle:R | s-turn:R | left-turn:R | file:PATH.json")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--json", action="store_true")
    p.add_argument("--animate", action="store_true", help="also write push.gif, a top-down animation")
    p.set_defaults(handler=_run)

    p = sub.add_parser("demo", parents=[common], help="plan a push and execute it with the MPC in MJX")
    p.add_argument("--out", default="results/demo", metavar="DIR")
    p.add_argument("--goal", type=float, nargs=2, default=(4.0, 1.5), metavar=("X", "Y"))
    p.add_argument("--json", action="store_true")
    p.add_argument("--no-animation", action="store_true", help="skip push.gif")
    p.set_defaults(handler=_demo)
