"""The simulated VESC: the car's VESC command topics (ROS 1) turned back into speed and steering.

The real MuSHR car's ``vesc`` driver takes ERPM on ``.../commands/motor/speed`` and a servo position
on ``.../commands/servo/position`` (``std_msgs/Float64``), which the car's ``ros`` adapter publishes
through its actuator node. The simulator (:mod:`hardware.simulator`, its ``vesc`` field) stands in
for that driver with this class: it starts :mod:`hardware.ros.vesc_sim_node` under the ROS
interpreter as a child process (rospy is not in the project's virtual environment), reads the
node's lines, and inverts the configured mapping, the same ``mapping`` object (with its ``preset``)
that :func:`hardware.adapters.mushr.load_mapping` reads for the adapter:
``speed = (erpm - offset) / gain`` (0 ERPM: 0) with |ERPM| first clipped to ``max_erpm`` as the
driver's ``speed_max`` does, and ``steer = (servo - offset) / gain`` with the servo clipped to its
travel [``servo_min``, ``servo_max``]. Like a real VESC it keeps the last values with no timeout of
its own. The node inherits the environment (``ROS_MASTER_URI``, ``ROS_IP``) and leaves when its
input closes, so it never outlives the simulator.

Standard library only (plus the mapping of :mod:`hardware.adapters.mushr`).
"""

from __future__ import annotations

import json
import os
import re
import select
import subprocess
import time
from pathlib import Path

from hardware.adapters.mushr import load_mapping
from hardware.confio import in_range, require

_TOPIC = re.compile(r"^[~/]?[A-Za-z][A-Za-z0-9_]*(/[A-Za-z][A-Za-z0-9_]*)*$")
_NODE = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")
_ROOT = str(Path(__file__).resolve().parents[1])  # last on the child's sys.path: the ROS packages win
_BOOT = "import sys; sys.path.append(sys.argv.pop(1)); from hardware.ros.vesc_sim_node import main; sys.exit(main())"


VESC_FIELDS = ("speed_topic", "servo_topic", "mapping", "max_erpm", "python", "node_name", "start_timeout")


class SimVescError(OSError):
    """The simulated VESC's node did not start, or ended while the simulator ran."""


class SimVesc:
    """The simulated VESC (see the module docstring). ``speed_topic``/``servo_topic``: the driver's
    command topics; ``mapping``: the ``adapter.mapping`` object of the car's config; ``max_erpm``:
    |ERPM| clip (the ``vesc`` driver's ``speed_max``; null: none); ``python``: the ROS interpreter;
    ``node_name``; ``start_timeout``: s to wait for the node. ``erpm``/``servo``: the last values
    received (0 and the servo's centre, ``steer_to_servo_offset``, before any)."""

    def __init__(
        self,
        speed_topic: str = "/car/vesc/commands/motor/speed",
        servo_topic: str = "/car/vesc/commands/servo/position",
        mapping: dict | None = None,
        max_erpm: float | None = 3250.0,
        python: str = "/usr/bin/python3",
        node_name: str = "pushjax_sim_vesc",
        start_timeout: float = 20.0,
    ):
        for field, topic in (("speed_topic", speed_topic), ("servo_topic", servo_topic)):
            ok = isinstance(topic, str) and _TOPIC.match(topic) is not None
            require(ok, f"vesc.{field}", f"{topic!r} is not a ROS topic name (like /car/vesc/commands/motor/speed)")
        require(speed_topic != servo_topic, "vesc.servo_topic", "speed and servo share one topic")
        require(isinstance(node_name, str) and _NODE.match(node_name) is not None, "vesc.node_name", "not a name")
        if max_erpm is not None:
            in_range("vesc.max_erpm", max_erpm, 0.0, 1e6, lo_open=True)
        in_range("vesc.start_timeout", start_timeout, 0.0, 300.0, lo_open=True)
        require(
            isinstance(python, str) and os.path.isfile(python) and os.access(python, os.X_OK),
            "vesc.python",
            f"no interpreter at {python!r}; give the Python that has rospy (the system's python3)",
        )
        self.mapping = load_mapping(mapping)
        self.max_erpm = max_erpm
        self.erpm, self.servo = 0.0, self.mapping.steer_to_servo_offset
        self.counts = {"erpm": 0, "servo": 0, "malformed": 0, "erpm_clipped": 0, "lost": 0}
        self._buf = b""
        settings = {"node_name": node_name, "speed_topic": speed_topic, "servo_topic": servo_topic}
        self._proc = subprocess.Popen(
            [python, "-c", _BOOT, _ROOT, "--settings", json.dumps(settings)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            bufsize=0,
            start_new_session=True,  # a Ctrl-C meant for the simulator reaches the node through its stdin
        )
        try:
            self.ready = self._wait_ready(float(start_timeout))
        except BaseException:
            self.close(0.0)
            raise
        self._out = self._proc.stdout.fileno()
        os.set_blocking(self._out, False)

    def _wait_ready(self, timeout: float) -> dict:
        end = time.monotonic() + timeout
        while b"\n" not in self._buf:
            left = end - time.monotonic()
            if left <= 0:
                raise SimVescError(f"vesc: the simulated VESC's node was not ready within {timeout:g} s (a master?)")
            if select.select([self._proc.stdout], [], [], left)[0]:
                chunk = os.read(self._proc.stdout.fileno(), 65536)
                if not chunk:
                    code = self._proc.wait(5.0)
                    raise SimVescError(
                        f"vesc: the simulated VESC's node exited with status {code} (its error is above)"
                    )
                self._buf += chunk
        line, self._buf = self._buf.split(b"\n", 1)
        event = json.loads(line)
        if event.get("event") != "ready":
            raise SimVescError(f"vesc: unexpected first line from the simulated VESC's node: {event!r}")
        return event

    def fileno(self) -> int:
        """The node's output, for ``select``."""
        return self._out

    def command(self) -> tuple[float, float]:
        """(speed m/s, steer rad) the last ERPM and servo position drive."""
        erpm = self.erpm
        if self.max_erpm is not None and abs(erpm) > self.max_erpm:
            erpm = self.max_erpm if erpm > 0 else -self.max_erpm
        return self.mapping.speed_from_erpm(erpm), self.mapping.steer_from_servo(self.servo)

    def poll(self) -> tuple[float, float] | None:
        """Reads what the node sent; the new :meth:`command` when a value came, else None. Raises
        :class:`SimVescError` when the node ended."""
        changed = False
        while True:
            try:
                chunk = os.read(self._out, 65536)
            except BlockingIOError:
                break
            if not chunk:
                raise SimVescError(f"vesc: the simulated VESC's node ended (status {self._proc.poll()})")
            *lines, self._buf = (self._buf + chunk).split(b"\n")
            for line in lines:
                changed |= self._line(line)
        return self.command() if changed else None

    def _line(self, line: bytes) -> bool:
        try:
            m = json.loads(line)
            kind, value, lost = m["k"], float(m["v"]), int(m["lost"])
        except (ValueError, TypeError, KeyError):
            self.counts["malformed"] += 1
            return False
        if kind not in ("erpm", "servo") or value != value or abs(value) == float("inf"):
            self.counts["malformed"] += 1
            return False
        self.counts["lost"] = lost
        self.counts[kind] += 1
        if kind == "erpm":
            self.erpm = value
            if self.max_erpm is not None and abs(value) > self.max_erpm:
                self.counts["erpm_clipped"] += 1
        else:
            self.servo = value
        return True

    def close(self, grace: float = 3.0) -> None:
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
