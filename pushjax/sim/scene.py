"""MJCF scene of the MuSHR car with a flat bumper and a block, built from a frozen config.

Frames: the world z axis points up; the car's body origin sits between its axles with +x forward.
The bumper's front face lies ``bumper_offset`` m ahead of the origin, centred on the car's axis.
Only explicitly listed contact pairs collide (wheels-floor, block-floor, block-bumper), so every
friction value below is the effective value of its pair, not MuJoCo's max of two geoms.
"""

from __future__ import annotations

import dataclasses
import math

from pushjax.car import CarParams
from pushjax.config import ConfigError, Validated, param

# Uniform pressure on a square of side a: c = m_max / (mu N) = a (sqrt 2 + ln(1 + sqrt 2)) / 6.
UNIFORM_SQUARE_C = (math.sqrt(2.0) + math.log(1.0 + math.sqrt(2.0))) / 6.0


_MJCF_INTEGRATOR = {"euler": "Euler", "implicitfast": "implicitfast"}  # MJCF's own spelling


@dataclasses.dataclass(frozen=True)
class PhysicsConfig(Validated):
    """MuJoCo solver options (the original work used dt 0.002, Newton, elliptic cones)."""

    timestep: float = param(0.002, lo=1e-5, hi=0.05, doc="physics step, s")
    iterations: int = param(4, lo=1, hi=100, doc="constraint solver iterations (fixed cost under vmap)")
    ls_iterations: int = param(8, lo=1, hi=100, doc="line-search iterations")
    solver: str = param("newton", choices=("newton", "cg"))
    cone: str = param("elliptic", choices=("elliptic", "pyramidal"))
    impratio: float = param(1.0, lo=0.01, hi=100.0, lo_open=False)
    integrator: str = param("implicitfast", choices=("euler", "implicitfast"))


@dataclasses.dataclass(frozen=True)
class SceneConfig(Validated):
    """Every physical quantity of the pushing scene. Defaults follow the thesis."""

    car: CarParams = param(CarParams())
    car_model: str = param(
        "wheeled",
        choices=("wheeled", "planar"),
        doc="wheeled: MuSHR car on four sphere wheels; planar: body driven along the bicycle model",
    )
    chassis_mass: float = param(3.54, lo=0.1, hi=100.0, doc="kg")
    chassis_size: tuple[float, float, float] = param(
        (0.44, 0.19, 0.05), doc="length, width, height of the chassis box, m"
    )
    wheel_mass: float = param(0.08, lo=0.001, hi=10.0, doc="kg per wheel")
    wheel_friction: float = param(1.0, lo=0.0, hi=5.0, lo_open=True, doc="wheel-floor sliding friction")
    steer_kp: float = param(30.0, lo=0.0, lo_open=True, doc="steering servo stiffness, N m / rad")
    throttle_kv: float = param(150.0, lo=0.0, lo_open=True, doc="throttle gain on ground speed, N / (m/s)")
    throttle_force: float = param(
        12.0, lo=0.0, lo_open=True, doc="throttle force limit, N (about 2.5 m/s^2 of acceleration plus a block)"
    )
    planar_tau: float = param(0.02, lo=1e-4, hi=1.0, doc="planar car: velocity tracking time constant, s")
    bumper_length: float = param(0.225, lo=0.01, hi=2.0, doc="bumper length across the car, m")
    bumper_thickness: float = param(0.01, lo=0.001, hi=0.2, doc="m")
    bumper_height: float = param(0.07, lo=0.005, hi=0.5, doc="m")
    bumper_mass: float = param(0.05, lo=1e-3, hi=10.0, doc="kg")
    bumper_spring: float = param(
        20.0, lo=0.0, lo_open=True, doc="vertical spring of the floating bumper, N/m (see build_mjcf)"
    )
    bumper_offset: float = param(0.22, lo=0.0, hi=2.0, doc="front face of the bumper ahead of the car origin, m")
    block_side: float = param(0.1, lo=0.01, hi=1.0, doc="side of the cube, m")
    block_mass: float = param(0.5, lo=0.001, hi=100.0, doc="kg")
    friction_block_ground: float = param(0.5, lo=0.0, hi=5.0, lo_open=True, doc="effective pair value")
    friction_block_bumper: float = param(0.5, lo=0.0, hi=5.0, lo_open=True, doc="effective pair value")
    block_support: str = param(
        "feet",
        choices=("box", "feet"),
        doc="box: the cube's own 4 corners; feet: spheres on a circle matching uniform pressure",
    )
    block_joints: str = param(
        "planar",
        choices=("planar", "free"),
        doc="planar: x, y, z slides + yaw hinge (no tipping, thesis' planar pushing); free: 6-DOF",
    )
    feet_count: int = param(8, lo=3, hi=64)
    feet_radius: float = param(0.004, lo=1e-4, hi=0.05, doc="m")
    feet_circle_radius: float | None = param(
        None, lo=0.0, lo_open=True, doc="m; None: uniform-pressure value 0.3826 * block_side"
    )
    physics: PhysicsConfig = param(PhysicsConfig())

    def _check(self):
        if self.block_side > self.bumper_length:
            raise ConfigError(
                f"block_side={self.block_side} is wider than bumper_length="
                f"{self.bumper_length}: the block must fit on the bumper"
            )
        if any((not isinstance(s, float)) or s <= 0 or not math.isfinite(s) for s in self.chassis_size):
            raise ConfigError(f"chassis_size={self.chassis_size} must hold three positive lengths")
        if self.feet_circle_radius is not None and self.feet_circle_radius > 0.5 * self.block_side:
            raise ConfigError(
                f"feet_circle_radius={self.feet_circle_radius} must lie inside the block "
                f"(<= block_side / 2 = {0.5 * self.block_side})"
            )

    @property
    def support_radius(self) -> float:
        """Radius of the circle of sphere feet, m (uniform-pressure c by default)."""
        if self.feet_circle_radius is not None:
            return self.feet_circle_radius
        return UNIFORM_SQUARE_C * self.block_side


