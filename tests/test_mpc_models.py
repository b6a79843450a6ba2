"""The MPC works with every dynamics model of the one interface (learned ones with random weights)."""

import dataclasses

import jax
import numpy as np
import pytest

from pushjax.models import History
from pushjax.models.factory import build
from pushjax.models.lstm import LSTMConfig
from pushjax.models.transformer import TransformerConfig
from pushjax.mpc import MPC, MPCConfig
from pushjax.paths import Reference, straight

REF = Reference.from_points(straight(2.0))


def history(n):
    return History.from_arrays(
        np.tile([0.27, 0.0, 0.0], (n, 1)), np.tile([0.5, 0.0], (n - 1, 1)), np.array([-0.27, 0.0, 0.0]), size=n
    )


@pytest.mark.parametrize(
    "name, config",
    [
        ("lstm", LSTMConfig(hidden=16, history=8, pose_features=(8,), control_features=(8,), head_features=(8,))),
        ("transformer", TransformerConfig(d_model=16, heads=2, layers=1, mlp=16, history=8, head_features=(8,))),
    ],
)
def test_learned_models_plug_into_the_mpc(name, config):
    model = build(name, config, dt=0.02)
    params = model.init_params(jax.random.PRNGKey(0))
    mpc = MPC(MPCConfig(samples=32, horizon=4, step_dt=0.04), model, params)
    state = mpc.init()
    for _ in range(2):
        u, state, info = mpc.step(state, history(model.history_size), REF)
    assert np.isfinite(np.asarray(u)).all()
    assert info.predicted_block.shape == (4, 3) and mpc._step._cache_size() + mpc._step_packed._cache_size() == 1


