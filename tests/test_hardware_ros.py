"""The ``ros`` adapter against a real ROS 1 master (Debian's ``ros-core``, ``python3-rospy``).

A ``roscore`` on a free loopback port, the adapter's actuator node under the system Python, and an
independent recorder (rospy, written here, sharing no code with the adapter) that logs every
``std_msgs/Float64`` on the VESC topics and every ``AckermannDriveStamped`` as raw bytes with the
publisher's connection header (type and MD5 sum as they travel). Each recorded value is checked
against the gains computed here, along with the servo clip, the node's stop on silence (motor 0
within ``timeout`` + margin, steering held, held until a stop), and the stop when the car process
hangs or is killed. ``.ci/run`` installs the packages; without them these tests skip.

The control loop's ``ros`` pose source (:mod:`hardware.mocap.ros`) meets a rospy publisher written
here that streams ``geometry_msgs/PoseStamped`` for car and block at 120 Hz on ``vrpn_client_ros``'s
topics, with a one-message jump and a half-second gap.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import socket
import struct
import subprocess
import time
import xmlrpc.client
from pathlib import Path

import pytest

from hardware.adapters import guarded_apply, make_adapter
from hardware.sender import CommandSender
from hardware.testing import Proc

ROS_PYTHON = "/usr/bin/python3"
ROOT = Path(__file__).resolve().parents[1]
INSTALL = "apt-get install ros-core python3-rospy python3-std-msgs python3-genpy python3-genmsg python3-geometry-msgs"


def _ros_missing() -> str | None:
    if shutil.which("roscore") is None or not os.path.exists(ROS_PYTHON):
        return f"ROS 1 not installed: {INSTALL}"
    probe = subprocess.run(
        [ROS_PYTHON, "-c", "import rospy, genpy, genmsg, std_msgs.msg, geometry_msgs.msg"],
        capture_output=True,
        timeout=60,
    )
    return None if probe.returncode == 0 else f"ROS 1 Python not importable by {ROS_PYTHON}: {INSTALL}"


MISSING = _ros_missing()
pytestmark = pytest.mark.skipif(MISSING is not None, reason=MISSING or "")

SPEED, SERVO = "/car/vesc/commands/motor/speed", "/car/vesc/commands/servo/position"
DRIVE = "/car/mux/ackermann_cmd_mux/input/navigation"
STAMPED_MD5 = "1fd5d7f58889cefd44d29f6653240d0c"

# The recorder: its own rospy node. Float64 through std_msgs (rospy checks its MD5 on connecting);
# the Ackermann topic as rospy.AnyMsg, decoded by hand from the wire format (header: uint32 seq,
# uint32 secs, uint32 nsecs, uint32 length + frame_id; then five little-endian float32).
RECORDER = r"""
import json, struct, sys, threading, time
import rospy
from std_msgs.msg import Float64

topics = sys.argv[1:4]
lock = threading.Lock()

def out(**row):
    with lock:
        sys.stdout.write(json.dumps(row) + "\n")
        sys.stdout.flush()

def on_float(topic):
    return lambda m: out(topic=topic, t=time.monotonic(), data=m.data)

def on_drive(m):
    b, h = m._buff, m._connection_header
    seq, secs, nsecs, n = struct.unpack_from("<4I", b, 0)
    drive = struct.unpack_from("<5f", b, 16 + n)
    out(topic=topics[2], t=time.monotonic(), md5=h["md5sum"], type=h["type"], seq=seq,
        stamp=secs + 1e-9 * nsecs, frame=b[16:16 + n].decode(), drive=list(drive), size=len(b))

rospy.init_node("pushjax_test_recorder", anonymous=True, disable_signals=True)
subs = [rospy.Subscriber(topics[0], Float64, on_float(topics[0])),
        rospy.Subscriber(topics[1], Float64, on_float(topics[1])),
        rospy.Subscriber(topics[2], rospy.AnyMsg, on_drive)]
