"""ROS 1 adapter: the car's commands to the MuSHR car's own stack (``vesc`` driver, command mux).

The car process runs in the project's virtual environment, rospy lives in the system's ROS
interpreter (Debian's ``python3-rospy``, or ROS Noetic's Python 3.8), so this adapter starts the
actuator node (:mod:`hardware.ros.node`) as a child process under ``python`` and writes one JSON line
per applied command to its stdin: speed and steering mapped through the MuSHR gains
(:class:`hardware.adapters.mushr.MushrMapping`) for the VESC topics, and as they are (m/s, rad) for
the Ackermann topic. The node inherits the environment (``ROS_MASTER_URI``, ``ROS_IP``, the
``PYTHONPATH`` that ``/opt/ros/noetic/setup.bash`` sets).

The node zeroes the motor on its own: ``timeout`` s after the last line (the car process hung, or a
stall), and at once when its input closes (the car process ended, even by SIGKILL). With ``standby``
(the default) a second node reads the same lines and publishes a stop at once if the first one dies
(killed, crashed) without publishing its own; the car process then ends on its next command. Both run
in their own session, so a Ctrl-C meant for the car does not end them before the car's last stop
went out.
"""

from __future__ import annotations

import json
import os
import re
import select
import subprocess
import time
from pathlib import Path

from hardware.adapters.base import Adapter
from hardware.adapters.mushr import load_mapping
from hardware.confio import in_range, require

PUBLISH = ("vesc", "ackermann", "both")
# a ROS graph name: global (/a/b), relative (a/b) or private (~a); segments start with a letter
_TOPIC = re.compile(r"^[~/]?[A-Za-z][A-Za-z0-9_]*(/[A-Za-z][A-Za-z0-9_]*)*$")
_NODE = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")
# The node's package root goes last on the child's sys.path: the ROS interpreter's own packages
# (yaml, numpy, ...) win over anything that sits beside hardware/ (a virtual environment's
# site-packages when pushjax is installed there).
_ROOT = str(Path(__file__).resolve().parents[2])
PEER_WAIT_S = 4.0  # s the nodes get to end by themselves: the standby waits up to 3 s on its primary
_BOOT = "import sys; sys.path.append(sys.argv.pop(1)); from hardware.ros.node import main; sys.exit(main())"


class RosNodeError(OSError):
    """The actuator node did not start, or ended while the car still drove through it."""


