"""Simulator adapters: drive CPU MuJoCo in this process, or the simulator process over UDP."""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence

from hardware import udp
from hardware.adapters.base import Adapter
from hardware.keys import load_key
from hardware.mujoco_sim import MujocoSim
from hardware.sender import CommandSender, PoseSender
from hardware.simulator import RealtimeSim


class SimLinkAdapter(Adapter):
    """Forwards each applied command to ``python -m hardware.simulator`` at ``host:port`` (the stand-in
    for the serial line to the VESC). A stop is sent as speed 0 with the steering held."""

    name = "sim_link"

    def __init__(self, host: str = udp.LOOPBACK, port: int = 47030):
        udp.check_port("adapter.port", port)
        self._sender = CommandSender(host, port, key=None, arm_packets=0)

    def apply(self, speed: float, steer: float, stopped: bool) -> None:
        self._sender.send(0.0 if stopped else speed, steer)

    def close(self) -> None:
        self._sender.send(0.0, 0.0)
        self._sender.close()


class MujocoAdapter(Adapter):
    """Drives CPU MuJoCo from the MJCF file ``mjcf`` in this process: a thread steps the scene in real
    time and, with ``mocap_port``, publishes the poses as a motion-capture stream to
    ``mocap_host:mocap_port``. ``car_pose``/``block_pose``: start poses (x m, y m, theta rad)."""

    name = "mujoco"

    def __init__(
        self,
        mjcf: str,
        mocap_host: str = udp.LOOPBACK,
        mocap_port: int | None = None,
        mocap_key_file: str | None = None,
        mocap_key_env: str | None = None,
        publish_hz: float = 100.0,
        car_pose: Sequence[float] | None = None,
        block_pose: Sequence[float] | None = None,
    ):
        if mocap_port is not None:
            udp.check_port("adapter.mocap_port", mocap_port)
        sim = MujocoSim(mjcf, car_pose, block_pose)
        publisher = None
        if mocap_port is not None:
            publisher = PoseSender(mocap_host, mocap_port, load_key(mocap_key_file, mocap_key_env, "mocap"))
        self.rt = RealtimeSim(sim, publisher, publish_hz)
        self._publisher = publisher
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mujoco-adapter", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.rt.advance_to(time.monotonic())
            self._stop.wait(0.002)

    def apply(self, speed: float, steer: float, stopped: bool) -> None:
        self.rt.set_command(0.0 if stopped else speed, steer)

    def poses(self):
        """Car and block poses (x m, y m, theta rad) now."""
        return self.rt.poses()

    def close(self) -> None:
        self.rt.set_command(0.0, 0.0)
        self._stop.set()
        self._thread.join(timeout=2.0)
        if self._publisher is not None:
            self._publisher.close()
