"""The simulator's motion capture: frames delayed, noisy and dropped as configured (seeded), handed
to the pose-packet and NatNet outputs; and the simulator process streaming NatNet to the loop's
``natnet`` source on loopback, which must see the configured delay as its latency."""

from __future__ import annotations

import json
import statistics
import time

import pytest

from hardware.confio import ConfigError, from_dict
from hardware.control_loop import build_source
from hardware.poses import MocapSource
from hardware.sender import PoseSender
from hardware.simulator import CaptureConfig, CaptureStream, PosePacketOutput, SimulatorConfig
from hardware.testing import Proc


class Recorder:
    def __init__(self):
        self.frames = []

    def send(self, number, wall, mono, car, block):
        self.frames.append((time.monotonic(), number, wall, mono, car, block))


def test_capture_delays_each_frame_and_keeps_its_capture_time():
    out = Recorder()
    stream = CaptureStream(CaptureConfig(delay_s=0.05), [out])
    before = time.monotonic()
    stream.send((1.0, 2.0, 0.1), (1.4, 2.0, 0.1))
    stream.flush(before + 0.045)
    assert not out.frames  # not due yet
    stream.flush(time.monotonic() + 0.06)
    (sent, number, _wall, mono, car, block) = out.frames[0]
    assert number == 1 and before <= mono <= before + 0.01 and car == (1.0, 2.0, 0.1) and block == (1.4, 2.0, 0.1)
    assert stream.counts == {"captured": 1, "dropped": 0, "sent": 1}


def test_capture_noise_and_drops_are_seeded_and_of_the_configured_size():
    cfg = CaptureConfig(position_noise_m=0.002, yaw_noise_rad=0.01, drop_probability=0.1, seed=7)
    runs = []
    for _ in range(2):
        out = Recorder()
        stream = CaptureStream(cfg, [out])
        for _ in range(4000):
            stream.send((0.0, 0.0, 3.14), (1.0, 0.5, 0.0))
        runs.append(out.frames)
    a, b = runs
    assert [f[1:2] + f[4:] for f in a] == [f[1:2] + f[4:] for f in b]  # the same seed: the same frames
    dropped = 4000 - len(a)
    assert 300 < dropped < 500  # 10 % of 4000
    numbers = [f[1] for f in a]
    assert numbers == sorted(numbers) and numbers[-1] <= 4000 and len(set(numbers)) == len(numbers)
    xs, ths = [f[5][0] for f in a], [f[4][2] for f in a]
    assert statistics.mean(xs) == pytest.approx(1.0, abs=2e-4) and statistics.stdev(xs) == pytest.approx(0.002, rel=0.1)
    assert all(-3.1416 <= t <= 3.1416 for t in ths)  # wrapped around pi
    wrapped = [t if t > 0 else t + 6.283185307179586 for t in ths]
    assert statistics.stdev(wrapped) == pytest.approx(0.01, rel=0.1)


def test_pose_packets_carry_the_capture_time_and_show_drops_as_gaps():
    src = MocapSource(port=0, max_age=5.0)
    sender = PoseSender("127.0.0.1", src.port)
    out = PosePacketOutput(sender)
    try:
        now = time.time()
        out.send(1, now - 0.02, 0.0, (0.0, 0.0, 0.0), (0.4, 0.0, 0.0))
        out.send(3, now - 0.01, 0.0, (0.01, 0.0, 0.0), (0.41, 0.0, 0.0))  # frame 2 was lost
        time.sleep(0.05)
        p = src.read(time.time())
        assert p is not None and p.t == pytest.approx(now - 0.01) and p.block[0] == pytest.approx(0.41)
        assert src.summary()["car"]["dropped"] == 1
    finally:
        sender.close()
        src.close()


def test_capture_and_natnet_config_errors_name_the_field():
    for spec, field in (
        ({"capture": {"delay_s": -0.1}}, "capture.delay_s"),
        ({"capture": {"drop_probability": 0.9}}, "capture.drop_probability"),
        ({"natnet": {"version": "2.5"}}, "natnet.version"),
        ({"natnet": {"up": "x"}}, "natnet.up"),
        ({"natnet": {"car": ["car", 2]}}, "natnet.block"),
    ):
        with pytest.raises(ConfigError, match=field):
            from_dict(SimulatorConfig, {"mjcf": "scene.xml", **spec})


@pytest.fixture
def scene(tmp_path):
    from pushjax.sim.scene import SceneConfig, build_mjcf

    path = tmp_path / "scene.xml"
    path.write_text(build_mjcf(SceneConfig()))
    return path


def test_the_simulator_streams_natnet_with_its_delay_and_noise(tmp_path, scene):
    delay, noise = 0.03, 0.002
    cfg = {
        "mjcf": str(scene),
        "port": 0,
        "publish_hz": 120,
        "capture": {"delay_s": delay, "position_noise_m": noise, "yaw_noise_rad": 0.005, "seed": 3},
        "natnet": {"command_port": 0, "version": "3.1", "up": "z", "car": ["mushr", 4], "block": ["cube", 9]},
        "duration_s": 30,
    }
    (tmp_path / "sim.json").write_text(json.dumps(cfg))
    sim = Proc(["-m", "hardware.simulator", "--config", str(tmp_path / "sim.json")])
    src = None
    try:
        port = sim.wait_event("listening", 30)["natnet_port"]
        src = build_source(
            {
                "kind": "natnet",
                "multicast": None,
                "command_port": port,
                "data_port": 0,
                "frame": {"up": "z"},
                "bodies": {"car": {"name": "mushr"}, "block": {"name": "cube"}},
                "max_age": 0.2,
                "filter": {"enabled": False},
            }
        )
        poses, fields = [], []
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            p = src.read(time.time())
            if p is not None:
                poses.append(p)
                fields.append(src.log_fields())
            time.sleep(0.004)
        summary = src.summary()
    finally:
        if src is not None:
            src.close()
        sim.terminate()
        final = sim.wait_event("final", 10)
        sim.kill()
    assert src.version == (3, 1) and src.ids == {"car": 4, "block": 9} and len(poses) > 100
    # the car and block rest where the simulator starts them; what varies is the capture's noise
    xs = [p.block[0] for p in poses]
    assert statistics.mean(xs) == pytest.approx(final["block"][0], abs=1e-3)
    assert statistics.stdev(xs) == pytest.approx(noise, rel=0.35)
    # the frames' stamps carry the delay: the source's latency is the configured one
    latencies = [f["pose_latency"] for f in fields[len(fields) // 2 :]]
    assert statistics.median(latencies) == pytest.approx(delay, abs=0.004)
    assert final["natnet"]["connect"] == 1 and final["capture"]["dropped"] == 0 and summary["car"]["dropped"] == 0
