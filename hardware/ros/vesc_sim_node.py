"""The ROS 1 side of the simulated VESC: the VESC driver's command topics in, one JSON line each out.

Started by :class:`hardware.sim_vesc.SimVesc` (in the simulator process) under the ROS interpreter,
with its settings as one JSON argument (``--settings``: ``node_name``, ``speed_topic``,
``servo_topic``). It subscribes where the MuSHR ``vesc`` driver listens, ``std_msgs/Float64`` ERPM
on ``speed_topic`` (``.../commands/motor/speed``) and servo position on ``servo_topic``
(``.../commands/servo/position``), the topics the car's ``ros`` adapter publishes, and writes for
every message one line to stdout::

    {"k": "erpm" or "servo", "v": value, "r": receive time s (wall clock), "lost": lines dropped so far}

The first line is ``{"event": "ready", ...}`` once both subscribers exist. Like the driver it has
no command timeout: the simulator keeps the last values until new ones come (the actuator node's
silence stop is what protects a real motor). It leaves when its stdin closes (the simulator ended,
however it ended), on SIGTERM, SIGINT or SIGHUP, or when rospy shuts it down; everything else it or
rospy prints goes to stderr.

Standard library and ROS packages only, in Python 3.8 syntax (Noetic's Python).
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import sys
import time

from hardware.ros.pose_node import LineWriter

EXIT_SETTINGS = 2
EXIT_NO_ROS = 3
EXIT_NO_MASTER = 4
EXIT_SHUTDOWN = 5
INSTALL_HINT = "apt-get install ros-core python3-rospy python3-std-msgs (Debian), or source /opt/ros/noetic/setup.bash"


def on_value(writer: LineWriter, kind: str):
    def callback(msg) -> None:
        writer.write({"k": kind, "v": msg.data, "r": time.time()})

    return callback


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="hardware.ros.vesc_sim_node", description=__doc__.splitlines()[0])
    p.add_argument("--settings", required=True, help="JSON object (written by hardware.sim_vesc)")
    args = p.parse_args(argv)
    control = os.dup(1)  # fd 1 belongs to the simulator, for the lines only; rospy's prints go to stderr
    os.dup2(2, 1)
    try:
        settings = json.loads(args.settings)
        topics = (("erpm", str(settings["speed_topic"])), ("servo", str(settings["servo_topic"])))
        name = str(settings["node_name"])
    except (ValueError, TypeError, KeyError) as e:
        print(f"vesc sim node: error: bad --settings: {e}", file=sys.stderr)
        return EXIT_SETTINGS
    try:
        import rosgraph  # ROS 1: the master check
        import rospy  # ROS 1: the node and its subscribers
        from std_msgs.msg import Float64  # ROS 1: the vesc driver's input type
    except ImportError as e:
        print(f"vesc sim node: error: ROS 1 Python not found ({e}): {INSTALL_HINT}", file=sys.stderr)
        return EXIT_NO_ROS
    if not rosgraph.is_master_online():
        print(f"vesc sim node: error: no ROS master at {rosgraph.get_master_uri()}: start roscore", file=sys.stderr)
        return EXIT_NO_MASTER
    rospy.init_node(name, disable_signals=True)
    writer = LineWriter(control)
    with writer._lock:  # the ready line goes first, whole, before any callback writes
        subs = [
            rospy.Subscriber(topic, Float64, on_value(writer, kind), queue_size=100, tcp_nodelay=True)
            for kind, topic in topics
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
                break  # the simulator closed our input: it is gone or done
    finally:
        for s in subs:
            s.unregister()
        rospy.signal_shutdown("pushjax simulated VESC node ends")
        final = {"event": "vesc_sim_node", "state": "final", "written": writer.written, "lost": writer.lost}
        print(json.dumps(final), file=sys.stderr, flush=True)
    return code


if __name__ == "__main__":
    sys.exit(main())
