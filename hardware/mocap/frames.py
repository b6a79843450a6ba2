"""From a capture system's 3-D world frame to the project's planar poses ``(x m, y m, theta rad)``.

Capture systems report a rigid body's pivot as a position (m) and an orientation quaternion in their
own world frame. That frame is Y-up (OptiTrack Motive's default, and what many VRPN servers send) or
Z-up (Vicon, Qualisys, Motive's "Z up" streaming option, ROS's REP 103). :class:`WorldFrame` names
which world axes become the project's planar x and y, each a signed axis: ``("x", "y")`` for Z-up,
``("x", "-z")`` for Y-up (world x stays x, the floor's other axis points along -z so that the plane's
normal, x cross y, is +y: up). The up axis is that cross product. A config that names both ``up`` and
``axes`` must agree: a mapping whose cross product points down would mirror the world and turn every
left turn into a right one.

Heading: the body's forward axis is the body-frame axis that points along planar x when the body has
the identity orientation (the rigid body was created aligned with the world, as Motive and Vicon do by
default). ``theta`` is the angle, in the floor plane, of that axis after rotation by the quaternion:
``atan2`` of its planar components. For a Z-up frame this is exactly the yaw of a Z-Y-X (yaw, pitch,
roll) decomposition; a tilt of the body changes it only through the projection. A body pitched so far
that its forward axis points within about 6 degrees of vertical has no heading (``nan``).

:class:`BodyOffset` then moves the pivot to the point the controllers expect: ``dyaw`` rad, the
body's heading minus the heading the quaternion gives (non-zero when the rigid body was created with
the body turned), and ``(dx m, dy m)``, that point's place relative to the pivot in the body's own
frame (x forward, y left, after the heading correction). The car's point is its body origin
(:mod:`pushjax.car`: between the axles, 0.158 m ahead of the rear axle); the block's is its centre.

Quaternions are ``(x, y, z, w)`` here, as NatNet and ROS send them. Standard library only.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence

from hardware.confio import ConfigError, in_range, require

AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}
# {"up": U}: the planar axes of the usual conventions
UP_PRESETS = {"z": ("x", "y"), "y": ("x", "-z")}
MIN_PLANAR_NORM = 0.1  # |forward axis projected on the floor| below this: no heading (about 84 deg of pitch)
QUAT_NORM_TOLERANCE = 0.1  # |q| outside 1 +- this is not an orientation (a decoding error, or zeros)


def _signed_axis(path: str, name) -> tuple[float, float, float]:
    ok = isinstance(name, str) and name.lstrip("+-") in AXES and len(name) - len(name.lstrip("+-")) <= 1
    require(ok, path, f"{name!r} is not a signed world axis; expected one of x, y, z, -x, -y, -z")
    v = AXES[name.lstrip("+-")]
    return tuple(-c for c in v) if name.startswith("-") else v


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def quat_rotate(q: Sequence[float], v: Sequence[float]) -> tuple[float, float, float]:
    """``v`` rotated by the unit quaternion ``q = (x, y, z, w)``."""
    qx, qy, qz, qw = q
    # v' = v + 2 w (u x v) + 2 u x (u x v), with u the vector part
    u = (qx, qy, qz)
    t = _cross(u, v)
    t = (2.0 * t[0], 2.0 * t[1], 2.0 * t[2])
    c = _cross(u, t)
    return (v[0] + qw * t[0] + c[0], v[1] + qw * t[1] + c[1], v[2] + qw * t[2] + c[2])


def normalized_quat(q: Sequence[float]) -> tuple[float, float, float, float] | None:
    """``q`` scaled to unit length; None when it is not finite or its norm is far from 1."""
    if len(q) != 4 or not all(math.isfinite(c) for c in q):
        return None
    n = math.sqrt(sum(c * c for c in q))
    if abs(n - 1.0) > QUAT_NORM_TOLERANCE:
        return None
    return tuple(c / n for c in q)


@dataclasses.dataclass(frozen=True)
class WorldFrame:
    """Which signed world axes are the planar x and y (see the module docstring); ``up`` is their
    cross product."""

    axes: tuple[str, str] = ("x", "y")

    def __post_init__(self):
        self.check()

    def check(self, path: str = "frame") -> None:
        require(
            isinstance(self.axes, (tuple, list)) and len(self.axes) == 2, f"{path}.axes", "expected two signed axes"
        )
        ax = _signed_axis(f"{path}.axes[0]", self.axes[0])
        ay = _signed_axis(f"{path}.axes[1]", self.axes[1])
        require(abs(_dot(ax, ay)) < 0.5, f"{path}.axes", f"{list(self.axes)} names one world axis twice")

    @property
    def x_axis(self) -> tuple[float, float, float]:
        return _signed_axis("frame.axes[0]", self.axes[0])

    @property
    def y_axis(self) -> tuple[float, float, float]:
        return _signed_axis("frame.axes[1]", self.axes[1])

    @property
    def up(self) -> tuple[float, float, float]:
        """The world's up direction, as this mapping has it (x cross y)."""
        return _cross(self.x_axis, self.y_axis)

    def planar(self, position: Sequence[float], quat: Sequence[float]) -> tuple[float, float, float]:
        """``(x m, y m, theta rad)`` of a pivot at ``position`` (m, world) with orientation ``quat``
        ``(x, y, z, w)`` (unit length); theta is ``nan`` when the body's forward axis is near vertical."""
        ax, ay = self.x_axis, self.y_axis
        forward = quat_rotate(quat, ax)  # the body axis along planar x at the identity orientation
        fx, fy = _dot(forward, ax), _dot(forward, ay)
        theta = math.atan2(fy, fx) if math.hypot(fx, fy) >= MIN_PLANAR_NORM else math.nan
        return _dot(position, ax), _dot(position, ay), theta


