"""Counter-based Gaussian noise that gives the same numbers in XLA and inside a Pallas kernel.

A sample is a pure function of a 64-bit seed and an integer counter: two rounds of an integer hash
(the "lowbias32" mixer, full avalanche in 32 bits), two uniforms, then Box-Muller. A GPU kernel can
draw its own candidates this way instead of reading them from a separate random-number kernel,
and the XLA code path draws exactly the same ones, so both paths give the same controls.

    z_speed, z_steer = normal_pair(seed0, seed1, counter)   # uint32 seed words and counters
    cands = sample(nominal, seed_words(key), k, Sampling(...))   # MPPI's K candidates (K, H, 2)
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp


def _mix(x):
    """lowbias32: a bijective uint32 hash with near-ideal avalanche."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def _uniform(bits):
    """Uniform in (0, 1) from the top 24 bits (never 0, so log is finite)."""
    return ((bits >> 8).astype(jnp.float32) + 0.5) * (2.0 ** -24)


def normal_pair(seed0, seed1, counter):
    """Two independent standard normals per element of ``counter`` (uint32), for the seed words
    ``seed0, seed1`` (uint32 scalars). Each counter value must be used once per seed."""
    c = counter.astype(jnp.uint32) * jnp.uint32(2)
    a = _mix(_mix(c ^ seed0) ^ seed1)
    b = _mix(_mix((c + jnp.uint32(1)) ^ seed0) ^ seed1)
    r = jnp.sqrt(-2.0 * jnp.log(_uniform(a)))
    angle = (2.0 * jnp.pi) * _uniform(b)
    return r * jnp.cos(angle), r * jnp.sin(angle)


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


def draw(sampling: Sampling, seed, nominal_v, nominal_phi, counter):
    """Noisy, clipped (speed, steer) around the nominal ones for ``counter = k * H + t`` (candidate
    k, step t; uint32); arrays broadcast. ``seed = (seed0, seed1)``, uint32 scalars."""
    z_v, z_phi = normal_pair(seed[0], seed[1], counter)
    v = jnp.clip(nominal_v + sampling.speed_std * z_v, *sampling.speed_bounds)
    phi = jnp.clip(nominal_phi + sampling.steer_std * z_phi, *sampling.steer_bounds)
    return v, phi


def sample(nominal, seed, k: int, sampling: Sampling):
    """MPPI's K candidates ``(K, H, 2)`` around ``nominal (H, 2)``, candidate 0 the nominal itself:
    the numbers :func:`pushjax.models.stable_kernel.sample_rollout_cost` draws inside its kernel."""
    h = nominal.shape[0]
    ks = jnp.arange(k, dtype=jnp.uint32)[:, None]
    counter = ks * jnp.uint32(h) + jnp.arange(h, dtype=jnp.uint32)[None]
    v, phi = draw(sampling, seed, nominal[None, :, 0], nominal[None, :, 1], counter)
    cands = jnp.stack([v, phi], axis=-1)
    return jnp.where((ks == 0)[..., None], nominal[None], cands)
