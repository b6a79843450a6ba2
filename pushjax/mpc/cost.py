"""The MPC's cost, written once: every evaluator and every fused kernel calls :func:`stage_cost`.

Per horizon step (thesis eq. 4.6 and the terms added to it), for the block's world pose
``(x, y, theta)`` against the step's reference pose::

    track_t = q_x |x - x_ref| + q_y |y - y_ref| + q_theta |wrap(theta - theta_ref)|
    stage_t = track_t + w_slide |slide_t| + w_smooth |steer_t - steer_{t-1}|   (no smoothness at t = 0)
    cost    = sum_t stage_t + w_terminal track_{H-1}          (inf where it is not finite)

:func:`stage_cost` gives a step's three terms; :func:`add_stage` and :func:`total_cost` add them up.

``slide`` is the block's offset along the bumper (m, its y in the car frame). The functions work
elementwise on arrays of any shape: ``(K, H)`` arrays in XLA (:func:`trajectory_cost`), ``(K,)``
vectors inside a loop over the horizon, or a Pallas kernel's registers. The optional obstacle term
(:func:`obstacle_cost`) needs the car's poses as well and is added by the XLA evaluator.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from pushjax import se2
from pushjax.models.pallas_util import wrap_angle  # written with floor, which Triton lowers too


@dataclasses.dataclass(frozen=True)
class CostTerms:
    """The cost's weights, static (compiled into the programs and kernels). Units as in
    :class:`~pushjax.mpc.CostConfig`: per m of error, per rad, per m of slide."""

    q_x: float = 1.0
    q_y: float = 1.0
    q_theta: float = 0.0
    w_slide: float = 1.0
    w_terminal: float = 0.0
    w_smooth: float = 0.0

    @classmethod
    def from_config(cls, cost) -> CostTerms:
        """The weights of a :class:`~pushjax.mpc.CostConfig`."""
        return cls(**{f.name: getattr(cost, f.name) for f in dataclasses.fields(cls)})


def stage_cost(terms: CostTerms, block_x, block_y, block_theta, slide, ref_t, steer, prev_steer, wrap=wrap_angle):
    """``(track, slide_cost, smooth_cost)`` of one horizon step, elementwise: the block's world pose
    ``block_x, block_y`` m and ``block_theta`` rad, its ``slide`` m along the bumper, the step's
    reference ``ref_t = (x, y, theta)``, this step's and the previous step's ``steer`` rad.
    ``smooth_cost`` is None without a smoothness weight (the first step has none either: its
    caller skips it). ``wrap`` wraps the heading error to [-pi, pi) (:func:`pushjax.se2.wrap_angle`
    in XLA; the default, written with ``floor``, also lowers to Triton).

    Callers add the terms as :func:`add_stage` does, in that order, so every evaluator sums the
    same floats."""
    track = terms.q_x * jnp.abs(block_x - ref_t[0]) + terms.q_y * jnp.abs(block_y - ref_t[1])
    if terms.q_theta:
        track = track + terms.q_theta * jnp.abs(wrap(block_theta - ref_t[2]))
    else:  # weighted by 0, but a non-finite block heading still discards the rollout
        track = track + 0.0 * block_theta
    smooth = terms.w_smooth * jnp.abs(steer - prev_steer) if terms.w_smooth else None
    return track, terms.w_slide * jnp.abs(slide), smooth


def add_stage(cost, track, slide_cost, smooth_cost=None):
    """``cost`` plus one step's terms of :func:`stage_cost` (its smoothness where given)."""
    cost = cost + track + slide_cost
    return cost if smooth_cost is None else cost + smooth_cost


def total_cost(terms: CostTerms, stage_sum, last_track):
    """The cost from the stages' sum and the last step's tracking error; ``inf`` where not finite."""
    return finite_or_inf(stage_sum + terms.w_terminal * last_track)


def finite_or_inf(cost):
    """``cost`` where finite, else ``inf`` (written without ``isfinite``, which Triton does not lower)."""
    return jnp.where((cost == cost) & (jnp.abs(cost) < jnp.inf), cost, jnp.inf)


def trajectory_cost(terms: CostTerms, block, rel, controls, ref):
    """Cost ``(K,)`` of world block poses ``block (K, H, 3)``, block poses relative to the car
    ``rel (K, H, 3)`` and the candidates ``controls (K, H, 2)``, against ``ref (H, 3)``: the sum
    over the horizon of :func:`stage_cost`, vectorised."""
    steer = controls[..., 1]
    track, slide, _ = stage_cost(
        terms,
        block[..., 0],
        block[..., 1],
        block[..., 2],
        rel[..., 1],
        (ref[:, 0], ref[:, 1], ref[:, 2]),
        steer,
        steer,
        wrap=se2.wrap_angle,
    )
    cost = jnp.sum(track + slide, axis=-1) + terms.w_terminal * track[..., -1]
    if terms.w_smooth:  # stage_cost's |steer change| over steps 1 .. H-1, summed, then weighted
        cost = cost + terms.w_smooth * jnp.sum(jnp.abs(jnp.diff(steer, axis=-1)), axis=-1)
    return finite_or_inf(cost)


class ObstacleMap(struct.PyTreeNode):
    """Occupied cells for the obstacle cost: ``occupied (rows, cols)`` float (1 = occupied), row 0 at
    the bottom; ``origin (2,)`` m of the lower-left corner; ``resolution`` m per cell. Outside = free.
    Build it with :meth:`from_grid`, which checks and converts its inputs."""

    occupied: jax.Array
    origin: jax.Array
    resolution: jax.Array

    @classmethod
    def from_grid(cls, grid) -> ObstacleMap:
        """From a :class:`pushjax.planning.occupancy.OccupancyMap`."""
        return cls(
            occupied=jnp.asarray(grid.occupied, jnp.float32),
            origin=jnp.asarray(grid.origin, jnp.float32),
            resolution=jnp.asarray(grid.resolution, jnp.float32),
        )

    def lookup(self, xy):
        """1.0 where points ``xy (..., 2)`` fall in an occupied cell, else 0.0."""
        ij = jnp.floor((xy - self.origin) / self.resolution).astype(jnp.int32)
        rows, cols = self.occupied.shape
        inside = (ij[..., 0] >= 0) & (ij[..., 0] < cols) & (ij[..., 1] >= 0) & (ij[..., 1] < rows)
        value = self.occupied[jnp.clip(ij[..., 1], 0, rows - 1), jnp.clip(ij[..., 0], 0, cols - 1)]
        return jnp.where(inside, value, 0.0)


def obstacle_cost(obstacles: ObstacleMap, weight: float, cars, blocks):
    """``weight`` per horizon step with the block's or the car's centre in an occupied cell: ``(K,)``
    for world poses ``cars, blocks (K, H, 3)``."""
    hits = obstacles.lookup(blocks[..., :2]) + obstacles.lookup(cars[..., :2])
    return weight * jnp.sum(hits, axis=-1)
