"""CPU MuJoCo model of the car and block, driven by (speed, steer) commands. Needs ``mujoco`` and
numpy only (no JAX): the scene comes as an MJCF file from ``pushjax scene --out FILE.xml``.

Wheeled scene: actuators ``steer_left``, ``steer_right`` (rad) and ``throttle`` (ground speed, m/s).
The bicycle steering angle ``phi`` maps to the two front wheels by Ackermann geometry, with
``t = tan(phi)``: ``left = atan(L t / (L - w t / 2))``, ``right = atan(L t / (L + w t / 2))``,
wheelbase ``L`` and track ``w`` in m. Planar scene: actuators ``vx``, ``vy`` (world m/s) and
``yaw_rate`` (rad/s), set from the bicycle model of the body origin, ``b`` m ahead of the rear axle:
body twist ``(v, b omega, omega)`` with ``omega = v tan(phi) / L``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

WHEELBASE = 0.2965
TRACK = 0.23
REAR_TO_ORIGIN = 0.158


def ackermann(steer: float, wheelbase: float = WHEELBASE, track: float = TRACK) -> tuple[float, float]:
    """Left and right front-wheel angles (rad) for bicycle steering angle ``steer`` (rad)."""
    t = math.tan(steer)
    left = math.atan2(wheelbase * t, wheelbase - 0.5 * track * t)
    right = math.atan2(wheelbase * t, wheelbase + 0.5 * track * t)
    return left, right


def _yaw(quat: np.ndarray) -> float:
    w, x, y, z = (float(q) for q in quat)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _quat_z(theta: float) -> list[float]:
    return [math.cos(0.5 * theta), 0.0, 0.0, math.sin(0.5 * theta)]


class MujocoSim:
    """One CPU MuJoCo scene. ``car_pose`` / ``block_pose``: start poses ``(x, y, theta)`` (m, rad);
    by default :meth:`default_poses` (block at the origin, car 4 cm behind it). Works with the block
    on a free joint or on planar joints (block_x, block_y, block_z, block_yaw), and with the wheeled
    or the planar car."""

    def __init__(
        self,
        mjcf: str | Path,
        car_pose: Sequence[float] | None = None,
        block_pose: Sequence[float] | None = None,
        wheelbase: float = WHEELBASE,
        track: float = TRACK,
        rear_to_origin: float = REAR_TO_ORIGIN,
    ):
        import mujoco  # imported here so the rest of hardware never needs it

        path = Path(mjcf)
        if not path.is_file():
            raise FileNotFoundError(
                f"mjcf: no such scene file '{mjcf}' (write one with `pushjax scene --out FILE.xml`)"
            )
        self._mj = mujoco
        self.model = mujoco.MjModel.from_xml_path(str(path))
        self.data = mujoco.MjData(self.model)
        self.wheelbase, self.track, self.rear_to_origin = wheelbase, track, rear_to_origin
        names = [self.model.actuator(i).name for i in range(self.model.nu)]
        if names[:3] == ["steer_left", "steer_right", "throttle"]:
            self.kind = "wheeled"
        elif names[:3] == ["vx", "vy", "yaw_rate"]:
            self.kind = "planar"
        else:
            raise ValueError(
                f"mjcf: actuators {names} are neither the wheeled (steer_left, steer_right, "
                f"throttle) nor the planar (vx, vy, yaw_rate) car"
            )
        self._car = self.model.body("car").id
        self._block = self.model.body("block").id
        self.speed = 0.0
        self.steer = 0.0
        mujoco.mj_forward(self.model, self.data)  # at qpos0, for the geometry below
        if car_pose is None or block_pose is None:
            default_car, default_block = self.default_poses()
            car_pose = default_car if car_pose is None else car_pose
            block_pose = default_block if block_pose is None else block_pose
        self._place(car_pose, block_pose)
        mujoco.mj_forward(self.model, self.data)

    def _adr(self, name: str) -> int | None:
        try:
            return int(self.model.joint(name).qposadr[0])
        except KeyError:
            return None

    def _block_rest_z(self) -> float:
        """Height (m) of the block body when its lowest geom touches the floor."""
        m = self._mj
        bottoms = []
        for g in range(self.model.ngeom):
            if self.model.geom_bodyid[g] != self._block:
                continue
            size, z = self.model.geom_size[g], self.model.geom_pos[g][2]
            kind = self.model.geom_type[g]
            if kind == m.mjtGeom.mjGEOM_BOX:
                bottoms.append(z - size[2])
            elif kind in (m.mjtGeom.mjGEOM_SPHERE, m.mjtGeom.mjGEOM_CAPSULE):
                bottoms.append(z - size[0] - (size[1] if kind == m.mjtGeom.mjGEOM_CAPSULE else 0.0))
        return -min(bottoms) if bottoms else 0.0

    def default_poses(self, gap: float = 0.04):
        """The thesis' start: block at the origin, heading 0, the bumper face ``gap`` m behind the
        block's rear face, both on the x axis. Returns (car pose, block pose)."""
        try:
            face = float(self.data.site("bumper_face").xpos[0] - self.data.xpos[self._car][0])
        except KeyError:
            face = 0.22
        half = float(self.model.geom("block").size[0])
        return (-(face + gap + half), 0.0, 0.0), (0.0, 0.0, 0.0)

    def _place(self, car_pose, block_pose) -> None:
        qpos = self.data.qpos
        x, y, th = (float(v) for v in car_pose)
        free = self._adr("car")
        if free is not None:
            qpos[free : free + 2] = (x, y)
            qpos[free + 3 : free + 7] = _quat_z(th)
        else:
            for name, v in (("car_x", x), ("car_y", y), ("car_yaw", th)):
                qpos[self._adr(name)] = v
        x, y, th = (float(v) for v in block_pose)
        z = self._block_rest_z()
        free = self._adr("block")
        if free is not None:
            qpos[free : free + 3] = (x, y, z)
            qpos[free + 3 : free + 7] = _quat_z(th)
        else:
            for name, v in (("block_x", x), ("block_y", y), ("block_z", z), ("block_yaw", th)):
                adr = self._adr(name)
                if adr is not None:
                    qpos[adr] = v

    @property
    def time(self) -> float:
        """Simulated time, s."""
        return float(self.data.time)

    @property
    def timestep(self) -> float:
        return float(self.model.opt.timestep)

    def set_command(self, speed: float, steer: float) -> None:
        """Sets the actuators for ``speed`` m/s and ``steer`` rad (finite values only)."""
        if not (math.isfinite(speed) and math.isfinite(steer)):
            raise ValueError(f"set_command: non-finite speed={speed!r} or steer={steer!r}")
        self.speed, self.steer = float(speed), float(steer)
        self._write_ctrl()

    def _write_ctrl(self) -> None:
        ctrl = self.data.ctrl
        if self.kind == "wheeled":
            ctrl[0], ctrl[1] = ackermann(self.steer, self.wheelbase, self.track)
            ctrl[2] = self.speed
        else:  # planar: world-frame velocities of the body origin, re-derived each step
            _, _, th = self.poses()[0]
            omega = self.speed * math.tan(self.steer) / self.wheelbase
            vy_body = self.rear_to_origin * omega
            ctrl[0] = self.speed * math.cos(th) - vy_body * math.sin(th)
            ctrl[1] = self.speed * math.sin(th) + vy_body * math.cos(th)
            ctrl[2] = omega

    def step(self, n: int = 1) -> None:
        """Advances ``n`` physics steps."""
        for _ in range(int(n)):
            if self.kind == "planar":
                self._write_ctrl()
            self._mj.mj_step(self.model, self.data)

    def poses(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """Car and block SE(2) poses ``(x m, y m, theta rad)`` in the world frame."""
        d = self.data
        car = (float(d.xpos[self._car, 0]), float(d.xpos[self._car, 1]), _yaw(d.xquat[self._car]))
        block = (float(d.xpos[self._block, 0]), float(d.xpos[self._block, 1]), _yaw(d.xquat[self._block]))
        return car, block
