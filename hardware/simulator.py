"""Real-time CPU MuJoCo simulator process: the stand-in for the car's motors and the mocap system.

It steps the scene in real time and takes actuator commands over UDP (the packets the car-side
``sim_link`` adapter sends: the same command layout, unauthenticated, latest sequence number wins)
or, with ``vesc``, as the MuSHR ``vesc`` driver takes them, on ROS 1 topics
(:class:`hardware.sim_vesc.SimVesc`: ERPM and servo position, the car's ``ros`` adapter's output,
mapped back to speed and steering). Like the real VESC it has no command timeout: stopping on link
loss is the car side's job.

It publishes the car and block poses ``publish_hz`` times a second as a motion-capture system
would see them (``capture``, :class:`CaptureConfig`: each frame ``delay_s`` after its capture, with
seeded Gaussian noise on position and yaw, and a chance of losing the frame): as the project's pose
packets to ``mocap_host:mocap_port`` (their time is the capture time) and, with ``natnet``, as an
OptiTrack Motive would (:mod:`hardware.mocap.natnet_server`: the loop's ``natnet`` source connects to
``natnet.command_port``; the frames' exposure stamp is the capture time, so the source's latency is
the delay).

``python -m hardware.simulator --config FILE.json``; it prints one JSON line
``{"event": "listening", "port": P, "natnet_port": Q or null, "vesc": {...} or null}`` once ready and
``{"event": "final", ...}`` on exit (the true poses, counts of commands, frames and the VESC's
messages).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import random
import select
import signal
import sys
import threading
import time

from hardware import confio, protocol, udp
from hardware.keys import load_key
from hardware.limits import finite
from hardware.mocap import natnet_server
from hardware.mujoco_sim import MujocoSim
from hardware.sender import PoseSender
from hardware.sim_vesc import VESC_FIELDS, SimVesc


class RealtimeSim:
    """Steps a :class:`hardware.mujoco_sim.MujocoSim` so its time follows a monotonic clock and
    publishes poses every ``1 / publish_hz`` s through ``publisher`` (if any: ``send(car, block)``,
    and ``flush(mono)``, where it has one, on every advance). Thread-safe."""

    def __init__(self, sim, publisher: PoseSender | None = None, publish_hz: float = 100.0, max_lag: float = 0.1):
        self.sim = sim
        self.publisher = publisher
        self.publish_period = 1.0 / publish_hz
        self.max_lag = max_lag
        self._lock = threading.Lock()
        self._t0: float | None = None
        self._next_publish = 0.0
        self.dropped_time = 0.0  # s of wall time skipped because the machine could not keep up

    def set_command(self, speed: float, steer: float) -> None:
        with self._lock:
            self.sim.set_command(speed, steer)

    def advance_to(self, mono: float) -> None:
        """Runs physics up to wall time ``mono`` (skipping ahead if more than ``max_lag`` s behind)."""
        with self._lock:
            if self._t0 is None:
                self._t0 = mono - self.sim.time
                self._next_publish = mono
            behind = (mono - self._t0) - self.sim.time
            if behind > self.max_lag:
                skip = behind - self.max_lag
                self._t0 += skip
                self.dropped_time += skip
                behind = self.max_lag
            n = int(behind / self.sim.timestep)
            if n > 0:
                self.sim.step(n)
            if self.publisher is not None and mono >= self._next_publish:
                car, block = self.sim.poses()
                self.publisher.send(car, block)
                self._next_publish = max(self._next_publish + self.publish_period, mono)
            flush = getattr(self.publisher, "flush", None)  # a delayed capture stream sends what is due
            if flush is not None:
                flush(mono)

    def poses(self):
        with self._lock:
            return self.sim.poses()


@dataclasses.dataclass(frozen=True)
class CaptureConfig:
    """What the simulated motion capture does to each frame: sends it ``delay_s`` s after its capture;
    adds Gaussian noise of ``position_noise_m`` (m, each axis) and ``yaw_noise_rad`` (rad) to each
    body's pose; loses the whole frame with ``drop_probability`` (its number is skipped, so a source
    counts it dropped); ``seed``: of the noise and the drops."""

    delay_s: float = 0.0
    position_noise_m: float = 0.0
    yaw_noise_rad: float = 0.0
    drop_probability: float = 0.0
    seed: int = 0

    def check(self, path: str = "") -> None:
        confio.in_range(f"{path}delay_s", self.delay_s, 0.0, 1.0)
        confio.in_range(f"{path}position_noise_m", self.position_noise_m, 0.0, 0.1)
        confio.in_range(f"{path}yaw_noise_rad", self.yaw_noise_rad, 0.0, 0.5)
        confio.in_range(f"{path}drop_probability", self.drop_probability, 0.0, 0.5)


class CaptureStream:
    """The publisher of :class:`RealtimeSim` for a degraded capture (:class:`CaptureConfig`): each
    ``send`` captures one numbered frame, :meth:`flush` hands the frames that are due to every
    output (``send(number, wall s, mono s, car, block)``, times of capture). ``counts``: frames
    captured, dropped and sent."""

    def __init__(self, cfg: CaptureConfig, outputs):
        self.cfg, self.outputs = cfg, list(outputs)
        self._rng = random.Random(cfg.seed)
        self._queue: list[tuple] = []  # (due mono s, number, wall s, mono s, car, block), due in order
        self.number = 0
        self.counts = {"captured": 0, "dropped": 0, "sent": 0}

    def _noisy(self, pose):
        c = self.cfg
        x, y, th = pose
        if c.position_noise_m > 0:
            x, y = x + self._rng.gauss(0.0, c.position_noise_m), y + self._rng.gauss(0.0, c.position_noise_m)
        if c.yaw_noise_rad > 0:
            th = math.remainder(th + self._rng.gauss(0.0, c.yaw_noise_rad), 2.0 * math.pi)
        return (x, y, th)

    def send(self, car, block) -> None:
        mono, wall = time.monotonic(), time.time()
        self.number += 1
        self.counts["captured"] += 1
        if self.cfg.drop_probability > 0 and self._rng.random() < self.cfg.drop_probability:
            self.counts["dropped"] += 1
            return
        frame = (mono + self.cfg.delay_s, self.number, wall, mono, self._noisy(car), self._noisy(block))
        self._queue.append(frame)
        self.flush(mono)

    def flush(self, mono: float) -> None:
        while self._queue and self._queue[0][0] <= mono:
            _, number, wall, captured, car, block = self._queue.pop(0)
            for out in self.outputs:
                out.send(number, wall, captured, car, block)
            self.counts["sent"] += 1


class PosePacketOutput:
    """Capture frames as the project's pose packets (their time: the capture time; a lost frame
    leaves a gap in the sequence numbers)."""

    def __init__(self, sender: PoseSender):
        self.sender = sender
        self._seq0 = sender.seq

    def send(self, number, wall, mono, car, block) -> None:
        self.sender.seq = self._seq0 + number - 1  # send() adds one: the frame's own number
        self.sender.send(car, block, t=wall)


@dataclasses.dataclass(frozen=True)
class NatNetConfig:
    """The NatNet stream (:mod:`hardware.mocap.natnet_server`). ``command_port``: where clients
    connect (0: a free port, reported as ``natnet_port``); ``version``: the bitstream, ``"3.0"`` to
    ``"4.1"``; ``multicast``: the group (null: unicast to each connected client); ``data_port``: the
    group's port; ``up``: the world's up axis (``"y"``, Motive's default, or ``"z"``); ``car`` /
    ``block``: ``[rigid-body name, ID]``; ``height``: m of the pivots above the floor."""

    command_port: int = natnet_server.COMMAND_PORT
    version: str = "4.1"
    multicast: str | None = None
    data_port: int = natnet_server.DATA_PORT
    up: str = "y"
    car: tuple[str, int] = ("car", 1)
    block: tuple[str, int] = ("block", 2)
    height: float = 0.05

    def check(self, path: str = "") -> None:
        confio.in_range(f"{path}command_port", self.command_port, 0, 65535)
        confio.in_range(f"{path}data_port", self.data_port, 1, 65535)
        versions = [f"{a}.{b}" for a, b in natnet_server.VERSIONS]
        confio.require(
            self.version in versions, f"{path}version", f"{self.version!r} is not one of {', '.join(versions)}"
        )
        confio.require(self.up in ("y", "z"), f"{path}up", f"{self.up!r} must be 'y' or 'z'")
        confio.require(self.car[1] != self.block[1], f"{path}block", "car and block share one rigid-body ID")
        confio.require(self.car[0] != self.block[0], f"{path}block", "car and block share one rigid-body name")
        confio.in_range(f"{path}height", self.height, -10.0, 10.0)


class NatNetOutput:
    """Capture frames as NatNet frames (the exposure stamp is the capture time); answers the
    clients' requests on :meth:`poll`."""

    def __init__(self, cfg: NatNetConfig):
        self.cfg = cfg
        version = tuple(int(v) for v in cfg.version.split("."))
        bodies = {cfg.car[0]: cfg.car[1], cfg.block[0]: cfg.block[1]}
        self.server = natnet_server.NatNetServer(
            bodies, version, udp.LOOPBACK, cfg.command_port, cfg.multicast, cfg.data_port
        )

    def send(self, number, wall, mono, car, block) -> None:
        c = self.cfg
        bodies = [
            natnet_server.RigidBody(rid, *natnet_server.world_pose(*pose, c.up, c.height))
            for rid, pose in ((c.car[1], car), (c.block[1], block))
        ]
        self.server.send(number, bodies, exposure_mono=mono)

    def poll(self) -> None:
        self.server.poll()

    def close(self) -> None:
        self.server.close()


@dataclasses.dataclass(frozen=True)
class SimulatorConfig:
    """``mjcf``: scene file; ``bind``/``port``: actuator input (port 0: any free port);
    ``mocap_host``/``mocap_port``: where pose packets go (None: not published); ``natnet``: a NatNet
    stream (:class:`NatNetConfig`; None: none); ``publish_hz``: capture rate, frames per s;
    ``capture``: delay, noise and drops of the frames (:class:`CaptureConfig`); ``vesc``: take the
    commands from the VESC's ROS topics instead (the arguments of :class:`hardware.sim_vesc.SimVesc`;
    None: UDP only); ``duration_s``: run time bound, s; ``car_pose``/``block_pose``: start poses
    (x m, y m, theta rad)."""

    mjcf: str | None = None
    bind: str = udp.LOOPBACK
    port: int = 0
    mocap_host: str = udp.LOOPBACK
    mocap_port: int | None = None
    mocap_key_file: str | None = None
    mocap_key_env: str | None = None
    publish_hz: float = 100.0
    capture: CaptureConfig = dataclasses.field(default_factory=CaptureConfig)
    natnet: NatNetConfig | None = None
    vesc: dict | None = None
    duration_s: float = 60.0
    car_pose: tuple[float, float, float] | None = None
    block_pose: tuple[float, float, float] | None = None

    def check(self, path: str = "") -> None:
        confio.require(
            self.mjcf is not None, f"{path}mjcf", "is required (write one with `pushjax scene --out FILE.xml`)"
        )
        confio.require(udp.is_loopback(self.bind), f"{path}bind", "the simulator listens on loopback only")
        confio.in_range(f"{path}port", self.port, 0, 65535)
        confio.in_range(f"{path}publish_hz", self.publish_hz, 0.0, 2000.0, lo_open=True)
        confio.in_range(f"{path}duration_s", self.duration_s, 0.0, 86400.0, lo_open=True)
        for key in self.vesc or {}:
            confio.require(
                key in VESC_FIELDS, f"{path}vesc.{key}", f"unknown field; expected one of {', '.join(VESC_FIELDS)}"
            )


def run(cfg: SimulatorConfig, out=sys.stdout) -> dict:
    with contextlib.ExitStack() as cleanup:  # closes whatever was opened, whichever step fails
        sim = MujocoSim(cfg.mjcf, cfg.car_pose, cfg.block_pose)
        outputs, natnet = [], None
        if cfg.mocap_port is not None:
            sender = PoseSender(
                cfg.mocap_host, cfg.mocap_port, load_key(cfg.mocap_key_file, cfg.mocap_key_env, "mocap")
            )
            cleanup.callback(sender.close)
            outputs.append(PosePacketOutput(sender))
        if cfg.natnet is not None:
            natnet = NatNetOutput(cfg.natnet)
            cleanup.callback(natnet.close)
            outputs.append(natnet)
        stream = CaptureStream(cfg.capture, outputs)
        rt = RealtimeSim(sim, stream if outputs else None, cfg.publish_hz)
        vesc = None
        if cfg.vesc is not None:
            vesc = SimVesc(**cfg.vesc)
            cleanup.callback(vesc.close)
        sock = udp.bind_udp(cfg.bind, cfg.port)
        cleanup.callback(sock.close)
        running = [True]
        stop = lambda *_: running.__setitem__(0, False)
        signal.signal(signal.SIGTERM, stop)
        signal.signal(signal.SIGINT, stop)
        listening = {
            "event": "listening",
            "port": sock.getsockname()[1],
            "natnet_port": natnet.server.command_port if natnet is not None else None,
            "vesc": vesc.ready if vesc is not None else None,
        }
        print(json.dumps(listening), file=out, flush=True)
        session, last_seq, commands = None, -1, 0
        start = time.monotonic()
        inputs = [sock] + ([vesc] if vesc is not None else [])
        try:
            while running[0] and time.monotonic() - start < cfg.duration_s:
                readable, _, _ = select.select(inputs, [], [], 0.002)
                if sock in readable:
                    for data in udp.drain(sock):
                        d = protocol.decode_command(data)
                        # the newest car process's session: a restarted car numbers from 1 again
                        if d.ok and (d.packet.session != session or d.packet.seq > last_seq):
                            cmd = d.packet
                            if finite(cmd.speed, cmd.steer):
                                session, last_seq = cmd.session, cmd.seq
                                rt.set_command(cmd.speed, cmd.steer)
                                commands += 1
                if vesc is not None and vesc in readable:
                    command = vesc.poll()
                    if command is not None:
                        rt.set_command(*command)
                        commands += 1
                if natnet is not None:
                    natnet.poll()
                rt.advance_to(time.monotonic())
        finally:
            car, block = rt.poses()
            result = {
                "event": "final",
                "sim_time": sim.time,
                "car": car,
                "block": block,
                "commands": commands,
                "dropped_time": rt.dropped_time,
                "capture": dict(stream.counts),
                "natnet": dict(natnet.server.counts) if natnet is not None else None,
                "vesc": dict(vesc.counts) if vesc is not None else None,
            }
            print(json.dumps(result), file=out, flush=True)
    return result


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m hardware.simulator", description=__doc__.splitlines()[0])
    p.add_argument("--config", required=True, metavar="FILE.json")
    args = p.parse_args(argv)
    try:
        cfg = confio.load_json(SimulatorConfig, args.config)
        run(cfg)
    except (ValueError, OSError) as e:  # a config error, a scene file missing, a port in use, no ROS master
        print(f"simulator: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