last = None
while True:
    now = [s.get_num_connections() for s in subs]
    if now != last:
        out(event="connections", n=now)
        last = now
    time.sleep(0.02)
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def master(tmp_path_factory):
    """A roscore on a free loopback port; yields the environment that points ROS nodes at it."""
    home = tmp_path_factory.mktemp("ros_home")
    port = _free_port()
    env = {"ROS_MASTER_URI": f"http://127.0.0.1:{port}/", "ROS_IP": "127.0.0.1", "ROS_HOME": str(home)}
    full = {k: v for k, v in os.environ.items() if k != "ROS_HOSTNAME"} | env
    with open(home / "roscore.log", "w") as log:
        core = subprocess.Popen(
            ["roscore", "-p", str(port)], env=full, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
        )
    try:
        proxy, end = xmlrpc.client.ServerProxy(env["ROS_MASTER_URI"]), time.monotonic() + 60
        while True:
            try:
                proxy.getPid("/pushjax_test")
                break
            except OSError:
                if time.monotonic() > end or core.poll() is not None:
                    pytest.fail(f"roscore did not come up: {(home / 'roscore.log').read_text()[-2000:]}")
                time.sleep(0.1)
        yield env
    finally:
        os.killpg(core.pid, signal.SIGINT)  # roscore's own group: the master and rosout with it
        try:
            core.wait(15)
        except subprocess.TimeoutExpired:
            os.killpg(core.pid, signal.SIGKILL)
            core.wait(5)


@pytest.fixture
def ros_env(master, monkeypatch):
    for k, v in master.items():
        monkeypatch.setenv(k, v)
    monkeypatch.delenv("ROS_HOSTNAME", raising=False)
    return master


class Recorder:
    """The recorder process; ``rows(topic)`` its messages so far."""

    def __init__(self, env: dict):
        self.proc = Proc(["-c", RECORDER, SPEED, SERVO, DRIVE], env=env, python=ROS_PYTHON)

    def wait_connected(self, which: list[int], timeout: float = 30.0, publishers: int = 1) -> None:
        """Until each topic in ``which`` has ``publishers`` connections (2: a node and its standby)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            counts = [e["n"] for e in list(self.proc.events) if e.get("event") == "connections"]
            if counts and all(counts[-1][i] >= publishers for i in which):
                return
            time.sleep(0.05)
        raise TimeoutError(f"recorder never connected to topics {which}: {counts[-1:]} {self.proc.stderr()}")

    def rows(self, topic: str) -> list[dict]:
        return [e for e in list(self.proc.events) if e.get("topic") == topic]


# The stock MuSHR (racecar-mit) VESC gains: a negative servo gain, a servo range that clips steering
# to about -0.263..+0.313 rad, so both clip ends are reached within the car's +-0.38 rad.
GAINS = {
    "speed_to_erpm_gain": 4614.0,
    "speed_to_erpm_offset": 0.0,
    "steer_to_servo_gain": -1.2135,
    "steer_to_servo_offset": 0.5304,
    "servo_min": 0.15,
    "servo_max": 0.85,
}


def expected_erpm(speed: float, gains=GAINS) -> float:
    return gains["speed_to_erpm_gain"] * speed + (gains["speed_to_erpm_offset"] if speed else 0.0)


def expected_servo(steer: float, gains=GAINS) -> float:
    raw = gains["steer_to_servo_gain"] * steer + gains["steer_to_servo_offset"]
    return min(gains["servo_max"], max(gains["servo_min"], raw))


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def _drive(adapter, speed, steer, stopped=False, ticks=8, hz=100.0):
    """Applies one command for ``ticks`` ticks, through the car's guard, as CarServer does."""
    for _ in range(ticks):
        assert guarded_apply(adapter, speed, steer, stopped)
        time.sleep(1.0 / hz)


PRIME = 0.01  # rad: the steering of the priming stops, unlike any command of the test


def _unprimed(rows: list[dict], primed) -> list[dict]:
    """``rows`` from the first that is not a priming stop."""
    first = next((i for i, r in enumerate(rows) if not primed(r)), len(rows))
    return rows[first:]


