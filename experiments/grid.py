"""The measurement harness of issue 26 behind ``experiments.robustness``: a balanced sample of a
factorial grid, the controller variants run on it, and the tables and heat maps of their results.

* :func:`balanced_sample` draws N conditions of a factorial grid, deterministic for a seed, each
  factor's levels equally often (to one) and each pair of a heat map's levels too.
* :func:`parse_variant`: ``NAME=KEY=VALUE[,KEY=VALUE...]``, ``--set`` style overrides per variant.
* :func:`variant_tables` (overall, per path, per factor level, per cell, worst cell),
  :func:`markdown` and :func:`plot_heatmaps` report them; :func:`score_all` scores many logs (in
  worker processes where there are many), :func:`step_ms` times a variant's MPC step.

No script of its own: ``python -m experiments.robustness --grid issue26 ...`` runs it.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import os
import re
import statistics
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import numpy as np

from experiments import _common, thesis
from pushjax import config as config_lib
from pushjax import metrics
from pushjax.closed_loop import ClosedLoop, Variations, log_fields
from pushjax.controllers import build_mpc
from pushjax.paths import parse
from pushjax.settings import Settings
from pushjax.sim.env import PushEnv

# The grid of issue 26: every loop sees the world through motion capture at 100 frames/s with 2 mm
# and 1 deg of noise per frame (robustness.TIMING_NOISE), however late.
ISSUE26_LEVELS = {
    "offset_cm": (-5.0, -2.5, 0.0, 2.5, 5.0),
    "mu_bumper": (0.3, 0.55, 0.8),
    "mu_ground": (0.3, 0.55, 0.8),
    "mass_scale": (0.5, 1.0, 2.0),
    "cmd_delay_ms": (0.0, 20.0, 40.0, 60.0),
    "obs_delay_ms": (0.0, 10.0, 30.0),
}
HEATMAP_PAIRS = (("mu_bumper", "offset_cm"), ("cmd_delay_ms", "obs_delay_ms"))  # (rows, columns) of each map
LABELS = {
    "offset_cm": "start offset (cm)",
    "mu_bumper": "block-bumper friction",
    "mu_ground": "block-ground friction",
    "mass_scale": "block mass (x)",
    "noise": "pose noise",
    "cmd_delay_ms": "command delay (ms)",
    "obs_delay_ms": "observation delay (ms)",
}
SUCCESS_MARK = 0.8  # cells below this success rate are marked in the tables and heat maps
PARALLEL_FROM = 256  # score_all uses worker processes from this many logs on (spawning costs seconds)


# ----- the balanced sample -----------------------------------------------------------------------------


def factor_groups(factors: Sequence[str], pairs: Sequence[tuple[str, str]] = ()) -> list[tuple[str, ...]]:
    """``factors`` in groups whose joint levels :func:`balanced_sample` balances: the factors of
    each pair (pairs sharing a factor in one group), every other factor alone; in ``factors`` order."""
    group = {f: {f} for f in factors}
    for a, b in pairs:
        if a in group and b in group and group[a] is not group[b]:
            merged = group[a] | group[b]
            for f in merged:
                group[f] = merged
    out, seen = [], set()
    for f in factors:
        if f not in seen:
            out.append(tuple(g for g in factors if g in group[f]))
            seen |= group[f]
    return out


def _balanced_column(sizes: tuple[int, ...], n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, len(sizes)) level indices of one group: every joint combination ``n // C`` times (C the
    number of combinations), the rest distinct combinations picked so that each factor's levels
    stay equally often (to one) as far as a combination allows; shuffled."""
    combos = np.array(list(itertools.product(*(range(s) for s in sizes))), dtype=np.int64).reshape(-1, len(sizes))
    cycles, rest = divmod(n, len(combos))
    parts = [np.tile(combos, (cycles, 1))]
    if rest:
        counts = [np.zeros(s, np.int64) for s in sizes]
        free = list(rng.permutation(len(combos)))
        for _ in range(rest):
            # The free combination whose levels are the least used (ties: the random order).
            excess = [sum(counts[f][combos[c, f]] - counts[f].min() for f in range(len(sizes))) for c in free]
            c = free.pop(int(np.argmin(excess)))
            for f in range(len(sizes)):
                counts[f][combos[c, f]] += 1
            parts.append(combos[c][None])
    col = np.concatenate(parts)
    return col[rng.permutation(n)]


