"""The onboard MPC's planner (hardware.planner and its use in hardware.mpc_controller.HardwareMPC):
plans walked by time against a NumPy reference, the MPC every N cycles with the plan's commands in
between, a planner thread that never makes a cycle wait (a deliberately slow fake MPC), stale plans
that stop the car, a failing planner that stops the loop, and the shipped LSTM loop config."""

import json
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from hardware.confio import ConfigError, from_dict, load_json
from hardware.control_loop import ControlLoop, ControlLoopConfig, run_config
from hardware.controllers import Observation
from hardware.planner import InlinePlanner, Plan, PlannerConfig, PlannerError, PlannerThread
from hardware.poses import PoseSample
from pushjax.cyclelog import CycleLog, read_log

ROOT = Path(__file__).resolve().parents[1]
H, STEP_DT = 6, 0.04


class FakeMPC:
    """Stands in for pushjax's MPC in HardwareMPC: plan ``p`` (0-based call count) drives at
    ``0.3 + 0.01 p`` m/s and steers ``0.01 j`` rad at horizon step ``j``, so a command says which plan
    and which step it came from. ``delay`` s per step (a slow MPC); ``gate``: an Event each step
    waits on once ``calls >= gate_after``; ``fail_at``: the call that raises."""

    def __init__(self, history=4, delay=0.0, gate=None, gate_after=1, fail_at=None, horizon=H):
        self.model = SimpleNamespace(history_size=history, name="fake")
        landing = SimpleNamespace(enabled=True, stop_speed=0.02)
        self.config = SimpleNamespace(step_dt=STEP_DT, command_delay=0.0, landing=landing, horizon=horizon)
        self.delay, self.gate, self.gate_after, self.fail_at = delay, gate, gate_after, fail_at
        self.calls = 0
        self.seen = []  # (history.length, history.block_rel) of each step

    def init(self):
        return SimpleNamespace(progress=0.0)

    @staticmethod
    def plan(p, horizon=H):
        return np.stack([np.full(horizon, 0.3 + 0.01 * p), 0.01 * np.arange(horizon)], axis=1)

    def step(self, state, history, reference):
        p, self.calls = self.calls, self.calls + 1
        if p == self.fail_at:
            raise RuntimeError("the MPC blew up")
        if self.gate is not None and p >= self.gate_after:
            self.gate.wait(10.0)
        time.sleep(self.delay)
        self.seen.append((int(history.length), np.asarray(history.block_rel).copy()))
        plan = self.plan(p, self.config.horizon)
        info = SimpleNamespace(plan=plan, stopped=np.bool_(False), progress=np.float32(0.01 * p))
        return plan[0], state, info


def controller(mpc, **planner):
    from hardware.mpc_controller import HardwareMPC

    return HardwareMPC(mpc, planner=PlannerConfig(**planner), warmup=False)


def push_obs(i, dt=0.02, goal=(5.0, 0.0)):
    """Cycle ``i`` of a straight push: block 1 cm further each cycle, car 0.27 m behind it."""
    return Observation(dt * i, (-0.27 + 0.01 * i, 0.0, 0.0), (0.01 * i, 0.0, 0.0), goal, 0.0, (0.3, 0.0))


def test_plan_walks_its_commands_by_time_against_numpy():
    rng = np.random.default_rng(0)
    for _ in range(20):
        h, step_dt, t0 = int(rng.integers(1, 9)), float(rng.uniform(0.01, 0.2)), float(rng.uniform(-1, 1))
        commands = rng.normal(size=(h, 2))
        plan = Plan(t0=t0, step_dt=step_dt, commands=commands, t_obs=t0 - 0.01)
        for t in t0 + rng.uniform(-0.5, (h + 1) * step_dt, 50):
            j = int(np.floor((t - t0) / step_dt))
            got = plan.command_at(t)
            if j >= h:
                assert got is None
            else:
                np.testing.assert_array_equal(got, commands[max(j, 0)])
        assert plan.age(t0 + 1.0) == pytest.approx(1.01)


def test_planner_config_names_the_bad_field():
    assert from_dict(PlannerConfig, {}) == PlannerConfig("inline", 1, 0.3)
    for bad, field in (({"mode": "thread"}, "mode"), ({"every": 0}, "every"), ({"max_age": 0}, "max_age")):
        with pytest.raises(ConfigError, match=f"planner.{field}"):
            from_dict(PlannerConfig, bad, "planner.")
    with pytest.raises(ConfigError, match="every.*whole number"):
        PlannerConfig(every=2.5).check()


