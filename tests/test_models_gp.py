"""GP model: predictions and log marginal likelihood equal scikit-learn's at the same hyperparameters
(float64), the analytic gradient equals autodiff, the fit reaches scikit-learn's optimum, and a brief
fit on generated data beats the baselines."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

from pushjax.models import gp

JITTER = 1e-10


def sklearn_gp(x, y, ls, sf2, sn2, optimizer=None, restarts=0):
    kernel = ConstantKernel(sf2) * RBF(length_scale=np.asarray(ls)) + WhiteKernel(sn2)
    return GaussianProcessRegressor(
        kernel, alpha=JITTER, optimizer=optimizer, normalize_y=False, n_restarts_optimizer=restarts, random_state=0
    ).fit(x, y)


def test_predictions_and_likelihood_equal_sklearn():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(80, 5))
    y = np.sin(x[:, 0]) + 0.3 * x[:, 1] * x[:, 2] + 0.05 * rng.normal(size=80)
    xs = rng.normal(size=(30, 5))
    ls, sf2, sn2 = rng.uniform(0.5, 3.0, 5), 1.7, 0.02
    ref = sklearn_gp(x, y, ls, sf2, sn2)
    with jax.enable_x64(True):
        h = (jnp.log(jnp.asarray(ls)), jnp.log(sf2), jnp.log(sn2))
        lml = gp.log_marginal_likelihood(jnp.asarray(x), jnp.asarray(y), *h, JITTER)
        alpha = gp.solve_alpha(jnp.asarray(x), jnp.asarray(y), *h, JITTER)
        mean = gp.predict_mean(jnp.asarray(x), alpha, jnp.asarray(xs), h[0], h[1])
        # The model's own (per-output) prediction path, with all three outputs the same GP.
        params = {
            "x": jnp.asarray(x),
            "alpha": jnp.stack([alpha] * 3),
            "log_ls": jnp.stack([h[0]] * 3),
            "log_sf2": jnp.full(3, h[1]),
            "log_sn2": jnp.full(3, h[2]),
        }
        per_out = jax.vmap(lambda q: gp.GPModel._mean(params, q))(jnp.asarray(xs))
        value, grad = gp.lml_and_grad(
            jnp.asarray(x), jnp.asarray(y), {"log_ls": h[0], "log_sf2": h[1], "log_sn2": h[2]}, JITTER
        )
        auto = jax.grad(
            lambda hh: gp.log_marginal_likelihood(
                jnp.asarray(x), jnp.asarray(y), hh["log_ls"], hh["log_sf2"], hh["log_sn2"], JITTER
            )
        )({"log_ls": h[0], "log_sf2": jnp.asarray(h[1]), "log_sn2": jnp.asarray(h[2])})
    np.testing.assert_allclose(float(lml), ref.log_marginal_likelihood_value_, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(float(value), ref.log_marginal_likelihood_value_, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(mean), ref.predict(xs), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(per_out), np.repeat(ref.predict(xs)[:, None], 3, 1), rtol=1e-5, atol=1e-5)
    for k in grad:
        np.testing.assert_allclose(np.asarray(grad[k]), np.asarray(auto[k]), rtol=1e-6, atol=1e-8)


def test_fitted_likelihood_reaches_sklearn_optimum():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(120, 5))
    y = np.stack([np.sin(1.5 * x[:, 0]) + 0.5 * x[:, 3], np.tanh(x[:, 1] * x[:, 2])], 1) + 0.05 * rng.normal(
        size=(120, 2)
    )
    cfg = gp.GPConfig(points=120, fit_points=120, restarts=6, fit_steps=500, lr=0.25, noise_min=1e-5, jitter=JITTER)
    with jax.enable_x64(True):
        _, _, _, lml, _ = gp.fit_hyperparameters(jnp.asarray(x), jnp.asarray(y), cfg, jax.random.key(0))
    for d in range(2):
        ref = sklearn_gp(x, y[:, d], np.ones(5), 1.0, 1e-2, optimizer="fmin_l_bfgs_b", restarts=5)
        best = ref.log_marginal_likelihood_value_
        print(d, float(lml[d]), best)
        assert float(lml[d]) >= best - max(0.5, 2e-3 * abs(best))


def test_an_integer_history_starts_a_float_carry():
    from pushjax.models.base import History
    from pushjax.models.gp import GPModel

    rows = np.array([[1, 0, 0], [2, 1, 0]])
    ints = History(block_rel=rows, control=np.zeros((2, 2), int), length=np.int32(2), car=np.zeros(3, int))
    floats = History(
        block_rel=rows.astype(np.float32),
        control=np.zeros((2, 2), np.float32),
        length=np.int32(2),
        car=np.zeros(3, np.float32),
    )
    model = GPModel(config=gp.GPConfig(velocity_input=True))
    a, b = model.init(None, ints), model.init(None, floats)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        assert x.dtype == jnp.float32
        np.testing.assert_array_equal(x, y)


def test_config_bounds():
    from pushjax.config import ConfigError

    with pytest.raises(ConfigError, match="points"):
        gp.GPConfig(points=3001)
    with pytest.raises(ConfigError, match="fit_points"):
        gp.GPConfig(points=100, fit_points=200)


def test_brief_fit_beats_baselines_and_vmaps(tmp_path, tmp_path_factory):
    from test_models_data import shared_dataset

    from pushjax import config as config_lib
    from pushjax import train as train_lib
    from pushjax.models import checkpoint
    from pushjax.models.base import History
    from pushjax.models.evaluate import evaluate_dir
    from pushjax.settings import Settings

    data = shared_dataset(tmp_path_factory)
    settings = config_lib.override(Settings(), train_lib.small_overrides("gp"))
    train_lib.train("gp", data, tmp_path / "gp", settings, progress=False)
    m = evaluate_dir(tmp_path / "gp", data, distances=(0.5,), samples=500, starts=6)["models"]
    print({k: (v["single_step_cm"], v["multi_step"]["0.5"]["final_cm"]) for k, v in m.items()})
    assert m["gp"]["single_step_cm"] < m["stable"]["single_step_cm"]
    assert m["gp"]["multi_step"]["0.5"]["final_cm"] < m["constant_velocity"]["multi_step"]["0.5"]["final_cm"]
    model, params, _ = checkpoint.load(tmp_path / "gp")
    assert params["x"].shape == (300, 8) and params["alpha"].shape == (3, 300)
    carry = model.init(params, History.from_arrays(np.array([[0.27, 0.0, 0.0]]), np.zeros((0, 2)), np.zeros(3)))
    controls = jnp.asarray(np.random.default_rng(2).uniform([0.3, -0.3], [1.0, 0.3], (4, 5, 2)), jnp.float32)
    rels = jax.vmap(model.rollout, (None, None, None, 0))(params, carry, jnp.zeros(3), controls)
    # float32 sums k(x, X) @ alpha over |alpha| ~ 1e3 terms: batched and single orders differ by ~1e-5.
    for k in range(4):
        np.testing.assert_allclose(rels[k], model.rollout(params, carry, jnp.zeros(3), controls[k]), atol=1e-4)
