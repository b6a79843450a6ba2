"""Counter-based noise: Gaussian against SciPy, reproducible, the same in XLA and in the kernel."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from pushjax import noise


def test_normal_pair_is_standard_normal_and_independent():
    z0, z1 = noise.normal_pair(jnp.uint32(12345), jnp.uint32(678), jnp.arange(100_000, dtype=jnp.uint32))
    z0, z1 = np.asarray(z0, np.float64), np.asarray(z1, np.float64)
    for z in (z0, z1):
        assert abs(z.mean()) < 0.015 and abs(z.std() - 1.0) < 0.015
        assert stats.kstest(z, "norm").pvalue > 1e-3
    assert abs(np.corrcoef(z0, z1)[0, 1]) < 0.015
    assert abs(np.corrcoef(z0[:-1], z0[1:])[0, 1]) < 0.015  # neighbouring counters do not correlate
    other, _ = noise.normal_pair(jnp.uint32(12346), jnp.uint32(678), jnp.arange(100_000, dtype=jnp.uint32))
    assert abs(np.corrcoef(z0, np.asarray(other))[0, 1]) < 0.015  # nor do neighbouring seeds


def test_mppi_candidates_keep_the_nominal_first_and_respect_the_bounds():
    rng = np.random.default_rng(0)
    nominal = jnp.asarray(np.stack([np.full(7, 0.5), rng.uniform(-0.2, 0.2, 7)], -1), jnp.float32)
    sampling = noise.Sampling(speed_std=0.2, steer_std=0.1, speed_bounds=(0.0, 0.8), steer_bounds=(-0.3, 0.25))
    seed = noise.seed_words(jax.random.PRNGKey(3))
    cands = np.asarray(noise.sample(nominal, seed, 5000, sampling))
    assert cands.shape == (5000, 7, 2)
    np.testing.assert_array_equal(cands[0], np.asarray(nominal))
    assert cands[..., 0].min() >= 0.0 and cands[..., 0].max() <= 0.8
    assert cands[..., 1].min() >= -0.3 and cands[..., 1].max() <= 0.25
    inner = cands[1:, 0, 1][(cands[1:, 0, 1] > -0.3) & (cands[1:, 0, 1] < 0.25)]
    assert abs(np.std(cands[1:, 3, 0] - 0.5) - 0.2) < 0.05 and np.std(inner) > 0.08
    again = np.asarray(noise.sample(nominal, seed, 5000, sampling))
    np.testing.assert_array_equal(again, cands)  # a pure function of seed and counter
    other = np.asarray(noise.sample(nominal, noise.seed_words(jax.random.PRNGKey(4)), 5000, sampling))
    assert np.mean(other[1:] != cands[1:]) > 0.5


@pytest.mark.parametrize("make", [jax.random.PRNGKey, jax.random.key])
def test_seed_words_of_raw_and_typed_keys(make):
    a, b = noise.seed_words(make(7))
    assert a.dtype == jnp.uint32 and b.dtype == jnp.uint32
    np.testing.assert_array_equal([a, b], np.asarray(jax.random.PRNGKey(7)))


def test_the_kernel_draws_the_xla_candidates():
    from pushjax.mpc.cost import CostTerms
    from pushjax.mpc.evaluators import fused_gpu

    h, k = 6, 130
    nominal = jnp.tile(jnp.asarray([0.5, 0.05], jnp.float32), (h, 1))
    sampling = noise.Sampling(0.1, 0.12, (0.0, 1.0), (-0.38, 0.38))
    seed = noise.seed_words(jax.random.PRNGKey(1))
    _, cands_t = fused_gpu.sample_rollout_cost(
        jnp.zeros(3),
        jnp.asarray([0.27, 0.0, 0.0]),
        nominal,
        seed,
        k,
        sampling,
        jnp.zeros((h, 3)),
        CostTerms(),
        0.12,
        block=32,
    )
    want = np.asarray(noise.sample(nominal, seed, k, sampling))
    np.testing.assert_allclose(np.asarray(cands_t[:, :, :k]).transpose(2, 0, 1), want, atol=1e-6)


def test_the_cpu_draws_sums_and_single_candidates_are_the_sampled_ones():
    """Polynomial trigonometry draws the backend's numbers to float rounding; the step-at-a-time
    helpers (one candidate, one step, the weighted sum, the loop's costs) give ``sample``'s."""
    from pushjax import fastmath
    from pushjax.mpc.cost import CostTerms
    from pushjax.mpc.evaluators import fused_cpu

    rng = np.random.default_rng(5)
    h, k = 9, 257
    nominal = jnp.asarray(np.stack([rng.uniform(0.2, 0.8, h), rng.uniform(-0.3, 0.3, h)], -1), jnp.float32)
    sampling = noise.Sampling(0.1, 0.12, (0.0, 1.0), (-0.38, 0.38))
    seed = noise.seed_words(jax.random.PRNGKey(11))
    fast = np.asarray(noise.sample(nominal, seed, k, sampling, fastmath.sincos))
    np.testing.assert_allclose(fast, np.asarray(noise.sample(nominal, seed, k, sampling)), atol=2e-6)
    for i in (0, 1, 200, k - 1):
        np.testing.assert_array_equal(np.asarray(noise.candidate(nominal, seed, i, sampling, fastmath.sincos)), fast[i])
    v, phi = noise.step_candidates(nominal, seed, 4, k, sampling, fastmath.sincos)
    np.testing.assert_array_equal(np.stack([np.asarray(v), np.asarray(phi)], -1), fast[:, 4])
    w = rng.uniform(0, 1, k).astype(np.float32)
    np.testing.assert_allclose(
        np.asarray(noise.weighted_sum(nominal, seed, jnp.asarray(w), sampling, fastmath.sincos)),
        np.einsum("k,khc->hc", w.astype(np.float64), fast),
        rtol=1e-5,
        atol=1e-5,
    )
    car, rel, ref = jnp.asarray([0.1, -0.2, 0.3]), jnp.asarray([0.27, 0.01, 0.0]), jnp.asarray(rng.normal(size=(h, 3)))
    drawn = fused_cpu.sample_rollout_cost(car, rel, nominal, seed, k, sampling, ref, CostTerms(w_smooth=0.2), 0.12)
    given = fused_cpu.rollout_cost(car, rel, jnp.asarray(fast), ref, CostTerms(w_smooth=0.2), 0.12)
    np.testing.assert_allclose(np.asarray(drawn), np.asarray(given), rtol=1e-6)
