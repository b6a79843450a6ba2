"""Registry, checkpoints (round trips, wrong version), baselines and the evaluation definitions."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pushjax.models import checkpoint, factory
from pushjax.models.base import History
from pushjax.models.gp import GPConfig
from pushjax.models.lstm import LSTMConfig
from pushjax.models.transformer import TransformerConfig

SMALL = {
    "lstm": LSTMConfig(pose_features=(4,), control_features=(4,), hidden=5, head_features=(3,), history=6),
    "transformer": TransformerConfig(d_model=8, heads=2, layers=1, mlp=8, head_features=(3,), history=6),
}


def test_build_every_name_and_reject_unknown():
    for name in ("lstm", "gp", "transformer", "stable", "constant_velocity"):
        m = factory.build(name, dt=0.05)
        assert m.name == name and m.dt == 0.05
    assert factory.build("lstm", factory.ModelConfig()).config == LSTMConfig()
    with pytest.raises(ValueError, match="unknown"):
        factory.build("rnn")
    with pytest.raises(ValueError, match="env"):
        factory.build("mjx")
    with pytest.raises(ValueError, match="LSTMConfig"):
        factory.build("lstm", GPConfig())


@pytest.mark.parametrize("name", ["lstm", "transformer"])
def test_network_checkpoint_round_trip(tmp_path, name):
    model = factory.build(name, SMALL[name], dt=0.04)
    params = model.init_params(jax.random.key(0))
    checkpoint.save(tmp_path / name, model, params, {"note": "x"})
    loaded, p2, meta = checkpoint.load(tmp_path / name)
    assert loaded == model and meta == {"note": "x"}
    rng = np.random.default_rng(0)
    h = History.from_arrays(rng.normal(size=(4, 3)) * 0.05, rng.normal(size=(3, 2)), np.zeros(3), size=6)
    u = jnp.asarray(rng.normal(size=(5, 2)), jnp.float32)
    np.testing.assert_allclose(
        loaded.rollout(p2, loaded.init(p2, h), h.car, u),
        model.rollout(params, model.init(params, h), h.car, u),
        atol=1e-7,
    )


@pytest.mark.parametrize("name", ["lstm", "transformer", "transformer-recompute"])
def test_predictions_depend_only_on_the_valid_rows_of_the_window(name):
    """A longer history than the model's window, or NaN in padding rows, changes nothing: the
    model reads its last config.history rows and never the padding."""
    import dataclasses

    arch, _, variant = name.partition("-")
    cfg = SMALL[arch] if not variant else dataclasses.replace(SMALL[arch], attention="recompute")
    model = factory.build(arch, cfg, dt=0.02)
    params = model.init_params(jax.random.key(1))
    rng = np.random.default_rng(2)
    rel, ctl = rng.normal(size=(40, 3)) * 0.05, rng.normal(size=(39, 2))
    u = jnp.asarray(rng.normal(size=(4, 2)), jnp.float32)
    roll = lambda h: np.asarray(model.rollout(params, model.init(params, h), h.car, u))
    window = roll(History.from_arrays(rel, ctl, np.zeros(3), size=6))
    longer = History.from_arrays(rel, ctl, np.zeros(3), size=40)  # 34 rows before the window
    np.testing.assert_allclose(roll(longer), window, atol=1e-6)
    short = History.from_arrays(rel[:3], ctl[:2], np.zeros(3), size=6)
    br, cr = np.array(short.block_rel), np.array(short.control)
    br[:3], cr[:3] = np.nan, np.nan  # rows 0-2 are padding: the history holds 3 poses
    poisoned = short.replace(block_rel=br, control=cr)
    np.testing.assert_allclose(roll(poisoned), roll(short), atol=1e-6)


def test_param_free_and_gp_checkpoints(tmp_path):
    stable = factory.build("stable")
    checkpoint.save(tmp_path / "s", stable, None)
    m, p, _ = checkpoint.load(tmp_path / "s")
    assert m == stable and p is None
    model = factory.build("gp", GPConfig(points=20, fit_points=20, restarts=1, fit_steps=5))
    rng = np.random.default_rng(1)
    rel = rng.normal(size=(40, 3)) * 0.01
    params, _ = model.fit(
        rel,
        rng.normal(size=(40, 2)),
        rel + 0.001,
        {
            "pose_mean": jnp.zeros(3),
            "pose_std": jnp.ones(3),
            "ctrl_mean": jnp.zeros(2),
            "ctrl_std": jnp.ones(2),
            "delta_mean": jnp.zeros(3),
            "delta_std": jnp.full(3, 0.01),
        },
        jax.random.key(0),
        last_delta=rel * 0,
    )
    checkpoint.save(tmp_path / "g", model, params)
    _, p2, _ = checkpoint.load(tmp_path / "g")
    for k in ("x", "alpha", "log_ls"):
        np.testing.assert_array_equal(p2[k], params[k])
    # A GP relabelled with another input set, and a stable model given params, are refused by shape.
    spec_path = tmp_path / "g" / "model.json"
    spec = json.loads(spec_path.read_text())
    spec_path.write_text(
        json.dumps({**spec, "config": {**spec["config"], "velocity_input": not spec["config"]["velocity_input"]}})
    )
    with pytest.raises(checkpoint.CheckpointError, match="do not match the model's config"):
        checkpoint.load(tmp_path / "g")
    spec_path.write_text(json.dumps({**spec, "name": "stable", "config": None}))
    with pytest.raises(checkpoint.CheckpointError, match="has no params"):
        checkpoint.load(tmp_path / "g")


def test_a_save_killed_midway_leaves_the_earlier_model(tmp_path, monkeypatch):
    """Params go to a new directory first and model.json is replaced last, so a save that dies in
    between leaves the earlier model loadable; the next save clears what the dead one left."""
    model = factory.build("lstm", SMALL["lstm"], dt=0.04)
    first, second = model.init_params(jax.random.key(0)), model.init_params(jax.random.key(1))
    checkpoint.save(tmp_path, model, first, {"n": 1})

    def dies(path, payload):
        raise KeyboardInterrupt

    monkeypatch.setattr(checkpoint, "atomic_write_bytes", dies)
    with pytest.raises(KeyboardInterrupt):
        checkpoint.save(tmp_path, model, second, {"n": 2})
    monkeypatch.undo()
    _, params, meta = checkpoint.load(tmp_path)
    assert meta == {"n": 1} and jax.tree.all(jax.tree.map(np.array_equal, params, first))
    assert len(list(tmp_path.glob("params-*"))) == 2
    checkpoint.save(tmp_path, model, second, {"n": 3})
    _, params, meta = checkpoint.load(tmp_path)
    assert meta == {"n": 3} and jax.tree.all(jax.tree.map(np.array_equal, params, second))
    assert len(list(tmp_path.glob("params-*"))) == 1


def test_version_one_gp_without_velocity_input_loads_first_order():
    old = {
        "checkpoint_version": 1,
        "name": "gp",
        "config": {"points": 50, "fit_points": 40},
        "dt": 0.02,
        "car_params": {},
    }
    model = checkpoint.model_from_spec(old)
    assert model.config.velocity_input is False and model.history_size == 1
    new = {**old, "config": {**old["config"], "velocity_input": True}}
    assert checkpoint.model_from_spec(new).config.velocity_input is True


def test_wrong_checkpoint_version_and_missing_dir(tmp_path):
    model = factory.build("stable")
    checkpoint.save(tmp_path / "m", model, None)
    spec = json.loads((tmp_path / "m" / "model.json").read_text())
    spec["checkpoint_version"] = 0
    (tmp_path / "m" / "model.json").write_text(json.dumps(spec))
    with pytest.raises(checkpoint.CheckpointError, match="checkpoint_version is 0"):
        checkpoint.load(tmp_path / "m")
    with pytest.raises(checkpoint.CheckpointError, match="not a pushjax model"):
        checkpoint.load(tmp_path / "nothing")


def test_baselines_and_error_definitions(tmp_path_factory):
    from test_models_data import shared_dataset

    from pushjax import data as data_lib
    from pushjax.models import evaluate

    test = data_lib.load(shared_dataset(tmp_path_factory)).split("test")
    plan = evaluate.make_plan(test, (0.5,), samples=200, starts_per_traj=3, seed=1)
    stable = factory.build("stable")
    r = evaluate.evaluate(stable, None, test, plan)
    # Stable model's single-step error is exactly |p_{t+1} - p_t| in xy.
    expect = np.mean([np.linalg.norm(test[i].block_rel[t + 1, :2] - test[i].block_rel[t, :2]) for i, t in plan.single])
    np.testing.assert_allclose(r["single_step_cm"], 100 * expect, rtol=1e-4)
    # Each 0.5 m rollout ends where the recorded block has first travelled 0.5 m.
    for i, t0, t1 in plan.rollouts[0.5]:
        s = np.cumsum(np.linalg.norm(np.diff(test[i].block_pose[t0 : t1 + 1, :2], axis=0), axis=-1))
        assert s[-1] >= 0.5 and (len(s) == 1 or s[-2] < 0.5)
    picks = plan.rollouts[0.5]
    expect = np.mean([np.linalg.norm(test[i].block_rel[t1, :2] - test[i].block_rel[t0, :2]) for i, t0, t1 in picks])
    np.testing.assert_allclose(r["multi_step"]["0.5"]["final_cm"], 100 * expect, rtol=1e-4)
    with pytest.raises(ValueError, match="dt"):
        evaluate.evaluate(factory.build("stable", dt=0.1), None, test, plan)


def test_lstm_params_relabelled_as_a_gp_are_refused(tmp_path):
    copy = _shipped_copy(tmp_path, "as-gp", lambda s: {**s, "name": "gp", "config": {}})
    with pytest.raises(checkpoint.CheckpointError, match="do not match the model's config"):
        checkpoint.load(copy)


def _shipped_copy(tmp_path, name, edit=None):
    """A copy of the shipped LSTM checkpoint, its model.json edited by ``edit(spec) -> spec``."""
    import shutil

    from pushjax.controllers import SHIPPED

    copy = tmp_path / name
    shutil.copytree(SHIPPED["lstm"], copy)
    if edit is not None:
        spec = json.loads((copy / "model.json").read_text())
        (copy / "model.json").write_text(json.dumps(edit(spec)))
    return copy


@pytest.mark.parametrize(
    "name, edit, message",
    [
        ("hidden", lambda s: {**s, "config": {**s["config"], "hidden": 128}}, "do not match the model's config"),
        ("no-params", lambda s: {**s, "has_params": False}, "needs params"),
        ("inf-dt", lambda s: {**s, "dt": float("inf")}, "dt=inf"),
        ("no-dt", lambda s: {k: v for k, v in s.items() if k != "dt"}, "dt=None"),
        ("list", lambda s: [s], "JSON object"),
    ],
)
def test_damaged_model_directories_are_refused_at_load(tmp_path, name, edit, message):
    with pytest.raises(checkpoint.CheckpointError, match=message):
        checkpoint.load(_shipped_copy(tmp_path, name, edit))


def test_unreadable_or_broken_params_are_refused_at_load(tmp_path):
    binary = _shipped_copy(tmp_path, "binary")
    (binary / "model.json").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(checkpoint.CheckpointError, match="cannot be read"):
        checkpoint.load(binary)
    for victim in ("params/_METADATA", "params/manifest.ocdbt"):
        broken = _shipped_copy(tmp_path, victim.replace("/", "-"))
        (broken / victim).unlink()
        with pytest.raises(checkpoint.CheckpointError, match="cannot be restored"):
            checkpoint.load(broken)
    model, params, _ = checkpoint.load(_shipped_copy(tmp_path, "intact"))  # the copy itself is fine
    assert model.name == "lstm" and params is not None
