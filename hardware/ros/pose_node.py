"""The ROS 1 pose node: ``geometry_msgs/PoseStamped`` topics in, one JSON line per message out.

Started by the control loop's ``ros`` pose source (:mod:`hardware.mocap.ros`) under the ROS
interpreter, with its settings as one JSON argument (``--settings``: ``node_name``, ``topics`` as
``[[role, topic], ...]``, ``queue_size``). It subscribes to each topic (``vrpn_client_ros`` publishes
``/vrpn_client_node/<body>/pose``) and writes, for every message, one line to stdout::

    {"b": role, "s": header stamp s, "n": header seq, "p": [x, y, z], "o": [x, y, z, w],
     "r": receive time s (wall clock), "lost": lines it could not write so far}

The first line is ``{"event": "ready", ...}`` once the subscribers exist. Stdout is non-blocking: a
source that stops reading makes the node drop lines (``lost`` counts them) rather than stall rospy's
threads. The node leaves when its stdin closes (the control loop ended, however it ended), on SIGTERM,
SIGINT or SIGHUP, or when rospy shuts it down. Everything else it or rospy prints goes to stderr.

Standard library and ROS packages only, in Python 3.8 syntax (Noetic's Python).
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import sys
import threading
import time

EXIT_SETTINGS = 2
EXIT_NO_ROS = 3
EXIT_NO_MASTER = 4
EXIT_SHUTDOWN = 5
INSTALL_HINT = (
    "apt-get install ros-core python3-rospy python3-genpy python3-geometry-msgs (Debian), "
    "or source /opt/ros/noetic/setup.bash"
)


class LineWriter:
    """Writes whole lines to a non-blocking fd from rospy's callback threads; counts those it drops."""

    def __init__(self, fd: int):
        self.fd, self.lost, self.written = fd, 0, 0
        self._lock = threading.Lock()

    def write(self, row: dict) -> None:
        with self._lock:
            row["lost"] = self.lost
            data = (json.dumps(row, separators=(",", ":")) + "\n").encode()
            try:
                n = os.write(self.fd, data)  # under PIPE_BUF: whole or not at all
            except BlockingIOError:
                self.lost += 1
                return
            except BrokenPipeError:  # the source is gone; stdin's end follows
                self.lost += 1
                return
            if n == len(data):
                self.written += 1
            else:  # cannot happen for a pipe below PIPE_BUF; counted, never half a line twice
                self.lost += 1


def on_pose(writer: LineWriter, role: str):
    def callback(msg) -> None:
        p, o, h = msg.pose.position, msg.pose.orientation, msg.header
        writer.write(
            {
                "b": role,
                "s": h.stamp.to_sec(),
                "n": h.seq,
                "p": [p.x, p.y, p.z],
                "o": [o.x, o.y, o.z, o.w],
                "r": time.time(),
            }
        )

    return callback


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="hardware.ros.pose_node", description=__doc__.splitlines()[0])
    p.add_argument("--settings", required=True, help="JSON object (written by the ros pose source)")
    args = p.parse_args(argv)
    control = os.dup(1)  # fd 1 belongs to the source, for the lines only; rospy's prints go to stderr
    os.dup2(2, 1)
    try:
        settings = json.loads(args.settings)
        topics = [(str(role), str(topic)) for role, topic in settings["topics"]]
        queue = int(settings.get("queue_size", 10))
        name = str(settings["node_name"])
    except (ValueError, TypeError, KeyError) as e:
        print(f"ros pose node: error: bad --settings: {e}", file=sys.stderr)
        return EXIT_SETTINGS
    try:
        import rosgraph  # ROS 1: the master check
        import rospy  # ROS 1: the node and its subscribers
        from geometry_msgs.msg import PoseStamped  # ROS 1: vrpn_client_ros's message
    except ImportError as e:
        print(f"ros pose node: error: ROS 1 Python not found ({e}): {INSTALL_HINT}", file=sys.stderr)
        return EXIT_NO_ROS
    if not rosgraph.is_master_online():
        print(f"ros pose node: error: no ROS master at {rosgraph.get_master_uri()}: start roscore", file=sys.stderr)
        return EXIT_NO_MASTER
    rospy.init_node(name, disable_signals=True)
    writer = LineWriter(control)
    with writer._lock:  # the ready line goes first, whole, before any callback writes
        subs = [
            rospy.Subscriber(topic, PoseStamped, on_pose(writer, role), queue_size=queue, tcp_nodelay=True)
            for role, topic in topics
        ]
        ready = {"event": "ready", "pid": os.getpid(), "master": rosgraph.get_master_uri(), "topics": topics}
        os.write(control, (json.dumps(ready) + "\n").encode())
        os.set_blocking(control, False)
    stop = []
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, lambda *_: stop.append(True))
    code = 0
    stdin = sys.stdin.fileno()
    try:
        while not stop:
            if rospy.is_shutdown():
                code = EXIT_SHUTDOWN
                break
            readable, _, _ = select.select([stdin, wake_r], [], [], 0.5)
            if wake_r in readable:
                os.read(wake_r, 512)
            if stdin in readable and not os.read(stdin, 4096):
                break  # the source closed our input: it is gone or done
    finally:
        for s in subs:
            s.unregister()
        rospy.signal_shutdown("pushjax pose node ends")
        final = {"event": "ros_pose_node", "state": "final", "written": writer.written, "lost": writer.lost}
        print(json.dumps(final), file=sys.stderr, flush=True)
    return code


if __name__ == "__main__":
    sys.exit(main())
