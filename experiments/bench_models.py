"""Benchmark of the learned pushing models: training wall time, throughput, prediction errors.

For each model (LSTM, GP, Transformer) it trains on the train split of ``--data``, evaluates on the
test split (single-step, 0.5 m and 4 m windows, whole trajectories of >= 4 m; the table shows the
thesis' multi-step error, averaged along each rollout; definitions in ``pushjax.models.evaluate``)
together with the stable and constant-velocity baselines, and times a batched MPC-style rollout
(K candidates x H steps). Prints a table and writes ``bench_models.json`` (+ loss curves and rollout
plots) under ``--out``.

    python -m experiments.bench_models --data data/full --out results/bench_models          # one GPU, minutes/model
    python -m experiments.bench_models --data data/small --out results/bench_models_cpu --small  # CPU
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from experiments import _common
from pushjax import registry


def rollout_timing(model, params, k: int, h: int) -> dict:
    """Median wall time (ms) of one jitted ``vmap(rollout_world)`` over ``k`` candidates of ``h`` steps."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from pushjax.models.base import History

    n = max(model.history_size, 1)
    rel = np.tile(np.array([[0.27, 0.0, 0.0]], np.float32), (n, 1))
    hist = History.from_arrays(rel, np.tile([[0.5, 0.0]], (n - 1, 1)), np.zeros(3), size=n)
    controls = jnp.asarray(np.random.default_rng(0).uniform([0.3, -0.3], [1.0, 0.3], (k, h, 2)), jnp.float32)

    @jax.jit
    def plan(params, hist, controls):
        carry = model.init(params, hist)
        return jax.vmap(model.rollout_world, (None, None, None, 0))(params, carry, hist.car, controls)

    t = time.perf_counter()
    jax.block_until_ready(plan(params, hist, controls))
    compile_s = time.perf_counter() - t
    med, best = _common.time_call(lambda: jax.block_until_ready(plan(params, hist, controls)), repeats=10)
    return {"K": k, "H": h, "compile_s": compile_s, "median_ms": med * 1e3, "min_ms": best * 1e3}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, metavar="DIR", help="dataset from `pushjax generate`")
    p.add_argument("--out", default="results/bench_models", metavar="DIR")
    p.add_argument("--models", nargs="+", default=list(registry.LEARNED))
    p.add_argument("--small", action="store_true", help="small models, few steps (CPU)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="config override (repeatable)")
    p.add_argument("--distances", type=float, nargs="+", default=None, help="default: 0.5 4.0 (--small: 0.5 2.0)")
    p.add_argument("--samples", type=int, default=None, help="single-step samples (default 5000; --small 1000)")
    p.add_argument(
        "--starts", type=int, default=None, help="rollout starts per test trajectory (default 10; --small 6)"
    )
    p.add_argument("--rollout-k", type=int, default=None, help="candidates in the timing (default 1024; --small 64)")
    p.add_argument("--rollout-h", type=int, default=12, help="horizon in the timing (thesis MPC: 12)")
    p.add_argument("--fresh", action="store_true", help="retrain even if --out holds a finished model")
    args = p.parse_args(argv)

    from pushjax import config as config_lib
    from pushjax import train as train_lib
    from pushjax.models import checkpoint
    from pushjax.models.evaluate import evaluate_dir
    from pushjax.settings import Settings

    distances = tuple(args.distances or ((0.5, 2.0) if args.small else (0.5, 4.0)))
    full_min = (max(distances),)  # whole test trajectories at least that long (thesis Table 5.2)
    samples = args.samples or (1000 if args.small else 5000)
    starts = args.starts or (6 if args.small else 10)
    k = args.rollout_k or (64 if args.small else 1024)
    out = Path(args.out)
    rows, base_rows, payload = (
        [],
        [],
        {
            "device": _common.device_info(),
            "data": args.data,
            "small": args.small,
            "distances_m": list(distances),
            "models": {},
        },
    )
    baselines_done = False
    for name in args.models:
        overrides = (train_lib.small_overrides(name) if args.small else []) + args.set
        settings = config_lib.override(Settings(), overrides)
        mdir = out / name
        summary = train_lib.train(name, args.data, mdir, settings, resume=not args.fresh, progress=True)
        report = evaluate_dir(
            mdir,
            args.data,
            distances,
            samples,
            starts,
            baselines=() if baselines_done else _common.BASELINES,
            plot=mdir / "rollouts.png",
            full_min=full_min,
        )
        model, params, _ = checkpoint.load(mdir)
        timing = rollout_timing(model, params, k, args.rollout_h)
        payload["models"][name] = {
            "train": summary,
            "errors": report["models"][name],
            "rollout": timing,
            "config": config_lib.to_dict(getattr(settings.model, name)),
        }
        for base, r in report["models"].items():
            if base != name:
                payload["models"][base] = {"errors": r}
                base_rows.append(_row(base, r, None, None))
        baselines_done = True
        rows.append(_row(name, report["models"][name], summary, timing))
    cols = (
        ["model", "train_s", "step_ms", "samples_per_s", "single_cm"]
        + [f"{d:g}m_cm" for d in distances]
        + [f"{full_min[0]:g}+m_cm", "rollout_ms"]
    )
    _common.print_table(rows + base_rows, cols)
    _common.write_json(out, "bench_models", payload)
    return 0


def _row(name, r, summary, timing) -> dict:
    row = {"model": name, "single_cm": r["single_step_cm"]}
    for d, m in r["multi_step"].items():
        row[f"{d}m_cm"] = m["mean_cm"]  # thesis: error averaged along the rollout
    if summary is not None:
        row["train_s"] = summary["wall_s"]
        row["step_ms"] = summary.get("step_ms")
        row["samples_per_s"] = summary["samples_per_s"]
    if timing is not None:
        row["rollout_ms"] = timing["median_ms"]
    return row


if __name__ == "__main__":
    sys.exit(main())
