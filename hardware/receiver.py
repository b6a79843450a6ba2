"""The car-side command receiver: checks, clamping, slew limiting and the latching watchdog.

Pure logic with injected clocks (no sockets), so tests can drive it deterministically.

Per packet (:meth:`Receiver.handle`), in this order:

1. decode + authenticate (HMAC-SHA256 when a key is set),
2. sequence: a number not above the last accepted one (duplicate or older) is rejected,
3. freshness: ``wall_now - send_time`` must be finite, at most ``max_age`` s, and not more than
   ``max_future`` s negative (clock skew allowance),
4. finite speed and steer.

An accepted packet sets the target (clamped to the limits) and feeds the watchdog; a rejected one
changes nothing. The watchdog judges the command's age, not its arrival: an accepted command expires
``timeout`` s after it was *sent* (its age at arrival is subtracted).

Per output tick (:meth:`Receiver.tick`): when armed and the watchdog has expired, the receiver trips:
it outputs a stop and stays stopped (latched) until re-armed: locally by :meth:`rearm`, or by a new
sender session, i.e. an accepted ``FLAG_STOP`` packet (which disarms) followed by one carrying
``FLAG_ARM``. ``FLAG_ARM`` alone does not lift a trip, so a sender that stalls while it still sends
its arming packets cannot re-arm the car it just tripped. Otherwise the output moves toward the
target under the slew limits (``max_accel`` m/s^2, ``max_steer_rate`` rad/s). A stop (disarmed,
tripped, or ``FLAG_STOP``) sets the speed to 0 at once, without slew (braking is the motor
controller's job), and holds the steering.

States: ``disarmed`` (start, or after a stop packet), ``armed``, ``tripped`` (watchdog latched).
``FLAG_ARM`` arms from ``disarmed`` only. Re-arming never bypasses the checks: it takes an accepted
packet (with ``FLAG_ARM`` while disarmed, or any accepted packet after a local :meth:`Receiver.rearm`).
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter

from hardware import protocol
from hardware.confio import in_range, require
from hardware.keys import check_key_bytes
from hardware.limits import Limits, clamp, finite, slew

DISARMED, ARMED, TRIPPED = "disarmed", "armed", "tripped"
REJECT_REASONS = protocol.REASONS[1:] + ("old_seq", "stale", "future", "non_finite")


@dataclasses.dataclass(frozen=True)
class ReceiverConfig:
    """``timeout`` s: watchdog on the age of the last accepted command (MuSHR mux: 0.2);
    ``max_age`` s: oldest accepted packet, below ``timeout`` (an older one would expire on arrival);
    ``max_future`` s: how far a send time may lie ahead of the receiver's clock (clock skew), with
    ``max_age + max_future < timeout``: a command drives the car at most ``timeout + max_future`` s
    after its send time."""

    timeout: float = 0.2
    max_age: float = 0.1
    max_future: float = 0.05
    limits: Limits = dataclasses.field(default_factory=Limits)

    def check(self, path: str = "") -> None:
        in_range(f"{path}timeout", self.timeout, 0.0, 10.0, lo_open=True)
        in_range(f"{path}max_age", self.max_age, 0.0, 10.0, lo_open=True)
        in_range(f"{path}max_future", self.max_future, 0.0, 10.0)
        require(
            self.max_age < self.timeout,
            f"{path}max_age",
            f"{self.max_age!r} s must be below timeout={self.timeout!r} s: an accepted packet that "
            f"old would already have expired",
        )
        # A send time up to max_future ahead counts as age 0, so a command may drive the car for up
        # to timeout + max_future s after it was sent: keep the skew allowance inside the timeout.
        require(
            self.max_age + self.max_future < self.timeout,
            f"{path}max_future",
            f"{self.max_future!r} s plus max_age={self.max_age!r} s must be below timeout={self.timeout!r} s",
        )
        self.limits.check(f"{path}limits.")


@dataclasses.dataclass(frozen=True)
class Output:
    """What the adapter applies: ``speed`` m/s, ``steer`` rad; ``stopped``: a forced stop."""

    speed: float
    steer: float
    stopped: bool


@dataclasses.dataclass(frozen=True)
class Verdict:
    """Outcome of one packet: ``accepted`` and the reason (``"ok"`` or one of REJECT_REASONS)."""

    accepted: bool
    reason: str
    command: protocol.Command | None = None


class Receiver:
    """State machine of the car side. Times: ``mono`` s of a monotonic clock (watchdog, slew);
    ``wall`` s of the wall clock, comparable with the sender's ``send_time`` (freshness)."""

    def __init__(self, config: ReceiverConfig = ReceiverConfig(), key: bytes | None = None):
        config.check()  # also when built in Python, not from JSON: a NaN timeout would never trip
        check_key_bytes(key)  # also here: code building a Receiver need not come through load_key
        self.config = config
        self._key = key
        self.state = DISARMED
        self.last_seq: int | None = None
        self.target_speed = 0.0
        self.target_steer = 0.0
        self.speed = 0.0
        self.steer = 0.0
        self._deadline = -math.inf  # mono time at which the last accepted command expires
        self._last_tick: float | None = None
        self._arm_next = False
        self.counts: Counter = Counter()
        self.trips = 0

    # -- packets -------------------------------------------------------------------------------
    def handle(self, data, mono: float, wall: float) -> Verdict:
        """Checks one datagram and, if accepted, updates the target and the watchdog."""
        # A deadline that passed while no tick ran (a stalled loop) trips now: a fresh packet must
        # not quietly extend a timeout that has already expired.
        self._expire(mono)
        verdict = self._check(data, wall)
        self.counts[verdict.reason] += 1
        if not verdict.accepted:
            return verdict
        cmd = verdict.command
        cfg = self.config
        self.last_seq = cmd.seq
        age = max(wall - cmd.send_time, 0.0)
        self._deadline = mono - age + cfg.timeout
        lim = cfg.limits
        self.target_speed = clamp(cmd.speed, -lim.max_speed, lim.max_speed)
        self.target_steer = clamp(cmd.steer, lim.min_steer, lim.max_steer)
        if cmd.stop:
            self.state = DISARMED
            self.speed = self.target_speed = 0.0
            self._arm_next = False
        elif self._arm_next or (cmd.arm and self.state == DISARMED):
            self.state = ARMED
            self._arm_next = False
        return verdict

    def _check(self, data, wall: float) -> Verdict:
        decoded = protocol.decode_command(data, self._key)
        if not decoded.ok:
            return Verdict(False, decoded.reason)
        cmd = decoded.packet
        if self.last_seq is not None and cmd.seq <= self.last_seq:
            return Verdict(False, "old_seq")
        age = wall - cmd.send_time
        if not finite(age) or age > self.config.max_age:
            return Verdict(False, "stale")
        if age < -self.config.max_future:
            return Verdict(False, "future")
        if not finite(cmd.speed, cmd.steer):
            return Verdict(False, "non_finite")
        return Verdict(True, protocol.OK, cmd)

    # -- output --------------------------------------------------------------------------------
    def rearm(self) -> None:
        """Explicit local re-arm (operator action): the next accepted packet arms the receiver as if
        it carried ``FLAG_ARM``. Until then the output stays a stop."""
        self._arm_next = True

    def _expire(self, mono: float) -> None:
        """Latches the trip once the last accepted command's deadline has passed."""
        if self.state == ARMED and mono > self._deadline:
            self.state = TRIPPED
            self.trips += 1

    def expires_at(self) -> float:
        """Monotonic time (s) at which an armed receiver trips without a fresh command; inf otherwise."""
        return self._deadline if self.state == ARMED else math.inf

    def tick(self, mono: float) -> Output:
        """The command to apply now. Never returns a non-finite value."""
        dt = 0.0 if self._last_tick is None else min(max(mono - self._last_tick, 0.0), self.config.limits.max_dt)
        self._last_tick = mono
        self._expire(mono)
        if self.state != ARMED:
            self.speed = 0.0
            return Output(0.0, self.steer, True)
        lim = self.config.limits
        self.speed = slew(self.speed, self.target_speed, lim.max_accel, dt)
        self.steer = slew(self.steer, self.target_steer, lim.max_steer_rate, dt)
        if not finite(self.speed, self.steer):  # unreachable by construction; belt and braces
            self.speed, self.steer, self.state = 0.0, 0.0, TRIPPED
            return Output(0.0, 0.0, True)
        return Output(self.speed, self.steer, False)
