"""MuSHR motor-controller adapter: speed to VESC ERPM, steering to servo position.

Mapping (MuSHR VESC config): ``erpm = gain * speed + offset`` with gain -3500
ERPM per m/s and offset 0; ``servo = gain * steer + offset`` with gain 0.95 per rad and offset 0.55,
clipped to [0.15, 0.85] (about -0.42..+0.32 rad); ``adapter.mapping.preset = "mushr_noetic"`` gives the
stock ROS Noetic car's (gain 4614, servo gain -1.2135, offset 0.5304). The VESC itself has no
command timeout: the stop on link loss comes from the receiver. Note the motor controller bumps
non-zero speeds below about 0.26 m/s up; this adapter does not hide that.

The values go to a bridge that owns the VESC (for example a ROS node publishing
``/vesc/commands/motor/speed`` and ``/vesc/commands/servo/position``) as one JSON datagram per tick:
``{"erpm": float, "servo": float, "stopped": bool, "t": wall s}``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time

from hardware import udp
from hardware.adapters.base import Adapter
from hardware.confio import ConfigError, from_dict, in_range, require
from hardware.limits import clamp


@dataclasses.dataclass(frozen=True)
class MushrMapping:
    """Gains and offsets of the VESC mapping; ``servo_min``/``servo_max`` in servo units [0, 1]."""

    speed_to_erpm_gain: float = -3500.0
    speed_to_erpm_offset: float = 0.0
    steer_to_servo_gain: float = 0.95
    steer_to_servo_offset: float = 0.55
    servo_min: float = 0.15
    servo_max: float = 0.85

    def __post_init__(self):
        """Refuses a mapping that could send a non-finite or out-of-range value to the VESC."""
        path = "adapter.mapping."
        in_range(path + "speed_to_erpm_gain", self.speed_to_erpm_gain, -1e5, 1e5)
        require(self.speed_to_erpm_gain != 0, path + "speed_to_erpm_gain", "must not be 0")
        # a trim, not a speed: at most 0.1 m/s worth, so it can neither reverse a slow command nor
        # add much to the receiver's speed limit
        trim = 0.1 * abs(self.speed_to_erpm_gain)
        in_range(path + "speed_to_erpm_offset", self.speed_to_erpm_offset, -trim, trim)
        in_range(path + "steer_to_servo_gain", self.steer_to_servo_gain, -10.0, 10.0)
        require(self.steer_to_servo_gain != 0, path + "steer_to_servo_gain", "must not be 0")
        in_range(path + "servo_min", self.servo_min, 0.0, 1.0)
        in_range(path + "servo_max", self.servo_max, 0.0, 1.0)
        require(self.servo_min < self.servo_max, path + "servo_min", "must be below servo_max")
        in_range(path + "steer_to_servo_offset", self.steer_to_servo_offset, self.servo_min, self.servo_max)

    def erpm(self, speed: float) -> float:
        """ERPM for ``speed`` m/s (raises on non-finite input). Zero speed is zero ERPM: the offset
        trims moving speeds only, so a stop never spins the motor, and a trim that would reverse a
        slow command gives 0 instead."""
        if not math.isfinite(float(speed)):
            raise ValueError(f"erpm: non-finite speed {speed!r}")
        if speed == 0.0:
            return 0.0
        raw = self.speed_to_erpm_gain * float(speed)
        out = raw + self.speed_to_erpm_offset
        return out if out * raw > 0.0 else 0.0  # the trim never turns the wheels the other way

    def servo(self, steer: float) -> float:
        """Servo position for ``steer`` rad, clipped (raises on non-finite input)."""
        return clamp(
            self.steer_to_servo_gain * float(steer) + self.steer_to_servo_offset, self.servo_min, self.servo_max
        )

    def speed_from_erpm(self, erpm: float) -> float:
        """The speed (m/s) that ``erpm`` stands for: the inverse of :meth:`erpm` (0 ERPM is a stop;
        raises on non-finite input). The simulated VESC (:mod:`hardware.sim_vesc`) drives with it."""
        if not math.isfinite(float(erpm)):
            raise ValueError(f"speed_from_erpm: non-finite ERPM {erpm!r}")
        if erpm == 0.0:
            return 0.0
        return (float(erpm) - self.speed_to_erpm_offset) / self.speed_to_erpm_gain

    def steer_from_servo(self, servo: float) -> float:
        """The steering (rad) of servo position ``servo``, first clipped to [``servo_min``,
        ``servo_max``] as the servo's travel is: the inverse of :meth:`servo` inside the clip."""
        return (
            clamp(float(servo), self.servo_min, self.servo_max) - self.steer_to_servo_offset
        ) / self.steer_to_servo_gain

    def steer_range(self) -> tuple[float, float]:
        """Steering angles (rad) at the servo clip limits."""
        g, o = self.steer_to_servo_gain, self.steer_to_servo_offset
        a, b = (self.servo_min - o) / g, (self.servo_max - o) / g
        return (min(a, b), max(a, b))


# Named mappings for ``adapter.mapping.preset``; fields given beside a preset override it.
PRESETS = {
    # The thesis-era MuSHR VESC config (the defaults above; the project's car limits follow from it).
    "thesis": {},
    # The stock MuSHR car on ROS Noetic (its vesc driver's config): the servo's clip then limits the
    # steering to about -0.263..+0.313 rad, so narrow the receiver's limits to match.
    "mushr_noetic": {
        "speed_to_erpm_gain": 4614.0,
        "speed_to_erpm_offset": 0.0,
        "steer_to_servo_gain": -1.2135,
        "steer_to_servo_offset": 0.5304,
        "servo_min": 0.15,
        "servo_max": 0.85,
    },
}


def load_mapping(mapping: dict | None) -> MushrMapping:
    """The mapping from a config's ``adapter.mapping`` object (None: the defaults), checked. A
    ``preset`` field (one of :data:`PRESETS`) starts from that named mapping."""
    if mapping is not None and not isinstance(mapping, dict):
        raise ConfigError(f"adapter.mapping: expected an object, got {type(mapping).__name__}")
    fields = dict(mapping or {})
    preset = fields.pop("preset", "thesis")
    if preset not in PRESETS:
        raise ConfigError(f"adapter.mapping.preset={preset!r}: expected one of {', '.join(PRESETS)}")
    return from_dict(MushrMapping, {**PRESETS[preset], **fields}, "adapter.mapping.")


class MushrAdapter(Adapter):
    """Sends the mapped values to the VESC bridge at ``bridge_host:bridge_port`` (UDP JSON), and keeps
    the last values in ``last`` (``(erpm, servo)``) for inspection."""

    name = "mushr"

    def __init__(self, bridge_host: str = udp.LOOPBACK, bridge_port: int = 47020, mapping: dict | None = None):
        udp.check_port("adapter.bridge_port", bridge_port)
        self.mapping = load_mapping(mapping)
        self._addr = (bridge_host, int(bridge_port))
        self._sock = udp.sender_socket()
        self.last: tuple[float, float] | None = None

    def apply(self, speed: float, steer: float, stopped: bool) -> None:
        erpm = self.mapping.erpm(0.0 if stopped else speed)
        servo = self.mapping.servo(steer)
        self.last = (erpm, servo)
        msg = {"erpm": erpm, "servo": servo, "stopped": stopped, "t": time.time()}
        udp.send(self._sock, json.dumps(msg).encode(), self._addr)

    def close(self) -> None:
        self._sock.close()
