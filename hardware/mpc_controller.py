"""The pushjax MPC behind the onboard control loop's controller interface (``mpc_<model>`` names).

:func:`hardware.controllers.make_controller` builds these through :func:`hardware_controller` on the
control computer; this module imports pushjax (and so JAX), the car side never does. pushjax itself
never imports hardware.
"""

from __future__ import annotations

import dataclasses
import json
import time
import warnings

import jax
import numpy as np

from hardware import confio
from hardware.controllers import PushMonitor
from hardware.planner import InlinePlanner, Plan, PlannerConfig, PlannerThread
from pushjax import config as config_lib
from pushjax.config import ConfigError
from pushjax.controllers import build_mpc
from pushjax.models.base import History
from pushjax.mpc import MPC
from pushjax.paths import END_LAG, Reference
from pushjax.settings import Settings


@dataclasses.dataclass(frozen=True)
class PlanInfo:
    """What the loop reads of a plan made away from its thread, on the host: ``stopped`` (no finite
    rollout) and ``progress`` (m along the reference)."""

    stopped: bool
    progress: float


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

    ``planner`` (:class:`~hardware.planner.PlannerConfig`) says when and where the MPC runs: by
    default every cycle on the loop's thread, the loop waiting for it; with ``every`` N, every N
    cycles, the loop sending the newest plan's command for the cycle's time in between; with
    ``mode="async"`` on a thread of its own (:class:`~hardware.planner.PlannerThread`), so a cycle
    never waits for the MPC. Until the first plan, and when the newest plan is older than
    ``max_age`` s (or ends), the command is a stop (``status`` ``planning`` / ``plan_stale``);
    ``plan_age`` is the age (s) of the plan whose command went out. Plan times are the poses' (``obs.t``).

    ``warmup``: compile the MPC's step now, with a history and reference of the shapes the loop
    will hand it, rather than in the loop's first cycle.
    """

    def __init__(self, mpc: MPC, path: np.ndarray | None = None, monitor=None, planner=None, warmup: bool = True):
        if path is not None:
            Reference.from_points(path)  # a bad path fails here, not at the loop's first cycle
        self.mpc, self.path = mpc, path
        self.monitor = monitor or PushMonitor(goal_tolerance=0.03)
        self.planner_config = planner or PlannerConfig()
        self.n = max(1, mpc.model.history_size)
        self.reference = None
        self.reference_length = 0.0
        self.state = None
        self.status = "idle"
        self.planner = None
        self.plan_age: float | None = None
        self.stale_cycles = self.planning_cycles = 0
        self._since = 0  # cycles since the last plan request
        self._steer = 0.0  # the last steering sent: held by the stops of a missing or stale plan
        self._last = None  # (t s, car xy, block xy) of the previous cycle: landing's rest test
        self.step_s: float | None = None  # s of one compiled step, timed by warm_up
        if warmup:
            self.warm_up()

    @property
    def _sends_first_command(self) -> bool:
        """The MPC every cycle on the loop's thread: each plan is used at once, by its first command
        (read alone, from the host memory of ``mpc.command_on_host``)."""
        return self.planner_config.mode == "inline" and self.planner_config.every == 1

    def warm_up(self) -> float:
        """Steps on a straight push, with the history and reference shapes of the loop's calls, so
        that the loop's first cycle does not compile; returns the seconds of a compiled step."""
        pts = self.path if self.path is not None else np.array([[0.0, 0.0], [1.0, 0.0]])
        n = self.n
        history = History.from_arrays(
            np.tile([0.27, 0.0, 0.0], (n, 1)), np.zeros((n - 1, 2)), np.array([-0.27, 0.0, 0.0]), size=n
        )
        reference = Reference.from_points(pts)
        command, state, info = self.mpc.step(self.mpc.init(), history, reference)
        # Streamed, later calls carry the encoded history: a second program, compiled here too.
        command, state, info = self.mpc.step(state, history, reference)
        jax.block_until_ready((command, info))
        start = time.perf_counter()
        jax.block_until_ready(self.mpc.step(state, history, reference)[0])
        self.step_s = time.perf_counter() - start
        return self.step_s

    def reset(self, obs) -> None:
        block = np.asarray(obs.block, dtype=float)
        goal = np.asarray(obs.goal, dtype=float)[:2]
        pts = self.path if self.path is not None else np.stack([block[:2], goal])
        if self.planner is not None:
            self.planner.close()  # its plans belong to the push before
        self.points = pts
        self.reference = None  # built from the points at the first plan, on the planner's thread
        # Where the block approaches the goal from: the path's last point short of the goal.
        far = np.linalg.norm(pts[:, :2] - goal, axis=1) > 1e-9
        self.approach_from = tuple(pts[np.flatnonzero(far)[-1], :2]) if far.any() else tuple(block[:2])
        self.state = None  # a fresh one at the first plan, on the planner's thread
        self._last = None
        self.rel = _relative(np.asarray(obs.car, float), block)[None]
        self.ctl = np.zeros((0, 2))
        self.status = "reset"
        self.plan_age = None
        self._since = 0
        self.planner = (PlannerThread if self.planner_config.mode == "async" else InlinePlanner)(self._make_plan)

    def _make_plan(self, request) -> Plan:
        """One MPC step from ``request = (history, t_obs s)``, on the planner's thread (the only
        place the MPC's state is used once the loop runs)."""
        history, t_obs = request
        if self.reference is None:
            self.reference = Reference.from_points(self.points)
            self.reference_length = float(self.reference.length)  # m, on the host for the loop's thread
        if self.state is None:
            self.state = self.mpc.init()
        command, self.state, info = self.mpc.step(self.state, history, self.reference)
        c = self.mpc.config
        if self._sends_first_command:  # the rest of info is read from the device only when needed
            commands = np.asarray(command, float)[None]
        else:
            commands, stopped, progress = jax.device_get((info.plan, info.stopped, info.progress))
            commands = np.asarray(commands, float)
            # Host values: a read of a device array on the loop's thread would wait for the running plan.
            info = PlanInfo(stopped=bool(stopped), progress=float(progress))
        return Plan(t0=t_obs + c.command_delay, step_dt=c.step_dt, commands=commands, t_obs=t_obs, info=info)

    def __call__(self, obs) -> tuple[float, float]:
        if self.planner is None:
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
        self._since += 1
        due = self._since >= self.planner_config.every
        if not due and self.planner.latest() is None and not self.planner.busy:
            due = True  # the first plan: as soon as the planner is free
        if due:
            history = History.from_arrays(self.rel, self.ctl, car, size=self.n)
            if self.planner.submit((history, float(obs.t))):
                self._since = 0
        plan = self.planner.latest()  # raises PlannerError if the planner's thread failed
        t = float(obs.t)
        command = None if plan is None else plan.command_at(t)
        self.plan_age = None if plan is None else plan.age(t)
        if command is None or self.plan_age > self.planner_config.max_age:
            # No plan yet, or the newest is too old: stop (steering held) until a fresh one comes.
            if plan is None:
                self.planning_cycles += 1
            else:
                self.stale_cycles += 1
            self.status = "planning" if plan is None else "plan_stale"
            return 0.0, self._steer
        stopping = landing.enabled and abs(command[0]) <= landing.stop_speed
        if stopping and (arrived or (at_rest and self._near_end())):
            self.status = "goal" if arrived else "stopped_off_goal"
            return 0.0, 0.0
        # Only a stop can mean "no finite rollout": read that flag from the device only then.
        self.status = "no_finite_rollout" if command[0] == 0.0 and bool(plan.info.stopped) else "push"
        self._steer = command[1]
        return command

    def stats(self) -> dict:
        """The planner's counts (plans made, requests refused while planning, cycles without a plan
        or with a stale one) and its latency percentiles, ms."""
        cfg = self.planner_config
        out = {"mode": cfg.mode, "every": cfg.every, "max_age": cfg.max_age}
        out.update(self.planner.stats() if self.planner is not None else {})
        out.update(planning_cycles=self.planning_cycles, stale_cycles=self.stale_cycles)
        return out

    def close(self) -> None:
        """Stops the planner's thread (mode ``async``)."""
        if self.planner is not None:
            self.planner.close()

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
        only when the poses say the push may be over): the MPC state's when the MPC runs every cycle
        on the loop's thread, else the newest plan's (a planner thread alone uses the state)."""
        if self.planner is not None and not self._sends_first_command:
            plan = self.planner.latest()
            if plan is None:
                return False
            progress = plan.info.progress
        else:
            if self.state is None:
                return False
            progress = self.state.progress
        # Reference.near_end's test on the host: a device op on the loop's thread would wait for a running plan.
        return bool(float(progress) >= self.reference_length - (self.monitor.goal_tolerance + END_LAG))


def _relative(car: np.ndarray, block: np.ndarray) -> np.ndarray:
    """Block pose in the car frame, in NumPy (host side of the control loop)."""
    c, s = np.cos(car[2]), np.sin(car[2])
    d = block[:2] - car[:2]
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], (block[2] - car[2] + np.pi) % (2 * np.pi) - np.pi])


def hardware_controller(name: str, params: dict, rate_hz: float | None = None):
    """Factory used by :func:`hardware.controllers.make_controller` for ``mpc_<model>`` names. ``params``: ``set``
    (settings overrides), ``model_dir``, ``path`` (reference points), ``planner`` (a
    :class:`~hardware.planner.PlannerConfig` as a mapping), and the push monitor's ``goal_tolerance``
    (default ``run.goal_tolerance``), ``lost_distance`` and ``lost_lateral`` m.

    ``rate_hz``: the loop's rate, when known. Then ``mpc.control_dt`` (the warm start's shift from one
    plan to the next) defaults to ``planner.every / rate_hz``, and a model that reads a history (the
    learned ones) must read rows one loop period apart: one row is recorded per cycle."""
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
    planner = params.pop("planner", None) or {}
    if not isinstance(planner, dict):
        raise ConfigError(f"controller params 'planner' must be a mapping (mode, every, max_age), got {planner!r}")
    planner = confio.from_dict(PlannerConfig, planner, "controller.params.planner.")
    # The onboard loop sends every command off the device: read it from pinned host memory.
    overrides = ["mpc.command_on_host=true"]
    if rate_hz is not None:
        overrides.append(f"mpc.control_dt={planner.every / rate_hz!r}")
    settings = config_lib.override(Settings(), overrides + list(given))
    path, model_dir = params.pop("path", None), params.pop("model_dir", None)
    ends = {k: params.pop(k) for k in ("goal_tolerance", "lost_distance", "lost_lateral") if k in params}
    if params:
        raise ConfigError(
            f"unknown controller params {sorted(params)}; known: set, model_dir, path, planner, "
            f"goal_tolerance, lost_distance, lost_lateral"
        )
    monitor = PushMonitor(
        **{"goal_tolerance": settings.run.goal_tolerance, **ends},
        bumper_offset=settings.scene.bumper_offset,
        owner=name,
    )
    model_name = name[len("mpc_") :] if name.startswith("mpc_") else name
    mpc = build_mpc(settings, model_name, model_dir)
    if rate_hz is not None and mpc.model.history_size > 1 and abs(mpc.model.dt * rate_hz - 1.0) > 1e-6:
        raise ConfigError(
            f"rate_hz={rate_hz}: the {mpc.model.name} model reads history rows {mpc.model.dt} s apart and "
            f"the loop records one per cycle; run the loop at {1.0 / mpc.model.dt:g} Hz"
        )
    ctrl = HardwareMPC(mpc, np.asarray(path, dtype=float) if path is not None else None, monitor, planner)
    period = 1.0 / (rate_hz or 50.0)
    if planner.mode == "inline" and ctrl.step_s is not None and ctrl.step_s > 0.75 * period * planner.every:
        warnings.warn(
            f"{name}: one MPC step took {1e3 * ctrl.step_s:.0f} ms here, over three quarters of the "
            f"{1e3 * period * planner.every:.0f} ms between plans: the loop's planning cycles will "
            'overrun (miss their deadline). Plan on a thread of its own (controller.params.planner = {"mode": "async", '
            '"every": 5}) or with fewer samples (hardware/examples/loop_dry_run_lstm.json; '
            "python -m experiments.bench_onboard times the settings)",
            stacklevel=2,
        )
    return ctrl
