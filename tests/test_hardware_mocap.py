"""The motion-capture layer shared by every source (:mod:`hardware.mocap`): frame conversion (Y-up and
Z-up, axis mappings, quaternion to heading, pivot offsets) against NumPy rotation matrices, the jump
filter with re-acquisition, freshness and statistics of the base source, config errors that name the
field, and the cycle log's source columns (old logs still read)."""

from __future__ import annotations

import csv
import json
import math
import time

import numpy as np
import pytest

from hardware.confio import ConfigError, from_dict
from hardware.control_loop import ControlLoop, ControlLoopConfig, build_source
from hardware.mocap.filter import BodyStats, FilterConfig, JumpFilter, filter_config
from hardware.mocap.frames import BodyOffset, WorldFrame, body_offset, normalized_quat, world_frame
from hardware.mocap.source import RawSample, RigidBodySource, bodies_config
from pushjax.cyclelog import COLUMNS, CycleLog, read_log


def rotation_matrix(q):
    """3x3 rotation of the unit quaternion ``q = (x, y, z, w)`` (the textbook formula, NumPy)."""
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_from_axis_angle(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return (*(math.sin(angle / 2) * axis), math.cos(angle / 2))


def quat_mul(a, b):
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


def test_z_up_heading_is_the_zyx_yaw_of_random_orientations():
    rng = np.random.default_rng(0)
    frame = WorldFrame(("x", "y"))
    for _ in range(200):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = rotation_matrix(q)
        pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
        if abs(pitch) > 1.4:  # the heading of a body pointing up is undefined (nan, tested below)
            continue
        yaw = math.atan2(R[1, 0], R[0, 0])  # Z-Y-X decomposition
        p = rng.normal(size=3)
        x, y, th = frame.planar(p, tuple(q))
        assert (x, y) == pytest.approx((p[0], p[1]), abs=1e-12)
        assert math.remainder(th - yaw, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("axes", [("x", "-z"), ("z", "x"), ("-x", "z"), ("-z", "-x")])
def test_y_up_mappings_see_the_floor_from_above(axes):
    """A Y-up world: a yaw of ``a`` about +y (counter-clockwise seen from above) is a heading of ``a``
    in every right-handed mapping, measured from that mapping's planar x; positions project onto its
    axes; a tilt about the body's forward axis (roll) leaves the heading alone."""
    frame = world_frame({"up": "y", "axes": list(axes)})
    assert frame.up == (0.0, 1.0, 0.0)
    ex, ey = np.array(frame.x_axis), np.array(frame.y_axis)
    fwd = ex  # the body axis along planar x at the identity orientation
    for a in np.linspace(-3.0, 3.0, 13):
        q = quat_from_axis_angle((0, 1, 0), a)
        roll = quat_from_axis_angle(fwd, 0.4)
        for quat in (q, quat_mul(q, roll)):
            p = np.array([0.3, 1.2, -0.7])
            x, y, th = frame.planar(p, quat)
            assert (x, y) == pytest.approx((p @ ex, p @ ey))
            assert math.remainder(th - a, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


def test_frame_presets_and_refusals():
    assert world_frame(None).axes == ("x", "y") and world_frame({"up": "z"}).axes == ("x", "y")
    assert world_frame({"up": "y"}).axes == ("x", "-z")
    assert world_frame({"axes": ["z", "x"]}).up == (0.0, 1.0, 0.0)
    for spec, field in (
        ({"up": "y", "axes": ["x", "z"]}, "source.frame.axes"),  # up would point down: a mirrored world
        ({"up": "x"}, "source.frame.up"),
        ({"axes": ["x", "x"]}, "source.frame.axes"),
        ({"axes": ["x", "q"]}, r"source.frame.axes\[1\]"),
        ({"axes": ["x"]}, "source.frame.axes"),
        ({"upp": "y"}, "source.frame.upp"),
        ("y", "source.frame"),
    ):
        with pytest.raises(ConfigError, match=field):
            world_frame(spec)
    # a body pointing straight up has no heading
    assert math.isnan(WorldFrame().planar((0, 0, 0), quat_from_axis_angle((0, 1, 0), -math.pi / 2))[2])
    assert normalized_quat((0, 0, 0, 0)) is None and normalized_quat((0, 0, 0, math.nan)) is None
    assert normalized_quat((0, 0, 0, 1.05)) == pytest.approx((0, 0, 0, 1))


def test_pivot_offset_worked_example():
    """The README's example: the car's rigid body has its pivot at the markers' centroid, 0.05 m ahead
    of the rear axle and 0.02 m left of the car's axis, and was created with the car facing 90 degrees
    left of the rigid body's x axis. The body origin (0.158 m ahead of the rear axle) is 0.108 m ahead
    of the pivot and 0.02 m right of it: offset [0.108, -0.02, pi/2]."""
    off = body_offset([0.108, -0.02, math.pi / 2], "o")
    x, y, th = off.apply((1.0, 2.0, -math.pi / 2))  # the rigid body's x axis points along world -y ...
    assert th == pytest.approx(0.0)  # ... so the car faces +x
    assert (x, y) == pytest.approx((1.108, 1.98))  # forward and right of the car, not of the pivot's axes
    assert BodyOffset(0.1, 0.05, 0.0).apply((0.0, 0.0, math.pi / 2)) == pytest.approx((-0.05, 0.1, math.pi / 2))
    assert BodyOffset(0.1, 0.0, -math.pi / 2).apply((0.0, 0.0, math.pi / 2)) == pytest.approx((0.1, 0.0, 0.0))
    for bad in ([0, 0], [0, 0, 4.0], "0", [0, math.nan, 0]):
        with pytest.raises(ConfigError, match="bodies.car.offset"):
            body_offset(bad, "source.bodies.car.offset")


def test_jump_filter_rejects_jumps_and_reacquires_a_relocation():
    f = JumpFilter(FilterConfig(max_speed=1.0, max_yaw_rate=2.0, position_margin=0.01, yaw_margin=0.05, reacquire=3))
    dt = 1 / 120
    t, x = 0.0, 0.0
    assert f.offer(t, (x, 0.0, 0.0)) == "accepted"
    for _ in range(10):  # 0.9 m/s: within bounds
        t, x = t + dt, x + 0.9 * dt
        assert f.offer(t, (x, 0.0, 0.0)) == "accepted"
    t += dt
    assert f.offer(t, (x + 0.5, 0.0, 0.0)) == "rejected"  # one frame 0.5 m off: a swap
    t, x = t + dt, x + 0.9 * 2 * dt
    assert f.offer(t, (x, 0.0, 0.0)) == "accepted"  # back on the track
    t += dt
    assert f.offer(t, (x, 0.0, 1.0)) == "rejected"  # a heading flip
    assert f.offer(t - 1.0, (x, 0.0, 0.0)) == "old"
    # relocation: the block put down 2 m away and left there; 3 consistent samples take it
    verdicts = [f.offer(t + k * dt, (x + 2.0, 1.0, 0.5)) for k in range(1, 5)]
    assert verdicts == ["rejected", "rejected", "reacquired", "accepted"]
    # inconsistent outliers never add up to a relocation
    g = JumpFilter(FilterConfig(reacquire=3))
    g.offer(0.0, (0.0, 0.0, 0.0))
    assert [g.offer(k * dt, (float(k), -float(k), 0.0)) for k in range(1, 8)] == ["rejected"] * 7
    assert JumpFilter(FilterConfig(enabled=False)).offer(0.0, (0, 0, 0)) == "accepted"
    # heading wraps: from +3.1 to -3.1 rad is a small turn
    h = JumpFilter()
    h.offer(0.0, (0.0, 0.0, 3.1))
    assert h.offer(dt, (0.0, 0.0, -3.1)) == "accepted"
    for spec, field in (
        ({"max_speed": 0}, "max_speed"),
        ({"reacquire": 0}, "reacquire"),
        ({"reacquire": 2.5}, "reacquire"),
        ({"yaw_margin": 4.0}, "yaw_margin"),
        ({"speed": 1.0}, r"source.filter.speed"),
    ):
        with pytest.raises(ConfigError, match=field):
            filter_config(spec)


def test_body_stats_rate_and_latency_over_the_window():
    s = BodyStats(window=1.0)
    for k in range(240):  # 2 s at 120 Hz, 5 ms latency
        s.accepted(k / 120, 0.005)
    now = 239 / 120
    assert s.rate(now) == pytest.approx(120.0, abs=1.0)
    assert s.latency(now) == pytest.approx(0.005)
    assert s.rate(now + 5.0) == 0.0 and s.latency(now + 5.0) is None


class ScriptedSource(RigidBodySource):
    """A source whose transport is a list of samples handed over on the next read."""

    def __init__(self, **kw):
        super().__init__(bodies=bodies_config({"car": {"offset": [0.1, 0.0, 0.0]}}), **kw)
        self.pending: list[RawSample] = []

    def _poll(self):
        while self.pending:
            self.ingest(self.pending.pop(0))


def sample(role, t, x, y=0.0, yaw=0.0, valid=True, capture=True):
    q = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
    return RawSample(role, t - 0.004 if capture else None, t, (x, y, 0.05), q, valid)


def test_base_source_needs_both_bodies_fresh_and_reports_its_statistics():
    src = ScriptedSource(max_age=0.1)
    t0 = 1000.0
    src.pending = [sample("car", t0, 1.0)]
    assert src.read(t0) is None  # no block yet
    src.pending = [sample("block", t0, 1.4, yaw=0.2)]
    p = src.read(t0 + 0.01)
    assert p is not None and p.car == pytest.approx((1.1, 0.0, 0.0)) and p.block == pytest.approx((1.4, 0.0, 0.2))
    assert p.t == pytest.approx(t0 - 0.004)
    assert src.read(t0 + 0.2) is None  # stale: the loop commands speed 0
    assert src.read(t0 - 0.2) is None  # from the future: a clock is off
    src.pending = [
        sample("car", t0 + 0.01, 5.0),  # jump
        sample("block", t0 + 0.01, 1.4, valid=False),  # tracking lost
        sample("block", t0 + 0.02, math.nan),
        RawSample("car", None, t0 + 0.03, (1.0, 0.0, 0.05), (0.0, 0.0, 0.0, 0.0)),  # not a rotation
    ]
    p = src.read(t0 + 0.03)
    assert p.car == pytest.approx((1.1, 0.0, 0.0))  # the jump never replaced the pose
    fields = src.log_fields()
    assert fields["pose_rejected"] == 1 and fields["pose_invalid"] == 3 and fields["pose_dropped"] == 0
    assert fields["pose_latency"] == pytest.approx(0.004)
    summary = src.summary()
    assert summary["car"]["received"] == 3 and summary["block"]["invalid"] == 2
    with pytest.raises(ConfigError, match="source.max_age"):
        ScriptedSource(max_age=0.0)


def test_bodies_config_errors_name_the_field():
    assert bodies_config(None)["car"].name == "car"
    b = bodies_config({"car": {"name": "mushr", "id": 3}, "block": {"id": 7}})
    assert (b["car"].name, b["car"].id, b["block"].name, b["block"].id) == ("mushr", 3, "block", 7)
    for spec, field in (
        ({"wand": {}}, "source.bodies.wand"),
        ({"car": {"nam": "x"}}, "source.bodies.car.nam"),
        ({"car": {"name": ""}}, "source.bodies.car.name"),
        ({"car": {"id": -1}}, "source.bodies.car.id"),
        ({"car": {"id": True}}, "source.bodies.car.id"),
        ({"car": {"name": "a"}, "block": {"name": "a"}}, "source.bodies.block.name"),
        ({"car": {"id": 1}, "block": {"id": 1}}, "source.bodies.block.id"),
        ({"car": {"topic": "/x"}}, "source.bodies.car.topic"),  # only the ros source takes topics
    ):
        with pytest.raises(ConfigError, match=field):
            bodies_config(spec)


def test_loop_config_kinds_and_unknown_fields():
    cfg = from_dict(ControlLoopConfig, {"source": {"kind": "natnet"}})
    assert cfg.source["kind"] == "natnet"
    with pytest.raises(ConfigError, match="source.kind.*natnet, ros, motioncapture"):
        from_dict(ControlLoopConfig, {"source": {"kind": "vicon"}})
    with pytest.raises(ConfigError, match="source.topics: unknown field for kind ros"):
        build_source({"kind": "ros", "topics": []})
    with pytest.raises(ConfigError, match="source.bodies.car.offset"):
        build_source({"kind": "natnet", "bodies": {"car": {"offset": [1, 2]}}})
    with pytest.raises(ConfigError, match="source.local"):  # no authentication in NatNet
        build_source({"kind": "natnet", "local": "0.0.0.0", "version": "4.1"})
    with pytest.raises(ConfigError, match="source.version"):
        build_source({"kind": "natnet", "version": "2.9"})
    with pytest.raises(ConfigError, match="source.topic"):
        build_source({"kind": "ros", "topic": "/vrpn_client_node/pose"})  # no {name}


class FakeSink:
    def send(self, speed, steer):
        pass

    def stop(self):
        pass


class Constant:
    def reset(self, obs):
        pass

    def __call__(self, obs):
        return 0.2, 0.0


class Streaming(ScriptedSource):
    """Car and block at 120 Hz of wall time, fed on each read."""

    def _poll(self):
        now = time.time()
        for role, x in (("car", 0.0), ("block", 0.4)):
            self.ingest(RawSample(role, now - 0.003, now, (x, 0.0, 0.05), (0.0, 0.0, 0.0, 1.0)))


@pytest.mark.parametrize("suffix", [".jsonl", ".csv"])
def test_cycle_log_records_the_source_statistics_and_old_logs_still_read(tmp_path, suffix):
    path = tmp_path / f"loop{suffix}"
    log = CycleLog(path)
    stats = ControlLoop(Streaming(), FakeSink(), Constant(), log, rate_hz=100.0).run(duration_s=5.0, max_cycles=30)
    log.close()
    rows = read_log(path)
    assert len(rows) == 30 and set(rows[0]) == set(COLUMNS)
    last = rows[-1]
    assert last["pose_rate_hz"] > 20 and last["pose_latency"] == pytest.approx(0.003, abs=1e-3)
    assert last["pose_rejected"] == 0 and last["pose_dropped"] == 0 and last["pose_invalid"] == 0
    assert isinstance(last["pose_rejected"], int)
    assert stats["source"]["car"]["accepted"] >= 30 and stats["source"]["kind"] == "mocap"
    # a log written before the source columns existed reads back without them
    old_cols = [c for c in COLUMNS if not c.startswith("pose_") or c == "pose_age"]
    old = tmp_path / f"old{suffix}"
    row = {"t": 1.0, "cycle": 0, "car_x": 0.1, "speed": 0.2, "overrun": False, "status": "push"}
    if suffix == ".csv":
        with open(old, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=old_cols)
            w.writeheader()
            w.writerow({k: row.get(k, "") for k in old_cols})
    else:
        old.write_text(json.dumps({k: row.get(k) for k in old_cols}) + "\n")
    back = read_log(old)
    assert back[0]["car_x"] == 0.1 and "pose_rate_hz" not in back[0]


def test_motioncapture_source_with_the_packages_mock_system():
    """The ``motioncapture`` package (optional extra ``mocap``) with its ``mock`` system: fixed poses
    at 100 Hz through the package's own C++ loop, a thread and the shared checks."""
    pytest.importorskip("motioncapture", reason="the optional extra: pip install -e '.[mocap]'")
    yaw = 0.3
    car = f"mushr(1.0,2.0,0.05,{math.cos(yaw / 2)},0,0,{math.sin(yaw / 2)})"
    spec = {
        "kind": "motioncapture",
        "system": "mock",
        "options": {"rigid_bodies": f"{car};block(1.4,2.1,0.05,1,0,0,0);wand(0,0,1,1,0,0,0)"},
        "bodies": {"car": {"name": "mushr", "offset": [0.1, 0.0, 0.0]}, "block": {"name": "block"}},
    }
    src = build_source(spec)
    try:
        end = time.monotonic() + 5
        p = None
        while p is None and time.monotonic() < end:
            p = src.read(time.time())
            time.sleep(0.01)
        assert p is not None
        assert p.car == pytest.approx((1.0 + 0.1 * math.cos(yaw), 2.0 + 0.1 * math.sin(yaw), yaw), abs=1e-6)
        assert p.block == pytest.approx((1.4, 2.1, 0.0), abs=1e-6)
        time.sleep(1.1)
        src.read(time.time())
        fields = src.log_fields()
        assert 50.0 <= fields["pose_rate_hz"] <= 110.0 and fields["pose_latency"] is None  # no capture times
        assert src.summary()["frames"] > 50 and src.summary()["system"] == "mock"
    finally:
        src.close()
    with pytest.raises(ConfigError, match="source.system"):
        build_source({"kind": "motioncapture", "system": "kinect"})


def test_motioncapture_source_without_the_package_says_how_to_install(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "motioncapture", None)  # import fails as if not installed
    with pytest.raises(ConfigError, match=r"source.kind: 'motioncapture' needs .*\[mocap\]"):
        build_source({"kind": "motioncapture", "system": "vicon"})


def test_every_motion_capture_example_names_only_known_fields():
    """Each loop example with a motion-capture source: its fields are the kind's, and its bodies,
    frame and filter parse (the natnet and ros examples are also started in their own tests)."""
    from pathlib import Path

    from hardware.confio import load_json
    from hardware.mocap.build import BUILDERS
    from hardware.mocap.source import common_options

    examples = sorted((Path(__file__).resolve().parents[1] / "hardware" / "examples").glob("loop_*.json"))
    seen = set()
    for f in examples:
        spec = load_json(ControlLoopConfig, f).source
        if spec["kind"] not in BUILDERS:
            continue
        seen.add(spec["kind"])
        assert set(spec) - {"kind"} <= set(BUILDERS[spec["kind"]].FIELDS), f.name
        opts = common_options(spec, extra_body_fields=("topic",) if spec["kind"] == "ros" else ())
        assert opts["bodies"]["car"].offset.dx == pytest.approx(0.108), f.name  # the README's worked example
    assert seen == set(BUILDERS)
