"""Latency of one controller step: pushjax's MPC (stable and LSTM models) against jax-mppi and
pytorch-mppi on the same kinematic car model and the same tracking cost, in the same run.

    python -m experiments.bench_mpc --out results/bench      # sizes chosen by backend

Every timed call includes sampling, K rollouts of H steps, the cost and the update, and ends with the
command ready (block_until_ready / torch.cuda.synchronize). ``--observations host`` (default) hands
every controller its observation as a host array at each call, as from a simulator or motion capture,
so each call pays one host-to-device transfer; ``device`` gives each one an array already on the
device. Prints a table, writes bench_mpc.json.

The learned models here are random networks stepping 0.02 s with ``mpc.step_dt = 0.02`` (one model
step per horizon step; the LSTM has 128 units over a 50-row history), a kernel benchmark: each row
says its ``model`` and ``step_dt``. They are not the onboard loop's ``mpc_lstm``, which runs the shipped
checkpoint (200 units, 100-row history) at the default ``mpc.step_dt = 0.12`` s, six LSTM cells per
horizon step: ``experiments.bench_onboard`` times the loop's controllers as the loop builds them.
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments import _common
from pushjax import registry
from pushjax.mpc import MPC, LatticeConfig, MPCConfig
from pushjax.paths import Reference, semicircle

L, DT, SPEED = 0.2965, 0.12, 0.5
WAYPOINT = np.array([1.0, 0.3])


# Model variants: the LSTM with its history carried between calls, and without the fused kernel; the
# step's call options (a state that is not donated, the history through pinned host memory).
VARIANTS = {
    "lstm-stream": {"stream_history": True},
    "lstm-bf16": {"fused_kernel": "bf16"},
    "lstm-stream-bf16": {"stream_history": True, "fused_kernel": "bf16"},
    "lstm-stream-bf16-pinned": {"stream_history": True, "fused_kernel": "bf16", "pinned_observation": True},
    "stable-kept": {"donate_state": False},
    "stable-pinned": {"pinned_observation": True},
    "stable-xla": {"fused_kernel": "off"},  # vectorised XLA rollouts (the CPU default is the loop)
    "lstm-stream-bf16-16x4": {"stream_history": True},
    "lstm-stream-bf16-16x4-hoist": {"stream_history": True},
}
# Variants whose params carry a kernel set up here (launch options MPCConfig does not name): earlier
# launch settings, against the defaults of lstm_kernel.launch_defaults that `lstm-stream-bf16` takes.
FUSED = {
    "lstm-stream-bf16-16x4": {"precision": "bf16", "block": 16, "num_warps": 4, "hoist_controls": False},
    "lstm-stream-bf16-16x4-hoist": {"precision": "bf16", "block": 16, "num_warps": 4, "hoist_controls": True},
}


# The registry's models this benchmark builds without a simulator (VARIANTS names start with one).
TIMED = tuple(m for m in registry.MODELS if not registry.model(m).needs_env)


def _model_of(name: str) -> str | None:
    """The registry model a benchmark name times (a VARIANTS name: its prefix's), or None."""
    base = name.split("-")[0]
    return base if base in TIMED else None


def _learned(name: str) -> bool:
    """Whether the model of benchmark name ``name`` has params (then it steps at 0.02 s and its
    largest sizes are skipped); an unknown name counts as learned, as bench_model refuses it."""
    base = _model_of(name)
    return base is None or registry.model(base).learned


def bench_model(model_name: str, step_dt: float):
    """(model, params) with random weights of the size the issue names: the stable model; the LSTM
    (hidden 128, 50-row history); the GP (the default 2000 points, velocity input); the default
    Transformer (cached keys and values)."""
    from pushjax.models import common
    from pushjax.models.factory import build

    base = _model_of(model_name)
    if base is None:
        raise ValueError(f"unknown model {model_name!r}")
    if not registry.model(base).learned:  # the stable model: no params
        return build(base, dt=step_dt), None
    key = jax.random.PRNGKey(0)
    if base == "lstm":
        return _common.random_lstm()
    if base == "gp":
        model = build("gp", dt=0.02)
        m, d = model.config.points, 8 if model.config.velocity_input else 5
        k1, k2 = jax.random.split(key)
        return model, {
            "norm": common.identity_stats(),
            "x": jax.random.normal(k1, (m, d)),
            "alpha": 1e-3 * jax.random.normal(k2, (3, m)),
            "log_ls": jnp.zeros((3, d)),
            "log_sf2": jnp.zeros(3),
            "log_sn2": jnp.full(3, -4.0),
        }
    model = build(base, dt=0.02)  # the Transformer (a network of the default config)
    return model, model.init_params(key)


def _describe(model) -> str:
    """What a row's model is: ``lstm random h128/hist50 dt0.02``, ``stable dt0.12``, ..."""
    cfg = getattr(model, "config", None)
    if model.name == "lstm":
        return f"lstm random h{cfg.hidden}/hist{cfg.history} dt{model.dt:g}"
    return f"{model.name}{' random' if model.name in ('gp', 'transformer') else ''} dt{model.dt:g}"


def ours(model_name: str, k: int, h: int, repeats: int, scheme: str = "mppi", on_device: bool = False) -> dict:
    """pushjax's step; ``scheme="lattice"``: the original 9 x 3 library (729 sequences + warm start
    + stop), whatever ``k``. ``model_name``: stable, lstm or one of VARIANTS. ``on_device``: the
    history is already on the device (else NumPy arrays at each call)."""
    blocks = 3 if h % 3 == 0 else 2  # 9 levels ** 3 blocks, or 27 ** 2 (both 729 sequences)
    cfg = MPCConfig(
        scheme=scheme,
        samples=k,
        horizon=h,
        step_dt=0.02 if _learned(model_name) else DT,
        control_dt=0.02,
        lattice=LatticeConfig(steer_levels=9 if blocks == 3 else 27, blocks=blocks),
        **VARIANTS.get(model_name, {}),
    )
    model, params = bench_model(model_name, cfg.step_dt)
    if model_name in FUSED:
        params = model.fused_params(params, **FUSED[model_name])
    n = max(1, model.history_size)
    mpc = MPC(cfg, model, params)
    ref = Reference.from_points(semicircle(3.0))
    # Observations arrive from the host as NumPy arrays, as from a simulator or motion capture.
    hist = _common.pushing_history(n)
    if on_device:
        hist = jax.device_put(hist)
    state = mpc.init(history=hist)
    t = time.perf_counter()
    u, state, _ = mpc.step(state, hist, ref)  # the step consumes the state it is given: chain the new one
    jax.block_until_ready(u)
    compile_s = time.perf_counter() - t
    holder = {"s": state}

    def call():
        u, holder["s"], _ = mpc.step(holder["s"], hist, ref)
        jax.block_until_ready(u)

    med, best = _common.time_call(call, repeats=repeats, warmup=2)
    return {
        "impl": f"pushjax-{model_name}" + ("-lattice" if scheme == "lattice" else ""),
        "model": _describe(model),
        "step_dt": cfg.step_dt,
        "K": mpc.num_candidates,
        "H": h,
        "compile_s": round(compile_s, 2),
        "ms": med * 1e3,
        "best_ms": best * 1e3,
    }


PEER_NEEDS = {
    "jax-mppi": "pip install jax-mppi; it needs Python 3.12 or newer",
    "pytorch-mppi": "pip install pytorch-mppi (and torch)",
}


def jax_mppi_peer(k: int, h: int, repeats: int, on_device: bool = False) -> dict | None:
    try:
        from jax_mppi import mppi
    except ImportError:
        return None
    wp = jnp.asarray(WAYPOINT)

    def dynamics(x, u):
        v, d = u[0], u[1]
        return jnp.stack([x[0] + v * jnp.cos(x[2]) * DT, x[1] + v * jnp.sin(x[2]) * DT, x[2] + v / L * jnp.tan(d) * DT])

    def running_cost(x, u):
        return jnp.abs(x[0] - wp[0]) + jnp.abs(x[1] - wp[1])

    config, state = mppi.create(
        nx=3,
        nu=2,
        noise_sigma=jnp.diag(jnp.array([1e-4, 0.12**2])),
        num_samples=k,
        horizon=h,
        lambda_=0.05,
        u_min=jnp.array([0.0, -0.38]),
        u_max=jnp.array([1.0, 0.38]),
    )
    command = jax.jit(lambda s, x: mppi.command(config, s, x, dynamics=dynamics, running_cost=running_cost))
    x0 = jnp.zeros(3) if on_device else np.zeros(3, np.float32)
    t = time.perf_counter()
    jax.block_until_ready(command(state, x0)[0])
    compile_s = time.perf_counter() - t
    holder = {"s": state}

    def call():
        u, holder["s"] = command(holder["s"], x0)
        jax.block_until_ready(u)

    med, best = _common.time_call(call, repeats=repeats, warmup=2)
    return {
        "impl": "jax-mppi",
        "K": k,
        "H": h,
        "compile_s": round(compile_s, 2),
        "ms": med * 1e3,
        "best_ms": best * 1e3,
    }


def torch_mppi_peer(k: int, h: int, repeats: int, on_device: bool = False) -> dict | None:
    try:
        import torch
        from pytorch_mppi import MPPI
    except ImportError:
        return None
    dev = "cuda" if torch.cuda.is_available() else "cpu"
    wp = torch.tensor(WAYPOINT, device=dev, dtype=torch.float32)

    def dynamics(x, u):
        v, d = u[:, 0], u[:, 1]
        return torch.stack(
            [
                x[:, 0] + v * torch.cos(x[:, 2]) * DT,
                x[:, 1] + v * torch.sin(x[:, 2]) * DT,
                x[:, 2] + v / L * torch.tan(d) * DT,
            ],
            dim=1,
        )

    def running_cost(x, u):
        return (x[:, 0] - wp[0]).abs() + (x[:, 1] - wp[1]).abs()

    ctrl = MPPI(
        dynamics,
        running_cost,
        3,
        torch.diag(torch.tensor([1e-4, 0.12**2])),
        num_samples=k,
        horizon=h,
        lambda_=0.05,
        device=dev,
        u_min=torch.tensor([0.0, -0.38]),
        u_max=torch.tensor([1.0, 0.38]),
    )
    x0 = torch.zeros(3, device=dev if on_device else "cpu")

    def call():
        ctrl.command(x0.to(dev))
        if dev == "cuda":
            torch.cuda.synchronize()

    med, best = _common.time_call(call, repeats=repeats, warmup=2)
    return {"impl": f"pytorch-mppi ({dev})", "K": k, "H": h, "compile_s": 0.0, "ms": med * 1e3, "best_ms": best * 1e3}


def main(argv=None) -> int:
    gpu = jax.default_backend() != "cpu"
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results/bench")
    p.add_argument("--ks", default="256,1024,4096,16384,65536" if gpu else "256,729,1024")
    p.add_argument("--hs", default="12,30,100" if gpu else "12,30")
    # The fused kernel runs in Pallas' (slow) interpreter off GPUs: bf16 variants only on a GPU by default.
    p.add_argument(
        "--models",
        default="stable,lstm,lstm-stream," + ("lstm-stream-bf16," if gpu else "") + "gp,transformer",
        help=f"{', '.join(TIMED)}, {', '.join(VARIANTS)}",
    )
    p.add_argument("--peers", default="jax-mppi,pytorch-mppi")
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument(
        "--lattice", action="store_true", help="also the stable model with the original 729-sequence library"
    )
    p.add_argument("--lstm-max", type=int, default=4096 * 100, help="largest K x H timed for the learned models")
    p.add_argument(
        "--observations",
        choices=("host", "device"),
        default="host",
        help="where each call's observation comes from, for every controller alike",
    )
    args = p.parse_args(argv)
    info = _common.device_info()
    info["observations"] = args.observations
    on_device = args.observations == "device"
    print(f"device: {info}")
    rows = []
    skipped: dict = {}  # peer -> why it was not timed

    def record(r):
        """Keeps, prints and writes a row at once: a run cut short keeps what it measured."""
        rows.append(r)
        _common.print_table([r], list(r))
        _common.write_json(args.out, "bench_mpc", {"device": info, "rows": rows}, quiet=True)

    for h in (int(x) for x in args.hs.split(",")):
        if args.lattice:
            record(ours("stable", 729, h, args.repeats, scheme="lattice", on_device=on_device))
        for k in (int(x) for x in args.ks.split(",")):
            for m in args.models.split(","):
                if _learned(m) and k * h > args.lstm_max:
                    continue  # the LSTM's large sizes take minutes to time; the issue asks K=4096, H=30
                record(ours(m, k, h, args.repeats, on_device=on_device))
            for peer in args.peers.split(","):
                if not peer or peer in skipped:
                    continue
                try:
                    r = {"jax-mppi": jax_mppi_peer, "pytorch-mppi": torch_mppi_peer}[peer](
                        k, h, args.repeats, on_device
                    )
                except Exception as e:  # noqa: BLE001  (a peer's failure must not hide the other numbers)
                    print(f"{peer} K={k} H={h} failed: {type(e).__name__}: {e}")
                    r = None
                    continue
                if r is None:  # not importable here: said once, and kept in the JSON
                    skipped[peer] = PEER_NEEDS[peer]
                    print(f"{peer}: skipped, not importable ({PEER_NEEDS[peer]})")
                else:
                    record(r)
    print("\nController step latency (ms, median)")
    _common.print_table(rows, ["impl", "model", "step_dt", "K", "H", "compile_s", "ms", "best_ms"])
    _common.write_json(args.out, "bench_mpc", {"device": info, "rows": rows, "skipped_peers": skipped})
    return 0


if __name__ == "__main__":
    sys.exit(main())
