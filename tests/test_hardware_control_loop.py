"""The onboard control loop: controller factory, the pure-pursuit baseline, deadline monitoring,
stops on shutdown and on exceptions, and the cycle log formats."""

import json
import math
import signal
import time

import numpy as np
import pytest

from hardware import protocol, udp
from hardware.confio import ConfigError, from_dict
from hardware.control_loop import ControlLoop, ControlLoopConfig
from hardware.controllers import Observation, PurePursuitPush, block_in_car_frame, make_controller
from hardware.poses import MocapSource, PoseSample
from hardware.sender import PoseSender
from hardware.testing import Proc
from pushjax.cyclelog import COLUMNS, CycleLog, read_log


class FakeSource:
    def __init__(self, pose=PoseSample(0.0, (-0.31, 0.0, 0.0), (0.0, 0.0, 0.0)), missing=()):
        self.pose, self.missing, self.reads = pose, set(missing), 0

    def read(self, wall):
        self.reads += 1
        if self.reads - 1 in self.missing:
            return None
        return PoseSample(wall, self.pose.car, self.pose.block)

    def close(self):
        pass


class FakeSink:
    def __init__(self):
        self.sent, self.stops = [], 0

    def send(self, speed, steer):
        self.sent.append((speed, steer))

    def stop(self):
        self.stops += 1

    def close(self):
        pass


class Scripted:
    """A controller that sleeps ``slow_s`` on the listed cycles, or raises on ``fail_at``."""

    def __init__(self, slow=(), slow_s=0.0, fail_at=None, value=(0.3, 0.05)):
        self.slow, self.slow_s, self.fail_at, self.value = set(slow), slow_s, fail_at, value
        self.n = 0
        self.was_reset = False

    def reset(self, obs):
        self.was_reset = True

    def __call__(self, obs):
        k, self.n = self.n, self.n + 1
        if k == self.fail_at:
            raise RuntimeError("controller blew up")
        if k in self.slow:
            time.sleep(self.slow_s)
        return self.value


def test_factory_builds_baselines_and_rejects_bad_names():
    assert isinstance(make_controller("pure_pursuit", {"speed": 0.3}), PurePursuitPush)
    make_controller("stop")
    with pytest.raises(ValueError, match="unknown; expected one of .*pure_pursuit.*mpc_lstm"):
        make_controller("warp_drive")
    with pytest.raises(ValueError, match="pure_pursuit"):
        make_controller("pure_pursuit", {"no_such_param": 1})
    with pytest.raises(ValueError, match="pure_pursuit.speed"):
        make_controller("pure_pursuit", {"speed": -1.0})


def obs(car, block, goal=(1.0, 0.0)):
    return Observation(0.0, car, block, goal)


def test_pure_pursuit_geometry():
    c = PurePursuitPush()
    start = obs((-0.31, 0.0, 0.0), (0.0, 0.0, 0.0))
    c.reset(start)
    speed, steer = c(start)
    assert speed == pytest.approx(0.4) and steer == pytest.approx(0.0, abs=1e-12)
    # the goal lies to the left of the car's heading: steer left (positive), within the limit
    c.reset(obs((-0.31, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.5)))
    speed, steer = c(obs((-0.31, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.5)))
    assert 0 < steer <= 0.38
    # mirrored situation steers right by the same amount
    c2 = PurePursuitPush()
    c2.reset(obs((-0.31, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, -0.5)))
    assert c2(obs((-0.31, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, -0.5)))[1] == pytest.approx(-steer)
    # at the goal: stop
    assert c(obs((0.69, 0.0, 0.0), (1.0, 0.49, 0.0), (1.0, 0.5))) == (0.0, 0.0) and c.status == "goal"
    # block beside the car: lost, stop
    c.reset(start)
    assert c(obs((0.0, 0.0, 0.0), (0.0, 1.0, 0.0))) == (0.0, 0.0) and c.status == "lost"
    # block rode past the goal: stop
    c.reset(start)
    assert c(obs((0.9, 0.0, 0.0), (1.2, 0.0, 0.0))) == (0.0, 0.0) and c.status == "passed"
    assert block_in_car_frame((1.0, 1.0, math.pi / 2), (1.0, 2.0, 0.0)) == pytest.approx((1.0, 0.0))


