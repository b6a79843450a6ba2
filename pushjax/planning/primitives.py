"""Motion primitives of the block on an x-y-theta lattice, from the stable steering set.

A primitive starts at a cell centre with heading bin ``start_angle`` and ends exactly on another cell
centre ``(dx, dy)`` cells away with heading bin ``end_angle``. Its ``poses (N, 3)`` are block poses
(x m, y m relative to the start cell centre in world axes; theta absolute rad), as in SBPL ``.mprim``.
Pushing primitives follow the car: the rear axle drives a Dubins curve-straight-curve word with
curvature inside the stable interval, and the block, glued to the bumper, rides ``axle_to_centre`` m
ahead of it, so every pose lies on the car's true arcs. A reconfiguration primitive keeps the block in
place while the car leaves it and re-approaches the face 90 degrees round (beyond the thesis).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from pushjax import mechanics
from pushjax.planning import dubins
from pushjax.planning.config import PlannerConfig


@dataclasses.dataclass(frozen=True, eq=False)
class Primitive:
    """One lattice move. ``poses``: (N, 3) block poses, see the module docstring."""

    start_angle: int
    dx: int
    dy: int
    end_angle: int
    cost_mult: int
    poses: np.ndarray

    @property
    def length(self) -> float:
        """Polyline length (m) of the block's path through ``poses``."""
        return float(np.sum(np.hypot(*np.diff(self.poses[:, :2], axis=0).T)))

    @property
    def is_reconfiguration(self) -> bool:
        """True for a move that turns the push direction without moving the block."""
        return self.dx == 0 and self.dy == 0 and self.start_angle != self.end_angle


@dataclasses.dataclass(frozen=True)
class PrimitiveSet:
    """Primitives of a lattice: ``resolution`` m cells and ``num_headings`` uniform heading bins."""

    resolution: float
    num_headings: int
    primitives: tuple[Primitive, ...]

    def heading(self, index) -> float:
        """Heading (rad) of bin ``index``."""
        return 2.0 * math.pi * index / self.num_headings

    def for_angle(self, angle: int) -> list[Primitive]:
        return [p for p in self.primitives if p.start_angle == angle]


@dataclasses.dataclass(frozen=True)
class PushGeometry:
    """What the primitive generator needs of the car and block (m, rad)."""

    axle_to_centre: float  # rear axle to block centre along the car axis
    kappa_max: float  # largest |curvature| of the rear axle, 1/m

    @classmethod
    def from_settings(cls, settings, planner: PlannerConfig | None = None) -> PushGeometry:
        """Geometry of ``settings.scene`` with the steering limit chosen by ``planner.steer_source``."""
        planner = planner or settings.planner
        scene = settings.scene
        car = scene.car
        axle_to_face = car.rear_to_origin + scene.bumper_offset
        if planner.steer_source == "thesis":
            delta = 0.15
        elif planner.steer_source == "fixed":
            delta = planner.steer_limit
        else:
            res = mechanics.stable_push_set(
                scene.friction_block_bumper,
                scene.block_side,
                axle_to_face,
                car.wheelbase,
                bumper_length=scene.bumper_length,
            )
            r = res[planner.steer_source]
            delta = float(min(r["delta_max"], -r["delta_min"]))
        delta = min(delta, car.max_steer)
        return cls(axle_to_face + 0.5 * scene.block_side, math.tan(delta) / car.wheelbase)


def _pose_compose(p, q):
    c, s = math.cos(p[2]), math.sin(p[2])
    return np.array([p[0] + c * q[0] - s * q[1], p[1] + s * q[0] + c * q[1], p[2] + q[2]])


