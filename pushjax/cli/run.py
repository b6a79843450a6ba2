"""Closed-loop subcommands: ``run`` (one controller on one path) and ``demo`` (the main job)."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from pushjax import metrics, registry
from pushjax.cli.common import load_settings
from pushjax.closed_loop import VARIATION_FIELDS, ClosedLoop, Variations, default_max_time, score
from pushjax.controllers import build_mpc
from pushjax.outputs import make_out_dir
from pushjax.paths import Reference, parse
from pushjax.planning.planner import plan_from_origin
from pushjax.plots import _pyplot, animate_push, save_figure
from pushjax.recovery import Recovery, RecoveryConfig
from pushjax.sim.env import PushEnv


def plot_run(
    log: dict, path: np.ndarray, out: Path, title: str, bumper_half: float, steer_limits=None, control_dt: float = 0.02
) -> Path:
    """Reference, block and car paths; DFC and steering against time (``control_dt`` s per logged
    row). Returns the PNG path."""
    plt = _pyplot()
    fig = plt.figure(figsize=(11, 6))
    ax = fig.add_subplot(1, 2, 1)
    _path_axes(ax, path, title)
    ax.plot(log["block"][:, 0], log["block"][:, 1], "-", color="tab:orange", lw=2, label="block")
    ax.plot(log["car"][:, 0], log["car"][:, 1], "-", color="tab:blue", lw=1, label="car")
    ax.legend(fontsize=8)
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


def _loop_for(settings, path_points: np.ndarray, progress: bool, desc: str):
    """(loop, mpc, reference, max_time s, progress bar) of ``settings.run`` along ``path_points``."""
    run = settings.run
    mpc = build_mpc(settings)
    reference = Reference.from_points(path_points)
    max_time = run.max_time or default_max_time(reference, settings.mpc.speed)
    loop = ClosedLoop(PushEnv(settings.scene, settings.sim), mpc, run.goal_tolerance, run.chunk, mocap=run.mocap)
    bar = tqdm(total=int(np.ceil(max_time / settings.sim.control_dt)), desc=desc, unit="step", disable=not progress)
    return loop, mpc, reference, max_time, bar


def _path_axes(ax, path: np.ndarray, title: str) -> None:
    """The reference and its goal on ``ax``, equal axes (widened limits keep a straight push readable)."""
    ax.plot(path[:, 0], path[:, 1], "k--", lw=1, label="reference")
    ax.plot(*path[-1, :2], "k*", ms=12, label="goal")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title, fontsize=9)


def run_experiment(
    settings, path_points: np.ndarray, out: Path, label: str, progress: bool = True, animate: bool = False
) -> dict:
    """Runs ``settings.run.controller`` along ``path_points`` in MJX; writes metrics.json and push.png
    (and push.gif, a top-down animation, with ``animate``)."""
    out = make_out_dir(out)  # before the loop: a bad --out must not cost the run
    run = settings.run
    loop, mpc, reference, max_time, bar = _loop_for(settings, path_points, progress, f"run {run.controller}")
    t0 = time.perf_counter()
    if run.recover:
        recovered = Recovery(loop, settings, RecoveryConfig(max_attempts=run.recover)).run(
            np.asarray(path_points), offset=run.offset, max_time=run.max_time
        )  # None: each push its own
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
    result.update(
        controller=run.controller,
        path=label,
        offset_m=run.offset,
        wall_s=round(wall, 2),
        sim_time_s=round(len(log["block"]) * settings.sim.control_dt, 2),
        mpc_candidates=mpc.num_candidates,
        horizon=settings.mpc.horizon,
        scheme=settings.mpc.scheme,
    )
    # The run's numbers first: a plot that fails (a display backend, a full disk) must not lose them.
    np.savez(out / "log.npz", **{k: v for k, v in log.items() if isinstance(v, np.ndarray)})
    (out / "metrics.json").write_text(json.dumps(result, indent=2))
    plot = plot_run(
        log,
        np.asarray(path_points),
        out / "push.png",
        f"{run.controller} MPC on {label}: success={result['success']}, "
        f"PTE {100 * result['pte_m']:.1f} cm, DFC {100 * result['dfc_m']:.1f} cm",
        0.5 * settings.scene.bumper_length,
        mpc.bounds,
        settings.sim.control_dt,
    )
    result["plot"] = str(plot)
    stale = out / "push.gif"
    if not animate and stale.exists():  # an earlier run's animation must not pass for this run's
        stale.unlink()
    if animate:
        result["animation"] = str(
            animate_push(log, np.asarray(path_points), out / "push.gif", settings.scene, settings.sim.control_dt)
        )
    (out / "metrics.json").write_text(json.dumps(result, indent=2))  # now with the plots' paths
    return result


def parse_vary(items) -> dict:
    """``["offset=-0.02,0,0.02", "mass_scale=0.5,2"]`` -> ``{"offset": [-0.02, 0.0, 0.02], ...}``, the
    levels of a batched run (:meth:`Variations.grid`). ValueError names a bad item."""
    levels = {}
    for item in items:
        name, sep, values = item.partition("=")
        name = name.strip()
        if not sep or name not in VARIATION_FIELDS:
            raise ValueError(
                f"--vary {item!r}: expected FIELD=V1,V2,... with FIELD one of {', '.join(VARIATION_FIELDS)}"
            )
        if name in levels:
            raise ValueError(f"--vary {name} is given twice; list all its values in one --vary")
        try:
            vals = [float(v) for v in values.split(",") if v.strip()]
        except ValueError:
            raise ValueError(f"--vary {item!r}: the values must be numbers separated by commas") from None
        if not vals:
            raise ValueError(f"--vary {item!r}: no values")
        levels[name] = [int(v) for v in vals] if name == "seed" and all(v == int(v) for v in vals) else vals
    return levels


MAX_BATCH = 4096  # loops of one batched `pushjax run`


def run_batch_experiment(
    settings, path_points: np.ndarray, out: Path, label: str, levels: dict, progress: bool = True
) -> dict:
    """``settings.run.controller`` along ``path_points`` once per combination of ``levels`` (the full
    factorial, :meth:`Variations.grid`), all loops in one batched run; writes metrics.json (each loop's
    metrics with its conditions, and their aggregate), log.npz and push.png (every block path)."""
    run = settings.run
    if run.recover:
        raise ValueError("run.recover applies to a single run; leave out --vary or set run.recover=0")
    levels = dict(levels)
    levels.setdefault("offset", [run.offset])  # the scene's offset for every loop unless varied
    count = int(np.prod([len(v) for v in levels.values()]))
    if count > MAX_BATCH:
        raise ValueError(f"--vary gives {count} loops; at most {MAX_BATCH} in one run")
    variations = Variations.grid(**levels)  # checks every value's range
    out = make_out_dir(out)
    loop, mpc, reference, max_time, bar = _loop_for(settings, path_points, progress, f"run {run.controller} x{count}")
    t0 = time.perf_counter()
    logs = loop.run(reference, variations=variations, max_time=max_time, progress=bar.update)
    bar.close()
    wall = time.perf_counter() - t0
    runs = [
        {**conditions, **score(log, np.asarray(path_points), run.goal_tolerance)}
        for conditions, log in zip(variations.rows(), logs)
    ]
    result = {
        "controller": run.controller,
        "path": label,
        "loops": count,
        "varied": sorted(levels),
        "aggregate": metrics.aggregate(runs),
        "runs": runs,
        "wall_s": round(wall, 2),
        "mpc_candidates": mpc.num_candidates,
        "horizon": settings.mpc.horizon,
        "scheme": settings.mpc.scheme,
    }
    np.savez(
        out / "log.npz",
        **{f"loop{i}_{k}": v for i, log in enumerate(logs) for k, v in log.items() if isinstance(v, np.ndarray)},
    )
    (out / "metrics.json").write_text(json.dumps(result, indent=2))  # before the plot: a failing plot loses nothing
    result["plot"] = str(
        plot_batch(
            logs,
            runs,
            np.asarray(path_points),
            out / "push.png",
            f"{run.controller} MPC on {label}: {result['aggregate']['successes']}/{count} succeed",
        )
    )
    (out / "metrics.json").write_text(json.dumps(result, indent=2))
    return result


def plot_batch(logs: list, runs: list, path: np.ndarray, out: Path, title: str) -> Path:
    """Every loop's block path over the reference, green where it succeeded, red where not."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 6))
    _path_axes(ax, path, title)
    for log, r in zip(logs, runs):
        ax.plot(
            log["block"][:, 0],
            log["block"][:, 1],
            "-",
            lw=1,
            alpha=0.7,
            color="tab:green" if r["success"] else "tab:red",
        )
    ax.plot([], [], "-", color="tab:green", label="block (success)")
    ax.plot([], [], "-", color="tab:red", label="block (failure)")
    ax.legend(fontsize=8)
    return save_figure(fig, out)


