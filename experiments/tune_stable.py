"""Sweep of settings overrides for one controller on a few thesis paths: which settings lower DFC?

    python -m experiments.tune_stable --out results/tune --paths semicircle:3,left-turn \\
        --variant base= --variant stable_set=mpc.steer_set=stable --variant smooth=mpc.cost.w_smooth=2

A variant is ``NAME=OVERRIDE[;OVERRIDE...]`` (``--set`` syntax; empty: the base settings). Every variant
runs on top of ``--set`` (default: the ``--small`` settings of ``experiments.thesis``). Paths:
``semicircle:R``, the planner references ``straight``, ``s-turn``, ``left-turn`` (as there), or any spec of
:func:`pushjax.paths.parse`. ``--offsets`` runs the paths with those lateral displacements (cm, batched).
Writes ``tune.json`` and prints one line per variant and path.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from experiments import _common, thesis
from pushjax import config as config_lib
from pushjax import registry
from pushjax.closed_loop import ClosedLoop, default_max_time, score
from pushjax.controllers import build_mpc
from pushjax.paths import Reference, parse
from pushjax.settings import Settings
from pushjax.sim.env import PushEnv


def resolve_paths(specs, settings) -> dict:
    planned = None
    out = {}
    for spec in specs:
        planned_name = {"straight": "straight", "s-turn": "s-turn", "left-turn": "left turn"}.get(spec)
        if planned_name is not None:  # a bare name: the planner's reference, as in experiments.thesis
            if planned is None:
                planned = thesis.planned_paths(settings)
            out[spec] = planned[planned_name]
        else:
            out[spec] = parse(spec)
    return out


@_common.clean_errors("tune_stable")
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results/tune")
    p.add_argument("--controller", default=registry.DEFAULT_CONTROLLER)
    p.add_argument("--paths", default="semicircle:3,left-turn")
    p.add_argument("--offsets", default=None, help="comma list of lateral displacements, cm (batched)")
    p.add_argument("--variant", action="append", default=[])
    p.add_argument("--set", action="append", default=None)
    args = p.parse_args(argv)
    base = thesis.SMALL_OVERRIDES if args.set is None else args.set
    variants = [v.partition("=") for v in (args.variant or ["base="])]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for name, _, spec in variants:
        extra = [s for s in spec.split(";") if s]
        settings = config_lib.override(Settings(), list(base) + extra)
        paths = resolve_paths(args.paths.split(","), settings)
        env = PushEnv(settings.scene, settings.sim)
        mpc = build_mpc(settings, args.controller)
        loop = ClosedLoop(env, mpc, settings.run.goal_tolerance, settings.run.chunk, mocap=settings.run.mocap)
        for label, path in paths.items():
            ref = Reference.from_points(path)
            max_time = default_max_time(ref, settings.mpc.speed)
            t0 = time.perf_counter()
            if args.offsets:
                offs = [float(o) for o in args.offsets.split(",")]
                logs = loop.run(ref, max_time=max_time, batch_offsets=np.array(offs) / 100.0)
            else:
                offs, logs = [0.0], loop.run(ref, max_time=max_time)
            for off, log in zip(offs, logs):
                m = score(log, path, settings.run.goal_tolerance)
                steer = np.asarray(log["command"])[:, 1]
                row = {
                    "variant": name,
                    "overrides": extra,
                    "path": label,
                    "offset_cm": off,
                    "success": m["success"],
                    "pte_cm": 100 * m["pte_m"],
                    "dfc_cm": 100 * m["dfc_m"],
                    "max_slide_cm": 100 * float(np.max(np.abs(log["slide"]))),
                    "lost": m["lost_reason"],
                    "steer_abs_mean": float(np.mean(np.abs(steer))),
                    "steer_jitter": float(np.mean(np.abs(np.diff(steer)))) if len(steer) > 1 else 0.0,
                    "wall_s": time.perf_counter() - t0,
                }
                rows.append(row)
                print(
                    f"{name:>16} {label:>14} {off:+4.0f} cm  success={row['success']!s:5}  "
                    f"PTE {row['pte_cm']:6.2f}  DFC {row['dfc_cm']:6.2f}  max|slide| {row['max_slide_cm']:6.2f} cm  "
                    f"jitter {row['steer_jitter']:.4f}  {row['lost']}  {row['wall_s']:.0f} s",
                    flush=True,
                )
        _common.write_json(out, "tune", {"base": list(base), "rows": rows}, quiet=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
