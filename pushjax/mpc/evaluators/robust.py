"""The robust option's evaluator: every candidate rolled out in M worlds and scored by a risk.

``mpc.robust.samples = M > 0`` selects it for every model (:mod:`pushjax.mpc.robust` says what the
worlds are and how the risk blends their costs). The M rollouts are one more ``vmap`` of the XLA
evaluator's rollout and cost, in the same jitted step; ``pick(i)`` shows candidate ``i`` in the
model's own world (the adaptive estimate's, where ``mpc.adapt`` is on).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from pushjax import se2
from pushjax.mpc.cost import obstacle_cost, trajectory_cost
from pushjax.mpc.evaluators.base import Evaluator, rollouts
from pushjax.mpc.robust import risk_cost


class Robust(Evaluator):
    """Rollouts and cost under the M worlds of ``mpc.robust_worlds`` (physics values and slip
    scenarios), reduced to one cost per candidate by ``mpc.robust.risk``."""

    name = "robust"

    @classmethod
    def applies(cls, mpc) -> bool:
        return mpc.config.robust.enabled

    def _world_cost(self, controls, physics, slip):
        """Costs ``(K,)`` of ``controls (K, H, 2)`` in one world: ``physics`` values for the model,
        ``slip`` () the scenario's extra slip coefficient (m per m driven per rad)."""
        mpc = self.mpc
        params, carry = self.params, self.carry
        if physics:
            params, carry = mpc.model.with_physics(params, carry, physics)
        cars, block, rel = rollouts(mpc.model, params, carry, self.car_pose, controls, mpc.repeat)
        if mpc.config.robust.slide_std:
            extra = jnp.cumsum(-slip * controls[..., 1] * controls[..., 0] * mpc.config.step_dt, axis=-1)
            rel = rel.at[..., 1].add(extra)
            block = se2.compose(cars, rel)
        cost = trajectory_cost(self.terms, block, rel, controls, self.ref)
        if mpc.obstacles is not None and mpc.config.cost.w_obstacle > 0:
            cost = cost + obstacle_cost(mpc.obstacles, mpc.config.cost.w_obstacle, cars, block)
        return cost

    def costs(self, controls):
        physics, slip = self.mpc.robust_worlds(self.estimate)
        per_world = jax.vmap(self._world_cost, (None, 0, 0))(controls, physics, slip)  # (M, K)
        r = self.mpc.config.robust
        return risk_cost(per_world, r.risk, r.alpha, r.weight), lambda i: self.poses(controls[i])
