"""One GPU run of the model layer: data, training, held-out evaluation, one archive (thesis Tables 5.1/5.2).

Stages, each in its own process under its own time budget (a crash, hang or timeout in one loses only
that stage; results are written after every stage):

1. ``data``: the default dataset of ``pushjax generate`` (536 trajectories, seed 0, one shard);
2. ``baselines``: the stable-push and constant-velocity models on the held-out split;
3. ``gp``, ``lstm``, ``transformer``: training (wall time, compile time, steady ms per step,
   samples/s), then the same held-out evaluation: single-step error, multi-step errors over 0.5 m and
   4 m windows and over whole trajectories of 4 m or more (definitions: ``pushjax.models.evaluate``).

Outputs under ``--out`` (few files, as the device returns at most a few): ``models_gpu.json``,
``models_gpu.md`` (table against the thesis and the < 0.4 cm target), ``rollouts.png`` (whole-trajectory
rollouts of every model), ``loss_curves.png`` and ``models_gpu.tar.gz`` (checkpoints without optimiser
state, training logs, per-stage results and logs, the dataset manifest). Working files (the dataset)
go to ``--work`` (default: a temporary directory outside ``--out``).

    python -m experiments.models_gpu --out $OUT/models                 # one H100: at most ~9 minutes
    python -m experiments.models_gpu --out results/models_cpu --small  # CPU: tiny data and models
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tarfile
import tempfile
import time
import traceback
from pathlib import Path

from experiments import _common
from pushjax import registry

# The run order: one training stage per learned model of pushjax.registry, those not trained by
# gradient steps (the GP: it fits in seconds) first.
STAGES = ("data", "baselines") + tuple(sorted(registry.LEARNED, key=lambda m: registry.model(m).network))
# Seconds per stage (process start, compiles and evaluation included) and for the whole run.
BUDGETS = {"data": 110, "baselines": 35, "gp": 70, "lstm": 165, "transformer": 140}
SMALL_BUDGETS = {"data": 240, "baselines": 90, "gp": 150, "lstm": 150, "transformer": 150}
EVAL_RESERVE = {"gp": 0, "lstm": 40, "transformer": 40}  # of a training stage's budget, kept for evaluation
# A learned model of the registry that these tables do not name yet: its stage's budget (either size) and reserve.
NEW_BUDGET, NEW_RESERVE = 150, 40
# Extra models trained in a stage after its main one: (name, overrides). The first-order GP (the
# thesis' GP) drifts less over long rollouts than the default GP with the velocity input (CPU).
VARIANTS = {"gp": [("gp_first_order", ["model.gp.velocity_input=false"])]}
STEPS = {"lstm": 2000, "transformer": 2000}
SMALL_STEPS = {"lstm": 150, "transformer": 150}
# --small: planar car, 16 short episodes (about a minute of MJX on a 2-core CPU).
SMALL_DATA = [
    "scene.car_model=planar",
    "sim.max_steps=2500",
    "data.trajectories=16",
    "data.shard_size=16",
    "data.chunk_steps=50",
    "data.test_fraction=0.25",
]
FULL_DATA = ["data.trajectories=536", "data.seed=0", "data.shard_size=536"]
THESIS = {"lstm": {"single": 0.21, "0.5": 0.366, "4+": 0.434}, "gp": {"single": 0.03, "0.5": 0.288, "4+": 17.603}}
TARGET_CM = 0.4


def log(msg: str) -> None:
    print(f"[models_gpu {time.strftime('%H:%M:%S')}] {msg}", flush=True)


# ----------------------------------------------------------------------------------------------------
# Stages (run in a child process: ``--stage NAME``)


def _eval_settings(args):
    if args.small:
        return {"distances": (0.5, 2.0), "full_min": (2.0,), "samples": 500, "starts": 4}
    return {"distances": (0.5, 4.0), "full_min": (4.0,), "samples": 5000, "starts": 10}


def _evaluate(model, params, data_dir, ev) -> tuple[dict, dict]:
    """(errors without paths, paths of the plotted group as JSON lists)."""
    from pushjax import data as data_lib
    from pushjax.models import evaluate

    test = data_lib.load(data_dir).split("test")
    plan = evaluate.make_plan(test, ev["distances"], ev["samples"], ev["starts"], seed=0, full_min=ev["full_min"])
    r = evaluate.evaluate(model, params, test, plan, keep_paths=6)
    paths = {}
    for key, m in r["multi_step"].items():
        if m.get("paths"):
            paths = {
                "group": key,
                "paths": [
                    {"traj": p["traj"], "t0": p["t0"], "true": p["true"].tolist(), "pred": p["pred"].tolist()}
                    for p in m["paths"]
                ],
            }
    return evaluate.strip_paths({"m": r})["m"], paths


def stage_data(args, work: Path) -> dict:
    from pushjax import config as config_lib
    from pushjax.settings import Settings
    from pushjax.sim import generate as gen

    settings = config_lib.override(Settings(), SMALL_DATA if args.small else FULL_DATA)
    t = time.perf_counter()
    summary = gen.generate(work / "data", settings, progress=False)
    return {"wall_s": time.perf_counter() - t, "summary": summary, "overrides": SMALL_DATA if args.small else FULL_DATA}


def stage_baselines(args, work: Path, data_dir: Path) -> dict:
    from pushjax import car as car_lib
    from pushjax import config as config_lib
    from pushjax import data as data_lib
    from pushjax.models import factory

    ds = data_lib.load(data_dir)
    car = config_lib.from_dict(car_lib.CarParams, ds.manifest.get("config", {}).get("scene", {}).get("car", {}))
    out, paths = {}, {}
    for name in _common.BASELINES:
        t = time.perf_counter()
        errors, paths[name] = _evaluate(
            factory.build(name, dt=ds.dt, car_params=car), None, data_dir, _eval_settings(args)
        )
        out[name] = {"errors": errors, "eval_s": time.perf_counter() - t}
        log(f"{name}: {_brief(errors)}")
    return {"models": out, "paths": paths}


def stage_model(args, work: Path, data_dir: Path, name: str, budget: float, t_start: float) -> dict:
    from pushjax import config as config_lib
    from pushjax import train as train_lib
    from pushjax.models import checkpoint
    from pushjax.settings import Settings

    steps = (SMALL_STEPS if args.small else STEPS).get(name)
    overrides = (train_lib.small_overrides(name) if args.small else []) + list(args.set)
    if steps is not None and not any(o.startswith("train.steps=") for o in args.set):
        overrides.append(f"train.steps={steps}")
    settings = config_lib.override(Settings(), overrides)
    mdir = work / "models" / name
    limit = budget - EVAL_RESERVE.get(name, NEW_RESERVE) - (time.time() - t_start)
    log(f"train {name}: {overrides[-1] if steps else 'GP fit'}, time limit {limit:.0f} s")
    network = registry.model(name).network  # a time limit stops gradient steps; the GP's fit runs whole
    summary = train_lib.train(
        name, data_dir, mdir, settings, resume=False, progress=False, time_limit_s=limit if network else None
    )
    timing = (
        ""
        if summary.get("step_ms") is None
        else f", compile {summary['compile_s']:.1f} s, {summary['step_ms']:.1f} ms/step, {summary['steps_done']} steps"
    )
    log(f"trained {name}: {summary['wall_s']:.1f} s{timing}, {summary['samples_per_s'] or 0:,.0f} samples/s")
    model, params, _ = checkpoint.load(mdir)
    t = time.perf_counter()
    errors, paths = _evaluate(model, params, data_dir, _eval_settings(args))
    log(f"{name}: {_brief(errors)}")
    record = {
        "models": {
            name: {
                "train": summary,
                "errors": errors,
                "eval_s": time.perf_counter() - t,
                "config": config_lib.to_dict(getattr(settings.model, name)),
                "train_config": config_lib.to_dict(settings.train),
            }
        },
        "paths": {name: paths},
    }
    # Written now, so that a variant that runs out of time does not lose the main model's result.
    (work / "results" / f"{name}.json").write_text(
        json.dumps({"stage": name, "status": "ok", **record}, default=_json_default)
    )
    for vname, extra in VARIANTS.get(name, []):
        try:
            vs = config_lib.override(settings, extra)
            vdir = work / "models" / vname
            t = time.perf_counter()
            vsum = train_lib.train(name, data_dir, vdir, vs, resume=False, progress=False)
            model, params, _ = checkpoint.load(vdir)
            errors, paths = _evaluate(model, params, data_dir, _eval_settings(args))
            log(f"{vname}: trained in {vsum['wall_s']:.1f} s; {_brief(errors)}")
            record["models"][vname] = {
                "train": vsum,
                "errors": errors,
                "eval_s": time.perf_counter() - t,
                "config": config_lib.to_dict(getattr(vs.model, name)),
                "overrides": extra,
            }
            record["paths"][vname] = paths
        except Exception as e:  # noqa: BLE001  (one failed variant must not lose the others)
            log(f"variant {vname} failed: {type(e).__name__}: {e}")
    return record


def _brief(errors: dict) -> str:
    parts = [f"single {errors['single_step_cm']:.3f} cm"]
    for k, m in errors["multi_step"].items():
        if m["n"]:
            parts.append(f"{k} m: mean {m['mean_cm']:.3f} / final {m['final_cm']:.3f} cm (n={m['n']})")
    return "; ".join(parts)


def run_stage(args) -> int:
    t_start = time.time()
    work = Path(args.work)
    res_dir = work / "results"
    res_dir.mkdir(parents=True, exist_ok=True)
    data_dir = Path(args.data) if args.data else work / "data"
    record = {"stage": args.stage, "status": "failed"}
    try:
        record["device"] = _common.device_info()
        if args.stage == "data":
            record.update(stage_data(args, work))
        elif args.stage == "baselines":
            record.update(stage_baselines(args, work, data_dir))
        else:
            record.update(stage_model(args, work, data_dir, args.stage, args.budget, t_start))
        record["status"] = "ok"
    except Exception as e:  # noqa: BLE001  (recorded, so that the other stages' results survive)
        record["error"] = f"{type(e).__name__}: {e}"
        record["traceback"] = traceback.format_exc()[-4000:]
        log(f"stage {args.stage} failed: {record['error']}")
    record["stage_s"] = time.time() - t_start
    (res_dir / f"{args.stage}.json").write_text(json.dumps(record, indent=1, default=_json_default))
    return 0 if record["status"] == "ok" else 1


def _json_default(v):
    import numpy as np

    if isinstance(v, (np.generic, np.ndarray)):
        return v.tolist()
    return str(v)


# ----------------------------------------------------------------------------------------------------
# The driver


def run_child(args, stage: str, budget: float, work: Path) -> dict:
    # The child finds the package as this process did (the same working directory and environment).
    cmd = [
        sys.executable,
        "-m",
        "experiments.models_gpu",
        "--stage",
        stage,
        "--work",
        str(work),
        "--budget",
        f"{budget:.1f}",
        "--out",
        args.out,
    ] + (["--small"] if args.small else [])
    if args.data:
        cmd += ["--data", args.data]
    for s in args.set:
        cmd += ["--set", s]
    env = dict(os.environ)
    env.setdefault("JAX_COMPILATION_CACHE_DIR", str(work / "jax_cache"))
    env.setdefault("TQDM_DISABLE", "1")
    (work / "logs").mkdir(parents=True, exist_ok=True)
    result_file = work / "results" / f"{stage}.json"
    if result_file.exists():
        result_file.unlink()
    t = time.time()
    with open(work / "logs" / f"{stage}.log", "w") as logf:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, bufsize=1)
        import threading

        def pump():
            for line in proc.stdout:
                logf.write(line)
                if not _noise(line):
                    sys.stdout.write(f"  {stage}| {line}")
                    sys.stdout.flush()

        th = threading.Thread(target=pump, daemon=True)
        th.start()
        try:
            proc.wait(timeout=budget + 15.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            th.join(timeout=5)
            partial = json.loads(result_file.read_text()) if result_file.exists() else {}
            return {
                **partial,
                "stage": stage,
                "status": "timeout",
                "stage_s": time.time() - t,
                "error": f"killed after {budget + 15:.0f} s (budget {budget:.0f} s)"
                + ("; the stage's first results were kept" if partial else ""),
            }
        th.join(timeout=5)
    if result_file.exists():
        return json.loads(result_file.read_text())
    return {
        "stage": stage,
        "status": "failed",
        "stage_s": time.time() - t,
        "error": f"exit code {proc.returncode} and no result (see logs/{stage}.log)",
    }


def _noise(line: str) -> bool:
    return any(s in line for s in ("UserWarning", "warnings.warn", "FutureWarning", "DeprecationWarning"))


def merge(results: dict, record: dict) -> None:
    stage = record.get("stage")
    rec = {k: v for k, v in record.items() if k not in ("models", "paths")}
    results["stages"][stage] = rec
    if record.get("device"):
        results["device"] = record["device"]
    for name, m in (record.get("models") or {}).items():
        results["models"][name] = m
    for name, p in (record.get("paths") or {}).items():
        results.setdefault("_paths", {})[name] = p


def table(results: dict) -> str:
    """Markdown: one row per model, plus the thesis' numbers and the target check."""
    keys = []
    for m in results["models"].values():
        for k in m["errors"]["multi_step"]:
            if k not in keys:
                keys.append(k)
    full = [k for k in keys if k.endswith("+")]
    head = ["model", "train s", "compile s", "ms/step", "steps", "samples/s", "single cm"]
    for k in keys:
        head.append(f"{k} m mean (sd) cm" if not k.endswith("+") else f"{k} m whole-traj mean (sd) cm")
        head.append(f"{k} m final cm")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]

    def f(v, nd=3):
        return "" if v is None else (f"{v:,.0f}" if abs(v) >= 1e4 else f"{v:.{nd}f}")

    for name, m in results["models"].items():
        tr = m.get("train") or {}
        e = m["errors"]
        row = [
            name,
            f(tr.get("wall_s"), 1),
            f(tr.get("compile_s"), 1),
            f(tr.get("step_ms"), 1),
            str(tr.get("steps_done") or ""),
            f(tr.get("samples_per_s"), 0),
            f(e["single_step_cm"]),
        ]
        for k in keys:
            g = e["multi_step"].get(k)
            if not g or not g["n"]:
                row += ["", ""]
                continue
            row += [f"{f(g['mean_cm'])} ({f(g['sd_cm'])}) n={g['n']}", f(g["final_cm"])]
        lines.append("| " + " | ".join(row) + " |")
    for name, t in THESIS.items():
        row = [f"thesis {name}", "", "", "", "", "", f(t["single"])]
        for k in keys:
            v = t.get("0.5") if k == "0.5" else (t.get("4+") if k.endswith("+") else None)
            row += [f(v) if v is not None else "", ""]
        lines.append("| " + " | ".join(row) + " |")
    out = ["# Pushing models on the held-out split", "", _device_line(results), "", "\n".join(lines), ""]
    if full:
        k = full[0]
        scored = [
            (m["errors"]["multi_step"][k]["mean_cm"], n)
            for n, m in results["models"].items()
            if m["errors"]["multi_step"].get(k, {}).get("n")
        ]
        if scored:
            best, who = min(scored)
            verdict = "met" if best < TARGET_CM else "not met"
            out.append(
                f"Target (best model under {TARGET_CM} cm over trajectories of {k[:-1]} m or more): "
                f"{verdict}, best {who} {best:.3f} cm."
            )
    out += [
        "",
        "Errors: block position, cm, in the car frame (= world frame with the recorded car pose); "
        "'mean' = error averaged along each rollout, then over rollouts (thesis Tables 5.1/5.2); "
        "'final' = at the rollout's last row. Windows start at random rows and end after D m of block "
        "travel; 'D+' rolls out every whole test trajectory of at least D m from its first row.",
        "",
    ]
    for s, r in results["stages"].items():
        out.append(
            f"- stage {s}: {r.get('status')} in {r.get('stage_s', 0):.0f} s"
            + (f" ({r['error']})" if r.get("error") else "")
        )
    return "\n".join(out) + "\n"