def _print_batch(result: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(result, indent=2))
        return
    for r in result["runs"]:
        cond = " ".join(f"{k}={r[k]:g}" for k in result["varied"])
        print(
            f"{cond}: success={r['success']} PTE={100 * r['pte_m']:.2f} cm DFC={100 * r['dfc_m']:.2f} cm "
            f"goal error={100 * r['goal_error_m']:.2f} cm ({r['lost_reason']})"
        )
    a = result["aggregate"]
    print(
        f"{result['controller']} on {result['path']}: {a['successes']}/{a['runs']} succeed, PTE "
        f"{100 * a['pte_m']['mean']:.2f}+-{100 * a['pte_m']['std']:.2f} cm, DFC {100 * a['dfc_m']['mean']:.2f}"
        f"+-{100 * a['dfc_m']['std']:.2f} cm over loops; wrote {result['plot']}"
    )


def _print(result: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(result, indent=2))
    else:
        print(
            f"{result['controller']} on {result['path']}: success={result['success']} "
            f"PTE={100 * result['pte_m']:.2f}+-{100 * result['pte_std_m']:.2f} cm "
            f"DFC={100 * result['dfc_m']:.2f}+-{100 * result['dfc_std_m']:.2f} cm "
            f"goal error={100 * result['goal_error_m']:.2f} cm ({result['lost_reason']}); "
            f"wrote {result['plot']}"
        )


