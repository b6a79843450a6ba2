"""The experiments package: every script a module of it (``python -m experiments.NAME``); experiments.thesis
end to end on a tiny configuration: tables, JSON, plots, goals, determinism."""

import importlib
import json
import math
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

import experiments
from experiments import _common, thesis, thesis_report

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(
    m.name
    for m in pkgutil.iter_modules(experiments.__path__)
    if not m.name.startswith("_") and m.name != "thesis_report"
)  # thesis_report: the tables of experiments.thesis, no script


@pytest.mark.parametrize("name", SCRIPTS)
def test_every_script_is_a_module_of_the_package_with_a_help(name, capsys):
    source = (ROOT / "experiments" / f"{name}.py").read_text()
    assert "sys.path" not in source
    assert source.rstrip().endswith('if __name__ == "__main__":\n    sys.exit(main())')
    assert f"python -m experiments.{name} " in source  # its docstring shows the command
    module = importlib.import_module(f"experiments.{name}")
    with pytest.raises(SystemExit) as e:
        module.main(["--help"])
    assert e.value.code == 0 and capsys.readouterr().out.startswith("usage:")


def test_a_script_runs_with_python_dash_m_from_the_repository_root():
    run = subprocess.run(
        [sys.executable, "-m", "experiments.bench_planner", "--help"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr
    assert "usage: bench_planner.py" in run.stdout


def _eval(single, m05, m4):
    group = lambda m, n: {"n": n, "mean_cm": m, "sd_cm": m / 4, "final_cm": 2 * m, "median_cm": m}
    return {
        "single_step_cm": single,
        "single_step_median_cm": single,
        "single_step_n": 10,
        "multi_step": {"0.5": group(m05, 4), "4": group(9.0, 3), "4+": group(m4, 2)},
    }


def _metrics(payload):
    """Every closed-loop number of a thesis.json, without wall times."""
    keep = ("path", "offset_cm", "success", "pte_m", "dfc_m", "goal_error_m", "steps", "lost_reason")
    return [
        (r["controller"], r["experiment"], [{k: run[k] for k in keep} for run in r["runs"]]) for r in payload["rows"]
    ]


def test_find_evals_reads_nested_reports():
    report = {"model_dir": "m/lstm", "models": {"lstm": _eval(0.2, 0.4, 0.5), "stable": _eval(1.0, 2.0, 9.0)}}
    nested = {"results": [report, {"models": {"gp": _eval(0.03, 0.3, 17.0), "lstm": _eval(9, 9, 9)}}]}
    found = thesis_report.find_evals(nested)
    assert sorted(found) == ["gp", "lstm", "stable"]
    assert found["lstm"]["single_step_cm"] == 0.2  # the first occurrence wins


def test_controller_overrides_give_way_to_the_users_set():
    full = thesis.controller_overrides("mjx", [], cpu=True)
    assert "mpc.samples=64" in full and "mpc.control_dt=0.1" in full
    mine = thesis.controller_overrides("mjx", ["mpc.samples=128", " mpc.control_dt =0.02"], cpu=True)
    assert not any(o.startswith(("mpc.samples=", "mpc.control_dt=")) for o in mine)
    assert "mpc.horizon=6" in mine and "mpc.oracle_timestep=0.01" in mine
    assert "mpc.control_dt=0.1" not in thesis.controller_overrides("mjx", [], cpu=False)
    assert thesis.controller_overrides("lstm", ["mpc.stream_history=false"], cpu=False) == []
    assert thesis.controller_overrides("stable", [], cpu=True) == []


@pytest.mark.slow
def test_thesis_quick_writes_tables_json_plots_and_is_deterministic(tmp_path):
    evals = tmp_path / "eval.json"
    evals.write_text(json.dumps({"models": {"lstm": _eval(0.2, 0.4, 0.5), "gp": _eval(0.03, 0.3, 17.0)}}))
    a, b = tmp_path / "a", tmp_path / "b"
    assert thesis.main(["--quick", "--out", str(a), "--model-eval", str(evals)]) == 0
    assert thesis.main(["--quick", "--out", str(b), "--no-plots"]) == 0

    md = (a / "tables.md").read_text()
    for title in ("Table 5.1", "Table 5.2", "Table 5.3", "Table 5.4", "Best-controller goals", "Per run"):
        assert title in md
    assert "12.18" in md and "17.603" in md  # the thesis' stable PTE (5.1) and GP long-horizon error (5.2)
    assert "(0.500, 0.125); final 1.000; n=2" in md  # our LSTM's error over whole 4 m+ trajectories
    payload = json.loads((a / "thesis.json").read_text())
    assert payload["mode"] == "quick" and payload["controllers"] == ["stable"]
    assert set(payload["tables"]) == {"5.1", "5.2", "5.3", "5.4"}
    t51 = payload["tables"]["5.1"]["columns"]
    assert t51["Stable pushing (ours)"]["success"] == [1, 1]
    assert t51["Stable pushing (thesis)"]["pte_cm"] == [12.184, 3.995]
    assert payload["tables"]["5.2"]["columns"]["GP (ours)"]["multi_4_mean_cm"] == 17.0
    assert payload["tables"]["5.4"]["columns"]["Stable pushing (ours)"]["success"][1] == 2
    goals = payload["goals"]["stable"]
    assert set(goals) == {"all_succeed", "pte", "dfc", "offsets", "verdict"}
    assert goals["verdict"] == "FAIL" and not goals["offsets"]["pass"]  # quick tries +-1 cm only
    assert 0 < goals["pte"]["mean_cm"] < 3.0 and goals["dfc"]["worst_cm"] >= goals["dfc"]["mean_cm"]
    lim = payload["stable_steer_limits_rad"]
    assert lim["stable"]["delta_max_at_centre"] <= lim["ellipsoid"]["delta_max_at_centre"]
    for png in ("exp1_stable.png", "exp2_stable.png", "exp3_stable.png", "slide_steer_stable.png"):
        assert (a / png).stat().st_size > 5000, png
    assert not list(b.glob("*.png"))

    assert _metrics(payload) == _metrics(json.loads((b / "thesis.json").read_text()))

    # --batch all (the GPU default): every loop of the controller in one batch, one path per loop;
    # the same runs as one batch per path, to the batch-vs-single tolerance of the closed loop.
    c = tmp_path / "c"
    assert thesis.main(["--quick", "--out", str(c), "--no-plots", "--batch", "all"]) == 0
    pc = json.loads((c / "thesis.json").read_text())
    assert pc["batch"] == "all" and payload["batch"] == "path"
    for ra, rc in zip(payload["rows"], pc["rows"]):
        assert [(r["path"], r["offset_cm"], r["success"]) for r in ra["runs"]] == [
            (r["path"], r["offset_cm"], r["success"]) for r in rc["runs"]
        ]
        for x, y in zip(ra["runs"], rc["runs"]):
            assert abs(x["pte_m"] - y["pte_m"]) < 2e-3 and abs(x["dfc_m"] - y["dfc_m"]) < 2e-3

    # --merge: one report from runs of different controllers (here b's rows relabelled as the LSTM's).
    pb = json.loads((b / "thesis.json").read_text())
    for r in pb["rows"]:
        r["controller"] = "lstm"
    pb["ran"] = pb["controllers"] = ["lstm"]
    pb["controller_overrides"] = {"lstm": []}
    (b / "thesis.json").write_text(json.dumps(pb))
    m = tmp_path / "merged"
    assert thesis.main(["--merge", str(a), str(b), str(a), "--out", str(m)]) == 0
    merged = json.loads((m / "thesis.json").read_text())
    assert merged["ran"] == ["stable", "lstm"] and len(merged["rows"]) == len(payload["rows"]) + len(pb["rows"])
    cols = merged["tables"]["5.1"]["columns"]
    assert cols["LSTM (ours)"]["success"] == t51["Stable pushing (ours)"]["success"]
    assert set(merged["goals"]) == {"stable", "lstm"} and "Merged from 3 runs" in (m / "tables.md").read_text()
    # --merge with --model-eval: the model errors come from the file, not from the runs.
    assert thesis.main(["--merge", str(b), "--out", str(m), "--model-eval", str(evals)]) == 0
    merged = json.loads((m / "thesis.json").read_text())
    assert (
        merged["model_eval"]["source"] == "files"
        and merged["tables"]["5.2"]["columns"]["GP (ours)"]["multi_4_mean_cm"] == 17.0
    )
    with pytest.raises(SystemExit, match="does not exist"):
        thesis.main(["--merge", str(tmp_path / "nowhere"), "--out", str(m)])


def test_creep_study_straight_push_holds_and_turns_slide_outward(tmp_path):
    from experiments import creep_study

    assert (
        creep_study.main(
            ["--out", str(tmp_path), "--variants", "default,noslip 10", "--distance", "0.6", "--semicircles", "2"]
        )
        == 0
    )
    payload = json.loads((tmp_path / "creep.json").read_text())
    rows = {(r["contact"], r["steer_rad"], r["speed_m_s"], r["jitter_rad"]): r for r in payload["rows"]}
    assert abs(rows[("default", 0.0, 0.5, 0.0)]["slide_cm"]) < 0.01  # straight: no slip
    # Left turns push the block toward the car's right (negative slide), more at sharper steering.
    assert rows[("default", 0.2, 0.5, 0.0)]["slide_cm"] < rows[("default", 0.05, 0.5, 0.0)]["slide_cm"] < 0
    assert all(not r["lost"] and r["inside_stable_set"] for r in payload["rows"] if r["steer_rad"] <= 0.1)
    (semi,) = payload["semicircles"]
    assert semi["radius_m"] == 2.0 and semi["dfc_cm"] > 0
    with pytest.raises(SystemExit):
        creep_study.main(["--out", str(tmp_path), "--variants", "nonsense"])


def test_semicircle_steer_puts_the_block_on_the_circle():
    from experiments import creep_study
    from pushjax.sim.scene import SceneConfig

    scene = SceneConfig()
    d = scene.car.rear_to_origin + scene.bumper_offset + 0.5 * scene.block_side
    for radius in (1.0, 3.0, 7.0):
        rear = scene.car.wheelbase / math.tan(creep_study.semicircle_steer(scene, radius))
        assert math.hypot(rear, d) == pytest.approx(radius, rel=1e-9)


def test_goals_say_when_no_displacement_run_was_made():
    run = {"path": "semicircle R=3 m", "offset_cm": 0.0, "success": True, "pte_m": 0.01, "dfc_m": 0.004}
    rows = [{"controller": "gp", "experiment": "1", "runs": [run], "skipped": 3}]
    text, js = thesis_report.goals(rows, ["gp"])
    assert "not run" in text and "tried -" not in text and js["gp"]["verdict"] == "FAIL"
    offsets = [{**run, "path": "left turn", "offset_cm": o, "success": o != -5.0} for o in (-5.0, 5.0)]
    text, js = thesis_report.goals(rows + [{"controller": "gp", "experiment": "3", "runs": offsets}], ["gp"])
    assert "tried -5 to +5 cm, lost left turn -5" in text and not js["gp"]["offsets"]["pass"]
    offsets = [{**o, "success": True} for o in offsets]
    text, js = thesis_report.goals(rows + [{"controller": "gp", "experiment": "3", "runs": offsets}], ["gp"])
    assert "all tried succeed, 3 runs skipped" in text and not js["gp"]["offsets"]["pass"]  # not all were tried
    one_side = [{**run, "path": "left turn", "offset_cm": o} for o in (-3.0, -1.0, 1.0, 3.0, 5.0)]
    text, js = thesis_report.goals(
        [{**rows[0], "skipped": 0}, {"controller": "gp", "experiment": "3", "runs": one_side}], ["gp"]
    )
    assert "tried -3 to +5 cm" in text and not js["gp"]["offsets"]["pass"]  # -5 cm never tried


def test_merge_refuses_what_is_not_a_report_of_the_same_setting(tmp_path):
    good = {"mode": "quick", "car_model": "planar", "rows": [], "ran": []}
    cases = {
        "broken": "{not json",
        "list": "[]",
        "no-rows": json.dumps({"mode": "quick"}),
        "bad-rows": json.dumps({**good, "rows": [{"controller": "stable"}]}),
        "other-car": json.dumps({**good, "car_model": "wheeled"}),
    }
    (tmp_path / "good").mkdir()
    (tmp_path / "good" / "thesis.json").write_text(json.dumps(good))
    messages = {
        "broken": "cannot be read",
        "list": "not a thesis.py report",
        "no-rows": "not a thesis.py report",
        "bad-rows": "not a thesis.py report",
        "other-car": "do not belong in one table",
    }
    for name, text in cases.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / "thesis.json").write_text(text)
        with pytest.raises(SystemExit, match=messages[name]):
            thesis.main(["--merge", str(tmp_path / "good"), str(tmp_path / name), "--out", str(tmp_path / "m")])
    (tmp_path / "dir" / "thesis.json").mkdir(parents=True)
    with pytest.raises(SystemExit, match="does not exist"):
        thesis.main(["--merge", str(tmp_path / "dir"), "--out", str(tmp_path / "m")])
    for budget in ("0", "nan", "-1"):
        with pytest.raises(SystemExit):
            thesis.main(["--budget-min", budget, "--out", str(tmp_path / "b")])


def test_print_table_of_no_rows_prints_the_header(capsys):
    _common.print_table([], ["contact", "slide_cm"])
    assert capsys.readouterr().out.split("\n")[0].split() == ["contact", "slide_cm"]
