"""Transformer model: causality, sliding window = teacher forcing, vmap over candidates, training."""

import jax
import jax.numpy as jnp
import numpy as np

from pushjax.models import common
from pushjax.models.base import History
from pushjax.models.transformer import TransformerConfig, TransformerModel

CFG = TransformerConfig(d_model=16, heads=2, layers=2, mlp=24, head_features=(8,), history=8)


def params_for(model, seed=0):
    p = model.init_params(jax.random.key(seed))
    p["norm"] = dict(p["norm"], delta_std=jnp.full(3, 0.05))
    return p


def test_attention_is_causal():
    model = TransformerModel(config=CFG)
    params = params_for(model)
    rng = np.random.default_rng(0)
    rel = jnp.asarray(rng.normal(size=(8, 3)), jnp.float32)
    ctl = jnp.asarray(rng.normal(size=(8, 2)), jnp.float32)
    a = model.sequence_deltas(params, rel, ctl)
    b = model.sequence_deltas(params, rel.at[5:].set(0.0), ctl.at[5:].set(3.0))
    np.testing.assert_allclose(a[:5], b[:5], atol=1e-5)
    assert not np.allclose(a[5:], b[5:])


def test_step_on_a_short_or_full_window_equals_teacher_forcing():
    model = TransformerModel(config=CFG)
    params = params_for(model, 1)
    rng = np.random.default_rng(1)
    rel = rng.normal(size=(12, 3)) * 0.05
    ctl = rng.normal(size=(12, 2)) * 0.3
    for rows in (3, 8, 12):  # history shorter than, equal to and longer than the window
        carry = model.init(params, History.from_arrays(rel[:rows], ctl[:rows - 1], np.zeros(3), size=CFG.history))
        _, nxt = model.step(params, carry, jnp.zeros(3), jnp.asarray(ctl[rows - 1], jnp.float32))
        n = min(rows, CFG.history)
        seq = model.sequence_deltas(params, jnp.asarray(rel[rows - n:rows], jnp.float32),
                                    jnp.asarray(ctl[rows - n:rows], jnp.float32))
        expect = common.apply_delta(jnp.asarray(rel[rows - 1], jnp.float32), common.denorm_delta(params["norm"], seq[-1]))
        np.testing.assert_allclose(nxt, expect, atol=1e-5)


def test_rollout_slides_the_window_and_vmaps():
    model = TransformerModel(config=CFG)
    params = params_for(model, 2)
    rng = np.random.default_rng(2)
    carry = model.init(params, History.from_arrays(rng.normal(size=(4, 3)) * 0.05, rng.normal(size=(3, 2)),
                                                   np.zeros(3), size=CFG.history))
    controls = jnp.asarray(rng.normal(size=(3, 10, 2)) * 0.3, jnp.float32)  # 10 steps: the window fills up
    rels = jax.jit(jax.vmap(model.rollout, (None, None, None, 0)))(params, carry, jnp.zeros(3), controls)
    assert rels.shape == (3, 10, 3) and np.all(np.isfinite(rels))
    for k in range(3):
        np.testing.assert_allclose(rels[k], model.rollout(params, carry, jnp.zeros(3), controls[k]), atol=1e-5)
    # Stepping by hand: the carried window holds the last 8 predicted poses.
    c = carry
    for t in range(10):
        c, r = model.step(params, c, c.car, controls[0, t])
    np.testing.assert_allclose(c.block_rel[-1], rels[0, -1], atol=1e-5)
    np.testing.assert_allclose(c.block_rel[:], rels[0, 2:], atol=1e-5)
    assert int(c.length) == 8


def test_brief_training_beats_baselines(tmp_path, tmp_path_factory):
    from test_models_data import shared_dataset

    from pushjax import config as config_lib
    from pushjax import train as train_lib
    from pushjax.models.commands import evaluate_dir
    from pushjax.settings import Settings

    data = shared_dataset(tmp_path_factory)
    settings = config_lib.override(Settings(), train_lib.small_overrides("transformer") + ["train.steps=300"])
    train_lib.train("transformer", data, tmp_path / "tf", settings, progress=False)
    m = evaluate_dir(tmp_path / "tf", data, distances=(0.5,), samples=500, starts=6)["models"]
    print({k: (v["single_step_cm"], v["multi_step"]["0.5"]["final_cm"]) for k, v in m.items()})
    assert m["transformer"]["single_step_cm"] < m["stable"]["single_step_cm"]
    assert m["transformer"]["multi_step"]["0.5"]["final_cm"] < m["stable"]["multi_step"]["0.5"]["final_cm"]
    assert m["transformer"]["multi_step"]["0.5"]["final_cm"] < m["constant_velocity"]["multi_step"]["0.5"]["final_cm"]
