"""The block planner: lattice search from a start pose to a goal point, and the reference paths.

Poses are block poses (x m, y m, push heading rad) in the map frame; the car sits behind the block,
its body origin ``car_offset`` m back along the heading. The start snaps to the nearest cell centre and
heading bin; the goal is every cell whose centre lies within ``goal_tolerance`` of the goal point (the
nearest cell when none does), at any heading.
"""

from __future__ import annotations

import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from pushjax.planning import frontier, occupancy
from pushjax.planning.config import PlannerConfig
from pushjax.planning.lattice import INF, Lattice
from pushjax.planning.primitives import PrimitiveSet, PushGeometry, generate


@dataclasses.dataclass
class PlanResult:
    """Outcome of :meth:`Planner.plan`. Paths are ``(N, 3)`` poses at ``spacing`` m along the block's path.

    When the start's grid cell already is a goal cell (within the goal tolerance, or the cell
    nearest the goal when no cell centre is that close) the plan is found with no primitives,
    ``message`` says so and the paths hold the one snapped start pose (``N = 1``): nothing to track.
    """

    found: bool
    message: str
    cost: float | None = None  # m (path length x cost multipliers)
    block_path: np.ndarray | None = None
    car_path: np.ndarray | None = None
    moves: list = dataclasses.field(default_factory=list)  # (primitive index, world start pose)
    reconfigurations: int = 0
    goal_error: float | None = None  # m, block path end to goal point
    plan_time_s: float = 0.0
    iterations: int = 0

    def to_json(self) -> dict:
        out = {
            "found": self.found,
            "message": self.message,
            "cost": self.cost,
            "plan_time_s": self.plan_time_s,
            "iterations": self.iterations,
        }
        if self.found:
            out.update(
                goal_error_m=self.goal_error,
                reconfigurations=self.reconfigurations,
                primitives=len(self.moves),
                block_path=np.round(self.block_path, 5).tolist(),
                car_path=np.round(self.car_path, 5).tolist(),
            )
        return out


def resample(poses: np.ndarray, spacing: float) -> np.ndarray:
    """Poses ``(N, 3)`` resampled every ``spacing`` m of xy arc length (ends kept; headings unwrapped
    for interpolation). Zero-length runs, where only the heading changes, are kept as they are."""
    d = np.hypot(*np.diff(poses[:, :2], axis=0).T)
    out = []
    # split at points where the block turns in place (reconfigurations) so they survive resampling
    cuts = [k for k in range(len(d)) if d[k] < 1e-12 and abs(poses[k + 1, 2] - poses[k, 2]) > 1e-9]
    bounds = [0] + [c + 1 for c in cuts] + [len(poses)]
    for a, b in zip(bounds[:-1], bounds[1:]):
        seg = poses[a:b]
        if len(seg) == 0:
            continue
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(seg[:, :2], axis=0).T))])
        if s[-1] < 1e-12:
            out.append(seg[:1])
            continue
        n = max(1, int(math.ceil(s[-1] / spacing - 1e-9)))
        q = np.linspace(0.0, s[-1], n + 1)
        th = np.unwrap(seg[:, 2])
        res = np.stack([np.interp(q, s, seg[:, 0]), np.interp(q, s, seg[:, 1]), np.interp(q, s, th)], axis=-1)
        out.append(res)
    path = np.concatenate(out)
    path[:, 2] = np.mod(path[:, 2] + math.pi, 2 * math.pi) - math.pi
    return path


