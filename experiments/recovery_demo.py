"""Recovery when the block is lost: one push without recovery (the thesis' behaviour) and the same push
with re-approach and replanning (:mod:`pushjax.recovery`), side by side.

    python -m experiments.recovery_demo --out results/recovery             # 2-core CPU, about a minute
    python -m experiments.recovery_demo --path left-turn:2 --offset -0.06 --set mpc.samples=1024

Default case: the left turn of radius 2 m with the block 6 cm to the car's right: the stable MPC loses
the block off the bumper's end in the turn; with recovery the car backs off, drives round behind the
block, the planner replans from the block's pose, and the block reaches the goal.
Writes ``metrics.json`` and ``recovery.png``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from experiments import _common
from pushjax import config as config_lib
from pushjax.closed_loop import ClosedLoop
from pushjax.controllers import build_mpc
from pushjax.outputs import make_out_dir
from pushjax.paths import parse
from pushjax.recovery import Recovery, RecoveryConfig
from pushjax.settings import Settings
from pushjax.sim.env import PushEnv

SMALL = ["scene.car_model=planar", "mpc.samples=256"]


def run_demo(settings, path_spec: str, offset: float, out: Path, attempts: int = 3) -> dict:
    """Runs the push with recovery (its first phase is the push without); writes metrics and a plot."""
    out = make_out_dir(out)  # before the run: a bad --out must not cost it
    env = PushEnv(settings.scene, settings.sim)
    loop = ClosedLoop(
        env, build_mpc(settings, "stable"), settings.run.goal_tolerance, settings.run.chunk, mocap=settings.run.mocap
    )
    path = parse(path_spec)
    result = Recovery(loop, settings, RecoveryConfig(max_attempts=attempts)).run(path, offset=offset)
    m = result["metrics"]
    summary = {
        "path": path_spec,
        "offset_m": offset,
        "without_recovery": m["first_push"],
        "with_recovery": {k: v for k, v in m.items() if k != "first_push"},
    }
    _common.write_json(out, "metrics", summary, quiet=True)
    plot(result, path, out / "recovery.png", summary)
    return {**summary, "result": result}


def plot(result: dict, path: np.ndarray, out: Path, summary: dict) -> Path:
    from pushjax.plots import _pyplot

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 7))
    ax.plot(path[:, 0], path[:, 1], "k--", lw=1, label="original reference")
    for i, phase in enumerate(result["phases"]):
        log = phase.get("log")
        if log is None:
            continue
        if phase["kind"] == "push":
            ax.plot(log["block"][:, 0], log["block"][:, 1], lw=2.2, label=f"{i}: push (block)")
            if i > 0:
                ax.plot(phase["reference"][:, 0], phase["reference"][:, 1], ":", lw=1, color="grey")
        ax.plot(log["car"][:, 0], log["car"][:, 1], lw=0.8, alpha=0.7, label=f"{i}: {phase['kind']} (car)")
    ax.plot(*path[-1, :2], "k*", ms=12)
    w, r = summary["without_recovery"], summary["with_recovery"]
    ax.set_title(
        f"without recovery: success={w['success']} ({w['lost_reason']})\n"
        f"with recovery: success={r['success']}, attempts={r['attempts']}, "
        f"goal error {100 * r['goal_error_m']:.1f} cm",
        fontsize=9,
    )
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


@_common.clean_errors("recovery_demo")
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results/recovery")
    p.add_argument("--path", default="left-turn:2")
    p.add_argument("--offset", type=float, default=-0.06, help="initial lateral displacement, m")
    p.add_argument("--attempts", type=int, default=3)
    p.add_argument("--set", action="append", default=[])
    args = p.parse_args(argv)
    settings = config_lib.override(Settings(), SMALL + args.set)
    s = run_demo(settings, args.path, args.offset, Path(args.out), args.attempts)
    w, r = s["without_recovery"], s["with_recovery"]
    print(f"without recovery: success={w['success']} ({w['lost_reason']}), goal error {100 * w['goal_error_m']:.1f} cm")
    print(
        f"with recovery:    success={r['success']} after {r['attempts']} attempt(s), goal error "
        f"{100 * r['goal_error_m']:.1f} cm, PTE {100 * r['pte_m']:.2f} cm, DFC {100 * r['dfc_m']:.2f} cm, "
        f"{r['time_s']:.1f} s simulated; wrote {args.out}/metrics.json and recovery.png"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
