"""The MJX environment against CPU MuJoCo, and its contact-loss rules.

Parity tolerances (measured on CPU, MJX 3.17 float32 vs MuJoCo 4.0.1 float64, default solver:
Newton, 4 iterations, 8 line-search iterations, elliptic cone, 2 s = 100 control steps, start heading
0.4 rad): the largest gaps seen over straight, curved and random controls for the wheeled and planar
cars were car position 3.3 mm, block position 13 mm, yaw 28 mrad (the block's, under random
steering), block position relative to the car 10 mm. The bounds below leave about 1.5x headroom; the
gap comes from float32 against float64 at the moment of impact, as the car closes the 4 cm gap.
"""

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from pushjax.sim.env import LOST_BEHIND, LOST_NO_REACH, LOST_NONE, LOST_SLIDE, LOST_TIMEOUT, PushEnv
from pushjax.sim.scene import SceneConfig

L, TRACK, B = 0.2965, 0.23, 0.158
T = 100  # control steps = 2 s at 50 Hz
RNG = np.random.default_rng(3)
CONTROLS = {
    "straight": np.tile([0.6, 0.0], (T, 1)),
    "curved": np.tile([0.5, 0.2], (T, 1)),
    "random": np.repeat(np.column_stack([RNG.uniform(0.3, 1.0, 5), RNG.uniform(-0.3, 0.3, 5)]), 20, axis=0),
}


@pytest.fixture(scope="module", params=["wheeled", "planar"])
def env(request):
    return PushEnv(SceneConfig(car_model=request.param))


