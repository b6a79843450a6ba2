"""ackermann_msgs/AckermannDrive(Stamped) for rospy, built at run time from the ``.msg`` files here.

Debian packages ROS 1 but not ``ackermann_msgs``; the MuSHR mux takes ``AckermannDriveStamped``. A
ROS 1 connection is accepted when the type name and the MD5 sum agree, and genmsg computes that sum
from the field types and names only (comments and spacing do not count), so ``msg/`` holds the
upstream fields with comments of our own. genpy then generates the classes, as rosbag does for types
it has no package for. The header type is the installed ``std_msgs/Header``.

Runs under the ROS interpreter (genmsg, genpy and std_msgs from ``python3-genpy`` /
``python3-std-msgs`` or ``/opt/ros/noetic``), in Python 3.8 syntax.
"""

from __future__ import annotations

import os
from functools import lru_cache

import genmsg
import genmsg.gentools
import genmsg.msg_loader
import genpy.dynamic
from std_msgs.msg import Header

DRIVE = "ackermann_msgs/AckermannDrive"
STAMPED = "ackermann_msgs/AckermannDriveStamped"
HEADER = "std_msgs/Header"
# The sums rospy nodes built against the upstream package send and expect (ackermann_msgs 1.0.2).
UPSTREAM_MD5 = {DRIVE: "3512e91b48d69674a0e86fadf1ea8231", STAMPED: "1fd5d7f58889cefd44d29f6653240d0c"}
MSG_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "msg")


def definition(full_name: str) -> str:
    """The ``.msg`` text of ``full_name`` (``ackermann_msgs/...``) from ``msg/``."""
    with open(os.path.join(MSG_DIR, full_name.split("/")[1] + ".msg")) as f:
        return f.read()


def context(texts: dict | None = None) -> genmsg.MsgContext:
    """A genmsg context with the header and both messages registered, their dependencies set;
    ``texts`` ({full name: .msg text}) replaces the shipped definitions (tests compare variants)."""
    texts = texts or {name: definition(name) for name in (DRIVE, STAMPED)}
    ctx = genmsg.MsgContext.create_default()
    deps = {HEADER: [], DRIVE: [], STAMPED: [HEADER, DRIVE]}
    sources = {HEADER: Header._full_text, DRIVE: texts[DRIVE], STAMPED: texts[STAMPED]}
    for name in (HEADER, DRIVE, STAMPED):  # dependencies first: a spec resolves its field types on load
        ctx.register(name, genmsg.msg_loader.load_msg_from_string(ctx, sources[name], name))
        ctx.set_depends(name, deps[name])
    return ctx


def md5sums(texts: dict | None = None) -> dict:
    """{full name: MD5 sum} of both messages, computed by genmsg as catkin's build does."""
    ctx = context(texts)
    return {name: genmsg.gentools.compute_md5(ctx, ctx.get_registered(name)) for name in (DRIVE, STAMPED)}


@lru_cache(maxsize=None)
def classes() -> dict:
    """{full name: genpy message class} for both messages (generated once per process)."""
    ctx = context()
    full_text = genmsg.gentools.compute_full_text(ctx, ctx.get_registered(STAMPED))
    generated = genpy.dynamic.generate_dynamic(STAMPED, full_text)
    return {name: generated[name] for name in (DRIVE, STAMPED)}