def world_frame(spec: Mapping | None, path: str = "source.frame") -> WorldFrame:
    """A :class:`WorldFrame` from a config mapping: ``{"up": "z"}`` or ``{"up": "y"}`` (the presets
    of :data:`UP_PRESETS`), ``{"axes": ["x", "-z"]}``, or both (``{"up": "y", "axes": ["z", "x"]}``,
    which must agree); None or ``{}`` is Z-up."""
    require(spec is None or isinstance(spec, Mapping), path, f"expected an object, got {spec!r}")
    spec = dict(spec or {})
    unknown = sorted(set(spec) - {"up", "axes"})
    require(not unknown, f"{path}.{unknown[0] if unknown else ''}", "unknown field; expected up or axes")
    up = spec.get("up")
    require(up is None or up in UP_PRESETS, f"{path}.up", f"{up!r} is not one of {', '.join(UP_PRESETS)}")
    axes = spec.get("axes", UP_PRESETS[up or "z"])
    require(isinstance(axes, (list, tuple)) and len(axes) == 2, f"{path}.axes", f"expected two axes, got {axes!r}")
    try:
        frame = WorldFrame(tuple(axes))
    except ConfigError as e:  # renamed from "frame." to the config path
        raise ConfigError(str(e).replace("frame.", f"{path}.", 1)) from None
    if up is not None:
        require(
            frame.up == AXES[up],
            f"{path}.axes",
            f"{list(axes)} puts up along {_axis_name(frame.up)}, not {up}: the floor would be seen from below",
        )
    return frame


def _axis_name(v) -> str:
    for name, a in AXES.items():
        if tuple(v) == a:
            return name
        if tuple(-c for c in v) == a:
            return "-" + name
    return str(v)


def wrap_angle(a: float) -> float:
    """``a`` wrapped to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclasses.dataclass(frozen=True)
class BodyOffset:
    """From the rigid body's pivot to the body's reference point: ``dyaw`` (rad, the body's heading
    minus the pivot's) and ``dx``, ``dy`` (m, the point relative to the pivot in the body's frame after
    that correction: x forward, y left)."""

    dx: float = 0.0
    dy: float = 0.0
    dyaw: float = 0.0

    def check(self, path: str = "offset") -> None:
        in_range(f"{path}[0]", self.dx, -10.0, 10.0)
        in_range(f"{path}[1]", self.dy, -10.0, 10.0)
        in_range(f"{path}[2]", self.dyaw, -math.pi, math.pi)

    def apply(self, pose: Sequence[float]) -> tuple[float, float, float]:
        """The reference point's pose for the pivot pose ``(x, y, theta)``."""
        x, y, th = pose
        th = wrap_angle(th + self.dyaw)
        c, s = math.cos(th), math.sin(th)
        return x + c * self.dx - s * self.dy, y + s * self.dx + c * self.dy, th


def body_offset(value, path: str) -> BodyOffset:
    """A :class:`BodyOffset` from ``[dx, dy, dyaw]`` (missing: zeros)."""
    if value is None:
        return BodyOffset()
    require(
        isinstance(value, (list, tuple)) and len(value) == 3, path, f"expected [dx m, dy m, dyaw rad], got {value!r}"
    )
    offset = BodyOffset(*value)
    offset.check(path)
    return BodyOffset(*(float(v) for v in value))
