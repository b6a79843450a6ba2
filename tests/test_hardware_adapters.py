"""Car-side pieces: import isolation (no JAX), keys, config errors, MuSHR mapping, log adapter, the
finite guard, the actuators' silence guard, the ROS adapter's config, Ackermann steering and the CPU
MuJoCo adapters."""

import ast
import json
import math
import os
import re
import subprocess
import sys
import time

import numpy as np
import pytest

from hardware import udp
from hardware.adapters import guarded_apply, make_adapter
from hardware.adapters.log import LogAdapter
from hardware.adapters.mushr import MushrAdapter, MushrMapping, load_mapping
from hardware.car import CarConfig
from hardware.confio import ConfigError, from_dict
from hardware.keys import KeyConfigError, load_key
from hardware.mujoco_sim import MujocoSim, ackermann
from hardware.silence import SilenceGuard
from hardware.testing import RecordingAdapter

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

CAR_SIDE = [
    "hardware",
    "hardware.protocol",
    "hardware.keys",
    "hardware.limits",
    "hardware.receiver",
    "hardware.car",
    "hardware.sender",
    "hardware.fault_proxy",
    "hardware.simulator",
    "hardware.mujoco_sim",
    "hardware.adapters",
    "hardware.adapters.log",
    "hardware.adapters.mushr",
    "hardware.adapters.sim",
    "hardware.adapters.ros",
    "hardware.adapters.vesc_serial",
    "hardware.vesc_uart",
    "hardware.silence",
    "hardware.testing",
]