def test_ros_adapter_publishes_mapped_commands_and_stops_on_silence(ros_env):
    recorder = Recorder(ros_env)
    adapter = None
    timeout = 0.3
    try:
        recorder.proc.wait_event("connections", 30)
        adapter = make_adapter(
            {"kind": "ros", "publish": "both", "frame_id": "base_link", "timeout": timeout, "mapping": GAINS}
        )
        assert adapter.ready["event"] == "ready"
        recorder.wait_connected([0, 1, 2])
        # a connection counts on the recorder's side a moment before the node sends on it: prime
        # with a distinct stop until every topic delivered, and drop those rows below
        end = time.monotonic() + 20
        while not all(recorder.rows(t) for t in (SPEED, SERVO, DRIVE)) and time.monotonic() < end:
            _drive(adapter, 0.0, PRIME, stopped=True, ticks=1, hz=20)
        commands = [(0.3, 0.0), (0.5, 0.2), (-0.4, -0.1), (0.6, 0.38), (0.6, -0.38), (0.25, 0.31), (0.7, -0.26)]
        for speed, steer in commands:
            _drive(adapter, speed, steer)
        _drive(adapter, 0.2, 0.1, stopped=True, ticks=3)  # a stop holds the steering, speed 0
        _drive(adapter, 0.45, 0.15)
        t_last = time.monotonic()  # silence from here: the node must stop by itself
        time.sleep(timeout + 0.5)
        t_latched = time.monotonic()
        _drive(adapter, 0.6, -0.2, ticks=5)  # after a trip, moving commands stay stopped
        _drive(adapter, 0.0, -0.2, stopped=True, ticks=2)  # a stop re-arms the node
        t_rearmed = time.monotonic()
        _drive(adapter, 0.35, 0.05, ticks=5)
        adapter.close()
        adapter = None
        time.sleep(0.3)  # the last messages in flight
        speeds = _unprimed(recorder.rows(SPEED), lambda r: r["data"] == 0.0)
        servos = _unprimed(recorder.rows(SERVO), lambda r: r["data"] == expected_servo(PRIME))
        drives = _unprimed(recorder.rows(DRIVE), lambda r: r["drive"][0] == f32(PRIME) and r["drive"][2] == 0)
    finally:
        if adapter is not None:
            adapter.close()
        recorder.proc.kill()

    # every output carries every command, in order: one message per command on each topic
    assert len(speeds) == len(servos) == len(drives) > 50
    for d in drives:
        assert d["md5"] == STAMPED_MD5 and d["type"] == "ackermann_msgs/AckermannDriveStamped"
        assert d["frame"] == "base_link" and d["size"] == 16 + len("base_link") + 20
        assert d["drive"][1:2] == [0.0] and d["drive"][3:] == [0.0, 0.0]  # no limits requested
    assert [d["seq"] for d in drives] == sorted(d["seq"] for d in drives)
    stamps = [d["stamp"] for d in drives]
    assert stamps == sorted(stamps) and abs(stamps[-1] - time.time()) < 60
    for e, s, d in zip(speeds, servos, drives):
        steer, speed = d["drive"][0], d["drive"][2]
        assert e["data"] == pytest.approx(expected_erpm(speed), rel=1e-6, abs=1e-6)
        assert s["data"] == pytest.approx(expected_servo(steer), abs=1e-6)
    pairs = {(round(d["drive"][2], 6), round(d["drive"][0], 6)) for d in drives}
    for speed, steer in commands:
        assert (round(f32(speed), 6), round(f32(steer), 6)) in pairs
    values = [s["data"] for s in servos]
    assert min(values) == GAINS["servo_min"] and max(values) == GAINS["servo_max"]  # clipped both ways
    assert expected_servo(-0.26) < GAINS["servo_max"] and expected_servo(-0.26) in values  # just inside

    rows = list(zip(speeds, servos, drives))
    before = [r for r in rows if r[0]["t"] <= t_last]
    last_erpm, last_servo = before[-1][0]["data"], before[-1][1]["data"]
    assert last_erpm == pytest.approx(expected_erpm(0.45)) and last_servo == pytest.approx(expected_servo(0.15))
    stop = [r for r in rows if t_last < r[0]["t"] < t_latched]
    assert len(stop) == 1, "the watchdog publishes its stop once"
    e, s, d = stop[0]
    assert e["data"] == 0.0 and s["data"] == last_servo and d["drive"][2] == 0.0
    assert d["drive"][0] == pytest.approx(0.15)  # steering held
    assert timeout - 0.02 <= e["t"] - t_last <= timeout + 0.25
    latched = [r for r in rows if t_latched <= r[0]["t"] < t_rearmed]
    assert len(latched) == 7 and all(r[0]["data"] == 0.0 for r in latched)
    assert [r[1]["data"] for r in latched] == pytest.approx([last_servo] * 5 + [expected_servo(-0.2)] * 2)
    after = [r for r in rows if r[0]["t"] >= t_rearmed]
    assert [r[0]["data"] for r in after[:5]] == pytest.approx([expected_erpm(0.35)] * 5)
    assert after[-1][0]["data"] == 0.0 and after[-1][2]["drive"][2] == 0.0  # close() leaves it stopped
    assert after[-1][1]["data"] == pytest.approx(expected_servo(0.05))


