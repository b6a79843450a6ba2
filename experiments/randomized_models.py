"""Learned models trained on nominal vs domain-randomized data, judged on held-out physics (issue 26).

Does the LSTM's history let it infer the block's physics? Each ``--model`` is evaluated on the
held-out split of each ``--data`` set with :func:`pushjax.models.evaluate.evaluate` (the thesis'
single-step and multi-step errors, the same sampled rows for every model), and, on a set whose
trajectories drew their physics (``data.randomize``), once more per bin of each drawn parameter
(block-bumper friction, block-ground friction, block mass): a model that infers the physics keeps
its error flat across the bins, one that learned the nominal world grows where the physics departs.

    pushjax generate --out results/rand_data --set data.randomize.friction_block_bumper=[0.3,0.8] \\
        --set data.randomize.friction_block_ground=[0.3,0.8] --set data.randomize.mass_scale=[0.5,2]
    pushjax train lstm --data results/rand_data --out results/lstm_rand
    python -m experiments.randomized_models --data nominal=results/data --data randomized=results/rand_data \\
        --model nominal=pushjax/assets/lstm_small --model randomized=results/lstm_rand --out results/rand_models

Prints the tables and writes ``randomized_models.json`` and ``.md`` under ``--out``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from experiments import _common
from pushjax import data as data_lib
from pushjax import registry
from pushjax.models import checkpoint, evaluate, factory

# Bin edges per drawn parameter (values outside the first and last edge join the end bins).
BINS = {
    "friction_block_bumper": (0.3, 0.45, 0.65, 0.8),
    "friction_block_ground": (0.3, 0.45, 0.65, 0.8),
    "mass_scale": (0.5, 0.8, 1.25, 2.0),
}
GROUPS = ("0.5", "4", "4+")  # the multi-step groups reported (window lengths and whole trajectories)


def parse_named(values: list[str], option: str) -> dict[str, str]:
    """``["NAME=PATH", ...]`` as ``{NAME: PATH}``; SystemExit naming ``option`` on a malformed or repeated entry."""
    out = {}
    for v in values:
        name, sep, path = v.partition("=")
        if not sep or not name or not path:
            raise SystemExit(f"{option} {v!r}: expected NAME=PATH")
        if name in out:
            raise SystemExit(f"{option} {name!r} given twice")
        out[name] = path
    return out


def bin_label(edges: tuple[float, ...], value: float) -> str:
    """The label ``"lo-hi"`` of ``value``'s bin among ``edges``."""
    k = int(np.clip(np.searchsorted(edges, value, side="right") - 1, 0, len(edges) - 2))
    return f"{edges[k]:g}-{edges[k + 1]:g}"


def summary(single: np.ndarray, groups: dict[str, np.ndarray]) -> dict:
    """One table row: mean single-step and per-group multi-step errors (cm) of per-sample errors (m)."""
    out = {"single_cm": float(single.mean() * 100.0) if len(single) else None, "single_n": len(single)}
    for g, errs in groups.items():
        out[f"{g}m_cm"] = float(errs.mean() * 100.0) if len(errs) else None
        out[f"{g}m_n"] = len(errs)
    return out


def evaluate_set(models: dict, test: list, args) -> dict:
    """``{"overall": {model: row}, "bins": {param: {bin: {model: row}}}}`` on the trajectories ``test``.

    Every model is rolled out once per group on the same sampled rows; a bin's row averages the
    rollouts (and single-step rows) of the trajectories in it.
    """
    plan = evaluate.make_plan(test, (0.5, 4.0), args.samples, args.starts, args.seed)
    groups = {g: picks for g, picks in plan.groups().items() if g in GROUPS}
    errors = {}
    for name, (model, params) in models.items():
        single = evaluate.single_step_errors(model, params, test, plan.single)
        errors[name] = (single, {g: evaluate.rollout_errors(model, params, test, p) for g, p in groups.items()})
    out = {"trajectories": len(test), "overall": {n: summary(*e) for n, e in errors.items()}, "bins": {}}
    for param in [p for p in BINS if all(t.physics and p in t.physics for t in test)]:
        labels = np.array([bin_label(BINS[param], t.physics[param]) for t in test])
        out["bins"][param] = {}
        for label in sorted(set(labels)):
            inside = labels == label
            cell = {"trajectories": int(inside.sum())}
            for name, (single, errs) in errors.items():
                cell[name] = summary(
                    single[inside[plan.single[:, 0]]], {g: e[inside[groups[g][:, 0]]] for g, e in errs.items()}
                )
            out["bins"][param][label] = cell
    return out


def markdown(results: dict) -> str:
    lines = ["# Models on held-out physics (cm; mean error of the block position)", ""]
    for set_name, r in results["sets"].items():
        lines += [f"## {set_name} ({r['trajectories']} held-out trajectories)", ""]
        cols = ["model", "single_cm"] + [f"{g}m_cm" for g in GROUPS]
        lines += ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        for name, rw in r["overall"].items():
            lines.append("| " + " | ".join([name] + [_fmt(rw.get(c)) for c in cols[1:]]) + " |")
        for param, bins in r["bins"].items():
            names = list(r["overall"])
            lines += ["", f"0.5 m windows by {param} (n trajectories):", ""]
            lines += ["| bin | n | " + " | ".join(names) + " |", "|" + "---|" * (len(names) + 2)]
            for label, b in bins.items():
                vals = [_fmt(b[n].get("0.5m_cm")) for n in names]
                lines.append(f"| {label} | {b['trajectories']} | " + " | ".join(vals) + " |")
        lines.append("")
    return "\n".join(lines)


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.3f}"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", action="append", required=True, help="NAME=DIR of a dataset (repeatable)")
    p.add_argument("--model", action="append", default=[], help="NAME=DIR of a trained model (repeatable)")
    p.add_argument("--baselines", action="store_true", help="also the stable-push and constant-velocity baselines")
    p.add_argument("--samples", type=int, default=2000, help="single-step rows per set (and per bin)")
    p.add_argument("--starts", type=int, default=4, help="window rollouts per trajectory")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="results/randomized_models")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    sets = parse_named(args.data, "--data")
    named = parse_named(args.model, "--model")
    if not named and not args.baselines:
        raise SystemExit("nothing to evaluate: give --model NAME=DIR and/or --baselines")
    models = {}
    for name, directory in named.items():
        model, params, _ = checkpoint.load(directory)
        models[name] = (model, params)
    first = next(iter(models.values()), (None, None))[0]
    if args.baselines:
        ref = first if first is not None else None
        for base in registry.BASELINES:
            kw = {"dt": ref.dt, "car_params": ref.car_params} if ref is not None else {}
            models[base] = (factory.build(base, **kw), None)
    results = {"device": _common.device_info(), "models": named, "data": sets, "sets": {}}
    for set_name, directory in sets.items():
        test = data_lib.load(directory).split("test")
        if not test:
            raise SystemExit(f"--data {set_name}={directory}: the dataset has no held-out (test) trajectories")
        results["sets"][set_name] = evaluate_set(models, test, args)
        print(f"{set_name}: {len(test)} held-out trajectories evaluated", flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    text = markdown(results)
    (out / "randomized_models.md").write_text(text)
    _common.write_json(out, "randomized_models", results, quiet=True)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
