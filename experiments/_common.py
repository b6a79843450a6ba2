"""Helpers shared by the scripts of ``experiments``: error reporting, device description, timing, table
and JSON output, and the baseline models evaluated beside the learned ones."""

from __future__ import annotations

import functools
import json
import os
import platform
import statistics
import sys
import time
from datetime import date
from pathlib import Path

from pushjax import registry

# The models without fitted params evaluated beside the learned ones (the MJX oracle is the simulator itself).
BASELINES: tuple[str, ...] = registry.BASELINES


def clean_errors(name: str):
    """Decorator for a script's ``main(argv)``: a ValueError (a bad argument, path spec or ``--set``;
    ConfigError too) becomes one ``NAME: error: ...`` line on stderr and exit status 2, as the
    ``pushjax`` command does, instead of a traceback."""

    def wrap(main):
        @functools.wraps(main)
        def run(argv=None) -> int:
            try:
                return main(argv)
            except ValueError as e:
                print(f"{name}: error: {e}", file=sys.stderr)
                return 2

        return run

    return wrap


def device_info() -> dict:
    import jax

    d = jax.devices()[0]
    return {
        "backend": jax.default_backend(),
        "device": getattr(d, "device_kind", str(d)),
        "count": jax.device_count(),
        "jax": jax.__version__,
        "host": platform.processor() or platform.machine(),
        "date": date.today().isoformat(),
    }


def time_call(fn, repeats: int = 5, warmup: int = 1) -> tuple[float, float]:
    """(median, min) wall seconds of ``fn()``; ``fn`` must block until its result is ready."""
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t)
    return statistics.median(samples), min(samples)


def print_table(rows: list[dict], columns: list[str]) -> None:
    widths = {c: max([len(c)] + [len(_fmt(r.get(c))) for r in rows]) for c in columns}  # rows may be empty
    print("  ".join(c.ljust(widths[c]) for c in columns))
    print("  ".join("-" * widths[c] for c in columns))
    for r in rows:
        print("  ".join(_fmt(r.get(c)).ljust(widths[c]) for c in columns))


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}" if abs(v) < 1e4 else f"{v:,.0f}"
    return "" if v is None else str(v)


def write_json(out: str | Path, name: str, payload: dict, quiet: bool = False) -> Path:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}.json"
    path.write_text(json.dumps(payload, indent=2))
    if not quiet:
        print(f"wrote {path}")
    return path


def episode_metrics_job(job: tuple) -> dict:
    """:func:`pushjax.metrics.episode_metrics` of ``job`` (its arguments), for a worker process: this
    module imports no JAX, and the worker's JAX (the metrics import it) sees the CPU only, so it never
    takes an accelerator's memory. Not for the main process (it sets ``JAX_PLATFORMS``)."""
    os.environ["JAX_PLATFORMS"] = "cpu"
    from pushjax import metrics  # after JAX_PLATFORMS: the worker's first job imports it

    return metrics.episode_metrics(*job)


def pushing_history(n: int = 1):
    """A History of ``n`` rows as NumPy arrays, as a simulator or motion capture hands it over: the block
    0.27 m ahead of the car (centred on the bumper), the car at (-0.27, 0, 0), pushing straight at 0.5 m/s."""
    import jax
    import numpy as np

    from pushjax.models import History

    hist = History.from_arrays(
        np.tile([0.27, 0.0, 0.0], (n, 1)), np.tile([0.5, 0.0], (n - 1, 1)), np.array([-0.27, 0.0, 0.0]), size=n
    )
    return jax.tree_util.tree_map(np.asarray, hist)


def random_lstm(hidden: int = 128, history: int = 50):
    """(model, params): the benchmarks' LSTM with random weights (seed 0) and 0.02 s steps; by default
    the size of issue 5's probe, hidden 128 over a 50-row history."""
    import jax

    from pushjax.models.factory import build
    from pushjax.models.lstm import LSTMConfig

    model = build("lstm", LSTMConfig(hidden=hidden, history=history), dt=0.02)
    return model, model.init_params(jax.random.PRNGKey(0))