def _push_primitive(start_angle, end_angle, res, n, geom, target, spacing, mult):
    """Best Dubins push from heading ``start_angle`` to ``end_angle`` near ``target`` m, or None."""
    th0 = 2.0 * math.pi * start_angle / n
    th1 = 2.0 * math.pi * end_angle / n
    f = geom.axle_to_centre
    radius = 1.0 / geom.kappa_max
    mid = th0 + 0.5 * (th1 - th0)
    # a turn needs at least radius x angle; aim a little beyond so a straight part can reach a cell
    target = max(target, 1.15 * radius * abs(th1 - th0))
    ideal = target * np.array([math.cos(mid), math.sin(mid)]) / res
    window = max(2, int(math.ceil(0.4 * target / res)))
    rear0 = _pose_compose((0.0, 0.0, th0), (-f, 0.0, 0.0))
    best = None
    for dx in range(int(round(ideal[0])) - window, int(round(ideal[0])) + window + 1):
        for dy in range(int(round(ideal[1])) - window, int(round(ideal[1])) + window + 1):
            chord = res * math.hypot(dx, dy)
            if chord < 0.5 * res:
                continue
            rear1 = _pose_compose((dx * res, dy * res, th1), (-f, 0.0, 0.0))
            word = dubins.shortest_csc(rear0, rear1, radius)
            if word is None:
                continue
            rear_len = sum(s[1] for s in word)
            # no loops or detours: the car's path stays close to its straight-line distance
            if rear_len > 1.15 * math.hypot(*(rear1[:2] - rear0[:2])) + 1e-9:
                continue
            score = abs(rear_len - target) + 0.5 * (rear_len - chord)
            if best is None or score < best[0] - 1e-12:
                best = (score, dx, dy, word)
    if best is None:
        return None
    _, dx, dy, word = best
    # on an arc the block centre moves sqrt(1 + (f kappa)^2) times faster than the rear axle
    rear = dubins.sample(rear0, word, spacing / math.hypot(1.0, f * geom.kappa_max))
    block = np.stack([_pose_compose(p, (f, 0.0, 0.0)) for p in rear])
    block[-1, :2] = (dx * res, dy * res)  # remove rounding drift: the end lies on the cell centre
    block[:, 2] = np.mod(block[:, 2] + math.pi, 2.0 * math.pi) - math.pi
    return Primitive(start_angle, dx, dy, end_angle % n, mult, block)


def generate(config: PlannerConfig, geom: PushGeometry) -> PrimitiveSet:
    """Primitives for every heading bin: straight and turns of ``turn_steps`` bins, short straights
    (``short_length`` and the shortest), and optional reconfigurations; duplicates (same end cell and
    heading) are dropped."""
    n, res = config.num_headings, config.resolution
    spacing = res / config.samples_per_cell
    prims: list[Primitive] = []
    for a in range(n):
        specs = [(0, config.primitive_length, 1)]
        for s in config.turn_steps:
            specs += [
                (s, config.primitive_length, config.turn_cost_mult),
                (-s, config.primitive_length, config.turn_cost_mult),
            ]
        if config.short_primitives:
            # the short_length straight, and the shortest one: with the long straight alone, goals
            # some cells ahead (0.5 m at 5 cm cells: 10 = 20a + 3b has no solution) are unreachable
            specs += [(0, max(config.short_length, res), 1), (0, res, 1)]
        seen = set()
        for step, target, mult in specs:
            p = _push_primitive(a, a + step, res, n, geom, target, spacing, mult)
            if p is None or (p.dx, p.dy, p.end_angle) in seen:
                continue
            seen.add((p.dx, p.dy, p.end_angle))
            prims.append(p)
        if config.reconfiguration:
            quarter = n // 4
            for sign in (1, -1):
                ths = [2.0 * math.pi * (a + sign * k) / n for k in range(quarter + 1)]
                poses = np.array([[0.0, 0.0, np.mod(t + math.pi, 2.0 * math.pi) - math.pi] for t in ths])
                prims.append(Primitive(a, 0, 0, (a + sign * quarter) % n, config.reconfig_cost_mult, poses))
    return PrimitiveSet(res, n, tuple(prims))
