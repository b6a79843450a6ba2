"""Optimal x-y-theta lattice search, compiled with ``jax.jit``.

:meth:`Lattice.search` is a dense wavefront: every iteration relaxes all primitives from all states
at once (``g[end] = min(g[end], g[start] + cost)``, one shifted slice per primitive), inside a
``lax.while_loop``. (:mod:`pushjax.planning.frontier` has the planner's queries: an A* over
fixed-capacity arrays and this wavefront, both with the path read back on the device.) An admissible
Euclidean heuristic ``h`` bounds what can still matter: the loop stops as soon as no state improved
with ``g + h`` below the best goal cost found. Then every state on an optimal path is exact (its
predecessor would otherwise have improved with ``g + h <= f* < best``), so the result is optimal.
Costs are integers, as SBPL keeps them: sums are exact, and the path is read back by matching
``g[end] == g[start] + cost``. The unit is a micrometre, coarser where a primitive costs more than
``MAX_PRIMITIVE_UNITS`` micrometres, so that any plan of up to ~1000 of the dearest primitives stays
below ``INF`` in int32.

Shapes: ``n`` heading bins, map ``(H, W)``, ``P`` primitives. Costs ``(P, H, W)`` int32 are indexed by
the primitive's end cell (``INF`` where the move is blocked or starts outside the map).
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial

import jax
import numpy as np

from pushjax.planning.frontier import wavefront
from pushjax.planning.primitives import PrimitiveSet

INF = (1 << 30) - 1  # INF + INF still fits in int32
COST_UNIT = 1e-6  # m per integer cost unit, the finest (see Lattice.unit)
MAX_PRIMITIVE_UNITS = 1 << 20  # the dearest primitive costs at most this many units


def primitive_cost_m(p, rotate_cost_m_per_rad: float, num_headings: int) -> float:
    """Cost (m) of primitive ``p``: path length x ``additionalactioncostmult``.

    A move that does not displace the block (a reconfiguration) has no path length; it is charged
    ``rotate_cost_m_per_rad`` per radian of push-direction change instead.
    """
    length = p.length
    if length < 1e-9:
        bins = (p.end_angle - p.start_angle) % num_headings
        bins = min(bins, num_headings - bins)
        length = rotate_cost_m_per_rad * bins * 2 * math.pi / num_headings
    return length * p.cost_mult


@dataclasses.dataclass(frozen=True, eq=False)
class Lattice:
    """Static tables of a primitive set on a map of ``shape`` (H, W)."""

    prims: PrimitiveSet
    shape: tuple[int, int]
    start: np.ndarray  # (P,) start heading bin
    end: np.ndarray  # (P,) end heading bin
    dx: np.ndarray  # (P,) cells
    dy: np.ndarray  # (P,) cells
    cost: np.ndarray  # (P,) int64 cost units
    swept: tuple[np.ndarray, ...]  # per primitive (K, 3): heading bin, di, dj of the cells it passes
    min_cost_per_m: float  # cost units per metre of displacement, lower bound over primitives
    unit: float = COST_UNIT  # m per cost unit

    @classmethod
    def build(cls, prims: PrimitiveSet, shape, rotate_cost_m_per_rad: float = 1.0) -> Lattice:
        n, res = prims.num_headings, prims.resolution
        if not prims.primitives:
            raise ValueError("the primitive set is empty")
        step = 2 * math.pi / n
        start = np.array([p.start_angle for p in prims.primitives])
        end = np.array([p.end_angle for p in prims.primitives])
        dx = np.array([p.dx for p in prims.primitives])
        dy = np.array([p.dy for p in prims.primitives])
        cost_m = np.array([primitive_cost_m(p, rotate_cost_m_per_rad, n) for p in prims.primitives])
        if not (np.isfinite(cost_m).all() and (cost_m > 0).all()):
            raise ValueError("every primitive needs a positive cost (rotate_cost_m_per_rad > 0, lengths > 0)")
        unit = max(COST_UNIT, float(cost_m.max()) / MAX_PRIMITIVE_UNITS)
        cost = np.array([math.ceil(c / unit - 1e-6) for c in cost_m], dtype=np.int64)
        swept = []
        for p in prims.primitives:
            cells = np.stack(
                [
                    np.mod(np.round(p.poses[:, 2] / step), n),
                    np.round(p.poses[:, 0] / res),
                    np.round(p.poses[:, 1] / res),
                ],
                axis=-1,
            )
            swept.append(np.unique(cells.astype(int), axis=0))
        moving = (dx != 0) | (dy != 0)
        disp = res * np.hypot(dx, dy)
        # the heuristic's slope: every cost unit buys at most 1/min_cost_per_m metres of displacement
        ratio = float(np.min(cost[moving] / disp[moving])) if moving.any() else 1.0 / unit
        return cls(prims, tuple(int(s) for s in shape), start, end, dx, dy, cost, tuple(swept), ratio, unit)

    @property
    def max_cost_m(self) -> float:
        """The dearest plan the int32 costs hold, m (cost units below ``INF``)."""
        return INF * self.unit

    @property
    def margin(self) -> int:
        """Padding (cells) that holds every primitive's displacement and swept cells."""
        m = int(max(np.abs(self.dx).max(), np.abs(self.dy).max()))
        return max(m, max(int(np.abs(s[:, 1:]).max()) for s in self.swept)) + 1

    def edge_costs(self, blocked: np.ndarray) -> np.ndarray:
        """Costs ``(P, H, W)`` int32 by end cell, for blocked centre cells ``(n, H, W)`` bool.

        A move is allowed when every cell it passes is free at the heading bin it passes it with, and
        its start lies inside the map (the padding is blocked).
        """
        n = self.prims.num_headings
        h, w = self.shape
        if blocked.shape != (n, h, w):
            raise ValueError(f"blocked has shape {blocked.shape}; expected {(n, h, w)}")
        m = self.margin
        free = ~np.pad(blocked, ((0, 0), (m, m), (m, m)), constant_values=True)
        out = np.full((len(self.cost), h, w), INF, dtype=np.int32)
        for k, cells in enumerate(self.swept):
            ok = np.ones((h, w), dtype=bool)
            for b, di, dj in cells:  # relative to the end cell: (di - dx, dj - dy)
                oi, oj = m + di - self.dx[k], m + dj - self.dy[k]
                ok &= free[b, oj : oj + h, oi : oi + w]
            out[k][ok] = self.cost[k]
        return out

    def heuristic(self, goal_xy_cells, tolerance_cells: float) -> np.ndarray:
        """Admissible heuristic ``(H, W)`` int32: cost units of the straight-line distance to the
        goal disk (goal and tolerance given in cells; cell (i, j) centre = (i, j))."""
        h, w = self.shape
        jj, ii = np.mgrid[0:h, 0:w]
        dist = np.hypot(ii - goal_xy_cells[0], jj - goal_xy_cells[1]) - tolerance_cells
        res = self.prims.resolution
        units = np.floor(np.maximum(dist, 0.0) * res * self.min_cost_per_m * (1 - 1e-9))
        return np.minimum(units, INF).astype(np.int32)  # clipped: a far cell must not wrap negative

    @partial(jax.jit, static_argnums=0)
    def search(self, costs, start, goal_mask, heuristic):
        """Cost-to-come ``g (n, H, W)`` int32, the best goal cost (``INF``: unreachable) and the
        number of wavefront iterations.

        costs: (P, H, W) int32 from :meth:`edge_costs`; start: (3,) int32 (heading bin, row j,
        column i); goal_mask: (H, W) bool; heuristic: (H, W) or (n, H, W) int32.
        """
        return wavefront(self, costs, (start[0], start[1], start[2]), goal_mask, heuristic)

    def extract(self, g: np.ndarray, costs: np.ndarray, goal_mask: np.ndarray):
        """Primitive indices and start states ``[(k, (b, j, i)), ...]`` of an optimal path, start
        first, read back from ``g`` (host arrays); empty when no goal cell was reached."""
        n = self.prims.num_headings
        h, w = self.shape
        masked = np.where(goal_mask[None], g, INF)
        flat = int(np.argmin(masked))
        if masked.flat[flat] >= INF:
            return []
        b, j, i = np.unravel_index(flat, g.shape)
        groups = [np.flatnonzero(self.end == e) for e in range(n)]
        steps = []
        while g[b, j, i] > 0:
            value = int(g[b, j, i])
            for k in groups[b]:
                sj, si = j - int(self.dy[k]), i - int(self.dx[k])
                if not (0 <= sj < h and 0 <= si < w) or costs[k, j, i] >= INF:
                    continue
                sb = int(self.start[k])
                if int(g[sb, sj, si]) + int(costs[k, j, i]) == value:
                    steps.append((int(k), (sb, sj, si)))
                    b, j, i = sb, sj, si
                    break
            else:  # cannot happen for a converged g; guard against an endless loop
                raise RuntimeError("path read-back failed: g is not consistent with the costs")
        return steps[::-1]
