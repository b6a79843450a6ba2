"""A hardware-in-the-loop rehearsal in one command: the real processes push the simulated block.

``python -m hardware.rehearsal [--config FILE.json] [--out DIR]`` (``make rehearsal``) runs, each as
its own process with its logs under ``DIR/logs``:

1. ``roscore`` on a free loopback port (its ROS logs under ``DIR/ros``);
2. the simulator (:mod:`hardware.simulator`): CPU MuJoCo at wall-clock rate, the scene of
   ``pushjax scene``; a simulated VESC (:mod:`hardware.sim_vesc`: a rospy node on the VESC's command
   topics, the car's mapping inverted) drives it; a simulated OptiTrack Motive
   (:mod:`hardware.mocap.natnet_server`) streams the car and block at ``capture_hz`` with the
   ``capture`` delay, noise and drops;
3. the car (:mod:`hardware.car`): the authenticated UDP receiver, watchdog and the ``ros`` adapter,
   whose actuator node publishes ERPM and servo position through that ``roscore``;
4. the control loop (:mod:`hardware.control_loop`): the ``natnet`` pose source, the controller
   (``mpc_stable`` by default) on a path the project's planner plans (``pushjax plan``, from the
   block's start to ``goal``; or the given ``path``), commands to the car over UDP, the cycle log.

When the loop ends (at the goal, or after ``duration_s``) the car, the simulator and ``roscore`` are
stopped in that order; on Ctrl-C, a signal or a failure too, every process is stopped the same way
(the loop first, so its latched stop goes out) and any process still left of theirs is killed by
pid. Then :func:`pushjax.metrics.score_cycle_log` scores the cycle log against the path, and the
summary (success, PTE, DFC, goal error, the loop's rate and overruns, the pose source's rate and
latency, the true final poses from the simulator, each process's exit status) is printed and
written to ``DIR/summary.json``. Exit status: 0 when the push succeeded and the loop's
``reached_goal`` agrees with the score, 1 otherwise, 2 for a setup error, 130 when interrupted.

Config (all fields optional; :class:`RehearsalConfig`)::

    {"goal": [2.0, 0.35], "path": null, "controller": {"name": "mpc_stable", "params": {}},
     "rate_hz": 50, "duration_s": 30, "capture_hz": 120,
     "capture": {"delay_s": 0.01, "position_noise_m": 0.0005, "yaw_noise_rad": 0.003,
                 "drop_probability": 0.01, "seed": 0},
     "natnet_version": "4.1", "mapping": {"preset": "thesis"}, "python": "/usr/bin/python3",
     "mjcf": null, "start_timeout_s": 180, "timeout_s": 600}

Only the orchestration lives here (standard library): the planner, the scene and the score come
from pushjax, through its command line and, for the score, a function-level import.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import secrets
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import time
import xmlrpc.client
from pathlib import Path

from hardware import confio
from hardware.adapters.mushr import load_mapping
from hardware.signals import STOP_SIGNALS
from hardware.simulator import CaptureConfig
from pushjax.cyclelog import read_log

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_GOAL = (2.0, 0.35)  # m: the planner's 2 m push with a 22.5 degree left turn from the origin
KEY_ENV = "PUSHJAX_REHEARSAL_KEY"
SPEED_TOPIC, SERVO_TOPIC = "/car/vesc/commands/motor/speed", "/car/vesc/commands/servo/position"
CAR_LIMITS = {"max_speed": 0.93, "min_steer": -0.38, "max_steer": 0.38, "max_accel": 2.5, "max_steer_rate": 3.2}
INSTALL = "apt-get install ros-core python3-rospy python3-std-msgs python3-genpy python3-genmsg"


@dataclasses.dataclass(frozen=True)
class RehearsalConfig:
    """``goal``: the block's goal (x m, y m; default: the path's end, or :data:`DEFAULT_GOAL`);
    ``path``: ``[[x, y], ...]`` m from the block's start (the origin; null: planned by ``pushjax
    plan`` to ``goal``); ``controller``: the loop's ``{"name", "params"}`` (an MPC also gets the
    path); ``rate_hz``: control rate; ``duration_s``: the push's bound, s; ``capture_hz``: frames
    per s of the simulated motion capture; ``capture``: its delay, noise and drops
    (:class:`hardware.simulator.CaptureConfig`); ``natnet_version``: its NatNet bitstream;
    ``mapping``: the VESC mapping of the car's adapter, inverted by the simulated VESC (the
    ``adapter.mapping`` object, with its ``preset``); ``python``: the ROS interpreter; ``mjcf``: the
    scene (null: written with ``pushjax scene``); ``start_timeout_s``: how long a process may take
    to come up (the loop compiles its MPC first); ``timeout_s``: bound of the whole rehearsal."""

    goal: tuple[float, float] | None = None
    path: tuple[tuple[float, float], ...] | None = None
    controller: dict = dataclasses.field(default_factory=lambda: {"name": "mpc_stable", "params": {}})
    rate_hz: float = 50.0
    duration_s: float = 30.0
    capture_hz: float = 120.0
    capture: CaptureConfig = dataclasses.field(
        default_factory=lambda: CaptureConfig(
            delay_s=0.01, position_noise_m=0.0005, yaw_noise_rad=0.003, drop_probability=0.01, seed=0
        )
    )
    natnet_version: str = "4.1"
    mapping: dict = dataclasses.field(default_factory=lambda: {"preset": "thesis"})
    python: str = "/usr/bin/python3"
    mjcf: str | None = None
    start_timeout_s: float = 180.0
    timeout_s: float = 600.0

    def check(self, path: str = "") -> None:
        if self.goal is not None:
            for i, g in enumerate(self.goal):
                confio.in_range(f"{path}goal[{i}]", g, -100.0, 100.0)
        if self.path is not None:
            confio.require(len(self.path) >= 2, f"{path}path", "needs at least two points")
            for i, (x, y) in enumerate(self.path):
                confio.in_range(f"{path}path[{i}][0]", x, -100.0, 100.0)
                confio.in_range(f"{path}path[{i}][1]", y, -100.0, 100.0)
            confio.require(
                math.hypot(*self.path[0]) <= 0.05,
                f"{path}path[0]",
                f"{list(self.path[0])} is not the block's start (the origin, within 5 cm)",
            )
        confio.require(isinstance(self.controller.get("name"), str), f"{path}controller.name", "is required")
        confio.in_range(f"{path}rate_hz", self.rate_hz, 1.0, 500.0)
        confio.in_range(f"{path}duration_s", self.duration_s, 0.0, 3600.0, lo_open=True)
        confio.in_range(f"{path}capture_hz", self.capture_hz, 1.0, 1000.0)
        confio.in_range(f"{path}start_timeout_s", self.start_timeout_s, 1.0, 3600.0)
        confio.in_range(f"{path}timeout_s", self.timeout_s, 10.0, 86400.0)
        load_mapping(self.mapping)  # refuses a bad mapping, naming the field

    def goal_xy(self) -> tuple[float, float]:
        if self.goal is not None:
            return (float(self.goal[0]), float(self.goal[1]))
        return tuple(map(float, self.path[-1])) if self.path is not None else DEFAULT_GOAL


class RehearsalError(RuntimeError):
    """A process failed to start or ended badly; the message names it and its log."""


class Interrupted(Exception):
    """A stop signal (Ctrl-C, SIGTERM, SIGHUP) arrived."""


def ros_missing(python: str = "/usr/bin/python3") -> str | None:
    """Why the ROS 1 pieces cannot run here (None: they can)."""
    if shutil.which("roscore") is None:
        return f"roscore not found: {INSTALL}"
    if not (os.path.isfile(python) and os.access(python, os.X_OK)):
        return f"no ROS interpreter at {python}"
    probe = subprocess.run([python, "-c", "import rospy, std_msgs.msg"], capture_output=True, timeout=60)
    return None if probe.returncode == 0 else f"rospy not importable by {python}: {INSTALL}"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_time(pid: int) -> int | None:
    """The kernel's start time of ``pid`` (clock ticks since boot; None when it is gone)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return int(stat.rsplit(")", 1)[1].split()[19])