PRESETS = ("thesis", "original")


def preset(name: str) -> SceneConfig:
    """``thesis``: the thesis' scene (defaults). ``original``: the original code's scene
    (0.2 m block of 0.5 kg, friction 1.0 on both pairs, block on its own box corners)."""
    if name == "thesis":
        return SceneConfig()
    if name == "original":
        return SceneConfig(
            block_side=0.2, block_mass=0.5, friction_block_ground=1.0, friction_block_bumper=1.0, block_support="box"
        )
    raise ConfigError(f"unknown scene preset '{name}'; expected one of {', '.join(PRESETS)}")


def _f(x: float) -> str:
    return f"{x:.6g}"


def _pair_friction(mu: float) -> str:
    """A contact pair's five friction coefficients: sliding ``mu`` both ways, torsional and rolling small."""
    return _v(mu, mu, 0.005, 0.0001, 0.0001)


def _v(*xs: float) -> str:
    return " ".join(_f(x) for x in xs)


def _wheel_bodies(cfg: SceneConfig) -> tuple[str, list[str], list[str]]:
    """Bodies of the four wheels, the names of the spin joints, and the wheel geoms."""
    car = cfg.car
    r = car.wheel_radius
    x_rear = -car.rear_to_origin
    x_front = car.wheelbase - car.rear_to_origin
    half = 0.5 * car.track
    spin = (
        f'<joint name="{{n}}_spin" type="hinge" axis="0 1 0" damping="0.0002" armature="0.0005"/>'
        f'<geom name="{{n}}" type="sphere" size="{_f(r)}" mass="{_f(cfg.wheel_mass)}" '
        f'contype="0" conaffinity="0" rgba="0.1 0.1 0.1 1"/>'
    )
    # The inner wheel of an Ackermann pair turns more than the bicycle angle; leave room for it.
    steer_range = (
        math.atan(car.wheelbase * math.tan(car.max_steer) / (car.wheelbase - half * math.tan(car.max_steer))) + 0.02
    )
    out, joints, geoms = [], [], []
    for side, y in (("left", half), ("right", -half)):
        name = f"front_{side}"
        out.append(
            f'<body name="{name}_steer" pos="{_v(x_front, y, 0)}">'
            f'<inertial pos="0 0 0" mass="0.02" diaginertia="1e-5 1e-5 1e-5"/>'
            f'<joint name="{name}_steer" type="hinge" axis="0 0 1" range="{_v(-steer_range, steer_range)}" '
            f'limited="true" damping="0.05" armature="0.001"/>'
            f'<body name="{name}">' + spin.format(n=name) + "</body></body>"
        )
        joints.append(f"{name}_spin")
        geoms.append(name)
    for side, y in (("left", half), ("right", -half)):
        name = f"rear_{side}"
        out.append(f'<body name="{name}" pos="{_v(x_rear, y, 0)}">' + spin.format(n=name) + "</body>")
        joints.append(f"{name}_spin")
        geoms.append(name)
    return "".join(out), joints, geoms


