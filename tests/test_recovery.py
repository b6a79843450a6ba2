"""Recovery: a push that loses the block without recovery reaches the goal with it (planar car, CPU)."""

import json
import math

import numpy as np
import pytest

from experiments import recovery_demo
from pushjax import config as config_lib
from pushjax.recovery import RecoveryConfig, dubins_poses, dubins_words, push_heading
from pushjax.settings import Settings

# The closed-loop settings of tests/test_closed_loop.py, so its compiled loop program is reused.
SETTINGS = config_lib.override(Settings(), ["scene.car_model=planar", "mpc.samples=64", "run.chunk=25"])


def test_dubins_paths_reach_their_goal_and_the_shortest_matches_closed_forms():
    rng = np.random.default_rng(1)
    for _ in range(200):
        start, goal = rng.uniform(-2, 2, 3), rng.uniform(-2, 2, 3)
        words = dubins_words(start, goal, 0.8)
        assert len(words) >= 4  # LSL, RSR and at least two more exist for any pair of poses
        for word, lengths in words:
            end = dubins_poses(start, word, lengths, 0.8)[-1]
            assert np.hypot(*(end[:2] - goal[:2])) < 1e-6
            assert abs((end[2] - goal[2] + math.pi) % (2 * math.pi) - math.pi) < 1e-6
            assert sum(lengths) * 0.8 >= np.hypot(*(goal[:2] - start[:2])) - 1e-9
    shortest = lambda s, g: min(sum(lv) for _, lv in dubins_words(s, g, 1.0))
    assert np.isclose(shortest((0, 0, 0), (3, 0, 0)), 3.0)  # straight ahead
    assert np.isclose(shortest((0, 0, 0), (1, 1, math.pi / 2)), math.pi / 2)  # a quarter circle left
    assert np.isclose(shortest((0, 0, 0), (0, -2, math.pi)), math.pi)  # a half circle right


def test_push_heading_picks_the_face_towards_the_goal():
    assert np.isclose(push_heading((0.0, 0.0, 0.3), (0.0, 5.0)), 0.3 + math.pi / 2)
    assert np.isclose(push_heading((1.0, 1.0, -3.0), (5.0, 1.0)), -3.0 + math.pi)
    with pytest.raises(ValueError, match="max_attempts"):
        RecoveryConfig(max_attempts=-1)


def _world(x):  # a stand-in state whose block sits at (x, 0.5), the car behind it
    from types import SimpleNamespace

    return SimpleNamespace(obs=SimpleNamespace(block=np.array([x, 0.5, 0.0]), car=np.array([x - 0.4, 0.5, 0.0])))


def _log(state, success=False):
    rows = {k: np.zeros((2, 3)) for k in ("car", "block", "observed")}
    rows.update(slide=np.zeros(2), contact=np.zeros(2, bool), command=np.zeros((2, 2)))
    return {**rows, "success": success, "final_state": state, "lost": 1, "lost_reason": "x"}


def _stand_in_recovery(monkeypatch, run, replanned, attempts=3):
    """A Recovery whose loop (``run``), planner (always ``replanned``, unless None) and manoeuvre are stand-ins:
    only the bookkeeping between attempts is under test."""
    from types import SimpleNamespace

    from pushjax import recovery

    loop = SimpleNamespace(
        env=SimpleNamespace(scene=SETTINGS.scene, sim=SETTINGS.sim),
        tol=0.03,
        mpc=SimpleNamespace(config=SETTINGS.mpc),
        run=run,
    )
    rec = recovery.Recovery(loop, SETTINGS, RecoveryConfig(max_attempts=attempts))
    monkeypatch.setattr(recovery, "score", lambda *a: {})
    if replanned is not None:
        monkeypatch.setattr(rec, "plan_block_path", lambda start, goal, extent: replanned)
    monkeypatch.setattr(rec, "manoeuvre", lambda car, block, heading: (0.3, np.zeros((2, 3))))
    return rec


def test_an_attempt_after_a_failed_approach_starts_where_that_approach_stopped(monkeypatch):
    rec = _stand_in_recovery(monkeypatch, lambda ref, **kw: [_log(_world(1.0))], np.array([[0, 0, 0], [3.0, 0, 0]]))
    seen = []

    def drive(state, backoff, path):  # each approach moves the car on 0.1 m and fails
        seen.append(float(state.obs.block[0]))
        moved = _world(seen[-1] + 0.1)
        return moved, _log(moved), False

    monkeypatch.setattr(rec, "drive", drive)
    out = rec.run(np.array([[0.0, 0.0], [3.0, 0.0]]))
    assert seen == pytest.approx([1.0, 1.1, 1.2]) and out["metrics"]["attempts"] == 3


def test_each_push_gets_its_own_time_limit(monkeypatch):
    """Without max_time a replanned 1 m push gets the default of 1 m, not that of the first 3 m path;
    a given max_time limits every push alike."""
    from pushjax.closed_loop import default_max_time
    from pushjax.paths import Reference

    limits = []

    def run(ref, max_time, **kw):
        limits.append(max_time)
        return [_log(_world(1.0))]

    short = np.array([[1.0, 0.5, 0.0], [2.0, 0.5, 0.0]])
    rec = _stand_in_recovery(monkeypatch, run, short, attempts=1)
    monkeypatch.setattr(rec, "drive", lambda state, backoff, path: (_world(1.0), _log(_world(1.0)), True))
    first = np.array([[0.0, 0.0], [3.0, 0.0]])
    rec.run(first)
    speed = SETTINGS.mpc.speed
    expected = [default_max_time(Reference.from_points(p), speed) for p in (first, short)]
    assert limits == pytest.approx(expected) and expected[1] < expected[0]
    limits.clear()
    rec.run(first, max_time=7.0)
    assert limits == [7.0, 7.0]


