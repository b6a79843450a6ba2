"""Pose sources of the control loop: the UDP motion-capture stream, or an in-process simulator (the
motion-capture systems' sources are in :mod:`hardware.mocap`).

``read(wall_now)`` returns the newest :class:`PoseSample` or ``None`` when none is fresh.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import Counter
from collections.abc import Sequence

from hardware import protocol, udp
from hardware.confio import in_range, require_key_off_loopback
from hardware.keys import check_key_bytes
from hardware.limits import finite
from hardware.mocap.filter import ROLES, BodyTracker, filter_config
from hardware.mujoco_sim import MujocoSim


@dataclasses.dataclass(frozen=True)
class PoseSample:
    """``t``: capture time, s (wall clock); ``car`` / ``block``: (x m, y m, theta rad)."""

    t: float
    car: tuple[float, float, float]
    block: tuple[float, float, float]


class MocapSource:
    """Listens for pose packets on a UDP socket (``bind:port`` or inherited ``fd``). A packet is kept
    when it authenticates (with ``key``), its sequence number is newer than the last kept, and its
    values are finite; each of its two poses then passes the jump filter every motion-capture source
    shares (``filter``, :mod:`hardware.mocap.filter`), and ``read`` returns the last accepted car and
    block while both are at most ``max_age`` s old (in (0, 10]: a frozen pose must go stale). Like the
    car, it refuses a non-loopback ``bind`` without a key unless ``allow_unauthenticated``: anyone on
    the network could otherwise steer the loop with fake poses. Its statistics (``log_fields``,
    ``summary``) are those of the other sources: gaps in sequence numbers count as dropped, and the
    latency is the time the loop reads a packet minus the packet's time (so it includes the wait in
    the socket until the cycle reads it, and the two clocks' offset)."""

    def __init__(
        self,
        bind: str = udp.LOOPBACK,
        port: int = 47040,
        fd: int | None = None,
        key: bytes | None = None,
        max_age: float = 0.1,
        allow_unauthenticated: bool = False,
        filter: dict | None = None,  # the config field's name: shadows the builtin here only
        stats_window: float = 1.0,
    ):
        in_range("source.max_age", max_age, 0.0, 10.0, lo_open=True)
        in_range("source.stats_window", stats_window, 0.0, 60.0, lo_open=True)
        self.tracker = BodyTracker(filter_config(filter), stats_window)
        check_key_bytes(key)
        if fd is None:
            require_key_off_loopback("source.bind", bind, key is not None, allow_unauthenticated)
            udp.check_port("source.port", port)
        self.sock = udp.bind_udp(bind, port, fd)
        if fd is not None:  # an inherited socket (systemd listens on every address by default)
            try:
                require_key_off_loopback(
                    "source.fd", self.sock.getsockname()[0], key is not None, allow_unauthenticated
                )
            except BaseException:
                self.sock.close()
                raise
        self.port = self.sock.getsockname()[1]
        self._key = key
        self.max_age = max_age
        self._last_seq = -1
        self.counts: Counter = Counter()

    def read(self, wall_now: float) -> PoseSample | None:
        mono, now = time.monotonic(), time.time()
        stats = self.tracker.stats
        for data in udp.drain(self.sock):
            d = protocol.decode_pose(data, self._key)
            if not d.ok:
                self.counts[d.reason] += 1
                continue
            p = d.packet
            if p.seq <= self._last_seq:
                self.counts["old_seq"] += 1
                continue
            if not finite(p.time, *p.car, *p.block):
                self.counts["non_finite"] += 1
                for role in ROLES:
                    stats[role].count("received")
                    stats[role].count("invalid")
                continue
            if self._last_seq >= 0:
                for role in ROLES:
                    stats[role].count("dropped", max(0, p.seq - self._last_seq - 1))
            self._last_seq = p.seq
            self.counts["ok"] += 1
            for role, pose in (("car", p.car), ("block", p.block)):
                stats[role].count("received")
                self.tracker.offer(role, p.time, pose, mono, now - p.time)
        fresh = self.tracker.fresh(wall_now, self.max_age)
        return None if fresh is None else PoseSample(*fresh)

    def log_fields(self) -> dict:
        """The cycle log's source columns (:meth:`hardware.mocap.filter.BodyTracker.log_fields`)."""
        return self.tracker.log_fields(time.monotonic())

    def summary(self) -> dict:
        """Per body: counts, rate and latency; and the packet counts (``ok``, rejection reasons)."""
        return {"kind": "mocap", **self.tracker.per_body(time.monotonic()), "packets": dict(self.counts)}

    def close(self) -> None:
        self.sock.close()


class SimSource:
    """An in-process CPU MuJoCo scene stepped in lockstep with the loop (a dry run without the car
    process): commands go straight to the simulator, which advances ``period`` s per cycle."""

    def __init__(self, mjcf: str, car_pose: Sequence[float] | None = None, block_pose: Sequence[float] | None = None):
        self.sim = MujocoSim(mjcf, car_pose, block_pose)

    def read(self, wall_now: float) -> PoseSample | None:
        car, block = self.sim.poses()
        return PoseSample(wall_now, car, block)

    def advance(self, period: float) -> None:
        self.sim.step(max(1, int(round(period / self.sim.timestep))))

    def close(self) -> None:
        pass


class SimSink:
    """Command sink of :class:`SimSource`: applies (speed, steer) to the in-process simulator."""

    def __init__(self, source: SimSource):
        self.source = source

    def send(self, speed: float, steer: float) -> None:
        self.source.sim.set_command(speed, steer)

    def stop(self) -> None:
        self.source.sim.set_command(0.0, self.source.sim.steer)

    def close(self) -> None:
        pass


def wait_for_pose(source, timeout: float, poll: float = 0.005, running=lambda: True) -> PoseSample | None:
    """Polls ``source`` until a fresh pose arrives, ``timeout`` s pass, or ``running()`` turns false
    (a signal asked the program to stop)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end and running():
        p = source.read(time.time())
        if p is not None:
            return p
        time.sleep(poll)
    return None


def finite_pose(p: PoseSample) -> bool:
    return all(math.isfinite(v) for v in (*p.car, *p.block))
