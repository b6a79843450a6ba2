"""Tables laid out like the thesis' Tables 5.1-5.4 (Markdown and JSON), and the best-controller goals.

The thesis lays its tables out with metrics as rows and controllers as columns; here every
controller gets an "ours" column and, where the thesis has one, a "thesis" column beside it.

* Table 5.1: experiment 1 (semicircles) closed loop, plus the models' multi-step error over 0.5 m
  and single-step error.
* Table 5.2: multi-step error over rollouts of 4 m or more.
* Table 5.3: experiment 2 (planner references) closed loop.
* Table 5.4: experiment 3 (planner references, initial displacements -3, -1, 1, 3 cm) closed loop.

Model errors are those of :mod:`pushjax.models.evaluate` (block position error in cm): a multi-step
value is ``(mean, sd)`` over rollouts of the error averaged along each rollout, then the mean error at
the rollout's last row (``final``) and the number of rollouts. Table 5.2 uses the whole-trajectory
group ``"4+"`` (trajectories of 4 m or more, as the thesis) when present, else the 4 m windows.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from experiments import _common
from pushjax import registry

# The thesis' names of the models and controllers (the registry's labels; their names otherwise), for the
# tables' columns.
CONTROLLER_LABELS = {n: registry.label(n) for n in registry.MODELS + registry.CONTROLLERS if registry.label(n) != n}

# Thesis chapter 5 (seed/thesis.txt), (mean, sd) in cm; success as (successes, runs).
THESIS = {
    "5.1": {
        "lstm": {
            "success": (3, 3),
            "pte": (10.986, 3.980),
            "dfc": (4.278, 3.318),
            "multi_0.5": (0.366, 0.338),
            "single": 0.21,
        },
        "gp": {
            "success": (2, 3),
            "pte": (10.752, 3.728),
            "dfc": (4.649, 3.264),
            "multi_0.5": (0.288, 0.270),
            "single": 0.03,
        },
        "stable": {"success": (3, 3), "pte": (12.184, 3.995), "dfc": (4.382, 3.178)},
    },
    "5.2": {"lstm": {"multi_4": 0.434}, "gp": {"multi_4": 17.603}},
    "5.3": {
        "lstm": {"success": (3, 3), "pte": (7.465, 4.764), "dfc": (2.211, 3.2)},
        "gp": {"success": (2, 3), "pte": (7.302, 6.523), "dfc": (2.379, 3.318)},
        "stable": {"success": (3, 3), "pte": (6.974, 6.262), "dfc": (1.916, 1.055)},
        "stable (real world)": {"success": (3, 3), "pte": (8.686, 7.631), "dfc": (0.788, 0.351)},
    },
    "5.4": {
        "lstm": {"success": (12, 12), "pte": (7.794, 4.887), "dfc": (2.260, 3.198)},
        "gp": {"success": (10, 12), "pte": (7.036, 6.543), "dfc": (3.450, 2.907)},
        "stable": {"success": (12, 12), "pte": (8.909, 3.131), "dfc": (2.304, 1.894)},
    },
}

EXPERIMENT_TABLE = {"1": "5.1", "2": "5.3", "3": "5.4"}
TITLES = {
    "5.1": "Table 5.1: average MPC performance on circular trajectories (experiment 1), and model errors",
    "5.2": "Table 5.2: multi-step trajectory prediction for longer horizons (rollouts of 4 m or more)",
    "5.3": "Table 5.3: average MPC performance on planner generated trajectories (experiment 2)",
    "5.4": "Table 5.4: average MPC performance on planner trajectories with initial sliding displacements "
    "(experiment 3: -3, -1, 1, 3 cm)",
}

# Goals of issue 6 for the best controller.
GOAL_PTE_CM = 3.0
GOAL_DFC_CM = 1.0
GOAL_OFFSET_CM = 5.0


def _ms(mean, sd=None, digits=2) -> str:
    if mean is None or (isinstance(mean, float) and not math.isfinite(mean)):
        return "-"
    return f"({mean:.{digits}f}, {sd:.{digits}f})" if sd is not None else f"{mean:.{digits}f}"


def _agg_cm(agg: dict, key: str):
    m = agg.get(key) or {}
    if m.get("mean") is None:
        return None, None
    return 100.0 * m["mean"], 100.0 * m["std"]


# ----- model evaluation results -------------------------------------------------------------------------


def find_evals(obj, name=None, out=None) -> dict:
    """``{model name: metrics}`` of every dict with ``single_step_cm`` and ``multi_step`` inside ``obj``
    (the JSON of ``pushjax evaluate --json``, of ``experiments.models_gpu`` or a dict of those);
    a name is the key it sits under. The first occurrence of a name wins."""
    out = {} if out is None else out
    if isinstance(obj, dict):
        if "single_step_cm" in obj and "multi_step" in obj:
            key = str(obj.get("model") or obj.get("name") or name or f"model{len(out)}")
            out.setdefault(key, obj)
            return out
        for k, v in obj.items():
            find_evals(v, k, out)
    elif isinstance(obj, list):
        for v in obj:
            find_evals(v, name, out)
    return out


def load_model_evals(files) -> tuple[dict, list[str]]:
    """Merged model metrics from JSON files, and a note per file."""
    merged, notes = {}, []
    for f in files:
        found = find_evals(json.loads(Path(f).read_text()))
        notes.append(f"{f}: {', '.join(sorted(found)) or 'no model results found'}")
        for k, v in found.items():
            merged.setdefault(k, v)
    return merged, notes


def _multi(ev: dict, keys) -> tuple:
    """(mean_cm, sd_cm, final_cm, n, key) of the first multi-step group of ``keys`` present in ``ev``.

    ``mean_cm`` is the error averaged along each rollout and then over rollouts (the thesis' number;
    older result files call it ``along_cm`` and have no ``sd_cm``)."""
    ms = ev.get("multi_step") or {}
    for k in keys:
        v = ms.get(k)
        if v and v.get("n", 0):
            mean = v.get("mean_cm", v.get("along_cm"))
            return mean, v.get("sd_cm"), v.get("final_cm"), v.get("n", 0), k
    return None, None, None, 0, None


def _fmt_multi(mean, sd, final, n) -> str:
    if mean is None:
        return "-"
    txt = f"({mean:.3f}, {sd:.3f})" if sd is not None else f"{mean:.3f}"
    return txt + (f"; final {final:.3f}" if final is not None else "") + f"; n={n}"


# ----- tables -------------------------------------------------------------------------------------------


def _row_for(rows: list[dict], controller: str, exp_id: str):
    for r in rows:
        if r["controller"] == controller and r["experiment"].startswith(exp_id + ":") and r.get("runs"):
            return r
    return None


def closed_loop_table(table_id: str, rows: list[dict], controllers: list[str], model_evals: dict | None = None):
    """(markdown, json) of Table 5.1, 5.3 or 5.4."""
    exp_id = {v: k for k, v in EXPERIMENT_TABLE.items()}[table_id]
    thesis = THESIS[table_id]
    cols = []  # (header, key, kind) kind: ours|thesis
    for c in controllers:
        cols.append((f"{CONTROLLER_LABELS.get(c, c)} (ours)", c, "ours"))
        if c in thesis:
            cols.append((f"{CONTROLLER_LABELS.get(c, c)} (thesis)", c, "thesis"))
    for extra in thesis:
        if extra not in controllers and extra not in registry.CONTROLLERS:  # e.g. the thesis' real-world runs
            cols.append((f"{extra} (thesis)", extra, "thesis"))
    metrics = [("Success", "success"), ("PTE (cm): (mean, sd)", "pte"), ("DFC (cm): (mean, sd)", "dfc")]
    if table_id == "5.1":
        metrics += [
            ("Average multi-step error, 0.5 m (cm): (mean, sd)", "multi_0.5"),
            ("Average single-step error (cm): (mean)", "single"),
        ]
    js = {"table": table_id, "title": TITLES[table_id], "columns": {}}
    for header, key, kind in cols:
        entry = {}
        if kind == "thesis":
            t = thesis.get(key, {})
            entry = {
                "success": list(t["success"]) if "success" in t else None,
                "pte_cm": list(t["pte"]) if "pte" in t else None,
                "dfc_cm": list(t["dfc"]) if "dfc" in t else None,
            }
            if table_id == "5.1":
                entry["multi_0.5_cm"] = list(t["multi_0.5"]) if "multi_0.5" in t else None
                entry["single_cm"] = t.get("single")
        else:
            r = _row_for(rows, key, exp_id)
            if r is not None:
                a = r["aggregate"]
                entry = {
                    "success": [a["successes"], a["runs"]],
                    "pte_cm": list(_agg_cm(a, "pte_m")),
                    "dfc_cm": list(_agg_cm(a, "dfc_m")),
                    "skipped": r.get("skipped", 0),
                }
            if table_id == "5.1" and model_evals and key in model_evals:
                mean, sd, final, n, _ = _multi(model_evals[key], ("0.5",))
                entry["multi_0.5_cm"] = [mean, sd]
                entry["multi_0.5_final_cm"] = final
                entry["multi_0.5_n"] = n
                entry["single_cm"] = model_evals[key].get("single_step_cm")
        js["columns"][header] = entry
    lines = [
        f"### {TITLES[table_id]}",
        "",
        "| Metrics | " + " | ".join(h for h, _, _ in cols) + " |",
        "|---|" + "---|" * len(cols),
    ]
    for label, key in metrics:
        cells = []
        for header, _, _ in cols:
            e = js["columns"][header]
            if key == "success":
                s = e.get("success")
                cells.append(f"{s[0]}/{s[1]}" if s else "-")
            elif key in ("pte", "dfc"):
                v = e.get(f"{key}_cm")
                cells.append(_ms(*v) if v and v[0] is not None else "-")
            elif key == "multi_0.5":
                v = e.get("multi_0.5_cm")
                if not v or v[0] is None:
                    cells.append("-")
                elif "(thesis)" in header:
                    cells.append(_ms(*v, digits=3))
                else:
                    cells.append(_fmt_multi(v[0], v[1], e.get("multi_0.5_final_cm"), e.get("multi_0.5_n", 0)))
            else:
                v = e.get("single_cm")
                cells.append("-" if v is None else f"{v:.3f}")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n", js


def table_5_2(model_evals: dict | None, note: str = ""):
    """(markdown, json) of Table 5.2: multi-step errors over 4 m or more, every evaluated model."""
    if not model_evals:
        msg = f"### {TITLES['5.2']}\n\nSkipped: {note or 'no model evaluation available'}.\n"
        return msg, {"table": "5.2", "skipped": note or "no model evaluation available"}
    order = [m for m in registry.LEARNED + _common.BASELINES if m in model_evals]
    order += [m for m in model_evals if m not in order]
    js = {"table": "5.2", "title": TITLES["5.2"], "columns": {}}
    cols = []
    for m in order:
        mean, sd, final, n, key = _multi(model_evals[m], ("4+", "4"))
        cols.append((f"{CONTROLLER_LABELS.get(m, m)} (ours)", _fmt_multi(mean, sd, final, n)))
        js["columns"][f"{CONTROLLER_LABELS.get(m, m)} (ours)"] = {
            "multi_4_mean_cm": mean,
            "multi_4_sd_cm": sd,
            "multi_4_final_cm": final,
            "n": n,
            "group": key,
        }
        if m in THESIS["5.2"]:
            t = THESIS["5.2"][m]["multi_4"]
            cols.append((f"{CONTROLLER_LABELS.get(m, m)} (thesis)", f"{t:.3f}"))
            js["columns"][f"{CONTROLLER_LABELS.get(m, m)} (thesis)"] = {"multi_4_cm": t}
    lines = [
        f"### {TITLES['5.2']}",
        "",
        "| Metrics | " + " | ".join(h for h, _ in cols) + " |",
        "|---|" + "---|" * len(cols),
        "| Average multi-step error for trajectory length >= 4 m (cm): (mean, sd) | "
        + " | ".join(v for _, v in cols)
        + " |",
    ]
    if note:
        lines += ["", note]
    return "\n".join(lines) + "\n", js


def model_table_note(model_evals, source: str) -> str:
    if not model_evals:
        return ""
    return (
        f"Model errors from {source}: block position error (cm) of pushjax.models.evaluate on the held-out "
        "trajectories; multi-step = (mean, sd) of the error along each rollout; final = at its last row."
    )


# ----- best-controller goals --------------------------------------------------------------------------


def goals(rows: list[dict], controllers: list[str]) -> tuple[str, dict]:
    """Per controller: does it meet issue 6's goals? (markdown, json) with the measured values."""
    js = {}
    lines = [
        "## Best-controller goals (issue 6)",
        "",
        f"Goals: every thesis experiment succeeds; PTE < {GOAL_PTE_CM:g} cm; DFC < {GOAL_DFC_CM:g} cm; "
        f"success for initial displacements up to +-{GOAL_OFFSET_CM:g} cm. PTE and DFC are checked as the "
        "mean over all runs of experiments 1-3 (the worst single run is given too); the displacement goal "
        "over every offset tried on the planner references (experiment 3 plus the extra offsets).",
        "",
        "| controller | all thesis runs succeed | PTE < 3 cm | DFC < 1 cm | +-5 cm displacements | verdict |",
        "|---|---|---|---|---|---|",
    ]
    for c in controllers:
        mine = [r for r in rows if r["controller"] == c]
        thesis_runs = [
            run
            for r in mine
            if r["experiment"][0] in "123"
            for run in r["runs"]
            if run.get("offset_cm", 0.0) == 0.0 or abs(run.get("offset_cm", 0.0)) <= 3.0
        ]
        offset_runs = [run for r in mine if r["experiment"][0] == "3" for run in r["runs"]]
        skipped = sum(r.get("skipped", 0) for r in mine)
        if not thesis_runs:
            lines.append(f"| {c} | not run | - | - | - | not run |")
            js[c] = {"verdict": "not run"}
            continue
        ok = sum(r["success"] for r in thesis_runs)
        pte = [100 * r["pte_m"] for r in thesis_runs]
        dfc = [100 * r["dfc_m"] for r in thesis_runs]
        pte_mean, dfc_mean = sum(pte) / len(pte), sum(dfc) / len(dfc)
        # Both signs: a block displaced left and one displaced right are different pushes.
        reach_left = max((r["offset_cm"] for r in offset_runs), default=0.0)
        reach_right = -min((r["offset_cm"] for r in offset_runs), default=0.0)
        max_off = min(reach_left, reach_right)
        off_fail = [f"{r['path']} {r['offset_cm']:+g}" for r in offset_runs if not r["success"]]
        g = {
            "all_succeed": {
                "pass": ok == len(thesis_runs) and skipped == 0,
                "value": f"{ok}/{len(thesis_runs)}",
                "skipped": skipped,
            },
            "pte": {"pass": pte_mean < GOAL_PTE_CM, "mean_cm": pte_mean, "worst_cm": max(pte)},
            "dfc": {"pass": dfc_mean < GOAL_DFC_CM, "mean_cm": dfc_mean, "worst_cm": max(dfc)},
            "offsets": {
                "pass": max_off >= GOAL_OFFSET_CM and not off_fail and skipped == 0,
                "max_offset_tried_cm": max_off,
                "tried_cm": [-reach_right, reach_left],
                "failed": off_fail,
            },
        }
        verdict = "PASS" if all(v["pass"] for v in g.values()) else "FAIL"
        g["verdict"] = verdict
        js[c] = g
        pf = lambda b: "pass" if b else "**fail**"
        if not offset_runs:
            off_txt = "**fail**: not run"
        else:
            off_txt = (
                f"{pf(g['offsets']['pass'])}: tried {-reach_right:+g} to {reach_left:+g} cm"
                + (f", lost {', '.join(off_fail)}" if off_fail else ", all tried succeed")
                + (f", {skipped} runs skipped" if skipped else "")
            )
        lines.append(
            f"| {c} | {pf(g['all_succeed']['pass'])}: {ok}/{len(thesis_runs)}"
            f"{f' ({skipped} skipped)' if skipped else ''} | "
            f"{pf(g['pte']['pass'])}: {pte_mean:.2f} (worst {max(pte):.2f}) | "
            f"{pf(g['dfc']['pass'])}: {dfc_mean:.2f} (worst {max(dfc):.2f}) | {off_txt} | {verdict} |"
        )
    return "\n".join(lines) + "\n", js
