"""The actuator adapter interface and the finite-value guard in front of every adapter."""

from __future__ import annotations

import math


class Adapter:
    """Turns the receiver's output into actuation. ``apply`` is called at the car's tick rate with a
    finite ``speed`` (m/s) and ``steer`` (rad) and ``stopped`` (a forced stop); ``close`` leaves the
    actuators stopped."""

    name = "adapter"

    def apply(self, speed: float, steer: float, stopped: bool) -> None:  # pragma: no cover
        raise NotImplementedError

    def close(self) -> None:
        """Releases resources; the last call before it should be a stop."""


class NonFiniteCommand(ValueError):
    """A NaN or infinite value reached the adapter boundary (a bug upstream)."""


def guarded_apply(adapter: Adapter, speed: float, steer: float, stopped: bool) -> bool:
    """Calls ``adapter.apply`` only with finite values; a non-finite one is replaced by a stop with
    the steering at 0. Returns False when it had to replace the command."""
    if math.isfinite(speed) and math.isfinite(steer):
        adapter.apply(float(speed), float(steer), bool(stopped))
        return True
    adapter.apply(0.0, 0.0, True)
    return False