def _block_body(cfg: SceneConfig) -> tuple[str, list[str]]:
    """The block body (placed by the environment's reset) and its floor-contact geoms."""
    h = 0.5 * cfg.block_side
    inertia = cfg.block_mass * cfg.block_side**2 / 6.0
    joints = (
        '<freejoint name="block"/>'
        if cfg.block_joints == "free"
        else '<joint name="block_x" type="slide" axis="1 0 0"/><joint name="block_y" type="slide" axis="0 1 0"/>'
        '<joint name="block_z" type="slide" axis="0 0 1"/><joint name="block_yaw" type="hinge" axis="0 0 1"/>'
    )
    parts = [
        f'<body name="block" pos="0 0 0">{joints}'
        f'<inertial pos="0 0 0" mass="{_f(cfg.block_mass)}" diaginertia="{_v(inertia, inertia, inertia)}"/>'
        f'<geom name="block" type="box" size="{_v(h, h, h)}" contype="0" conaffinity="0" mass="0" '
        f'rgba="0.75 0.55 0.3 1"/>'
    ]
    floor_geoms = ["block"]
    if cfg.block_support == "feet":
        floor_geoms = []
        rho = cfg.support_radius
        z = -h + cfg.feet_radius - 0.001  # feet stand 1 mm below the box so the box never touches
        for i in range(cfg.feet_count):
            a = 2.0 * math.pi * (i + 0.5) / cfg.feet_count
            name = f"block_foot{i}"
            parts.append(
                f'<geom name="{name}" type="sphere" size="{_f(cfg.feet_radius)}" '
                f'pos="{_v(rho * math.cos(a), rho * math.sin(a), z)}" mass="0" '
                f'contype="0" conaffinity="0" rgba="0.3 0.3 0.3 1"/>'
            )
            floor_geoms.append(name)
    parts.append("</body>")
    return "".join(parts), floor_geoms


def block_rest_height(cfg: SceneConfig) -> float:
    """Height (m) of the block centre when it rests on the floor."""
    h = 0.5 * cfg.block_side
    return h + 0.001 if cfg.block_support == "feet" else h


