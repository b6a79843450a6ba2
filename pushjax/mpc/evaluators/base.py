"""What every evaluator shares: how one MPC step's K candidate plans become K costs.

An evaluator is built inside the jitted step with what that step's rollouts share (the model's
params and encoded history, the car's pose, the reference) and answers two questions for any
scheme (:mod:`pushjax.mpc.schemes`):

    costs, pick = evaluator.costs(controls)                    # controls (K, H, 2) -> costs (K,)
    costs, pick, weighted_sum = evaluator.sample_costs(nominal, seed, k, sampling)

``pick(i)`` gives candidate ``i``'s world poses (car (H, 3), block (H, 3)) for the step's info;
``sample_costs`` scores the K Gaussian candidates of :func:`pushjax.noise.sample` and
``weighted_sum(w (K,))`` sums them with weights, so an evaluator may draw them itself and never
store them (the fused ones do). Which evaluator a controller uses is decided once, at
construction, by :func:`pushjax.mpc.evaluators.select`.
"""

from __future__ import annotations

from typing import ClassVar

import jax
import jax.numpy as jnp

from pushjax import noise, se2


def rollouts(model, params, carry, car_pose, controls, repeat: int):
    """World poses of ``controls (K, H, 2)`` through ``model`` from the car at ``car_pose (3,)``
    with the encoded history ``carry``, each control held for ``repeat`` model steps: (car (K, H, 3),
    block (K, H, 3), block relative to the car (K, H, 3)) at the end of each horizon step."""
    fine = jnp.repeat(controls, repeat, axis=1)
    cars, rels = model.rollout_batch(params, carry, car_pose, fine)
    cars, rels = cars[:, repeat - 1 :: repeat], rels[:, repeat - 1 :: repeat]
    return cars, se2.compose(cars, rels), rels


class Evaluator:
    """Rolls out and scores one step's candidates. ``mpc``: the :class:`~pushjax.mpc.MPC`;
    ``params``, ``carry``: the model's params and encoded history; ``car_pose (3,)`` m, m, rad;
    ``ref (H, 3)``: the reference pose of each horizon step; ``estimate``: the adaptive option's
    friction estimate (:mod:`pushjax.mpc.adaptation`; None without it); ``speed_cap (H,)`` m/s: the
    most speed each horizon step may plan (``mpc.landing``'s profile; None without landing), which
    schemes that build their own candidates apply to them (:meth:`~pushjax.mpc.schemes.Scheme.cap_speeds`)."""

    name: ClassVar[str]

    def __init__(self, mpc, params, carry, car_pose, ref, estimate=None, speed_cap=None):
        self.mpc, self.params, self.carry, self.car_pose, self.ref = mpc, params, carry, car_pose, ref
        self.estimate = estimate
        self.speed_cap = speed_cap
        self.terms = mpc.cost_terms

    @classmethod
    def applies(cls, mpc) -> bool:
        """Whether this evaluator can and should run ``mpc``'s steps (the first that does is used)."""
        raise NotImplementedError

    def costs(self, controls):
        """``(costs (K,), pick)`` of ``controls (K, H, 2)``; ``inf`` where a rollout is not finite."""
        raise NotImplementedError

    def sample_costs(self, nominal, seed, k: int, sampling: noise.Sampling):
        """``(costs (K,), pick, weighted_sum)`` of the K candidates ``noise.sample(nominal, seed, k,
        sampling)`` around ``nominal (H, 2)``; ``weighted_sum(w (K,)) -> (H, 2)``."""
        cands = noise.sample(nominal, seed, k, sampling)
        costs, pick = self.costs(cands)
        return costs, pick, lambda w: jnp.tensordot(w, cands, axes=(0, 0))

    def poses(self, controls):
        """World (car (H, 3), block (H, 3)) poses of one candidate ``controls (H, 2)``, through XLA."""
        cars, block, _ = rollouts(
            self.mpc.model, self.params, self.carry, self.car_pose, controls[None], self.mpc.repeat
        )
        return cars[0], block[0]


def fusable(mpc) -> bool:
    """Whether ``mpc``'s rollouts and cost may run fused: a model the fused evaluators model
    (``model.fused_cost``), ``fused_kernel`` not off, candidates on one device, no obstacle term, no
    adapted physics (which change the model's motion)."""
    c = mpc.config
    return bool(
        mpc.model.fused_cost
        and not mpc.adapted
        and c.fused_kernel != "off"
        and mpc.candidate_sharding is None
        and (mpc.obstacles is None or c.cost.w_obstacle == 0)
    )


def on_backend(name: str) -> bool:
    """Whether JAX's default backend is ``name`` ("cpu", "gpu", ...)."""
    return jax.default_backend() == name
