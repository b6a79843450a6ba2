"""Log adapter: writes every applied command as one JSON line (dry runs, tests, field logs)."""

from __future__ import annotations

import json
import time
from pathlib import Path

from hardware.adapters.base import Adapter


class LogAdapter(Adapter):
    """Appends ``{"wall": s, "mono": s, "speed": m/s, "steer": rad, "stopped": bool}`` per call to
    ``path`` and flushes, so another process can follow the file live. ``every_tick=False`` logs only
    changes (plus the first call)."""

    name = "log"

    def __init__(self, path: str = "car_commands.jsonl", every_tick: bool = True):
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self._file = open(path, "a", buffering=1)
        self._every_tick = every_tick
        self._last = None

    def apply(self, speed: float, steer: float, stopped: bool) -> None:
        now = (speed, steer, stopped)
        if not self._every_tick and now == self._last:
            return
        self._last = now
        row = {"wall": time.time(), "mono": time.monotonic(), "speed": speed, "steer": steer, "stopped": stopped}
        self._file.write(json.dumps(row) + "\n")
        self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()