def test_overruns_are_counted_logged_and_skip_slots(tmp_path):
    log = CycleLog(tmp_path / "log.jsonl")
    ctrl = Scripted(slow=(3, 7, 11), slow_s=0.05)  # 50 ms work in a 20 ms period always overruns
    sink = FakeSink()
    loop = ControlLoop(FakeSource(), sink, ctrl, log, rate_hz=50.0)
    stats = loop.run(duration_s=10.0, max_cycles=20)
    log.close()
    rows = read_log(tmp_path / "log.jsonl")
    assert stats["overruns"] >= 3 and [r["cycle"] for r in rows if r["overrun"]][:3] == [3, 7, 11]
    assert stats["skipped_slots"] >= 3
    assert len(rows) == stats["cycles"] and set(rows[0]) == set(COLUMNS)
    assert ctrl.was_reset and sink.stops == 1 and sink.sent[0] == (0.3, 0.05)


def test_exception_sends_stop_and_propagates(tmp_path):
    sink = FakeSink()
    loop = ControlLoop(FakeSource(), sink, Scripted(fail_at=4), None, rate_hz=100.0)
    with pytest.raises(RuntimeError, match="blew up"):
        loop.run(duration_s=5.0)
    assert sink.stops == 1 and len(sink.sent) == 4


class Ending(Scripted):
    """Pushes for ``after`` cycles, then reports ``status`` (and stops) as the push monitor would."""

    def __init__(self, after, status):
        super().__init__(value=(np.float32(0.3), np.float64(0.05)))  # NumPy scalars, as JAX models give
        self.after, self.end, self.status = after, status, "push"

    def __call__(self, obs):
        if self.n >= self.after:
            self.status = self.end
            return 0.0, 0.0
        return super().__call__(obs)


@pytest.mark.parametrize("status", ["goal", "passed", "lost"])
def test_loop_ends_when_the_push_is_over_and_logs_numpy_commands(tmp_path, status):
    log = CycleLog(tmp_path / "log.jsonl")
    sink = FakeSink()
    goal = (0.02, 0.0)  # 2 cm from the block: within the 3 cm tolerance, so only "lost" misses it
    stats = ControlLoop(FakeSource(), sink, Ending(3, status), log, rate_hz=200.0, goal=goal).run(duration_s=5.0)
    log.close()
    rows = read_log(tmp_path / "log.jsonl")
    assert stats["cycles"] == 4 and stats["final_status"] == status and stats["reached_goal"] == (status != "lost")
    assert stats["goal_error"] == pytest.approx(0.02) and stats["goal_tolerance"] == 0.03
    assert [r["status"] for r in rows] == ["push"] * 3 + [status] and rows[0]["speed"] == pytest.approx(0.3)
    assert sink.sent[-1] == (0.0, 0.0) and sink.stops == 1
    stats = ControlLoop(FakeSource(), FakeSink(), Ending(3, status), None, rate_hz=200.0, stop_at_goal=False).run(
        duration_s=5.0, max_cycles=6
    )
    assert stats["cycles"] == 6  # told not to stop: it runs on, commanding zero speed


