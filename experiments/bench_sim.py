"""Simulator throughput: MJX environment steps per second against CPU MuJoCo on one core, the wall
time of the default 536-trajectory dataset, and wheeled-against-planar fidelity on the same controls.

    python -m experiments.bench_sim --out results/bench                 # sizes chosen by backend
    python -m experiments.bench_sim --batches 1024,4096 --no-dataset    # a quick look

Prints a table per part and writes ``bench_sim.json`` under ``--out``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from experiments import _common
from pushjax import config as config_lib
from pushjax.settings import Settings
from pushjax.sim.env import PushEnv
from pushjax.sim.scene import PhysicsConfig, SceneConfig

VARIANTS = {
    "wheeled": SceneConfig(),
    "wheeled-it1": SceneConfig(physics=PhysicsConfig(iterations=1, ls_iterations=4)),
    "planar": SceneConfig(car_model="planar"),
    "planar-it1": SceneConfig(car_model="planar", physics=PhysicsConfig(iterations=1, ls_iterations=4)),
}


def mjx_rate(scene: SceneConfig, batch: int, controls: int) -> dict:
    """Physics steps/s of ``env.step`` vmapped over ``batch`` and scanned over ``controls`` periods."""
    env = PushEnv(scene)
    key = jax.random.PRNGKey(0)
    heading = jax.random.uniform(key, (batch,), minval=-np.pi, maxval=np.pi)
    state = env.reset_batch(heading, jnp.zeros(batch), jnp.zeros(batch))
    actions = jnp.stack(
        [
            jax.random.uniform(key, (batch,), minval=0.3, maxval=1.0),
            jax.random.uniform(jax.random.PRNGKey(1), (batch,), minval=-0.3, maxval=0.3),
        ],
        -1,
    )
    step = jax.vmap(env._step, in_axes=(None, 0, 0))

    @jax.jit
    def run(model, s):
        return jax.lax.scan(lambda c, _: (step(model, c, actions), None), s, None, length=controls)[0]

    t0 = time.perf_counter()
    out = jax.block_until_ready(run(env.mjx_model, state))
    compile_s = time.perf_counter() - t0
    med, best = _common.time_call(lambda: jax.block_until_ready(run(env.mjx_model, out)), repeats=3)
    steps = batch * controls * env.substeps
    return {
        "batch": batch,
        "physics_steps": controls * env.substeps,
        "compile_s": round(compile_s, 2),
        "ms_per_call": round(med * 1e3, 2),
        "steps_per_s": steps / med,
        "best_steps_per_s": steps / best,
    }


def cpu_rate(scene: SceneConfig, steps: int) -> float:
    """CPU MuJoCo physics steps/s on one thread for the same scene, driving straight ahead."""
    env = PushEnv(scene)
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(env.reset(0.3).data.qpos)
    d.ctrl[:] = [0.05, 0.05, 0.5] if env.wheeled else [0.5, 0.0, 0.0]
    t = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(m, d)
    return steps / (time.perf_counter() - t)


def fidelity(seconds: float = 3.0) -> list[dict]:
    """Wheeled against planar car on the same controls: block pose relative to the car, car path."""
    rows = []
    n = int(seconds / 0.02)
    rng = np.random.default_rng(0)
    cases = {
        "straight": np.tile([0.5, 0.0], (n, 1)),
        "curved 0.15": np.tile([0.5, 0.15], (n, 1)),
        "random": np.repeat(
            np.column_stack([rng.uniform(0.3, 1.0, n // 20 + 1), rng.uniform(-0.3, 0.3, n // 20 + 1)]), 20, 0
        )[:n],
    }
    envs = {k: PushEnv(VARIANTS[k]) for k in ("wheeled", "planar")}
    for name, u in cases.items():
        traj = {}
        for k, env in envs.items():
            s = env.reset(0.0)
            rel, car = [], []
            for a in u:
                s = env.step(s, a)
                rel.append(np.asarray(s.obs.block_rel))
                car.append(np.asarray(s.obs.car))
            traj[k] = (np.array(rel), np.array(car))
        d_rel = np.abs(traj["wheeled"][0] - traj["planar"][0])
        rows.append(
            {
                "controls": name,
                "seconds": seconds,
                "slide_wheeled_cm": round(100 * float(traj["wheeled"][0][-1, 1]), 2),
                "slide_planar_cm": round(100 * float(traj["planar"][0][-1, 1]), 2),
                "max_rel_xy_diff_cm": round(100 * float(d_rel[:, :2].max()), 2),
                "max_rel_theta_diff_rad": round(float(d_rel[:, 2].max()), 4),
                "final_car_xy_diff_cm": round(
                    100 * float(np.linalg.norm(traj["wheeled"][1][-1, :2] - traj["planar"][1][-1, :2])), 2
                ),
            }
        )
    return rows


def dataset_time(overrides: list[str]) -> dict:
    from pushjax.sim.generate import generate

    settings = config_lib.override(Settings(), overrides)
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        summary = generate(Path(tmp) / "ds", settings, progress=False)
        cold = time.perf_counter() - t
        t = time.perf_counter()
        generate(Path(tmp) / "ds2", settings, progress=False)
        warm = time.perf_counter() - t
    return {
        "overrides": overrides,
        "trajectories": summary["trajectories"],
        "control_steps": summary["control_steps"],
        "block_path_m": summary["block_path_m"],
        "ended_by": summary["ended_by"],
        "wall_s_first": round(cold, 2),
        "wall_s_second": round(warm, 2),
        "physics_steps_per_s_second": round(summary["control_steps"] * 10 / warm, 1),
    }


def main(argv=None) -> int:
    gpu = jax.default_backend() != "cpu"
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results/bench")
    p.add_argument("--batches", default="1024,4096,16384,65536" if gpu else "64,256")
    p.add_argument("--variants", default=",".join(VARIANTS) if gpu else "wheeled,planar")
    p.add_argument("--controls", type=int, default=3, help="control periods per timed call (10 physics steps each)")
    p.add_argument("--cpu-steps", type=int, default=20000)
    p.add_argument("--no-dataset", action="store_true")
    p.add_argument(
        "--dataset-set",
        action="append",
        default=None,
        help="overrides for the dataset run (default: the 536-trajectory default, one shard on a GPU)",
    )
    p.add_argument("--no-fidelity", action="store_true")
    args = p.parse_args(argv)
    info = _common.device_info()
    print(f"device: {info}")
    rows = []
    for name in args.variants.split(","):
        cpu = cpu_rate(VARIANTS[name], args.cpu_steps)
        for b in (int(x) for x in args.batches.split(",")):
            r = {"variant": name, **mjx_rate(VARIANTS[name], b, args.controls), "cpu_mujoco_1core_steps_per_s": cpu}
            r["speedup_vs_cpu_core"] = r["steps_per_s"] / cpu
            rows.append(r)
            _common.print_table([r], list(r))
    print("\nMJX environment throughput")
    _common.print_table(
        rows,
        [
            "variant",
            "batch",
            "compile_s",
            "ms_per_call",
            "steps_per_s",
            "best_steps_per_s",
            "cpu_mujoco_1core_steps_per_s",
            "speedup_vs_cpu_core",
        ],
    )
    result = {"device": info, "throughput": rows}
    if not args.no_fidelity:
        result["fidelity"] = fidelity()
        print("\nWheeled against planar car, same controls")
        _common.print_table(result["fidelity"], list(result["fidelity"][0]))
    if not args.no_dataset:
        overrides = args.dataset_set or (
            ["data.shard_size=536"] if gpu else ["data.trajectories=16", "data.shard_size=16"]
        )
        result["dataset"] = dataset_time(overrides)
        print("\nDataset generation")
        _common.print_table(
            [result["dataset"]],
            ["trajectories", "control_steps", "wall_s_first", "wall_s_second", "physics_steps_per_s_second"],
        )
    _common.write_json(args.out, "bench_sim", result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
