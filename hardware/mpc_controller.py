"""The pushjax MPC behind the onboard control loop's controller interface (``mpc_<model>`` names).

:func:`hardware.controllers.make_controller` builds these through :func:`hardware_controller` on the
control computer; this module imports pushjax (and so JAX), the car side never does. pushjax itself
never imports hardware.
"""

from __future__ import annotations

import json

import numpy as np

from hardware.controllers import PushMonitor
from pushjax import config as config_lib
from pushjax.config import ConfigError
from pushjax.controllers import build_mpc
from pushjax.models.base import History
from pushjax.mpc import MPC
from pushjax.paths import Reference
from pushjax.settings import Settings


class HardwareMPC:
    """The MPC behind the onboard control loop's controller interface (``reset`` / ``__call__``).

    Observations carry world poses of car and block and the block's goal; the reference is the
    straight segment from the block's pose at ``reset`` to the goal, or ``path`` when given.
    ``monitor`` (a :class:`~hardware.controllers.PushMonitor`, by default with the run's 3 cm goal
    tolerance and the scene's bumper offset) ends the push: once the block is at the goal, past it,
    or lost, the command is a stop and ``status`` says which (``goal``, ``passed``, ``lost``);
    while pushing it is ``push``, or ``no_finite_rollout`` when the MPC found no finite candidate.

    With the MPC's goal landing (``mpc.landing``, on by default) the block inside the tolerance does
    not stop the car at once (a car stopped from full speed lets the block slide on by centimetres):
    the MPC brakes onto the goal, and the push ends (``goal``) once car and block are at rest (each
    moved slower than ``mpc.landing.stop_speed`` since the last cycle) or the MPC plans to stop
    there. At rest at the path's end with the block outside the tolerance, it ends
    ``stopped_off_goal``.
    """

    def __init__(self, mpc: MPC, path: np.ndarray | None = None, monitor=None):
        if path is not None:
            Reference.from_points(path)  # a bad path fails here, not at the loop's first cycle
        self.mpc, self.path = mpc, path
        self.monitor = monitor or PushMonitor(goal_tolerance=0.03)
        self.n = max(1, mpc.model.history_size)
        self.reference = None
        self.state = None
        self.status = "idle"
        self._last = None  # (t s, car xy, block xy) of the previous cycle: landing's rest test

    def reset(self, obs) -> None:
        block = np.asarray(obs.block, dtype=float)
        goal = np.asarray(obs.goal, dtype=float)[:2]
        pts = self.path if self.path is not None else np.stack([block[:2], goal])
        self.reference = Reference.from_points(pts)
        # Where the block approaches the goal from: the path's last point short of the goal.
        far = np.linalg.norm(pts[:, :2] - goal, axis=1) > 1e-9
        self.approach_from = tuple(pts[np.flatnonzero(far)[-1], :2]) if far.any() else tuple(block[:2])
        self.state = self.mpc.init()
        self._last = None
        self.rel = _relative(np.asarray(obs.car, float), block)[None]
        self.ctl = np.zeros((0, 2))
        self.status = "reset"

    def __call__(self, obs) -> tuple[float, float]:
        if self.state is None:
            self.reset(obs)
        ended = self.monitor.check(obs.car, obs.block, obs.goal, self.approach_from)
        if ended in ("goal", "passed") and self.path is not None and not self._near_end():
            ended = None  # the path passes near its goal earlier on (a loop, a U-turn): push on
        landing = self.mpc.config.landing
        at_rest = self._at_rest(obs, landing.stop_speed)
        arrived = ended == "goal"
        if arrived and landing.enabled and not at_rest:
            ended = None  # landing: brake onto the goal rather than stop from speed
        if ended is not None:
            self.status = ended
            return 0.0, 0.0
        car = np.asarray(obs.car, float)
        rel = _relative(car, np.asarray(obs.block, float))
        prev = np.asarray(getattr(obs, "prev_command", (0.0, 0.0)) or (0.0, 0.0), dtype=float)
        self.rel = np.concatenate([self.rel, rel[None]])[-self.n :]
        self.ctl = np.concatenate([self.ctl, prev[None]])[-(self.n - 1) :] if self.n > 1 else np.zeros((0, 2))
        history = History.from_arrays(self.rel, self.ctl, car, size=self.n)
        command, self.state, info = self.mpc.step(self.state, history, self.reference)
        command = np.asarray(command, dtype=float)
        stopping = landing.enabled and abs(command[0]) <= landing.stop_speed
        if stopping and (arrived or (at_rest and self._near_end())):
            self.status = "goal" if arrived else "stopped_off_goal"
            return 0.0, 0.0
        # Only a stop can mean "no finite rollout": read that flag from the device only then.
        self.status = "no_finite_rollout" if command[0] == 0.0 and bool(info.stopped) else "push"
        return float(command[0]), float(command[1])

    def _at_rest(self, obs, stop_speed: float) -> bool:
        """Whether car and block each moved slower than ``stop_speed`` m/s since the previous cycle
        (False on the first cycle, or when no time passed); remembers this cycle's poses."""
        now = (float(obs.t), np.asarray(obs.car, float)[:2], np.asarray(obs.block, float)[:2])
        last, self._last = self._last, now
        if last is None or not now[0] > last[0]:
            return False
        limit = stop_speed * (now[0] - last[0])
        return bool(np.linalg.norm(now[1] - last[1]) <= limit and np.linalg.norm(now[2] - last[2]) <= limit)

    def _near_end(self) -> bool:
        """Whether the MPC's progress along the path has come near its end (read from the device
        only when the poses say the push may be over)."""
        return bool(self.reference.near_end(float(self.state.progress), self.monitor.goal_tolerance))