def test_pose_wait_ends_on_a_signal_and_bad_sources_and_sinks_are_refused():
    from hardware.control_loop import UdpSink
    from hardware.poses import wait_for_pose
    from hardware.sender import CommandSender

    start = time.monotonic()
    assert wait_for_pose(FakeSource(missing=range(10**6)), 30.0, running=lambda: False) is None
    assert time.monotonic() - start < 1.0
    with pytest.raises(ConfigError, match="source.bind"):  # spoofable poses from the network
        MocapSource(bind="0.0.0.0", port=0)
    inherited = udp.bind_udp("0.0.0.0", 0)  # as a systemd socket unit hands it over
    with pytest.raises(ConfigError, match="source.fd"):
        MocapSource(fd=inherited.detach())
    for age in (math.inf, 1e300, -0.1, 0.0):  # a frozen pose must go stale
        with pytest.raises(ConfigError, match="source.max_age"):
            MocapSource(port=0, max_age=age)
    with pytest.raises(ValueError, match="source.port"):
        MocapSource(port=70000)
    with pytest.raises(ValueError, match="sink.port"):
        UdpSink(port=70000)
    for n in (-1, 10**12, 2.5, True):
        with pytest.raises(ValueError, match="arm_packets"):
            CommandSender(udp.LOOPBACK, 47010, arm_packets=n)


def test_missing_pose_commands_zero_speed_and_non_finite_output_is_refused():
    sink = FakeSink()
    loop = ControlLoop(FakeSource(missing=(0, 1)), sink, Scripted(value=(math.nan, 0.1)), None, rate_hz=200.0)
    stats = loop.run(duration_s=5.0, max_cycles=5)
    assert stats["no_pose_cycles"] == 2 and stats["controller_non_finite"] == 3
    assert all(s == (0.0, 0.0) or s[0] == 0.0 for s in sink.sent)
    assert all(math.isfinite(v) for s in sink.sent for v in s)


@pytest.mark.parametrize("stop_at_goal", [True, False])
def test_poses_lost_mid_push_stop_the_car_latched_and_end_the_run(tmp_path, stop_at_goal):
    """Before the first pose a missing one commands speed 0; once the push runs, a missing pose (the
    stream died, or went stale for max_age) sends the latched stop at once and ends the run: a stream
    that comes back must not restart the car on its own."""
    sink = FakeSink()
    log = CycleLog(tmp_path / "log.jsonl")
    source = FakeSource(missing=(0, 1, 5, 6))
    loop = ControlLoop(source, sink, Scripted(), log, rate_hz=200.0, stop_at_goal=stop_at_goal)
    stats = loop.run(duration_s=5.0, max_cycles=20)
    log.close()
    assert stats["cycles"] == 6 and stats["final_status"] == "pose_lost" and stats["no_pose_cycles"] == 3
    assert sink.sent == [(0.0, 0.0)] * 2 + [(0.3, 0.05)] * 3  # nothing sent after the loss but stops
    assert sink.stops == 2  # the stop at the loss, and the loop's last one
    assert [r["status"] for r in read_log(tmp_path / "log.jsonl")][-1] == "pose_lost"


@pytest.mark.parametrize("suffix", [".jsonl", ".csv"])
def test_cycle_log_round_trip(tmp_path, suffix):
    path = tmp_path / f"log{suffix}"
    log = CycleLog(path)
    log.write(
        {"t": 1.5, "cycle": 0, "car_x": 0.1, "speed": 0.2, "overrun": False, "status": "push", "pose_age": math.nan}
    )
    log.write({"t": 1.6, "cycle": 1, "overrun": True, "status": "no_pose"})
    log.close()
    rows = read_log(path)
    assert rows[0]["car_x"] == 0.1 and rows[0]["pose_age"] is None and rows[0]["status"] == "push"
    assert rows[1]["overrun"] is True and rows[1]["car_x"] is None and rows[1]["cycle"] == 1
    with pytest.raises(ValueError, match="log.format"):
        CycleLog(tmp_path / "x.txt", "xml")


def test_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="rate_hz"):
        from_dict(ControlLoopConfig, {"rate_hz": 0})
    with pytest.raises(ConfigError, match="source.kind"):
        from_dict(ControlLoopConfig, {"source": {"kind": "radar"}})
    with pytest.raises(ConfigError, match="sink.kind"):
        from_dict(ControlLoopConfig, {"source": {"kind": "sim", "mjcf": "x"}, "sink": {"kind": "udp"}})
    with pytest.raises(ConfigError, match=r"goal\[1\]"):
        from_dict(ControlLoopConfig, {"goal": [0.0, math.inf]})


