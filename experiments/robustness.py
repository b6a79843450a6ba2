"""Robustness suite beyond the thesis: initial displacements up to +-6 cm, block friction 0.3 to 0.8,
block mass x0.5 to x2 and noise on the observed block pose, in ONE batched closed loop (every
reference and condition; each loop follows its own reference).

Each loop is one condition (a :class:`pushjax.closed_loop.Variations` row); the simulated block
changes, the controller's model does not. Reports success rate, PTE and DFC per condition and per
factor level (Markdown + JSON under ``--out``) and a plot.

    python -m experiments.robustness --out results/robustness           # GPU: full factorial, 3 planner paths
    python -m experiments.robustness --small --out results/robustness_small   # 2-core CPU, a few minutes

The full grid is 7 offsets x 3 x 3 frictions x 3 masses x 2 noise levels = 378 loops per path.
``--small``: the planar car, 256 MPPI samples, one path and 8 one-factor-at-a-time conditions.
``--timing`` adds the car's timing: command delays of 0, 20, 40 and 60 ms and motion capture 0, 10
and 30 ms late at 100 frames/s (the full grid x 12; ``--small``: three more conditions), with the
noisy level then 2 mm and 1 deg per frame.
Deterministic for a seed (``--seed`` for the observation noise, ``--set mpc.seed=S`` for the MPC).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import math
import sys
import time
from pathlib import Path

import numpy as np

from experiments import _common
from experiments.thesis import planned_paths  # the same references as experiment 2
from pushjax import config as config_lib
from pushjax import metrics, registry
from pushjax.closed_loop import ClosedLoop, Variations, default_max_time, score
from pushjax.controllers import build_mpc
from pushjax.paths import Reference, parse
from pushjax.settings import Settings
from pushjax.sim.env import PushEnv

# Planner references as in thesis experiment 2: block goals from the origin, heading 0.
NOISE = (0.005, 0.02)  # the noisy level: 5 mm on x and y, 0.02 rad (1.1 deg) on yaw
TIMING_NOISE = (0.002, math.radians(1.0))  # with --timing: a motion-capture frame's noise
MOCAP_RATE = 100.0  # frames per s of the motion capture under --timing
NOMINAL = {
    "offset_cm": 0.0,
    "mu_ground": None,
    "mu_bumper": None,
    "mass_scale": 1.0,
    "noise": False,
    "cmd_delay_ms": 0.0,
    "obs_delay_ms": 0.0,
}
FULL_LEVELS = {
    "offset_cm": (-6.0, -4.0, -2.0, 0.0, 2.0, 4.0, 6.0),
    "mu_ground": (0.3, 0.5, 0.8),
    "mu_bumper": (0.3, 0.5, 0.8),
    "mass_scale": (0.5, 1.0, 2.0),
    "noise": (False, True),
}
TIMING_LEVELS = {"cmd_delay_ms": (0.0, 20.0, 40.0, 60.0), "obs_delay_ms": (0.0, 10.0, 30.0)}
SMALL_TIMING = [{"cmd_delay_ms": 40.0}, {"obs_delay_ms": 30.0}, {"cmd_delay_ms": 40.0, "obs_delay_ms": 30.0}]
SMALL_CONDITIONS = [
    {},
    {"offset_cm": -6.0},
    {"offset_cm": 6.0},
    {"mu_ground": 0.3},
    {"mu_bumper": 0.3},
    {"mu_ground": 0.8, "mu_bumper": 0.8},
    {"mass_scale": 2.0},
    {"noise": True},
]


def condition_name(c: dict, nominal: dict, noise=NOISE) -> str:
    """'nominal' or the factors that depart from it, e.g. 'offset=+6cm mu_b=0.3'."""
    parts = []
    if c["offset_cm"] != 0:
        parts.append(f"offset={c['offset_cm']:+.0f}cm")
    if c["mu_ground"] != nominal["mu_ground"]:
        parts.append(f"mu_g={c['mu_ground']:g}")
    if c["mu_bumper"] != nominal["mu_bumper"]:
        parts.append(f"mu_b={c['mu_bumper']:g}")
    if c["mass_scale"] != 1.0:
        parts.append(f"mass=x{c['mass_scale']:g}")
    if c["noise"]:
        parts.append(f"noise={100 * noise[0]:g}cm/{noise[1]:.3g}rad")
    if c.get("cmd_delay_ms"):
        parts.append(f"cmd_delay={c['cmd_delay_ms']:g}ms")
    if c.get("obs_delay_ms"):
        parts.append(f"obs_delay={c['obs_delay_ms']:g}ms")
    return " ".join(parts) or "nominal"


def one_factor_names(nominal: dict, grid: dict = FULL_LEVELS, noise=NOISE) -> list[str]:
    """Names of the nominal condition and of every ``grid`` level with the other factors nominal."""
    names = [condition_name(nominal, nominal)]
    for factor, levels in grid.items():
        names += [condition_name(dict(nominal, **{factor: v}), nominal, noise) for v in levels if v != nominal[factor]]
    return names


def factors(timing: bool) -> dict:
    """The grid's factors and their levels (with ``timing``: the car's delays too)."""
    return dict(FULL_LEVELS, **TIMING_LEVELS) if timing else dict(FULL_LEVELS)


def conditions(settings, small: bool, timing: bool = False) -> list[dict]:
    """Every condition as a dict of the factors (friction None resolved to the scene's)."""
    nominal = dict(
        NOMINAL, mu_ground=settings.scene.friction_block_ground, mu_bumper=settings.scene.friction_block_bumper
    )
    if small:
        out = [dict(nominal, **c) for c in SMALL_CONDITIONS + (SMALL_TIMING if timing else [])]
    else:
        levels = factors(timing)
        out = [dict(nominal, **dict(zip(levels, combo))) for combo in itertools.product(*levels.values())]
    for c in out:
        c["name"] = condition_name(c, nominal, TIMING_NOISE if timing else NOISE)
    return out


def variations(conds: list[dict], seed: int, timing: bool = False) -> Variations:
    """One loop per condition; loop i draws its observation noise from seed ``(seed * 100003 + i) mod 2**31``.
    With ``timing`` every loop sees the world through motion capture at :data:`MOCAP_RATE`."""
    noise = TIMING_NOISE if timing else NOISE
    extra = {}
    if timing:
        extra = {
            "command_delay": [c["cmd_delay_ms"] / 1000.0 for c in conds],
            "observation_delay": [c["obs_delay_ms"] / 1000.0 for c in conds],
            "observation_rate": [MOCAP_RATE] * len(conds),
        }
    return Variations(
        offset=[c["offset_cm"] / 100.0 for c in conds],
        friction_block_ground=[c["mu_ground"] for c in conds],
        friction_block_bumper=[c["mu_bumper"] for c in conds],
        mass_scale=[c["mass_scale"] for c in conds],
        noise_xy=[noise[0] if c["noise"] else 0.0 for c in conds],
        noise_yaw=[noise[1] if c["noise"] else 0.0 for c in conds],
        seed=[(seed * 100003 + i) % 2**31 for i in range(len(conds))],
        **extra,
    )


def end_speed(car: np.ndarray, dt: float) -> float:
    """The car's speed (m/s) over a loop's last control period of ``dt`` s, from its poses ``car (T, 3)``
    (0 for a loop of one period): at rest where the push landed (``mpc.landing``), full speed where
    the loop ended as the block entered the goal tolerance."""
    return float(np.linalg.norm(car[-1, :2] - car[-2, :2]) / dt) if len(car) > 1 else 0.0


def summarize(runs: list[dict], key) -> list[dict]:
    """Aggregates (success rate, PTE, DFC) of ``runs`` grouped by ``key(run)``, in first-seen order."""
    groups: dict = {}
    for r in runs:
        groups.setdefault(key(r), []).append(r)
    return [{"group": g, **metrics.aggregate(rs)} for g, rs in groups.items()]


def markdown(results: dict) -> str:
    lines = [
        "# Robustness suite (pushjax)",
        "",
        f"controller: {results['controller']}, settings overrides: "
        f"{results['overrides']}, noise seed {results['seed']}, device {results['device']['device']}",
        "",
        f"{len(results['conditions'])} conditions x {len(results['paths'])} paths "
        f"({', '.join(results['paths'])}), one batched closed loop per path. Success = block within "
        f"{100 * results['goal_tolerance']:.0f} cm of the goal without losing contact.",
        "",
        "## Per condition (over paths)"
        + (" - one factor at a time; every condition is in the JSON" if len(results["conditions"]) > 40 else ""),
        "",
        "| condition | success | PTE (cm) | DFC (cm) |",
        "|---|---|---|---|",
    ]
    rows = results["per_condition"]
    if len(rows) > 40:
        by_name = {r["group"]: r for r in rows}
        rows = [by_name[n] for n in results["one_factor"]]
    for row in rows:
        lines.append(
            f"| {row['group']} | {row['successes']}/{row['runs']} | {100 * row['pte_m']['mean']:.2f} | "
            f"{100 * row['dfc_m']['mean']:.2f} |"
        )
    if results["per_level"]:
        lines += [
            "",
            "## Per factor level (over every other factor and path)",
            "",
            "| factor | level | success rate | PTE (cm) | DFC (cm) |",
            "|---|---|---|---|---|",
        ]
        for factor, rows in results["per_level"].items():
            for row in rows:
                lines.append(
                    f"| {factor} | {row['group']} | {100 * row['success_rate']:.0f}% ({row['successes']}/"
                    f"{row['runs']}) | {100 * row['pte_m']['mean']:.2f} | {100 * row['dfc_m']['mean']:.2f} |"
                )
    lines += ["", f"Wall time {results['wall_s']:.0f} s."]
    return "\n".join(lines) + "\n"


def plot(results: dict, runs: list[dict], path_points: dict, out: Path) -> Path:
    """Left: success rate and PTE per condition. Right: block trajectories of every loop, by path."""
    from pushjax.plots import _pyplot

    plt = _pyplot()
    rows = results["per_condition"]
    shown = rows if len(rows) <= 40 else [{r["group"]: r for r in rows}[n] for n in results["one_factor"]]
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(14, 5), gridspec_kw={"width_ratios": [1.3, 1]})
    x = np.arange(len(shown))
    ax.bar(x, [100 * r["success_rate"] for r in shown], color="tab:green", alpha=0.6, label="success (%)")
    ax.set_xticks(x, [r["group"] for r in shown], rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    twin = ax.twinx()
    twin.plot(x, [100 * r["pte_m"]["mean"] for r in shown], "o-", color="tab:blue", label="PTE (cm)")
    twin.plot(x, [100 * r["dfc_m"]["mean"] for r in shown], "s--", color="tab:orange", label="DFC (cm)")
    twin.set_ylabel("cm")
    twin.legend(loc="upper right", fontsize=7)
    ax.set_title("per condition" + (" (one factor at a time)" if shown is not rows else ""), fontsize=9)
    for _name, pts in path_points.items():
        ax2.plot(pts[:, 0], pts[:, 1], "k--", lw=1)
    for r in runs:
        ax2.plot(
            r["block_xy"][:, 0],
            r["block_xy"][:, 1],
            lw=0.6,
            color="tab:green" if r["success"] else "tab:red",
            alpha=0.5,
        )
    ax2.set_aspect("equal")
    ax2.grid(alpha=0.3)
    ax2.set_title("block paths (green: success, red: failure)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


@_common.clean_errors("robustness")
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results/robustness")
    p.add_argument("--small", action="store_true", help="planar car, 256 samples, one path, 8 conditions (CPU)")
    p.add_argument("--controller", default=registry.DEFAULT_CONTROLLER)
    p.add_argument(
        "--paths", default=None, help="comma list of path specs (default: the planner's 3; --small: left-turn:2)"
    )
    p.add_argument("--conditions", default=None, help="comma list of condition indices to keep (default: all)")
    p.add_argument("--max-time", type=float, default=None, help="s per loop (default 2 L / v + 5)")
    p.add_argument("--seed", type=int, default=0, help="seed of the observation noise (>= 0)")
    p.add_argument("--timing", action="store_true", help="also command delays and late motion capture")
    p.add_argument("--set", action="append", default=[])
    args = p.parse_args(argv)
    if args.seed < 0:
        raise ValueError(f"--seed {args.seed}: a whole number >= 0")
    overrides = (["scene.car_model=planar", "mpc.samples=256"] if args.small else []) + args.set
    settings = config_lib.override(Settings(), overrides)
    if args.paths:
        paths = {spec: parse(spec) for spec in args.paths.split(",")}
    elif args.small:
        paths = {"left-turn:2": parse("left-turn:2")}
    else:
        paths = planned_paths(settings)
    conds = conditions(settings, args.small, args.timing)
    grid = factors(args.timing)
    if args.conditions:
        picks = [int(i) for i in args.conditions.split(",")]
        if not all(0 <= i < len(conds) for i in picks):
            raise SystemExit(f"--conditions {args.conditions}: indices must lie in [0, {len(conds) - 1}]")
        conds = [conds[i] for i in picks]
    if args.max_time is not None and not (math.isfinite(args.max_time) and args.max_time > 0):
        raise SystemExit(f"--max-time {args.max_time}: a positive number of seconds (leave it out for the default)")
    v = variations(conds, args.seed, args.timing)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = PushEnv(settings.scene, settings.sim)
    mpc = build_mpc(dataclasses.replace(settings, run=dataclasses.replace(settings.run, controller=args.controller)))
    loop = ClosedLoop(env, mpc, settings.run.goal_tolerance, settings.run.chunk, mocap=settings.run.mocap)
    t0 = time.perf_counter()
    runs, records = [], []
    # One batched run for every path and condition: one reference and time limit per loop.
    refs = {label: Reference.from_points(pts) for label, pts in paths.items()}
    limits = {
        label: args.max_time if args.max_time is not None else default_max_time(ref, settings.mpc.speed)
        for label, ref in refs.items()
    }
    labels = [label for label in paths for _ in conds]
    logs = loop.run(
        [refs[label] for label in labels],
        max_time=[limits[label] for label in labels],
        variations=Variations.from_rows(v.rows() * len(paths)),
    )
    print(
        f"{len(logs)} loops ({len(paths)} paths x {len(conds)} conditions) in {time.perf_counter() - t0:.1f} s "
        f"({loop.last_batch['devices']} device(s))",
        flush=True,
    )
    for label, c, log in zip(labels, conds * len(paths), logs):
        m = score(log, paths[label], settings.run.goal_tolerance)
        m["end_speed_m_s"] = end_speed(log["car"], settings.sim.control_dt)
        runs.append({"path": label, "condition": c["name"], **{k: c[k] for k in grid}, **m})
        records.append({"success": m["success"], "block_xy": log["block"][:, :2]})
    nominal_keys = dict(
        NOMINAL, mu_ground=settings.scene.friction_block_ground, mu_bumper=settings.scene.friction_block_bumper
    )
    departs = lambda r: sum(r[k] != nominal_keys[k] for k in grid)
    results = {
        "device": _common.device_info(),
        "controller": args.controller,
        "overrides": overrides,
        "seed": args.seed,
        "goal_tolerance": settings.run.goal_tolerance,
        "paths": list(paths),
        "noise": dict(zip(("xy_m", "yaw_rad"), TIMING_NOISE if args.timing else NOISE)),
        "mocap_rate_hz": MOCAP_RATE if args.timing else None,
        "conditions": [c["name"] for c in conds],
        "one_factor": [
            n
            for n in one_factor_names(nominal_keys, grid, TIMING_NOISE if args.timing else NOISE)
            if n in {r["condition"] for r in runs if departs(r) <= 1}
        ],
        "per_condition": summarize(runs, lambda r: r["condition"]),
        "per_level": ({k: summarize(runs, lambda r, k=k: str(r[k])) for k in grid} if not args.small else {}),
        "overall": metrics.aggregate(runs),
        "runs": runs,
        "wall_s": time.perf_counter() - t0,
    }
    (out / "robustness.md").write_text(markdown(results))
    _common.write_json(out, "robustness", results)
    plot(results, records, paths, out / "robustness.png")
    print(markdown(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
