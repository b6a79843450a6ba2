"""The signals that end a hardware process. Each must lead to the same orderly stop (a STOP packet
from the controller side, a zeroed motor on the car): a dropped ssh session sends SIGHUP, a
terminal's Ctrl-\\ SIGQUIT, and their default action would kill the process mid-command."""

from __future__ import annotations

import signal
from collections.abc import Callable

STOP_SIGNALS = tuple(
    getattr(signal, name) for name in ("SIGTERM", "SIGINT", "SIGHUP", "SIGQUIT") if hasattr(signal, name)
)


def on_stop_signals(handler: Callable[[], None]) -> None:
    """Calls ``handler()`` (which must only set a flag) on any of :data:`STOP_SIGNALS`."""
    for sig in STOP_SIGNALS:
        signal.signal(sig, lambda *_: handler())