def test_mocap_source_keeps_newest_authentic_fresh_pose():
    key = b"mocap-key-0123456789"
    src = MocapSource(port=0, key=key, max_age=0.5)
    tx = udp.sender_socket()
    try:
        addr = (udp.LOOPBACK, src.port)
        now = time.time()
        good = protocol.Pose(10, now, (1.0, 2.0, 0.1), (1.3, 2.0, 0.1))
        for data in (
            protocol.encode_pose(good, key),
            protocol.encode_pose(protocol.Pose(9, now, (9, 9, 9), (9, 9, 9)), key),  # older
            protocol.encode_pose(protocol.Pose(11, now, (8, 8, 8), (8, 8, 8))),  # unsigned
            protocol.encode_pose(protocol.Pose(12, now, (math.nan, 0, 0), (0, 0, 0)), key),
            b"junk",
        ):
            tx.sendto(data, addr)
        end = time.monotonic() + 5
        while sum(src.counts.values()) < 5 and time.monotonic() < end:
            src.read(time.time())
            time.sleep(0.005)
        p = src.read(time.time())
        assert p is not None and p.car == (1.0, 2.0, 0.1)
        assert src.counts["old_seq"] == 1 and src.counts["auth_missing"] == 1 and src.counts["non_finite"] == 1
        assert src.read(now + 5.0) is None  # stale
    finally:
        tx.close()
        src.close()


def test_sim_source_lockstep_pushes_the_block(tmp_path):
    from hardware.control_loop import run_config
    from pushjax.sim.scene import SceneConfig, build_mjcf

    scene = tmp_path / "scene.xml"
    scene.write_text(build_mjcf(SceneConfig()))
    cfg = from_dict(
        ControlLoopConfig,
        {
            "rate_hz": 100,
            "max_cycles": 100,
            "duration_s": 10,
            "goal": [1.0, 0.0],
            "source": {"kind": "sim", "mjcf": str(scene)},
            "sink": {"kind": "sim"},
            "log": {"path": str(tmp_path / "loop.jsonl")},
        },
    )
    stats = run_config(cfg, emit=lambda e: None)
    assert stats["cycles"] == 100 and stats["block"][0] > 0.05
    rows = read_log(tmp_path / "loop.jsonl")
    assert rows[-1]["block_x"] > rows[0]["block_x"]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_control_loop_process_sends_latched_stop_on_sigterm(tmp_path, sig):
    """A real control-loop process fed by a pose stream: on SIGTERM, or SIGHUP from a dropped ssh
    session, its last packets are stops."""
    car = udp.bind_udp(udp.LOOPBACK, 0)
    cfg = tmp_path / "loop.json"
    cfg.write_text(
        json.dumps(
            {
                "rate_hz": 50,
                "duration_s": 20,
                "goal": [1.0, 0.0],
                "pose_wait_s": 5,
                "source": {"kind": "mocap", "port": 0},
                "sink": {"kind": "udp", "port": car.getsockname()[1]},
                "log": {"path": str(tmp_path / "loop.jsonl")},
            }
        )
    )
    proc = Proc(["-m", "hardware.control_loop", "--config", str(cfg)])
    got = []
    try:
        mocap_port = proc.wait_event("ready", 20)["mocap_port"]
        poses = PoseSender(udp.LOOPBACK, mocap_port)
        end = time.monotonic() + 10
        while time.monotonic() < end and sum(1 for c in got if c.speed > 0) < 10:
            poses.send((-0.31, 0.0, 0.0), (0.0, 0.0, 0.0))
            got += [protocol.decode_command(d).packet for d in udp.drain(car)]
            time.sleep(0.01)
        poses.close()
        assert proc.terminate(sig=sig) == 0
        end = time.monotonic() + 2
        while time.monotonic() < end:
            got += [protocol.decode_command(d).packet for d in udp.drain(car)]
            time.sleep(0.01)
        final = proc.wait_event("final", 5)
    finally:
        proc.kill()
        car.close()
    assert any(c.arm for c in got[:10]) and sum(1 for c in got if c.speed > 0) >= 10
    assert got[-1].stop and got[-1].speed == 0.0
    assert final["cycles"] >= 10


