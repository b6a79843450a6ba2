"""End to end over loopback UDP, three processes: the control loop (baseline controller), the car-side
receiver (sim_link adapter) and the CPU MuJoCo simulator (actuators + mocap stream). The block must
be pushed to the goal within a few seconds."""

import json
import math
import socket

import pytest

from hardware.testing import Proc
from pushjax.cyclelog import read_log

GOAL = (0.7, 0.1)  # the block starts at the origin, the car 4 cm behind it


@pytest.fixture
def scene(tmp_path):
    from pushjax.sim.scene import SceneConfig, build_mjcf

    path = tmp_path / "scene.xml"
    path.write_text(build_mjcf(SceneConfig()))
    return path


def _write(path, data):
    path.write_text(json.dumps(data))
    return str(path)


def test_control_loop_car_and_simulator_push_block_to_goal(tmp_path, scene):
    mocap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mocap.bind(("127.0.0.1", 0))  # bound here, inherited by the control loop (breaks the port cycle)
    mocap_port = mocap.getsockname()[1]
    key_env = {"PUSHJAX_TEST_LINK_KEY": "e2e-shared-key-0123456789"}
    procs = []
    try:
        sim = Proc(
            [
                "-m",
                "hardware.simulator",
                "--config",
                _write(
                    tmp_path / "sim.json",
                    {"mjcf": str(scene), "mocap_port": mocap_port, "publish_hz": 100, "duration_s": 40},
                ),
            ]
        )
        procs.append(sim)
        act_port = sim.wait_event("listening", 30)["port"]
        car = Proc(
            [
                "-m",
                "hardware.car",
                "--config",
                _write(
                    tmp_path / "car.json",
                    {
                        "port": 0,
                        "key_env": "PUSHJAX_TEST_LINK_KEY",
                        "duration_s": 40,
                        "adapter": {"kind": "sim_link", "port": act_port},
                    },
                ),
            ],
            env=key_env,
        )
        procs.append(car)
        car_port = car.wait_event("listening", 30)["port"]
        log_path = tmp_path / "loop.csv"
        loop = Proc(
            [
                "-m",
                "hardware.control_loop",
                "--config",
                _write(
                    tmp_path / "loop.json",
                    {
                        "rate_hz": 50,
                        "duration_s": 10,
                        "goal": list(GOAL),
                        "pose_wait_s": 10,
                        "source": {"kind": "mocap", "fd": mocap.fileno()},
                        "sink": {"kind": "udp", "port": car_port, "key_env": "PUSHJAX_TEST_LINK_KEY"},
                        "controller": {"name": "pure_pursuit", "params": {"speed": 0.45}},
                        "log": {"path": str(log_path)},
                    },
                ),
            ],
            env=key_env,
            pass_fds=(mocap.fileno(),),
        )
        procs.append(loop)
        final = loop.wait_event("final", 40)
        assert loop.popen.wait(10) == 0
        car.terminate()
        sim.terminate()
        car_final = car.wait_event("final", 10)
        sim_final = sim.wait_event("final", 10)
    finally:
        for p in procs:
            p.kill()
        mocap.close()
    assert final["reached_goal"], (final, car_final, sim_final)
    bx, by, _ = sim_final["block"]
    assert math.hypot(bx - GOAL[0], by - GOAL[1]) < 0.1, sim_final
    assert car_final["counts"].get("ok", 0) > 50
    assert car_final["replaced_non_finite"] == 0
    rows = read_log(log_path)
    assert len(rows) == final["cycles"] and [r["status"] for r in rows if r["status"] != "settle"][-1] == "goal"
    assert rows[-1]["status"] == "settle"  # the loop logged until car and block came to rest
    assert {"t", "car_x", "block_x", "speed", "steer", "cycle_time", "overrun"} <= set(rows[0])
    # the car ends stopped: the loop's final stop packets reached the car and the simulator
    assert car_final["state"] == "disarmed"
