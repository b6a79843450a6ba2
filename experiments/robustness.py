"""Robustness suite and issue 26's harness: controller variants on one grid of start, block and timing conditions.

Initial displacements, block friction, block mass, pose noise and the car's timing, in ONE batched
closed loop per controller variant (every reference and condition; each loop follows its own
reference).

Each loop is one condition (a :class:`pushjax.closed_loop.Variations` row); the simulated block and
car change, the controller's model does not. Reports success rate, PTE, DFC and goal error overall,
per path, per factor level and per cell of two factors (Markdown + JSON under ``--out``), heat maps
of the cells' success and a plot of the block paths.

    python -m experiments.robustness --out results/robustness           # GPU: full factorial, 3 planner paths
    python -m experiments.robustness --small --out results/robustness_small   # 2-core CPU, a few minutes
    python -m experiments.robustness --grid issue26 --paths thesis --variant base= \
        --variant k512=mpc.samples=512 --out results/issue26             # GPU: issue 26's harness

Grids (``--grid``):

* ``full`` (default): 7 offsets (+-6 cm) x 3 x 3 frictions x 3 masses x 2 noise levels = 378 loops
  per path. ``--small``: the planar car, 256 MPPI samples, one path and 8 one-factor-at-a-time
  conditions.
* ``timing`` (or ``--timing``): also command delays of 0, 20, 40 and 60 ms and motion capture 0, 10
  and 30 ms late at 100 frames/s (the full grid x 12; ``--small``: three more conditions), with the
  noisy level then 2 mm and 1 deg per frame.
* ``issue26``: offsets -5, -2.5, 0, 2.5, 5 cm; block-bumper and block-ground friction 0.3, 0.55, 0.8;
  mass x0.5, x1, x2; command delay 0, 20, 40, 60 ms; observation delay 0, 10, 30 ms, motion capture
  at 100 frames/s with 2 mm / 1 deg noise per frame on every loop (1620 combinations). Sampled:
  ``--loops N`` conditions per path (default: 600 loops over the paths, per path rounded up to a
  multiple of 60), balanced (:func:`experiments.grid.balanced_sample`: each level, and each cell of
  the heat-map pairs, equally often), the same conditions on every path and for every variant.

``--loops N`` samples any grid so; ``--conditions I,J,...`` keeps those indices of the conditions.

Paths (``--paths``, a comma list): path specs (``semicircle:4``, ``s-turn:1.5``, ...),
``planner:NAME`` (the planner's references of thesis experiment 2: straight, s-turn, left-turn),
``planned`` (those three), ``thesis`` (one reference per thesis experiment plus issue 26's two:
``semicircle:3`` for experiment 1, the semicircles; ``planner:s-turn`` for experiment 2, the planner
references; ``planner:left-turn`` for experiment 3, which pushes the experiment-2 references from
displaced starts, as the grid's offsets do; then ``semicircle:4`` and ``s-turn:1.5``) and
``thesis-all`` (all six thesis references, R=3, 5, 7 m and the three planner paths, plus the two;
a batch runs until its longest loop ends, and R=7 m's time limit is 1.7 times semicircle:4's).
Default: ``thesis`` for ``issue26``, the planner's three otherwise, ``left-turn:2`` with ``--small``.

Variants (``--variant NAME=KEY=VALUE[,KEY=VALUE...]``, repeatable): each runs the same loops (same
conditions, same seeds), one after the other in this process, with ``--set`` style overrides on top
of the run's settings (any setting: ``mpc.samples=512``, ``run.controller=lstm``,
``run.model_dir=DIR``; thesis.py's per-controller overrides apply where a variant names none of
their fields), and its MPC step is timed on this machine after its loops (``--step-calls``, median
ms). Default: one variant, ``base``, of ``--controller`` and ``--set``.

Deterministic for a seed (``--seed`` for the observation noise, ``--sample-seed`` for the sample,
``--set mpc.seed=S`` for the MPC).
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
import time
from pathlib import Path

import numpy as np

from experiments import _common, grid
from pushjax import metrics, registry
from pushjax.closed_loop import Variations, default_max_time
from pushjax.paths import Reference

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
        parts.append(f"offset={c['offset_cm']:+g}cm")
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


GRIDS = ("full", "timing", "issue26")


def factors(timing: bool | str) -> dict:
    """The factors of a grid and their levels: ``timing`` a grid name of :data:`GRIDS`, or a bool
    (True: ``timing``, the car's delays too; False: ``full``)."""
    name = timing if isinstance(timing, str) else ("timing" if timing else "full")
    if name == "issue26":
        return dict(grid.ISSUE26_LEVELS, noise=(True,))  # every loop sees 2 mm / 1 deg per frame
    if name not in GRIDS:
        raise ValueError(f"grid {name!r}: one of {', '.join(GRIDS)}")
    return dict(FULL_LEVELS, **TIMING_LEVELS) if name == "timing" else dict(FULL_LEVELS)


def timed(name: str) -> bool:
    """Whether grid ``name`` runs through the motion capture, with the car's delays (timing noise)."""
    return name in ("timing", "issue26")


def conditions(
    settings, small: bool, timing: bool = False, *, grid_name: str | None = None, loops=None, seed=0, pairs=()
) -> list[dict]:
    """Every condition as a dict of the factors (friction None resolved to the scene's): the grid
    ``grid_name`` (default by ``timing``), its full factorial, or with ``loops`` a balanced sample
    of that many (:func:`experiments.grid.balanced_sample` from ``seed``, ``pairs`` balanced), or
    with ``small`` the one-factor-at-a-time conditions."""
    name = grid_name or ("timing" if timing else "full")
    nominal = dict(
        NOMINAL, mu_ground=settings.scene.friction_block_ground, mu_bumper=settings.scene.friction_block_bumper
    )
    if small and loops is None and name != "issue26":
        out = [dict(nominal, **c) for c in SMALL_CONDITIONS + (SMALL_TIMING if timed(name) else [])]
    else:
        levels = factors(name)
        if loops is None:
            out = [dict(nominal, **dict(zip(levels, combo))) for combo in itertools.product(*levels.values())]
        else:
            out = [dict(nominal, **c) for c in grid.balanced_sample(levels, loops, seed, pairs)]
    for c in out:
        c["name"] = condition_name(c, nominal, TIMING_NOISE if timed(name) else NOISE)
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
    """The report: the variants' tables (:func:`experiments.grid.markdown`), then per condition
    (every condition where there are at most 40, else the one-factor-at-a-time ones that were run)."""
    variants = results["variants"]
    lines = [
        "# Robustness suite (pushjax)",
        "",
        f"grid `{results['grid']}`, {len(results['conditions'])} conditions x {len(results['paths'])} paths "
        f"({', '.join(results['paths'])}), one batched closed loop per variant; settings overrides "
        f"`{' '.join(results['overrides']) or '-'}`, noise seed {results['seed']}, sample seed "
        f"{results['sample_seed']}, device {results['device']['device']} ({results['device']['backend']}). "
        f"Success = block within {100 * results['goal_tolerance']:.0f} cm of the goal without losing "
        "contact. PTE = mean distance of the block to the path, DFC = mean |offset along the bumper| "
        "(it counts the start offset). Bold: success below "
        f"{100 * grid.SUCCESS_MARK:.0f}%.",
        "",
        grid.markdown(variants, results["pairs"]),
    ]
    names = {r["group"] for r in variants[0]["per_condition"]}
    shown = [c for c in results["conditions"] if c in names] if len(names) <= 40 else results["one_factor"]
    if shown:
        by_variant = [{r["group"]: r for r in v["per_condition"]} for v in variants]
        head = " | ".join(v["name"] for v in variants)
        lines += [
            "## Per condition (over paths; success; PTE / DFC mean, cm)"
            + (" - one factor at a time; every condition is in the JSON" if len(names) > 40 else ""),
            "",
            f"| condition | {head} |",
            "|---" * (len(variants) + 1) + "|",
        ]
        for name in shown:
            cells = [
                f"{r['successes']}/{r['runs']}; {100 * r['pte_m']['mean']:.2f} / {100 * r['dfc_m']['mean']:.2f}"
                for r in (b[name] for b in by_variant)
            ]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
    walls = ", ".join(
        f"{v['name']} {v['timings']['loop_s']:.0f} s loops + {v['timings']['score_s']:.0f} s scoring" for v in variants
    )
    lines += [f"Wall time {results['wall_s']:.0f} s ({walls})."]
    return "\n".join(lines) + "\n"


def plot(results: dict, runs: list[dict], path_points: dict, out: Path) -> Path:
    """Left: success rate, PTE and DFC of the first variant per condition (at most 40 of a full
    factorial; else the one-factor-at-a-time ones), or per factor level (a sampled grid, or no
    one-factor conditions). Right: its block trajectories of every loop, by path."""
    from pushjax.plots import _pyplot

    plt = _pyplot()
    rows = results["per_condition"]
    if not results["sampled"] and len(rows) <= 40:
        shown, what = rows, "per condition"
    elif not results["sampled"] and len(results["one_factor"]) >= 3:
        by_name = {r["group"]: r for r in rows}
        shown, what = [by_name[n] for n in results["one_factor"]], "per condition (one factor at a time)"
    else:
        levels = results["variants"][0]["tables"]["per_level"]
        shown = [{**r, "group": f"{f}={grid.level_text(r[f])}"} for f, rs in levels.items() for r in rs]
        what = "per factor level"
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
    ax.set_title(f"{results['variants'][0]['name']}: {what}", fontsize=9)
    for _name, pts in path_points.items():
        ax2.plot(pts[:, 0], pts[:, 1], "k--", lw=1)
    for r in runs[:: max(1, len(runs) // 400)]:  # at most ~400 lines: a 3000-loop grid draws in seconds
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


def build_parser():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results/robustness")
    p.add_argument("--small", action="store_true", help="planar car, 256 samples, one path, 8 conditions (CPU)")
    p.add_argument(
        "--controller", default=None, help=f"default run.controller ({registry.DEFAULT_CONTROLLER} unless --set)"
    )
    p.add_argument("--grid", choices=GRIDS, default=None, help="the factors and levels (default full)")
    p.add_argument("--timing", action="store_true", help="--grid timing: also command delays and late motion capture")
    p.add_argument("--paths", default=None, help="comma list of path specs and sets (see the docstring)")
    p.add_argument("--loops", type=int, default=None, help="a balanced sample of this many conditions per path")
    p.add_argument("--sample-seed", type=int, default=0, help="seed of --loops' sample (>= 0)")
    p.add_argument(
        "--pairs",
        default=None,
        help="heat-map pairs ROWS:COLUMNS,... (default mu_bumper:offset_cm,cmd_delay_ms:obs_delay_ms)",
    )
    p.add_argument("--conditions", default=None, help="comma list of condition indices to keep (default: all)")
    p.add_argument("--max-time", type=float, default=None, help="s per loop (default 2 L / v + 5)")
    p.add_argument("--seed", type=int, default=0, help="seed of the observation noise (>= 0)")
    p.add_argument(
        "--variant",
        action="append",
        default=[],
        metavar="NAME=KEY=VALUE[,KEY=VALUE...]",
        help="a controller variant: --set overrides on top of the run's (repeatable; default one, base)",
    )
    p.add_argument("--step-calls", type=int, default=50, help="timed MPC steps per variant (0: none)")
    p.add_argument("--workers", type=int, default=None, help="scoring processes (default: half the cores, <= 8)")
    p.add_argument("--set", action="append", default=[])
    return p


@_common.clean_errors("robustness")
def main(argv=None) -> int:
    import jax

    args = build_parser().parse_args(argv)
    if args.seed < 0 or args.sample_seed < 0:
        raise ValueError(f"--seed {args.seed} and --sample-seed {args.sample_seed}: whole numbers >= 0")
    if args.grid and args.timing and args.grid != "timing":
        raise ValueError(f"--timing is --grid timing; it does not combine with --grid {args.grid}")
    if args.loops is not None and args.loops < 1:
        raise ValueError(f"--loops {args.loops}: a whole number >= 1")
    if args.max_time is not None and not (math.isfinite(args.max_time) and args.max_time > 0):
        raise SystemExit(f"--max-time {args.max_time}: a positive number of seconds (leave it out for the default)")
    grid_name = args.grid or ("timing" if args.timing else "full")
    variants = grid.parse_variants(args.variant)
    overrides = (["scene.car_model=planar", "mpc.samples=256"] if args.small else []) + args.set
    cpu = jax.default_backend() == "cpu"
    # Every variant's settings first: a bad override fails before any loop runs.
    built = [(name, vo, *grid.variant_settings(overrides, args.controller, vo, cpu)) for name, vo in variants]
    settings = built[0][2]
    default_paths = "left-turn:2" if args.small else ("thesis" if grid_name == "issue26" else "planned")
    paths = grid.resolve_paths(args.paths or default_paths, settings)
    levels = factors(grid_name)
    pairs = grid.parse_pairs(args.pairs, levels)
    loops = args.loops
    if grid_name == "issue26" and loops is None:
        loops = 12 if args.small else grid.expected_loops(levels, pairs, len(paths))
    conds = conditions(settings, args.small, grid_name=grid_name, loops=loops, seed=args.sample_seed, pairs=pairs)
    if args.conditions:
        picks = [int(i) for i in args.conditions.split(",")]
        if not all(0 <= i < len(conds) for i in picks):
            raise SystemExit(f"--conditions {args.conditions}: indices must lie in [0, {len(conds) - 1}]")
        conds = [conds[i] for i in picks]
    v = variations(conds, args.seed, timed(grid_name))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    refs = {label: Reference.from_points(pts) for label, pts in paths.items()}
    # One reference and time limit per loop, every path and condition in one batch.
    labels = [label for label in paths for _ in conds]
    batch = Variations.from_rows(v.rows() * len(paths))
    nominal = dict(
        NOMINAL, mu_ground=settings.scene.friction_block_ground, mu_bumper=settings.scene.friction_block_bumper
    )
    noise = TIMING_NOISE if timed(grid_name) else NOISE
    results = {
        "device": _common.device_info(),
        "grid": grid_name,
        "overrides": overrides,
        "seed": args.seed,
        "sample_seed": args.sample_seed,
        "loops_per_path": len(conds),
        "goal_tolerance": settings.run.goal_tolerance,
        "paths": list(paths),
        "noise": dict(zip(("xy_m", "yaw_rad"), noise)),
        "mocap_rate_hz": MOCAP_RATE if timed(grid_name) else None,
        "factors": {k: list(vals) for k, vals in levels.items()},
        "pairs": pairs,
        "conditions": [c["name"] for c in conds],
        "sampled": loops is not None,
        "variants": [],
    }
    records = []
    for name, vo, vs, extra in built:
        limits = {
            label: args.max_time if args.max_time is not None else default_max_time(ref, vs.mpc.speed)
            for label, ref in refs.items()
        }
        runs, logs, step, timings = grid.run_variant(
            vs, labels, conds, refs, limits, batch, paths, list(levels), args.step_calls, args.workers
        )
        print(
            f"variant {name}: {len(logs)} loops ({len(paths)} paths x {len(conds)} conditions) in "
            f"{timings['loop_s']:.1f} s ({timings['devices']} device(s)), scored in {timings['score_s']:.1f} s"
            + (f", MPC step {step['median']:.2f} ms (median of {step['calls']})" if step else ""),
            flush=True,
        )
        for r, lg in zip(runs, logs):
            r["end_speed_m_s"] = end_speed(lg["car"], vs.sim.control_dt)
        if not records:
            records = [{"success": r["success"], "block_xy": lg["block"][:, :2]} for r, lg in zip(runs, logs)]
        results["variants"].append(
            {
                "name": name,
                "controller": vs.run.controller,
                "overrides": vo,
                "controller_overrides": extra,
                "step_ms": step,
                "timings": timings,
                "tables": grid.variant_tables(runs, levels, pairs, list(paths)),
                "per_condition": summarize(runs, lambda r: r["condition"]),
                "runs": runs,
            }
        )
        # The report so far, after every variant: a run cut short keeps the variants it finished.
        first = results["variants"][0]
        departs = lambda r: sum(r[k] != nominal[k] for k in levels)
        results.update(  # the first variant's, as the report had them before variants
            controller=first["controller"],
            one_factor=[
                n
                for n in one_factor_names(nominal, levels, noise)
                if n in {r["condition"] for r in first["runs"] if departs(r) <= 1}
            ],
            per_condition=first["per_condition"],
            per_level={} if args.small else {k: summarize(first["runs"], lambda r, k=k: str(r[k])) for k in levels},
            overall=metrics.aggregate(first["runs"]),
            runs=first["runs"],
            wall_s=time.perf_counter() - t_start,
        )
        (out / "robustness.md").write_text(markdown(results))
        _common.write_json(out, "robustness", results, quiet=True)
    plot(results, records, paths, out / "robustness.png")
    grid.plot_heatmaps(results["variants"], levels, pairs, list(paths), out)
    print(markdown(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
