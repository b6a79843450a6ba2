"""The base of the motion-capture sources: bodies, conversion, filtering, freshness and statistics.

A source's transport (NatNet datagrams, a ROS node's lines, the ``motioncapture`` package) turns what
arrives into :class:`RawSample` objects, one per rigid body and frame, and hands them to
:meth:`RigidBodySource.ingest`, which

1. counts the sample for its body and refuses it as ``invalid`` when the system says tracking is lost,
   or a value is not finite, or the quaternion is not a rotation;
2. converts it with the source's :class:`hardware.mocap.frames.WorldFrame` and the body's
   :class:`hardware.mocap.frames.BodyOffset` to the project's ``(x m, y m, theta rad)``;
3. offers it to the body's :class:`hardware.mocap.filter.JumpFilter`, and keeps it when accepted.

:meth:`RigidBodySource.read` (the control loop's call, each cycle) polls the transport and returns a
:class:`hardware.poses.PoseSample` only while both the car's and the block's last accepted samples were
captured at most ``max_age`` s ago (a sample "from the future" by more than ``max_age`` counts as stale
too: a clock is off); otherwise None, and the loop commands speed 0. The sample's time is the older of
the two capture times. :meth:`RigidBodySource.log_fields` gives the cycle log's source columns.

Bodies (``source.bodies``)::

    {"car":   {"name": "mushr", "id": null, "offset": [0.158, 0.0, 0.0]},
     "block": {"name": "block", "id": 2}}

``name``: the rigid body's name in the capture system (the default is the role, ``car`` or
``block``); ``id``: its numeric ID where the protocol streams IDs (NatNet; given, it wins over the
name's lookup); ``offset``: ``[dx m, dy m, dyaw rad]``, pivot to reference point
(:class:`hardware.mocap.frames.BodyOffset`); a ROS source may also name the ``topic``.

Standard library only.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping, Sequence

from hardware.confio import in_range, require
from hardware.mocap.filter import ROLES, BodyTracker, FilterConfig, filter_config
from hardware.mocap.frames import BodyOffset, WorldFrame, body_offset, normalized_quat, world_frame
from hardware.poses import PoseSample


@dataclasses.dataclass(frozen=True)
class Body:
    """One tracked rigid body: its ``role`` (``car`` or ``block``), ``name`` and ``id`` in the
    capture system, ``offset`` pivot to reference point, and ``topic`` (ROS only)."""

    role: str
    name: str
    id: int | None = None
    offset: BodyOffset = BodyOffset()
    topic: str | None = None


def bodies_config(spec: Mapping | None, path: str = "source.bodies", extra: Sequence[str] = ()) -> dict[str, Body]:
    """``{"car": Body, "block": Body}`` from the config mapping (see the module docstring); ``extra``:
    further per-body fields a source accepts (``topic``)."""
    require(spec is None or isinstance(spec, Mapping), path, f"expected an object, got {spec!r}")
    spec = dict(spec or {})
    unknown = sorted(set(spec) - set(ROLES))
    require(not unknown, f"{path}.{unknown[0] if unknown else ''}", f"unknown body; expected {' and '.join(ROLES)}")
    fields = ("name", "id", "offset", *extra)
    out = {}
    for role in ROLES:
        b = spec.get(role) or {}
        require(isinstance(b, Mapping), f"{path}.{role}", f"expected an object, got {b!r}")
        bad = sorted(set(b) - set(fields))
        require(
            not bad, f"{path}.{role}.{bad[0] if bad else ''}", f"unknown field; expected one of {', '.join(fields)}"
        )
        name = b.get("name", role)
        require(isinstance(name, str) and name.strip() != "", f"{path}.{role}.name", f"expected a name, got {name!r}")
        rid = b.get("id")
        require(
            rid is None or (isinstance(rid, int) and not isinstance(rid, bool) and 0 <= rid < 2**31),
            f"{path}.{role}.id",
            f"expected a rigid-body ID (an integer >= 0) or null, got {rid!r}",
        )
        topic = b.get("topic")
        require(topic is None or isinstance(topic, str), f"{path}.{role}.topic", f"expected a string, got {topic!r}")
        out[role] = Body(role, name, rid, body_offset(b.get("offset"), f"{path}.{role}.offset"), topic)
    car, block = out["car"], out["block"]
    require(
        car.name != block.name or (car.id is not None and block.id is not None),
        f"{path}.block.name",
        f"car and block are both {car.name!r} (give each an id, or a name of its own)",
    )
    require(car.id is None or car.id != block.id, f"{path}.block.id", "car and block share one ID")
    return out


@dataclasses.dataclass(frozen=True)
class RawSample:
    """One body in one frame, as the transport received it. ``t_capture``: wall s when the system
    captured it (None where the protocol says nothing: the receive time stands in, latency unknown);
    ``t_receive``: wall s it arrived; ``position`` m and ``quat`` ``(x, y, z, w)`` in the system's world
    frame; ``valid``: the system's tracking flag."""

    role: str
    t_capture: float | None
    t_receive: float
    position: tuple[float, float, float]
    quat: tuple[float, float, float, float]
    valid: bool = True