def _device_line(results) -> str:
    d = results.get("device") or {}
    return f"Device: {d.get('device', '?')} ({d.get('backend', '?')}, jax {d.get('jax', '?')}); run {results['date']}."


def write_outputs(out: Path, results: dict) -> None:
    public = {k: v for k, v in results.items() if not k.startswith("_")}
    (out / "models_gpu.json").write_text(json.dumps(public, indent=1, default=_json_default))
    try:
        (out / "models_gpu.md").write_text(table(results))
    except Exception as e:  # noqa: BLE001  (a table bug must not lose the JSON)
        (out / "models_gpu.md").write_text(f"table failed: {e}\n")


def plots(out: Path, results: dict, work: Path) -> list[str]:
    import numpy as np

    made = []
    paths = results.get("_paths") or {}
    groups = {p.get("group") for p in paths.values() if p}
    try:
        from pushjax.models import evaluate

        if len(groups) == 1:
            fake = {
                name: {
                    "multi_step": {
                        p["group"]: {
                            "paths": [
                                {
                                    "traj": q["traj"],
                                    "t0": q["t0"],
                                    "true": np.asarray(q["true"]),
                                    "pred": np.asarray(q["pred"]),
                                }
                                for q in p["paths"]
                            ]
                        }
                    }
                }
                for name, p in paths.items()
                if p
            }
            if evaluate.plot_rollouts(fake, out / "rollouts.png"):
                made.append("rollouts.png")
    except Exception as e:  # noqa: BLE001  (a plot's failure must not lose the results)
        log(f"rollout plot failed: {e}")
    try:
        from pushjax.plots import _pyplot

        plt = _pyplot()
        fig, ax = plt.subplots(figsize=(7, 4.5))
        for name in registry.NETWORKS:  # the models trained by gradient steps
            f = work / "models" / name / "train_log.json"
            if f.exists():
                lg = json.loads(f.read_text())
                ax.plot(lg["steps"], lg["train_loss"], label=f"{name} train")
                if any(v is not None for v in lg["val_loss"]):
                    ax.plot(
                        lg["steps"],
                        [np.nan if v is None else v for v in lg["val_loss"]],
                        "--",
                        label=f"{name} held-out (teacher forcing)",
                    )
        if ax.lines:
            ax.set_yscale("log")
            ax.set_xlabel("step")
            ax.set_ylabel("loss")
            ax.grid(alpha=0.3)
            ax.legend()
            fig.savefig(out / "loss_curves.png", dpi=100, bbox_inches="tight")
            made.append("loss_curves.png")
        plt.close(fig)
    except Exception as e:  # noqa: BLE001  (a plot's failure must not lose the results)
        log(f"loss plot failed: {e}")
    return made