def _node_pids(name: str) -> list[int]:
    """The pids of processes whose command line mentions ``name`` (the node of this test only)."""
    pids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit() and int(entry) != os.getpid():
            try:
                cmdline = Path(f"/proc/{entry}/cmdline").read_bytes()
            except OSError:
                continue
            if name.encode() in cmdline and b"hardware.ros.node" in cmdline:
                pids.append(int(entry))
    return pids


def test_car_process_through_the_ros_node_stops_when_the_car_hangs_or_dies(ros_env, tmp_path):
    """The path of the field: sender -> car (receiver, watchdog) -> ros adapter -> node -> ROS. A
    SIGSTOPped car (no receiver can act) is stopped by the node within its timeout; a SIGKILLed one
    at once."""
    node_name = f"pushjax_actuator_test_{os.getpid()}"
    timeout = 0.25
    cfg = tmp_path / "car.json"
    cfg.write_text(
        json.dumps(
            {
                "port": 0,
                "adapter": {"kind": "ros", "publish": "vesc", "timeout": timeout, "node_name": node_name},
            }
        )
    )
    recorder = Recorder(ros_env)
    car = sender = None
    try:
        recorder.proc.wait_event("connections", 30)
        car = Proc(["-m", "hardware.car", "--config", str(cfg)], env=ros_env)
        port = car.wait_event("listening", 60)["port"]
        recorder.wait_connected([0, 1])

        def send_for(sender, seconds, speed=0.5, steer=0.1):
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                sender.send(speed, steer)
                time.sleep(0.02)

        def erpm_rows(since):
            return [r for r in recorder.rows(SPEED) if r["t"] >= since]

        sender = CommandSender("127.0.0.1", port)
        send_for(sender, 0.6)
        driving = [r["data"] for r in recorder.rows(SPEED)]
        assert driving and driving[-1] == pytest.approx(-3500.0 * 0.5)  # the project's default gains

        os.kill(car.popen.pid, signal.SIGSTOP)  # the car hangs: neither its watchdog nor close() run
        t_hang = time.monotonic()
        try:
            send_for(sender, timeout + 0.4)
            zero = [r for r in erpm_rows(t_hang) if r["data"] == 0.0]
            assert zero, "the node never stopped the motor of a hung car"
            assert zero[0]["t"] - t_hang <= timeout + 0.25
            moving = [r for r in recorder.rows(SPEED) if r["t"] < zero[0]["t"] and r["data"] != 0.0]
            assert zero[0]["t"] - moving[-1]["t"] >= timeout - 0.03  # not before the timeout
        finally:
            os.kill(car.popen.pid, signal.SIGCONT)
        t_cont = time.monotonic()
        send_for(sender, 0.5)  # the same session: the car's receiver has tripped and stays stopped
        assert all(r["data"] == 0.0 for r in erpm_rows(t_cont))

        sender.close()
        sender = CommandSender("127.0.0.1", port)  # a new session re-arms the car, the node follows
        send_for(sender, 0.6, speed=0.3)
        assert erpm_rows(t_cont)[-1]["data"] == pytest.approx(-3500.0 * 0.3)
        assert _node_pids(node_name)

        t_kill = time.monotonic()
        car.popen.kill()  # SIGKILL mid-drive: the node sees its input close
        car.popen.wait(10)
        end = time.monotonic() + 5
        while _node_pids(node_name) and time.monotonic() < end:
            time.sleep(0.05)
        assert not _node_pids(node_name), "the nodes outlived their car"
        last = erpm_rows(t_kill)
        assert last and last[-1]["data"] == 0.0
        zero = next(r["t"] for r in last if r["data"] == 0.0)
        assert zero - t_kill <= timeout + 0.02, zero - t_kill  # at once, in fact: the node's input closed
        assert all(r["data"] == 0.0 for r in last if r["t"] >= zero)
        assert recorder.rows(SERVO)[-1]["data"] == pytest.approx(0.55 + 0.95 * 0.1)  # steering held
    finally:
        if sender is not None:
            sender.close()
        if car is not None:
            car.kill()
        for pid in _node_pids(node_name):
            os.kill(pid, signal.SIGKILL)
        recorder.proc.kill()