class Planner:
    """Plans on one map with one primitive set; construction does the per-map work (inflation, move
    costs, the heuristic table and compiling), :meth:`plan` the per-query work (one compiled call).

    ``search``: 'frontier' (A* over fixed-capacity arrays; the default on the CPU), 'wavefront' (dense
    sweeps; the default on accelerators) or 'auto'. ``heuristic_sweeps`` bounds the Bellman-Ford
    sweeps of the heuristic table (any number keeps it admissible; more make it tighter).
    """

    def __init__(
        self,
        prims: PrimitiveSet,
        grid: occupancy.OccupancyMap,
        config: PlannerConfig,
        footprint=None,
        car_offset: float = 0.27,
        search: str = "auto",
        heuristic_sweeps: int = 40,
    ):
        if abs(prims.resolution - grid.resolution) > 1e-9:
            raise ValueError(f"primitive resolution {prims.resolution} m does not match the map's {grid.resolution} m")
        if search not in ("auto", "frontier", "wavefront"):
            raise ValueError(f"search={search!r} must be 'auto', 'frontier' or 'wavefront'")
        if search == "auto":
            search = "frontier" if jax.default_backend() == "cpu" else "wavefront"
        self.prims, self.grid, self.config = prims, grid, config
        self.car_offset = car_offset
        self.search = search
        n = prims.num_headings
        self.kernels = occupancy.footprint_kernels(footprint, grid.resolution, n)
        self.blocked = occupancy.inflate(grid, self.kernels)
        self.lattice = Lattice.build(prims, grid.shape, config.rotate_cost_m_per_rad)
        self.costs = self.lattice.edge_costs(self.blocked)
        self._costs_dev_cache = None
        tol_cells = config.goal_tolerance / grid.resolution
        self._goal_r = int(math.floor(frontier.goal_radius_cells(tol_cells)))
        self.tables = frontier.Tables(self.lattice)
        self.table = frontier.cost_to_go_table(self.lattice, frontier.goal_radius_cells(tol_cells), heuristic_sweeps)
        if search == "frontier":
            self._query_costs = jnp.asarray(self.tables.start_costs(self.lattice, self.costs))
            self._query = frontier.make_frontier_query(self.lattice, self.tables, self._goal_r)
        else:
            self._query_costs = self._costs_dev
            self._query = frontier.make_wavefront_query(self.lattice, self.tables, self._goal_r)

    @property
    def _costs_dev(self):
        """Move costs ``(P, H, W)`` on the device (for the dense wavefront)."""
        if self._costs_dev_cache is None:
            self._costs_dev_cache = jnp.asarray(self.costs)
        return self._costs_dev_cache

    def snap(self, pose):
        """(heading bin, row, column) of the lattice state nearest ``pose`` (x, y, theta)."""
        i, j = self.grid.cell_of(pose[0], pose[1])
        b = int(round(pose[2] / (2 * math.pi / self.prims.num_headings))) % self.prims.num_headings
        return b, j, i

    def goal_cells(self, goal_xy):
        """Goal mask ``(H, W)`` bool and the goal in cell coordinates (cell centre (i, j) = (i, j))."""
        h, w = self.grid.shape
        res = self.grid.resolution
        gi = (goal_xy[0] - self.grid.origin[0]) / res - 0.5
        gj = (goal_xy[1] - self.grid.origin[1]) / res - 0.5
        jj, ii = np.mgrid[0:h, 0:w]
        dist = np.hypot(ii - gi, jj - gj) * res
        mask = dist <= self.config.goal_tolerance + 1e-12
        if not mask.any():
            mask = dist <= dist.min() + 1e-12
        return mask, (gi, gj)

    def goal_window(self, goal_xy):
        """The goal's cell (row, column) and the goal cells of :meth:`goal_cells` in the
        ``(2r+1, 2r+1)`` window round it (every goal cell lies inside it), without a full-map pass."""
        h, w = self.grid.shape
        res, r = self.grid.resolution, self._goal_r
        gi = (goal_xy[0] - self.grid.origin[0]) / res - 0.5
        gj = (goal_xy[1] - self.grid.origin[1]) / res - 0.5
        ci, cj = int(math.floor(gi + 0.5)), int(math.floor(gj + 0.5))
        jj, ii = np.mgrid[cj - r : cj + r + 1, ci - r : ci + r + 1]
        dist = np.where((jj >= 0) & (jj < h) & (ii >= 0) & (ii < w), np.hypot(ii - gi, jj - gj) * res, np.inf)
        mask = dist <= self.config.goal_tolerance + 1e-12
        if not mask.any():
            mask = dist <= dist.min() + 1e-12
        return (cj, ci), mask

    def check_query(self, start, goal_xy):
        """Raises ValueError for a start outside the map or in collision, or a goal outside the map."""
        check_start_goal(start, goal_xy)
        x0, x1, y0, y1 = self.grid.extent
        if not self.grid.contains(start[0], start[1]):
            raise ValueError(
                f"start ({start[0]}, {start[1]}) m is outside the map x in [{x0}, {x1}), y in [{y0}, {y1})"
            )
        if not self.grid.contains(goal_xy[0], goal_xy[1]):
            raise ValueError(
                f"goal ({goal_xy[0]}, {goal_xy[1]}) m is outside the map x in [{x0}, {x1}), y in [{y0}, {y1})"
            )
        reach = math.hypot(goal_xy[0] - start[0], goal_xy[1] - start[1]) - self.config.goal_tolerance
        if reach * self.lattice.min_cost_per_m >= INF:
            raise ValueError(
                f"the goal is {reach:.1f} m away, and plans dearer than {self.lattice.max_cost_m:.0f} m "
                f"cannot be represented with these primitives; use a coarser resolution or longer "
                f"primitives"
            )
        b, j, i = self.snap(start)
        if self.blocked[b, j, i]:
            raise ValueError(
                f"start ({start[0]}, {start[1]}, {start[2]}) is in collision: the "
                f"{'block centre' if len(self.kernels[0]) == 1 else 'car and block'} "
                f"overlap an obstacle or the map edge there"
            )

    def plan(self, start, goal_xy, spacing: float | None = None) -> PlanResult:
        """Plans from block pose ``start`` (x, y, theta) to block position ``goal_xy`` (x, y)."""
        self.check_query(start, goal_xy)
        spacing = self.config.path_spacing if spacing is None else spacing
        if not spacing > 0:
            raise ValueError(f"spacing={spacing} must be > 0 m")
        t0 = time.perf_counter()
        b, j, i = self.snap(start)
        (cj, ci), win = self.goal_window(goal_xy)
        q = np.concatenate([[b, j, i, cj, ci], win.ravel()]).astype(np.int32)
        out = np.asarray(self._query(self._query_costs, self.table, q))
        best, iters, flags, nsteps = (int(v) for v in out[:4])
        if flags:  # frontier capacity or path length exceeded: the dense search, read back on the host
            mask, goal_c = self.goal_cells(goal_xy)
            heur = self.lattice.heuristic(goal_c, self.config.goal_tolerance / self.grid.resolution)
            g, best, iters = self.lattice.search(
                self._costs_dev, jnp.asarray([b, j, i], jnp.int32), jnp.asarray(mask), jnp.asarray(heur)
            )
            best, iters = int(best), int(iters)
            steps = self.lattice.extract(np.asarray(g), self.costs, mask) if best < INF else []
        else:
            steps = self._steps((b, j, i), out[frontier.HEADER : frontier.HEADER + nsteps][::-1])
        elapsed = time.perf_counter() - t0
        if best >= INF:
            mask, _ = self.goal_cells(goal_xy)
            why = (
                "the goal is in collision at every heading"
                if self.blocked[:, mask].all()
                else "the goal cannot be reached from the start with these primitives"
            )
            return PlanResult(False, f"no path: {why}", plan_time_s=elapsed, iterations=iters)
        return self._result(steps, (b, j, i), best, goal_xy, spacing, elapsed, iters)

    def _steps(self, start, prims):
        """``[(k, (b, j, i)), ...]``: the primitives from ``start`` with the state each starts from."""
        lat = self.lattice
        b, j, i = start
        steps = []
        for k in prims.tolist():
            steps.append((k, (b, j, i)))
            b, j, i = int(lat.end[k]), j + int(lat.dy[k]), i + int(lat.dx[k])
        return steps

    def _result(self, steps, start, best, goal_xy, spacing, elapsed, iters) -> PlanResult:
        chunks, moves = [], []
        for k, (sb, sj, si) in steps:
            p = self.prims.primitives[k]
            cx, cy = self.grid.centre_of(si, sj)
            poses = p.poses.copy()
            poses[:, 0] += cx
            poses[:, 1] += cy
            moves.append((k, (float(cx), float(cy), float(self.prims.heading(sb)))))
            chunks.append(poses if not chunks else poses[1:])
        if chunks:
            raw = np.concatenate(chunks)
        else:  # the start already is a goal cell
            cx, cy = self.grid.centre_of(start[2], start[1])
            raw = np.array([[float(cx), float(cy), self.prims.heading(start[0])]])
        block = resample(raw, spacing)
        car = block.copy()
        car[:, 0] -= self.car_offset * np.cos(block[:, 2])
        car[:, 1] -= self.car_offset * np.sin(block[:, 2])
        err = float(np.hypot(block[-1, 0] - goal_xy[0], block[-1, 1] - goal_xy[1]))
        recon = sum(1 for k, _ in steps if self.prims.primitives[k].is_reconfiguration)
        message = "found" if steps else "the start's grid cell already is a goal cell"
        return PlanResult(True, message, best * self.lattice.unit, block, car, moves, recon, err, elapsed, iters)


