"""The onboard control loop: poses in, controller at a fixed rate, commands out, every cycle logged.

``python -m hardware.control_loop --config FILE.json``. The config (all fields optional)::

    {"rate_hz": 50, "duration_s": 60, "max_cycles": null,
     "goal": [1.5, 0.0], "stop_at_goal": true, "settle_s": 2.0, "pose_wait_s": 5.0,
     "source": {"kind": "mocap", "bind": "127.0.0.1", "port": 47040, "key_env": null, "max_age": 0.1},
     "sink": {"kind": "udp", "host": "127.0.0.1", "port": 47010, "key_env": null, "arm_packets": 10,
              "car_id": 0},
     "controller": {"name": "pure_pursuit", "params": {}},
     "log": {"path": "results/control_loop.jsonl", "format": null}}

``source.kind``: ``mocap`` (the project's UDP pose packets), ``sim`` (in-process MuJoCo from
``source.mjcf``, stepped in lockstep; then ``sink.kind`` must be ``sim``), or a motion-capture system
(:mod:`hardware.mocap`, each with ``bodies``, ``frame``, ``filter``, ``max_age`` and ``stats_window``):
``natnet`` (OptiTrack Motive, direct), ``ros`` (``geometry_msgs/PoseStamped`` topics, such as
``vrpn_client_ros``'s) or ``motioncapture`` (Vicon, Qualisys, VRPN and OptiTrack through the optional
``motioncapture`` package). ``sink.kind``: ``udp`` (the car process), ``sim`` or ``none``.

Timing: cycle ``k`` is due at ``t0 + k / rate_hz``; it overruns (misses its deadline) when it ends
after the next slot. An overrun is counted and logged (``overrun``), and the schedule skips to the
next future slot (no burst of catch-up cycles); the next cycle's row counts the slots skipped
(``skipped``, also when the loop fell behind after a cycle ended in time). Without a fresh pose the
loop commands speed 0 (and keeps the car's watchdog fed) until its first pose; once it has had
poses, a missing one (stale for ``source.max_age`` s) ends the push: a latched stop, status
``pose_lost``; only a new run (a new session) drives the car again. An MPC controller's planner
(``controller.params.planner``, :class:`hardware.planner.PlannerConfig`) may run on a thread of its
own, so that no cycle waits for the MPC; the rows then carry the age of the plan sent (``plan_age``)
and ``final`` the planner's counts (``planner``). On exit, by signal, by ``duration_s`` /
``max_cycles``, at the goal, or on any exception (a failed planner thread's too), it sends a
latched stop. When the push is over (the controller's terminal status) the loop first settles: it
commands a stop and logs (status ``settle``) until car and block are at rest, for at most
``settle_s`` s, so the log's last pose is where the block came to rest. ``reached_goal`` is
:func:`pushjax.cyclelog.reached_goal` of that last posed row with the controller's goal tolerance
(logged per row as ``goal_tolerance``), the definition :func:`pushjax.metrics.score_cycle_log`'s
success applies too. Stdout: JSON lines ``ready`` (with the mocap port) and ``final`` (counts, the
goal error and tolerance, and a motion-capture source's per-body statistics under ``source``). A
motion-capture source's rate, latency and rejected / dropped / invalid counts go into every cycle's
log row (``pose_*`` columns of :mod:`pushjax.cyclelog`).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import sys
import time
import traceback
from typing import Any

from hardware import confio, udp
from hardware.controllers import Observation, PushMonitor, make_controller
from hardware.keys import load_key
from hardware.mocap.build import MOCAP_KINDS, build_mocap_source
from hardware.poses import MocapSource, SimSink, SimSource, wait_for_pose
from hardware.sender import CommandSender
from hardware.signals import on_stop_signals
from pushjax.cyclelog import GOAL_TOLERANCE, CycleLog, goal_error, reached_goal

REST_SPEED = 0.02  # m/s: car and block slower than this over REST_WINDOW s are at rest (settling)
REST_WINDOW = 0.2  # s: long enough that motion-capture noise of a millimetre reads as rest


@dataclasses.dataclass(frozen=True)
class ControlLoopConfig:
    """``rate_hz``: control rate, Hz; ``duration_s``: run bound, s; ``max_cycles``: cycle bound;
    ``goal``: block goal (x m, y m); ``stop_at_goal``: end when the controller reports the push over
    (status ``goal``, ``passed`` or ``lost``; see :class:`hardware.controllers.PushMonitor`);
    ``settle_s``: at most this long (s) the loop waits, stopped, for car and block to come to rest
    once the push is over (0: it ends at once); ``pose_wait_s``: how long to wait for the first pose, s."""

    rate_hz: float = 50.0
    duration_s: float = 60.0
    max_cycles: int | None = None
    goal: tuple[float, float] = (1.5, 0.0)
    stop_at_goal: bool = True
    settle_s: float = 2.0
    pose_wait_s: float = 5.0
    source: dict = dataclasses.field(default_factory=lambda: {"kind": "mocap"})
    sink: dict = dataclasses.field(default_factory=lambda: {"kind": "udp"})
    controller: dict = dataclasses.field(default_factory=lambda: {"name": "pure_pursuit"})
    log: dict = dataclasses.field(default_factory=lambda: {"path": "results/control_loop.jsonl"})

    def check(self, path: str = "") -> None:
        confio.in_range(f"{path}rate_hz", self.rate_hz, 0.0, 1000.0, lo_open=True)
        confio.in_range(f"{path}duration_s", self.duration_s, 0.0, 86400.0, lo_open=True)
        if self.max_cycles is not None:
            confio.in_range(f"{path}max_cycles", self.max_cycles, 1, None)
        confio.in_range(f"{path}pose_wait_s", self.pose_wait_s, 0.0, 600.0)
        confio.in_range(f"{path}settle_s", self.settle_s, 0.0, 60.0)
        for i, g in enumerate(self.goal):
            confio.in_range(f"{path}goal[{i}]", g, -1e4, 1e4)
        kinds = {"source": ("mocap", "sim", *MOCAP_KINDS), "sink": ("udp", "sim", "none")}
        for name, allowed in kinds.items():
            kind = getattr(self, name).get("kind")
            confio.require(kind in allowed, f"{path}{name}.kind", f"{kind!r} is not one of {', '.join(allowed)}")
        confio.require(
            (self.source["kind"] == "sim") == (self.sink["kind"] == "sim"),
            f"{path}sink.kind",
            "'sim' sink and 'sim' source go together",
        )
        confio.require(isinstance(self.controller.get("name"), str), f"{path}controller.name", "is required")
        confio.require(isinstance(self.log.get("path"), str), f"{path}log.path", "is required")


class UdpSink:
    """Sends commands to the car process (see :class:`hardware.sender.CommandSender`)."""

    def __init__(
        self,
        host: str = udp.LOOPBACK,
        port: int = 47010,
        key_file: str | None = None,
        key_env: str | None = None,
        arm_packets: int = 10,
        car_id: int = 0,
    ):
        udp.check_port("sink.port", port)
        confio.require(
            isinstance(car_id, int) and not isinstance(car_id, bool) and 0 <= car_id <= 65535,
            "sink.car_id",
            f"{car_id!r} must be an integer in [0, 65535]",
        )
        self.sender = CommandSender(host, port, load_key(key_file, key_env, "sink"), arm_packets, car_id)

    def send(self, speed: float, steer: float) -> None:
        self.sender.send(speed, steer)

    def stop(self) -> None:
        self.sender.stop()

    def close(self) -> None:
        self.sender.close()


class NullSink:
    def send(self, speed: float, steer: float) -> None:
        pass

    def stop(self) -> None:
        pass

    def close(self) -> None:
        pass


def _pick(spec: dict, path: str, allowed: tuple[str, ...]) -> dict:
    extra = set(spec) - set(allowed) - {"kind"}
    if extra:
        raise confio.ConfigError(f"{path}.{sorted(extra)[0]}: unknown field; expected one of {', '.join(allowed)}")
    return {k: v for k, v in spec.items() if k != "kind"}


def build_source(spec: dict):
    if spec["kind"] == "sim":
        kw = _pick(spec, "source", ("mjcf", "car_pose", "block_pose"))
        confio.require("mjcf" in kw, "source.mjcf", "is required for the sim source")
        return SimSource(**kw)
    if spec["kind"] in MOCAP_KINDS:
        return build_mocap_source(spec)
    fields = ("bind", "port", "fd", "key_file", "key_env", "max_age", "allow_unauthenticated", "filter", "stats_window")
    kw = _pick(spec, "source", fields)
    key = load_key(kw.pop("key_file", None), kw.pop("key_env", None), "source")
    return MocapSource(key=key, **kw)


def build_sink(spec: dict, source):
    if spec["kind"] == "sim":
        return SimSink(source)
    if spec["kind"] == "none":
        return NullSink()
    return UdpSink(**_pick(spec, "sink", ("host", "port", "key_file", "key_env", "arm_packets", "car_id")))


class ControlLoop:
    """Runs ``controller`` on poses from ``source`` at ``rate_hz`` and sends through ``sink``; once
    the push is over, settles for at most ``settle_s`` s (see the module docstring)."""

    def __init__(
        self,
        source,
        sink,
        controller,
        log: CycleLog | None,
        rate_hz: float = 50.0,
        goal: tuple[float, float] = (1.5, 0.0),
        stop_at_goal: bool = True,
        settle_s: float = 0.0,
    ):
        self.source, self.sink, self.controller, self.log = source, sink, controller, log
        self.settle_s = settle_s
        monitor = getattr(controller, "monitor", None)  # the push monitor's radius decides the goal
        self.goal_tolerance = float(getattr(monitor, "goal_tolerance", GOAL_TOLERANCE))
        self.period = 1.0 / rate_hz
        self.goal = (float(goal[0]), float(goal[1]))
        self.stop_at_goal = stop_at_goal
        self.running = True
        self.cycles = self.overruns = self.skipped = self.no_pose = self.non_finite = 0
        self.cycle_times: list[float] = []
        self.lateness: list[float] = []
        self.lost = False  # a cycle's status was "lost"
        self.final_status: str | None = None  # the controller's goal / passed / lost, once seen
        self.last_posed: dict | None = None  # the last logged row with a pose: the goal is judged on it
        self._settling: list[tuple[float, tuple, tuple]] | None = None  # (t, car, block) since the push ended
        self.last_obs: Observation | None = None
        self._reset_done = False
        self._prev = (0.0, 0.0)
        self._skipped_before = 0  # slots skipped since the last cycle: logged with the next one

    def _cycle(self, k: int, slot: float) -> dict:
        start_mono, start_wall = time.monotonic(), time.time()
        pose = self.source.read(start_wall)
        status = "no_pose"
        speed, steer = 0.0, self._prev[1]
        plan_age = None
        row: dict[str, Any] = {"t": start_wall, "cycle": k, "goal_x": self.goal[0], "goal_y": self.goal[1]}
        row["goal_tolerance"] = self.goal_tolerance
        log_fields = getattr(self.source, "log_fields", None)  # motion-capture sources: rate, latency, counts
        if log_fields is not None:
            row.update(log_fields())
        if pose is not None:
            obs = Observation(pose.t, pose.car, pose.block, self.goal, start_wall - pose.t, self._prev)
            self.last_obs = obs
            if not self._reset_done:
                self.controller.reset(obs)
                self._reset_done = True
            if self._settling is None:
                speed, steer = (float(v) for v in self.controller(obs))  # NumPy / JAX scalars too
                status = getattr(self.controller, "status", "ok")
                plan_age = getattr(self.controller, "plan_age", None)  # an MPC's plan: its age
            else:  # the push is over: stop, and watch car and block come to rest
                speed, status = 0.0, "settle"
                self._settling.append((start_wall, pose.car, pose.block))
            if not (math.isfinite(speed) and math.isfinite(steer)):
                self.non_finite += 1
                speed, steer, status = 0.0, 0.0, "controller_non_finite"
            row.update(
                car_x=pose.car[0],
                car_y=pose.car[1],
                car_theta=pose.car[2],
                block_x=pose.block[0],
                block_y=pose.block[1],
                block_theta=pose.block[2],
                pose_age=obs.pose_age,
            )
            self.last_posed = row
        else:
            self.no_pose += 1
            if self.last_obs is not None and self._settling is None:  # poses stopped mid-push: stop, latched, end
                status = self.final_status = "pose_lost"
        if status == "pose_lost":
            self.sink.stop()
        else:
            self.sink.send(speed, steer)
        self._prev = (speed, steer)
        end = time.monotonic()
        cycle_time = end - start_mono
        overrun = end > slot + self.period
        row.update(
            speed=speed,
            steer=steer,
            cycle_time=cycle_time,
            lateness=start_mono - slot,
            overrun=overrun,
            status=status,
            plan_age=plan_age,
            skipped=self._skipped_before,
        )
        self._skipped_before = 0
        self.cycle_times.append(cycle_time)
        self.lateness.append(start_mono - slot)
        if overrun:
            self.overruns += 1
        if status == "lost":
            self.lost = True
        if status in PushMonitor.TERMINAL:
            self.final_status = status
        return row

    def run(self, duration_s: float, max_cycles: int | None = None) -> dict:
        """Runs the loop; always sends a stop at the end (also on exceptions, which propagate)."""
        t0 = time.monotonic()
        k, settle_end = 0, math.inf
        try:
            while (
                self.running and time.monotonic() - t0 < duration_s and (max_cycles is None or self.cycles < max_cycles)
            ):
                slot = t0 + k * self.period
                wait = slot - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                row = self._cycle(self.cycles, slot)
                self.cycles += 1
                if self.log is not None:
                    self.log.write(row)
                if isinstance(self.source, SimSource):
                    self.source.advance(self.period)
                if self.final_status == "pose_lost":
                    break  # blind: the push is over at once
                if self.final_status is not None and self.stop_at_goal:  # at the goal, past it, or lost
                    if self._settling is None:
                        self._settling, settle_end = [], time.monotonic() + self.settle_s
                    if time.monotonic() >= settle_end or self._at_rest():
                        break  # the push is over, car and block at rest (or settle_s passed)
                k += 1
                now = time.monotonic()
                if t0 + k * self.period < now:  # overran: skip to the next future slot
                    nxt = math.ceil((now - t0) / self.period)
                    self.skipped += nxt - k
                    self._skipped_before = nxt - k
                    k = nxt
        finally:
            self.sink.stop()
        return self.stats()

    def _at_rest(self) -> bool:
        """Whether car and block each moved slower than REST_SPEED over the last REST_WINDOW s of
        settling (judged on poses at least that far apart)."""
        if not self._settling:
            return False
        t, car, block = self._settling[-1]
        old = next((p for p in reversed(self._settling) if t - p[0] >= REST_WINDOW), None)
        if old is None:
            return False
        limit = REST_SPEED * (t - old[0])
        return all(math.hypot(a[0] - b[0], a[1] - b[1]) <= limit for a, b in ((car, old[1]), (block, old[2])))

    @property
    def reached_goal(self) -> bool:
        """:func:`pushjax.cyclelog.reached_goal` of the last posed row (the score's definition)."""
        return reached_goal(self.last_posed, self.lost, self.goal_tolerance)

    def stats(self) -> dict:
        obs = self.last_obs
        summary = getattr(self.source, "summary", None)
        planner = getattr(self.controller, "stats", None)  # an MPC's planner: plans, latency, stale cycles
        return {
            "cycles": self.cycles,
            "overruns": self.overruns,
            "skipped_slots": self.skipped,
            "no_pose_cycles": self.no_pose,
            "controller_non_finite": self.non_finite,
            "reached_goal": self.reached_goal,
            "final_status": self.final_status,
            "goal_error": goal_error(self.last_posed) if self.last_posed is not None else None,
            "goal_tolerance": self.goal_tolerance,
            "block": list(obs.block) if obs else None,
            "car": list(obs.car) if obs else None,
            **({"source": summary()} if summary is not None else {}),
            **({"planner": planner()} if callable(planner) else {}),
        }


def run_config(cfg: ControlLoopConfig, emit=lambda e: print(json.dumps(e), flush=True)) -> dict:
    """Builds everything from ``cfg``, runs, and always leaves the car commanded to stop."""
    controller = make_controller(cfg.controller["name"], cfg.controller.get("params"), cfg.rate_hz)
    with contextlib.ExitStack() as cleanup:  # runs every step below even if one of them raises
        cleanup.callback(getattr(controller, "close", lambda: None))  # an MPC's planner thread
        source = build_source(cfg.source)
        cleanup.callback(source.close)
        sink = build_sink(cfg.sink, source)
        cleanup.callback(sink.close)
        cleanup.callback(sink.stop)  # again after the loop's own stop: harmless, and covers early failures
        log = CycleLog(cfg.log["path"], cfg.log.get("format"))
        cleanup.callback(log.close)
        loop = ControlLoop(source, sink, controller, log, cfg.rate_hz, cfg.goal, cfg.stop_at_goal, cfg.settle_s)

        def on_signal(*_):
            loop.running = False

        on_stop_signals(on_signal)
        emit({"event": "ready", "mocap_port": getattr(source, "port", None)})
        if (
            wait_for_pose(source, cfg.pose_wait_s, running=lambda: loop.running) is None
            and cfg.pose_wait_s > 0
            and loop.running
        ):
            emit({"event": "warning", "message": f"no pose within pose_wait_s={cfg.pose_wait_s} s"})
        stats = loop.run(cfg.duration_s, cfg.max_cycles)
        emit({"event": "final", **stats, "log": cfg.log["path"]})
        return stats


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m hardware.control_loop", description=__doc__.splitlines()[0])
    p.add_argument("--config", metavar="FILE.json", help="loop config (defaults when omitted)")
    args = p.parse_args(argv)
    try:
        cfg = confio.load_json(ControlLoopConfig, args.config)
        run_config(cfg)
    except (ValueError, OSError, RuntimeError) as e:  # config, key, port in use, log path, unavailable
        print(f"control_loop: error: {e}", file=sys.stderr)
        return 2
    except Exception:  # noqa: BLE001  (the stop was sent in run_config's finally)
        traceback.print_exc()
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
