"""ROS 1 pose source: ``geometry_msgs/PoseStamped`` topics, such as ``vrpn_client_ros``'s.

``vrpn_client_ros`` (the usual bridge from a VRPN server, which OptiTrack Motive, Vicon Tracker and
Qualisys all offer, to ROS) publishes each tracker as ``/vrpn_client_node/<tracker>/pose``. rospy lives
in the system's ROS interpreter (Debian's ``python3-rospy`` and ``python3-geometry-msgs``, or ROS
Noetic's Python 3.8), not in the project's virtual environment, so this source starts the pose node
(:mod:`hardware.ros.pose_node`) as a child process under ``python``, as the car's ``ros`` adapter does
with its actuator node, and reads one JSON line per message from the node's stdout pipe. The node
inherits the environment (``ROS_MASTER_URI``, ``ROS_IP``, what ``/opt/ros/noetic/setup.bash`` sets) and
leaves when its stdin closes, so it never outlives the control loop.

The header stamp is the capture time (ROS time, the wall clock unless ``/use_sim_time`` is set;
``vrpn_client_ros`` stamps a pose when it receives it from the VRPN server, or with the server's own
time with its ``use_server_time``: then the clocks must agree, chrony/NTP). Latency is the node's
receive time minus the stamp. A stamp of 0 counts as none (the receive time stands in). Gaps in a
topic's header ``seq`` (where the publisher numbers its messages) and lines the node could not write
count as dropped. Topics: ``topic``, a template with ``{name}`` (default
``/vrpn_client_node/{name}/pose``), or a ``topic`` per body.
"""

from __future__ import annotations

import json
import os
import re
import select
import subprocess
import time
from collections.abc import Mapping
from pathlib import Path

from hardware.confio import in_range, require
from hardware.mocap.source import COMMON_FIELDS, RawSample, RigidBodySource, common_options

VRPN_TOPIC = "/vrpn_client_node/{name}/pose"
# a ROS graph name: global (/a/b), relative (a/b) or private (~a); segments start with a letter
_TOPIC = re.compile(r"^[~/]?[A-Za-z][A-Za-z0-9_]*(/[A-Za-z][A-Za-z0-9_]*)*$")
_NODE = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")
# the node's package root goes last on the child's sys.path (the ROS interpreter's packages win)
_ROOT = str(Path(__file__).resolve().parents[2])
_BOOT = "import sys; sys.path.append(sys.argv.pop(1)); from hardware.ros.pose_node import main; sys.exit(main())"


class RosPoseNodeError(OSError):
    """The pose node did not start, or ended while the loop still read it."""