def descendants(pids) -> dict[int, int]:
    """{pid: start time} of every living process below ``pids`` (read from /proc)."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            ppid = int(Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        children.setdefault(ppid, []).append(int(entry))
    found, todo = {}, list(pids)
    while todo:
        for child in children.get(todo.pop(), []):
            start = _start_time(child)
            if child not in found and start is not None:
                found[child] = start
                todo.append(child)
    return found


class Child:
    """One process of the rehearsal, in a session of its own (a terminal's Ctrl-C reaches only the
    rehearsal, which stops the processes in order); stdout and stderr go to ``logs/NAME.out`` and
    ``logs/NAME.err``, and stdout's JSON lines are its events."""

    def __init__(self, name: str, argv: list[str], logs: Path, env: dict, stopping):
        self.name, self.stopping = name, stopping
        self.out, self.err = logs / f"{name}.out", logs / f"{name}.err"
        with open(self.out, "wb") as out, open(self.err, "wb") as err:
            self.popen = subprocess.Popen(
                argv, stdin=subprocess.DEVNULL, stdout=out, stderr=err, env=env, cwd=ROOT, start_new_session=True
            )
        self.started = _start_time(self.popen.pid)

    def events(self) -> list[dict]:
        out = []
        for line in self.out.read_text(errors="replace").splitlines():
            try:
                e = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(e, dict) and "event" in e:
                out.append(e)
        return out

    def event(self, name: str) -> dict | None:
        return next((e for e in self.events() if e["event"] == name), None)

    def wait_event(self, name: str, timeout: float) -> dict:
        """Its first ``name`` event; raises RehearsalError when it exits first or ``timeout`` s pass."""
        end = time.monotonic() + timeout
        while True:
            e = self.event(name)
            if e is not None:
                return e
            if self.stopping():
                raise Interrupted
            if self.popen.poll() is not None:
                e = self.event(name)  # written just before it exited
                if e is not None:
                    return e
                raise RehearsalError(f"{self.name} exited with status {self.popen.returncode}: {self.tail()}")
            if time.monotonic() > end:
                raise RehearsalError(f"{self.name}: no '{name}' within {timeout:g} s: {self.tail()}")
            time.sleep(0.05)

    def wait_exit(self, timeout: float) -> int:
        end = time.monotonic() + timeout
        while self.popen.poll() is None:
            if self.stopping():
                raise Interrupted
            if time.monotonic() > end:
                raise RehearsalError(f"{self.name} still running after {timeout:g} s: {self.tail()}")
            time.sleep(0.05)
        return self.popen.returncode

    def tail(self, n: int = 1200) -> str:
        text = self.err.read_text(errors="replace").strip()
        return f"...{text[-n:]} (log: {self.err})" if text else f"(log: {self.err})"

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 15.0, group: bool = False) -> int:
        """Sends ``sig`` (to its process group with ``group``), waits ``timeout`` s, then kills the
        group; returns the exit status (negative: the signal that ended it)."""
        if self.popen.poll() is None:
            try:
                (os.killpg if group else os.kill)(self.popen.pid, sig)
            except ProcessLookupError:
                pass
            try:
                self.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(self.popen.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                self.popen.wait(10.0)
        return self.popen.returncode


class Rehearsal:
    """The processes of one rehearsal in ``out`` (see the module docstring); :meth:`run` returns the
    summary."""

    def __init__(self, cfg: RehearsalConfig, out: Path, say=print):
        self.cfg, self.out, self.say = cfg, out, say
        self.logs = out / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        (out / "configs").mkdir(exist_ok=True)
        self.children: dict[str, Child] = {}
        self.stop_signal: int | None = None
        self.t0 = time.monotonic()
        port = free_port()
        self.env = {k: v for k, v in os.environ.items() if k != "ROS_HOSTNAME"}
        self.env.update(
            ROS_MASTER_URI=f"http://127.0.0.1:{port}/",
            ROS_IP="127.0.0.1",
            ROS_HOME=str(out / "ros"),
            PYTHONPATH=os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p),
            PYTHONUNBUFFERED="1",
        )
        self.env[KEY_ENV] = secrets.token_hex(16)  # the link's key, for this run only; never written out
        # as `make` does: compiled XLA programs persist, so a second rehearsal skips the MPC's compile
        self.env.setdefault("JAX_COMPILATION_CACHE_DIR", str(ROOT / ".jax_cache"))
        self.env.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
        self.master_port = port

    def stopping(self) -> bool:
        return self.stop_signal is not None or time.monotonic() - self.t0 > self.cfg.timeout_s

    def _start(self, name: str, argv: list[str]) -> Child:
        child = Child(name, argv, self.logs, self.env, self.stopping)
        self.children[name] = child
        return child

    def _write(self, name: str, data: dict) -> str:
        path = self.out / "configs" / f"{name}.json"
        path.write_text(json.dumps(data, indent=1))
        return str(path)

    def _wait_master(self, core: Child) -> None:
        proxy, end = xmlrpc.client.ServerProxy(self.env["ROS_MASTER_URI"]), time.monotonic() + self.cfg.start_timeout_s
        while True:
            try:
                proxy.getPid("/pushjax_rehearsal")
                return
            except OSError:
                if self.stopping():
                    raise Interrupted from None
                if core.popen.poll() is not None or time.monotonic() > end:
                    raise RehearsalError(f"roscore did not come up: {core.tail()}") from None
                time.sleep(0.1)

    def _plan(self, planner: Child) -> list[list[float]]:
        code = planner.wait_exit(self.cfg.start_timeout_s)
        text = planner.out.read_text().strip()
        plan = json.loads(text.splitlines()[-1]) if text else {}
        if code != 0 or not plan.get("found"):
            raise RehearsalError(
                f"the planner found no path to {self.cfg.goal_xy()}: {plan.get('message')} {planner.tail()}"
            )
        (self.out / "plan.json").write_text(json.dumps(plan))
        return plan["block_path"]

    def run(self) -> dict:
        cfg, py = self.cfg, sys.executable
        goal = cfg.goal_xy()
        mapping = load_mapping(cfg.mapping)
        self.say(f"rehearsal: out {self.out}, ROS master {self.env['ROS_MASTER_URI']}")
        core = self._start("roscore", ["roscore", "-p", str(self.master_port)])
        scene = cfg.mjcf
        if scene is None:
            scene = str(self.out / "scene.xml")
            scene_cli = self._start("scene", [py, "-m", "pushjax.cli", "scene", "--out", scene])
        planner = None
        if cfg.path is None:  # the project's lattice planner, from the block's start (the origin, heading +x)
            argv = [py, "-m", "pushjax.cli", "plan", "--start", "0", "0", "0", "--goal", *map(str, goal), "--json"]
            planner = self._start("plan", argv)
        self._wait_master(core)
        if cfg.mjcf is None and scene_cli.wait_exit(cfg.start_timeout_s) != 0:
            raise RehearsalError(f"pushjax scene failed: {scene_cli.tail()}")
        vesc = {
            "speed_topic": SPEED_TOPIC,
            "servo_topic": SERVO_TOPIC,
            "mapping": cfg.mapping,
            "python": cfg.python,
            "node_name": "pushjax_rehearsal_vesc",
        }
        sim_cfg = {
            "mjcf": scene,
            "port": 0,
            "publish_hz": cfg.capture_hz,
            "capture": dataclasses.asdict(cfg.capture),
            "natnet": {"command_port": 0, "version": cfg.natnet_version, "up": "y"},
            "vesc": vesc,
            "duration_s": cfg.timeout_s,
        }
        sim = self._start("simulator", [py, "-m", "hardware.simulator", "--config", self._write("simulator", sim_cfg)])
        natnet_port = sim.wait_event("listening", cfg.start_timeout_s)["natnet_port"]
        lo, hi = mapping.steer_range()
        limits = {
            **CAR_LIMITS,
            "min_steer": max(CAR_LIMITS["min_steer"], lo),
            "max_steer": min(CAR_LIMITS["max_steer"], hi),
        }
        car_cfg = {
            "port": 0,
            "key_env": KEY_ENV,
            "receiver": {"timeout": 0.2, "max_age": 0.1, "limits": limits},
            "tick_hz": 100,
            "adapter": {
                "kind": "ros",
                "publish": "vesc",
                "speed_topic": SPEED_TOPIC,
                "servo_topic": SERVO_TOPIC,
                "timeout": 0.2,
                "mapping": cfg.mapping,
                "python": cfg.python,
                "node_name": "pushjax_rehearsal_actuator",
            },
        }
        car = self._start("car", [py, "-m", "hardware.car", "--config", self._write("car", car_cfg)])
        car_port = car.wait_event("listening", cfg.start_timeout_s)["port"]
        path = [list(map(float, p)) for p in cfg.path] if cfg.path is not None else self._plan(planner)
        controller = {"name": cfg.controller["name"], "params": dict(cfg.controller.get("params") or {})}
        if controller["name"].startswith("mpc_"):
            controller["params"].setdefault("path", [p[:2] for p in path])
        log_path = self.out / "cycle_log.csv"
        loop_cfg = {
            "rate_hz": cfg.rate_hz,
            "duration_s": cfg.duration_s,
            "goal": list(goal),
            "pose_wait_s": 20.0,
            "source": {
                "kind": "natnet",
                "server": "127.0.0.1",
                "local": "127.0.0.1",
                "multicast": None,
                "command_port": natnet_port,
                "data_port": 0,
                "frame": {"up": "y"},
                "bodies": {"car": {"name": "car"}, "block": {"name": "block"}},
                "max_age": 0.1,
            },
            "sink": {"kind": "udp", "port": car_port, "key_env": KEY_ENV},
            "controller": controller,
            "log": {"path": str(log_path)},
        }
        self.say(f"rehearsal: processes up after {time.monotonic() - self.t0:.1f} s; the loop builds its controller")
        loop = self._start("loop", [py, "-m", "hardware.control_loop", "--config", self._write("loop", loop_cfg)])
        loop.wait_event("ready", cfg.start_timeout_s)
        loop_final = loop.wait_event("final", cfg.start_timeout_s + cfg.duration_s + 30.0)
        loop_code = loop.wait_exit(30.0)
        self.say(f"rehearsal: the loop ended ({loop_final.get('final_status')}); stopping the car and the simulator")
        return {"path": path, "goal": goal, "loop_final": loop_final, "loop_code": loop_code, "log": log_path}

    def shutdown(self) -> dict:
        """Stops every process (the loop first: its stop goes out; roscore last), kills what is left
        of theirs, and returns {name: exit status} plus the orphans killed."""
        below = descendants(c.popen.pid for c in self.children.values())
        codes = {}
        for name in ("loop", "plan", "scene", "car", "simulator"):
            if name in self.children:
                codes[name] = self.children[name].stop(signal.SIGTERM)
        if "roscore" in self.children:
            codes["roscore"] = self.children["roscore"].stop(signal.SIGINT, group=True)
        orphans = []
        end = time.monotonic() + 5.0
        while True:  # nodes leave when their parent's pipe closes: give them a moment, then kill by pid
            alive = {p: s for p, s in below.items() if _start_time(p) == s}
            if not alive or time.monotonic() > end:
                break
            time.sleep(0.1)
        for pid in alive:
            try:
                os.kill(pid, signal.SIGKILL)
                orphans.append(pid)
            except ProcessLookupError:
                pass
        return {"exit": codes, "orphans_killed": orphans}


