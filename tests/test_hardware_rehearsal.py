"""The hardware-in-the-loop rehearsal end to end (``python -m hardware.rehearsal``): roscore, the
simulator (CPU MuJoCo at wall-clock rate) with its simulated VESC on the ROS topics and its NatNet
stream at 120 Hz with delay, noise and drops, the car process with the ``ros`` adapter, and the
control loop with ``mpc_stable`` and the ``natnet`` source push the block along the 1 m path of
``hardware/examples/rehearsal_short.json``. The score must say success and agree with the loop's
``reached_goal``, every process must end cleanly and none may be left, on success and on Ctrl-C.
Skips where ROS 1 is missing (``.ci/run`` installs it); no speed or rate is asserted."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from hardware.rehearsal import ros_missing

ROOT = Path(__file__).resolve().parents[1]
MISSING = ros_missing()
pytestmark = [pytest.mark.skipif(MISSING is not None, reason=MISSING or ""), pytest.mark.slow]


def _config(tmp_path: Path) -> Path:
    from pushjax.sim.scene import SceneConfig, build_mjcf

    scene = tmp_path / "scene.xml"
    scene.write_text(build_mjcf(SceneConfig()))  # written here: the rehearsal skips `pushjax scene`
    cfg = json.loads((ROOT / "hardware" / "examples" / "rehearsal_short.json").read_text())
    path = tmp_path / "rehearsal.json"
    path.write_text(json.dumps({**cfg, "mjcf": str(scene)}))
    return path


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)}


def _leftovers(out: Path) -> list[str]:
    """Processes still running with this rehearsal's environment (every child and theirs has it)."""
    mark = f"ROS_HOME={out / 'ros'}".encode()
    found = []
    for entry in os.listdir("/proc"):
        if entry.isdigit() and int(entry) != os.getpid():
            try:
                if mark in Path(f"/proc/{entry}/environ").read_bytes().split(b"\0"):
                    found.append(Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode()[:200])
            except OSError:
                continue
    return found


def test_the_rehearsal_pushes_the_block_and_the_score_agrees_with_the_loop(tmp_path):
    out = tmp_path / "out"
    argv = [sys.executable, "-m", "hardware.rehearsal", "--config", str(_config(tmp_path)), "--out", str(out)]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=500, env=_env(), cwd=ROOT)
    report = f"stdout:\n{proc.stdout[-3000:]}\nstderr:\n{proc.stderr[-3000:]}"
    summary = json.loads((out / "summary.json").read_text())
    assert proc.returncode == 0, report
    assert summary["error"] is None and summary["success"] and summary["reached_goal"] and summary["agree"], summary
    assert summary["final_status"] == "goal" and summary["goal_error_m"] <= summary["goal_tolerance_m"] == 0.03
    assert abs(summary["true_goal_error_m"] - summary["goal_error_m"]) < 0.01  # the capture's noise is mm
    assert summary["path"]["source"] == "given" and 0.9 < summary["path"]["length_m"] < 1.1
    assert summary["pose_source"]["kind"] == "natnet" and summary["pose_source"]["latency_ms"] > 0
    assert summary["capture"]["delay_s"] == 0.01 and summary["capture"]["sent"] > 0
    assert summary["simulator"]["vesc"]["erpm"] > 0 and summary["car"]["state"] == "disarmed"  # the loop's stop
    assert summary["car"]["replaced_non_finite"] == 0
    stopped = summary["processes"]
    assert stopped["exit"] == {"loop": 0, "car": 0, "simulator": 0, "roscore": 0}, stopped
    assert stopped["orphans_killed"] == [] and not _leftovers(out)
    for name in ("roscore", "simulator", "car", "loop"):
        assert (out / "logs" / f"{name}.out").is_file() and (out / "logs" / f"{name}.err").is_file()
    assert (out / "cycle_log.csv").is_file() and "SUCCESS" in proc.stdout and "agrees" in proc.stdout


def test_ctrl_c_stops_every_process_and_leaves_none(tmp_path):
    out = tmp_path / "out"
    argv = [sys.executable, "-m", "hardware.rehearsal", "--config", str(_config(tmp_path)), "--out", str(out)]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(), cwd=ROOT)
    try:
        lines = []
        for line in proc.stdout:  # until the car and the simulator are up and the loop is starting
            lines.append(line)
            if "processes up" in line:
                break
        proc.send_signal(signal.SIGINT)
        rest, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 130, "".join(lines) + rest + err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["error"] == "interrupted" and not summary["success"]
    assert {"roscore", "simulator", "car", "loop"} <= set(summary["processes"]["exit"])
    assert not _leftovers(out), _leftovers(out)
