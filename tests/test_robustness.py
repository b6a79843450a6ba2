"""The robustness suite: one batched closed loop over paths and conditions; its metrics against single loops."""

import json

import numpy as np
import pytest

from experiments import robustness
from pushjax import config as config_lib
from pushjax.closed_loop import ClosedLoop, score
from pushjax.controllers import build_mpc
from pushjax.paths import Reference, parse
from pushjax.settings import Settings
from pushjax.sim.env import PushEnv

# The settings, path and batch size (4) of tests/test_closed_loop.py, so the compiled programs are shared.
OVERRIDES = ["scene.car_model=planar", "mpc.samples=64", "run.chunk=25"]
ARGS = ["--small", "--paths", "left-turn:2", "--conditions", "0,2,4,7", "--max-time", "3"]
for o in OVERRIDES[1:]:
    ARGS += ["--set", o]


def test_conditions_cover_the_issue_ranges():
    settings = config_lib.override(Settings(), OVERRIDES)
    full = robustness.conditions(settings, small=False)
    assert len(full) == 7 * 3 * 3 * 3 * 2
    assert {c["offset_cm"] for c in full} >= {-6.0, 6.0} and {c["mass_scale"] for c in full} == {0.5, 1.0, 2.0}
    assert min(c["mu_ground"] for c in full) == 0.3 and max(c["mu_bumper"] for c in full) == 0.8
    v = robustness.variations(full, seed=3)
    assert v.size == len(full) and len(set(v.seed)) == len(full)
    assert [c["name"] for c in robustness.conditions(settings, small=True)][:3] == [
        "nominal",
        "offset=-6cm",
        "offset=+6cm",
    ]
    timed = robustness.conditions(settings, small=False, timing=True)
    assert len(timed) == len(full) * 4 * 3 and {c["cmd_delay_ms"] for c in timed} == {0.0, 20.0, 40.0, 60.0}
    tv = robustness.variations(timed[:30], seed=0, timing=True)
    assert max(tv.command_delay) == 0.06 and set(tv.observation_rate) == {robustness.MOCAP_RATE}
    small = [c["name"] for c in robustness.conditions(settings, small=True, timing=True)]
    assert small[-3:] == ["cmd_delay=40ms", "obs_delay=30ms", "cmd_delay=40ms obs_delay=30ms"]


@pytest.mark.slow
def test_small_suite_writes_tables_and_matches_single_loops(tmp_path):
    assert robustness.main(ARGS + ["--out", str(tmp_path / "a")]) == 0
    res = json.loads((tmp_path / "a" / "robustness.json").read_text())
    assert (tmp_path / "a" / "robustness.png").stat().st_size > 5000
    md = (tmp_path / "a" / "robustness.md").read_text()
    assert "| offset=+6cm |" in md and "| noise=0.5cm/0.02rad |" in md
    runs = {r["condition"]: r for r in res["runs"]}
    assert list(runs) == ["nominal", "offset=+6cm", "mu_b=0.3", "noise=0.5cm/0.02rad"]
    assert all(0.0 <= r["end_speed_m_s"] <= 1.0 for r in res["runs"])
    # Independent reference: the same conditions run as single loops.
    settings = config_lib.override(Settings(), ["scene.car_model=planar"] + OVERRIDES[1:])
    loop = ClosedLoop(PushEnv(settings.scene, settings.sim), build_mpc(settings, "stable"), chunk=25)
    path = parse("left-turn:2")
    for name, kwargs in (
        ("nominal", {}),
        ("offset=+6cm", {"offset": 0.06}),
        ("noise=0.5cm/0.02rad", {"noise_xy": 0.005, "noise_yaw": 0.02, "noise_seed": 3}),
    ):
        m = score(loop.run(Reference.from_points(path), max_time=3.0, **kwargs)[0], path)
        for k in ("pte_m", "dfc_m", "goal_error_m"):
            assert abs(runs[name][k] - m[k]) < 2e-3, (name, k, runs[name][k], m[k])
    assert runs["offset=+6cm"]["dfc_m"] > 0.05 > 0.01 > runs["nominal"]["dfc_m"]
    # Deterministic for a seed.
    assert robustness.main(ARGS + ["--out", str(tmp_path / "b")]) == 0
    again = json.loads((tmp_path / "b" / "robustness.json").read_text())
    assert again["runs"] == res["runs"]
    agg = res["per_condition"]
    assert [a["group"] for a in agg] == list(runs) and all(a["runs"] == 1 for a in agg)
    assert np.isclose(res["overall"]["pte_m"]["mean"], np.mean([r["pte_m"] for r in res["runs"]]))


@pytest.mark.slow
def test_every_path_and_condition_run_in_one_batch(tmp_path):
    """Two paths x two conditions are one batch of 4 loops (one reference each) and give the runs
    that each path gives alone."""
    base = ["--small", "--conditions", "0,2", "--max-time", "2"] + [a for o in OVERRIDES[1:] for a in ("--set", o)]
    assert robustness.main(base + ["--paths", "left-turn:2,straight:1", "--out", str(tmp_path / "both")]) == 0
    both = json.loads((tmp_path / "both" / "robustness.json").read_text())["runs"]
    assert [(r["path"], r["condition"]) for r in both] == [
        ("left-turn:2", "nominal"),
        ("left-turn:2", "offset=+6cm"),
        ("straight:1", "nominal"),
        ("straight:1", "offset=+6cm"),
    ]
    assert robustness.main(base + ["--paths", "straight:1", "--out", str(tmp_path / "one")]) == 0
    one = json.loads((tmp_path / "one" / "robustness.json").read_text())["runs"]
    for a, b in zip(both[2:], one):
        for k in ("pte_m", "dfc_m", "goal_error_m"):
            assert abs(a[k] - b[k]) < 2e-3, (a["condition"], k)


def test_a_zero_or_nan_time_limit_is_refused_not_ignored(tmp_path):
    for limit in ("0", "nan"):
        with pytest.raises(SystemExit, match="--max-time"):
            robustness.main(ARGS[:-2] + ["--max-time", limit, "--out", str(tmp_path / limit)])
        assert not (tmp_path / limit).exists()