def _node_pid(name: str, role: str) -> int:
    """The pid of the actuator node ``name`` of ``role`` (primary or standby)."""
    for pid in _node_pids(name):
        if f'"role": "{role}"'.encode() in Path(f"/proc/{pid}/cmdline").read_bytes():
            return pid
    raise AssertionError(f"no {role} node {name}")


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Stream:
    """One sender session streaming a command at 50 Hz from a thread of this process."""

    def __init__(self, port: int, speed: float = 0.5, steer: float = 0.1):
        import threading  # only the streams of these tests use a thread

        self.sender = CommandSender("127.0.0.1", port)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(speed, steer), daemon=True)
        self._thread.start()

    def _run(self, speed, steer):
        while not self._stop.wait(0.02):
            self.sender.send(speed, steer)

    def close(self):
        self._stop.set()
        self._thread.join(2.0)
        self.sender.close()


TIMEOUT = 0.25  # the nodes' silence timeout in these tests; the receiver's watchdog is 0.2 s


def _car_config(tmp_path, name, node_name, port):
    cfg = tmp_path / f"{name}.json"
    adapter = {"kind": "ros", "publish": "vesc", "timeout": TIMEOUT, "node_name": node_name}
    cfg.write_text(json.dumps({"port": port, "adapter": adapter}))
    return str(cfg)


def _wait_for(cond, timeout):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


def test_a_killed_ros_node_is_stopped_by_its_standby(ros_env, tmp_path):
    """SIGKILL of the actuator node mid-push: it publishes nothing more, so its standby publishes the
    stop (within the watchdog timeout + 20 ms); the car process fails its next command and ends with
    one error line, and nothing publishes a moving command again."""
    node_name = f"pushjax_actuator_kill_{os.getpid()}"
    port = _free_udp_port()
    recorder = Recorder(ros_env)
    car = stream = None
    try:
        recorder.proc.wait_event("connections", 30)
        car = Proc(["-m", "hardware.car", "--config", _car_config(tmp_path, "car", node_name, port)], env=ros_env)
        car.wait_event("listening", 60)
        recorder.wait_connected([0, 1], publishers=2)
        stream = Stream(port)
        assert _wait_for(lambda: any(r["data"] == -3500.0 * 0.5 for r in recorder.rows(SPEED)), 10.0)
        os.kill(_node_pid(node_name, "primary"), signal.SIGKILL)
        t_kill = time.monotonic()
        assert car.popen.wait(10) == 3
        assert "car: error: adapter: the ROS node ended" in car.stderr()
        assert _wait_for(lambda: not _node_pids(node_name), 10.0), "the standby outlived its car"
        time.sleep(0.3)  # the sender goes on: nothing may move the motor again
        rows = [r for r in recorder.rows(SPEED) if r["t"] >= t_kill]
        zero = next(r["t"] for r in rows if r["data"] == 0.0)
        assert zero - t_kill <= 0.2 + 0.02, zero - t_kill
        assert all(r["data"] == 0.0 for r in rows if r["t"] >= zero)
        assert recorder.rows(SERVO)[-1]["data"] == pytest.approx(0.55 + 0.95 * 0.1)  # steering held
        print(f"ROS node killed: motor at 0 after {1e3 * (zero - t_kill):.1f} ms")
    finally:
        if stream is not None:
            stream.close()
        if car is not None:
            car.kill()
        for pid in _node_pids(node_name):
            os.kill(pid, signal.SIGKILL)
        recorder.proc.kill()


