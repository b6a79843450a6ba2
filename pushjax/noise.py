"""Counter-based Gaussian noise that gives the same numbers in XLA and inside a Pallas kernel.

A sample is a pure function of a 64-bit seed and an integer counter: two rounds of an integer hash
(the "lowbias32" mixer, full avalanche in 32 bits), two uniforms, then Box-Muller. A GPU kernel can
draw its own candidates this way instead of reading them from a separate random-number kernel,
and the XLA code path draws exactly the same ones, so both paths give the same controls.

    z_speed, z_steer = normal_pair(seed0, seed1, counter)   # uint32 seed words and counters
    cands = sample(nominal, seed_words(key), k, Sampling(...))   # MPPI's K candidates (K, H, 2)
    u_7 = candidate(nominal, seed_words(key), 7, Sampling(...))  # candidate 7 alone (H, 2)

Every function takes ``sincos`` for the Box-Muller angle: the backend's sin and cos by default (the
GPU kernel's numbers), or :func:`pushjax.fastmath.sincos`, which the CPU path uses (XLA's CPU sin
and cos are scalar calls); the two draw the same numbers to within ~1e-6.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from pushjax.fastmath import jnp_sincos


def _mix(x):
    """lowbias32: a bijective uint32 hash with near-ideal avalanche."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def _uniform(bits):
    """Uniform in (0, 1) from the top 24 bits (never 0, so log is finite)."""
    return ((bits >> 8).astype(jnp.float32) + 0.5) * (2.0**-24)


def normal_pair(seed0, seed1, counter, sincos=jnp_sincos):
    """Two independent standard normals per element of ``counter`` (uint32), for the seed words
    ``seed0, seed1`` (uint32 scalars). Each counter value must be used once per seed."""
    c = counter.astype(jnp.uint32) * jnp.uint32(2)
    a = _mix(_mix(c ^ seed0) ^ seed1)
    b = _mix(_mix((c + jnp.uint32(1)) ^ seed0) ^ seed1)
    r = jnp.sqrt(-2.0 * jnp.log(_uniform(a)))
    sin, cos = sincos((2.0 * jnp.pi) * _uniform(b))
    return r * cos, r * sin


def seed_words(key):
    """The two uint32 words of a PRNG key (raw ``uint32[2]`` or a typed threefry key)."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    return key[0].astype(jnp.uint32), key[1].astype(jnp.uint32)


@dataclasses.dataclass(frozen=True)
class Sampling:
    """MPPI candidates: ``clip(nominal + N(0, diag(std)))``; candidate 0 is the nominal itself."""

    speed_std: float
    steer_std: float
    speed_bounds: tuple[float, float]
    steer_bounds: tuple[float, float]


def draw(sampling: Sampling, seed, nominal_v, nominal_phi, counter, sincos=jnp_sincos):
    """Noisy, clipped (speed, steer) around the nominal ones for ``counter = k * H + t`` (candidate
    k, step t; uint32); arrays broadcast. ``seed = (seed0, seed1)``, uint32 scalars."""
    z_v, z_phi = normal_pair(seed[0], seed[1], counter, sincos)
    v = jnp.clip(nominal_v + sampling.speed_std * z_v, *sampling.speed_bounds)
    phi = jnp.clip(nominal_phi + sampling.steer_std * z_phi, *sampling.steer_bounds)
    return v, phi


def sample(nominal, seed, k: int, sampling: Sampling, sincos=jnp_sincos):
    """MPPI's K candidates ``(K, H, 2)`` around ``nominal (H, 2)``, candidate 0 the nominal itself:
    the numbers :func:`pushjax.mpc.evaluators.fused_gpu.sample_rollout_cost` draws inside its kernel."""
    return _candidates(nominal, seed, jnp.arange(k, dtype=jnp.uint32)[:, None], sampling, sincos)


def candidate(nominal, seed, index, sampling: Sampling, sincos=jnp_sincos):
    """Candidate ``index`` of :func:`sample`, alone: ``(H, 2)``. ``index`` is an int scalar in
    ``0 .. K-1`` and may be traced, so it is not checked (a negative one does not count from the end)."""
    return _candidates(nominal, seed, jnp.asarray(index).astype(jnp.uint32).reshape(1, 1), sampling, sincos)[0]


def step_candidates(nominal, seed, t, k: int, sampling: Sampling, sincos=jnp_sincos):
    """Step ``t`` (int, may be traced) of all K candidates of :func:`sample`: (speed (K,), steer (K,))."""
    h = nominal.shape[0]
    ks = jnp.arange(k, dtype=jnp.uint32)
    nv, nphi = nominal[t, 0], nominal[t, 1]
    v, phi = draw(sampling, seed, nv, nphi, ks * jnp.uint32(h) + jnp.asarray(t).astype(jnp.uint32), sincos)
    return jnp.where(ks == 0, nv, v), jnp.where(ks == 0, nphi, phi)


def weighted_sum(nominal, seed, weights, sampling: Sampling, sincos=jnp_sincos):
    """``sum_k weights[k] * sample(nominal, seed, K, sampling)[k]``: ``(H, 2)`` for ``weights (K,)``.

    Drawn again a step at a time, each step's K candidates summed at once, so nothing of size
    ``K x H`` is stored (on the 2-core CPU, K = 65536: 3.4 ms at H = 12 and 25 ms at H = 100, against
    ~80 ms and several hundred through ``sample``'s interleaved ``(K, H, 2)``)."""

    h = nominal.shape[0]

    def row(t, out):
        v, phi = step_candidates(nominal, seed, t, weights.shape[0], sampling, sincos)
        return out.at[t].set(jnp.stack([jnp.sum(v * weights), jnp.sum(phi * weights)]))

    return jax.lax.fori_loop(0, h, row, jnp.zeros((h, 2), jnp.float32))


def _candidates(nominal, seed, ks, sampling: Sampling, sincos):
    """The candidates numbered ``ks (N, 1)`` (uint32) around ``nominal (H, 2)``: ``(N, H, 2)``."""
    h = nominal.shape[0]
    counter = ks * jnp.uint32(h) + jnp.arange(h, dtype=jnp.uint32)[None]
    v, phi = draw(sampling, seed, nominal[None, :, 0], nominal[None, :, 1], counter, sincos)
    cands = jnp.stack([v, phi], axis=-1)
    return jnp.where((ks == 0)[..., None], nominal[None], cands)