def test_mocap_source_shares_the_jump_filter_and_statistics():
    """The project's UDP pose stream gets the checks of every motion-capture source: a one-packet
    jump is refused, a sequence gap counts as dropped, and rate and latency reach the cycle log."""
    src = MocapSource(port=0, max_age=0.5, filter={"max_speed": 1.0})
    tx = udp.sender_socket()
    try:
        addr = (udp.LOOPBACK, src.port)
        now = time.time()
        seqs = [1, 2, 3, 5, 6]  # 4 lost on the way
        xs = [0.0, 0.005, 0.5, 0.015, 0.02]  # the third packet jumps 0.5 m in 8 ms
        for k, (seq, x) in enumerate(zip(seqs, xs)):
            t = now - 0.04 + k / 120
            tx.sendto(protocol.encode_pose(protocol.Pose(seq, t, (x, 0.0, 0.0), (x + 0.3, 0.0, 0.0))), addr)
        end = time.monotonic() + 5
        while src.counts["ok"] < 5 and time.monotonic() < end:
            src.read(time.time())
            time.sleep(0.005)
        p = src.read(time.time())
        assert p is not None and p.car == (0.02, 0.0, 0.0)
        fields = src.log_fields()
        assert fields["pose_rejected"] == 2 and fields["pose_dropped"] == 2  # car and block each
        assert fields["pose_rate_hz"] == 4.0 and 0.0 < fields["pose_latency"] < 1.0
        assert src.summary()["car"]["accepted"] == 4 and src.summary()["packets"]["ok"] == 5
    finally:
        tx.close()
        src.close()
    with pytest.raises(ConfigError, match="source.filter.reacquire"):
        MocapSource(port=0, filter={"reacquire": 0})


class Sliding:
    """Poses along x: the block at ``x[k]`` on read k (the last value held), the car 0.31 m behind."""

    def __init__(self, xs):
        self.xs, self.reads = list(xs), 0

    def read(self, wall):
        x = self.xs[min(self.reads, len(self.xs) - 1)]
        self.reads += 1
        return PoseSample(wall, (x - 0.31, 0.0, 0.0), (x, 0.0, 0.0))

    def close(self):
        pass


@pytest.mark.parametrize("slide_to, reached", [(1.045, False), (1.01, True)])
def test_the_loop_settles_and_judges_the_goal_as_the_score_does(tmp_path, slide_to, reached):
    """The controller says "goal" with the block 2 cm short; the block slides on after the stop (to
    4.5 cm past the goal, or to 1 cm past). The loop logs "settle" rows until both are at rest, and
    its reached_goal is score_cycle_log's success: the same last row, the tolerance the log carries."""
    from pushjax.metrics import score_cycle_log

    xs = [0.9, 0.94, 0.98] + list(np.linspace(0.98, slide_to, 5)[1:])
    log = CycleLog(tmp_path / "log.csv")
    ctrl = Ending(2, "goal")
    stats = ControlLoop(Sliding(xs), FakeSink(), ctrl, log, rate_hz=100.0, goal=(1.0, 0.0), settle_s=2.0).run(5.0)
    log.close()
    rows = read_log(tmp_path / "log.csv")
    statuses = [r["status"] for r in rows]
    assert statuses[:3] == ["push", "push", "goal"] and set(statuses[3:]) == {"settle"}
    assert rows[-1]["block_x"] == pytest.approx(slide_to) and len(rows) < 60  # ended at rest, well before 2 s
    assert stats["final_status"] == "goal" and stats["reached_goal"] is reached
    assert all(r["goal_tolerance"] == 0.03 for r in rows)
    score = score_cycle_log(tmp_path / "log.csv")
    assert score["success"] is reached and score["goal_error_m"] == pytest.approx(stats["goal_error"])
    assert score["goal_tolerance_m"] == 0.03
    assert score_cycle_log(tmp_path / "log.csv", tolerance=0.05)["success"]  # an explicit tolerance wins


