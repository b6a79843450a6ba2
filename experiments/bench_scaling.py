"""Scaling over the local devices: data generation (physics steps/s) and the MPC step with its K
candidates split over devices, against one device, in one run.

    python -m experiments.bench_scaling --out results/bench          # every device count 1, 2, 4, ... N
    XLA_FLAGS=--xla_force_host_platform_device_count=4 JAX_PLATFORMS=cpu \
        python -m experiments.bench_scaling --per-device 8 --steps 200   # the code paths on a CPU

Data generation is timed with a fixed batch per device (weak scaling: efficiency = rate_n / (n
rate_1)) and with a fixed total batch (strong scaling). The MPC (stable model, MPPI) is timed with
all candidates on one device and split over all of them. Prints tables and writes bench_scaling.json.
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import numpy as np

from experiments import _common
from pushjax import config as config_lib
from pushjax.settings import Settings


def device_counts(total: int) -> list[int]:
    counts, n = [], 1
    while n < total:
        counts.append(n)
        n *= 2
    return counts + [total]


def generation_rate(settings, batch: int, devices) -> tuple[float, float]:
    """(physics steps/s, wall s) of one shard of ``batch`` episodes on ``devices`` (after a compile run)."""
    from pushjax.sim.env import PushEnv
    from pushjax.sim.generate import BatchRunner, batch_mesh
    from pushjax.sim.policies import episode_specs

    env = PushEnv(settings.scene, settings.sim)
    cfg = settings.data
    runner = BatchRunner(env, cfg.redraw_every, cfg.chunk_steps, batch_mesh(devices))
    spec = episode_specs(cfg, np.arange(batch), settings.sim.max_steps)
    runner.run(spec)  # compile
    t = time.perf_counter()
    trajs = runner.run(spec)
    wall = time.perf_counter() - t
    # Every chunk simulates the whole (padded) batch, finished episodes included: count that work.
    chunks = -(-max(t_["length"] for t_ in trajs) // cfg.chunk_steps)
    steps = chunks * cfg.chunk_steps * batch * env.substeps
    return steps / wall, wall


def mpc_latency(k: int, h: int, shard: bool, repeats: int) -> float:
    from pushjax.models import StableModel
    from pushjax.mpc import MPC, MPCConfig
    from pushjax.paths import Reference, semicircle

    cfg = MPCConfig(samples=k, horizon=h, shard_candidates=shard)
    mpc = MPC(cfg, StableModel(dt=cfg.step_dt))
    ref = Reference.from_points(semicircle(3.0))
    hist = _common.pushing_history()
    holder = {"s": mpc.init()}

    def call():
        u, holder["s"], _ = mpc.step(holder["s"], hist, ref)
        jax.block_until_ready(u)

    return _common.time_call(call, repeats=repeats, warmup=2)[0] * 1e3


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results/bench")
    p.add_argument("--per-device", type=int, default=4096, help="episodes per device (weak scaling)")
    p.add_argument("--steps", type=int, default=1500, help="physics steps per episode (sim.max_steps)")
    p.add_argument("--ks", default="65536,262144", help="MPC candidates")
    p.add_argument("--horizon", type=int, default=30)
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--set", action="append", default=[], help="settings overrides, e.g. scene.car_model=planar")
    args = p.parse_args(argv)
    info = _common.device_info()
    print(f"device: {info}")
    settings = config_lib.override(Settings(), [f"sim.max_steps={args.steps}"] + args.set)
    devices = jax.local_devices()
    gen_rows = []
    base = {}
    for mode in ("weak", "strong"):
        for n in device_counts(len(devices)):
            batch = args.per_device * (n if mode == "weak" else len(devices))
            rate, wall = generation_rate(settings, batch, devices[:n])
            base.setdefault(mode, rate / n if mode == "weak" else rate)
            ideal = base[mode] * n
            gen_rows.append(
                {
                    "scaling": mode,
                    "devices": n,
                    "batch": batch,
                    "wall_s": wall,
                    "physics_steps_per_s": rate,
                    "efficiency": rate / ideal,
                }
            )
            _common.print_table(gen_rows[-1:], list(gen_rows[-1]))
    mpc_rows = []
    for k in (int(x) for x in args.ks.split(",")):
        one = mpc_latency(k, args.horizon, False, args.repeats)
        split = mpc_latency(k, args.horizon, True, args.repeats) if len(devices) > 1 else None
        mpc_rows.append(
            {
                "K": k,
                "H": args.horizon,
                "devices": len(devices),
                "one_device_ms": one,
                "split_ms": split,
                "speedup": (one / split) if split else None,
            }
        )
        _common.print_table(mpc_rows[-1:], list(mpc_rows[-1]))
    print("\nData generation")
    _common.print_table(gen_rows, list(gen_rows[0]))
    print("\nMPC step, candidates split over the devices")
    _common.print_table(mpc_rows, list(mpc_rows[0]))
    _common.write_json(args.out, "bench_scaling", {"device": info, "generation": gen_rows, "mpc": mpc_rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
