"""Per-cycle log of the control loop, one flat record per cycle, as JSON lines or CSV.

Columns: ``t`` (cycle start, wall s), ``cycle``, ``car_x car_y car_theta block_x block_y
block_theta`` (m, rad; empty / null without a fresh pose), ``goal_x goal_y`` (m), ``goal_tolerance``
(m, the radius the loop's push monitor judged the goal with), ``pose_age`` (s),
``speed`` (m/s), ``steer`` (rad), ``cycle_time`` (s from cycle start to command sent),
``lateness`` (s the cycle started after its slot), ``overrun`` (the cycle ended after its deadline),
``status`` (``push``, ``goal``, ``lost``, ``no_pose``, ``planning``, ``plan_stale``, ``settle``: the
push is over and the loop waits, commanding a stop, for car and block to come to rest, ...);
``plan_age`` (s from the observation an MPC's plan started from to this cycle's, for the plan whose
command went out; empty for other controllers), ``skipped`` (slots the loop skipped since the cycle
before: no cycle ran in them); the pose source's statistics
(motion-capture sources of :mod:`hardware.mocap`; empty / null for the others): ``pose_rate_hz``
(accepted samples per second of the slower of car and block, over the source's window),
``pose_latency`` (s, receive minus capture time, mean over the window; empty where the protocol gives
no capture time), ``pose_rejected`` (jumps refused), ``pose_dropped`` (samples lost in transit) and
``pose_invalid`` (tracking lost, non-finite) counts since the start. Flat columns so a metrics module
can score either format the same way. Logs written before a column existed read back without it.

Whether a push reached its goal has one definition, :func:`reached_goal`, which both the loop's
``final`` line (``reached_goal``) and :func:`pushjax.metrics.score_cycle_log` (``success``, which adds
that the block followed the path to its end) apply to the same row, the last one with a pose (the
block at rest after the stop, since the loop logs until it settles), with the tolerance in it.

The onboard loop (:mod:`hardware.control_loop`) writes it and :func:`pushjax.metrics.score_cycle_log`
reads it, so it lives here, in the lower layer; it imports only the standard library (``import
pushjax.cyclelog`` loads no JAX).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

COLUMNS = (
    "t",
    "cycle",
    "car_x",
    "car_y",
    "car_theta",
    "block_x",
    "block_y",
    "block_theta",
    "goal_x",
    "goal_y",
    "goal_tolerance",
    "pose_age",
    "speed",
    "steer",
    "cycle_time",
    "lateness",
    "overrun",
    "status",
    "plan_age",
    "skipped",
    "pose_rate_hz",
    "pose_latency",
    "pose_rejected",
    "pose_dropped",
    "pose_invalid",
)
INT_COLUMNS = ("cycle", "skipped", "pose_rejected", "pose_dropped", "pose_invalid")
# m: the thesis' success radius; the default of every push monitor and of logs without the column
GOAL_TOLERANCE = 0.03
POSE_COLUMNS = ("car_x", "car_y", "car_theta", "block_x", "block_y", "block_theta")


def has_pose(row: dict) -> bool:
    """Whether ``row`` holds the car and block poses (a cycle with a fresh pose)."""
    return all(row.get(k) not in (None, "") for k in POSE_COLUMNS)


def goal_error(row: dict) -> float:
    """m from the block of the posed ``row`` to its goal."""
    return math.hypot(float(row["block_x"]) - float(row["goal_x"]), float(row["block_y"]) - float(row["goal_y"]))


def reached_goal(last_posed: dict | None, lost: bool, tolerance: float | None = None) -> bool:
    """The push reached its goal: it never lost the block (no row ``lost``) and its last posed row
    ``last_posed`` has the block within ``tolerance`` m of the goal (None: the row's
    ``goal_tolerance``, else :data:`GOAL_TOLERANCE`). False without a posed row."""
    if last_posed is None or lost:
        return False
    if tolerance is None:
        tolerance = row_tolerance(last_posed)
    return goal_error(last_posed) <= tolerance


def row_tolerance(row: dict) -> float:
    """The goal tolerance (m) ``row`` was judged with: its ``goal_tolerance``, else :data:`GOAL_TOLERANCE`."""
    v = row.get("goal_tolerance")
    return GOAL_TOLERANCE if v in (None, "") else float(v)


def _clean(v):
    """A JSON / CSV-ready value: NumPy and JAX scalars become Python numbers, non-finite floats None."""
    if hasattr(v, "item") and not isinstance(v, (str, bytes)):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


class CycleLog:
    """Writes rows to ``path``; the format comes from ``fmt`` (``jsonl`` or ``csv``) or the suffix."""

    def __init__(self, path: str | Path, fmt: str | None = None):
        path = Path(path)
        fmt = fmt or ("csv" if path.suffix == ".csv" else "jsonl")
        if fmt not in ("jsonl", "csv"):
            raise ValueError(f"log.format='{fmt}' must be 'jsonl' or 'csv'")
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path, self.fmt = path, fmt
        self._file = open(path, "w", newline="", buffering=1)
        self._csv = None
        if fmt == "csv":
            self._csv = csv.DictWriter(self._file, fieldnames=COLUMNS)
            self._csv.writeheader()
        self.rows = 0

    def write(self, row: dict) -> None:
        row = {k: _clean(row.get(k)) for k in COLUMNS}
        if self._csv is not None:
            self._csv.writerow({k: ("" if v is None else v) for k, v in row.items()})
        else:
            self._file.write(json.dumps(row) + "\n")
        self.rows += 1

    def close(self) -> None:
        if not self._file.closed:
            self._file.flush()
            self._file.close()


def read_log(path: str | Path) -> list[dict]:
    """Reads a cycle log back (either format) as a list of dicts with numbers parsed."""
    path = Path(path)
    if path.suffix == ".csv":
        out = []
        with open(path, newline="") as f:
            for r in csv.DictReader(f):
                row = {}
                for k, v in r.items():
                    if v == "":
                        row[k] = None
                    elif k == "status":
                        row[k] = v
                    elif k == "overrun":
                        row[k] = v == "True"
                    else:
                        row[k] = int(v) if k in INT_COLUMNS else float(v)
                out.append(row)
        return out
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