class RigidBodySource:
    """The shared part of every motion-capture source (see the module docstring). Subclasses
    implement ``_poll()`` (drain the transport into :meth:`ingest`) and ``close()``."""

    kind = "mocap"

    def __init__(
        self,
        bodies: Mapping[str, Body],
        frame: WorldFrame = WorldFrame(),
        filter_cfg: FilterConfig = FilterConfig(),
        max_age: float = 0.1,
        stats_window: float = 1.0,
    ):
        in_range("source.max_age", max_age, 0.0, 10.0, lo_open=True)
        in_range("source.stats_window", stats_window, 0.0, 60.0, lo_open=True)
        self.bodies = dict(bodies)
        self.frame = frame
        self.max_age = max_age
        self.tracker = BodyTracker(filter_cfg, stats_window)
        self.stats = self.tracker.stats
        self.port = None  # what the loop's ready line reports (NatNet: the data port)

    # -- what transports call -------------------------------------------------------------------
    def ingest(self, s: RawSample, mono: float | None = None) -> str:
        """Checks, converts and filters one sample; returns what became of it (``accepted``,
        ``reacquired``, ``rejected``, ``old`` or ``invalid``)."""
        mono = time.monotonic() if mono is None else mono
        stats = self.stats[s.role]
        stats.count("received")
        quat = normalized_quat(s.quat)
        t = s.t_receive if s.t_capture is None else s.t_capture
        if not s.valid or quat is None or not all(math.isfinite(v) for v in (*s.position, t, s.t_receive)):
            stats.count("invalid")
            return "invalid"
        pivot = self.frame.planar(s.position, quat)
        if not math.isfinite(pivot[2]):
            stats.count("invalid")
            return "invalid"
        pose = self.bodies[s.role].offset.apply(pivot)
        latency = None if s.t_capture is None else s.t_receive - s.t_capture
        return self.tracker.offer(s.role, t, pose, mono, latency)

    def dropped(self, role: str, n: int) -> None:
        """The transport knows it lost ``n`` samples of ``role``."""
        if n > 0:
            self.stats[role].count("dropped", n)

    def _poll(self) -> None:
        raise NotImplementedError

    # -- what the control loop calls ------------------------------------------------------------
    def read(self, wall_now: float) -> PoseSample | None:
        self._poll()
        fresh = self.tracker.fresh(wall_now, self.max_age)
        return None if fresh is None else PoseSample(*fresh)

    def log_fields(self, mono: float | None = None) -> dict:
        """The cycle log's source columns (:meth:`hardware.mocap.filter.BodyTracker.log_fields`)."""
        return self.tracker.log_fields(time.monotonic() if mono is None else mono)

    def summary(self, mono: float | None = None) -> dict:
        """Per body: its name, counts, rate (Hz) and latency (s) now; for the loop's ``final`` line."""
        per_body = self.tracker.per_body(time.monotonic() if mono is None else mono)
        return {"kind": self.kind, **{r: {"name": self.bodies[r].name, **v} for r, v in per_body.items()}}

    def close(self) -> None:
        pass


def common_options(spec: Mapping, extra_body_fields: Sequence[str] = ()) -> dict:
    """The keyword arguments of :class:`RigidBodySource` from a ``source`` config mapping (its
    ``bodies``, ``frame``, ``filter``, ``max_age`` and ``stats_window``); the caller has checked that
    no other field is there."""
    return {
        "bodies": bodies_config(spec.get("bodies"), extra=extra_body_fields),
        "frame": world_frame(spec.get("frame")),
        "filter_cfg": filter_config(spec.get("filter")),
        "max_age": spec.get("max_age", 0.1),
        "stats_window": spec.get("stats_window", 1.0),
    }


COMMON_FIELDS = ("bodies", "frame", "filter", "max_age", "stats_window")