def balanced_sample(
    levels: dict[str, Sequence], n: int, seed: int = 0, pairs: Sequence[tuple[str, str]] = ()
) -> list[dict]:
    """``n`` conditions (dicts factor: level) of the factorial grid ``levels``, like an orthogonal
    array drawn from ``seed``: each factor's levels occur equally often (``n / L`` each, to one), and
    so do the joint levels of each pair in ``pairs`` (the cells of a heat map; to one where ``n`` is
    not a multiple of their count). Factors in different groups (:func:`factor_groups`) are
    combined by independent shuffles, then rows that repeat another are changed by swapping a
    group's levels with another row (which keeps every count), so no condition occurs twice while
    the grid has room. ``n`` beyond the grid's size: the full factorial ``n // size`` times (in a
    random order), then a sample of the rest. Deterministic for a seed and ``n``."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"a sample of {n!r} loops: a whole number >= 1")
    factors = list(levels)
    size = math.prod(len(v) for v in levels.values())
    if n >= size:
        full = [dict(zip(factors, c)) for c in itertools.product(*levels.values())] * (n // size)
        rest = balanced_sample(levels, n % size, seed, pairs) if n % size else []
        order = np.random.default_rng(seed).permutation(len(full))
        return [full[i] for i in order] + rest
    rng = np.random.default_rng(seed)
    groups = factor_groups(factors, pairs)
    cols = [_balanced_column(tuple(len(levels[f]) for f in group), n, rng) for group in groups]
    _spread(cols, rng, size)
    chosen = {}
    for group, col in zip(groups, cols):
        for k, f in enumerate(group):
            chosen[f] = [levels[f][i] for i in col[:, k]]
    return [{f: chosen[f][i] for f in factors} for i in range(n)]


def _spread(cols: list[np.ndarray], rng: np.random.Generator, size: int, tries: int = 200) -> None:
    """Swaps, in place, one group's levels between two rows wherever a row repeats another and the
    swap leaves both rows unique (at most ``tries`` swaps tried per repeated row); swaps keep every
    count. ``size``: the number of distinct conditions; beyond it repeats cannot be avoided."""
    n = len(cols[0])
    # Each row's condition as one integer: the groups' joint level indices in mixed radix.
    codes, radix = [], 1
    for c in cols:
        width = c.max(axis=0) + 1 if len(c) else np.ones(c.shape[1], np.int64)
        local = np.zeros(n, np.int64)
        for k in range(c.shape[1]):
            local = local * int(width[k]) + c[:, k]
        codes.append(local * radix)
        radix *= int(np.prod(width))
    key = np.sum(codes, axis=0)
    count: dict = {}
    for k in key.tolist():
        count[k] = count.get(k, 0) + 1
    distinct = len(count)
    for i in range(n):
        if count[int(key[i])] == 1 or distinct >= min(n, size):
            continue
        for _ in range(tries):
            j, g = int(rng.integers(n)), int(rng.integers(len(cols)))
            delta = int(codes[g][j] - codes[g][i])
            if delta == 0:
                continue
            new_i, new_j = int(key[i]) + delta, int(key[j]) - delta
            if count.get(new_i, 0) or count.get(new_j, 0) or new_i == new_j:
                continue
            for k, d in ((int(key[i]), -1), (int(key[j]), -1), (new_i, 1), (new_j, 1)):
                count[k] = count.get(k, 0) + d
                distinct += (d > 0 and count[k] == 1) - (d < 0 and count[k] == 0)
            key[i], key[j] = new_i, new_j
            codes[g][[i, j]] = codes[g][[j, i]]
            cols[g][[i, j]] = cols[g][[j, i]]
            break


def parse_pairs(text: str | None, factors: dict) -> list[tuple[str, str]]:
    """Heat-map pairs from ``ROWS:COLUMNS[,ROWS:COLUMNS]`` (default :data:`HEATMAP_PAIRS`); pairs of a
    factor the grid does not vary are dropped, unknown names refused."""
    if text is None:
        pairs = list(HEATMAP_PAIRS)
    else:
        pairs = []
        for item in filter(None, (s.strip() for s in text.split(","))):
            a, sep, b = item.partition(":")
            if not sep or not a or not b or a == b:
                raise ValueError(f"--pairs {item!r}: ROWS:COLUMNS, two different factors, e.g. mu_bumper:offset_cm")
            for f in (a, b):
                if f not in LABELS:
                    raise ValueError(f"--pairs {item!r}: unknown factor {f!r}; known: {', '.join(LABELS)}")
            pairs.append((a, b))
    return [(a, b) for a, b in pairs if len(factors.get(a, ())) > 1 and len(factors.get(b, ())) > 1]


# ----- variants ----------------------------------------------------------------------------------------

# A comma starts a new override only where KEY= follows it (so list values keep theirs: slip=[1,2,3]).
_NEXT_OVERRIDE = re.compile(r",(?=\s*[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*\s*=)")


def parse_variant(text: str) -> tuple[str, list[str]]:
    """(name, overrides) of ``NAME=KEY=VALUE[,KEY=VALUE...]`` (``NAME=`` alone: no overrides). The
    overrides are ``--set`` assignments (``mpc.samples=32``, ``run.controller=lstm``,
    ``run.model_dir=DIR``, any setting), applied on top of the run's settings."""
    name, sep, rest = text.partition("=")
    name = name.strip()
    if not sep or not re.fullmatch(r"[A-Za-z0-9_.+-]+", name):
        raise ValueError(
            f"--variant {text!r}: NAME=KEY=VALUE[,KEY=VALUE...] (NAME of letters, digits, _.+-), e.g. "
            "--variant base= --variant k32=mpc.samples=32"
        )
    overrides = [o.strip() for o in _NEXT_OVERRIDE.split(rest) if o.strip()] if rest.strip() else []
    for o in overrides:
        if "=" not in o or not o.partition("=")[0].strip():
            raise ValueError(f"--variant {text!r}: override {o!r} must look like section.field=value")
    return name, overrides


