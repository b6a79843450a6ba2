"""The stable model's fused sample-rollout-cost kernel against XLA, per launch setup.

    python -m experiments.bench_stable_kernel --out results/bench      # on a GPU

For each K x H it times, as one jitted call each: XLA drawing the MPPI candidates, rolling them out
and scoring them (what ``mpc.fused_kernel=off`` runs), and the kernel doing all three
(``pushjax.mpc.evaluators.fused_gpu.sample_rollout_cost``) for each candidates-per-program and warp
count and loop unrolling, with the largest cost difference to XLA. Prints a table (ms, medians) and writes
bench_stable_kernel.json. Off GPUs the kernel runs in Pallas' interpreter: use ``--quick`` there
(correctness only; the times mean nothing).
"""

from __future__ import annotations

import argparse
import itertools
import sys

import jax
import jax.numpy as jnp
import numpy as np

from experiments import _common
from pushjax import noise
from pushjax.models import StableModel
from pushjax.models.base import MarkovCarry
from pushjax.mpc import MPC, MPCConfig, MPPIConfig
from pushjax.mpc.evaluators import fused_gpu


def case(k: int, h: int, setups, repeats: int) -> list[dict]:
    cfg = MPCConfig(samples=k, horizon=h, step_dt=0.12, mppi=MPPIConfig(speed_std=0.1), fused_kernel="off")
    mpc = MPC(cfg, StableModel(dt=0.12))
    car = jnp.asarray([0.1, -0.2, 0.3], jnp.float32)
    rel = jnp.asarray([0.27, 0.01, 0.02], jnp.float32)
    carry = MarkovCarry(block_rel=rel, car=car)
    nominal = jnp.tile(jnp.asarray([0.5, 0.05], jnp.float32), (h, 1))
    ref = jnp.asarray(np.stack([np.linspace(0.3, 0.3 + 0.06 * h, h), np.full(h, 0.05), np.zeros(h)], -1), jnp.float32)
    seed = jnp.asarray([7, 11], jnp.uint32)
    sampling, terms = mpc.scheme.sampling, mpc.cost_terms

    def xla(seed, nominal, ref):
        cands = noise.sample(nominal, (seed[0], seed[1]), k, sampling)
        _, block, rels = mpc.rollouts(None, carry, car, cands)
        return mpc.cost(block, rels, cands, ref)

    want = np.asarray(jax.jit(xla)(seed, nominal, ref))
    rows = []

    def timed(label, fn, **extra):
        out = np.asarray(jax.block_until_ready(fn(seed, nominal, ref)))
        ms = (
            _common.time_call(lambda: jax.block_until_ready(fn(seed, nominal, ref)), repeats=repeats, warmup=3)[0] * 1e3
        )
        rows.append(
            {
                "K": k,
                "H": h,
                "impl": label,
                **extra,
                "ms": ms,
                "max_rel_diff": float(np.max(np.abs(out - want) / np.maximum(np.abs(want), 1e-6))),
            }
        )
        _common.print_table(rows[-1:], list(rows[-1]))

    timed("xla", jax.jit(xla))
    for block, warps, unroll in setups:

        def fused(seed, nominal, ref, block=block, warps=warps, unroll=unroll):
            return fused_gpu.sample_rollout_cost(
                car,
                rel,
                nominal,
                (seed[0], seed[1]),
                k,
                sampling,
                ref,
                terms,
                cfg.step_dt,
                block=block,
                num_warps=warps,
                unroll=unroll,
            )[0]

        try:
            timed("fused", jax.jit(fused), block=block, warps=warps, unroll=unroll)
        except Exception as e:  # noqa: BLE001  (a launch setup Triton refuses must not hide the others)
            print(f"fused block={block} warps={warps} unroll={unroll} failed: {type(e).__name__}: {str(e)[:300]}")
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results/bench")
    p.add_argument("--sizes", default="16384x100,65536x100,4096x30,1024x12", help="KxH, comma separated")
    p.add_argument("--blocks", default="32,64,128,256")
    p.add_argument("--warps", default="1,2,4")
    p.add_argument("--unrolls", default="1,4", help="horizon steps per kernel loop iteration")
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--quick", action="store_true", help="one small size and setup (CPU correctness check)")
    args = p.parse_args(argv)
    if args.quick:
        args.sizes, args.blocks, args.warps, args.unrolls, args.repeats = "100x5", "32", "1", "2", 2
    setups = list(itertools.product(*[[int(v) for v in a.split(",")] for a in (args.blocks, args.warps, args.unrolls)]))
    info = _common.device_info()
    print(f"device: {info}")
    rows = []
    for size in args.sizes.split(","):
        k, h = (int(v) for v in size.split("x"))
        rows += case(k, h, setups, args.repeats)
    print("\nStable model: sample, roll out and score K candidates (ms, median)")
    # every row's columns, not the first row's: the XLA row has no launch setup
    _common.print_table(rows, list(dict.fromkeys(k for r in rows for k in r)))
    _common.write_json(args.out, "bench_stable_kernel", {"device": info, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
