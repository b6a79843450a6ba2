"""The general evaluator: every candidate rolled out through the model with ``vmap``, in XLA.

It runs any :class:`~pushjax.models.base.PushModel`: the model's ``rollout_batch`` gives the K
rollouts ``(K, H, 3)`` and :func:`pushjax.mpc.cost.trajectory_cost` scores them, plus the obstacle
term where the controller has a map. With ``mpc.shard_candidates`` the K candidates are split over
the local devices and XLA reduces across them.
"""

from __future__ import annotations

import jax

from pushjax.mpc.cost import obstacle_cost, trajectory_cost
from pushjax.mpc.evaluators.base import Evaluator, rollouts


class XLA(Evaluator):
    """Vectorised rollouts and cost; the fallback for every model and setting."""

    name = "xla"

    @classmethod
    def applies(cls, mpc) -> bool:
        return True

    def costs(self, controls):
        mpc = self.mpc
        if mpc.candidate_sharding is not None:
            # Each device rolls out its slice of K; XLA reduces argmin / weights across devices.
            controls = jax.lax.with_sharding_constraint(controls, mpc.candidate_sharding)
        cars, block, rel = rollouts(mpc.model, self.params, self.carry, self.car_pose, controls, mpc.repeat)
        cost = trajectory_cost(self.terms, block, rel, controls, self.ref)
        if mpc.obstacles is not None and mpc.config.cost.w_obstacle > 0:
            cost = cost + obstacle_cost(mpc.obstacles, mpc.config.cost.w_obstacle, cars, block)
        return cost, lambda i: (cars[i], block[i])
