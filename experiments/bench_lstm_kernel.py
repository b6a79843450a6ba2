"""The fused LSTM rollout kernel against the XLA rollout: time and difference, per launch setup.

    python -m experiments.bench_lstm_kernel --out results/bench      # on a GPU

For each LSTM size (hidden 128 with a 50-row history as in issue 5's probe, and the shipped model's
200) and K x H, it times the K rollouts alone (``MPC.rollouts``: car arcs, model, world poses) with
the XLA program and with the kernel at each precision, candidates per program, warp count and
placement of the control encoder (in the kernel, or hoisted before it) and hidden units per product, and
reports the largest block-position difference to the float32 XLA result. Prints a table (ms,
medians) and writes bench_lstm_kernel.json. On a CPU the kernel runs in Pallas' interpreter: use
``--quick`` there (correctness only; the times mean nothing).

``--trained DATA_DIR`` measures accuracy instead: the trained (default: shipped) LSTM's held-out
open-loop rollouts through XLA and through the kernel at each precision, against the recorded block.
The interpreter computes the kernel's products with the same bf16 inputs and float32 sums, so this
runs on a CPU too.
"""

from __future__ import annotations

import argparse
import itertools
import sys

import jax
import jax.numpy as jnp
import numpy as np

from experiments import _common
from pushjax.models.lstm import LSTMCarry
from pushjax.mpc import MPC, MPCConfig


def case(hidden: int, k: int, h: int, setups, repeats: int) -> list[dict]:
    model, params = _common.random_lstm(hidden)
    rng = np.random.default_rng(0)
    carry = LSTMCarry(
        c=jnp.asarray(rng.normal(size=hidden) * 0.3, jnp.float32),
        h=jnp.asarray(rng.normal(size=hidden) * 0.3, jnp.float32),
        block_rel=jnp.asarray([0.27, 0.0, 0.0], jnp.float32),
        car=jnp.zeros(3),
    )
    controls = jnp.asarray(np.stack([rng.uniform(0.3, 0.7, (k, h)), rng.uniform(-0.38, 0.38, (k, h))], -1), jnp.float32)
    mpc = MPC(MPCConfig(samples=k, horizon=h, step_dt=0.02, fused_kernel="off"), model, params)
    car = jnp.asarray([0.1, -0.2, 0.3], jnp.float32)
    fn = jax.jit(lambda p, c, u: mpc.rollouts(p, c, car, u)[1])
    ref = np.asarray(fn(params, carry, controls))
    rows = []

    def timed(label, p, **extra):
        out = jax.block_until_ready(fn(p, carry, controls))
        ms = (
            _common.time_call(lambda: jax.block_until_ready(fn(p, carry, controls)), repeats=repeats, warmup=3)[0] * 1e3
        )
        diff = float(np.max(np.linalg.norm(np.asarray(out)[..., :2] - ref[..., :2], axis=-1)))
        rows.append({"hidden": hidden, "K": k, "H": h, "impl": label, **extra, "ms": ms, "max_diff_m": diff})
        _common.print_table(rows[-1:], list(rows[-1]))

    timed("xla", params, precision="f32")
    for precision, block, warps, hoist, chunk in setups:
        chunk = chunk or None  # 0: the launch default (the whole padded width)
        try:
            p = model.fused_params(params, precision, block=block, num_warps=warps, hoist_controls=hoist, chunk=chunk)
            timed("fused", p, precision=precision, block=block, warps=warps, hoist=hoist, chunk=p["fused"].chunk)
        except Exception as e:  # noqa: BLE001  (a launch setup Triton refuses must not hide the others)
            print(
                f"fused {precision} block={block} warps={warps} hoist={hoist} chunk={chunk} failed: "
                f"{type(e).__name__}: {str(e)[:300]}"
            )
    return rows


