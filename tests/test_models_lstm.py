"""LSTM model: NumPy reference of the cell, encoders and chained heads; masking of padded history;
teacher forcing equals init + step; vmap over candidates; brief training beats the baselines."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pushjax.models import common
from pushjax.models.base import History
from pushjax.models.lstm import LSTMConfig, LSTMModel

CFG = LSTMConfig(pose_features=(8, 6), control_features=(5,), hidden=7, head_features=(4,), history=12)


def random_params(model, seed=0):
    params = model.init_params(jax.random.key(seed))
    rng = np.random.default_rng(seed)
    stats = {
        "pose_mean": rng.normal(size=3) * 0.1,
        "pose_std": rng.uniform(0.5, 2, 3),
        "ctrl_mean": rng.normal(size=2) * 0.1,
        "ctrl_std": rng.uniform(0.5, 2, 2),
        "delta_mean": rng.normal(size=3) * 0.01,
        "delta_std": rng.uniform(0.01, 0.1, 3),
    }
    params["norm"] = {k: jnp.asarray(v, jnp.float32) for k, v in stats.items()}
    return params


def np_mlp(p, x, activate_last):
    n = len(p)
    for i in range(n):
        x = x @ np.asarray(p[f"dense{i}"]["kernel"]) + np.asarray(p[f"dense{i}"]["bias"])
        if activate_last or i < n - 1:
            x = np.maximum(x, 0)
    return x


def np_step(params, state, pose, control):
    """The LSTM step written from the equations, in float64."""
    net, s = params["net"], {k: np.asarray(v, np.float64) for k, v in params["norm"].items()}
    sig = lambda z: 1 / (1 + np.exp(-z))
    x = np.concatenate(
        [
            np_mlp(net["pose_enc"], (pose - s["pose_mean"]) / s["pose_std"], True),
            np_mlp(net["ctrl_enc"], (control - s["ctrl_mean"]) / s["ctrl_std"], True),
        ]
    )
    c, h = state
    g = net["cell"]["gates"]
    z = np.concatenate([x, h]) @ np.asarray(g["kernel"]) + np.asarray(g["bias"])
    i, f, gg, o = np.split(z, 4)
    c = sig(f + 1) * c + sig(i) * np.tanh(gg)
    h = sig(o) * np.tanh(c)
    hx = np_mlp(net["heads"]["head_x"], h, False)
    hy = np_mlp(net["heads"]["head_y"], np.concatenate([h, hx]), False)
    ht = np_mlp(net["heads"]["head_theta"], np.concatenate([h, hx, hy]), False)
    delta = np.concatenate([hx, hy, ht]) * s["delta_std"] + s["delta_mean"]
    nxt = pose + delta
    nxt[2] = (nxt[2] + np.pi) % (2 * np.pi) - np.pi
    return (c, h), nxt


def test_step_matches_numpy_reference():
    model = LSTMModel(config=CFG)
    params = random_params(model)
    rng = np.random.default_rng(1)
    rel = rng.normal(size=(6, 3)) * 0.05
    ctl = rng.normal(size=(5, 2)) * 0.3
    car = np.array([0.3, -0.2, 0.4])
    carry = model.init(params, History.from_arrays(rel, ctl, car, size=CFG.history))
    state = (np.zeros(7), np.zeros(7))
    for t in range(5):
        state, _ = np_step(params, state, rel[t], ctl[t])
    np.testing.assert_allclose(carry.h, state[1], rtol=1e-5, atol=1e-6)
    pose = rel[-1]
    controls = rng.normal(size=(4, 2)) * 0.3
    out = model.rollout(params, carry, car, jnp.asarray(controls, jnp.float32))
    for t in range(4):
        state, pose = np_step(params, state, pose, controls[t])
        np.testing.assert_allclose(out[t], pose, rtol=1e-5, atol=1e-6)


def test_padding_is_ignored_and_teacher_forcing_equals_init_plus_step():
    model = LSTMModel(config=CFG)
    params = random_params(model, 2)
    rng = np.random.default_rng(3)
    rel = rng.normal(size=(5, 3)) * 0.05
    ctl = rng.normal(size=(4, 2)) * 0.3
    a = model.init(params, History.from_arrays(rel, ctl, np.zeros(3), size=CFG.history))
    b = model.init(params, History.from_arrays(rel, ctl, np.zeros(3), size=5))
    np.testing.assert_allclose(a.h, b.h, atol=1e-6)
    np.testing.assert_allclose(a.c, b.c, atol=1e-6)
    # sequence_deltas row t == the step after init on rows 0..t.
    seq = model.sequence_deltas(params, jnp.asarray(rel[:4], jnp.float32), jnp.asarray(ctl, jnp.float32))
    carry = model.init(params, History.from_arrays(rel[:4], ctl[:3], np.zeros(3), size=CFG.history))
    _, nxt = model.step(params, carry, jnp.zeros(3), jnp.asarray(ctl[3], jnp.float32))
    expect = common.apply_delta(jnp.asarray(rel[3], jnp.float32), common.denorm_delta(params["norm"], seq[3]))
    np.testing.assert_allclose(nxt, expect, atol=1e-6)


def test_vmap_over_candidates_equals_loop():
    model = LSTMModel(config=CFG)
    params = random_params(model, 4)
    rng = np.random.default_rng(5)
    carry = model.init(
        params,
        History.from_arrays(rng.normal(size=(8, 3)) * 0.05, rng.normal(size=(7, 2)), np.zeros(3), size=CFG.history),
    )
    controls = jnp.asarray(rng.normal(size=(5, 6, 2)) * 0.3, jnp.float32)
    car = jnp.asarray([1.0, 2.0, 0.5])
    cars, rels = jax.jit(jax.vmap(model.rollout_world, (None, None, None, 0)))(params, carry, car, controls)
    assert rels.shape == (5, 6, 3) and cars.shape == (5, 6, 3)
    for k in range(5):
        c1, r1 = model.rollout_world(params, carry, car, controls[k])
        np.testing.assert_allclose(rels[k], r1, atol=1e-6)
        np.testing.assert_allclose(cars[k], c1, atol=1e-6)


def test_streaming_advance_equals_the_window_until_it_fills():
    model = LSTMModel(config=CFG)
    params = random_params(model, 6)
    rng = np.random.default_rng(7)
    rel = rng.normal(size=(CFG.history + 4, 3)) * 0.05
    ctl = rng.normal(size=(CFG.history + 3, 2)) * 0.3

    def window(t):  # the history at period t: rows 0..t
        return History.from_arrays(rel[: t + 1], ctl[:t], rng.normal(size=3), size=CFG.history)

    advance = jax.jit(model.advance)
    carry = model.init(params, window(0))
    for t in range(1, len(rel)):
        h = window(t)
        carry = advance(params, carry, h)
        exact = model.init(params, h)
        np.testing.assert_allclose(carry.block_rel, h.current, atol=0)
        np.testing.assert_allclose(carry.car, h.car, atol=0)
        if t < CFG.history:  # every row seen is still in the window
            np.testing.assert_allclose(carry.h, exact.h, rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(carry.c, exact.c, rtol=1e-5, atol=1e-6)
    # Past the window the streamed state still remembers dropped rows: it differs, stays finite.
    assert np.isfinite(np.asarray(carry.h)).all() and not np.allclose(carry.h, exact.h, atol=1e-6)
    # A one-row history restarts from the zero state, whatever the carry.
    fresh = model.advance(params, carry, window(0))
    np.testing.assert_array_equal(np.asarray(fresh.h), 0.0)


KERNEL_CFGS = [
    CFG,
    LSTMConfig(hidden=20, head_features=(6, 5), history=4),
    LSTMConfig(hidden=9, pose_features=(3,), control_features=(17,), head_features=(), history=4),
]


# Chunked products once, at hidden 20 (two chunks of 16): the interpreter is slow.
@pytest.mark.parametrize(
    "cfg,hoist,chunk", [(c, h, None) for c in KERNEL_CFGS for h in (False, True)] + [(KERNEL_CFGS[1], True, 16)]
)
def test_fused_kernel_equals_the_xla_rollout(cfg, hoist, chunk):
    """The Pallas kernel (interpreted on the CPU) against the vmapped rollout: odd widths, deeper and
    single-layer heads, K not a multiple of the block; with the control encoder in the kernel or
    hoisted before it; with the hidden products whole or in chunks of 16 units (two at hidden 20)."""
    model = LSTMModel(config=cfg)
    params = random_params(model, 8)
    rng = np.random.default_rng(9)
    k, t = 21, 6
    carry = model.init(
        params,
        History.from_arrays(
            rng.normal(size=(4, 3)) * 0.05, rng.normal(size=(3, 2)) * 0.3, np.zeros(3), size=cfg.history
        ),
    )
    controls = jnp.asarray(rng.normal(size=(k, t, 2)) * 0.3, jnp.float32)
    car = jnp.asarray([0.4, -1.0, 2.0])
    want_cars, want = model.rollout_batch(params, carry, car, controls)
    fused = model.fused_params(params, "ieee", block=16, hoist_controls=hoist, chunk=chunk)
    assert fused["fused"].interpret and fused["fused"].hoist_controls == hoist  # no GPU here: Pallas' interpreter
    assert fused["fused"].chunk == (chunk or fused["fused"].hp)
    cars, rels = model.rollout_batch(fused, carry, car, controls)
    np.testing.assert_allclose(rels, want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(cars, want_cars, atol=1e-6)
    with pytest.raises(ValueError, match="precision"):
        model.fused_params(params, "fp8")


def test_fused_kernel_launch_defaults_follow_the_padded_width():
    from pushjax.models import lstm_kernel

    for hidden, hp in ((20, 32), (128, 128), (200, 256)):
        model = LSTMModel(config=LSTMConfig(hidden=hidden, history=4))
        fused = model.fused_params(random_params(model, 1), "bf16")["fused"]
        want = lstm_kernel.launch_defaults(hp)
        assert (fused.hp, fused.block, fused.num_warps, fused.hoist_controls, fused.chunk) == (
            hp,
            want["block"],
            want["num_warps"],
            want["hoist_controls"],
            hp,
        )
    assert lstm_kernel.launch_defaults(256)["block"] < lstm_kernel.launch_defaults(128)["block"]  # spills
    with pytest.raises(ValueError, match="power of two"):
        model.fused_params(random_params(model, 1), "bf16", block=24)
    for chunk in (8, 48, 512):  # below 16, not a power of two, wider than the padded 256
        with pytest.raises(ValueError, match="chunk"):
            model.fused_params(random_params(model, 1), "bf16", chunk=chunk)


def test_config_is_validated():
    from pushjax.config import ConfigError

    with pytest.raises(ConfigError, match="history"):
        LSTMConfig(history=501)
    with pytest.raises(ConfigError, match="pose_features"):
        LSTMConfig(pose_features=(8, 0))
    with pytest.raises(ConfigError, match="control_features must hold at least one"):
        LSTMConfig(control_features=())


def test_brief_training_beats_baselines(tmp_path, tmp_path_factory):
    from test_models_data import shared_dataset

    from pushjax import config as config_lib
    from pushjax import train as train_lib
    from pushjax.models import checkpoint
    from pushjax.models.evaluate import evaluate_dir
    from pushjax.settings import Settings

    data = shared_dataset(tmp_path_factory)
    settings = config_lib.override(Settings(), train_lib.small_overrides("lstm") + ["train.steps=300"])
    summary = train_lib.train("lstm", data, tmp_path / "lstm", settings, progress=False)
    assert (tmp_path / "lstm" / "loss_curve.png").exists() and summary["samples_per_s"] > 0
    report = evaluate_dir(
        tmp_path / "lstm", data, distances=(0.5,), samples=500, starts=6, plot=tmp_path / "lstm" / "rollouts.png"
    )
    m = report["models"]
    print({k: (v["single_step_cm"], v["multi_step"]["0.5"]["final_cm"]) for k, v in m.items()})
    assert m["lstm"]["single_step_cm"] < m["stable"]["single_step_cm"]
    assert m["lstm"]["multi_step"]["0.5"]["final_cm"] < m["stable"]["multi_step"]["0.5"]["final_cm"]
    assert m["lstm"]["multi_step"]["0.5"]["final_cm"] < m["constant_velocity"]["multi_step"]["0.5"]["final_cm"]
    # The saved model reloads to identical rollouts.
    model, params, meta = checkpoint.load(tmp_path / "lstm")
    assert model.config == settings.model.lstm and meta["train"]["steps"] == 300