def summarize(cfg: RehearsalConfig, result: dict, children: dict[str, Child]) -> dict:
    """The rehearsal's summary: the score of its cycle log and what each process reported."""
    from pushjax.metrics import score_cycle_log  # the thesis' metrics (loads JAX): only at the end

    path, goal, final = result["path"], result["goal"], result["loop_final"]
    score = score_cycle_log(result["log"], reference=path)
    rows = read_log(result["log"])
    posed = [r for r in rows if r.get("car_x") is not None]
    times = [r["t"] for r in rows]
    # the rate from the second cycle on: the first one builds the MPC's programs (seconds on a CPU)
    later = times[1:]
    achieved = (len(later) - 1) / (later[-1] - later[0]) if len(later) > 1 and later[-1] > later[0] else None
    steady = [r for r in posed if r["t"] >= times[0] + 1.0 + rows[0]["cycle_time"]]  # a full stats window in
    rates = [r["pose_rate_hz"] for r in steady if r.get("pose_rate_hz") is not None]
    latencies = [r["pose_latency"] for r in steady if r.get("pose_latency") is not None]
    sim = children["simulator"].event("final") if "simulator" in children else None
    car = children["car"].event("final") if "car" in children else None
    true_error = math.hypot(sim["block"][0] - goal[0], sim["block"][1] - goal[1]) if sim else None
    length = sum(math.dist(a[:2], b[:2]) for a, b in zip(path[:-1], path[1:]))
    source = final.get("source") or {}
    return {
        "success": score["success"],
        "reached_goal": final["reached_goal"],
        "agree": score["success"] == final["reached_goal"],
        "final_status": final["final_status"],
        "goal_error_m": score["goal_error_m"],
        "goal_tolerance_m": score["goal_tolerance_m"],
        "true_goal_error_m": true_error,
        "pte_m": score["pte_m"],
        "dfc_m": score["dfc_m"],
        "reached_end": score["reached_end"],
        "lost_contact": score["lost_contact"],
        "path": {"source": "given" if cfg.path is not None else "planner", "length_m": length, "goal": list(goal)},
        "controller": cfg.controller["name"],
        "loop": {
            "rate_hz": cfg.rate_hz,
            "achieved_hz": achieved,
            "cycles": final["cycles"],
            "overruns": final["overruns"],
            "skipped_slots": final["skipped_slots"],
            "no_pose_cycles": final["no_pose_cycles"],
            "cycle_ms_p50": score["cycle_ms_p50"],
            "cycle_ms_p99": score["cycle_ms_p99"],
            "first_cycle_ms": 1e3 * rows[0]["cycle_time"],
            "push_s": times[-1] - times[0] if len(times) > 1 else 0.0,
        },
        "pose_source": {
            "kind": source.get("kind"),
            "rate_hz": statistics.median(rates) if rates else None,
            "latency_ms": 1e3 * statistics.median(latencies) if latencies else None,
            **{
                k: (source.get("car") or {}).get(k)
                for k in ("received", "accepted", "old", "dropped", "rejected", "invalid")
            },
        },
        "capture": {"rate_hz": cfg.capture_hz, **dataclasses.asdict(cfg.capture), **((sim or {}).get("capture") or {})},
        "simulator": {k: sim.get(k) for k in ("car", "block", "sim_time", "commands", "dropped_time", "vesc")}
        if sim
        else None,
        "car": {k: car.get(k) for k in ("counts", "trips", "state", "replaced_non_finite")} if car else None,
    }


