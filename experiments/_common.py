"""Helpers shared by the benchmark scripts: device description, timing, table and JSON output."""

from __future__ import annotations

import functools
import json
import platform
import statistics
import sys
import time
from datetime import date
from pathlib import Path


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
    return {"backend": jax.default_backend(), "device": getattr(d, "device_kind", str(d)),
            "count": jax.device_count(), "jax": jax.__version__, "host": platform.processor() or platform.machine(),
            "date": date.today().isoformat()}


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