def parse_variants(texts: Sequence[str]) -> list[tuple[str, list[str]]]:
    """Every ``--variant`` (default: one, ``base``, without overrides); names must differ."""
    variants = [parse_variant(t) for t in texts] or [("base", [])]
    names = [n for n, _ in variants]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"--variant names must differ: {', '.join(dup)} given twice")
    return variants


# ----- paths and variants' runs ----------------------------------------------------------------------

THESIS_PATHS = ("semicircle:3", "planner:s-turn", "planner:left-turn", "semicircle:4", "s-turn:1.5")
THESIS_ALL_PATHS = (
    "semicircle:3",
    "semicircle:5",
    "semicircle:7",
    "planner:straight",
    "planner:s-turn",
    "planner:left-turn",
    "semicircle:4",
    "s-turn:1.5",
)
PATH_SETS = {
    "thesis": THESIS_PATHS,
    "thesis-all": THESIS_ALL_PATHS,
    "planned": ("planner:straight", "planner:s-turn", "planner:left-turn"),
}


def resolve_paths(text: str, settings) -> dict[str, np.ndarray]:
    """{label: points} of a ``--paths`` list (see the module's docstring), in order, each once; the
    planner plans only the references named."""
    from pushjax.planning.planner import plan_from_origin  # the planner compiles: only when a path needs it

    labels = []
    for item in filter(None, (t.strip() for t in text.split(","))):
        for label in PATH_SETS.get(item, (item,)):
            if label not in labels:
                labels.append(label)
    if not labels:
        raise ValueError(f"--paths {text!r}: no path given")
    out = {}
    for label in labels:
        kind, _, name = label.partition(":")
        if kind != "planner":
            out[label] = parse(label)
            continue
        goals = {n.replace(" ", "-"): goal for n, goal in thesis.PLANNED_GOALS.items()}  # "left turn": left-turn
        goal = goals.get(name)
        if goal is None:
            known = ", ".join(f"planner:{n.replace(' ', '-')}" for n in thesis.PLANNED_GOALS)
            raise ValueError(f"--paths {label}: unknown planner reference; known: {known}")
        plan = plan_from_origin(settings, goal)
        if not plan.found:
            raise RuntimeError(f"planner found no path for {label} to {goal}: {plan.message}")
        out[label] = plan.block_path
    return out


def variant_settings(base: list[str], controller: str | None, overrides: list[str], cpu: bool):
    """(settings, the per-controller overrides added) of a variant: ``base`` (the run's --set),
    ``controller`` (None: base's), then the variant's ``overrides``, then
    :func:`experiments.thesis.controller_overrides` of the controller it ends with, less any field
    that ``base`` or the variant names."""
    s = config_lib.override(Settings(), base)
    if controller:
        s = dataclasses.replace(s, run=dataclasses.replace(s.run, controller=controller))
    s = config_lib.override(s, overrides)
    extra = thesis.controller_overrides(s.run.controller, list(base) + list(overrides), cpu=cpu)
    return (config_lib.override(s, extra) if extra else s), extra