def test_mpc_every_n_cycles_holds_and_advances_the_plans_commands():
    """Inline, every 3 cycles: plan p is made at cycle 3p from that cycle's observation; cycles in
    between send its command for their own time (20 ms cycles over 40 ms plan steps: steps 0, 0, 1),
    and every cycle records a history row."""
    mpc = FakeMPC(history=4)
    ctrl = controller(mpc, every=3)
    sent = []
    for i in range(12):
        sent.append(ctrl(push_obs(i)))
        assert ctrl.status == "push" and ctrl.plan_age == pytest.approx(0.02 * (i % 3))
    assert mpc.calls == 4
    for i, command in enumerate(sent):
        p = i // 3
        j = int(np.floor((0.02 * i - 0.02 * 3 * p) / STEP_DT + 1e-9))
        np.testing.assert_allclose(command, FakeMPC.plan(p)[j])
    # The MPC saw one history row per cycle (and reset's, from the first observation): at cycle 3p,
    # min(3p + 2, 4) valid rows, the newest the block now.
    for p, (length, rel) in enumerate(mpc.seen):
        assert length == min(3 * p + 2, 4)
        np.testing.assert_allclose(rel[-1], [0.27, 0.0, 0.0], atol=1e-6)
    assert ctrl.stats()["plans"] == 4 and ctrl.stats()["stale_cycles"] == 0


def test_every_cycle_inline_sends_each_plans_first_command():
    mpc = FakeMPC(history=1)
    ctrl = controller(mpc)
    for i in range(5):
        np.testing.assert_allclose(ctrl(push_obs(i)), FakeMPC.plan(i)[0])
    assert mpc.calls == 5 and ctrl.plan_age == 0.0


def test_a_stale_plan_stops_the_car_until_a_fresh_one_comes():
    """Async, max_age 0.1 s: while the planner is stuck after its first plan, the cycles walk that plan
    until it is 0.1 s old, then stop (steering held) as ``plan_stale``; the next plan drives again."""
    gate = threading.Event()
    mpc = FakeMPC(history=2, gate=gate, gate_after=1)
    ctrl = controller(mpc, mode="async", every=2, max_age=0.1)
    try:
        assert ctrl(push_obs(0)) == (0.0, 0.0) and ctrl.status == "planning"
        assert ctrl.planner.wait_idle(10.0)
        out = {i: ctrl(push_obs(i)) for i in range(1, 9)}  # the second request waits at the gate
        for i in range(1, 6):  # ages 0.02 .. 0.1 s: plan 0's steps by time
            np.testing.assert_allclose(out[i], FakeMPC.plan(0)[int(np.floor(0.02 * i / STEP_DT + 1e-9))])
        for i in (6, 7, 8):  # older than 0.1 s: a stop, the last steering held
            assert out[i] == (0.0, FakeMPC.plan(0)[2, 1])
        assert ctrl.status == "plan_stale" and ctrl.stale_cycles == 3
        gate.set()  # plan 1 comes, from cycle 2's observation: stale too; cycle 9 asks for plan 2
        assert ctrl.planner.wait_idle(10.0)
        ctrl(push_obs(9))
        assert ctrl.planner.wait_idle(10.0)
        assert ctrl(push_obs(10))[0] == pytest.approx(0.32) and ctrl.status == "push"
        assert ctrl.plan_age == pytest.approx(0.02)
    finally:
        gate.set()
        ctrl.close()


class Source:
    """A pose source for ControlLoop: a block ahead of a car that stays put (pushing, no goal)."""

    def read(self, wall):
        return PoseSample(wall, (-0.27, 0.0, 0.0), (0.0, 0.0, 0.0))

    def close(self):
        pass


class Sink:
    def __init__(self):
        self.sent, self.stops = [], 0

    def send(self, speed, steer):
        self.sent.append((speed, steer))

    def stop(self):
        self.stops += 1

    def close(self):
        pass


def test_a_slow_planner_thread_never_makes_a_cycle_wait(tmp_path):
    """A fake MPC taking 0.25 s a step, on the planner thread: the 50 Hz loop's cycles do not wait for
    it (each lasts far less than a step); they stop while there is no plan, then send the held plan's
    commands for their time, with the plan's age in the log, and stop once it is older than max_age."""
    mpc = FakeMPC(history=3, delay=0.25, horizon=20)
    ctrl = controller(mpc, mode="async", every=5, max_age=0.35)
    log = CycleLog(tmp_path / "log.jsonl")
    sink = Sink()
    loop = ControlLoop(Source(), sink, ctrl, log, rate_hz=50.0, goal=(5.0, 0.0))
    try:
        stats = loop.run(duration_s=10.0, max_cycles=50)
    finally:
        ctrl.close()
        log.close()
    rows = read_log(tmp_path / "log.jsonl")
    assert len(rows) == 50 and stats["planner"]["mode"] == "async"
    assert max(r["cycle_time"] for r in rows) < 0.125  # no cycle waited for a 0.25 s step
    statuses = [r["status"] for r in rows]
    assert statuses[0] == "planning" and "push" in statuses
    first = statuses.index("push")
    assert all(s == "planning" for s in statuses[:first]) and all(r["speed"] == 0.0 for r in rows[:first])
    for r in rows[first:]:
        if r["status"] == "push":
            assert 0.0 <= r["plan_age"] <= 0.35 and any(
                np.isclose(r["speed"], 0.3 + 0.01 * p) for p in range(mpc.calls + 1)
            )
        else:
            assert r["status"] == "plan_stale" and r["speed"] == 0.0 and r["plan_age"] > 0.35
    assert stats["planner"]["plans"] >= 1 and sink.stops >= 1


