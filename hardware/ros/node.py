"""The ROS 1 actuator node: the car's commands in on stdin, VESC and Ackermann topics out.

Started by the ``ros`` adapter (:mod:`hardware.adapters.ros`) under the ROS interpreter, with its
settings as one JSON argument (``--settings``). Each stdin line is one command of the car process,
already mapped: ``{"speed": m/s, "steer": rad, "erpm": ERPM, "servo": [0, 1], "stopped": bool}``.
The node publishes it on the selected outputs (``publish``: ``vesc``, ``ackermann`` or ``both``):

* ``vesc``: ``std_msgs/Float64`` ERPM on ``speed_topic`` and servo position on ``servo_topic``, the
  inputs of the MuSHR ``vesc`` driver;
* ``ackermann``: ``ackermann_msgs/AckermannDriveStamped`` (speed m/s, steering rad, limits 0) on
  ``ackermann_topic``, for example an input of the MuSHR command mux.

The VESC keeps its last command, so the node guards the motor itself (:mod:`hardware.silence`):
``timeout`` s after the last command it publishes speed 0 with the steering held, and holds the stop
until a stop command arrives. End of input (the car process ended, however it ended), SIGTERM,
SIGINT and SIGHUP publish the same stop before the node leaves.

A node that is killed publishes nothing, so the adapter starts a second one, the standby
(``role: standby``), which reads the same lines and publishes nothing but a stop: when the primary
node ends without having published its own last stop. It learns that through a pipe whose write end
only the primary holds (``peer_fd``: the read end in the standby's settings, the write end in the
primary's): the primary writes one byte there after its final stop; end of file without that byte
means it died (SIGKILL, a crash), and the standby publishes the stop at once and holds it. One line on
stdout,
``{"event": "ready", ...}``, tells the adapter the publishers are up; everything else the node or
rospy prints goes to stderr (JSON lines ``{"event": "ros_node", ...}`` for trips and the end).

Standard library and ROS packages only, in Python 3.8 syntax (Noetic's Python).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import select
import signal
import sys
import time

from hardware.silence import SilenceGuard

EXIT_SETTINGS = 2
EXIT_NO_ROS = 3
EXIT_NO_MASTER = 4
EXIT_SHUTDOWN = 5  # rospy shut the node down (another node took its name)
FLUSH_S = 0.2  # s the last stop is given to leave rospy's queues before the node exits
PEER_WAIT_S = 3.0  # s the standby waits, once its input closed, to learn how the primary ended
INSTALL_HINT = (
    "apt-get install ros-core python3-rospy python3-std-msgs python3-genpy python3-genmsg "
    "(Debian), or source /opt/ros/noetic/setup.bash"
)


def _emit(**event) -> None:
    print(json.dumps({"event": "ros_node", **event}), file=sys.stderr, flush=True)


def parse_command(line: bytes):
    """(speed m/s, steer rad, erpm, servo, stopped) from one stdin line; None when malformed or
    not finite (the caller stops for it)."""
    try:
        c = json.loads(line)
        values = tuple(float(c[k]) for k in ("speed", "steer", "erpm", "servo"))
        stopped = c["stopped"]
    except (ValueError, TypeError, KeyError):
        return None
    if not isinstance(stopped, bool) or not all(math.isfinite(v) for v in values):
        return None
    return values + (stopped,)


class Outputs:
    """The node's publishers; ``publish`` sends one command on each selected output and remembers
    it, so a stop holds the steering of the last command sent (``remember``: hold without sending,
    the standby's way)."""

    def __init__(self, rospy, float64, stamped, settings: dict):
        mode = settings["publish"]
        self._rospy, self._float64, self._stamped = rospy, float64, stamped
        self._frame_id = settings["frame_id"]
        self.vesc = mode in ("vesc", "both")
        self.ackermann = mode in ("ackermann", "both")
        self.held = None  # (steer rad, servo) of the last publication; None before the first
        self.sent = 0
        queue = {"queue_size": 100}  # asynchronous: a slow subscriber never blocks the watchdog
        if self.vesc:
            self._speed = rospy.Publisher(settings["speed_topic"], float64, **queue)
            self._servo = rospy.Publisher(settings["servo_topic"], float64, **queue)
        if self.ackermann:
            self._drive = rospy.Publisher(settings["ackermann_topic"], stamped, **queue)

    def publish(self, speed: float, steer: float, erpm: float, servo: float) -> None:
        if self.vesc:
            self._speed.publish(self._float64(erpm))
            self._servo.publish(self._float64(servo))
        if self.ackermann:
            msg = self._stamped()
            msg.header.stamp = self._rospy.Time.now()
            msg.header.frame_id = self._frame_id
            msg.drive.speed = speed
            msg.drive.steering_angle = steer
            self._drive.publish(msg)
        self.held = (steer, servo)
        self.sent += 1

    def remember(self, steer: float, servo: float) -> None:
        self.held = (steer, servo)

    def stop(self) -> bool:
        """Publishes speed 0 with the steering held; False (nothing sent) before any command."""
        if self.held is None:
            return False
        steer, servo = self.held
        self.publish(0.0, steer, 0.0, servo)
        return True


class Peer:
    """The standby's view of the primary node: ``read`` the pipe when it is readable; ``died`` once
    it ended without its closing byte, ``done`` once it ended either way."""

    def __init__(self, fd: int):
        self.fd, self.clean, self.done = fd, False, False

    def read(self) -> bool:
        """True when the primary just died (the stop is then the standby's to publish)."""
        data = os.read(self.fd, 512)
        if data:
            self.clean = True  # its closing byte: it published its own last stop
            return False
        self.done = True
        return not self.clean

    @property
    def died(self) -> bool:
        return self.done and not self.clean


def run(fd: int, wake_fd: int, guard: SilenceGuard, out: Outputs, stopping, is_shutdown, peer=None) -> int:
    """Reads commands from ``fd`` until end of input, a stop signal (``stopping()``, woken through
    ``wake_fd``) or rospy's shutdown; publishes each one, or a stop when ``guard`` says so. With
    ``peer`` (a :class:`Peer`) the node is the standby: it only remembers commands, and publishes a
    stop when the primary dies. Returns the exit status; the caller publishes the final stop."""
    buf = b""
    counts = {"commands": 0, "replaced": 0, "malformed": 0}
    try:
        while not stopping():
            if is_shutdown():
                return EXIT_SHUTDOWN
            deadline = guard.deadline() if peer is None else None  # the standby waits on its peer
            wait = 0.5 if deadline is None else max(0.0, deadline - time.monotonic()) + 1e-4
            watched = [fd, wake_fd] + ([peer.fd] if peer is not None and not peer.done else [])
            readable, _, _ = select.select(watched, [], [], wait)
            now = time.monotonic()
            if peer is None and guard.expired(now):  # before this read: a burst after a stall is tripped
                out.stop()
                _emit(state="tripped", reason="silence", timeout=guard.timeout)
            if wake_fd in readable:
                os.read(wake_fd, 512)
            if peer is not None and peer.fd in readable and peer.read():
                guard.trip()
                out.stop()
                _emit(state="tripped", reason="primary_died")
            if fd not in readable:
                continue
            chunk = os.read(fd, 65536)
            if not chunk:
                _emit(state="input_closed")
                return 0
            *lines, buf = (buf + chunk).split(b"\n")
            for line in lines:
                cmd = parse_command(line)
                if cmd is None:
                    counts["malformed"] += 1
                    guard.trip()
                    if peer is None:
                        out.stop()
                    continue
                speed, steer, erpm, servo, stopped = cmd
                counts["commands"] += 1
                moving = not stopped and (speed != 0.0 or erpm != 0.0)
                if peer is not None:
                    out.remember(steer, servo)  # the standby publishes only stops
                elif guard.command(now, moving):
                    out.publish(0.0 if stopped else speed, steer, 0.0 if stopped else erpm, servo)
                else:
                    counts["replaced"] += 1
                    out.stop()
        return 0
    finally:
        _emit(state="final", trips=guard.trips, published=out.sent, **counts)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="hardware.ros.node", description=__doc__.splitlines()[0])
    p.add_argument("--settings", required=True, help="JSON object (written by the ros adapter)")
    args = p.parse_args(argv)
    # fd 1 belongs to the adapter, for the ready line only; anything else printed to stdout (rospy
    # logs there) goes to stderr, so an unread pipe can never block the node
    control = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)
    try:
        settings = json.loads(args.settings)
        guard = SilenceGuard(float(settings["timeout"]))
        role, peer_fd = settings.get("role", "primary"), settings.get("peer_fd")
        if role not in ("primary", "standby") or (role == "standby" and not isinstance(peer_fd, int)):
            raise ValueError(f"role {role!r} with peer_fd {peer_fd!r}")
    except (ValueError, TypeError, KeyError) as e:
        print(f"ros node: error: bad --settings: {e}", file=sys.stderr)
        return EXIT_SETTINGS
    try:
        # ROS 1 Python exists only under the ROS interpreter: imported here, so that a missing one
        # is one error line
        import rosgraph  # ROS 1: the master check
        import rospy  # ROS 1: the node and its publishers
        from std_msgs.msg import Float64  # ROS 1: the VESC driver's input type

        from hardware.ros import messages  # imports genmsg and genpy, ROS 1 too
    except ImportError as e:
        print(f"ros node: error: ROS 1 Python not found ({e}): {INSTALL_HINT}", file=sys.stderr)
        return EXIT_NO_ROS
    if not rosgraph.is_master_online():
        print(f"ros node: error: no ROS master at {rosgraph.get_master_uri()}: start roscore", file=sys.stderr)
        return EXIT_NO_MASTER
    stamped = messages.classes()[messages.STAMPED]
    if stamped._md5sum != messages.UPSTREAM_MD5[messages.STAMPED]:  # subscribers would refuse it
        print(f"ros node: error: AckermannDriveStamped MD5 {stamped._md5sum} is not upstream's", file=sys.stderr)
        return EXIT_SETTINGS
    rospy.init_node(settings["node_name"], disable_signals=True)
    out = Outputs(rospy, Float64, stamped, settings)
    stop = []
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)  # a signal wakes the select at once
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, lambda *_: stop.append(True))
    control.write(json.dumps({"event": "ready", "pid": os.getpid(), "master": rosgraph.get_master_uri()}) + "\n")
    control.close()
    peer = Peer(peer_fd) if role == "standby" else None
    code = 0
    try:
        code = run(sys.stdin.fileno(), wake_r, guard, out, lambda: bool(stop), rospy.is_shutdown, peer)
    finally:
        if peer is None:
            stopped = not rospy.is_shutdown() and (out.stop() or out.held is None)
            if stopped and out.held is not None:
                time.sleep(FLUSH_S)
            if stopped and peer_fd is not None:
                os.write(peer_fd, b"s")  # the standby need not stop the motor: this node did
        else:
            end = time.monotonic() + PEER_WAIT_S
            while not peer.done and time.monotonic() < end:
                if select.select([peer.fd], [], [], max(0.0, end - time.monotonic()))[0]:
                    peer.read()
            if (peer.died or not peer.done) and not rospy.is_shutdown() and out.stop():
                _emit(state="stopped", reason="primary_died" if peer.died else "primary_silent")
                time.sleep(FLUSH_S)
        rospy.signal_shutdown("pushjax actuator node ends")
    return code


if __name__ == "__main__":
    sys.exit(main())
