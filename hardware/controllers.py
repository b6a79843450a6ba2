"""Controllers of the onboard loop: the interface, a geometric baseline, and the factory by name.

A controller is any object with ``reset(obs)`` (called once with the first observation) and
``__call__(obs) -> (speed m/s, steer rad)``. The pushjax MPC controllers plug in through the factory
(:func:`make_controller`), which builds them with :func:`hardware.mpc_controller.hardware_controller`;
their names come from :mod:`pushjax.registry`, which loads no JAX.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any, Protocol

from pushjax import registry
from pushjax.cyclelog import GOAL_TOLERANCE


@dataclasses.dataclass(frozen=True)
class Observation:
    """What a controller sees each cycle. ``t``: pose time, s (wall clock); ``car`` / ``block``: SE(2)
    poses ``(x m, y m, theta rad)`` in the world frame; ``goal``: block goal ``(x m, y m)``;
    ``pose_age``: s between the pose's capture and this cycle; ``prev_command``: last command sent
    ``(speed m/s, steer rad)``."""

    t: float
    car: tuple[float, float, float]
    block: tuple[float, float, float]
    goal: tuple[float, float]
    pose_age: float = 0.0
    prev_command: tuple[float, float] = (0.0, 0.0)


class Controller(Protocol):
    def reset(self, obs: Observation) -> None: ...

    def __call__(self, obs: Observation) -> tuple[float, float]: ...


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def block_in_car_frame(car, block) -> tuple[float, float]:
    """Block position in the car's body frame (m): x forward, y left."""
    dx, dy = block[0] - car[0], block[1] - car[1]
    c, s = math.cos(car[2]), math.sin(car[2])
    return c * dx + s * dy, -s * dx + c * dy


class PushMonitor:
    """Whether a push is over, judged from the poses alone: the block is within ``goal_tolerance`` m of
    the goal (``"goal"``), has gone past it along the approach direction (``"passed"``), or is lost
    (``"lost"``): behind the car's origin, more than ``lost_distance`` m ahead of the bumper face
    (``bumper_offset`` m ahead of the origin) or more than ``lost_lateral`` m beside the car's axis.
    Every controller of the onboard loop stops on these; :data:`TERMINAL` lists them."""

    # "stopped_off_goal": a landing MPC at rest at its path's end, the block outside the tolerance
    TERMINAL = ("goal", "passed", "lost", "stopped_off_goal")

    def __init__(
        self,
        goal_tolerance: float = GOAL_TOLERANCE,
        lost_distance: float = 0.5,
        lost_lateral: float = 0.2,
        bumper_offset: float = 0.22,
        owner: str = "controller",
    ):
        for name, v in (
            ("goal_tolerance", goal_tolerance),
            ("lost_distance", lost_distance),
            ("lost_lateral", lost_lateral),
            ("bumper_offset", bumper_offset),
        ):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{owner}.{name}={v!r} must be a positive finite number")
        self.goal_tolerance, self.lost_distance = goal_tolerance, lost_distance
        self.lost_lateral, self.bumper_offset = lost_lateral, bumper_offset

    def check(self, car, block, goal, approach_from) -> str | None:
        """``"goal"``, ``"passed"``, ``"lost"`` or None (push on). ``approach_from``: (x, y) m, a point
        the block comes from toward the goal (the start of a straight push, or the path's last
        point before the goal)."""
        if math.hypot(goal[0] - block[0], goal[1] - block[1]) <= self.goal_tolerance:
            return "goal"
        ux, uy = goal[0] - approach_from[0], goal[1] - approach_from[1]
        if ux * ux + uy * uy < 1e-12 or (block[0] - goal[0]) * ux + (block[1] - goal[1]) * uy >= 0:
            return "passed"  # the block went by the goal: stop rather than push on
        bx, by = block_in_car_frame(car, block)
        if bx < 0 or bx - self.bumper_offset > self.lost_distance or abs(by) > self.lost_lateral:
            return "lost"
        return None