def _relative(car: np.ndarray, block: np.ndarray) -> np.ndarray:
    """Block pose in the car frame, in NumPy (host side of the control loop)."""
    c, s = np.cos(car[2]), np.sin(car[2])
    d = block[:2] - car[:2]
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], (block[2] - car[2] + np.pi) % (2 * np.pi) - np.pi])


def hardware_controller(name: str, params: dict):
    """Factory used by :func:`hardware.controllers.make_controller` for ``mpc_<model>`` names. ``params``: ``set``
    (settings overrides), ``model_dir``, ``path`` (reference points), and the push monitor's
    ``goal_tolerance`` (default ``run.goal_tolerance``), ``lost_distance`` and ``lost_lateral`` m."""
    params = dict(params or {})
    given = params.pop("set", {})
    # "set": {"mpc.samples": 64} or the CLI's ["mpc.samples=64"]
    if isinstance(given, dict):
        # JSON's spelling of non-strings (true, [0.3, 0.8], null): what the settings parser reads
        given = [f"{k}={v if isinstance(v, str) else json.dumps(v)}" for k, v in given.items()]
    elif not (isinstance(given, (list, tuple)) and all(isinstance(o, str) for o in given)):
        raise ConfigError(
            f"controller params 'set' must map fields to values ({{\"mpc.samples\": 64}}) or list "
            f'"field=value" strings, got {given!r}'
        )
    # The onboard loop sends every command off the device: read it from pinned host memory.
    overrides = ["mpc.command_on_host=true"] + list(given)
    settings = config_lib.override(Settings(), overrides)
    path, model_dir = params.pop("path", None), params.pop("model_dir", None)
    ends = {k: params.pop(k) for k in ("goal_tolerance", "lost_distance", "lost_lateral") if k in params}
    if params:
        raise ConfigError(
            f"unknown controller params {sorted(params)}; known: set, model_dir, path, "
            f"goal_tolerance, lost_distance, lost_lateral"
        )
    monitor = PushMonitor(
        **{"goal_tolerance": settings.run.goal_tolerance, **ends},
        bumper_offset=settings.scene.bumper_offset,
        owner=name,
    )
    model_name = name[len("mpc_") :] if name.startswith("mpc_") else name
    mpc = build_mpc(settings, model_name, model_dir)
    return HardwareMPC(mpc, np.asarray(path, dtype=float) if path is not None else None, monitor)
