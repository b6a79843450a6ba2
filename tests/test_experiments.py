"""The experiments package: every script a module of it (``python -m experiments.NAME``); experiments.thesis
end to end on a tiny configuration: tables, JSON, plots, goals, determinism; the harness of issue 26
(experiments.grid): the balanced sample, the per-cell tables, the variants, and one tiny run."""

import importlib
import json
import math
import pkgutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import experiments
from experiments import _common, grid, robustness, thesis, thesis_report
from pushjax import config as config_lib
from pushjax.settings import Settings

ROOT = Path(__file__).resolve().parents[1]
HELPERS = ("thesis_report", "grid")  # the tables of experiments.thesis; the harness of experiments.robustness
SCRIPTS = sorted(
    m.name for m in pkgutil.iter_modules(experiments.__path__) if not m.name.startswith("_") and m.name not in HELPERS
)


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


# ----- the harness of issue 26 (experiments.grid, experiments.robustness --grid issue26) ---------------------


def _counts(sample, keys):
    from collections import Counter

    return Counter(tuple(c[k] for k in keys) for c in sample)


def test_balanced_sample_gives_every_level_and_cell_equally_often_and_is_deterministic():
    levels = robustness.factors("issue26")
    pairs = grid.HEATMAP_PAIRS
    assert math.prod(len(v) for v in levels.values()) == 1620 and grid.expected_loops(levels, pairs, 5) == 120
    for n in (60, 120, 600):  # multiples of 60: exactly equal
        sample = grid.balanced_sample(levels, n, seed=3, pairs=pairs)
        assert len(sample) == n and len({tuple(c.values()) for c in sample}) == n  # no condition twice
        for f, lv in levels.items():
            assert set(_counts(sample, [f]).values()) == {n // len(lv)}, f
        for a, b in pairs:
            cells = _counts(sample, [a, b])
            assert len(cells) == len(levels[a]) * len(levels[b]) and len(set(cells.values())) == 1
    odd = grid.balanced_sample(levels, 77, seed=3, pairs=pairs)  # not a multiple: equal to one
    for keys in [[f] for f in levels] + [list(p) for p in pairs]:
        counts = _counts(odd, keys).values()
        assert max(counts) - min(counts) <= 1, keys
    assert grid.balanced_sample(levels, 77, seed=3, pairs=pairs) == odd
    assert grid.balanced_sample(levels, 77, seed=4, pairs=pairs) != odd
    whole = grid.balanced_sample(levels, 1621, seed=0, pairs=pairs)  # past the grid's size: all of it, then one
    assert len({tuple(c.values()) for c in whole}) == 1620
    assert grid.factor_groups(list(levels), pairs) == [
        ("offset_cm", "mu_bumper"),
        ("mu_ground",),
        ("mass_scale",),
        ("cmd_delay_ms", "obs_delay_ms"),
        ("noise",),
    ]
    with pytest.raises(ValueError, match="loops"):
        grid.balanced_sample(levels, 0)
    settings = config_lib.override(Settings(), ["scene.car_model=planar"])
    conds = robustness.conditions(settings, False, grid_name="issue26", loops=60, pairs=pairs)
    assert all(c["noise"] for c in conds) and {c["offset_cm"] for c in conds} == {-5.0, -2.5, 0.0, 2.5, 5.0}
    v = robustness.variations(conds, seed=0, timing=True)
    assert set(v.observation_rate) == {100.0} and max(v.command_delay) == 0.06 and max(v.observation_delay) == 0.03
    assert v.noise_xy[0] == 0.002 and math.isclose(v.noise_yaw[0], math.radians(1))
    assert grid.parse_pairs("mass_scale:mu_ground", levels) == [("mass_scale", "mu_ground")]
    assert grid.parse_pairs(None, robustness.factors("full")) == [("mu_bumper", "offset_cm")]  # no delays there
    for bad in ("mass_scale", "mass_scale:mass_scale", "mass:offset_cm"):
        with pytest.raises(ValueError, match="--pairs"):
            grid.parse_pairs(bad, levels)


def _synthetic_runs():
    """Two paths x 2 frictions x 2 offsets, 3 loops per cell: success fails only at friction 0.3 and
    offset -5 on path b (1 of 3), PTE = 1 cm + offset/100."""
    runs = []
    for path in ("a", "b"):
        for mu in (0.3, 0.8):
            for off in (-5.0, 5.0):
                for k in range(3):
                    fail = path == "b" and mu == 0.3 and off == -5.0 and k > 0
                    runs.append(
                        {
                            "path": path,
                            "mu_bumper": mu,
                            "offset_cm": off,
                            "success": not fail,
                            "pte_m": 0.01 + off / 1e4,
                            "dfc_m": 0.02 + k / 100,
                            "goal_error_m": 0.01 * (k + 1) + (0.5 if fail else 0.0),
                        }
                    )
    return runs


def test_variant_tables_per_cell_level_and_path_on_a_synthetic_results_list(tmp_path):
    levels = {"mu_bumper": (0.3, 0.8), "offset_cm": (-5.0, 5.0), "noise": (True,)}
    pairs = [("mu_bumper", "offset_cm")]
    t = grid.variant_tables(_synthetic_runs(), levels, pairs, ["a", "b"])
    o = t["overall"]
    assert (o["runs"], o["successes"]) == (24, 22) and o["success_rate"] == pytest.approx(22 / 24)
    assert o["pte_m"]["mean"] == pytest.approx(0.01) and o["pte_m"]["median"] == pytest.approx(0.01)
    assert o["dfc_m"]["median"] == pytest.approx(0.03)
    goal = o["goal_error_m"]
    assert goal["max_success"] == pytest.approx(0.03) and goal["median"] == pytest.approx(0.02)
    assert [(r["path"], r["successes"], r["runs"]) for r in t["per_path"]] == [("a", 12, 12), ("b", 10, 12)]
    assert set(t["per_level"]) == {"mu_bumper", "offset_cm"}  # one level of noise: no table of it
    assert [(r["offset_cm"], r["successes"]) for r in t["per_level"]["offset_cm"]] == [(-5.0, 10), (5.0, 12)]
    cells = t["cells"]["mu_bumper:offset_cm"]
    assert len(cells) == 2 * 4 + 4 and [c["path"] for c in cells[-4:]] == ["all"] * 4
    assert [(c["path"], c["mu_bumper"], c["offset_cm"]) for c in cells[:4]] == [
        ("a", 0.3, -5.0),
        ("a", 0.3, 5.0),
        ("a", 0.8, -5.0),
        ("a", 0.8, 5.0),
    ]
    pooled = {(c["mu_bumper"], c["offset_cm"]): c for c in cells if c["path"] == "all"}
    assert pooled[(0.3, -5.0)]["successes"] == 4 and pooled[(0.3, -5.0)]["runs"] == 6
    w = t["worst_cell"]
    assert (w["pair"], w["path"], w["mu_bumper"], w["offset_cm"]) == ("mu_bumper:offset_cm", "b", 0.3, -5.0)
    assert w["successes"] == 1
    variant = {"name": "base", "controller": "stable", "overrides": [], "step_ms": {"median": 1.5}, "tables": t}
    md = grid.markdown([variant, {**variant, "name": "k32", "step_ms": None}], pairs)
    assert "| base | stable | `-` | 1.50 | 92% (22/24) |" in md and "| k32 | stable | `-` | - |" in md
    cell = "**33% (1/3)**; 0.95 / 3.00 / 52.00"  # below 80%: bold; PTE / DFC / median goal error, cm
    assert f"| b | 0.3 | -5 | {cell} | {cell} |" in md
    assert "* base: b, mu_bumper=0.3, offset_cm=-5: **33% (1/3)**" in md
    panel = grid.heatmap_panel(cells, "mu_bumper", "offset_cm", levels, "b")
    np.testing.assert_allclose(panel["values"], [[1 / 3, 1.0], [1.0, 1.0]])
    assert panel["row_labels"] == ["0.3", "0.8"] and panel["col_labels"] == ["-5", "5"]
    files = grid.plot_heatmaps([variant], levels, pairs, ["a", "b"], tmp_path)
    assert [f.name for f in files] == ["heatmap.png", "heatmap_paths.png"]
    assert all(f.stat().st_size > 5000 for f in files)


def test_variants_parse_and_pass_their_overrides_through():
    assert grid.parse_variant("base=") == ("base", [])
    assert grid.parse_variant("robust=mpc.robust.samples=8") == ("robust", ["mpc.robust.samples=8"])
    assert grid.parse_variant("k32=mpc.samples=32, mpc.horizon=10") == ("k32", ["mpc.samples=32", "mpc.horizon=10"])
    # A comma inside a value (a list) stays in it; a new override starts only at KEY=.
    assert grid.parse_variant("slip=model.stable.slip=[0.05,-0.2,3.6],mpc.samples=32") == (
        "slip",
        ["model.stable.slip=[0.05,-0.2,3.6]", "mpc.samples=32"],
    )
    assert grid.parse_variants([]) == [("base", [])]
    for bad in ("nameonly", "=mpc.samples=3", "a b=mpc.samples=3", "x=mpc.samples"):
        with pytest.raises(ValueError, match="--variant"):
            grid.parse_variant(bad)
    with pytest.raises(ValueError, match="twice"):
        grid.parse_variants(["a=", "a=mpc.samples=32"])
    base = ["scene.car_model=planar", "mpc.samples=64"]
    s64, _ = grid.variant_settings(base, None, [], cpu=True)
    s32, extra = grid.variant_settings(base, None, ["mpc.samples=32"], cpu=True)
    assert (s64.mpc.samples, s32.mpc.samples, extra) == (64, 32, [])
    assert s32.scene.car_model == "planar" and s32.run.controller == "stable"
    lstm, extra = grid.variant_settings(base, "stable", ["run.controller=lstm", "run.model_dir=somewhere"], cpu=True)
    assert (lstm.run.controller, lstm.run.model_dir) == ("lstm", "somewhere")
    assert extra == ["mpc.stream_history=true"] and lstm.mpc.stream_history  # thesis.py's, where none is named
    with pytest.raises(ValueError, match="nonsense"):
        grid.variant_settings(base, None, ["mpc.nonsense=1"], cpu=True)
    assert robustness.main(["--variant", "a=mpc.nonsense=1", "--out", "/nonexistent/never"]) == 2  # before any loop


def test_path_lists_expand_sets_and_name_the_planner_references():
    settings = config_lib.override(Settings(), ["scene.car_model=planar"])
    assert list(grid.resolve_paths("semicircle:4, s-turn:1.5,semicircle:4", settings)) == ["semicircle:4", "s-turn:1.5"]
    thesis_set = grid.PATH_SETS["thesis"]  # one reference per thesis experiment, then issue 26's two
    assert thesis_set[0] == "semicircle:3" and thesis_set[-2:] == ("semicircle:4", "s-turn:1.5")
    assert {p.split(":")[1] for p in thesis_set[1:3]} <= {n.replace(" ", "-") for n in thesis.PLANNED_GOALS}
    assert set(thesis_set) < set(grid.PATH_SETS["thesis-all"])
    with pytest.raises(ValueError, match="known: planner:straight, planner:s-turn, planner:left-turn"):
        grid.resolve_paths("planner:nowhere", settings)
    with pytest.raises(ValueError, match="no path"):
        grid.resolve_paths(" , ", settings)


@pytest.mark.slow
def test_issue26_grid_runs_two_variants_on_the_same_loops_and_writes_the_report(tmp_path):
    """Two paths x 4 sampled conditions: one batch of 8 loops with actuators and motion capture, the
    program of tests/test_closed_loop.py's timed batch (same settings and batch size); the second
    variant changes the MPC's seed only, so it runs that program too."""
    args = ["--grid", "issue26", "--paths", "straight:1,left-turn:2", "--loops", "4", "--max-time", "0.5"]
    args += ["--set", "scene.car_model=planar", "--set", "mpc.samples=64", "--set", "run.chunk=25"]
    args += ["--variant", "base=", "--variant", "seed1=mpc.seed=1", "--step-calls", "3", "--out", str(tmp_path)]
    assert robustness.main(args) == 0
    res = json.loads((tmp_path / "robustness.json").read_text())
    assert res["grid"] == "issue26" and res["paths"] == ["straight:1", "left-turn:2"] and res["loops_per_path"] == 4
    assert [v["name"] for v in res["variants"]] == ["base", "seed1"]
    assert res["variants"][1]["overrides"] == ["mpc.seed=1"]
    a, b = (v["runs"] for v in res["variants"])
    keys = ("path", "condition", "offset_cm", "mu_bumper", "mu_ground", "mass_scale", "cmd_delay_ms", "obs_delay_ms")
    assert len(a) == 8 and [[r[k] for k in keys] for r in a] == [[r[k] for k in keys] for r in b]  # the same loops
    assert [r["pte_m"] for r in a] != [r["pte_m"] for r in b]  # the variant's own seed: other samples
    for v in res["variants"]:
        assert v["step_ms"]["median"] > 0 and v["step_ms"]["calls"] == 3
        assert v["tables"]["overall"]["runs"] == 8 and v["tables"]["worst_cell"] is not None
        assert set(v["tables"]["cells"]) == {"mu_bumper:offset_cm", "cmd_delay_ms:obs_delay_ms"}
    md = (tmp_path / "robustness.md").read_text()
    assert "## Variants" in md and "| seed1 | stable | `mpc.seed=1` |" in md and "## Worst cell per variant" in md
    for png in ("heatmap.png", "heatmap_paths.png", "robustness.png"):
        assert (tmp_path / png).stat().st_size > 5000, png


def test_scoring_in_worker_processes_gives_the_scores_of_one_process(monkeypatch):
    """Two spawned workers (each imports JAX: a few seconds) score as this process does."""
    from experiments.bench_scoring import pushed_log
    from pushjax.closed_loop import score
    from pushjax.paths import parse

    rng, path = np.random.default_rng(0), parse("s-turn:1.5")
    logs = []
    for k in range(4):
        xy, slide = pushed_log(path, rng)
        n = len(xy)
        block = np.column_stack([xy, np.zeros(n)])
        logs.append(
            {"block": block, "slide": slide, "lost": k % 2, "steps": n, "lost_reason": "none", "success": True}
            | {"stopped": np.zeros(n, bool)}
        )
    monkeypatch.setattr(grid, "PARALLEL_FROM", 1)
    serial = grid.score_all(logs, [path] * 4, 0.03, workers=1)
    assert grid.score_all(logs, [path] * 4, 0.03, workers=2) == serial == [score(lg, path) for lg in logs]


def test_creep_friction_fits_a_law_that_grows_as_the_bumper_friction_falls(tmp_path):
    from experiments import creep_friction
    from pushjax.models import checkpoint

    args = ["--out", str(tmp_path), "--distance", "0.6", "--frictions", "0.3,0.8", "--steers", "0.05,0.1,0.15"]
    assert creep_friction.main([*args, "--save", str(tmp_path / "model")]) == 0
    payload = json.loads((tmp_path / "creep_friction.json").read_text())
    rows = {(r["mu_bumper"], r["mu_ground"], r["steer_rad"]): r for r in payload["rows"]}
    # Left turns slide the block outward, more on a slippery bumper.
    assert rows[(0.3, 0.8, 0.1)]["slide_cm_per_m"] < rows[(0.8, 0.8, 0.1)]["slide_cm_per_m"] < 0
    model, _, _ = checkpoint.load(tmp_path / "model")
    cfg = model.config
    assert tuple(cfg.slip) == tuple(payload["fit"]["slip"]) and cfg.slip_reference == (0.5, 0.5)
    # The saved law at each kept push's frictions gives the fit's prediction for it.
    from pushjax.models.stable import slide_per_metre, slip_coefficients

    kept = [r for r in payload["rows"] if not r["lost"]]
    assert len(kept) >= 9
    for r in kept:
        coef = slip_coefficients(cfg, r["mu_bumper"], r["mu_ground"])
        assert 100 * float(slide_per_metre(r["steer_rad"], coef)) == pytest.approx(r["fit_cm_per_m"], abs=1e-4)
    with pytest.raises(SystemExit):  # one level fits no dependence on the friction
        creep_friction.main([*args[:2], "--frictions", "0.5"])
