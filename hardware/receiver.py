"""The car-side command receiver: checks, sessions, clamping, slew limiting and the latching watchdog.

Pure logic with injected clocks (no sockets), so tests can drive it deterministically.

Per packet (:meth:`Receiver.handle`), in this order:

1. decode: structure, version, and the trailer (HMAC-SHA256 with a key, CRC-32 without);
2. car identity: ``car_id`` must be this car's;
3. session and sequence: the car follows one sender session at a time. An opening packet
   (``FLAG_OPEN``, with ``FLAG_STOP``, ``seq`` at most :data:`OPEN_SEQ_MAX`) of another session takes
   the car over, but only when it was sent after the receiver started (``started_wall``): a restarted
   car never follows a session that opened before it, whatever that session still sends. Any other
   packet must belong to the car's session (``no_session`` before one opened, ``other_session``) and
   carry a number above the last accepted one (``old_seq``) by at most :data:`MAX_SEQ_JUMP`
   (``seq_jump``);
4. freshness: ``wall_now - send_time`` must be finite, at most ``max_age`` s, and not more than
   ``max_future`` s negative (clock skew allowance);
5. finite speed and steer.

An accepted packet sets the target (clamped to the limits) and feeds the watchdog; a rejected one
changes nothing. The watchdog judges the command's age, not its arrival: an accepted command expires
``timeout`` s after it was *sent* (its age at arrival is subtracted).

Per output tick (:meth:`Receiver.tick`): when armed and the watchdog has expired, the receiver trips:
it outputs a stop and stays stopped (latched) until re-armed. A session arms the car once: by its
first accepted ``FLAG_ARM`` packet while the car is disarmed. After a trip or a stop only an operator
re-arms it: a new sender session (its opening disarms, its ``FLAG_ARM`` packets then arm), or a local
:meth:`rearm` (``kill -USR1`` on the car process), after which the next packet that passes the checks
arms the car and makes its session the car's, whatever its session and number (so it also frees a
car whose session can no longer send an acceptable number). Otherwise the output moves toward the
target under the slew limits (``max_accel`` m/s^2, ``max_steer_rate`` rad/s). A stop (disarmed,
tripped, or ``FLAG_STOP``) sets the speed to 0 at once, without slew (braking is the motor
controller's job), and holds the steering.

States: ``disarmed`` (start, or after a stop packet), ``armed``, ``tripped`` (watchdog latched).
Re-arming never bypasses the checks: it takes an accepted packet.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter, deque

from hardware import protocol
from hardware.confio import in_range, require
from hardware.keys import check_key_bytes
from hardware.limits import Limits, clamp, finite, slew

DISARMED, ARMED, TRIPPED = "disarmed", "armed", "tripped"
OPEN_SEQ_MAX = 16  # an opening packet's sequence number is at most this (a session starts at 1)
MAX_SEQ_JUMP = 1 << 16  # the largest step between two accepted numbers of one session
REJECT_REASONS = protocol.REASONS[1:] + (
    "wrong_car",
    "bad_open",
    "before_start",
    "no_session",
    "other_session",
    "old_seq",
    "seq_jump",
    "stale",
    "future",
    "non_finite",
)
# One line per reason, for the car's first report of each (a client author's first clue).
REASON_TEXT = {
    "not_bytes": "not a datagram",
    "bad_length": "wrong length for a command packet (48 bytes + a 4-byte CRC-32 or a 32-byte HMAC)",
    "bad_magic": "not a command packet (magic is not PJXC)",
    "old_version": f"protocol version 1: this car speaks version {protocol.VERSION}; update the sender",
    "bad_version": f"unknown protocol version: this car speaks version {protocol.VERSION}",
    "bad_reserved": "a reserved field is not zero",
    "bad_flags": "unknown flag bits, FLAG_OPEN without FLAG_STOP, or FLAG_ARM with FLAG_STOP",
    "auth_missing": "unauthenticated packet, but the car has a key",
    "auth_unexpected": "authenticated packet, but the car has no key",
    "auth_bad": "HMAC-SHA256 tag does not match (wrong key, or the packet was changed)",
    "bad_crc": "CRC-32 does not match (the packet was damaged)",
    "bad_session": "session 0 (a session id is a random non-zero u64)",
    "wrong_car": "packet for another car_id",
    "bad_open": f"opening packet with seq above {OPEN_SEQ_MAX}",
    "before_start": "opening of a session that began before this car process started",
    "no_session": "no session has opened since the car started: start the sender again (or kill -USR1 the car)",
    "other_session": "packet of a session other than the car's",
    "old_seq": "sequence number not above the last accepted one (duplicate, reordered or replayed)",
    "seq_jump": f"sequence number more than {MAX_SEQ_JUMP} above the last accepted one",
    "stale": "send_time older than max_age (or not finite): check both clocks (chrony/NTP)",
    "future": "send_time ahead of the car's clock by more than max_future: check both clocks",
    "non_finite": "speed or steer is NaN or infinite",
}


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
    ``wall`` s of the wall clock, comparable with the sender's ``send_time`` (freshness). ``car_id``:
    this car's id (packets for another are refused); ``started_wall``: wall time (s) the car started,
    before which no session may have opened (None: set by :class:`hardware.car.CarServer` when it
    starts; a receiver without one takes any fresh opening)."""

    def __init__(
        self,
        config: ReceiverConfig = ReceiverConfig(),
        key: bytes | None = None,
        car_id: int = 0,
        started_wall: float | None = None,
    ):
        config.check()  # also when built in Python, not from JSON: a NaN timeout would never trip
        check_key_bytes(key)  # also here: code building a Receiver need not come through load_key
        require(isinstance(car_id, int) and not isinstance(car_id, bool), "car_id", f"{car_id!r} is not an integer")
        in_range("car_id", car_id, 0, protocol.MAX_CAR_ID)
        self.config = config
        self._key = key
        self.car_id = int(car_id)
        self.started_wall = started_wall
        self.state = DISARMED
        self.session: int | None = None  # the sender session the car follows
        self.last_seq: int | None = None  # the last accepted number of that session
        self._session_armed = False  # the session has armed the car once: it cannot again
        self._past: deque[int] = deque(maxlen=64)  # sessions followed before: they cannot open again
        self.target_speed = 0.0
        self.target_steer = 0.0
        self.speed = 0.0
        self.steer = 0.0
        self._deadline = -math.inf  # mono time at which the last accepted command expires
        self._last_tick: float | None = None
        self._arm_next = False  # an operator's local re-arm is pending
        self.counts: Counter = Counter()
        self.trips = 0

    # -- packets -------------------------------------------------------------------------------
    def handle(self, data, mono: float, wall: float) -> Verdict:
        """Checks one datagram and, if accepted, updates the session, the target and the watchdog."""
        # A deadline that passed while no tick ran (a stalled loop) trips now: a fresh packet must
        # not quietly extend a timeout that has already expired.
        self._expire(mono)
        verdict = self._check(data, wall)
        self.counts[verdict.reason] += 1
        if not verdict.accepted:
            return verdict
        cmd = verdict.command
        cfg = self.config
        if cmd.session != self.session:  # an opening, or the operator's re-arm adopting a session
            if self.session is not None:
                self._past.append(self.session)
            self.session = cmd.session
            self._session_armed = False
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
        elif self._arm_next or (cmd.arm and self.state == DISARMED and not self._session_armed):
            self.state = ARMED
            self._arm_next = False
            self._session_armed = True
        return verdict

    def _check(self, data, wall: float) -> Verdict:
        decoded = protocol.decode_command(data, self._key)
        if not decoded.ok:
            return Verdict(False, decoded.reason)
        cmd = decoded.packet
        if cmd.car_id != self.car_id:
            return Verdict(False, "wrong_car")
        reason = self._check_session(cmd)
        if reason is not None:
            return Verdict(False, reason)
        age = wall - cmd.send_time
        if not finite(age) or age > self.config.max_age:
            return Verdict(False, "stale")
        if age < -self.config.max_future:
            return Verdict(False, "future")
        if not finite(cmd.speed, cmd.steer):
            return Verdict(False, "non_finite")
        return Verdict(True, protocol.OK, cmd)

    def _check_session(self, cmd: protocol.Command) -> str | None:
        """The session and sequence rules (see the module docstring); None when they pass."""
        if cmd.open and cmd.seq > OPEN_SEQ_MAX:
            return "bad_open"
        if cmd.session != self.session:
            if cmd.open and cmd.session not in self._past:
                # a send time that is not finite is judged stale below
                if self.started_wall is not None and finite(cmd.send_time) and cmd.send_time <= self.started_wall:
                    return "before_start"
                return None
            if self._arm_next:
                return None  # the operator re-armed: the next valid packet's session is adopted
            return "no_session" if self.session is None else "other_session"
        if self._arm_next and not cmd.open:
            return None  # the operator's re-arm also frees a session stuck on its numbers
        if cmd.seq <= self.last_seq:
            return "old_seq"
        if cmd.seq - self.last_seq > MAX_SEQ_JUMP:
            return "seq_jump"
        return None

    # -- output --------------------------------------------------------------------------------
    def rearm(self) -> None:
        """Explicit local re-arm (operator action, ``kill -USR1``): the next packet that passes the
        checks but the session and sequence rules arms the receiver and makes its session and number
        the car's. Until then the output stays a stop."""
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
