"""The MPC's cost, written once: every evaluator and every fused kernel calls :func:`stage_cost`.

Per horizon step (thesis eq. 4.6 and the terms added to it), for the block's world pose
``(x, y, theta)`` against the step's reference pose::

    track_t = q_x |x - x_ref| + q_y |y - y_ref| + q_theta |wrap(theta - theta_ref)|
    stage_t = track_t + w_slide |slide_t| + w_smooth |steer_t - steer_{t-1}|   (no smoothness at t = 0)
    cost    = sum_t stage_t + w_terminal track_{H-1}          (inf where it is not finite)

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


def stage_cost(terms: CostTerms, block_x, block_y, block_theta, slide, ref_t, steer, prev_steer, first):
    """``(stage, track)`` of one horizon step, elementwise: the block's world pose ``block_x,
    block_y`` m and ``block_theta`` rad, its ``slide`` m along the bumper, the step's reference
    ``ref_t = (x, y, theta)``, this step's and the previous step's ``steer`` rad, and ``first``
    (bool, broadcastable) where the step is the first (no smoothness term)."""
    track = terms.q_x * jnp.abs(block_x - ref_t[0]) + terms.q_y * jnp.abs(block_y - ref_t[1])
    if terms.q_theta:
        track = track + terms.q_theta * jnp.abs(wrap_angle(block_theta - ref_t[2]))
    else:  # weighted by 0, but a non-finite block heading still discards the rollout
        track = track + 0.0 * block_theta
    stage = track + terms.w_slide * jnp.abs(slide)
    if terms.w_smooth:
        stage = stage + jnp.where(first, 0.0, terms.w_smooth * jnp.abs(steer - prev_steer))
    return stage, track


def total_cost(terms: CostTerms, stage_sum, last_track):
    """The cost from the stages' sum and the last step's tracking error; ``inf`` where not finite
    (written without ``isfinite``, which Triton does not lower)."""
    cost = stage_sum + terms.w_terminal * last_track
    return jnp.where((cost == cost) & (jnp.abs(cost) < jnp.inf), cost, jnp.inf)


def trajectory_cost(terms: CostTerms, block, rel, controls, ref):
    """Cost ``(K,)`` of world block poses ``block (K, H, 3)``, block poses relative to the car
    ``rel (K, H, 3)`` and the candidates ``controls (K, H, 2)``, against ``ref (H, 3)``."""
    steer = controls[..., 1]
    prev = jnp.concatenate([steer[..., :1], steer[..., :-1]], axis=-1)
    first = jnp.arange(steer.shape[-1]) == 0
    stage, track = stage_cost(
        terms,
        block[..., 0],
        block[..., 1],
        block[..., 2],
        rel[..., 1],
        (ref[:, 0], ref[:, 1], ref[:, 2]),
        steer,
        prev,
        first,
    )
    return total_cost(terms, jnp.sum(stage, axis=-1), track[..., -1])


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
