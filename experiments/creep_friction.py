"""How the block's creep along the bumper depends on the two frictions, and a slip law fitted to it.

    python -m experiments.creep_friction --out results/creep_friction             # ~2 min, 2-core CPU
    python -m experiments.creep_friction --car wheeled --save results/stable_creep

Open-loop pushes in CPU MuJoCo (as :mod:`experiments.creep_study`: the car holds a steering for
``--distance`` m, its steering jittered like an MPPI command) over a grid of block-bumper and
block-ground friction, then the stable model's friction-dependent slip law
(:class:`pushjax.models.stable.StableConfig`: ``slip``, ``slip_bumper``, ``slip_ground`` around the
scene's frictions) fitted by least squares to the slide per metre of the pushes that kept the block.
Prints the pushes and the fit (and its residual), writes ``creep_friction.json``; ``--save DIR``
writes the fit as a stable model directory (``--set run.model_dir=DIR``).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import sys
from pathlib import Path
from types import SimpleNamespace

import jax
import numpy as np

from experiments import _common
from experiments.creep_study import push
from pushjax.models import checkpoint
from pushjax.models.stable import StableConfig, StableModel
from pushjax.sim.env import PushEnv
from pushjax.sim.scene import SceneConfig

FRICTIONS = (0.3, 0.55, 0.8)
STEERS = (0.05, 0.1, 0.15, 0.2)


def law_rows(steer: float, mu_b: float, mu_g: float, reference) -> np.ndarray:
    """(9,) the slip law's terms: slide per metre = rows @ (slip, slip_bumper, slip_ground)."""
    phi = -np.array([steer, steer * abs(steer), steer**3])
    return np.concatenate([phi, phi * (1 / mu_b - 1 / reference[0]), phi * (1 / mu_g - 1 / reference[1])])


@_common.clean_errors("creep_friction")
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results/creep_friction")
    p.add_argument("--car", default="planar", choices=("planar", "wheeled"))
    p.add_argument("--distance", type=float, default=3.0, help="m driven per push")
    p.add_argument("--jitter", type=float, default=0.03, help="rad, steering noise redrawn every 0.1 s")
    p.add_argument("--frictions", default=",".join(map(str, FRICTIONS)), help="levels of both frictions")
    p.add_argument("--steers", default=",".join(map(str, STEERS)), help="rad, the steering of each push")
    p.add_argument("--save", default=None, help="write the fitted law as a stable model directory here")
    args = p.parse_args(argv)
    if not args.distance > 0:
        p.error("--distance must be > 0")
    try:
        frictions = [float(v) for v in args.frictions.split(",")]
        steers = [float(v) for v in args.steers.split(",")]
    except ValueError:
        p.error("--frictions and --steers are comma lists of numbers")
    if not all(0 < m <= 5 for m in frictions) or len(set(frictions)) < 2 or len(set(steers)) < 3:
        p.error("--frictions: at least two levels in (0, 5]; --steers: at least three angles (the law's terms)")
    base = SceneConfig(car_model=args.car)
    reference = (base.friction_block_bumper, base.friction_block_ground)
    rows = []
    for mu_b, mu_g in itertools.product(frictions, frictions):
        scene = dataclasses.replace(base, friction_block_bumper=mu_b, friction_block_ground=mu_g)
        env = PushEnv(scene)
        ctrl_fn = jax.jit(lambda qpos, action, env=env: env._ctrl(SimpleNamespace(qpos=qpos), action))
        for steer in steers:
            r = push(env, ctrl_fn, steer, 0.5, args.jitter, args.distance)
            rows.append({"mu_bumper": mu_b, "mu_ground": mu_g, "steer_rad": steer, **r})
            print(
                f"  mu_b {mu_b} mu_g {mu_g} steer {steer}: {r['slide_cm_per_m']:+.2f} cm/m lost={r['lost']}", flush=True
            )
    kept = [r for r in rows if not r["lost"]]
    if len(kept) < 9:
        raise ValueError(f"only {len(kept)} of {len(rows)} pushes kept the block; the law's nine terms need 9")
    x = np.array([law_rows(r["steer_rad"], r["mu_bumper"], r["mu_ground"], reference) for r in kept])
    y = np.array([r["slide_cm_per_m"] / 100 for r in kept])
    coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    fitted = x @ coef
    for r, f in zip(kept, fitted):
        r["fit_cm_per_m"] = float(f * 100)
    _common.print_table(rows, ["mu_bumper", "mu_ground", "steer_rad", "slide_cm_per_m", "fit_cm_per_m", "lost"])
    config = StableConfig(
        slip=tuple(map(float, coef[:3])),
        slip_bumper=tuple(map(float, coef[3:6])),
        slip_ground=tuple(map(float, coef[6:])),
        slip_reference=reference,
    )
    rms = float(np.sqrt(np.mean((fitted - y) ** 2)) * 100)
    print(
        f"fit over {len(kept)} pushes (rms {rms:.3f} cm/m): slip={config.slip} slip_bumper={config.slip_bumper} "
        f"slip_ground={config.slip_ground} around {reference}"
    )
    _common.write_json(
        args.out,
        "creep_friction",
        {
            "device": _common.device_info(),
            "car": args.car,
            "rows": rows,
            "fit": dataclasses.asdict(config),
            "rms_cm_per_m": rms,
        },
    )
    if args.save:
        checkpoint.save(Path(args.save), StableModel(config=config), None, meta={"scene": {"car_model": args.car}})
        print(f"saved {args.save}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