def pack(out: Path, work: Path, data_dir: Path, limit_mb: float = 15.0) -> Path:
    """``models_gpu.tar.gz``: checkpoints (no optimiser state), logs, results, the dataset manifest."""
    target = out / "models_gpu.tar.gz"

    def skip(info):
        return None if "/train_state" in info.name or "/jax_cache" in info.name else info

    with tarfile.open(target, "w:gz") as tar:
        for name in ("models_gpu.json", "models_gpu.md", "rollouts.png", "loss_curves.png"):
            if (out / name).exists():
                tar.add(out / name, arcname=f"models_gpu/{name}")
        for sub in ("models", "results", "logs"):
            if (work / sub).exists():
                tar.add(work / sub, arcname=f"models_gpu/{sub}", filter=skip)
        if (data_dir / "manifest.json").exists():
            tar.add(data_dir / "manifest.json", arcname="models_gpu/data/manifest.json")
    mb = target.stat().st_size / 2**20
    if mb > limit_mb:  # the device returns files up to 16 MiB: keep the numbers, drop the weights
        log(f"archive {mb:.1f} MB > {limit_mb} MB: packing results and logs only")
        with tarfile.open(target, "w:gz") as tar:
            for sub in ("results", "logs"):
                if (work / sub).exists():
                    tar.add(work / sub, arcname=f"models_gpu/{sub}")
    return target


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results/models_gpu", metavar="DIR")
    p.add_argument("--work", default=None, metavar="DIR", help="dataset and models (default: a temporary directory)")
    p.add_argument("--data", default=None, metavar="DIR", help="use this dataset; skips the data stage")
    p.add_argument("--small", action="store_true", help="tiny data, models and steps (CPU, a few minutes)")
    p.add_argument("--stages", nargs="+", default=list(STAGES), choices=STAGES)
    p.add_argument("--total-budget", type=float, default=None, help="seconds for everything (default 530; --small 900)")
    for s in STAGES:
        p.add_argument(
            f"--budget-{s}",
            type=float,
            default=None,
            help=f"seconds for stage {s} (default {BUDGETS.get(s, NEW_BUDGET)}; "
            f"--small {SMALL_BUDGETS.get(s, NEW_BUDGET)})",
        )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="config override for every training stage (e.g. train.steps=3000)",
    )
    p.add_argument("--stage", default=None, help=argparse.SUPPRESS)
    p.add_argument("--budget", type=float, default=600.0, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.stage:
        return run_stage(args)

    t0 = time.time()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="pushjax_models_gpu_"))
    work.mkdir(parents=True, exist_ok=True)
    data_dir = Path(args.data) if args.data else work / "data"
    total = args.total_budget or (900.0 if args.small else 530.0)
    budgets = {s: (SMALL_BUDGETS if args.small else BUDGETS).get(s, NEW_BUDGET) for s in STAGES}
    for s in STAGES:
        if getattr(args, f"budget_{s}") is not None:
            budgets[s] = getattr(args, f"budget_{s}")
    stages = [s for s in STAGES if s in args.stages and not (s == "data" and args.data)]
    results = {
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "argv": sys.argv[1:],
        "small": args.small,
        "work": str(work),
        "data": str(data_dir),
        "budgets_s": budgets,
        "total_budget_s": total,
        "stages": {},
        "models": {},
    }
    log(f"work dir {work}; stages {stages}; total budget {total:.0f} s")
    for stage in stages:
        left = total - (time.time() - t0) - 15.0  # keep time for the plots and the archive
        budget = min(budgets[stage], left)
        if stage != "data" and not (data_dir / "manifest.json").exists():
            merge(results, {"stage": stage, "status": "skipped", "error": "no dataset"})
        elif budget < 20.0:
            merge(results, {"stage": stage, "status": "skipped", "error": f"only {max(left, 0):.0f} s left"})
        else:
            log(f"stage {stage}: budget {budget:.0f} s")
            merge(results, run_child(args, stage, budget, work))
            log(
                f"stage {stage}: {results['stages'][stage]['status']} "
                f"in {results['stages'][stage].get('stage_s', 0):.0f} s"
            )
        results["elapsed_s"] = time.time() - t0
        write_outputs(out, results)
    made = plots(out, results, work)
    results["elapsed_s"] = time.time() - t0
    write_outputs(out, results)
    tar = pack(out, work, data_dir)
    results["archive"] = {"file": tar.name, "mb": tar.stat().st_size / 2**20, "plots": made}
    results["elapsed_s"] = time.time() - t0
    write_outputs(out, results)
    print(table(results))
    log(
        f"done in {results['elapsed_s']:.0f} s: {out}/models_gpu.json, models_gpu.md, {', '.join(made)}, "
        f"{tar.name} ({results['archive']['mb']:.1f} MB)"
    )
    return 0 if all(r.get("status") == "ok" for r in results["stages"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