class PurePursuitPush:
    """Geometric baseline: push the block along the straight line from its start to the goal.

    Each cycle the block's position is projected on the reference line; the lookahead point lies
    ``lookahead`` m further along it (the line continues past the goal, so the aim stays steady near
    the end). The block rides on the bumper, a distance ``D`` ahead of the rear axle; on an arc of
    curvature ``kappa`` it moves at ``atan(D kappa)`` from the car's heading, so the steer
    ``atan(L tan(e) / D)`` sends it toward the lookahead point, ``e`` being the bearing of that point
    from the block relative to the heading (pure pursuit with the block as the tracked point).
    ``k_center`` rad/rad adds a turn toward the block's bearing in the car frame, which keeps it near
    the bumper's centre. Speed is ``speed`` m/s, tapering within ``slow_radius`` m of the
    goal but not below ``min_speed`` (the VESC bumps smaller speeds up); 0 once the push is over:
    the block within ``goal_tolerance`` m (status ``goal``), abreast of the goal (``passed``) or lost
    (see :class:`PushMonitor`).
    """

    def __init__(
        self,
        speed: float = 0.4,
        lookahead: float = 0.3,
        k_center: float = 0.2,
        wheelbase: float = 0.2965,
        rear_to_origin: float = 0.158,
        bumper_offset: float = 0.22,
        max_steer: float = 0.38,
        slow_radius: float = 0.3,
        min_speed: float = 0.27,
        goal_tolerance: float = GOAL_TOLERANCE,
        lost_distance: float = 0.5,
        lost_lateral: float = 0.2,
    ):
        for name, v in (
            ("speed", speed),
            ("lookahead", lookahead),
            ("wheelbase", wheelbase),
            ("max_steer", max_steer),
            ("slow_radius", slow_radius),
        ):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"pure_pursuit.{name}={v!r} must be a positive finite number")
        if not 0 <= min_speed <= speed:
            raise ValueError(f"pure_pursuit.min_speed={min_speed!r} must lie in [0, speed={speed}]")
        self.monitor = PushMonitor(goal_tolerance, lost_distance, lost_lateral, bumper_offset, "pure_pursuit")
        self.speed, self.lookahead, self.k_center = speed, lookahead, k_center
        self.wheelbase, self.rear_to_origin, self.bumper_offset = wheelbase, rear_to_origin, bumper_offset
        self.max_steer, self.slow_radius, self.min_speed = max_steer, slow_radius, min_speed
        self.start: tuple[float, float] | None = None
        self.status = "idle"

    def reset(self, obs: Observation) -> None:
        self.start = (obs.block[0], obs.block[1])
        self.status = "reset"

    def _lookahead_point(self, block, goal) -> tuple[float, float]:
        sx, sy = self.start
        ux, uy = goal[0] - sx, goal[1] - sy
        length = math.hypot(ux, uy)
        if length < 1e-9:
            return goal
        ux, uy = ux / length, uy / length
        s = (block[0] - sx) * ux + (block[1] - sy) * uy
        return sx + ux * (s + self.lookahead), sy + uy * (s + self.lookahead)

    def __call__(self, obs: Observation) -> tuple[float, float]:
        if self.start is None:
            self.reset(obs)
        car, block, goal = obs.car, obs.block, obs.goal
        ended = self.monitor.check(car, block, goal, self.start)
        if ended is not None:
            self.status = ended
            return 0.0, 0.0
        bx, by = block_in_car_frame(car, block)
        dist = math.hypot(goal[0] - block[0], goal[1] - block[1])
        px, py = self._lookahead_point(block, goal)
        # The block rides a point D ahead of the rear axle; on a path of curvature kappa that point
        # moves at atan(D kappa) from the heading. Choose kappa so it moves toward the lookahead point.
        e = _wrap(math.atan2(py - block[1], px - block[0]) - car[2])
        e = max(-1.2, min(1.2, e))
        d_axle = max(self.rear_to_origin + bx, 1e-3)
        steer = math.atan(self.wheelbase * math.tan(e) / d_axle)
        steer += self.k_center * math.atan2(by, bx)
        steer = max(-self.max_steer, min(self.max_steer, steer))
        speed = self.speed * min(1.0, dist / self.slow_radius)
        self.status = "push"
        return max(speed, self.min_speed), steer


class StopController:
    """Always (0, 0): for dry runs of the link."""

    def reset(self, obs: Observation) -> None:
        pass

    def __call__(self, obs: Observation) -> tuple[float, float]:
        return 0.0, 0.0


BASELINES = {"pure_pursuit": PurePursuitPush, "stop": StopController}
# Built by hardware.mpc_controller (on the control computer, not the car): one per pushjax controller.
MPC_NAMES = tuple("mpc_" + n for n in registry.CONTROLLERS)


class ControllerUnavailable(RuntimeError):
    """The controller is known by name but cannot be built here: pushjax's dependencies are missing."""


def make_controller(name: str, params: Mapping[str, Any] | None = None, rate_hz: float | None = None) -> Controller:
    """Builds controller ``name`` with keyword ``params``; ``rate_hz``, the loop's rate where known,
    goes to the MPC controllers (their warm start and history follow it).

    Baselines: ``pure_pursuit``, ``stop``. MPC names (:data:`MPC_NAMES`) are delegated to
    ``hardware.mpc_controller.hardware_controller(name, params)``, which returns an object with ``reset``
    and ``__call__`` as above; if pushjax's dependencies (JAX, ...) are not installed, they raise
    :class:`ControllerUnavailable`.
    """
    params = dict(params or {})
    if name in BASELINES:
        try:
            return BASELINES[name](**params)
        except TypeError as e:
            raise ValueError(f"controller.params for '{name}': {e}") from None
    if name in MPC_NAMES:
        try:
            # Here, not at the top: the car side and the baselines run without JAX.
            from hardware.mpc_controller import hardware_controller
        except ModuleNotFoundError as e:
            if e.name is None or e.name.split(".")[0] in ("hardware", "pushjax"):
                raise  # a module of this project is missing: a broken install, not a missing dependency
            raise ControllerUnavailable(
                f"controller.name='{name}' needs pushjax's dependencies ({e.name} is not installed); "
                f"available now: {', '.join(BASELINES)}"
            ) from e
        return hardware_controller(name, params, rate_hz)
    raise ValueError(
        f"controller.name='{name}' is unknown; expected one of {', '.join(list(BASELINES) + list(MPC_NAMES))}"
    )
