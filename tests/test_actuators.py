"""The car's actuators between a command and the wheels: delay, servo rate and motor lag.

The actuator model is checked against a float64 NumPy model of the same rules on random inputs;
the environment with a delay against CPU MuJoCo driven by the delayed controls step by step (a
command sent at t acts from t + delay, to the physics step), and against the ideal environment
driven by commands shifted by one control period.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_env import cpu_ctrl, cpu_poses

from pushjax.config import ConfigError
from pushjax.sim.env import PushEnv, SimConfig
from pushjax.sim.scene import SceneConfig

DT = 0.002  # the scene's physics step, s


def numpy_actuator(commands, substeps, delay, rate, tau, dt=DT):
    """(speed, steer) applied in each physics step: ``commands (P, 2)``, one per control period of
    ``substeps`` physics steps; the command sent at step j acts from step j + delay (zeros before)."""
    sent = np.repeat(np.asarray(commands, np.float64), substeps, axis=0)
    applied, out = np.zeros(2), []
    for j in range(len(sent)):
        target = sent[j - delay] if j >= delay else np.zeros(2)
        if np.isinf(rate):
            steer = target[1]
        else:
            steer = applied[1] + np.clip(target[1] - applied[1], -rate * dt, rate * dt)
        speed = target[0] if tau == 0 else applied[0] + (1 - np.exp(-dt / tau)) * (target[0] - applied[0])
        applied = np.array([speed, steer])
        out.append(applied)
    return np.array(out)


@settings(max_examples=20, deadline=None)
@given(
    periods=st.integers(1, 6),
    substeps=st.integers(1, 12),
    delay=st.integers(0, 30),
    rate=st.one_of(st.just(np.inf), st.floats(0.1, 10.0)),
    tau=st.one_of(st.just(0.0), st.floats(0.005, 1.0)),
    seed=st.integers(0, 2**31 - 1),
)
def test_actuator_follows_the_numpy_model(periods, substeps, delay, rate, tau, seed):
    rng = np.random.default_rng(seed)
    commands = np.stack([rng.uniform(-1, 1, periods), rng.uniform(-0.4, 0.4, periods)], -1).astype(np.float32)
    env = PushEnv(SceneConfig(car_model="planar"), SimConfig(), actuated=True)
    act = env.actuator(delay=delay, steer_rate=rate, speed_tau=tau)
    sent = jnp.repeat(jnp.asarray(commands), substeps, axis=0)
    _, applied = jax.lax.scan(lambda a, u: a.advance(u, DT), act, sent)
    want = numpy_actuator(commands, substeps, min(delay, env.queue_length - 1), rate, tau)
    np.testing.assert_allclose(np.asarray(applied), want, atol=2e-6, rtol=1e-5)


def test_ideal_settings_keep_no_actuator_state():
    assert PushEnv(SceneConfig(car_model="planar")).reset().actuator is None
    assert PushEnv(SceneConfig(car_model="planar"), SimConfig(steer_rate=3.2)).reset().actuator is not None


def test_bad_delays_are_refused():
    with pytest.raises(ConfigError, match="whole number of physics steps"):
        PushEnv(SceneConfig(car_model="planar"), SimConfig(command_delay=0.003))
    with pytest.raises(ConfigError, match="exceeds max_command_delay"):
        SimConfig(command_delay=0.2)


COMMANDS = np.array([[0.6, 0.0], [0.6, 0.3], [0.4, -0.3], [0.8, 0.1], [0.5, 0.0], [0.0, 0.0]] * 3, np.float32)


def _run(env, commands):
    state = env.reset(0.3)
    step = jax.jit(env._step)
    poses = []
    for u in commands:
        state = step(env.mjx_model, state, jnp.asarray(u))
        poses.append(np.concatenate([np.asarray(state.obs.car), np.asarray(state.obs.block)]))
    return state, np.array(poses)


@pytest.mark.slow
def test_a_delay_of_one_period_is_the_ideal_car_one_period_later():
    ideal = PushEnv(SceneConfig(car_model="planar"))
    delayed = PushEnv(SceneConfig(car_model="planar"), SimConfig(command_delay=ideal.sim.control_dt))
    _, want = _run(ideal, np.concatenate([np.zeros((1, 2), np.float32), COMMANDS[:-1]]))
    _, got = _run(delayed, COMMANDS)
    np.testing.assert_allclose(got, want, atol=1e-5)


@pytest.mark.slow
def test_a_delay_inside_the_period_acts_from_its_physics_step():
    """7 physics steps of delay (14 ms, less than the 10-step period): CPU MuJoCo, stepped with the
    previous command for the first 7 steps of each period and the new one after, agrees with the
    environment within the parity tolerances of test_env."""
    env = PushEnv(SceneConfig(car_model="planar"), SimConfig(command_delay=0.014))
    state, got = _run(env, COMMANDS)
    m, d = env.mj_model, mujoco.MjData(env.mj_model)
    d.qpos[:] = np.asarray(env.reset(0.3).data.qpos)
    applied = numpy_actuator(COMMANDS, env.substeps, 7, np.inf, 0.0)
    want = []
    for p in range(len(COMMANDS)):
        for j in range(env.substeps):
            d.ctrl[:] = cpu_ctrl("planar", d.qpos, applied[p * env.substeps + j])
            mujoco.mj_step(m, d)
        car, block = cpu_poses(m, d, env)
        want.append(np.concatenate([car, block]))
    want = np.array(want)
    assert np.abs(got[:, :2] - want[:, :2]).max() < 0.006  # car position, m
    assert np.abs(got[:, 3:5] - want[:, 3:5]).max() < 0.02  # block position, m
    np.testing.assert_allclose(np.asarray(state.actuator.applied), COMMANDS[-1], atol=1e-6)
