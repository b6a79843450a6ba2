"""Where one MPC step's time goes: the call floor, the history encoding, the rollouts, the rest.

    python -m experiments.mpc_breakdown --out results/bench

For each case (model, K, H) it times, as separate jitted calls with the same arguments: an empty
call (dispatch and argument transfer only), the model's history encoding, the K rollouts, the full
step with the history arriving as NumPy arrays (as from a simulator), and the full step with the
history already on the device. Prints a table (ms, medians) and writes mpc_breakdown.json.

``--profile DIR`` also traces a few steps of each case with ``jax.profiler`` and prints, per step,
the device's busy time, the gaps between its kernels, and the kernels that take longest
(``kernel_profile`` in the JSON): what a fused kernel or fewer launches could still win.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments import _common
from pushjax.models import StableModel
from pushjax.mpc import MPC, MPCConfig
from pushjax.paths import Reference, semicircle

CASES = {  # name: (model, K, H, LSTM hidden, LSTM history, MPC settings)
    "stable-16384x100": ("stable", 16384, 100, 0, 1, {}),
    "stable-16384x100-xla": ("stable", 16384, 100, 0, 1, {"fused_kernel": "off"}),
    "stable-4096x12": ("stable", 4096, 12, 0, 1, {}),
    "stable-4096x30": ("stable", 4096, 30, 0, 1, {}),
    "stable-1024x12": ("stable", 1024, 12, 0, 1, {}),
    "stable-1024x12-xla": ("stable", 1024, 12, 0, 1, {"fused_kernel": "off"}),
    "lstm128-4096x30": ("lstm", 4096, 30, 128, 50, {}),
    "lstm128-4096x30-stream": ("lstm", 4096, 30, 128, 50, {"stream_history": True}),
    "lstm128-4096x30-stream-bf16": ("lstm", 4096, 30, 128, 50, {"stream_history": True, "fused_kernel": "bf16"}),
    "lstm128-256x12": ("lstm", 256, 12, 128, 50, {}),  # the CPU target's size
    "lstm128-256x12-stream": ("lstm", 256, 12, 128, 50, {"stream_history": True}),
    "lstm200-4096x30": ("lstm", 4096, 30, 200, 100, {}),
    "lstm200-4096x30-stream": ("lstm", 4096, 30, 200, 100, {"stream_history": True}),
}
DEFAULT_CASES = (
    "stable-16384x100",
    "stable-16384x100-xla",
    "stable-4096x12",
    "stable-1024x12",
    "stable-1024x12-xla",
    "lstm128-4096x30",
    "lstm128-4096x30-stream",
    "lstm128-4096x30-stream-bf16",
    "lstm200-4096x30-stream",
)


def build(kind: str, k: int, h: int, hidden: int, history: int, extra: dict):
    cfg = MPCConfig(
        scheme="mppi", samples=k, horizon=h, step_dt=0.12 if kind == "stable" else 0.02, control_dt=0.02, **extra
    )
    if kind == "stable":
        model, params = StableModel(dt=cfg.step_dt), None
    else:
        model, params = _common.random_lstm(hidden, history)
    return MPC(cfg, model, params), params, _common.pushing_history(max(1, model.history_size))


def measure(name: str, repeats: int, hlo_dir=None, profile_dir=None, top: int = 12) -> dict:
    kind, k, h, hidden, history, extra = CASES[name]
    mpc, params, hist = build(kind, k, h, hidden, history, extra)
    params = mpc.params  # with the fused kernel's weights where the MPC set them up
    ref = Reference.from_points(semicircle(3.0))
    state = mpc.init(history=hist)
    dev_hist = jax.device_put(hist)
    controls = jnp.tile(state.nominal[None], (k, 1, 1))
    row = {"case": name}

    empty = jax.jit(lambda p, s, hh, r: s.nominal[0] + hh.car[:2])
    encode = jax.jit(mpc.model.init)
    rollouts = jax.jit(lambda p, carry, u: mpc.rollouts(p, carry, dev_hist.car, u)[1][:, -1].sum(0))
    carry = encode(params, dev_hist)

    def timed(label, fn):
        jax.block_until_ready(fn())  # compile
        row[label] = _common.time_call(lambda fn=fn: jax.block_until_ready(fn()), repeats=repeats, warmup=3)[0] * 1e3

    timed("empty_call", lambda: empty(params, state, hist, ref))
    timed("encode", lambda: encode(params, dev_hist))
    timed("rollouts", lambda: rollouts(params, carry, controls))
    holder = {"s": state}

    def step(hh):
        u, holder["s"], _ = mpc.step(holder["s"], hh, ref)
        return u

    timed("step_host_history", lambda: step(hist))
    timed("step_device_history", lambda: step(dev_hist))
    timed("step_and_fetch", lambda: np.asarray(step(hist)))
    timed("step_and_device_get", lambda: jax.device_get(step(hist)))
    # The same program called directly: the step without its Python checks and packing.
    from pushjax.mpc import pack_history

    packed = pack_history(hist)

    def packed_call():
        u, holder["s"], _ = mpc._step_packed(params, holder["s"], packed, ref)
        return u

    timed("packed_call_only", packed_call)
    # What XLA made of the step: kernel-producing ops of the optimised program.
    text = mpc._step_packed.lower(params, holder["s"], packed, ref).compile().as_text()
    row.update(_op_counts(text))
    if hlo_dir is not None:
        (hlo_dir / f"{name}.hlo.txt").write_text(text)
        device_text = mpc._step.lower(params, holder["s"], dev_hist, ref).compile().as_text()
        (hlo_dir / f"{name}.device-history.hlo.txt").write_text(device_text)  # the program --profile traces
    if profile_dir is not None:
        prof = kernel_profile(lambda: step(dev_hist), profile_dir / name, top=top)
        row["device_busy_ms"] = prof.get("busy_us_per_step", float("nan")) / 1e3
        row["kernels"] = prof.get("kernels_per_step")
        row["kernel_profile"] = prof
        if "error" in prof:
            print(f"  --profile: {prof['error']} (device kernels are traced on a GPU only)")
        for k in prof.get("top", []):
            print(f"  {k['us_per_step']:8.1f} us  x{k['calls_per_step']:<5.3g} {k['kernel']}")
        print("  host events (nested ones overlap):")
        for k in prof.get("host_top", []):
            print(f"  {k['us_per_step']:8.1f} us  x{k['calls_per_step']:<5.3g} {k['event']}")
    return row


def kernel_profile(step, trace_dir: Path, steps: int = 20, top: int = 12) -> dict:
    """Device-side time of ``steps`` calls of ``step()`` from a profiler trace: per-step busy time
    (sum of kernel durations), span (first kernel start to last kernel end) and the top kernels."""
    from jax.profiler import ProfileData

    jax.block_until_ready(step())
    trace_dir.mkdir(parents=True, exist_ok=True)
    with jax.profiler.trace(str(trace_dir)):
        for _ in range(steps):
            jax.block_until_ready(step())
    files = sorted(trace_dir.rglob("*.xplane.pb"), key=lambda f: f.stat().st_mtime)
    if not files:
        return {"error": "no trace written"}
    data = ProfileData.from_file(str(files[-1]))
    kernels, host = [], {}
    for plane in data.planes:
        if plane.name.startswith("/host"):  # host threads: dispatch, launches, copies (nested events overlap)
            for line in plane.lines:
                for e in line.events:
                    host.setdefault(e.name, []).append(e.duration_ns)
        if not plane.name.startswith("/device:GPU"):
            continue
        for line in plane.lines:
            if line.name.startswith("Stream") or "Kernel" in line.name:  # per-stream kernel timelines
                kernels += [(e.name, e.start_ns, e.duration_ns) for e in line.events]
    if not kernels:
        return {
            "error": "no device kernels in the trace",
            "planes": {p.name: [ln.name for ln in p.lines] for p in data.planes},
        }
    start = min(k[1] for k in kernels)
    end = max(k[1] + k[2] for k in kernels)
    by_name: dict[str, list[float]] = {}
    for name, _, dur in kernels:
        by_name.setdefault(name, []).append(dur)
    ranked = sorted(by_name.items(), key=lambda kv: -sum(kv[1]))[:top]
    return {
        "steps": steps,
        "kernels_per_step": len(kernels) / steps,
        "busy_us_per_step": sum(k[2] for k in kernels) / steps / 1e3,
        "span_us_per_step": (end - start) / steps / 1e3,
        "top": [
            {"kernel": n[:90], "calls_per_step": len(d) / steps, "us_per_step": sum(d) / steps / 1e3} for n, d in ranked
        ],
        "host_top": [
            {"event": n[:90], "calls_per_step": len(d) / steps, "us_per_step": sum(d) / steps / 1e3}
            for n, d in sorted(host.items(), key=lambda kv: -sum(kv[1]))[: 3 * top]
        ],
    }


def call_ladder(repeats: int) -> dict:
    """What a jitted call costs before any work: one tiny kernel on a device array, on a NumPy array
    (one transfer), with 16 device arguments, and with 16 outputs (ms, medians)."""
    x, xs = jax.device_put(np.zeros(2, np.float32)), jax.device_put(np.zeros((16, 2), np.float32))
    args = [jax.device_put(np.full(2, i, np.float32)) for i in range(16)]
    plain = jax.jit(lambda a: a + 1.0)
    many_in = jax.jit(lambda *a: sum(a))
    many_out = jax.jit(lambda a: tuple(a[i] + 1.0 for i in range(16)))
    host = np.zeros(254, np.float32)
    cases = {
        "one_kernel": lambda: plain(x),
        "one_kernel_numpy_arg": lambda: plain(host),
        "16_args": lambda: many_in(*args),
        "16_outputs": lambda: many_out(xs),
    }
    row = {"case": "call ladder"}
    for name, fn in cases.items():
        jax.block_until_ready(fn())
        row[name] = _common.time_call(lambda fn=fn: jax.block_until_ready(fn()), repeats=repeats, warmup=3)[0] * 1e3
    return row


def fetch_floor(repeats: int) -> dict:
    """The cost of bringing a (2,) result to the host: plain device output, and an output placed in
    pinned host memory by the compiled program itself (no separate copy call)."""
    x = jax.device_put(np.zeros(2, np.float32))
    plain = jax.jit(lambda a: a + 1.0)
    row = {"case": "fetch (2,)"}
    jax.block_until_ready(plain(x))
    row["device_out_ms"] = _common.time_call(lambda: np.asarray(plain(x)), repeats=repeats, warmup=3)[0] * 1e3
    try:
        from jax.sharding import SingleDeviceSharding

        pinned = jax.jit(
            lambda a: a + 1.0, out_shardings=SingleDeviceSharding(jax.devices()[0], memory_kind="pinned_host")
        )
        np.asarray(pinned(x))
        row["pinned_host_out_ms"] = _common.time_call(lambda: np.asarray(pinned(x)), repeats=repeats, warmup=3)[0] * 1e3
    except Exception as e:  # noqa: BLE001  (not every backend offers host memory kinds)
        row["pinned_host_out_ms"] = f"unavailable: {type(e).__name__}"
    return row


def _op_counts(text: str) -> dict:
    import re

    entry = text[text.rfind("ENTRY") :]
    return {
        "fusions": len(re.findall(r"= \S+ fusion\(", entry)),
        "custom_calls": len(re.findall(r"custom-call\(", entry)),
        "while_loops": len(re.findall(r"\bwhile\(", text)),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results/bench")
    p.add_argument("--cases", default=",".join(DEFAULT_CASES), help=f"comma list of {', '.join(CASES)}")
    p.add_argument("--repeats", type=int, default=50)
    p.add_argument("--hlo", default=None, help="directory for the optimised HLO text of each step")
    p.add_argument("--profile", default=None, help="directory for profiler traces (adds device busy time)")
    p.add_argument("--top", type=int, default=12, help="with --profile: how many of the longest kernels to list")
    args = p.parse_args(argv)
    hlo_dir = Path(args.hlo) if args.hlo else None
    if hlo_dir is not None:
        hlo_dir.mkdir(parents=True, exist_ok=True)
    info = _common.device_info()
    print(f"device: {info}")
    rows = []
    for name in args.cases.split(","):
        rows.append(measure(name, args.repeats, hlo_dir, Path(args.profile) if args.profile else None, args.top))
        _common.print_table(rows[-1:], [c for c in rows[-1] if c != "kernel_profile"])
    fetch = fetch_floor(args.repeats)
    _common.print_table([fetch], list(fetch))
    ladder = call_ladder(args.repeats)
    _common.print_table([ladder], list(ladder))
    print("\nMPC step breakdown (ms, median)")
    _common.print_table(rows, [c for c in rows[0] if c != "kernel_profile"])
    _common.write_json(
        args.out,
        "mpc_breakdown",
        {"device": info, "xla_flags": os.environ.get("XLA_FLAGS", ""), "rows": rows, "fetch": fetch, "ladder": ladder},
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