def run_variant(settings, labels, conds, refs, limits, v: Variations, paths, factor_names, step_calls, workers):
    """(runs, logs, MPC step times, wall times) of one variant: every loop in one batched run, scored,
    then its MPC step timed (:func:`step_ms`)."""
    env = PushEnv(settings.scene, settings.sim)
    mpc = build_mpc(settings)
    loop = ClosedLoop(env, mpc, settings.run.goal_tolerance, settings.run.chunk, mocap=settings.run.mocap)
    t0 = time.perf_counter()
    logs = loop.run([refs[label] for label in labels], max_time=[limits[label] for label in labels], variations=v)
    t1 = time.perf_counter()
    scores = score_all(logs, [paths[label] for label in labels], settings.run.goal_tolerance, workers)
    t2 = time.perf_counter()
    step = step_ms(mpc, env, refs[labels[0]], step_calls) if step_calls > 0 else None
    runs = [
        {"path": label, "condition": c["name"], **{k: c[k] for k in factor_names}, **m}
        for label, c, m in zip(labels, conds * len(paths), scores)
    ]
    timings = {"loop_s": t1 - t0, "score_s": t2 - t1, "devices": loop.last_batch["devices"]}
    return runs, logs, step, timings


# ----- scoring and timing ------------------------------------------------------------------------------