def check_start_goal(start, goal_xy) -> None:
    """Raises ValueError unless ``start`` is three finite numbers and ``goal_xy`` two."""
    if len(start) != 3 or not all(math.isfinite(float(v)) for v in start):
        raise ValueError(f"start={list(start)} must be three finite numbers x y theta (m, m, rad)")
    if len(goal_xy) != 2 or not all(math.isfinite(float(v)) for v in goal_xy):
        raise ValueError(f"goal={list(goal_xy)} must be two finite numbers x y (m)")


def planner_from_settings(
    settings, grid=None, prims=None, footprint: str | None = None, extent=None, search: str = "auto"
) -> Planner:
    """A :class:`Planner` for ``settings`` (``settings.planner`` and the scene's car and block).

    ``grid`` defaults to an empty map over ``extent``; ``prims`` to primitives generated from the
    stable steering set; ``footprint`` ('car+block' or 'point') to ``settings.planner.footprint``;
    ``search`` is :class:`Planner`'s.
    """
    cfg = settings.planner
    if prims is None:
        prims = generate(cfg, PushGeometry.from_settings(settings))
    if grid is None:
        grid = occupancy.empty(extent, prims.resolution)
    footprint = footprint or cfg.footprint
    if footprint not in ("car+block", "point"):
        raise ValueError(f"footprint={footprint!r} must be 'car+block' or 'point'")
    rects = occupancy.footprint_rectangles(settings.scene) if footprint == "car+block" else None
    scene = settings.scene
    return Planner(prims, grid, cfg, rects, car_offset=scene.bumper_offset + 0.5 * scene.block_side, search=search)


def extent_around(start_xy, goal_xy, resolution: float, margin: float = 2.0) -> tuple[float, ...]:
    """(x_min, x_max, y_min, y_max) m of an empty map reaching ``margin`` m beyond ``start_xy`` and
    ``goal_xy`` on every side, its cells centred on the start (so the start snaps without error)."""
    lo = []
    for k in (0, 1):
        below = start_xy[k] - min(start_xy[k], goal_xy[k]) + margin
        lo.append(start_xy[k] - resolution * (round(below / resolution) + 0.5))
    return (lo[0], max(start_xy[0], goal_xy[0]) + margin, lo[1], max(start_xy[1], goal_xy[1]) + margin)


def plan_from_origin(settings, goal):
    """Plans a push from the origin (heading +x, where the simulator resets the block) to ``goal``
    (x, y) m on an empty map reaching 2 m beyond both; returns the planner's result."""
    check_start_goal((0.0, 0.0, 0.0), goal)
    extent = extent_around((0.0, 0.0), goal, settings.planner.resolution)
    return planner_from_settings(settings, extent=extent).plan((0.0, 0.0, 0.0), tuple(goal))
