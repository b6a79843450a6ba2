"""The fused LSTM rollout kernel against the XLA rollout: time and difference, per launch setup.

    python3 experiments/bench_lstm_kernel.py --out results/bench      # on a GPU

For each LSTM size (hidden 128 with a 50-row history as in issue 5's probe, and the shipped model's
200) and K x H, it times the K rollouts alone (``MPC.rollouts``: car arcs, model, world poses) with
the XLA program and with the kernel at each precision, candidates per program and warp count, and
reports the largest block-position difference to the float32 XLA result. Prints a table (ms,
medians) and writes bench_lstm_kernel.json. On a CPU the kernel runs in Pallas' interpreter: use
``--quick`` there (correctness only; the times mean nothing).
"""

from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax
import jax.numpy as jnp
import numpy as np

from _common import device_info, print_table, time_call, write_json
from pushjax.models.lstm import LSTMCarry, LSTMConfig
from pushjax.models.registry import build
from pushjax.mpc import MPC, MPCConfig


def case(hidden: int, k: int, h: int, setups, repeats: int) -> list[dict]:
    model = build("lstm", LSTMConfig(hidden=hidden, history=50), dt=0.02)
    params = model.init_params(jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    carry = LSTMCarry(c=jnp.asarray(rng.normal(size=hidden) * 0.3, jnp.float32),
                      h=jnp.asarray(rng.normal(size=hidden) * 0.3, jnp.float32),
                      block_rel=jnp.asarray([0.27, 0.0, 0.0], jnp.float32), car=jnp.zeros(3))
    controls = jnp.asarray(np.stack([rng.uniform(0.3, 0.7, (k, h)), rng.uniform(-0.38, 0.38, (k, h))], -1),
                           jnp.float32)
    mpc = MPC(MPCConfig(samples=k, horizon=h, step_dt=0.02, fused_kernel="off"), model, params)
    car = jnp.asarray([0.1, -0.2, 0.3], jnp.float32)
    fn = jax.jit(lambda p, c, u: mpc.rollouts(p, c, car, u)[1])
    ref = np.asarray(fn(params, carry, controls))
    rows = []

    def timed(label, p, **extra):
        out = jax.block_until_ready(fn(p, carry, controls))
        ms = time_call(lambda: jax.block_until_ready(fn(p, carry, controls)), repeats=repeats, warmup=3)[0] * 1e3
        diff = float(np.max(np.linalg.norm(np.asarray(out)[..., :2] - ref[..., :2], axis=-1)))
        rows.append({"hidden": hidden, "K": k, "H": h, "impl": label, **extra, "ms": ms, "max_diff_m": diff})
        print_table(rows[-1:], list(rows[-1]))

    timed("xla", params, precision="f32")
    for precision, block, warps in setups:
        try:
            p = model.fused_params(params, precision, block=block, num_warps=warps)
            timed("fused", p, precision=precision, block=block, warps=warps)
        except Exception as e:  # a launch setup Triton refuses must not hide the others
            print(f"fused {precision} block={block} warps={warps} failed: {type(e).__name__}: {str(e)[:300]}")
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results/bench")
    p.add_argument("--sizes", default="128:4096x30,200:4096x30,128:16384x30,128:1024x100",
                   help="hidden:KxH, comma separated")
    p.add_argument("--precisions", default="tf32,bf16,ieee")
    p.add_argument("--blocks", default="16,32,64")
    p.add_argument("--warps", default="4,8")
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--quick", action="store_true", help="one small size and setup (CPU correctness check)")
    args = p.parse_args(argv)
    if args.quick:
        args.sizes, args.precisions, args.blocks, args.warps, args.repeats = "16:64x5", "ieee", "16", "4", 2
    setups = list(itertools.product(args.precisions.split(","), (int(b) for b in args.blocks.split(",")),
                                    (int(w) for w in args.warps.split(","))))
    info = device_info()
    print(f"device: {info}")
    rows = []
    for size in args.sizes.split(","):
        hidden, kh = size.split(":")
        k, h = (int(x) for x in kh.split("x"))
        rows += case(int(hidden), k, h, setups, args.repeats)
    print("\nLSTM rollouts alone (ms, median; max_diff_m: block position against the XLA float32 rollout)")
    print_table(rows, list(dict.fromkeys(c for r in rows for c in r)))
    write_json(args.out, "bench_lstm_kernel", {"device": info, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