def test_settling_ends_after_settle_s_when_the_block_never_rests(tmp_path):
    xs = [0.0, 0.01, 0.02] + [0.02 + 0.01 * k for k in range(1, 1000)]  # 1 m/s at 100 Hz, forever
    stats = ControlLoop(Sliding(xs), FakeSink(), Ending(2, "goal"), None, rate_hz=100.0, settle_s=0.3).run(5.0)
    assert stats["final_status"] == "goal" and 25 <= stats["cycles"] - 3 <= 40


def test_reached_goal_is_one_definition_for_old_and_new_logs():
    from pushjax.cyclelog import GOAL_TOLERANCE, reached_goal

    row = {"block_x": 1.04, "block_y": 0.0, "goal_x": 1.0, "goal_y": 0.0}  # 4 cm off
    assert GOAL_TOLERANCE == 0.03 and not reached_goal(row, False)  # a log without the column: 3 cm
    assert reached_goal({**row, "goal_tolerance": 0.05}, False) and not reached_goal(
        {**row, "goal_tolerance": 0.05}, True
    )
    assert reached_goal(row, False, tolerance=0.041) and not reached_goal(None, False)


@pytest.mark.parametrize("tolerance", [None, 0.05])
def test_dry_run_reached_goal_and_the_score_agree(tmp_path, tolerance):
    """Issue 27: the dry run of hardware/examples/loop_dry_run.json (pure pursuit to (1.0, 0.2)) said
    reached_goal at the controller's 5 cm while the score, at 3 cm, said failure at 4.9 cm. Now the
    controller's tolerance is the thesis' 3 cm by default, the log carries it, the loop settles
    before judging, and both read the same row."""
    from hardware.confio import load_json
    from hardware.control_loop import run_config
    from pushjax.metrics import score_cycle_log
    from pushjax.sim.scene import SceneConfig, build_mjcf

    scene = tmp_path / "scene.xml"
    scene.write_text(build_mjcf(SceneConfig()))
    example = load_json(ControlLoopConfig, "hardware/examples/loop_dry_run.json")
    params = {} if tolerance is None else {"goal_tolerance": tolerance}
    spec = {
        **{f: getattr(example, f) for f in ("rate_hz", "duration_s", "goal", "sink")},
        "source": {**example.source, "mjcf": str(scene)},
        "controller": {**example.controller, "params": params},
        "log": {"path": str(tmp_path / "dry_run.csv")},
    }
    stats = run_config(from_dict(ControlLoopConfig, spec), emit=lambda e: None)
    score = score_cycle_log(tmp_path / "dry_run.csv")
    assert stats["final_status"] == "goal" and stats["goal_tolerance"] == (tolerance or 0.03)
    assert stats["reached_goal"] == score["success"] and stats["goal_error"] == pytest.approx(score["goal_error_m"])
    assert read_log(tmp_path / "dry_run.csv")[-1]["status"] == "settle"


def test_poses_lost_while_settling_end_the_settling_not_the_verdict(tmp_path):
    """The push is over ("goal") and the loop settles, stopped; the capture then goes dark. That is no
    `pose_lost` (the push already ended, the car is commanded to stop): the loop waits out settle_s
    and judges the goal on the last pose it had."""

    class Dark(Sliding):
        def read(self, wall):
            return None if self.reads >= 5 else super().read(wall)

    stats = ControlLoop(
        Dark([0.97, 0.98, 0.99]), FakeSink(), Ending(2, "goal"), None, rate_hz=100.0, goal=(1.0, 0.0), settle_s=0.2
    ).run(5.0)
    assert stats["final_status"] == "goal" and stats["reached_goal"] and stats["goal_error"] == pytest.approx(0.01)
    assert stats["no_pose_cycles"] >= 10  # it waited the settling out
