"""Subcommands of the model layer: ``train`` and ``evaluate``."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from pushjax import config as config_lib
from pushjax import registry
from pushjax import train as train_lib
from pushjax.models import checkpoint, evaluate
from pushjax.outputs import check_out_file
from pushjax.settings import Settings


def _train(args) -> int:
    overrides = (train_lib.small_overrides(args.model) if args.small else []) + list(args.set or [])
    if args.steps is not None:
        overrides.append(f"train.steps={args.steps}")
    # The GP fits its hyperparameters (model.gp.fit_steps, train.seed) and the stable model's slip law
    # is a least-squares fit: the networks' optimiser settings do not reach them.
    fit = registry.model(args.model).fit
    kept = None if fit == "network" else {"gp": ("train.seed=",)}.get(fit, ())
    ignored = [o for o in args.set or [] if o.startswith("train.") and not o.startswith(kept or ())]
    ignored += ["--steps"] if args.steps is not None else []
    if kept is not None and ignored:
        print(
            f"pushjax train {args.model}: note: {', '.join(ignored)} apply to the networks only; "
            f"the {args.model} model ignores them"
            + (f" (its fit: model.{args.model}.fit_steps)" if fit == "gp" else ""),
            file=sys.stderr,
        )
    settings = config_lib.load(Settings, args.config, overrides)
    summary = train_lib.train(args.model, args.data, args.out, settings, resume=not args.fresh, progress=not args.quiet)
    if args.json:
        print(json.dumps(summary, indent=2))
    elif fit == "slip":
        slip = ",".join(f"{c:.6g}" for c in summary["slip"])
        print(
            f"fitted the {args.model} model's slip law in {summary['wall_s']:.1f} s: slip = [{slip}], residual "
            f"{100 * summary['rms_m']:.4g} cm per period; model in {summary['out']}. Use it with "
            f"--set run.model_dir={summary['out']} or --set model.{args.model}.slip=[{slip}]"
        )
    else:
        sps = summary["samples_per_s"]
        print(
            f"trained {summary['model']} in {summary['wall_s']:.1f} s"
            f"{f' ({sps:,.0f} samples/s)' if sps else ''}; final loss {summary['final_loss']:.4g}; "
            f"model in {summary['out']}, loss curve {summary['loss_curve']}"
        )
    return 0


def _evaluate(args) -> int:
    checkpoint.read_spec(args.model)  # a model directory, before any output is placed in it

    if args.samples < 1 or args.starts < 1:
        raise ValueError(f"--samples {args.samples} and --starts {args.starts} must each be at least 1")
    if not all(math.isfinite(d) and d > 0 for d in args.distances + args.full_min):
        raise ValueError(f"--distances {args.distances} and --full-min {args.full_min} must be positive metres")
    plot = str(check_out_file(args.plot if args.plot is not None else Path(args.model) / "rollouts.png", "--plot"))
    out = check_out_file(args.out if args.out else Path(args.model) / "evaluation.json")
    report = evaluate.evaluate_dir(
        args.model,
        args.data,
        tuple(args.distances),
        args.samples,
        args.starts,
        args.seed,
        plot=plot,
        full_min=tuple(args.full_min),
    )
    out.write_text(json.dumps(report, indent=2))
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        rows = evaluate.summary_rows(report["models"])
        cols = list(rows[0])
        print("  ".join(f"{c:>14}" for c in cols))
        for r in rows:
            print("  ".join(f"{r[c]:>14.4g}" if isinstance(r[c], float) else f"{str(r[c]):>14}" for c in cols))
        print(f"wrote {out}" + (f" and {report['plot']}" if report["plot"] else ""), file=sys.stderr)
    return 0


def register(sub, common) -> None:
    p = sub.add_parser(
        "train", parents=[common], help="train a pushing dynamics model on a dataset (stable: fit its slip law)"
    )
    p.add_argument("model", choices=registry.TRAINABLE)
    p.add_argument("--data", required=True, metavar="DIR", help="dataset from `pushjax generate`")
    p.add_argument("--out", required=True, metavar="DIR", help="model directory (resumes if it holds a run)")
    p.add_argument("--small", action="store_true", help="a small model and few steps (CPU, tests)")
    p.add_argument("--steps", type=int, default=None, help="shorthand for --set train.steps=N")
    p.add_argument("--fresh", action="store_true", help="ignore an earlier run in --out")
    p.add_argument("--json", action="store_true", help="print a machine-readable summary")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(handler=_train)

    p = sub.add_parser("evaluate", parents=[common], help="single- and multi-step errors of a trained model")
    p.add_argument("--model", required=True, metavar="DIR", help="model directory from `pushjax train`")
    p.add_argument("--data", required=True, metavar="DIR", help="dataset (its test split is used)")
    p.add_argument("--distances", type=float, nargs="+", default=[0.5, 4.0], help="rollout lengths, m of block travel")
    p.add_argument(
        "--full-min",
        type=float,
        nargs="*",
        default=[4.0],
        metavar="M",
        help="also roll out every whole test trajectory at least M m long (key 'M+'; thesis Table 5.2)",
    )
    p.add_argument("--samples", type=int, default=2000, help="single-step samples")
    p.add_argument("--starts", type=int, default=8, help="rollout starts per test trajectory and distance")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--plot", metavar="FILE.png", default=None, help="default: MODEL/rollouts.png")
    p.add_argument("--out", metavar="FILE.json", default=None, help="default: MODEL/evaluation.json")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(handler=_evaluate)
