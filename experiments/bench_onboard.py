"""Cycle cost of the onboard MPC controllers on this machine, built exactly as the control loop builds
them, and the whole loop's deadlines and push for shipped loop configs.

    python -m experiments.bench_onboard --out results/bench_onboard
    python -m experiments.bench_onboard --controllers mpc_lstm --ks 16,64,256 --hs 4,6,12 --step-dts 0.02,0.12
    python -m experiments.bench_onboard --no-grid --loops hardware/examples/loop_mocap_lstm.json --goal 2.0,0.5
    python -m experiments.bench_onboard --no-grid --paths goal,arc:3:1 --repeats 3 \\
        --variant 'k64={"set": {"mpc.samples": 64}}' --variant 'stable={"name": "mpc_stable"}'

Grid: each controller comes from ``hardware.mpc_controller.hardware_controller(name, {"set": ...},
rate_hz)`` (the shipped LSTM checkpoint, ``mpc.command_on_host``, the MPC inline every cycle: what a
loop config with ``mpc.samples=K``, ``mpc.horizon=H``, ``mpc.step_dt=DT`` runs), and is called as
the loop calls it, on a straight push whose block moves 1 cm a call (the history fills as it does
in the loop). One call is one cycle's controller work: history, one MPC step, the command read.
``repeat`` is the model steps per horizon step (``step_dt / model dt``: the shipped LSTM steps 0.02
s, so the default ``step_dt`` of 0.12 s rolls each candidate 6 x H cells), ``model_steps`` is K x H
x repeat per call. A setting ``fits`` a cycle when its p95 is under ``--budget-ms`` (15 ms of the
20 ms period at 50 Hz). For one controller, H and DT, larger K are skipped once a K's median
passes ``--stop-ms``.

Loops: each config of ``--loops`` runs as ``python -m hardware.control_loop --config FILE`` would
(``hardware.control_loop.run_config``; the log goes under ``--out``). A ``sim`` source (the dry run:
the in-process simulator steps once per cycle) gets a scene written here; a ``mocap`` source with a
``udp`` sink runs against ``hardware.simulator`` (real time, mocap at 100 Hz) and ``hardware.car``
processes on loopback, as on the car. Reported: cycles, deadline misses (``overruns``), slots
skipped, controller time per cycle (p50 / p99 / max), wake-up lateness, plan age and planner
latency, the final status, and PTE / DFC of the cycle log (:func:`pushjax.metrics.score_cycle_log`).
``--paths`` pushes along the config's straight segment to its goal and / or an arc (the
controller's ``path``); ``--variant`` changes the controller (its samples, horizon, planner, or
another controller) for a comparison in one run.

Every row carries the 1-minute load average at its start and end (timings on a shared machine are
upper bounds). Prints tables, writes ``bench_onboard.json``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from experiments import _common


def _load() -> float:
    return round(os.getloadavg()[0], 2)


def observations(n: int, goal=(2.0, 0.5)):
    """``n`` observations of a straight push toward ``goal``: car 0.27 m behind the block, both moving
    1 cm per call along +x, 20 ms apart (the loop's cycles), each with the command before it."""
    from hardware.controllers import Observation

    return [
        Observation(0.02 * i, (-0.27 + 0.01 * i, 0.0, 0.0), (0.01 * i, 0.0, 0.0), goal, 0.0, (0.5, 0.0))
        for i in range(n)
    ]


def time_controller(name: str, sets: dict, calls: int, rate_hz: float, warmup: int = 3) -> dict:
    """Builds ``name`` as the loop does and times ``calls`` calls after ``warmup`` (ms)."""
    from hardware.mpc_controller import hardware_controller

    start = _load()
    t = time.perf_counter()
    with warnings.catch_warnings():  # the grid's slow settings warn that they overrun: measured here
        warnings.simplefilter("ignore")
        ctrl = hardware_controller(name, {"set": sets}, rate_hz)  # compiles the step (warm-up)
    build_s = time.perf_counter() - t
    obs = observations(calls + warmup)
    ctrl.reset(obs[0])
    samples = []
    for i, o in enumerate(obs):
        t = time.perf_counter()
        ctrl(o)
        if i >= warmup:
            samples.append(time.perf_counter() - t)
    ctrl.close()
    ms = np.asarray(samples) * 1e3
    mpc = ctrl.mpc
    return {
        "controller": name,
        "K": mpc.num_candidates,
        "H": mpc.config.horizon,
        "step_dt": mpc.config.step_dt,
        "repeat": mpc.repeat,
        "model_steps": mpc.num_candidates * mpc.config.horizon * mpc.repeat,
        "stream": mpc.streaming,
        "lookahead_s": round(mpc.config.horizon * mpc.config.step_dt, 3),
        "build_s": round(build_s, 2),
        "p50_ms": float(np.percentile(ms, 50)),
        "p95_ms": float(np.percentile(ms, 95)),
        "min_ms": float(ms.min()),
        "max_ms": float(ms.max()),
        "calls": len(ms),
        "load": [start, _load()],
    }


def vary(data: dict, variant: dict) -> dict:
    """``data`` (a loop config) with its controller changed by ``variant``: one with ``name`` replaces
    the controller; otherwise its ``set`` and ``planner`` update the params' own, other keys replace."""
    data = json.loads(json.dumps(data))
    if "name" in variant:
        data["controller"] = {"name": variant["name"], "params": variant.get("params", {})}
        return data
    params = data["controller"].setdefault("params", {})
    for key, value in variant.items():
        if key in ("set", "planner") and isinstance(value, dict):
            params[key] = {**params.get(key, {}), **value}
        else:
            params[key] = value
    return data


def with_path(data: dict, spec: str, goal=None) -> dict:
    """``data`` pushing along ``spec``: ``goal`` (the straight segment to ``goal`` or the config's own)
    or ``arc:R:ANGLE`` (a left arc of radius R m turning ANGLE rad from the block's start at the origin,
    its end the goal; the controller's ``path``)."""
    data = json.loads(json.dumps(data))
    if goal is not None:
        data["goal"] = list(goal)
    if spec == "goal":
        return data
    kind, *values = spec.split(":")
    if kind != "arc" or len(values) != 2:
        raise ValueError(f"--paths: {spec!r} is not 'goal' or 'arc:R:ANGLE'")
    from pushjax.paths import arc

    pts = arc(float(values[0]), float(values[1]))[:, :2]
    data["controller"].setdefault("params", {})["path"] = np.round(pts, 4).tolist()
    data["goal"] = [float(pts[-1, 0]), float(pts[-1, 1])]
    return data


def run_loop(config: Path, out: Path, mjcf: Path, data: dict | None = None, tag: str = "") -> dict:
    """One control-loop run of ``config`` (or of ``data``, a variant of it): a ``sim`` source gets the
    scene ``mjcf``; a ``mocap`` source and ``udp`` sink run against a simulator and a car process on
    loopback (as :mod:`experiments.bench_hardware` does: the simulator keeps real time, the mocap
    stream comes at 100 Hz)."""
    from hardware.control_loop import run_config

    data = json.loads(config.read_text()) if data is None else data
    log = out / f"loop_{config.stem}{'_' + tag if tag else ''}.jsonl"
    data["log"] = {"path": str(log)}
    if data.get("source", {}).get("kind") == "sim":
        data["source"] = {**data["source"], "mjcf": str(mjcf)}
        return _score(config, data, log, lambda cfg: run_config(cfg, emit=lambda e: None))
    return _run_linked(config, data, log, mjcf, out)


def _run_linked(config: Path, data: dict, log: Path, mjcf: Path, out: Path) -> dict:
    """``data`` (a mocap / udp loop) against ``hardware.simulator`` and ``hardware.car`` processes."""
    import socket

    from hardware.control_loop import run_config
    from hardware.testing import Proc

    key_env = "PUSHJAX_BENCH_ONBOARD_KEY"
    env = {key_env: os.urandom(16).hex()}
    mocap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mocap.bind(("127.0.0.1", 0))  # bound here and handed to the loop's source: no port race
    procs = []
    try:
        sim_cfg = out / "link_sim.json"
        sim_cfg.write_text(
            json.dumps({"mjcf": str(mjcf), "mocap_port": mocap.getsockname()[1], "publish_hz": 100, "duration_s": 600})
        )
        procs.append(Proc(["-m", "hardware.simulator", "--config", str(sim_cfg)]))
        act_port = procs[0].wait_event("listening", 60)["port"]
        car_cfg = out / "link_car.json"
        car_cfg.write_text(
            json.dumps(
                {"port": 0, "key_env": key_env, "duration_s": 600, "adapter": {"kind": "sim_link", "port": act_port}}
            )
        )
        procs.append(Proc(["-m", "hardware.car", "--config", str(car_cfg)], env=env))
        car_port = procs[1].wait_event("listening", 60)["port"]
        os.environ[key_env] = env[key_env]
        # the loop's source owns the socket from here (and closes it)
        data["source"] = {k: v for k, v in data["source"].items() if k not in ("bind", "port")} | {"fd": mocap.detach()}
        data["sink"] = {**data["sink"], "host": "127.0.0.1", "port": car_port, "key_env": key_env}
        return _score(config, data, log, lambda cfg: run_config(cfg, emit=lambda e: None))
    finally:
        for p in procs:
            p.kill()
        mocap.close()  # a no-op once detached
        os.environ.pop(key_env, None)


def _score(config: Path, data: dict, log: Path, run) -> dict:
    from hardware import confio
    from hardware.control_loop import ControlLoopConfig
    from pushjax import metrics
    from pushjax.cyclelog import read_log

    cfg = confio.from_dict(ControlLoopConfig, data)
    start = _load()
    t = time.perf_counter()
    stats = run(cfg)
    wall = time.perf_counter() - t
    rows = read_log(log)
    ms = np.array([r["cycle_time"] for r in rows]) * 1e3
    late = np.array([r["lateness"] for r in rows]) * 1e3
    ages = np.array([r["plan_age"] for r in rows if r.get("plan_age") is not None])
    path = cfg.controller.get("params", {}).get("path")
    score = metrics.score_cycle_log(log, reference=None if path is None else np.asarray(path, float))
    planner = stats.get("planner") or {}
    return {
        "config": str(config),
        "source": cfg.source["kind"],
        "goal": list(cfg.goal),
        "controller": cfg.controller["name"],
        "rate_hz": cfg.rate_hz,
        "final_status": stats["final_status"],
        "cycles": stats["cycles"],
        "overruns": stats["overruns"],
        "skipped_slots": stats["skipped_slots"],
        "cycle_ms_p50": float(np.percentile(ms, 50)),
        "cycle_ms_p99": float(np.percentile(ms, 99)),
        "cycle_ms_max": float(ms.max()),
        "late_ms_p99": float(np.percentile(late, 99)),
        "late_ms_max": float(late.max()),
        "plan_age_ms_p50": float(np.percentile(ages, 50) * 1e3) if len(ages) else None,
        "plan_age_ms_max": float(ages.max() * 1e3) if len(ages) else None,
        "planner_ms_p50": planner.get("latency_ms_p50"),
        "planner_ms_p95": planner.get("latency_ms_p95"),
        "stale_cycles": planner.get("stale_cycles"),
        "pte_cm": 100 * score["pte_m"],
        "dfc_cm": 100 * score["dfc_m"],
        "success": bool(score["success"]),
        "wall_s": round(wall, 1),
        "planner": planner,
        "load": [start, _load()],
    }


GRID_COLUMNS = [
    "controller",
    "K",
    "H",
    "step_dt",
    "repeat",
    "model_steps",
    "stream",
    "p50_ms",
    "p95_ms",
    "min_ms",
    "max_ms",
    "fits",
    "load",
]
LOOP_COLUMNS = [
    "config",
    "variant",
    "path",
    "source",
    "final_status",
    "cycles",
    "overruns",
    "skipped_slots",
    "cycle_ms_p50",
    "cycle_ms_p99",
    "cycle_ms_max",
    "late_ms_max",
    "plan_age_ms_p50",
    "plan_age_ms_max",
    "planner_ms_p50",
    "planner_ms_p95",
    "pte_cm",
    "dfc_cm",
    "load",
]


def _print_row(row: dict) -> None:
    """One grid row as it is measured (the full table comes at the end)."""
    print("  ".join(f"{c}={_common._fmt(row.get(c))}" for c in GRID_COLUMNS), flush=True)


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x]