def cpu_ctrl(model: str, qpos: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Actuator controls written out in NumPy, independently of the JAX code under test."""
    speed, steer = u
    if model == "wheeled":
        t = np.tan(steer)
        return np.array([np.arctan(L * t / (L - TRACK / 2 * t)), np.arctan(L * t / (L + TRACK / 2 * t)), speed])
    yaw, omega = qpos[2], speed * np.tan(steer) / L
    return np.array(
        [np.cos(yaw) * speed - np.sin(yaw) * B * omega, np.sin(yaw) * speed + np.cos(yaw) * B * omega, omega]
    )


def cpu_poses(m, d, env):
    """(car, block) poses from CPU MuJoCo data, read with NumPy."""

    def yaw(q):
        return np.arctan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))

    if env.wheeled:
        a = m.joint("car").qposadr[0]
        car = np.array([d.qpos[a], d.qpos[a + 1], yaw(d.qpos[a + 3 : a + 7])])
    else:
        car = np.array([d.qpos[m.joint(n).qposadr[0]] for n in ("car_x", "car_y", "car_yaw")])
    block = np.array([d.qpos[m.joint(n).qposadr[0]] for n in ("block_x", "block_y", "block_yaw")])
    return car, block


def rel(car, block):
    c, s = np.cos(car[2]), np.sin(car[2])
    d = block[:2] - car[:2]
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])


def wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


@pytest.mark.slow
@pytest.mark.parametrize("name", list(CONTROLS))
def test_mjx_matches_cpu_mujoco(env, name):
    heading = 0.4
    state = env.reset(heading)
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(state.data.qpos)
    gaps = np.zeros(4)
    for u in CONTROLS[name]:
        for _ in range(env.substeps):
            d.ctrl[:] = cpu_ctrl(env.scene.car_model, d.qpos, u)
            mujoco.mj_step(m, d)
        state = env.step(state, u)
        car, block = cpu_poses(m, d, env)
        obs = state.obs
        gaps = np.maximum(
            gaps,
            [
                np.linalg.norm(car[:2] - obs.car[:2]),
                np.linalg.norm(block[:2] - obs.block[:2]),
                max(abs(wrap(car[2] - obs.car[2])), abs(wrap(block[2] - obs.block[2]))),
                np.linalg.norm(rel(car, block) - np.asarray(obs.block_rel[:2])),
            ],
        )
    assert gaps[0] < 0.006, f"car position gap {gaps[0]:.4f} m"
    assert gaps[1] < 0.02, f"block position gap {gaps[1]:.4f} m"
    assert gaps[2] < 0.045, f"yaw gap {gaps[2]:.4f} rad"
    assert gaps[3] < 0.016, f"relative position gap {gaps[3]:.4f} m"
    assert int(state.lost) == LOST_NONE and bool(state.obs.contact)
    # The car moved as commanded: about the commanded distance, forward along its heading.
    assert np.linalg.norm(np.asarray(state.obs.car[:2])) > 0.5 * 2.0 * CONTROLS[name][:, 0].mean()


@pytest.mark.slow
def test_reset_places_block_at_origin_with_gap(env):
    s = env.reset(1.0, 0.01, 0.02)
    np.testing.assert_allclose(np.asarray(s.obs.block), [0, 0, 1.02], atol=1e-6)
    ahead = env.scene.bumper_offset + env.sim.gap + 0.5 * env.scene.block_side
    np.testing.assert_allclose(np.asarray(s.obs.block_rel), [ahead, 0.01, 0.02], atol=1e-6)
    assert not bool(s.obs.contact) and not bool(s.done)


@pytest.mark.slow
def test_contact_loss_by_timeout_when_reversing(env):
    s = env.reset(0.0)
    while not bool(s.obs.contact):  # close the reset gap first
        s = env.step(s, np.array([0.5, 0.0]))
    for _k in range(80):
        s = env.step(s, np.array([-0.5, 0.0]))
        if bool(s.done):
            break
    assert int(s.lost) == LOST_TIMEOUT
    assert 0 < float(s.last_contact) and not bool(s.obs.contact)
    assert abs(float(s.time) - float(s.last_contact) - (env.sim.contact_timeout + env.sim.control_dt)) < 0.03
    frozen = env.step(s, np.array([1.0, 0.3]))  # a finished episode does not move any more
    np.testing.assert_array_equal(np.asarray(frozen.obs.car), np.asarray(s.obs.car))


@pytest.mark.slow
def test_a_car_that_never_reaches_the_block_is_lost_at_the_approach_limit(env):
    """Before the first touch only sim.approach_timeout applies, so a slow approach over a long gap
    is not lost after contact_timeout."""
    s = env.reset(0.0)
    for _k in range(int(env.sim.approach_timeout / env.sim.control_dt) + 5):
        s = env.step(s, np.array([-0.2, 0.0]))
        if bool(s.done):
            break
    assert int(s.lost) == LOST_NO_REACH and not bool(s.obs.contact)
    assert abs(float(s.time) - env.sim.approach_timeout) < 2 * env.sim.control_dt


def test_bumper_gap_matches_sampled_distances():
    """The pose-based gap that lets sim.contact_distance see an approaching block: against the
    least distance between dense samples of the block's outline and of the bumper face."""
    env = PushEnv(SceneConfig(car_model="planar"))
    h, half, face = 0.5 * env.scene.block_side, 0.5 * env.scene.bumper_length, env.scene.bumper_offset
    u = np.linspace(-1.0, 1.0, 401)
    outline = (
        np.concatenate(
            [np.stack([u, np.full_like(u, s)], 1) for s in (-1, 1)]
            + [np.stack([np.full_like(u, s), u], 1) for s in (-1, 1)]
        )
        * h
    )
    bumper = np.stack([np.full_like(u, face), u * half], 1)
    rng = np.random.default_rng(0)
    for _ in range(25):
        rel = np.array([face + h + rng.uniform(0.002, 0.1), rng.uniform(-0.2, 0.2), rng.uniform(-np.pi, np.pi)])
        c, s = np.cos(rel[2]), np.sin(rel[2])
        pts = outline @ np.array([[c, s], [-s, c]]) + rel[:2]
        if pts[:, 0].min() <= face + 1e-4 and np.abs(pts[:, 1]).min() <= half:  # overlapping: MJX's case
            continue
        want = np.min(np.linalg.norm(pts[:, None] - bumper[None], axis=-1))
        assert float(env.bumper_gap(jnp.asarray(rel, jnp.float32))) == pytest.approx(want, abs=2e-3)


def test_reset_and_step_refuse_bad_input():
    env = PushEnv(SceneConfig(car_model="planar"))
    for kw in ({"heading": np.nan}, {"offset": np.inf}, {"yaw_offset": [0.1, 0.2]}):
        with pytest.raises(ValueError, match="must be"):
            env.reset(**kw)
    with pytest.raises(ValueError, match="one length"):
        env.reset_batch([0.0, 0.1], [0.0], [0.0, 0.0])
    with pytest.raises(ValueError, match="finite"):
        env.reset_batch([0.0, np.nan], [0.0, 0.0], [0.0, 0.0])
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        env.step(None, np.zeros((2, 2)))  # a batch of actions for one environment


@pytest.mark.slow
def test_contact_loss_by_sliding_off_the_end(env):
    s = env.reset(0.0, offset=0.12)  # block centre beyond the bumper's half length
    s = env.step(s, np.array([0.3, 0.0]))
    assert int(s.lost) == LOST_SLIDE and bool(s.done)


@pytest.mark.slow
def test_contact_loss_when_block_is_behind_the_bumper(env):
    s = env.reset(0.0)
    q = np.asarray(s.data.qpos).copy()
    q[env.mj_model.joint("block_x").qposadr[0]] = float(s.obs.car[0]) + 0.1  # behind the face at 0.22 m
    q[env.mj_model.joint("block_y").qposadr[0]] = 0.3  # beside the car, clear of it
    s = s.replace(data=s.data.replace(qpos=jnp.asarray(q)))  # an uncommitted leaf in a committed state
    s = env.step(s, np.array([0.0, 0.0]))
    assert int(s.lost) == LOST_BEHIND
    assert env._step_jit._cache_size() == 1  # the edited state reused the step program


@pytest.mark.slow
def test_steering_is_clipped_to_the_car_limit(env):
    s = env.step(env.reset(0.0), np.array([5.0, 1.0]))
    np.testing.assert_allclose(np.asarray(s.action), [env.scene.car.max_speed, env.scene.car.max_steer])


def test_bad_actions_are_refused_before_any_device_work():
    env = PushEnv(SceneConfig(car_model="planar"))
    s = env.reset(0.0)
    with pytest.raises(ValueError, match="NaN"):
        env.step(s, np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        env.step(s, np.array([0.5, 0.0, 1.0]))
    with pytest.raises(ValueError, match="multiple"):
        from pushjax.sim.env import SimConfig

        PushEnv(SceneConfig(), SimConfig(control_dt=0.003))


def test_commit_edits_commits_only_a_mixed_tree():
    import jax

    from pushjax.sim.env import commit_edits

    device = jax.devices()[0]
    committed = {"a": jax.device_put(jnp.ones(3), device), "b": jax.device_put(jnp.zeros(2), device)}
    assert commit_edits(committed) is committed
    loose = {"a": jnp.ones(3), "b": np.zeros(2)}
    assert commit_edits(loose) is loose  # nothing committed: nothing to match
    mixed = commit_edits({"a": committed["a"], "b": jnp.arange(4.0), "c": np.full(2, 7.0)})
    assert all(x.committed and x.sharding.device_set == {device} for x in jax.tree_util.tree_leaves(mixed))
    np.testing.assert_array_equal(mixed["b"], np.arange(4.0))
    np.testing.assert_array_equal(mixed["c"], [7.0, 7.0])
