"""Transformer model: causality, cached stepping = teacher forcing, vmap over candidates, version-1
checkpoints, training."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pushjax.models import checkpoint, common
from pushjax.models.base import History
from pushjax.models.transformer import TransformerConfig, TransformerModel

CFG = TransformerConfig(d_model=16, heads=2, layers=2, mlp=24, head_features=(8,), history=8)
LEGACY = TransformerConfig(d_model=16, heads=2, layers=2, mlp=24, head_features=(8,), history=8, attention="recompute")


def params_for(model, seed=0):
    p = model.init_params(jax.random.key(seed))
    p["norm"] = dict(p["norm"], delta_std=jnp.full(3, 0.05))
    # Random relative-position biases (they start at zero), so the tests see them.
    p["net"] = jax.tree_util.tree_map_with_path(
        lambda path, a: (
            a + 0.5 * jax.random.normal(jax.random.key(seed + 7), a.shape)
            if "rel_bias" in jax.tree_util.keystr(path)
            else a
        ),
        p["net"],
    )
    return p


@pytest.mark.parametrize("cfg", [CFG, LEGACY], ids=["cached", "recompute"])
def test_attention_is_causal(cfg):
    model = TransformerModel(config=cfg)
    params = params_for(model)
    rng = np.random.default_rng(0)
    rel = jnp.asarray(rng.normal(size=(8, 3)), jnp.float32)
    ctl = jnp.asarray(rng.normal(size=(8, 2)), jnp.float32)
    seq = jax.jit(model.sequence_deltas)
    a = seq(params, rel, ctl)
    b = seq(params, rel.at[5:].set(0.0), ctl.at[5:].set(3.0))
    np.testing.assert_allclose(a[:5], b[:5], atol=1e-5)
    assert not np.allclose(a[5:], b[5:])


def test_cached_attention_window_and_receptive_field():
    # band 4 (automatic: 2 layers x 3 rows back + 1 = 7 <= history 8); a row sees 2 x 3 rows back.
    model = TransformerModel(config=CFG)
    assert CFG.band == 4
    params = params_for(model)
    rng = np.random.default_rng(3)
    rel = jnp.asarray(rng.normal(size=(12, 3)), jnp.float32)
    ctl = jnp.asarray(rng.normal(size=(12, 2)), jnp.float32)
    seq = jax.jit(model.sequence_deltas)
    a = seq(params, rel, ctl)
    b = seq(params, rel.at[3].set(5.0), ctl.at[3].set(-4.0))
    np.testing.assert_allclose(a[10:], b[10:], atol=1e-5)  # row 10 reaches back to row 4 only
    assert not np.allclose(a[9], b[9], atol=1e-4)  # row 9 reaches row 3


@pytest.mark.parametrize("cfg", [CFG, LEGACY], ids=["cached", "recompute"])
def test_step_on_a_short_or_full_window_equals_teacher_forcing(cfg):
    model = TransformerModel(config=cfg)
    params = params_for(model, 1)
    rng = np.random.default_rng(1)
    rel = rng.normal(size=(12, 3)) * 0.05
    ctl = rng.normal(size=(12, 2)) * 0.3
    init, step, seq = jax.jit(model.init), jax.jit(model.step), jax.jit(model.sequence_deltas)
    for rows in (1, 3, 8, 12):  # history shorter than, equal to and longer than the window
        carry = init(params, History.from_arrays(rel[:rows], ctl[: rows - 1], np.zeros(3), size=cfg.history))
        _, nxt = step(params, carry, jnp.zeros(3), jnp.asarray(ctl[rows - 1], jnp.float32))
        n = min(rows, cfg.history)
        out = seq(
            params, jnp.asarray(rel[rows - n : rows], jnp.float32), jnp.asarray(ctl[rows - n : rows], jnp.float32)
        )
        expect = common.apply_delta(
            jnp.asarray(rel[rows - 1], jnp.float32), common.denorm_delta(params["norm"], out[-1])
        )
        np.testing.assert_allclose(nxt, expect, atol=1e-5)


def test_cached_rollout_equals_teacher_forcing_on_its_own_predictions():
    # init + 15 cached steps (past the history size) = one parallel pass over history + predictions.
    model = TransformerModel(config=CFG)
    params = params_for(model, 2)
    rng = np.random.default_rng(2)
    rel = rng.normal(size=(5, 3)) * 0.05
    ctl = rng.normal(size=(20, 2)) * 0.3
    hist = History.from_arrays(rel, ctl[:4], np.zeros(3), size=CFG.history)
    controls = jnp.asarray(np.stack([ctl[4:19], ctl[5:20], ctl[4:19][::-1]]), jnp.float32)
    out = jax.jit(jax.vmap(model.rollout, (None, None, None, 0)))(
        params, model.init(params, hist), jnp.zeros(3), controls
    )
    assert out.shape == (3, 15, 3) and np.all(np.isfinite(out))
    sequence = jax.jit(model.sequence_deltas)
    for k in range(3):
        poses = np.concatenate([rel, np.asarray(out[k, :-1])])
        seq = sequence(
            params, jnp.asarray(poses, jnp.float32), jnp.asarray(np.concatenate([ctl[:4], controls[k]]), jnp.float32)
        )
        expect = common.apply_delta(jnp.asarray(poses[4:], jnp.float32), common.denorm_delta(params["norm"], seq[4:]))
        np.testing.assert_allclose(out[k], expect, atol=1e-5)


def test_recompute_rollout_slides_the_window_and_vmaps():
    model = TransformerModel(config=LEGACY)
    params = params_for(model, 2)
    rng = np.random.default_rng(2)
    carry = model.init(
        params,
        History.from_arrays(rng.normal(size=(4, 3)) * 0.05, rng.normal(size=(3, 2)), np.zeros(3), size=LEGACY.history),
    )
    controls = jnp.asarray(rng.normal(size=(3, 10, 2)) * 0.3, jnp.float32)  # 10 steps: the window fills up
    rels = jax.jit(jax.vmap(model.rollout, (None, None, None, 0)))(params, carry, jnp.zeros(3), controls)
    assert rels.shape == (3, 10, 3) and np.all(np.isfinite(rels))
    for k in range(3):
        np.testing.assert_allclose(rels[k], model.rollout(params, carry, jnp.zeros(3), controls[k]), atol=1e-5)
    # Stepping by hand: the carried window holds the last 8 predicted poses.
    c, step = carry, jax.jit(model.step)
    for t in range(10):
        c, r = step(params, c, c.car, controls[0, t])
    np.testing.assert_allclose(c.block_rel[-1], rels[0, -1], atol=1e-5)
    np.testing.assert_allclose(c.block_rel[:], rels[0, 2:], atol=1e-5)
    assert int(c.length) == 8


def test_version_1_checkpoint_loads_as_the_recomputed_window(tmp_path):
    model = TransformerModel(config=LEGACY, dt=0.02)
    params = params_for(model, 4)
    checkpoint.save(tmp_path / "v1", model, params)
    spec = json.loads((tmp_path / "v1" / "model.json").read_text())
    spec["checkpoint_version"] = 1
    for field in ("attention", "window"):  # fields that version 1 did not have
        del spec["config"][field]
    (tmp_path / "v1" / "model.json").write_text(json.dumps(spec))
    loaded, p2, _ = checkpoint.load(tmp_path / "v1")
    assert loaded.config.attention == "recompute" and loaded == model
    h = History.from_arrays(np.full((3, 3), 0.1), np.full((2, 2), 0.5), np.zeros(3), size=8)
    u = jnp.full((4, 2), 0.5)
    np.testing.assert_allclose(
        loaded.rollout(p2, loaded.init(p2, h), h.car, u),
        model.rollout(params, model.init(params, h), h.car, u),
        atol=1e-7,
    )


def test_brief_training_beats_baselines(tmp_path, tmp_path_factory):
    from test_models_data import shared_dataset

    from pushjax import config as config_lib
    from pushjax import train as train_lib
    from pushjax.models.evaluate import evaluate_dir
    from pushjax.settings import Settings

    data = shared_dataset(tmp_path_factory)
    settings = config_lib.override(Settings(), train_lib.small_overrides("transformer") + ["train.steps=300"])
    train_lib.train("transformer", data, tmp_path / "tf", settings, progress=False)
    m = evaluate_dir(tmp_path / "tf", data, distances=(0.5,), samples=500, starts=6)["models"]
    print({k: (v["single_step_cm"], v["multi_step"]["0.5"]["final_cm"]) for k, v in m.items()})
    assert m["transformer"]["single_step_cm"] < m["stable"]["single_step_cm"]
    assert m["transformer"]["multi_step"]["0.5"]["final_cm"] < m["stable"]["multi_step"]["0.5"]["final_cm"]
    assert m["transformer"]["multi_step"]["0.5"]["final_cm"] < m["constant_velocity"]["multi_step"]["0.5"]["final_cm"]