class RosAdapter(Adapter):
    """Publishes the car's commands on ROS 1 topics through the actuator node.

    ``publish``: ``vesc`` (Float64 ERPM on ``speed_topic`` and servo position on ``servo_topic``,
    straight to the ``vesc`` driver), ``ackermann`` (AckermannDriveStamped on ``ackermann_topic``,
    through the MuSHR mux and its safety inputs) or ``both``; ``frame_id``: of the Ackermann header;
    ``timeout``: s without a command before the node zeroes the motor; ``mapping``: the MuSHR gains;
    ``python``: the ROS interpreter; ``node_name``: the ROS node's name (the standby's adds
    ``_standby``); ``standby``: start the standby node; ``start_timeout``: s to wait for the nodes.
    ``dropped`` counts lines a node was too slow to take (its pipe was full)."""

    name = "ros"

    def __init__(
        self,
        publish: str = "vesc",
        speed_topic: str = "/car/vesc/commands/motor/speed",
        servo_topic: str = "/car/vesc/commands/servo/position",
        ackermann_topic: str = "/car/mux/ackermann_cmd_mux/input/navigation",
        frame_id: str = "",
        timeout: float = 0.2,
        mapping: dict | None = None,
        python: str = "/usr/bin/python3",
        node_name: str = "pushjax_actuator",
        start_timeout: float = 20.0,
        standby: bool = True,
    ):
        require(publish in PUBLISH, "adapter.publish", f"{publish!r} is not one of {', '.join(PUBLISH)}")
        for field, topic in (
            ("speed_topic", speed_topic),
            ("servo_topic", servo_topic),
            ("ackermann_topic", ackermann_topic),
        ):
            ok = isinstance(topic, str) and _TOPIC.match(topic) is not None
            require(ok, f"adapter.{field}", f"{topic!r} is not a ROS topic name (like /car/vesc/commands/motor/speed)")
        require(isinstance(frame_id, str), "adapter.frame_id", f"expected a string, got {frame_id!r}")
        require(isinstance(node_name, str) and _NODE.match(node_name) is not None, "adapter.node_name", "not a name")
        require(isinstance(standby, bool), "adapter.standby", f"expected true or false, got {standby!r}")
        in_range("adapter.timeout", timeout, 0.02, 2.0)
        in_range("adapter.start_timeout", start_timeout, 0.0, 300.0, lo_open=True)
        require(
            isinstance(python, str) and os.path.isfile(python) and os.access(python, os.X_OK),
            "adapter.python",
            f"no interpreter at {python!r}; give the Python that has rospy (the system's python3)",
        )
        self.mapping = load_mapping(mapping)
        self.publish = publish
        self.dropped = 0
        self._steer = 0.0  # rad, of the last command: the closing stop holds it
        settings = {
            "publish": publish,
            "speed_topic": speed_topic,
            "servo_topic": servo_topic,
            "ackermann_topic": ackermann_topic,
            "frame_id": frame_id,
            "timeout": float(timeout),
            "node_name": node_name,
        }
        self._procs: list[subprocess.Popen] = []
        try:
            peer_r, peer_w = os.pipe() if standby else (None, None)
            try:
                # the primary holds the pipe's write end (it never writes but its last byte); the
                # standby the read end: end of file there tells it the primary is gone
                self._start(python, {**settings, "role": "primary", "peer_fd": peer_w}, (peer_w,) if standby else ())
                if standby:
                    spec = {**settings, "role": "standby", "peer_fd": peer_r, "node_name": f"{node_name}_standby"}
                    self._start(python, spec, (peer_r,))
            finally:
                for fd in (peer_r, peer_w):
                    if fd is not None:
                        os.close(fd)
            end = time.monotonic() + float(start_timeout)
            events = [
                self._wait_ready(proc, max(0.0, end - time.monotonic()), float(start_timeout)) for proc in self._procs
            ]
        except BaseException:
            self._end(0.0)
            raise
        self.ready = events[0]
        self.standby = events[1] if standby else None
        self._proc = self._procs[0]
        self._ins = [proc.stdin.fileno() for proc in self._procs]
        for fd in self._ins:
            os.set_blocking(fd, False)  # a stuck node makes the car drop lines, never stall

    def _start(self, python: str, settings: dict, fds: tuple) -> None:
        self._procs.append(
            subprocess.Popen(
                [python, "-c", _BOOT, _ROOT, "--settings", json.dumps(settings)],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                bufsize=0,
                pass_fds=fds,
                start_new_session=True,
            )
        )

    def _wait_ready(self, proc: subprocess.Popen, left: float, timeout: float) -> dict:
        """A node's ready event; raises RosNodeError when it exits or stays silent for ``left`` s."""
        out, buf, end = proc.stdout, b"", time.monotonic() + left
        try:
            while b"\n" not in buf:
                left = end - time.monotonic()
                if left <= 0:
                    raise RosNodeError(f"adapter: the ROS node was not ready within {timeout:g} s (is a master up?)")
                if select.select([out], [], [], left)[0]:
                    chunk = os.read(out.fileno(), 4096)
                    if not chunk:
                        code = proc.wait(5.0)
                        raise RosNodeError(f"adapter: the ROS node exited with status {code} (its error is above)")
                    buf += chunk
        finally:
            out.close()  # the node writes nothing else there
        event = json.loads(buf.split(b"\n")[0])
        if event.get("event") != "ready":
            raise RosNodeError(f"adapter: unexpected first line from the ROS node: {event!r}")
        return event

    def _line(self, speed: float, steer: float, stopped: bool) -> bytes:
        erpm = self.mapping.erpm(0.0 if stopped else speed)
        servo = self.mapping.servo(steer)
        cmd = {"speed": 0.0 if stopped else speed, "steer": steer, "erpm": erpm, "servo": servo, "stopped": stopped}
        return json.dumps(cmd).encode() + b"\n"

    def apply(self, speed: float, steer: float, stopped: bool) -> None:
        line = self._line(speed, steer, stopped)
        self._steer = steer
        ended = None
        for fd, proc in zip(self._ins, self._procs):  # every node gets the line, also after one ended
            try:
                os.write(fd, line)  # below PIPE_BUF: written whole or not at all
            except BlockingIOError:
                self.dropped += 1
            except BrokenPipeError:
                ended = ended or proc
        if ended is not None:
            which = "ROS node" if ended is self._proc else "standby ROS node"
            raise RosNodeError(f"adapter: the {which} ended (status {ended.poll()})")

    def _end(self, grace: float) -> None:
        """Closes the nodes' input (they publish their stop and exit), waits ``grace`` s, then ends them."""
        for proc in self._procs:
            if proc.stdin and not proc.stdin.closed:
                proc.stdin.close()
        for proc in self._procs:
            for sig, wait in ((None, grace), ("terminate", 2.0), ("kill", 5.0)):
                if sig is not None:
                    getattr(proc, sig)()
                try:
                    proc.wait(wait)
                    break
                except subprocess.TimeoutExpired:
                    continue

    def close(self) -> None:
        line = self._line(0.0, self._steer, True)
        for fd, proc in zip(self._ins, self._procs):
            if proc.poll() is None:
                try:
                    os.write(fd, line)
                except OSError:  # full or gone: closing the input stops the node all the same
                    pass
        self._end(PEER_WAIT_S)