def _print_summary(s: dict, say) -> None:
    loop, src = s["loop"], s["pose_source"]

    def f(v, scale=1.0, fmt=".1f"):
        return "-" if v is None else format(v * scale, fmt)

    say(
        f"rehearsal: {'SUCCESS' if s['success'] else 'FAILURE'} ({s['final_status']}; the loop's reached_goal "
        f"{'agrees' if s['agree'] else 'DISAGREES'}): goal error {f(s['goal_error_m'], 100, '.2f')} cm "
        f"(tolerance {f(s['goal_tolerance_m'], 100)} cm; true {f(s['true_goal_error_m'], 100, '.2f')} cm), "
        f"PTE {f(s['pte_m'], 100, '.2f')} cm, DFC {f(s['dfc_m'], 100, '.2f')} cm"
    )
    say(
        f"  loop: {loop['cycles']} cycles at {f(loop['achieved_hz'])} Hz of {loop['rate_hz']:g} "
        f"({loop['push_s']:.1f} s), {loop['overruns']} overruns, {loop['skipped_slots']} slots skipped, "
        f"cycle p50 {f(loop['cycle_ms_p50'], 1, '.2f')} ms, p99 {f(loop['cycle_ms_p99'], 1, '.2f')} ms "
        f"(the first, which compiles: {f(loop['first_cycle_ms'], 1, '.0f')} ms)"
    )
    say(
        f"  poses ({src['kind']}, car): {f(src['rate_hz'])} Hz accepted, latency {f(src['latency_ms'], 1, '.1f')} ms; "
        f"{src['received']} received, {src['accepted']} accepted, {src['old']} old, {src['dropped']} dropped, "
        f"{src['rejected']} rejected, {src['invalid']} invalid"
    )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m hardware.rehearsal", description=__doc__.splitlines()[0])
    p.add_argument("--config", metavar="FILE.json", help="rehearsal config (defaults when omitted)")
    p.add_argument("--out", default="results/rehearsal", metavar="DIR", help="logs, configs, summary.json")
    args = p.parse_args(argv)
    say = lambda text: print(text, flush=True)
    try:
        cfg = confio.load_json(RehearsalConfig, args.config)
        missing = ros_missing(cfg.python)
        if missing:
            raise confio.ConfigError(f"ROS 1 is needed for the rehearsal: {missing}")
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
    except (ValueError, OSError) as e:
        print(f"rehearsal: error: {e}", file=sys.stderr)
        return 2
    rehearsal = Rehearsal(cfg, out, say)

    def on_signal(sig, _frame):
        rehearsal.stop_signal = sig

    for sig in STOP_SIGNALS:
        signal.signal(sig, on_signal)
    result, error, summary = None, None, None
    try:
        result = rehearsal.run()
    except Interrupted:
        error = "interrupted" if rehearsal.stop_signal is not None else f"timed out after {cfg.timeout_s:g} s"
    except (RehearsalError, OSError, ValueError) as e:
        error = str(e)
    finally:
        stopped = rehearsal.shutdown()
    if result is not None and result["log"].is_file():
        try:
            summary = summarize(cfg, result, rehearsal.children)
        except (ValueError, KeyError, TypeError) as e:
            error = f"could not score the cycle log: {e}"
    summary = {**(summary or {"success": False}), "error": error, "processes": stopped, "out": str(out)}
    summary["wall_s"] = time.monotonic() - rehearsal.t0
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    if error:
        say(f"rehearsal: error: {error}")
    if "loop" in summary:
        _print_summary(summary, say)
    say(f"rehearsal: processes ended {stopped['exit']}; orphans killed: {stopped['orphans_killed'] or 'none'}")
    say(f"rehearsal: summary {out / 'summary.json'}, logs {out / 'logs'} ({summary['wall_s']:.0f} s)")
    if rehearsal.stop_signal is not None:
        return 130
    return 0 if summary.get("success") and summary.get("agree") and not error else 1


if __name__ == "__main__":
    sys.exit(main())
