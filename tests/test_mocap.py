"""The simulated motion capture against a NumPy model of its rules: frames captured at their physics
steps, arriving after the delay, lost at random, the newest one held between frames."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pushjax.config import ConfigError
from pushjax.sim import mocap
from pushjax.sim.mocap import MocapConfig


def numpy_mocap(poses, substeps, delay, frame_steps, lost):
    """(frame index, poses) the controller has after each period: ``poses (T + 1, 6)`` the true poses
    at physics steps 0 .. T; ``lost[k]`` whether frame k is lost."""
    held, out = 0, []
    for now in range(substeps, len(poses), substeps):
        arrived = now - delay
        frames = [k for k in range(len(lost)) if round(k * frame_steps) <= arrived and k > held and not lost[k]]
        if arrived >= 0 and frames:
            held = max(frames)
        out.append((held, poses[int(np.round(np.float32(held) * np.float32(frame_steps)))]))
    return out


@settings(max_examples=25, deadline=None)
@given(
    periods=st.integers(1, 12),
    substeps=st.integers(1, 10),
    delay=st.integers(0, 25),
    frame_steps=st.one_of(st.just(1.0), st.floats(1.0, 30.0)),
    drop=st.one_of(st.just(0.0), st.floats(0.0, 0.9)),
    seed=st.integers(0, 2**31 - 1),
)
def test_frames_follow_the_numpy_model(periods, substeps, delay, frame_steps, drop, seed):
    rng = np.random.default_rng(seed)
    steps = periods * substeps
    poses = rng.normal(size=(steps + 1, 6)).astype(np.float32)
    trail = delay + int(np.ceil(frame_steps)) + substeps + 1
    m = mocap.start(poses[0], trail, delay, frame_steps, drop, jax.random.PRNGKey(seed % 1000))
    frames = steps + 2
    lost = np.asarray(mocap.dropped(m, jnp.arange(frames)))
    want = numpy_mocap(poses, substeps, delay, np.float32(frame_steps), lost)
    for p in range(periods):
        m, _ = mocap.advance(
            m, jnp.asarray(poses[1 + p * substeps : 1 + (p + 1) * substeps]), (p + 1) * substeps, substeps + 1
        )
        assert int(m.frame) == want[p][0], p
        np.testing.assert_array_equal(np.asarray(m.held), want[p][1])


def test_losses_have_the_given_rate():
    m = mocap.start(np.zeros(6), 4, 0, 1.0, 0.3, jax.random.PRNGKey(3))
    assert abs(float(np.mean(np.asarray(mocap.dropped(m, jnp.arange(20000))))) - 0.3) < 0.015


def test_config_is_validated():
    assert MocapConfig().ideal and not MocapConfig(rate=120.0).ideal
    with pytest.raises(ConfigError, match="exceeds max_delay"):
        MocapConfig(delay=0.2)
    with pytest.raises(ConfigError, match="below min_rate"):
        MocapConfig(rate=5.0)
