"""The car's command limits and the NaN-safe clamp and slew limiter the receiver applies.

``min``/``max``/``numpy.clip`` all let NaN through, so every function here checks finiteness first.
"""

from __future__ import annotations

import dataclasses
import math

from hardware.confio import in_range, require


@dataclasses.dataclass(frozen=True)
class Limits:
    """Command limits of the MuSHR car (its MuJoCo model and VESC configuration).

    ``max_speed`` m/s (|speed|, VESC config: about 0.93); ``min_steer`` / ``max_steer`` rad (the
    model's joint limit is +-0.38; the servo clip of the real car allows about -0.42..+0.32, applied
    again by the MuSHR adapter); ``max_accel`` m/s^2 (about 2.5); ``max_steer_rate`` rad/s (servo
    slew 3.2); ``max_dt`` s: the longest step the slew limiter integrates over (a late tick does not
    allow a larger jump).
    """

    max_speed: float = 0.93
    min_steer: float = -0.38
    max_steer: float = 0.38
    max_accel: float = 2.5
    max_steer_rate: float = 3.2
    max_dt: float = 0.05

    def check(self, path: str = "") -> None:
        in_range(f"{path}max_speed", self.max_speed, 0.0, 10.0, lo_open=True)
        in_range(f"{path}min_steer", self.min_steer, -1.5, 0.0)
        in_range(f"{path}max_steer", self.max_steer, 0.0, 1.5)
        in_range(f"{path}max_accel", self.max_accel, 0.0, 100.0, lo_open=True)
        in_range(f"{path}max_steer_rate", self.max_steer_rate, 0.0, 100.0, lo_open=True)
        in_range(f"{path}max_dt", self.max_dt, 0.0, 1.0, lo_open=True)
        require(self.min_steer < self.max_steer, f"{path}min_steer", "must be below max_steer")


def finite(*xs: float) -> bool:
    """True when every value is a finite real number (not NaN, not +-inf, not a non-number)."""
    try:
        return all(math.isfinite(x) for x in xs)
    except TypeError:
        return False


def clamp(x: float, lo: float, hi: float) -> float:
    """``x`` limited to ``[lo, hi]``; raises ValueError on a non-finite ``x`` instead of passing it."""
    if not finite(x):
        raise ValueError(f"clamp: non-finite value {x!r}")
    return lo if x < lo else hi if x > hi else float(x)


def slew(current: float, target: float, rate: float, dt: float) -> float:
    """Moves ``current`` toward ``target`` by at most ``rate * dt`` (units of rate: per second)."""
    if not finite(current, target, rate, dt):
        raise ValueError("slew: non-finite input")
    step = rate * max(dt, 0.0)
    return clamp(target, current - step, current + step)