@pytest.mark.slow
def test_lost_block_is_recovered_and_reaches_the_goal(tmp_path):
    out = recovery_demo.run_demo(SETTINGS, "left-turn:2", -0.06, tmp_path, attempts=2)
    res, phases = out["result"], out["result"]["phases"]
    goal = recovery_demo.parse("left-turn:2")[-1, :2]
    # Without recovery (the first push alone) the block slides off the bumper in the turn.
    first = phases[0]["log"]
    assert not out["without_recovery"]["success"] and first["lost"] != 0
    assert np.hypot(*(first["block"][-1, :2] - goal)) > 1.0
    # With recovery: an approach, a replanned push, and the block within 3 cm of the goal.
    m = res["metrics"]
    assert m["success"] and 1 <= m["attempts"] <= 2
    kinds = [p["kind"] for p in phases]
    assert kinds[:3] == ["push", "approach", "push"] and phases[1]["reached"]
    log = res["log"]
    assert np.hypot(*(log["block"][-1, :2] - goal)) <= 0.03 and phases[-1]["log"]["lost"] == 0
    assert len(log["car"]) == sum(len(p["log"]["car"]) for p in phases if p.get("log") is not None)
    assert np.all(np.diff(log["phase"]) >= 0)
    # The approach ends at the pre-push pose: block centred ahead of the bumper, a face square to it.
    push2 = phases[2]["log"]
    car0 = phases[1]["log"]["car"][-1]
    block0 = phases[1]["log"]["block"][-1]
    c, s = math.cos(car0[2]), math.sin(car0[2])
    rel = np.array(
        [c * (block0[0] - car0[0]) + s * (block0[1] - car0[1]), -s * (block0[0] - car0[0]) + c * (block0[1] - car0[1])]
    )
    standback = SETTINGS.scene.bumper_offset + SETTINGS.sim.gap + 0.5 * SETTINGS.scene.block_side
    # Within 4 cm both ways: the pure pursuit ends 2.8 cm (without mpc.landing) and 3.1 cm (with it) to
    # the side here, as the lost block came to rest 6 mm apart.
    assert abs(rel[0] - standback) < 0.04 and abs(rel[1]) < 0.04
    face = (block0[2] - car0[2] + math.pi / 4) % (math.pi / 2) - math.pi / 4
    assert abs(face) < 0.1
    assert push2["contact"].any()  # the bumper met the block again
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["with_recovery"]["success"] and not saved["without_recovery"]["success"]
    assert (tmp_path / "recovery.png").stat().st_size > 5000


def test_demo_refuses_a_bad_out_before_running(tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("x")
    assert recovery_demo.main(["--out", str(afile), "--attempts", "0", "--path", "straight:0.5"]) == 2
    assert "is a file" in capsys.readouterr().err


def test_a_block_behind_the_car_is_approached_forwards():
    """Reversing into a block behind the car collides at every backoff but 0: the car drives off."""
    from types import SimpleNamespace

    from pushjax import recovery

    loop = SimpleNamespace(env=SimpleNamespace(scene=SETTINGS.scene, sim=SETTINGS.sim), tol=0.03)
    rec = recovery.Recovery(loop, SETTINGS)
    car, block = np.array([0.0, 0.0, 0.0]), np.array([-0.5, 0.0, 0.0])
    backoff, path = rec.manoeuvre(car, block, push_heading(block, (-3.0, 0.0)))
    assert backoff == 0.0 and len(path) > 10
    assert not rec._collides(path, block)
    with pytest.raises(ValueError, match="backoffs"):
        RecoveryConfig(backoffs=(0.4, -0.1))


def test_planners_are_kept_per_map_and_off_map_plans_give_up(monkeypatch):
    """A later plan on a map the first one holds reuses it; a larger map builds another; a start
    the planner refuses ends the attempts with its reason instead of an exception."""
    import pushjax.planning.planner as planner_mod

    class StubPlanner:  # refuses starts off its map, as Planner.check_query does
        def __init__(self, settings, extent):
            self.extent = extent
            built.append(extent)

        def plan(self, start, goal):
            x0, x1, y0, y1 = self.extent
            assert not (x0 <= start[0] < x1 and y0 <= start[1] < y1), "only off-map starts are planned here"
            raise ValueError(f"start {start[:2]} is outside the map")

    built = []
    monkeypatch.setattr(planner_mod, "planner_from_settings", StubPlanner)
    rec = _stand_in_recovery(monkeypatch, lambda ref, **kw: [_log(_world(1.0))], None, attempts=1)
    assert rec._planner_for((-3, 6, -3, 3)) is rec._planner_for((-2, 5, -3, 3)) and len(built) == 1
    rec._planner_for((-11, 3, -3, 7))
    assert len(built) == 2
    rec._planners = {}
    monkeypatch.setattr(rec, "_planner_for", lambda extent: StubPlanner(None, (5, 6, 5, 6)))
    give_up = rec.run(np.array([[0.0, 0.0], [3.0, 0.0]]))["phases"][-1]
    assert give_up["kind"] == "give-up" and "outside the map" in give_up["why"]