def score_all(logs: list[dict], paths: list[np.ndarray], tol: float, workers: int | None = None) -> list[dict]:
    """:func:`pushjax.closed_loop.score` of each log against its path; the metrics in ``workers``
    processes (default: half the CPU cores, at most 8) from :data:`PARALLEL_FROM` logs on. Workers are
    spawned, not forked (this process holds JAX's threads), and see no accelerator."""
    jobs = [(log["block"][:, :2], log["slide"], path, log["lost"] != 0, tol) for log, path in zip(logs, paths)]
    if workers is None:
        workers = min(8, (os.cpu_count() or 1) // 2)
    if workers <= 1 or len(jobs) < PARALLEL_FROM:
        out = [metrics.episode_metrics(*job) for job in jobs]
    else:
        with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
            out = list(pool.map(_common.episode_metrics_job, jobs, chunksize=max(1, len(jobs) // (4 * workers))))
    return [{**m, **log_fields(log)} for m, log in zip(out, logs)]


def step_ms(mpc, env, reference, calls: int = 50, warmup: int = 3) -> dict:
    """A variant's MPC step on this machine: ``mpc.step`` on a representative observation (the block
    centred on the bumper, pushing straight at 0.5 m/s, ``reference``), ``warmup`` calls (the compile)
    then ``calls`` timed ones, each until its command is ready: median, min and 90th percentile, ms."""
    import jax

    from pushjax import registry

    hist = _common.pushing_history(max(1, mpc.model.history_size))
    name = getattr(mpc.model, "name", "")
    if name in registry.MODELS and registry.model(name).needs_env:  # the MJX oracle rolls out the simulator
        hist = hist.replace(sim_state=env.reset(0.0, 0.0))
    holder = {"s": mpc.init(history=hist)}

    def call():
        u, holder["s"], _ = mpc.step(holder["s"], hist, reference)  # the step consumes its state
        jax.block_until_ready(u)

    for _ in range(warmup):
        call()
    samples = []
    for _ in range(calls):
        t = time.perf_counter()
        call()
        samples.append(1e3 * (time.perf_counter() - t))
    return {
        "median": statistics.median(samples),
        "min": min(samples),
        "p90": float(np.percentile(samples, 90)),
        "calls": calls,
    }


# ----- tables ------------------------------------------------------------------------------------------


def stats(runs: list[dict]) -> dict:
    """Success, PTE and DFC (mean and median), goal error (median; max over the successes) of ``runs``."""
    out = {"runs": len(runs), "successes": int(sum(bool(r["success"]) for r in runs))}
    out["success_rate"] = out["successes"] / len(runs) if runs else None
    for key in ("pte_m", "dfc_m"):
        v = [r[key] for r in runs]
        out[key] = {"mean": float(np.mean(v)) if v else None, "median": float(np.median(v)) if v else None}
    goal = [r["goal_error_m"] for r in runs]
    won = [r["goal_error_m"] for r in runs if r["success"]]
    out["goal_error_m"] = {
        "median": float(np.median(goal)) if goal else None,
        "max_success": float(max(won)) if won else None,
    }
    return out


def level_text(v) -> str:
    return str(v) if isinstance(v, (bool, str)) or v is None else f"{v:g}"


def group_stats(runs: list[dict], keys: Sequence[str], order: dict) -> list[dict]:
    """:func:`stats` per distinct value of ``keys`` (each row names them), in the order of
    ``order[key]`` (a sequence of each key's values)."""
    groups: dict = {}
    for r in runs:
        groups.setdefault(tuple(r[k] for k in keys), []).append(r)
    rank = lambda k, v: list(order[k]).index(v) if v in order[k] else len(order[k])
    ordered = sorted(groups, key=lambda g: tuple(rank(k, v) for k, v in zip(keys, g)))
    return [{**dict(zip(keys, g)), **stats(groups[g])} for g in ordered]


def variant_tables(runs: list[dict], factors: dict, pairs: Sequence[tuple[str, str]], paths: Sequence[str]) -> dict:
    """Everything reported of one variant: overall, per path, per factor level (over paths), per cell
    of each pair (``path`` x its two levels, and over paths, ``path`` = "all") and the worst cell
    (the lowest success rate over the cells of every path and pair; ties: the higher mean PTE).
    ``runs``: one dict per loop with its ``path``, its level of each factor and its metrics."""
    order = {"path": list(paths), **factors}
    varied = [f for f in factors if len(factors[f]) > 1]
    cells = {}
    for a, b in pairs:
        per_path = group_stats(runs, ("path", a, b), order)
        pooled = [{"path": "all", **row} for row in group_stats(runs, (a, b), order)]
        cells[f"{a}:{b}"] = per_path + pooled
    candidates = [(key, c) for key, rows in cells.items() for c in rows if c["path"] != "all"]
    worst = None
    if candidates:
        key, c = min(candidates, key=lambda kc: (kc[1]["success_rate"], -kc[1]["pte_m"]["mean"]))
        worst = {"pair": key, **c}
    return {
        "overall": stats(runs),
        "per_path": group_stats(runs, ("path",), order),
        "per_level": {f: group_stats(runs, (f,), order) for f in varied},
        "cells": cells,
        "worst_cell": worst,
    }


def _cm(v) -> str:
    return "-" if v is None else f"{100 * v:.2f}"


def _rate(row) -> str:
    if not row["runs"]:
        return "-"
    text = f"{100 * row['success_rate']:.0f}% ({row['successes']}/{row['runs']})"
    return f"**{text}**" if row["success_rate"] < SUCCESS_MARK else text


def _cell(row) -> str:
    """A table cell: success, then mean PTE / mean DFC / median goal error (cm)."""
    return (
        f"{_rate(row)}; {_cm(row['pte_m']['mean'])} / {_cm(row['dfc_m']['mean'])} / "
        f"{_cm(row['goal_error_m']['median'])}"
    )


def markdown(variants: list[dict], pairs: Sequence[tuple[str, str]]) -> str:
    """The variants side by side: overall (with the MPC step time), per path, per factor level, per
    cell and the worst cells. Success rates below :data:`SUCCESS_MARK` are bold."""
    names = [v["name"] for v in variants]
    lines = [
        "## Variants",
        "",
        "| variant | controller | overrides | MPC step (ms, median) | success | PTE mean / median (cm) | "
        "DFC mean / median (cm) | goal error median / max of successes (cm) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for v in variants:
        o, ms = v["tables"]["overall"], v.get("step_ms")
        lines.append(
            f"| {v['name']} | {v['controller']} | `{' '.join(v['overrides']) or '-'}` | "
            f"{'-' if not ms else format(ms['median'], '.2f')} | {_rate(o)} | "
            f"{_cm(o['pte_m']['mean'])} / {_cm(o['pte_m']['median'])} | "
            f"{_cm(o['dfc_m']['mean'])} / {_cm(o['dfc_m']['median'])} | "
            f"{_cm(o['goal_error_m']['median'])} / {_cm(o['goal_error_m']['max_success'])} |"
        )
    head = "| " + " | ".join(names) + " |"
    what = "success; PTE mean / DFC mean / goal error median, cm"
    lines += ["", f"## Per path ({what})", "", "| path " + head, "|---" * (len(names) + 1) + "|"]
    for i, row in enumerate(variants[0]["tables"]["per_path"]):
        lines.append(f"| {row['path']} | " + " | ".join(_cell(v["tables"]["per_path"][i]) for v in variants) + " |")
    lines += ["", f"## Per factor level (over paths; {what})", "", "| factor | level " + head]
    lines.append("|---" * (len(names) + 2) + "|")
    for f, rows in variants[0]["tables"]["per_level"].items():
        for i, row in enumerate(rows):
            cells = " | ".join(_cell(v["tables"]["per_level"][f][i]) for v in variants)
            lines.append(f"| {LABELS.get(f, f)} | {level_text(row[f])} | {cells} |")
    for a, b in pairs:
        key = f"{a}:{b}"
        lines += ["", f"## Per cell: {LABELS.get(a, a)} x {LABELS.get(b, b)} ({what})", ""]
        lines += [f"| path | {a} | {b} " + head, "|---" * (len(names) + 3) + "|"]
        for i, row in enumerate(variants[0]["tables"]["cells"][key]):
            cells = " | ".join(_cell(v["tables"]["cells"][key][i]) for v in variants)
            lines.append(f"| {row['path']} | {level_text(row[a])} | {level_text(row[b])} | {cells} |")
    lines += ["", "## Worst cell per variant", ""]
    for v in variants:
        w = v["tables"]["worst_cell"]
        if w is None:
            lines.append(f"* {v['name']}: no cells (no heat-map pair varies in this grid)")
            continue
        a, b = w["pair"].split(":")
        lines.append(
            f"* {v['name']}: {w['path']}, {a}={level_text(w[a])}, {b}={level_text(w[b])}: {_rate(w)}, "
            f"PTE {_cm(w['pte_m']['mean'])} cm, DFC {_cm(w['dfc_m']['mean'])} cm"
        )
    return "\n".join(lines) + "\n"


# ----- heat maps ---------------------------------------------------------------------------------------


def heatmap_panel(cells: list[dict], a: str, b: str, factors: dict, path: str = "all", title: str = "") -> dict:
    """One panel of :func:`pushjax.plots.plot_heatmaps`: success rate per level of ``a`` (rows) and
    ``b`` (columns) on ``path`` ("all": over paths), NaN where a cell has no loops."""
    rows, cols = list(factors[a]), list(factors[b])
    rate, n = np.full((len(rows), len(cols)), np.nan), np.zeros((len(rows), len(cols)), int)
    succ = np.zeros_like(n)
    for c in cells:
        if c["path"] == path and c[a] in rows and c[b] in cols:
            i, j = rows.index(c[a]), cols.index(c[b])
            rate[i, j], n[i, j], succ[i, j] = c["success_rate"], c["runs"], c["successes"]
    return {
        "title": title,
        "values": rate,
        "counts": n,
        "successes": succ,
        "row_labels": [level_text(v) for v in rows],
        "col_labels": [level_text(v) for v in cols],
        "ylabel": LABELS.get(a, a),
        "xlabel": LABELS.get(b, b),
    }


def plot_heatmaps(variants: list[dict], factors: dict, pairs, paths: Sequence[str], out) -> list:
    """``heatmap.png``: success per cell over every path, one row per variant, one column per pair;
    ``heatmap_paths.png``: the same per path (a row per path, a column per variant and pair). Cells
    below :data:`SUCCESS_MARK` are outlined. Returns the files written."""
    from pushjax.plots import plot_heatmaps as draw

    if not pairs:
        return []
    grid = [
        [
            heatmap_panel(v["tables"]["cells"][f"{a}:{b}"], a, b, factors, title=f"{v['name']}: every path")
            for a, b in pairs
        ]
        for v in variants
    ]
    title = f"success rate per cell (outlined: below {100 * SUCCESS_MARK:.0f}%)"
    files = [draw(grid, out / "heatmap.png", title, SUCCESS_MARK)]
    if len(paths) > 1:
        per_path = [
            [
                heatmap_panel(v["tables"]["cells"][f"{a}:{b}"], a, b, factors, p, f"{v['name']}: {p}")
                for v in variants
                for a, b in pairs
            ]
            for p in paths
        ]
        files.append(draw(per_path, out / "heatmap_paths.png", title + ", per path", SUCCESS_MARK))
    return files


def expected_loops(levels: dict, pairs: Sequence[tuple[str, str]], n_paths: int, total: int = 600) -> int:
    """Loops per path of a sampled grid: at least ``total`` over the paths, rounded up to a multiple of
    every group's joint levels (:func:`factor_groups`; 60 for issue 26's grid and heat maps), so that
    each level and each cell of a heat map occurs equally often."""
    unit = math.lcm(*(math.prod(len(levels[f]) for f in g) for g in factor_groups(list(levels), pairs)))
    return unit * math.ceil(total / (unit * max(1, n_paths)))