def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x]


@_common.clean_errors("bench_onboard")
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results/bench_onboard")
    p.add_argument("--controllers", default="mpc_stable,mpc_lstm", help="MPC names of the loop (mpc_<model>)")
    p.add_argument("--ks", default="16,32,64,128,256,1024", help="mpc.samples")
    p.add_argument("--hs", default="4,6,8,12", help="mpc.horizon")
    p.add_argument("--step-dts", default="0.02,0.06,0.12", help="mpc.step_dt, s (the stable MPC: 0.12 only)")
    p.add_argument(
        "--stream",
        choices=("off", "on", "both"),
        default="off",
        help="mpc.stream_history of the learned models (on: one LSTM cell per call encodes the history, "
        "instead of the window)",
    )
    p.add_argument("--calls", type=int, default=30, help="timed calls per setting")
    p.add_argument("--rate-hz", type=float, default=50.0, help="the loop's rate the controllers are built for")
    p.add_argument("--budget-ms", type=float, default=15.0, help="a setting fits when its p95 is below this")
    p.add_argument("--stop-ms", type=float, default=150.0, help="larger K skipped once a median passes this")
    p.add_argument("--no-grid", action="store_true", help="only the loops")
    p.add_argument("--goal", help="x,y m: the loops' goal in place of each config's")
    p.add_argument("--paths", default="goal", help="per loop: goal (the straight push) and/or arc:R:ANGLE")
    p.add_argument(
        "--variant",
        action="append",
        default=[],
        metavar="TAG=JSON",
        help="also run each loop with its controller changed: JSON with name (a new controller) or "
        "set / planner (merged into its params); repeatable",
    )
    p.add_argument("--repeats", type=int, default=1, help="runs of each loop config")
    p.add_argument(
        "--loops",
        default="hardware/examples/loop_dry_run_lstm.json",
        help="loop configs run end to end (comma-separated; empty: none)",
    )
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    command = "python -m experiments.bench_onboard " + " ".join(sys.argv[1:] if argv is None else argv)
    info = {**_common.device_info(), "cpus": os.cpu_count(), "command": command.strip()}
    print(f"device: {info}")
    grid, loops = [], []

    def save():
        _common.write_json(out, "bench_onboard", {"device": info, "grid": grid, "loops": loops}, quiet=True)

    if not args.no_grid:
        for name in [c for c in args.controllers.split(",") if c]:
            stable = name == "mpc_stable"
            dts = [0.12] if stable else _floats(args.step_dts)  # the stable model steps step_dt
            streams = [False] if stable else {"off": [False], "on": [True], "both": [False, True]}[args.stream]
            for stream, dt, h in itertools.product(streams, dts, _ints(args.hs)):
                for k in sorted(_ints(args.ks)):
                    sets = {"mpc.samples": k, "mpc.horizon": h, "mpc.step_dt": dt, "mpc.stream_history": stream}
                    r = time_controller(name, sets, args.calls, args.rate_hz)
                    r["fits"] = r["p95_ms"] < args.budget_ms
                    grid.append(r)
                    _print_row(r)
                    save()
                    if r["p50_ms"] > args.stop_ms:
                        break  # larger K only take longer
        print(f"\nOne cycle's controller call (ms), fits: p95 < {args.budget_ms} ms")
        _common.print_table(grid, GRID_COLUMNS)
    configs = [Path(c) for c in args.loops.split(",") if c]
    if configs:
        from pushjax.sim.scene import SceneConfig, build_mjcf

        mjcf = out / "scene.xml"
        mjcf.write_text(build_mjcf(SceneConfig()))
        goal = _floats(args.goal) if args.goal else None
        variants = [("", {})]
        for v in args.variant:
            tag, sep, text = v.partition("=")
            if not sep:
                raise ValueError(f"--variant {v!r}: expected TAG=JSON")
            variants.append((tag, json.loads(text)))
        for config, (tag, variant), spec, _ in itertools.product(
            configs, variants, [p for p in args.paths.split(",") if p], range(args.repeats)
        ):
            data = with_path(vary(json.loads(config.read_text()), variant), spec, goal)
            name = "_".join(x for x in (tag, spec.replace(":", "")) if x)
            r = run_loop(config, out, mjcf, data, name)
            r.update(variant=tag, path=spec)
            loops.append(r)
            _common.print_table([r], LOOP_COLUMNS)
            save()
        print("\nWhole loop (ms; PTE / DFC in cm)")
        _common.print_table(loops, LOOP_COLUMNS)
    save()
    print(f"wrote {out / 'bench_onboard.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