def _run(args) -> int:
    settings = load_settings(args)
    run = settings.run
    if args.controller:
        run = dataclasses.replace(run, controller=args.controller)
    if args.path:
        run = dataclasses.replace(run, path=args.path)
    settings = dataclasses.replace(settings, run=run)
    if args.vary:
        if args.animate:
            raise ValueError("--animate draws a single run; leave it out with --vary")
        levels = parse_vary(args.vary)
        result = run_batch_experiment(
            settings, parse(run.path), Path(args.out), run.path, levels, progress=not args.json
        )
        _print_batch(result, args.json)
        return 0
    result = run_experiment(
        settings, parse(run.path), Path(args.out), run.path, progress=not args.json, animate=args.animate
    )
    _print(result, args.json)
    return 0


def _demo(args) -> int:
    """Plans a push to a goal with the lattice planner, then tracks it with the MPC in MJX."""
    settings = load_settings(args)
    goal = tuple(args.goal)
    out = make_out_dir(args.out)
    plan = plan_from_origin(settings, goal)
    if not plan.found:
        print(f"pushjax demo: the planner found no path to {goal}: {plan.message}")
        return 1
    if not plan.moves:
        print(
            f"pushjax demo: nothing to push to {goal}: {plan.message} (the block starts at the origin; "
            f"planner.resolution {settings.planner.resolution} m, goal_tolerance {settings.planner.goal_tolerance} m)"
        )
        return 1
    result = run_experiment(
        settings, plan.block_path, out, f"planned path to ({goal[0]}, {goal[1]})", animate=not args.no_animation
    )
    result.update(plan_cost_m=plan.cost, plan_time_s=plan.plan_time_s, goal=list(goal))
    (out / "metrics.json").write_text(json.dumps(result, indent=2))
    _print(result, args.json)
    return 0


def register(sub, common) -> None:
    p = sub.add_parser("run", parents=[common], help="run one MPC controller on a reference path in MJX")
    p.add_argument(
        "--controller",
        choices=registry.CONTROLLERS,
        default=None,
        help=f"default: run.controller ({registry.DEFAULT_CONTROLLER})",
    )
    p.add_argument("--path", default=None, help="straight:L | semicircle:R | s-turn:R | left-turn:R | file:PATH.json")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--json", action="store_true")
    p.add_argument("--animate", action="store_true", help="also write push.gif, a top-down animation")
    p.add_argument(
        "--vary",
        action="append",
        default=[],
        metavar="FIELD=V1,V2,...",
        help="batched mode: one closed loop per combination of the values given (repeat --vary for "
        "more fields; the full factorial), all in one batched run. FIELD: offset (m), heading "
        "(rad), friction_block_ground, friction_block_bumper, mass_scale, noise_xy (m), "
        "noise_yaw (rad), seed",
    )
    p.set_defaults(handler=_run)

    p = sub.add_parser("demo", parents=[common], help="plan a push and execute it with the MPC in MJX")
    p.add_argument("--out", default="results/demo", metavar="DIR")
    p.add_argument("--goal", type=float, nargs=2, default=(4.0, 1.5), metavar=("X", "Y"))
    p.add_argument("--json", action="store_true")
    p.add_argument("--no-animation", action="store_true", help="skip push.gif")
    p.set_defaults(handler=_demo)