def test_a_sigkilled_car_restarted_mid_session_does_not_drive_until_a_new_session(ros_env, tmp_path):
    """SIGKILL of the car process mid-push: its nodes publish the stop at once; a car started again on
    the same port while the old sender session keeps sending stays at zero until a new session."""
    node_name = f"pushjax_actuator_restart_{os.getpid()}"
    port = _free_udp_port()
    recorder = Recorder(ros_env)
    procs, streams = [], []
    try:
        recorder.proc.wait_event("connections", 30)
        car = Proc(["-m", "hardware.car", "--config", _car_config(tmp_path, "car", node_name, port)], env=ros_env)
        procs.append(car)
        car.wait_event("listening", 60)
        recorder.wait_connected([0, 1])
        streams.append(Stream(port))
        assert _wait_for(lambda: any(r["data"] == -3500.0 * 0.5 for r in recorder.rows(SPEED)), 10.0)
        car.popen.kill()
        t_kill = time.monotonic()
        car.popen.wait(10)
        assert _wait_for(lambda: not _node_pids(node_name), 10.0)
        again = Proc(["-m", "hardware.car", "--config", _car_config(tmp_path, "again", node_name, port)], env=ros_env)
        procs.append(again)
        again.wait_event("listening", 60)
        assert again.wait_event("rejected", 10)["reason"] == "no_session"
        time.sleep(0.5)
        rows = [r for r in recorder.rows(SPEED) if r["t"] >= t_kill]
        zero = next(r["t"] for r in rows if r["data"] == 0.0)
        assert zero - t_kill <= 0.2 + 0.02, zero - t_kill
        assert all(r["data"] == 0.0 for r in rows if r["t"] >= zero), "the restarted car followed the old session"
        streams[0].close()
        t_new = time.monotonic()
        streams.append(Stream(port, speed=0.3))  # an operator starts the sender again
        assert _wait_for(lambda: any(r["data"] == -3500.0 * 0.3 for r in recorder.rows(SPEED) if r["t"] >= t_new), 10.0)
    finally:
        for s in streams:
            s.close()
        for p in procs:
            p.kill()
        for pid in _node_pids(node_name):
            os.kill(pid, signal.SIGKILL)
        recorder.proc.kill()


def test_the_example_config_starts_its_node(ros_env):
    spec = json.loads((ROOT / "hardware" / "examples" / "car_ros.json").read_text())["adapter"]
    adapter = make_adapter({**spec, "node_name": f"pushjax_example_{os.getpid()}"})
    try:
        assert adapter.ready["event"] == "ready" and adapter.ready["master"] == ros_env["ROS_MASTER_URI"]
        assert adapter.publish == "vesc" and adapter.mapping.steer_range()[1] == pytest.approx(0.316, abs=1e-3)
    finally:
        adapter.close()


def test_ros_adapter_reports_a_missing_master(monkeypatch, capfd):
    monkeypatch.setenv("ROS_MASTER_URI", f"http://127.0.0.1:{_free_port()}/")
    monkeypatch.setenv("ROS_IP", "127.0.0.1")
    with pytest.raises(OSError, match="exited with status 4"):
        make_adapter({"kind": "ros", "start_timeout": 30})
    assert "no ROS master at http://127.0.0.1:" in capfd.readouterr().err


def test_ackermann_md5_sums_are_upstreams():
    """genmsg computes the sums from the shipped .msg files as catkin would: they must be the known
    upstream values, and the generated classes must carry them. Comments never count."""
    code = (
        "import json, re\n"
        "from hardware.ros import messages as m\n"
        "c = m.classes()\n"
        "bare = {k: re.sub(r'#.*', '', m.definition(k)) for k in (m.DRIVE, m.STAMPED)}\n"
        "print(json.dumps({'md5': m.md5sums(), 'classes': {k: v._md5sum for k, v in c.items()},\n"
        "                  'bare': m.md5sums(bare), 'types': {k: v._type for k, v in c.items()}}))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([ROS_PYTHON, "-c", code], capture_output=True, text=True, timeout=60, env=env)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    upstream = {
        "ackermann_msgs/AckermannDrive": "3512e91b48d69674a0e86fadf1ea8231",
        "ackermann_msgs/AckermannDriveStamped": STAMPED_MD5,
    }
    assert got["md5"] == got["classes"] == got["bare"] == upstream
    assert got["types"] == {k: k for k in upstream}


