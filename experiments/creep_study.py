"""Why the block creeps along the bumper: open-loop pushes in CPU MuJoCo, no controller involved.

    python -m experiments.creep_study --out results/creep            # ~1 min on a 2-core CPU
    python -m experiments.creep_study --car wheeled --distance 3

Every closed-loop run on a turn shows the block sliding steadily toward the outside of the turn, at
steering angles that the limit-surface mechanics (``pushjax.mechanics.stable_push_set``) calls stable,
i.e. where a rigid Coulomb contact would stick. This script separates the simulator from the
controller: the car holds one (speed, steering) command, optionally with Gaussian steering jitter
redrawn every control period (what an MPPI command looks like), for ``--distance`` m, and we measure
the block's slide along the bumper per metre driven. Rows vary the command and the contact settings
(``noslip`` is CPU MuJoCo's no-slip pass, which MJX lacks).

Prints a table and writes ``creep.json``: per row the slide per metre (cm/m; negative = toward the
car's right), the final slide (cm), whether the block was lost, and whether the steering lies inside
the mechanics' stable set for the block's final offset.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from types import SimpleNamespace

import jax
import mujoco
import numpy as np

from experiments import _common
from pushjax import mechanics, se2
from pushjax.sim.env import PushEnv
from pushjax.sim.scene import SceneConfig

COMMANDS = [  # (steer rad, speed m/s, steering jitter rad)
    (0.0, 0.5, 0.0),
    (0.05, 0.5, 0.0),
    (0.1, 0.5, 0.0),
    (0.15, 0.5, 0.0),
    (0.2, 0.5, 0.0),
    (0.1, 0.25, 0.0),
    (0.1, 1.0, 0.0),
    (0.1, 0.5, 0.03),
    (0.1, 0.5, 0.06),
]
CONTACT_VARIANTS = {  # name -> (scene changes, physics changes, noslip iterations)
    "default": ({}, {}, 0),
    "noslip 10": ({}, {}, 10),
    "bumper mu 1.0": ({"friction_block_bumper": 1.0}, {}, 0),
    "ground mu 0.25": ({"friction_block_ground": 0.25}, {}, 0),
    "timestep 0.5 ms": ({}, {"timestep": 0.0005}, 0),
    "solver 50 iterations": ({}, {"iterations": 50, "ls_iterations": 50}, 0),
    # The original work's impratio: with our 4 solver iterations CPU MuJoCo does not converge (the block
    # slips even on a straight push); 50 iterations do.
    "impratio 5": ({}, {"impratio": 5.0}, 0),
    "impratio 5 + 50 iterations": ({}, {"impratio": 5.0, "iterations": 50, "ls_iterations": 50}, 0),
}


def push(
    env: PushEnv,
    ctrl_fn,
    steer: float,
    speed: float,
    jitter: float,
    distance: float,
    noslip: int = 0,
    control_dt: float = 0.1,
    seed: int = 0,
) -> dict:
    """Holds the command for ``distance`` m (steering redrawn every ``control_dt`` s when jittered)."""
    model = mujoco.MjModel.from_xml_string(env.xml)
    model.opt.noslip_iterations = noslip
    data = mujoco.MjData(model)
    data.qpos[:] = np.asarray(env.initial_qpos(0.0, 0.0, 0.0))
    mujoco.mj_forward(model, data)
    rng = np.random.default_rng(seed)
    per = max(1, int(round(control_dt / model.opt.timestep)))
    steps = int(round(distance / max(speed, 1e-3) / model.opt.timestep))
    half = 0.5 * env.scene.bumper_length
    lost, slides = False, []
    for i in range(steps):
        if i % per == 0:
            action = np.array([speed, steer + jitter * rng.standard_normal()], np.float32)
        data.ctrl[:] = np.asarray(ctrl_fn(data.qpos.astype(np.float32), action))
        mujoco.mj_step(model, data)
        if i % per == 0:
            rel = np.asarray(se2.relative(np.asarray(env.car_pose(data)), np.asarray(env.block_pose(data))))
            slides.append(abs(rel[1]))
            if abs(rel[1]) > half or rel[0] < env.scene.bumper_offset:
                lost = True
                break
    rel = np.asarray(se2.relative(np.asarray(env.car_pose(data)), np.asarray(env.block_pose(data))))
    # The first ~0.1 m closes the gap to the block; slip is counted over the whole distance.
    return {
        "slide_cm": float(rel[1] * 100),
        "slide_cm_per_m": float(rel[1] * 100 / distance),
        "dfc_cm": float(np.mean(slides) * 100),
        "lost": lost,
    }


def stable_steer_limit(scene: SceneConfig, offset: float) -> float:
    """Largest stable |steering| (rad) by the mechanics for a block ``offset`` m along the bumper."""
    axle_to_face = scene.car.rear_to_origin + scene.bumper_offset
    sets = mechanics.stable_push_set(
        scene.friction_block_bumper,
        scene.block_side,
        axle_to_face,
        scene.car.wheelbase,
        offset=offset,
        bumper_length=scene.bumper_length,
    )
    s = sets["stable"]
    return float(min(s["delta_max"], -s["delta_min"]))


def semicircle_steer(scene: SceneConfig, radius: float) -> float:
    """Steering (rad) that carries a centred block on a circle of ``radius`` m (a rigid, sticking push)."""
    axle_to_block = scene.car.rear_to_origin + scene.bumper_offset + 0.5 * scene.block_side
    rear_radius = np.sqrt(max(radius**2 - axle_to_block**2, 1e-9))
    return float(np.arctan(scene.car.wheelbase / rear_radius))


@_common.clean_errors("creep_study")
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results/creep")
    p.add_argument("--car", default="planar", choices=("planar", "wheeled"))
    p.add_argument("--distance", type=float, default=5.0, help="m driven per push")
    p.add_argument(
        "--semicircles",
        default="3,5,7",
        help="radii (m): open-loop pushes along the thesis' semicircles, their DFC ('' = none)",
    )
    p.add_argument(
        "--variants",
        default=",".join(CONTACT_VARIANTS),
        help="comma list of contact variants: " + ", ".join(CONTACT_VARIANTS),
    )
    args = p.parse_args(argv)
    if not args.distance > 0:
        p.error("--distance must be > 0")
    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [n for n in names if n not in CONTACT_VARIANTS]
    if unknown:
        p.error(f"unknown variants {unknown}; choose from {list(CONTACT_VARIANTS)}")
    try:  # checked before the sweep, not after it
        radii = [float(r) for r in args.semicircles.split(",") if r.strip()]
    except ValueError:
        p.error(f"--semicircles {args.semicircles!r}: a comma list of radii in m")
    if not all(math.isfinite(r) and r > 0 for r in radii):
        p.error(f"--semicircles {args.semicircles!r}: radii must be positive numbers of m")

    base = SceneConfig(car_model=args.car)
    rows = []
    for name in names:
        scene_changes, physics_changes, noslip = CONTACT_VARIANTS[name]
        scene = dataclasses.replace(base, **scene_changes, physics=dataclasses.replace(base.physics, **physics_changes))
        env = PushEnv(scene)
        ctrl_fn = jax.jit(lambda qpos, action, env=env: env._ctrl(SimpleNamespace(qpos=qpos), action))
        # Contact variants only on the plain commands; the full command grid on the default contact.
        commands = COMMANDS if name == "default" else [c for c in COMMANDS if c[2] == 0 and c[1] == 0.5]
        for steer, speed, jitter in commands:
            t = time.perf_counter()
            r = push(env, ctrl_fn, steer, speed, jitter, args.distance, noslip=noslip)
            limit = stable_steer_limit(scene, r["slide_cm"] / 100)
            rows.append(
                {
                    "contact": name,
                    "steer_rad": steer,
                    "speed_m_s": speed,
                    "jitter_rad": jitter,
                    **r,
                    "stable_limit_rad": limit,
                    "inside_stable_set": abs(steer) + 2 * jitter < limit,
                    "wall_s": time.perf_counter() - t,
                }
            )
            print(f"  {name}: steer {steer} speed {speed} jitter {jitter}: {r['slide_cm_per_m']:+.2f} cm/m", flush=True)

    semis = []
    if radii:
        env = PushEnv(base)
        ctrl_fn = jax.jit(lambda qpos, action: env._ctrl(SimpleNamespace(qpos=qpos), action))
        for radius in radii:
            steer = semicircle_steer(base, radius)
            r = push(env, ctrl_fn, steer, 0.5, 0.0, np.pi * radius)
            semis.append({"radius_m": radius, "steer_rad": steer, **r})
            print(f"  semicircle {radius} m: steer {steer:.3f} rad, DFC {r['dfc_cm']:.2f} cm", flush=True)

    if rows:  # --variants '' runs the semicircles alone
        _common.print_table(
            rows,
            [
                "contact",
                "steer_rad",
                "speed_m_s",
                "jitter_rad",
                "slide_cm_per_m",
                "slide_cm",
                "lost",
                "stable_limit_rad",
                "inside_stable_set",
            ],
        )
    if semis:
        print("\nOpen-loop constant-steering pushes along the semicircles (0.5 m/s, default contact):")
        _common.print_table(semis, ["radius_m", "steer_rad", "dfc_cm", "slide_cm", "slide_cm_per_m", "lost"])
    _common.write_json(
        args.out,
        "creep",
        {
            "device": _common.device_info(),
            "car": args.car,
            "distance_m": args.distance,
            "rows": rows,
            "semicircles": semis,
        },
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