def trained_errors(model_dir, data_dir, precisions, starts: int, steps: int, seed: int = 0) -> list[dict]:
    """Held-out error of a trained LSTM's open-loop rollouts through XLA and through the kernel at
    each precision: ``starts`` random rows of the test split, ``steps`` recorded controls each.
    Returns rows with the mean and final block-position error (cm) against the recorded block, and
    the mean gap (cm) to the XLA rollout."""
    from pushjax import data as data_lib
    from pushjax.controllers import load_learned
    from pushjax.models import evaluate

    model, params = load_learned("lstm", model_dir)
    trajs = [t for t in data_lib.load(data_dir).split("test") if len(t.control) > steps]
    rng = np.random.default_rng(seed)
    picks = [(i, int(rng.integers(0, len(trajs[i].control) - steps))) for i in rng.integers(0, len(trajs), starts)]
    hist = evaluate.batch_history(trajs, np.asarray(picks), model.history_size)
    controls = jnp.asarray(np.stack([trajs[i].control[t : t + steps] for i, t in picks]), jnp.float32)
    true = np.stack([trajs[i].block_rel[t + 1 : t + 1 + steps, :2] for i, t in picks])

    def rollouts(p):
        def one(history, u):
            carry = model.init(p, history)
            return model.rollout_batch(p, carry, history.car, u[None])[1][0]

        return np.asarray(jax.jit(jax.vmap(one))(hist, controls))

    ref = rollouts(params)
    rows = []
    for label, p in [("xla", params)] + [(f"fused {q}", model.fused_params(params, q)) for q in precisions]:
        rel = ref if label == "xla" else rollouts(p)
        err = np.linalg.norm(rel[..., :2] - true, axis=-1) * 100
        gap = np.linalg.norm(rel[..., :2] - ref[..., :2], axis=-1) * 100
        rows.append(
            {
                "impl": label,
                "starts": starts,
                "steps": steps,
                "mean_err_cm": float(err.mean()),
                "final_err_cm": float(err[:, -1].mean()),
                "mean_gap_to_xla_cm": float(gap.mean()),
                "max_gap_to_xla_cm": float(gap.max()),
            }
        )
        _common.print_table(rows[-1:], list(rows[-1]))
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results/bench")
    p.add_argument(
        "--sizes", default="128:4096x30,200:4096x30,128:16384x30,128:1024x100", help="hidden:KxH, comma separated"
    )
    p.add_argument("--precisions", default="tf32,bf16,ieee")
    p.add_argument("--blocks", default="16,32,64")
    p.add_argument("--warps", default="4,8")
    p.add_argument("--hoist", default="0,1", help="control encoder in the kernel (0) or hoisted before it (1)")
    p.add_argument(
        "--chunks",
        default="0",
        help="hidden units per product (0: the default, the whole width; wider than "
        "the padded width is skipped with a message)",
    )
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--quick", action="store_true", help="one small size and setup (CPU correctness check)")
    p.add_argument(
        "--trained",
        default=None,
        metavar="DATA_DIR",
        help="instead: held-out rollout errors of a trained LSTM on DATA_DIR's test split, per precision",
    )
    p.add_argument("--model-dir", default=None, help="with --trained: the LSTM checkpoint (default: the shipped one)")
    p.add_argument("--starts", type=int, default=64, help="with --trained: rollouts")
    p.add_argument("--steps", type=int, default=25, help="with --trained: controls per rollout")
    args = p.parse_args(argv)
    if args.trained:
        rows = trained_errors(args.model_dir, args.trained, args.precisions.split(","), args.starts, args.steps)
        print(f"\nTrained LSTM, held-out {args.steps}-step rollouts (cm)")
        _common.print_table(rows, list(rows[0]))
        _common.write_json(args.out, "lstm_kernel_errors", {"device": _common.device_info(), "rows": rows})
        return 0
    if args.quick:
        args.sizes, args.precisions, args.blocks, args.warps, args.repeats = "16:64x5", "ieee", "16", "4", 2
    setups = list(
        itertools.product(
            args.precisions.split(","),
            (int(b) for b in args.blocks.split(",")),
            (int(w) for w in args.warps.split(",")),
            (bool(int(v)) for v in args.hoist.split(",")),
            (int(c) for c in args.chunks.split(",")),
        )
    )
    info = _common.device_info()
    print(f"device: {info}")
    rows = []
    for size in args.sizes.split(","):
        hidden, kh = size.split(":")
        k, h = (int(x) for x in kh.split("x"))
        rows += case(int(hidden), k, h, setups, args.repeats)
    print("\nLSTM rollouts alone (ms, median; max_diff_m: block position against the XLA float32 rollout)")
    _common.print_table(rows, list(dict.fromkeys(c for r in rows for c in r)))
    _common.write_json(args.out, "bench_lstm_kernel", {"device": info, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