def test_fused_kernel_gives_the_same_step():
    cfg = LSTMConfig(hidden=16, history=8, pose_features=(8,), control_features=(8,), head_features=(8,))
    model = build("lstm", cfg, dt=0.02)
    params = model.init_params(jax.random.PRNGKey(3))
    out = {}
    for mode in ("off", "ieee"):
        mpc = MPC(MPCConfig(samples=48, horizon=4, step_dt=0.04, fused_kernel=mode), model, params)
        assert ("fused" in mpc.params) == (mode != "off")
        u, _, info = mpc.step(mpc.init(), history(cfg.history), REF)
        out[mode] = (np.asarray(u), np.asarray(info.predicted_block))
    np.testing.assert_allclose(out["ieee"][0], out["off"][0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out["ieee"][1], out["off"][1], atol=1e-5)
    # the default: XLA's rollout
    assert "fused" not in MPC(MPCConfig(samples=8, horizon=2, step_dt=0.04), model, params).params


def test_streamed_history_gives_the_windowed_commands_until_the_window_fills():
    cfg = LSTMConfig(hidden=16, history=6, pose_features=(8,), control_features=(8,), head_features=(8,))
    model = build("lstm", cfg, dt=0.02)
    params = model.init_params(jax.random.PRNGKey(1))
    rng = np.random.default_rng(2)
    rel = np.array([0.27, 0.0, 0.0]) + rng.normal(size=(cfg.history, 3)) * [0.002, 0.01, 0.02]
    ctl = np.stack([np.full(cfg.history, 0.5), rng.normal(size=cfg.history) * 0.1], -1)
    car = np.array([-0.27, 0.0, 0.0])
    mpc_cfg = MPCConfig(samples=32, horizon=4, step_dt=0.04)
    window, stream = MPC(mpc_cfg, model, params), MPC(dataclasses.replace(mpc_cfg, stream_history=True), model, params)
    assert stream.streaming and not window.streaming
    first = History.from_arrays(rel[:1], ctl[:0], car, size=cfg.history)
    sw, ss = window.init(), stream.init(history=first)
    for t in range(cfg.history):
        h = History.from_arrays(rel[: t + 1], ctl[:t], car, size=cfg.history)
        uw, sw, iw = window.step(sw, h, REF)
        us, ss, is_ = stream.step(ss, h, REF)
        np.testing.assert_allclose(us, uw, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(is_.best_cost, iw.best_cost, rtol=1e-4, atol=1e-6)
    # Primed by init(history=...), every call runs one program.
    assert stream._step_packed._cache_size() + stream._step._cache_size() == 1
    # Without a first history the first call encodes the window and the next compiles once more.
    fresh = MPC(dataclasses.replace(mpc_cfg, stream_history=True), model, params)
    s = fresh.init()
    for t in range(3):
        _, s, _ = fresh.step(s, History.from_arrays(rel[: t + 1], ctl[:t], car, size=cfg.history), REF)
    assert fresh._step_packed._cache_size() == 2


@pytest.mark.slow
def test_mjx_oracle_model_plugs_into_the_mpc():
    from pushjax.models.mjx_model import MjxModel
    from pushjax.sim.env import PushEnv
    from pushjax.sim.scene import SceneConfig

    env = PushEnv(SceneConfig(car_model="planar"))
    model = MjxModel(env=env, dt=env.sim.control_dt)
    mpc = MPC(MPCConfig(samples=8, horizon=3, step_dt=0.02), model, env.mjx_model)
    sim = env.reset(0.0)
    h = History.from_arrays(
        np.asarray(sim.obs.block_rel)[None], np.zeros((0, 2)), np.asarray(sim.obs.car), sim_state=sim
    )
    u, _, info = mpc.step(mpc.init(), h, REF)
    assert np.isfinite(np.asarray(u)).all() and float(u[0]) > 0.0
    # The oracle's prediction is the simulator itself: replaying the plan reproduces it.
    s = sim
    for a in np.asarray(info.plan):
        s = env.step(s, a)
    np.testing.assert_allclose(np.asarray(s.obs.block), np.asarray(info.predicted_block[-1]), atol=2e-3)
    with pytest.raises(ValueError, match="sim_state"):
        model.init(env.mjx_model, History.from_arrays(np.zeros((1, 3)), np.zeros((0, 2)), np.zeros(3)))


def test_mjx_oracle_takes_the_block_frictions_as_mujoco_compiles_them():
    """MjxModel.with_physics (the robust MPC's worlds for the oracle) gives, leaf for leaf, the MJX
    model that MuJoCo compiles from the scene with those frictions, traced values included."""
    import dataclasses

    import jax
    import mujoco

    from pushjax._mjx import mjx
    from pushjax.models.mjx_model import MjxModel
    from pushjax.mpc.robust import RobustConfig
    from pushjax.sim.env import PushEnv
    from pushjax.sim.scene import SceneConfig, build_mjcf

    scene = SceneConfig(car_model="planar")
    env = PushEnv(scene)
    model = MjxModel(env=env, dt=env.sim.control_dt)
    assert model.physics == ("friction_block_bumper", "friction_block_ground")
    values = {"friction_block_bumper": 0.3, "friction_block_ground": 0.7}
    ref = mjx.put_model(mujoco.MjModel.from_xml_string(build_mjcf(dataclasses.replace(scene, **values))))
    ours, carry = model.with_physics(env.mjx_model, "carry", values)
    assert carry == "carry"
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(ref)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)
    traced = jax.jit(lambda mu: model.with_physics(env.mjx_model, None, {"friction_block_bumper": mu})[0])(0.3)
    half = mjx.put_model(
        mujoco.MjModel.from_xml_string(build_mjcf(dataclasses.replace(scene, friction_block_bumper=0.3)))
    )
    np.testing.assert_allclose(np.asarray(traced.pair_friction), np.asarray(half.pair_friction), rtol=1e-6)
    # The robust MPC accepts the oracle and spreads its worlds over both frictions (a step compiles for
    # minutes on a CPU: measured by hand, not here).
    mpc = MPC(MPCConfig(samples=8, horizon=3, step_dt=0.02, robust=RobustConfig(samples=2)), model, env.mjx_model)
    physics, _ = mpc.robust_worlds()
    assert mpc.evaluator.name == "robust" and sorted(physics) == sorted(model.physics)


def test_mjx_oracle_may_step_its_own_physics_coarser_than_the_plant():
    from pushjax import config as config_lib
    from pushjax.config import ConfigError
    from pushjax.controllers import build_mpc
    from pushjax.settings import Settings

    settings = config_lib.override(Settings(), ["scene.car_model=planar", "mpc.oracle_timestep=0.01"])
    mpc = build_mpc(settings, "mjx")
    assert mpc.model.env.substeps == 2 and float(mpc.params.opt.timestep) == pytest.approx(0.01)
    assert settings.scene.physics.timestep == 0.002  # the plant keeps its own step
    with pytest.raises(ConfigError, match="mpc.oracle_timestep=0.003 s must divide"):
        build_mpc(config_lib.override(settings, ["mpc.oracle_timestep=0.003"]), "mjx")
