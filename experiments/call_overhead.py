"""What one MPC step costs beyond its kernels: the state's buffers, the observation's transfer.

    python -m experiments.call_overhead --out results/bench

Each case (model, K, H as in ``experiments.mpc_breakdown``) runs the same jitted step program in a chain of
calls (each call takes the previous call's state), varying two things:

* the state: passed as usual (the outputs are new buffers, so XLA's command buffer is re-pointed at
  every call) or donated (the outputs reuse the inputs' buffers);
* the observation (the packed history): already on the device (the same buffer each call), a NumPy
  array (one host-to-device transfer per call), ``jax.device_put`` first, or placed in pinned host
  memory and copied to the device inside the program.

A transfer ladder times a tiny jitted call with each of those argument kinds. Prints tables (ms,
medians) and writes call_overhead.json.
"""

from __future__ import annotations

import argparse
import os
import sys

import jax
import numpy as np

from experiments import _common
from experiments.mpc_breakdown import CASES, build
from pushjax.mpc import pack_history, pinned_host_shardings
from pushjax.paths import Reference, semicircle

DEFAULT_CASES = ("stable-4096x30", "stable-1024x12", "lstm128-4096x30-stream-bf16")


def transfer_ladder(repeats: int, size: int = 254) -> dict:
    """A tiny jitted call (ms) whose argument is: a device array, a NumPy array, ``device_put`` of
    one, and one put in pinned host memory and moved to the device inside the program."""
    on_dev, on_host = pinned_host_shardings() or (None, None)
    x = np.zeros(size, np.float32)
    plain = jax.jit(lambda a: a[:2] + 1.0)
    cases = {
        "device_array": lambda: plain(dev_x),
        "numpy": lambda: plain(x),
        "device_put_numpy": lambda: plain(jax.device_put(x)),
    }
    dev_x = jax.device_put(x)
    if on_host is not None:
        from_host = jax.jit(lambda a: jax.device_put(a, on_dev)[:2] + 1.0)
        cases["pinned_host_numpy"] = lambda: from_host(jax.device_put(x, on_host))
    row = {"case": f"transfer ({size},)"}
    for name, fn in cases.items():
        try:
            jax.block_until_ready(fn())
            row[name] = _common.time_call(lambda fn=fn: jax.block_until_ready(fn()), repeats=repeats, warmup=3)[0] * 1e3
        except Exception as e:  # noqa: BLE001  (a backend without host memory kinds)
            row[name] = f"failed: {type(e).__name__}"
    return row


def measure(name: str, repeats: int) -> dict:
    """Chained-call medians (ms) of the case's step program for each state / observation variant."""
    mpc, params, hist = build(*CASES[name])
    params = mpc.params
    ref = Reference.from_points(semicircle(3.0))
    packed = pack_history(hist)
    dev_packed = jax.device_put(packed)
    on_dev, on_host = pinned_host_shardings() or (None, None)
    impl = mpc._step_packed_impl
    programs = {"plain": jax.jit(impl), "donated": jax.jit(impl, donate_argnums=(1,))}
    if on_host is not None:
        moved = lambda p, s, x, r: impl(p, s, jax.device_put(x, on_dev), r)
        programs["donated_pinned"] = jax.jit(moved, donate_argnums=(1,))
    observations = {"device": lambda: dev_packed, "numpy": lambda: packed, "device_put": lambda: jax.device_put(packed)}
    if on_host is not None:
        observations["pinned_host"] = lambda: jax.device_put(packed, on_host)
    row = {"case": name}
    for prog_name, prog in programs.items():
        for obs_name, obs in observations.items():
            if (prog_name == "donated_pinned") != (obs_name == "pinned_host"):
                continue
            holder = {"s": jax.tree_util.tree_map(jax.numpy.copy, mpc.init(history=hist))}

            def call(holder=holder, prog=prog, obs=obs):
                u, holder["s"], _ = prog(params, holder["s"], obs(), ref)
                return jax.block_until_ready(u)

            label = f"{prog_name}/{obs_name}"
            try:
                call()
                row[label] = _common.time_call(call, repeats=repeats, warmup=3)[0] * 1e3
            except Exception as e:  # noqa: BLE001  (a backend that refuses one call option must not hide the others)
                row[label] = f"failed: {type(e).__name__}: {str(e)[:80]}"
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results/bench")
    p.add_argument("--cases", default=",".join(DEFAULT_CASES), help=f"comma list of {', '.join(CASES)}")
    p.add_argument("--repeats", type=int, default=50)
    args = p.parse_args(argv)
    info = _common.device_info()
    print(f"device: {info}")
    ladder = [transfer_ladder(args.repeats, n) for n in (9, 254)]
    _common.print_table(ladder, list(ladder[0]))
    rows = []
    for name in args.cases.split(","):
        rows.append(measure(name, args.repeats))
        _common.print_table(rows[-1:], list(rows[-1]))
    _common.write_json(
        args.out,
        "call_overhead",
        {"device": info, "xla_flags": os.environ.get("XLA_FLAGS", ""), "ladder": ladder, "rows": rows},
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