def test_car_side_imports_no_jax_and_no_pushjax():
    code = (
        "import sys\n"
        + "".join(f"import {m}\n" for m in CAR_SIDE)
        + "bad = sorted(m for m in sys.modules if m == 'jax' or m.startswith(('jax.', 'pushjax', 'flax')))\n"
        "assert 'jax' not in sys.modules, bad\nassert not bad, bad\nprint('clean')"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "clean" in out.stdout, out.stderr


def test_control_loop_with_baseline_imports_no_jax():
    code = (
        "import sys\nimport hardware.control_loop, hardware.controllers\n"
        "hardware.controllers.make_controller('pure_pursuit')\n"
        "assert 'jax' not in sys.modules\nprint('clean')"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "clean" in out.stdout, out.stderr


def test_keys_from_file_and_env_never_echo_the_key(tmp_path, monkeypatch):
    secret = "s3cret-value-that-must-not-leak"
    f = tmp_path / "key"
    f.write_text(secret + "\n")
    f.chmod(0o644)
    with pytest.raises(KeyConfigError, match="chmod 600") as e:  # readable by others: refused, like ssh
        load_key(key_file=str(f))
    assert secret not in str(e.value)
    f.chmod(0o600)
    assert load_key(key_file=str(f)) == secret.encode()
    for empty in ({"key_file": ""}, {"key_env": "  "}):  # an empty name is not "no key"
        with pytest.raises(KeyConfigError, match="empty"):
            load_key(**empty)
    monkeypatch.setenv("PJ_KEY", secret)
    assert load_key(key_env="PJ_KEY") == secret.encode()
    assert load_key() is None
    monkeypatch.setenv("PJ_SHORT", "short")
    with pytest.raises(KeyConfigError) as e:
        load_key(key_env="PJ_SHORT", field="car")
    assert "short" not in str(e.value).replace("PJ_SHORT", "") and "car.key_env" in str(e.value)
    with pytest.raises(KeyConfigError, match="not set"):
        load_key(key_env="PJ_NOT_THERE_AT_ALL")
    with pytest.raises(KeyConfigError, match="not both"):
        load_key(str(f), "PJ_KEY")
    with pytest.raises(KeyConfigError, match="no such file"):
        load_key(str(tmp_path / "missing"))
    # the key itself pasted where its file or variable name belongs is not echoed either
    pasted = "3f9a1c0e5b7d2468ace13579bdf02468"
    for kw in ({"key_env": pasted}, {"key_file": pasted}, {"key_file": "nodir/" + pasted}):
        with pytest.raises(KeyConfigError, match="not shown") as e:
            load_key(**kw)
        assert pasted not in str(e.value)
    with pytest.raises(KeyConfigError, match="PJ_NOT_THERE_2"):  # a name is still named
        load_key(key_env="PJ_NOT_THERE_2")


def test_car_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="receiver.timeout"):
        from_dict(CarConfig, {"receiver": {"timeout": -1.0}})
    with pytest.raises(ConfigError, match="receiver.limits.max_speed"):
        from_dict(CarConfig, {"receiver": {"limits": {"max_speed": "fast"}}})
    with pytest.raises(ConfigError, match="bogus"):
        from_dict(CarConfig, {"bogus": 1})
    with pytest.raises(ConfigError, match="bind"):
        from_dict(CarConfig, {"bind": "0.0.0.0"})
    assert from_dict(CarConfig, {"bind": "0.0.0.0", "key_env": "X"}).bind == "0.0.0.0"
    with pytest.raises(ConfigError, match="adapter.kind"):
        make_adapter({"kind": "rocket"})
    with pytest.raises(ConfigError, match="adapter.colour"):
        make_adapter({"kind": "log", "colour": "red"})
    with pytest.raises(ConfigError, match="adapter.mjcf"):
        make_adapter({"kind": "mujoco"})
    # ticks too slow for the watchdog: the output would lag the commands by most of their lifetime
    with pytest.raises(ConfigError, match="tick_hz.*at least 10 Hz"):
        from_dict(CarConfig, {"tick_hz": 5, "receiver": {"timeout": 0.2}})
    for spec in (
        {"kind": "mushr", "bridge_port": 70000},
        {"kind": "sim_link", "port": -1},
        {"kind": "mujoco", "mjcf": "x.xml", "mocap_port": 1 << 16},
    ):
        with pytest.raises(ValueError, match="port.*0, 65535"):
            make_adapter(spec)


def test_car_cli_reports_config_errors(tmp_path):
    cfg = tmp_path / "car.json"
    cfg.write_text(json.dumps({"tick_hz": 0}))
    out = subprocess.run(
        [sys.executable, "-m", "hardware.car", "--config", str(cfg)], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 2 and "tick_hz" in out.stderr


def test_car_setup_failures_are_one_line_errors(tmp_path, capsys):
    """A port in use, a log path that is a directory, an unreadable key: exit 2 with the reason."""
    from hardware.car import main

    taken = udp.bind_udp(udp.LOOPBACK, 0)
    key = tmp_path / "key"
    key.write_text("k" * 32)
    key.chmod(0o000)
    cases = {
        "cannot listen": {"port": taken.getsockname()[1], "adapter": {"kind": "log", "path": str(tmp_path / "a")}},
        "Is a directory": {"adapter": {"kind": "log", "path": str(tmp_path)}},
    }
    if os.geteuid() != 0:  # root reads any file
        cases["cannot read"] = {"key_file": str(key)}
    try:
        for reason, setup in cases.items():
            cfg = tmp_path / "car.json"
            cfg.write_text(json.dumps(setup))
            assert main(["--config", str(cfg)]) == 2
            err = capsys.readouterr().err
            assert err.startswith("car: error:") and reason in err and "Traceback" not in err
    finally:
        taken.close()


def test_mushr_mapping_matches_the_vesc_config():
    m = MushrMapping()
    assert m.erpm(1.0) == -3500.0 and m.erpm(0.0) == 0.0 and m.erpm(-0.5) == 1750.0
    assert m.servo(0.0) == pytest.approx(0.55)
    assert m.servo(0.2) == pytest.approx(0.74)
    assert m.servo(0.38) == 0.85 and m.servo(-0.5) == 0.15  # clipped
    lo, hi = m.steer_range()
    assert lo == pytest.approx(-0.4 / 0.95) and hi == pytest.approx(0.3 / 0.95)
    with pytest.raises(ValueError):
        m.servo(math.nan)
    with pytest.raises(ValueError):
        m.erpm(math.inf)
    trimmed = MushrMapping(speed_to_erpm_offset=300.0)
    assert trimmed.erpm(0.0) == 0.0  # a stop never spins the motor
    assert trimmed.erpm(0.01) == 0.0 and trimmed.erpm(0.5) == -1450.0  # nor does a trim reverse it


@pytest.mark.parametrize(
    "mapping", [None, {"preset": "mushr_noetic"}, {"speed_to_erpm_offset": 300.0, "steer_to_servo_gain": -0.8}]
)
def test_the_simulated_vescs_inverse_mapping_undoes_the_forward_one(mapping):
    """hardware.sim_vesc drives the simulator with speed_from_erpm and steer_from_servo: inside the
    servo's clip (and where a trim does not zero a slow speed) they give back what erpm and servo
    were given; beyond the clip the steering stops at the clip's end."""
    m = load_mapping(mapping)
    lo, hi = m.steer_range()
    for speed in np.linspace(-0.93, 0.93, 37):
        erpm = m.erpm(float(speed))
        if erpm != 0.0 or speed == 0.0:
            assert m.speed_from_erpm(erpm) == pytest.approx(speed, abs=1e-12)
    for steer in np.linspace(lo, hi, 41):
        assert m.steer_from_servo(m.servo(float(steer))) == pytest.approx(steer, abs=1e-12)
    assert m.steer_from_servo(m.servo(hi + 0.2)) == pytest.approx(hi)
    assert min(abs(m.steer_from_servo(0.0) - e) for e in (lo, hi)) < 1e-12  # below the servo's travel: its end
    assert m.steer_from_servo(m.steer_to_servo_offset) == 0.0 and m.speed_from_erpm(0.0) == 0.0
    with pytest.raises(ValueError):
        m.speed_from_erpm(math.nan)
    with pytest.raises(ValueError):
        m.steer_from_servo(math.inf)


def test_the_simulated_vesc_fields_are_its_arguments():
    import inspect

    from hardware.sim_vesc import VESC_FIELDS, SimVesc
    from hardware.simulator import SimulatorConfig

    assert VESC_FIELDS == tuple(p for p in inspect.signature(SimVesc.__init__).parameters if p != "self")
    with pytest.raises(ConfigError, match="vesc.speed: unknown field"):
        from_dict(SimulatorConfig, {"mjcf": "scene.xml", "vesc": {"speed": "/x"}})
    with pytest.raises(ConfigError, match="vesc.python: no interpreter"):
        SimVesc(python="/nonexistent/python3")
    with pytest.raises(ConfigError, match="vesc.speed_topic"):
        SimVesc(speed_topic="not a topic")


@pytest.mark.parametrize(
    "mapping, field",
    [
        ({"speed_to_erpm_gain": math.nan}, "speed_to_erpm_gain"),
        ({"steer_to_servo_offset": math.nan}, "offset"),
        ({"steer_to_servo_gain": 0.0}, "steer_to_servo_gain"),
        ({"servo_min": 0.9, "servo_max": 0.1}, "servo_min"),
        ({"servo_max": 1.5}, "servo_max"),
        ({"steer_to_servo_offset": 0.95}, "steer_to_servo_offset"),
        ({"speed_to_erpm_offset": math.inf}, "speed_to_erpm_offset"),
        ({"servo_gain": 1.0}, "servo_gain"),
        ({"speed_to_erpm_offset": 3000.0}, "speed_to_erpm_offset"),
        ({"servo_min": "low"}, "servo_min"),
    ],
)
def test_mushr_mapping_refuses_values_that_could_reach_the_vesc(mapping, field):
    with pytest.raises(ConfigError, match=field):
        make_adapter({"kind": "mushr", "mapping": mapping})


def test_mushr_adapter_sends_mapped_values_to_the_bridge():
    bridge = udp.bind_udp(udp.LOOPBACK, 0)
    try:
        a = MushrAdapter(bridge_port=bridge.getsockname()[1])
        a.apply(0.5, 0.1, False)
        a.apply(0.5, 0.1, True)
        msgs = []
        end = time.monotonic() + 5
        while len(msgs) < 2 and time.monotonic() < end:
            msgs += [json.loads(d) for d in udp.drain(bridge)]
            time.sleep(0.01)
        a.close()
    finally:
        bridge.close()
    assert msgs[0]["erpm"] == -1750.0 and msgs[0]["servo"] == pytest.approx(0.645)
    assert msgs[1]["erpm"] == 0.0 and msgs[1]["stopped"]


def test_guard_replaces_non_finite_with_a_stop():
    rec = RecordingAdapter()
    assert guarded_apply(rec, 0.3, 0.1, False)
    for bad in (math.nan, math.inf, -math.inf):
        assert not guarded_apply(rec, bad, 0.1, False)
        assert not guarded_apply(rec, 0.1, bad, False)
    assert rec.non_finite == 0
    assert all(c[1:] == (0.0, 0.0, True) for c in rec.calls[1:])


def test_silence_guard_trips_once_and_holds_until_a_stop():
    g = SilenceGuard(0.2)
    assert g.deadline() is None and not g.expired(100.0)  # nothing commanded yet: nothing to stop
    assert g.command(0.0, moving=True) and g.deadline() == pytest.approx(0.2)
    assert not g.expired(0.2)  # exactly at the timeout: still fresh
    assert g.expired(0.2001) and g.tripped and g.trips == 1
    assert not g.expired(5.0) and g.deadline() is None  # once
    assert not g.command(5.0, moving=True) and g.tripped  # a moving command stays stopped
    assert g.command(5.01, moving=False) and not g.tripped  # a stop re-arms
    assert g.command(5.02, moving=True)
    g.trip()
    assert g.tripped and g.trips == 2 and not g.command(5.03, moving=True)
    with pytest.raises(ValueError, match="timeout"):
        SilenceGuard(0.0)


@pytest.mark.parametrize(
    "spec, field",
    [
        ({"publish": "mqtt"}, "adapter.publish"),
        ({"speed_topic": "/car/vesc commands"}, "adapter.speed_topic"),
        ({"servo_topic": "/car//servo"}, "adapter.servo_topic"),
        ({"ackermann_topic": ""}, "adapter.ackermann_topic"),
        ({"frame_id": 3}, "adapter.frame_id"),
        ({"timeout": 0.0}, "adapter.timeout"),
        ({"timeout": math.nan}, "adapter.timeout"),
        ({"start_timeout": 0}, "adapter.start_timeout"),
        ({"python": "/nonexistent/python3"}, "adapter.python"),
        ({"node_name": "a/b"}, "adapter.node_name"),
        ({"mapping": {"servo_max": 2.0}}, "adapter.mapping.servo_max"),
        ({"rate": 50}, "adapter.rate"),
    ],
)
def test_ros_adapter_refuses_bad_fields_before_starting_a_node(spec, field):
    with pytest.raises(ConfigError, match=re.escape(field)):
        make_adapter({"kind": "ros", **spec})


def test_ros_node_modules_keep_to_python_3_8_syntax():
    """ROS Noetic's Python is 3.8: what the ROS interpreter imports must parse there (ruff checks
    the same files with target py38)."""
    names = ("__init__.py", "messages.py", "node.py", "pose_node.py", "vesc_sim_node.py")
    files = [os.path.join(ROOT, "hardware", "ros", f) for f in names]
    for path in [*files, os.path.join(ROOT, "hardware", "silence.py"), os.path.join(ROOT, "hardware", "__init__.py")]:
        with open(path) as f:
            ast.parse(f.read(), path, feature_version=(3, 8))


def test_log_adapter_writes_json_lines(tmp_path):
    path = tmp_path / "sub" / "log.jsonl"
    a = LogAdapter(str(path), every_tick=False)
    a.apply(0.1, 0.0, False)
    a.apply(0.1, 0.0, False)
    a.apply(0.0, 0.0, True)
    a.close()
    rows = [json.loads(x) for x in path.read_text().splitlines()]
    assert [(r["speed"], r["stopped"]) for r in rows] == [(0.1, False), (0.0, True)]
    assert {"wall", "mono", "steer"} <= set(rows[0])


def test_ackermann_geometry():
    L, w = 0.2965, 0.23
    assert ackermann(0.0) == (0.0, 0.0)
    for steer in (0.1, 0.3, -0.2):
        t = math.tan(steer)
        left, right = ackermann(steer)
        assert left == pytest.approx(math.atan(L * t / (L - 0.5 * w * t)))
        assert right == pytest.approx(math.atan(L * t / (L + 0.5 * w * t)))
        # both wheels turn about one centre on the rear axle line: the inner wheel turns more
        assert abs(left) > abs(steer) > abs(right) if steer > 0 else abs(right) > abs(steer) > abs(left)
        assert 1 / math.tan(right) - 1 / math.tan(left) == pytest.approx(w / L)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    from pushjax.sim.scene import SceneConfig, build_mjcf

    d = tmp_path_factory.mktemp("scenes")
    out = {}
    for kind in ("wheeled", "planar"):
        out[kind] = d / f"{kind}.xml"
        out[kind].write_text(build_mjcf(SceneConfig(car_model=kind)))
    return out


@pytest.mark.parametrize("kind", ["wheeled", "planar"])
def test_mujoco_sim_drives_and_turns(scenes, kind):
    sim = MujocoSim(scenes[kind], car_pose=(0.0, 2.0, 0.0), block_pose=(0.0, 0.0, 0.0))
    assert sim.kind == kind
    car0, block0 = sim.poses()
    assert car0 == pytest.approx((0.0, 2.0, 0.0), abs=1e-6) and block0[:2] == pytest.approx((0.0, 0.0), abs=1e-6)
    sim.set_command(0.5, 0.0)
    if kind == "wheeled":
        assert list(sim.data.ctrl) == [0.0, 0.0, 0.5]
    sim.step(500)  # 1 s
    car1, _ = sim.poses()
    assert 0.25 < car1[0] < 0.6 and abs(car1[1] - 2.0) < 0.02
    sim.set_command(0.5, 0.3)
    if kind == "wheeled":
        assert tuple(sim.data.ctrl[:2]) == pytest.approx(ackermann(0.3))
    sim.step(500)
    car2, _ = sim.poses()
    assert car2[2] > 0.2  # positive steer turns left
    with pytest.raises(ValueError, match="non-finite"):
        sim.set_command(math.nan, 0.0)


def test_mujoco_sim_default_start_puts_block_ahead_of_bumper(scenes):
    sim = MujocoSim(scenes["wheeled"])
    car, block = sim.poses()
    assert block == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)
    assert car[0] == pytest.approx(-(0.22 + 0.04 + 0.05), abs=1e-6)


def test_mujoco_adapter_publishes_poses_and_follows_commands(scenes):
    from hardware import protocol

    mocap = udp.bind_udp(udp.LOOPBACK, 0)
    adapter = make_adapter(
        {
            "kind": "mujoco",
            "mjcf": str(scenes["wheeled"]),
            "mocap_port": mocap.getsockname()[1],
            "car_pose": [0.0, 1.0, 0.0],
        }
    )
    try:
        poses = []
        end = time.monotonic() + 10
        while time.monotonic() < end and (not poses or poses[-1].car[0] < 0.1):
            adapter.apply(0.5, 0.0, False)
            poses += [protocol.decode_pose(d).packet for d in udp.drain(mocap)]
            time.sleep(0.01)
        adapter.apply(0.0, 0.0, True)
    finally:
        adapter.close()
        mocap.close()
    assert len(poses) > 5 and all(p is not None for p in poses)
    assert poses[-1].car[0] >= 0.1 and poses[-1].seq > poses[0].seq


def test_example_configs_load():
    from pathlib import Path

    from hardware.confio import load_json
    from hardware.control_loop import ControlLoopConfig
    from hardware.rehearsal import RehearsalConfig
    from hardware.simulator import SimulatorConfig

    examples = Path(__file__).resolve().parents[1] / "hardware" / "examples"
    kinds = {"car": CarConfig, "loop": ControlLoopConfig, "sim": SimulatorConfig, "rehearsal": RehearsalConfig}
    files = sorted(examples.glob("*.json"))
    assert len(files) >= 5
    for f in files:
        cfg = load_json(kinds[f.stem.split("_")[0]], f)
        adapter = getattr(cfg, "adapter", None)
        if isinstance(adapter, dict) and adapter.get("kind") in ("mushr", "ros", "vesc_serial"):
            # the receiver's steering limits lie inside what the servo's clip lets through
            lo, hi = load_mapping(adapter.get("mapping")).steer_range()
            limits = cfg.receiver.limits
            assert lo - 1e-3 <= limits.min_steer and limits.max_steer <= hi + 1e-3, f.name  # 0.06 deg: rounding


def test_mapping_presets_give_the_named_vesc_configs():
    noetic = load_mapping({"preset": "mushr_noetic"})
    assert noetic.erpm(1.0) == 4614.0 and noetic.servo(0.0) == pytest.approx(0.5304)
    assert noetic.servo(0.1) == pytest.approx(0.5304 - 0.12135)
    lo, hi = noetic.steer_range()
    assert lo == pytest.approx((0.5304 - 0.85) / 1.2135) and hi == pytest.approx((0.5304 - 0.15) / 1.2135)
    assert load_mapping({"preset": "thesis"}) == MushrMapping() == load_mapping(None)
    assert load_mapping({"preset": "mushr_noetic", "servo_max": 0.8}).servo_max == 0.8  # a field beside it wins
    with pytest.raises(ConfigError, match="preset='mit'.*mushr_noetic"):
        load_mapping({"preset": "mit"})
