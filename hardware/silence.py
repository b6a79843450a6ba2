"""The actuator's own watchdog: zero the motor when commands stop, and keep it zero until a stop.

Used where the last link to the motor controller is owned (the ROS node, the serial VESC adapter):
the VESC keeps its last command forever, so whoever talks to it must zero it when its own source
of commands goes quiet, whatever the car's receiver believed. Once tripped the guard stays tripped
(every moving command is replaced by a stop) until a command that is itself a stop arrives: the
car's receiver stops and re-arms through zero, while a source that wakes up mid-drive cannot restart
the motor by itself.

Standard library only and Python 3.8 syntax: the ROS node imports it under the ROS interpreter.
"""

from __future__ import annotations


class SilenceGuard:
    """Tracks the age of the last command (monotonic s). ``timeout``: s of silence that trip it;
    ``trips`` counts the trips (silence and forced)."""

    def __init__(self, timeout: float):
        if not timeout > 0.0:
            raise ValueError(f"SilenceGuard: timeout must be > 0 s, got {timeout!r}")
        self.timeout = float(timeout)
        self.last: float | None = None  # None before the first command: nothing to stop yet
        self.tripped = False
        self.trips = 0

    def command(self, now: float, moving: bool) -> bool:
        """Records a command received at ``now``; True when it may go out as it is, False when it
        must be replaced by a stop (tripped and ``moving``). A stop clears the trip."""
        self.last = now
        if self.tripped and moving:
            return False
        self.tripped = False
        return True

    def expired(self, now: float) -> bool:
        """True once, at the first call more than ``timeout`` s after the last command: the moment
        to send the stop. Call it before recording commands that arrived at ``now``, so a burst
        after a stall still finds the guard tripped."""
        if self.last is None or self.tripped or now - self.last <= self.timeout:
            return False
        self.trip()
        return True

    def trip(self) -> None:
        """Trips at once (a malformed command, a failed write)."""
        self.tripped = True
        self.trips += 1

    def deadline(self) -> float | None:
        """The monotonic time at which silence trips the guard; None while there is nothing to trip."""
        if self.last is None or self.tripped:
            return None
        return self.last + self.timeout