def build_mjcf(cfg: SceneConfig = SceneConfig()) -> str:
    """MJCF text of the scene. It loads in CPU MuJoCo (``mujoco.MjModel.from_xml_string``) and MJX.

    Actuators (``ctrl`` order): wheeled car: steer_left (rad), steer_right (rad), throttle (m/s of
    ground speed); planar car: vx_world (m/s), vy_world (m/s), yaw rate (rad/s).
    """
    car, ph = cfg.car, cfg.physics
    r = car.wheel_radius
    length, width, height = cfg.chassis_size
    bumper_x = cfg.bumper_offset - 0.5 * cfg.bumper_thickness
    # Bumper centred on the block's mid-height when the car stands on its wheels.
    bumper_z = block_rest_height(cfg) - r
    block_body, block_floor_geoms = _block_body(cfg)

    opts = (
        f'<option timestep="{_f(ph.timestep)}" iterations="{ph.iterations}" '
        f'ls_iterations="{ph.ls_iterations}" solver="{ph.solver.upper() if ph.solver == "cg" else "Newton"}" '
        f'cone="{ph.cone}" impratio="{_f(ph.impratio)}" integrator="{_MJCF_INTEGRATOR[ph.integrator]}">'
        f'<flag eulerdamp="disable"/></option>'
    )
    chassis = (
        f'<geom name="chassis" type="box" size="{_v(0.5 * length, 0.5 * width, 0.5 * height)}" '
        f'pos="{_v(0, 0, 0.5 * height)}" mass="{_f(cfg.chassis_mass)}" contype="0" conaffinity="0" '
        f'rgba="0.2 0.3 0.8 1"/>'
        f'<site name="bumper_face" pos="{_v(cfg.bumper_offset, 0, bumper_z)}" size="0.005"/>'
    )
    # The bumper floats on a soft vertical slide. A rigid one lets the solver press the block into
    # the floor through vertical friction (a statically indeterminate loop), which uses up the
    # bumper's friction cone and makes blocks slide off at steering angles that are stable in theory.
    sag = cfg.bumper_mass * 9.81 / cfg.bumper_spring
    bumper = (
        f'<body name="bumper" pos="{_v(bumper_x, 0, bumper_z)}">'
        f'<joint name="bumper_z" type="slide" axis="0 0 1" stiffness="{_f(cfg.bumper_spring)}" '
        f'springref="{_f(sag)}" damping="1" range="-0.02 0.02"/>'
        f'<geom name="bumper" type="box" '
        f'size="{_v(0.5 * cfg.bumper_thickness, 0.5 * cfg.bumper_length, 0.5 * cfg.bumper_height)}" '
        f'mass="{_f(cfg.bumper_mass)}" contype="0" conaffinity="0" rgba="0.9 0.9 0.9 1"/></body>'
    )
    pairs = [f'<pair geom1="block" geom2="bumper" condim="3" friction="{_pair_friction(cfg.friction_block_bumper)}"/>']
    pairs += [
        f'<pair geom1="floor" geom2="{g}" condim="3" friction="{_pair_friction(cfg.friction_block_ground)}"/>'
        for g in block_floor_geoms
    ]

    if cfg.car_model == "wheeled":
        wheels, spin_joints, wheel_geoms = _wheel_bodies(cfg)
        car_joint = '<freejoint name="car"/>'
        pairs += [
            f'<pair geom1="floor" geom2="{g}" condim="3" friction="{_pair_friction(cfg.wheel_friction)}"/>'
            for g in wheel_geoms
        ]
        # Throttle drives the mean wheel ground speed: tendon length rate = r * mean(spin rates).
        tendon = (
            '<tendon><fixed name="throttle">'
            + "".join(f'<joint joint="{j}" coef="{_f(r / 4)}"/>' for j in spin_joints)
            + "</fixed></tendon>"
        )
        steer_range = _v(-1.2, 1.2)
        actuators = (
            f"<actuator>"
            f'<position name="steer_left" joint="front_left_steer" kp="{_f(cfg.steer_kp)}" '
            f'ctrlrange="{steer_range}" ctrllimited="true"/>'
            f'<position name="steer_right" joint="front_right_steer" kp="{_f(cfg.steer_kp)}" '
            f'ctrlrange="{steer_range}" ctrllimited="true"/>'
            f'<velocity name="throttle" tendon="throttle" kv="{_f(cfg.throttle_kv)}" '
            f'ctrlrange="{_v(-2 * car.max_speed, 2 * car.max_speed)}" ctrllimited="true" '
            f'forcerange="{_v(-cfg.throttle_force, cfg.throttle_force)}" forcelimited="true"/>'
            f"</actuator>"
        )
        car_z = r
    else:
        wheels = ""
        tendon = ""
        total = cfg.chassis_mass + cfg.bumper_mass
        izz = total * (length**2 + width**2) / 12.0
        kv_lin, kv_yaw = total / cfg.planar_tau, izz / cfg.planar_tau
        car_joint = (
            '<joint name="car_x" type="slide" axis="1 0 0"/>'
            '<joint name="car_y" type="slide" axis="0 1 0"/>'
            '<joint name="car_yaw" type="hinge" axis="0 0 1"/>'
        )
        actuators = (
            f"<actuator>"
            f'<velocity name="vx" joint="car_x" kv="{_f(kv_lin)}"/>'
            f'<velocity name="vy" joint="car_y" kv="{_f(kv_lin)}"/>'
            f'<velocity name="yaw_rate" joint="car_yaw" kv="{_f(kv_yaw)}"/>'
            f"</actuator>"
        )
        car_z = r
    return (
        f'<mujoco model="pushjax_mushr">'
        f'<compiler angle="radian" autolimits="true"/>'
        f"{opts}"
        f'<default><geom solref="0.005 1" solimp="0.95 0.99 0.001"/></default>'
        f"<worldbody>"
        f'<light pos="0 0 3" dir="0 0 -1"/>'
        f'<geom name="floor" type="plane" size="0 0 0.05" contype="0" conaffinity="0" rgba="0.85 0.85 0.85 1"/>'
        f'<body name="car" pos="{_v(0, 0, car_z)}">{car_joint}{chassis}{bumper}{wheels}</body>'
        f"{block_body}"
        f"</worldbody>"
        f"<contact>{''.join(pairs)}</contact>"
        f"{tendon}{actuators}"
        f"</mujoco>"
    )