def test_a_failing_planner_thread_stops_the_loop_with_the_car_stopped(tmp_path):
    mpc = FakeMPC(history=1, fail_at=1)
    ctrl = controller(mpc, mode="async", every=2)
    sink = Sink()
    loop = ControlLoop(Source(), sink, ctrl, None, rate_hz=50.0, goal=(5.0, 0.0))
    with pytest.raises(PlannerError, match="the MPC blew up"):
        loop.run(duration_s=10.0, max_cycles=200)
    assert sink.stops == 1 and 1 < loop.cycles < 200
    ctrl.close()


def test_inline_and_thread_planners_count_plans_and_refusals():
    inline = InlinePlanner(lambda r: Plan(0.0, 0.1, np.zeros((1, 2)), r))
    assert inline.submit(1.0) and inline.latest().t_obs == 1.0 and inline.latest().seq == 1
    gate = threading.Event()

    def slow(r):
        gate.wait(10.0)
        return Plan(r, 0.1, np.zeros((2, 2)), r)

    thread = PlannerThread(slow)
    try:
        assert thread.submit(1.0) and not thread.submit(2.0) and thread.busy
        assert thread.latest() is None  # nothing waits for the plan being made
        gate.set()
        assert thread.wait_idle(10.0) and thread.latest().t_obs == 1.0
        assert thread.stats()["plans"] == 1 and thread.stats()["refused"] == 1
    finally:
        gate.set()
        thread.close()


def test_shipped_lstm_loop_config_loads_and_runs_dry_run_cycles(tmp_path):
    """hardware/examples/loop_dry_run_lstm.json: the shipped LSTM on a planner thread; a few cycles of
    its dry run give commands, plan ages in the log and the planner's counts."""
    from pushjax.sim.scene import SceneConfig, build_mjcf

    path = ROOT / "hardware" / "examples" / "loop_dry_run_lstm.json"
    cfg = load_json(ControlLoopConfig, path)
    assert cfg.controller["name"] == "mpc_lstm" and cfg.controller["params"]["planner"]["mode"] == "async"
    scene = tmp_path / "scene.xml"
    scene.write_text(build_mjcf(SceneConfig()))
    data = json.loads(path.read_text())
    data.update(max_cycles=40, source={**data["source"], "mjcf": str(scene)}, log={"path": str(tmp_path / "l.jsonl")})
    events = []
    stats = run_config(from_dict(ControlLoopConfig, data), emit=events.append)
    rows = read_log(tmp_path / "l.jsonl")
    assert stats["cycles"] == len(rows) == 40 and events[-1]["event"] == "final"
    assert stats["planner"]["plans"] >= 1 and stats["controller_non_finite"] == 0
    pushing = [r for r in rows if r["status"] == "push"]
    assert pushing and all(r["plan_age"] is not None and r["speed"] > 0 for r in pushing)


def test_the_factory_shifts_warm_starts_by_the_planning_period_and_checks_the_history_rate():
    """Built for a loop at ``rate_hz``: ``mpc.control_dt`` is ``every / rate_hz``; a model that reads
    a history (rows 0.02 s apart) at another loop rate is refused before anything compiles."""
    from hardware.controllers import make_controller

    ctrl = make_controller("mpc_stable", {"set": {"mpc.samples": 16}, "planner": {"mode": "async", "every": 5}}, 50.0)
    assert ctrl.mpc.config.control_dt == pytest.approx(0.1) and isinstance(ctrl.step_s, float)
    ctrl.close()
    with pytest.raises(ConfigError, match="planner.every"):
        make_controller("mpc_stable", {"planner": {"every": 0}}, 50.0)
    with pytest.raises(ValueError, match="unknown field"):
        make_controller("mpc_stable", {"planner": {"period": 0.1}}, 50.0)
    with pytest.raises(ValueError, match="history rows 0.02 s apart.*50 Hz"):
        make_controller("mpc_lstm", {"set": {"mpc.samples": 8, "mpc.horizon": 2}}, 100.0)
