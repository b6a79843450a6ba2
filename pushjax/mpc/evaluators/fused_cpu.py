"""The fused CPU evaluator: the stable-push model's K rollouts and cost as one XLA loop over H.

The GPU kernels (:mod:`.fused_gpu`) walk each candidate's horizon in registers. Here the same step
(:func:`~pushjax.mpc.evaluators.stable_steps.cost_step`) runs on ``(K,)`` vectors inside a
``fori_loop`` over the H steps. Nothing of size ``K x H`` is stored: the MPPI candidates are drawn
inside the loop, a step at a time, from the counter-based noise, and drawn again for the weighted
sum. Sine and cosine are :func:`pushjax.fastmath.sincos`, because XLA's CPU ``sin`` and ``cos`` are
scalar library calls. On the 2-core CPU the whole MPC step is 1.2x faster than with the vectorised
rollout at K = 256 and 9.5x at K = 65536, H = 12 (12.6 ms against 120 ms;
``python -m experiments.bench_mpc``, models stable and stable-xla)::

    costs = rollout_cost(car, rel, controls, ref, terms, dt)                 # given (K, H, 2)
    costs = sample_rollout_cost(car, rel, nominal, seed, k, sampling, ref, terms, dt)

The candidates themselves come from :func:`pushjax.noise.sample` (or ``noise.candidate``) with
``sincos=fastmath.sincos``: the numbers this loop draws.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from pushjax import car as car_lib
from pushjax import noise
from pushjax.fastmath import sincos
from pushjax.mpc.cost import CostTerms
from pushjax.mpc.evaluators.base import Evaluator, fusable, on_backend
from pushjax.mpc.evaluators.stable_steps import cost_step, final_cost, start_carry


def _loop(car_pose, block_rel, ref, terms: CostTerms, dt, car_params, k: int, h: int, controls_at):
    """Costs ``(K,)``: :func:`cost_step` for t = 0 .. H-1 with the controls ``controls_at(t)`` gives."""
    car_pose = jnp.asarray(car_pose, jnp.float32).reshape(3)
    rel = tuple(jnp.asarray(block_rel, jnp.float32).reshape(3))
    ref = jnp.asarray(ref, jnp.float32).reshape(h, 3)

    def body(t, carry):
        v, phi = controls_at(t)
        return cost_step(carry, v, phi, (ref[t, 0], ref[t, 1], ref[t, 2]), t, rel, terms, dt, car_params, sincos)

    carry = jax.lax.fori_loop(0, h, body, start_carry(car_pose, jnp.zeros((k,), jnp.float32)))
    return final_cost(carry, terms)


def rollout_cost(
    car_pose, block_rel, controls, ref, terms: CostTerms, dt: float, car_params: car_lib.CarParams = car_lib.CarParams()
):
    """Cost ``(K,)`` of each of ``controls (K, H, 2)`` (speed m/s, steer rad, each held ``dt`` s)
    for the car at ``car_pose (3,)`` pushing the block at ``block_rel (3,)`` (relative to the car),
    against the reference poses ``ref (H, 3)``; as :func:`.fused_gpu.rollout_cost`. Non-finite
    costs come back as ``inf``."""
    k, h = controls.shape[0], controls.shape[1]
    u = jnp.transpose(jnp.asarray(controls, jnp.float32), (1, 2, 0))  # (H, 2, K): each step's row contiguous
    return _loop(car_pose, block_rel, ref, terms, dt, car_params, k, h, lambda t: (u[t, 0], u[t, 1]))


def sample_rollout_cost(
    car_pose,
    block_rel,
    nominal,
    seed,
    k: int,
    sampling: noise.Sampling,
    ref,
    terms: CostTerms,
    dt: float,
    car_params: car_lib.CarParams = car_lib.CarParams(),
):
    """:func:`rollout_cost` of the K candidates ``noise.sample(nominal, seed, k, sampling,
    sincos=fastmath.sincos)`` would give around ``nominal (H, 2)`` (candidate 0 the nominal itself),
    drawn a step at a time inside the loop. ``seed = (seed0, seed1)``, uint32 scalars. Costs ``(K,)``."""
    nominal = jnp.asarray(nominal, jnp.float32)
    return _loop(
        car_pose,
        block_rel,
        ref,
        terms,
        dt,
        car_params,
        k,
        nominal.shape[0],
        lambda t: noise.step_candidates(nominal, seed, t, k, sampling, sincos),
    )


class FusedCPU(Evaluator):
    """The stable model's rollouts and cost as one loop; the chosen candidate's poses through XLA."""

    name = "fused_cpu"

    @classmethod
    def applies(cls, mpc) -> bool:
        return fusable(mpc) and mpc.config.fused_kernel == "auto" and on_backend("cpu")

    def costs(self, controls):
        mpc = self.mpc
        costs = rollout_cost(
            self.car_pose,
            self.carry.block_rel,
            controls,
            self.ref,
            self.terms,
            mpc.config.step_dt,
            mpc.model.car_params,
        )
        return costs, lambda i: self.poses(controls[i])

    def sample_costs(self, nominal, seed, k, sampling):
        mpc = self.mpc
        costs = sample_rollout_cost(
            self.car_pose,
            self.carry.block_rel,
            nominal,
            seed,
            k,
            sampling,
            self.ref,
            self.terms,
            mpc.config.step_dt,
            mpc.model.car_params,
        )
        return (
            costs,
            lambda i: self.poses(noise.candidate(nominal, seed, i, sampling, sincos)),
            lambda w: noise.weighted_sum(nominal, seed, w, sampling, sincos),
        )
