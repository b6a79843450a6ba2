"""The fused GPU evaluator: the stable-push model's K rollouts and their cost as Pallas kernels.

Under a stable push the block rides on the bumper, so a rollout is the car's bicycle arc per step
and the block's world pose follows from the constant relative pose (:mod:`pushjax.models.stable`).
XLA runs that as cumulative sums, trigonometry and the cost: a dozen kernels and several passes
over ``(K, H, 3)`` arrays for a few flops per element, so on a GPU the launches dominate. Here each
thread walks one candidate's horizon in registers and writes only its cost:

    costs = rollout_cost(car, rel, controls, ref, terms, dt)                 # given candidates
    costs, cands_t = sample_rollout_cost(car, rel, nominal, seed, k, sampling, ref, terms, dt)
    cars, blocks = best_rollout(car, rel, cands_t, best, dt)                 # one candidate's poses

``sample_rollout_cost`` also draws the MPPI candidates in the kernel (:mod:`pushjax.noise`, the
same numbers as :func:`pushjax.noise.sample` gives in XLA) and returns them as ``(H, 2, K)``. The cost is
:mod:`pushjax.mpc.cost` on the stable model's rollouts (obstacles are not handled here), in float32,
one horizon step at a time (:func:`~pushjax.mpc.evaluators.stable_steps.cost_step`). Off GPUs the
kernels run in Pallas' interpreter (slow, for tests); tests check them against NumPy and against the
XLA evaluator. :class:`FusedGPU` runs an MPC's steps through them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from pushjax import car as car_lib
from pushjax.models.pallas_util import launch as _launch
from pushjax.models.pallas_util import wrap_angle as _wrap
from pushjax.mpc.cost import CostTerms
from pushjax.mpc.evaluators.base import Evaluator, fusable, on_backend
from pushjax.mpc.evaluators.stable_steps import arc_step, cost_step, final_cost, start_carry
from pushjax.noise import Sampling, draw


def _start(car_pose, block_rel):
    return jnp.concatenate(
        [
            jnp.asarray(car_pose, jnp.float32).reshape(3),
            jnp.asarray(block_rel, jnp.float32).reshape(3),
            jnp.zeros(2, jnp.float32),
        ]
    )


def _check_block(block: int):
    if block < 1 or block & (block - 1):
        raise ValueError(f"block={block} must be a power of two")


def _steps(body, h: int, init, unroll: int | None):
    """``body(t, carry)`` for t = 0 .. h-1, ``unroll`` steps per loop iteration (default 1),
    unrolled by hand (Pallas' Triton lowering refuses ``fori_loop(unroll=...)``). On an H100
    unrolling gained at most ~10% and a 100-step unrolled kernel compiled for minutes."""
    u = max(1, min(h, unroll or 1))

    def chunk(i, carry):
        for j in range(u):
            carry = body(i * u + j, carry)
        return carry

    carry = jax.lax.fori_loop(0, h // u, chunk, init)
    for t in range(h - h % u, h):
        carry = body(jnp.int32(t), carry)
    return carry


def _cost_kernel(h, block, terms: CostTerms, dt, car_params, controls_at, unroll):
    """A kernel body: the cost of ``block`` candidates, whose step-t controls ``controls_at(refs, t)``
    gives as two (block,) vectors; ``refs = (start, ref, *rest)``, the cost written to ``refs[-1]``."""
    from jax.experimental import pallas as pl  # Pallas loads only where a kernel is built

    def kernel(*refs):
        start_ref, ref_ref, out_ref = refs[0], refs[1], refs[-1]
        rel = (start_ref[3], start_ref[4], start_ref[5])
        zero = jnp.zeros((block,), jnp.float32)
        k = pl.program_id(0) * block + jax.lax.broadcasted_iota(jnp.int32, (block,), 0)

        def body(t, carry):
            v, phi = controls_at(refs, t, k)
            ref_t = (ref_ref[t, 0], ref_ref[t, 1], ref_ref[t, 2])
            return cost_step(carry, v, phi, ref_t, t, rel, terms, dt, car_params)

        car = (start_ref[0], start_ref[1], start_ref[2])
        out_ref[...] = final_cost(_steps(body, h, start_carry(car, zero), unroll), terms)

    return kernel


def rollout_cost(
    car_pose,
    block_rel,
    controls,
    ref,
    terms: CostTerms,
    dt: float,
    car_params: car_lib.CarParams = car_lib.CarParams(),
    block: int = 128,
    num_warps: int = 4,
    unroll: int | None = None,
    interpret: bool | None = None,
):
    """Cost ``(K,)`` of each of ``controls (K, H, 2)`` (speed m/s, steer rad, each held ``dt`` s)
    for the car at ``car_pose (3,)`` pushing the block at ``block_rel (3,)`` (relative to the car),
    against the reference poses ``ref (H, 3)``. Non-finite costs come back as ``inf``.

    ``block`` candidates per program (a power of two); K is padded to a multiple of it. ``unroll``
    horizon steps per loop iteration (default 1). ``interpret`` defaults to
    True off GPUs. On an H100 128 candidates on 4 warps was the fastest setup at K = 16384, H = 100
    (experiments/bench_stable_kernel.py).
    """
    from jax.experimental import pallas as pl  # Pallas loads only where a kernel is built

    _check_block(block)
    k, h = controls.shape[0], controls.shape[1]
    kp = -(-k // block) * block
    u = jnp.pad(jnp.transpose(jnp.asarray(controls, jnp.float32), (1, 2, 0)), ((0, 0), (0, 0), (0, kp - k)))
    kernel = _cost_kernel(h, block, terms, dt, car_params, lambda refs, t, _: (refs[2][t, 0], refs[2][t, 1]), unroll)
    call = _launch(
        kernel,
        (kp // block,),
        [
            pl.BlockSpec((8,), lambda j: (0,)),
            pl.BlockSpec((h, 3), lambda j: (0, 0)),
            pl.BlockSpec((h, 2, block), lambda j: (0, 0, j)),
        ],
        pl.BlockSpec((block,), lambda j: (j,)),
        jax.ShapeDtypeStruct((kp,), jnp.float32),
        num_warps,
        interpret,
    )
    return call(_start(car_pose, block_rel), jnp.asarray(ref, jnp.float32).reshape(h, 3), u)[:k]


def sample_rollout_cost(
    car_pose,
    block_rel,
    nominal,
    seed,
    k: int,
    sampling: Sampling,
    ref,
    terms: CostTerms,
    dt: float,
    car_params: car_lib.CarParams = car_lib.CarParams(),
    block: int = 128,
    num_warps: int = 4,
    unroll: int | None = None,
    interpret: bool | None = None,
):
    """:func:`rollout_cost` of the K candidates :func:`pushjax.noise.sample` would draw around ``nominal (H, 2)``
    with ``seed = (seed0, seed1)`` (uint32 scalars), drawn inside the kernel. Returns (costs (K,),
    candidates ``(H, 2, Kp)``, K padded to a multiple of ``block``; columns past K are padding)."""
    from jax.experimental import pallas as pl  # Pallas loads only where a kernel is built

    _check_block(block)
    h = nominal.shape[0]
    kp = -(-k // block) * block

    def controls_at(refs, t, ks):
        nom_ref, seed_ref, cand_ref = refs[2], refs[3], refs[4]
        nv, nphi = nom_ref[t, 0], nom_ref[t, 1]
        counter = ks.astype(jnp.uint32) * jnp.uint32(h) + t.astype(jnp.uint32)
        v, phi = draw(sampling, (seed_ref[0], seed_ref[1]), nv, nphi, counter)
        v, phi = jnp.where(ks == 0, nv, v), jnp.where(ks == 0, nphi, phi)
        cand_ref[t, 0] = v
        cand_ref[t, 1] = phi
        return v, phi

    kernel = _cost_kernel(h, block, terms, dt, car_params, controls_at, unroll)
    seeds = jnp.stack([jnp.asarray(seed[0], jnp.uint32), jnp.asarray(seed[1], jnp.uint32)])
    call = _launch(
        lambda *refs: kernel(*refs[:4], refs[5], refs[4]),
        (kp // block,),
        [
            pl.BlockSpec((8,), lambda j: (0,)),
            pl.BlockSpec((h, 3), lambda j: (0, 0)),
            pl.BlockSpec((h, 2), lambda j: (0, 0)),
            pl.BlockSpec((2,), lambda j: (0,)),
        ],
        [pl.BlockSpec((block,), lambda j: (j,)), pl.BlockSpec((h, 2, block), lambda j: (0, 0, j))],
        (jax.ShapeDtypeStruct((kp,), jnp.float32), jax.ShapeDtypeStruct((h, 2, kp), jnp.float32)),
        num_warps,
        interpret,
    )
    costs, cands = call(
        _start(car_pose, block_rel),
        jnp.asarray(ref, jnp.float32).reshape(h, 3),
        jnp.asarray(nominal, jnp.float32),
        seeds,
    )
    return costs[:k], cands


def best_rollout(
    car_pose,
    block_rel,
    cands_t,
    best,
    dt: float,
    car_params: car_lib.CarParams = car_lib.CarParams(),
    unroll: int | None = None,
    interpret: bool | None = None,
):
    """World (car (H, 3), block (H, 3)) poses of candidate ``best`` (int scalar) of ``cands_t
    (H, 2, K)``, in one single-program kernel (XLA's version is several small kernels)."""
    from jax.experimental import pallas as pl  # Pallas loads only where a kernel is built

    h = cands_t.shape[0]

    def kernel(start_ref, best_ref, u_ref, out_ref):
        i = best_ref[0]
        rx, ry, rth = start_ref[3], start_ref[4], start_ref[5]
        col = jax.lax.broadcasted_iota(jnp.int32, (8,), 0)

        def body(t, carry):
            x, y, c, s, th = arc_step(*carry, u_ref[t, 0, i], u_ref[t, 1, i], dt, car_params)
            values = (x, y, _wrap(th), x + c * rx - s * ry, y + s * rx + c * ry, _wrap(th + rth))
            row = jnp.zeros((8,), jnp.float32)
            for j, val in enumerate(values):
                row = jnp.where(col == j, val, row)
            out_ref[t] = row
            return x, y, c, s, th

        th0 = start_ref[2]
        _steps(body, h, (start_ref[0], start_ref[1], jnp.cos(th0), jnp.sin(th0), th0), unroll)

    call = _launch(
        kernel,
        (1,),
        [
            pl.BlockSpec((8,), lambda j: (0,)),
            pl.BlockSpec((1,), lambda j: (0,)),
            pl.BlockSpec(cands_t.shape, lambda j: (0, 0, 0)),
        ],
        pl.BlockSpec((h, 8), lambda j: (0, 0)),
        jax.ShapeDtypeStruct((h, 8), jnp.float32),
        1,
        interpret,
    )
    out = call(_start(car_pose, block_rel), jnp.asarray(best, jnp.int32).reshape(1), cands_t)
    return out[:, :3], out[:, 3:6]


class FusedGPU(Evaluator):
    """The stable model's candidates rolled out and scored in one kernel; only the chosen
    candidate's poses are rebuilt (:func:`best_rollout`). MPPI's candidates are drawn in the kernel."""

    name = "fused_gpu"

    @classmethod
    def applies(cls, mpc) -> bool:
        # auto: on GPUs; an explicit precision also runs the kernels elsewhere (Pallas' interpreter).
        return fusable(mpc) and (mpc.config.fused_kernel != "auto" or on_backend("gpu"))

    def _args(self):
        return self.car_pose, self.carry.block_rel

    def costs(self, controls):
        mpc = self.mpc
        costs = rollout_cost(*self._args(), controls, self.ref, self.terms, mpc.config.step_dt, mpc.model.car_params)
        return costs, lambda i: self._best(controls[i][..., None], 0)

    def sample_costs(self, nominal, seed, k, sampling):
        mpc = self.mpc
        costs, cands_t = sample_rollout_cost(
            *self._args(), nominal, seed, k, sampling, self.ref, self.terms, mpc.config.step_dt, mpc.model.car_params
        )
        return (costs, lambda i: self._best(cands_t, i), lambda w: jnp.tensordot(cands_t[:, :, :k], w, axes=(2, 0)))

    def _best(self, cands_t, i):
        """(car (H, 3), block (H, 3)) of candidate ``i`` of ``cands_t (H, 2, K)``."""
        return best_rollout(*self._args(), cands_t, i, self.mpc.config.step_dt, self.mpc.model.car_params)