# The pose publisher: its own rospy node, as vrpn_client_ros would publish (Z-up "world" frame). Waits
# for a subscriber on both topics, then streams: ``before`` messages, one of them (``jump``) with the
# car 0.8 m off, a gap of ``gap`` s, ``after`` more messages. Stamps are ``lag`` s before the send.
POSE_PUBLISHER = r"""
import json, math, sys, time
import rospy
from geometry_msgs.msg import PoseStamped

car_topic, block_topic = sys.argv[1:3]
hz, gap, lag = (float(sys.argv[i]) for i in (3, 6, 8))
before, jump, after = (int(sys.argv[i]) for i in (4, 5, 7))

def out(**row):
    sys.stdout.write(json.dumps(row) + "\n")
    sys.stdout.flush()

rospy.init_node("pushjax_test_poses", anonymous=True, disable_signals=True)
pubs = [rospy.Publisher(t, PoseStamped, queue_size=100) for t in (car_topic, block_topic)]
end = time.monotonic() + 30
while any(p.get_num_connections() < 1 for p in pubs) and time.monotonic() < end:
    time.sleep(0.02)
out(event="connected")
time.sleep(0.3)  # the subscriber side of each connection settles

def msg(x, y, yaw, stamp):
    m = PoseStamped()
    m.header.stamp = rospy.Time.from_sec(stamp)
    m.header.frame_id = "world"
    m.pose.position.x, m.pose.position.y, m.pose.position.z = x, y, 0.05
    m.pose.orientation.z, m.pose.orientation.w = math.sin(yaw / 2), math.cos(yaw / 2)
    return m

t0 = time.monotonic()
k = 0
for n, phase in ((before, "before"), (after, "after")):
    for i in range(n):
        wait = t0 + k / hz - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        x = 0.4 * k / hz
        now = time.time()
        car_x = x + (0.8 if k == jump else 0.0)
        pubs[0].publish(msg(car_x, 0.2, 0.1, now - lag))
        pubs[1].publish(msg(x + 0.35, 0.2, -0.2, now - lag))
        k += 1
    if phase == "before":
        out(event="gap_start", t=time.time())
        time.sleep(gap)
        t0 += gap
        out(event="gap_end", t=time.time())
out(event="done", t=time.time(), sent=k)
time.sleep(1.0)
"""


def test_ros_pose_source_converts_rejects_jumps_stops_on_gaps_and_reports_rate(ros_env):
    from hardware.control_loop import build_source

    hz, before, jump, gap, after, lag = 120.0, 240, 120, 0.5, 120, 0.003
    node_name = f"pushjax_poses_test_{os.getpid()}"
    src = build_source(
        {
            "kind": "ros",
            "node_name": node_name,
            "frame": {"up": "z"},
            "bodies": {"car": {"name": "mushr", "offset": [0.1, 0.0, 0.0]}, "block": {"name": "block"}},
            "max_age": 0.1,
        }
    )
    pub = None
    try:
        assert src.ready["event"] == "ready" and _node_pids_of(node_name, "hardware.ros.pose_node")
        topics = ("/vrpn_client_node/mushr/pose", "/vrpn_client_node/block/pose")
        args = ["-c", POSE_PUBLISHER, *topics, *map(str, (hz, before, jump, gap, after, lag))]
        pub = Proc(args, env=ros_env, python=ROS_PYTHON)
        pub.wait_event("connected", 60)
        reads, fields = [], []
        end = time.monotonic() + 30
        while time.monotonic() < end:
            wall = time.time()
            p = src.read(wall)
            reads.append((wall, p))
            fields.append((wall, src.log_fields()))
            if any(e.get("event") == "done" for e in list(pub.events)) and wall > _event(pub, "done")["t"] + 0.3:
                break
            time.sleep(0.005)
        gap_start, gap_end, done = (_event(pub, e)["t"] for e in ("gap_start", "gap_end", "done"))
    finally:
        if pub is not None:
            pub.kill()
        summary = src.summary()
        src.close()
    assert not _node_pids_of(node_name, "hardware.ros.pose_node"), "the pose node outlived its source"

    poses = [p for _, p in reads if p is not None]
    assert len(poses) > 200
    for p in poses:  # converted (Z-up), offset along the car's heading, never the jump
        x = p.block[0] - 0.35
        assert p.car == pytest.approx((x + 0.1 * math.cos(0.1), 0.2 + 0.1 * math.sin(0.1), 0.1), abs=0.4 / hz + 1e-6)
        assert p.block[1:] == pytest.approx((0.2, -0.2), abs=1e-6)
        assert abs(p.car[0] - p.block[0] + 0.35 - 0.1 * math.cos(0.1)) < 0.4 / hz + 1e-6
    assert summary["car"]["rejected"] == 1 and summary["block"]["rejected"] == 0
    assert summary["car"]["received"] == before + after and summary["block"]["received"] == before + after
    assert summary["car"]["dropped"] == 0 and summary["malformed"] == 0
    # the gap: poses stop within max_age (+ a read period) and come back after it
    during = [p for w, p in reads if gap_start + 0.1 + 0.02 < w < gap_end]
    assert during and all(p is None for p in during)
    assert any(p is not None for w, p in reads if w < gap_start) and any(p is not None for w, p in reads if w > gap_end)
    assert all(p is None for w, p in reads if w > done + 0.1 + 0.02)
    # rate and latency while streaming
    mid = [f for w, f in fields if gap_start - 0.4 < w < gap_start - 0.05]
    assert mid and all(90.0 <= f["pose_rate_hz"] <= 130.0 for f in mid), [f["pose_rate_hz"] for f in mid][:5]
    assert all(lag <= f["pose_latency"] < lag + 0.05 for f in mid)
    assert fields[-1][1]["pose_rejected"] == 1