class RosSource(RigidBodySource):
    """Poses from ROS ``PoseStamped`` topics through the pose node (see the module docstring).

    ``topic``: the topic template (``{name}`` is the body's name); ``python``: the ROS interpreter;
    ``node_name``: the ROS node's name; ``queue_size``: rospy's per-topic queue; ``start_timeout``:
    s to wait for the node."""

    kind = "ros"

    def __init__(
        self,
        topic: str = VRPN_TOPIC,
        python: str = "/usr/bin/python3",
        node_name: str = "pushjax_poses",
        queue_size: int = 10,
        start_timeout: float = 20.0,
        **common,
    ):
        super().__init__(**common)
        require(isinstance(topic, str) and "{name}" in topic, "source.topic", f"{topic!r} has no {{name}}")
        topics = []
        for role, body in self.bodies.items():
            field = f"source.bodies.{role}.topic" if body.topic else "source.topic"
            name = body.topic or topic.replace("{name}", body.name)
            ok = _TOPIC.match(name) is not None
            require(ok, field, f"{name!r} is not a ROS topic name (like /vrpn_client_node/car/pose)")
            topics.append((role, name))
        require(topics[0][1] != topics[1][1], "source.bodies.block", f"car and block share the topic {topics[0][1]}")
        require(isinstance(node_name, str) and _NODE.match(node_name) is not None, "source.node_name", "not a name")
        require(
            isinstance(queue_size, int) and not isinstance(queue_size, bool) and 1 <= queue_size <= 1000,
            "source.queue_size",
            f"{queue_size!r} is out of range; allowed an integer in [1, 1000]",
        )
        in_range("source.start_timeout", start_timeout, 0.0, 300.0, lo_open=True)
        require(
            isinstance(python, str) and os.path.isfile(python) and os.access(python, os.X_OK),
            "source.python",
            f"no interpreter at {python!r}; give the Python that has rospy (the system's python3)",
        )
        self.topics = dict(topics)
        self.counts = {"lines": 0, "malformed": 0, "unknown_body": 0}
        self._seq: dict[str, int] = {}
        self._lost = 0
        self._buf = b""
        settings = {"node_name": node_name, "topics": topics, "queue_size": queue_size}
        self._proc = subprocess.Popen(
            [python, "-c", _BOOT, _ROOT, "--settings", json.dumps(settings)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            bufsize=0,
            start_new_session=True,  # a Ctrl-C meant for the loop reaches the node through its stdin
        )
        try:
            self.ready = self._wait_ready(float(start_timeout))
        except BaseException:
            self._end(0.0)
            raise
        self._out = self._proc.stdout.fileno()
        os.set_blocking(self._out, False)

    def _wait_ready(self, timeout: float) -> dict:
        end = time.monotonic() + timeout
        while b"\n" not in self._buf:
            left = end - time.monotonic()
            if left <= 0:
                raise RosPoseNodeError(f"source: the ROS pose node was not ready within {timeout:g} s (a master?)")
            if select.select([self._proc.stdout], [], [], left)[0]:
                chunk = os.read(self._proc.stdout.fileno(), 65536)
                if not chunk:
                    code = self._proc.wait(5.0)
                    raise RosPoseNodeError(f"source: the ROS pose node exited with status {code} (its error is above)")
                self._buf += chunk
        line, self._buf = self._buf.split(b"\n", 1)
        event = json.loads(line)
        if event.get("event") != "ready":
            raise RosPoseNodeError(f"source: unexpected first line from the ROS pose node: {event!r}")
        return event

    def _line(self, line: bytes) -> None:
        try:
            m = json.loads(line)
            role, stamp, seq = m["b"], float(m["s"]), int(m["n"])
            position = tuple(float(v) for v in m["p"])
            quat = tuple(float(v) for v in m["o"])
            received, lost = float(m["r"]), int(m["lost"])
        except (ValueError, TypeError, KeyError):
            self.counts["malformed"] += 1
            return
        if role not in self.bodies or len(position) != 3 or len(quat) != 4:
            self.counts["unknown_body" if role not in self.bodies else "malformed"] += 1
            return
        self.counts["lines"] += 1
        if lost > self._lost:  # the node could not hand these over; whose they were is unknown
            self.dropped(role, lost - self._lost)
            self._lost = lost
        last = self._seq.get(role)
        if seq > 0 and last is not None and seq > last + 1:
            self.dropped(role, seq - last - 1)
        self._seq[role] = seq
        self.ingest(RawSample(role, stamp if stamp > 0 else None, received, position, quat))

    def _poll(self) -> None:
        while True:
            try:
                chunk = os.read(self._out, 65536)
            except BlockingIOError:
                break
            if not chunk:
                code = self._proc.poll()
                raise RosPoseNodeError(f"source: the ROS pose node ended (status {code}; its error is above)")
            *lines, self._buf = (self._buf + chunk).split(b"\n")
            for line in lines:
                if line:
                    self._line(line)

    def summary(self, mono: float | None = None) -> dict:
        return {**super().summary(mono), **self.counts, "topics": self.topics}

    def _end(self, grace: float) -> None:
        """Closes the node's input (it leaves), waits ``grace`` s, then ends it."""
        if self._proc.stdin and not self._proc.stdin.closed:
            self._proc.stdin.close()
        for sig, wait in ((None, grace), ("terminate", 2.0), ("kill", 5.0)):
            if sig is not None:
                getattr(self._proc, sig)()
            try:
                self._proc.wait(wait)
                break
            except subprocess.TimeoutExpired:
                continue
        if self._proc.stdout and not self._proc.stdout.closed:
            self._proc.stdout.close()

    def close(self) -> None:
        self._end(3.0)


FIELDS = ("topic", "python", "node_name", "queue_size", "start_timeout", *COMMON_FIELDS)


def build(spec: Mapping) -> RosSource:
    """A :class:`RosSource` from a ``source`` config mapping (``kind: ros``)."""
    kw = {k: v for k, v in spec.items() if k in FIELDS and k not in COMMON_FIELDS}
    return RosSource(**kw, **common_options(spec, extra_body_fields=("topic",)))
