"""Real-time CPU MuJoCo simulator process: the stand-in for the car's motors and the mocap system.

It steps the scene in real time, takes actuator commands over UDP (the packets the car-side
``sim_link`` adapter sends: the same command layout, unauthenticated, latest sequence number wins,
and, like the real VESC, no command timeout: stopping on link loss is the car side's job), and
publishes the car and block poses as a motion-capture stream of pose packets.

``python -m hardware.simulator --config FILE.json``; it prints one JSON line
``{"event": "listening", "port": P}`` once ready and ``{"event": "final", ...}`` on exit.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import select
import signal
import sys
import threading
import time

from hardware import confio, protocol, udp
from hardware.keys import load_key
from hardware.limits import finite
from hardware.mujoco_sim import MujocoSim
from hardware.sender import PoseSender


class RealtimeSim:
    """Steps a :class:`hardware.mujoco_sim.MujocoSim` so its time follows a monotonic clock and
    publishes poses every ``1 / publish_hz`` s through ``publisher`` (if any). Thread-safe."""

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

    def poses(self):
        with self._lock:
            return self.sim.poses()


@dataclasses.dataclass(frozen=True)
class SimulatorConfig:
    """``mjcf``: scene file; ``bind``/``port``: actuator input (port 0: any free port);
    ``mocap_host``/``mocap_port``: where poses go (None: not published); ``publish_hz``: pose rate;
    ``duration_s``: run time bound, s; ``car_pose``/``block_pose``: start poses (x m, y m, theta rad)."""

    mjcf: str | None = None
    bind: str = udp.LOOPBACK
    port: int = 0
    mocap_host: str = udp.LOOPBACK
    mocap_port: int | None = None
    mocap_key_file: str | None = None
    mocap_key_env: str | None = None
    publish_hz: float = 100.0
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


def run(cfg: SimulatorConfig, out=sys.stdout) -> dict:
    sim = MujocoSim(cfg.mjcf, cfg.car_pose, cfg.block_pose)
    publisher = None
    if cfg.mocap_port is not None:
        publisher = PoseSender(cfg.mocap_host, cfg.mocap_port, load_key(cfg.mocap_key_file, cfg.mocap_key_env, "mocap"))
    rt = RealtimeSim(sim, publisher, cfg.publish_hz)
    sock = udp.bind_udp(cfg.bind, cfg.port)
    running = [True]
    stop = lambda *_: running.__setitem__(0, False)
    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    print(json.dumps({"event": "listening", "port": sock.getsockname()[1]}), file=out, flush=True)
    session, last_seq, commands = None, -1, 0
    start = time.monotonic()
    try:
        while running[0] and time.monotonic() - start < cfg.duration_s:
            readable, _, _ = select.select([sock], [], [], 0.002)
            if readable:
                for data in udp.drain(sock):
                    d = protocol.decode_command(data)
                    # the newest car process's session: a restarted car numbers from 1 again
                    if d.ok and (d.packet.session != session or d.packet.seq > last_seq):
                        cmd = d.packet
                        if finite(cmd.speed, cmd.steer):
                            session, last_seq = cmd.session, cmd.seq
                            rt.set_command(cmd.speed, cmd.steer)
                            commands += 1
            rt.advance_to(time.monotonic())
    finally:
        sock.close()
        car, block = rt.poses()
        result = {
            "event": "final",
            "sim_time": sim.time,
            "car": car,
            "block": block,
            "commands": commands,
            "dropped_time": rt.dropped_time,
        }
        print(json.dumps(result), file=out, flush=True)
        if publisher is not None:
            publisher.close()
    return result


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m hardware.simulator", description=__doc__.splitlines()[0])
    p.add_argument("--config", required=True, metavar="FILE.json")
    args = p.parse_args(argv)
    try:
        cfg = confio.load_json(SimulatorConfig, args.config)
        run(cfg)
    except (confio.ConfigError, ValueError, FileNotFoundError) as e:
        print(f"simulator: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