def _event(proc: Proc, name: str) -> dict:
    return next(e for e in list(proc.events) if e.get("event") == name)


def _node_pids_of(name: str, module: str) -> list[int]:
    pids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit() and int(entry) != os.getpid():
            try:
                cmdline = Path(f"/proc/{entry}/cmdline").read_bytes()
            except OSError:
                continue
            if name.encode() in cmdline and module.encode() in cmdline:
                pids.append(int(entry))
    return pids


def test_ros_pose_source_reports_a_missing_master_and_the_example_starts(ros_env, monkeypatch, capfd):
    from hardware.confio import load_json
    from hardware.control_loop import ControlLoopConfig, build_source

    cfg = load_json(ControlLoopConfig, ROOT / "hardware" / "examples" / "loop_ros_vrpn.json")
    src = build_source({**cfg.source, "node_name": f"pushjax_poses_example_{os.getpid()}"})
    try:
        assert src.ready["master"] == ros_env["ROS_MASTER_URI"]
        assert src.topics == {"car": "/vrpn_client_node/car/pose", "block": "/vrpn_client_node/block/pose"}
        assert src.read(time.time()) is None  # nothing published
    finally:
        src.close()
    monkeypatch.setenv("ROS_MASTER_URI", f"http://127.0.0.1:{_free_port()}/")
    with pytest.raises(OSError, match="exited with status 4"):
        build_source({"kind": "ros", "start_timeout": 30})
    assert "no ROS master at http://127.0.0.1:" in capfd.readouterr().err


def test_the_simulated_vesc_drives_the_simulator_from_the_ros_adapters_topics(ros_env, tmp_path):
    """The car's ros adapter publishes ERPM and servo position for the stock Noetic mapping (a
    negative servo gain); the simulator's simulated VESC inverts the same mapping, so the simulated
    car drives forward and turns left for a positive steering command, and stays stopped after the
    adapter's closing stop (the VESC has no timeout of its own: the stop is what halts it)."""
    from pushjax.sim.scene import SceneConfig, build_mjcf

    scene = tmp_path / "scene.xml"
    scene.write_text(build_mjcf(SceneConfig()))
    mapping = {"preset": "mushr_noetic"}
    suffix = os.getpid()
    cfg = {
        "mjcf": str(scene),
        "port": 0,
        "duration_s": 60,
        "vesc": {"mapping": mapping, "node_name": f"pushjax_test_vesc_{suffix}", "python": ROS_PYTHON},
    }
    (tmp_path / "sim.json").write_text(json.dumps(cfg))
    sim = Proc(["-m", "hardware.simulator", "--config", str(tmp_path / "sim.json")], env=ros_env)
    adapter = None
    try:
        listening = sim.wait_event("listening", 60)
        assert listening["vesc"]["event"] == "ready" and listening["natnet_port"] is None
        adapter = make_adapter({"kind": "ros", "mapping": mapping, "node_name": f"pushjax_test_actuator_{suffix}"})
        assert _node_pids_of(f"pushjax_test_vesc_{suffix}", "hardware.ros.vesc_sim_node")
        _drive(adapter, 0.0, 0.2, stopped=True, ticks=50)  # the connections settle; the servo turns left
        _drive(adapter, 0.5, 0.2, ticks=150)  # 1.5 s forward, steering left
        adapter.close()
        adapter = None
        time.sleep(1.0)  # stopped: nothing moves any more
    finally:
        if adapter is not None:
            adapter.close()
        sim.terminate()
        final = sim.wait_event("final", 20)
        sim.kill()
    x, y, theta = final["car"]
    start_x = -(0.22 + 0.04 + 0.05)  # the default start: the bumper face 4 cm behind the block
    assert x > start_x + 0.1 and theta > 0.05 and y > 0.0, final  # forward, and to the left
    assert final["vesc"]["erpm"] > 100 and final["vesc"]["servo"] > 100 and final["vesc"]["malformed"] == 0
    assert not _node_pids_of(f"pushjax_test_vesc_{suffix}", "hardware.ros.vesc_sim_node"), (
        "the node outlived its simulator"
    )
