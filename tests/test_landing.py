"""Landing (mpc.landing): the stopping profile against NumPy, speed caps in every scheme and
evaluator, and closed loops that stop with the block on the goal instead of pushing past it."""

import jax.numpy as jnp
import numpy as np
import pytest

from pushjax import config as config_lib
from pushjax.closed_loop import STOPPED_OFF_GOAL, ClosedLoop, Variations, score
from pushjax.config import ConfigError
from pushjax.controllers import build_mpc
from pushjax.models import History, StableModel
from pushjax.mpc import MPC, CEMConfig, LandingConfig, LatticeConfig, MPCConfig, MPPIConfig, landing
from pushjax.paths import Reference, arc, straight
from pushjax.settings import Settings
from pushjax.sim.env import PushEnv

REL = np.array([0.27, 0.0, 0.0])  # the block on the bumper, in the car frame


def numpy_profile(s0, length, speed, a, t_end, every, dt=2e-5):
    """Arc lengths (N, T) of blocks that follow ds/dt = min(speed, sqrt(2 a (L - s))) from ``s0``
    (arrays (N,)), integrated in float64 with small midpoint steps of ``dt`` s (stable near the
    stop, where v -> 0), sampled every ``every`` s up to ``t_end``."""

    def v(s):
        return np.minimum(speed, np.sqrt(2.0 * a * np.maximum(length - s, 0.0)))

    s = np.array(s0, np.float64)
    out = [s.copy()]
    stride = int(round(every / dt))
    for i in range(1, int(round(t_end / dt)) + 1):
        s = np.minimum(s + dt * v(s + 0.5 * dt * v(s)), length)
        if i % stride == 0:
            out.append(s.copy())
    return np.stack(out, axis=1)


def test_profile_matches_numpy_integration():
    """Random lengths, starts, speeds and decelerations: the closed form equals the integrated
    profile to 0.01 mm, never passes the goal, and its step speeds match NumPy's and brake at most a."""
    rng = np.random.default_rng(0)
    n = 64
    length = rng.uniform(0.2, 6.0, n)
    s0 = length - rng.uniform(0.0, 1.0, n) * np.minimum(length, 0.6)  # most start within braking range
    speed = rng.uniform(0.1, 1.5, n)
    a = rng.uniform(0.3, 5.0, n)
    step_dt, h = 0.12, 12
    expected = numpy_profile(s0, length, speed, a, step_dt * h, step_dt)  # (N, H + 1)
    times = np.arange(h + 1) * step_dt
    for i in range(n):
        got = np.asarray(landing.arc_lengths(s0[i], length[i], float(speed[i]), float(a[i]), times))
        np.testing.assert_allclose(got, expected[i], atol=1e-5)  # float32 of up to 6 m: ulp 5e-7
        assert np.all(got <= length[i] + 1e-6) and np.all(np.diff(got) >= -1e-6)
        # the caps: the mean speed between consecutive horizon times
        caps = np.asarray(landing.speed_caps(s0[i], length[i], float(speed[i]), float(a[i]), step_dt, h))
        np.testing.assert_allclose(caps, np.diff(expected[i]) / step_dt, atol=1e-4)
        assert np.all(caps <= speed[i] + 1e-6) and np.all(caps >= 0.0)
        assert np.all(np.diff(caps) >= -a[i] * step_dt - 1e-4)  # slows by at most a per second
    # at the goal: no speed; far away: the nominal speed
    np.testing.assert_allclose(np.asarray(landing.speed_caps(2.0, 2.0, 0.5, 1.0, 0.12, 12)), 0.0, atol=1e-7)
    np.testing.assert_allclose(np.asarray(landing.speed_caps(0.0, 5.0, 0.5, 1.0, 0.12, 12)), 0.5, atol=1e-5)


def history(car):
    return History.from_arrays(REL[None], np.zeros((0, 2)), np.asarray(car, np.float32))


SCHEMES = {
    "mppi": {},
    "mppi speed noise": {"mppi": MPPIConfig(speed_std=0.2)},
    "cem speed noise": {"scheme": "cem", "cem": CEMConfig(elites=8, speed_std=0.2)},
    "lattice": {"scheme": "lattice", "lattice": LatticeConfig(steer_levels=3, blocks=2)},
}


@pytest.mark.parametrize("name", list(SCHEMES))
def test_planned_speeds_never_exceed_the_profile(name):
    """Every scheme on both CPU evaluators (XLA, the fused loop): the plan sent stays under the
    profile's caps at every horizon step, a fixed-speed warm start drives at the caps, the
    waypoints stop at the goal, and both evaluators give the same step."""
    ref = Reference.from_points(straight(1.0))
    land = LandingConfig(enabled=True, deceleration=1.5)
    base = dict(samples=48, horizon=6, landing=land, donate_state=False, **SCHEMES[name])
    out = {}
    for mode in ("off", "auto"):
        mpc = MPC(MPCConfig(fused_kernel=mode, **base), StableModel(dt=0.12))
        assert mpc.evaluator.name == ("xla" if mode == "off" else "fused_cpu")
        for togo in (0.6, 0.1, 0.03, 0.0):
            block_x = 1.0 - togo
            state = mpc.init().replace(progress=jnp.float32(block_x))
            u, state, info = mpc.step(state, history([block_x - REL[0], 0.01, 0.05]), ref)
            caps = np.asarray(landing.speed_caps(float(info.progress), 1.0, 0.5, 1.5, 0.12, 6))
            plan = np.asarray(info.plan)
            assert np.all(plan[:, 0] <= caps + 1e-6), (name, togo, plan[:, 0], caps)
            assert float(u[0]) <= caps[0] + 1e-6
            if name == "mppi":  # no speed noise: the plan drives at the profile itself
                np.testing.assert_allclose(plan[:, 0], caps, atol=1e-6)
            if togo == 0.0:
                assert abs(float(u[0])) < 1e-6  # at the goal: stop
            way = np.asarray(mpc.waypoints(ref, info.progress))
            assert np.all(way[:, 0] <= 1.0 + 1e-6)  # never past the goal
            out[mode, togo] = (np.asarray(u), float(info.best_cost))
    for togo in (0.6, 0.1, 0.03, 0.0):
        np.testing.assert_allclose(out["auto", togo][0], out["off", togo][0], rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(out["auto", togo][1], out["off", togo][1], rtol=1e-4, atol=1e-6)


def test_the_fused_kernel_gives_the_landing_step_of_xla():
    """The Pallas kernel (interpreted off GPUs) gets the same capped warm start and waypoints."""
    ref = Reference.from_points(arc(1.0, 0.6))
    out = {}
    for mode in ("off", "ieee"):
        cfg = MPCConfig(samples=32, horizon=4, fused_kernel=mode, landing=LandingConfig(enabled=True))
        mpc = MPC(cfg, StableModel(dt=0.12))
        state = mpc.init().replace(progress=jnp.float32(0.55))
        u, _, info = mpc.step(state, history([0.3, 0.1, 0.5]), ref)
        out[mode] = (np.asarray(u), np.asarray(info.predicted_block))
    np.testing.assert_allclose(out["ieee"][0], out["off"][0], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(out["ieee"][1], out["off"][1], atol=1e-4)


def test_landing_settings_are_checked():
    with pytest.raises(ConfigError, match="speed_min"):
        MPCConfig(speed_min=0.1, landing=LandingConfig(enabled=True))
    with pytest.raises(ConfigError, match="deceleration"):
        LandingConfig(deceleration=0.0)
    s = config_lib.override(Settings(), ["mpc.landing.enabled=true", "mpc.landing.deceleration=2"])
    assert s.mpc.landing == LandingConfig(enabled=True, deceleration=2.0)


LANDING = ["scene.car_model=planar", "mpc.samples=64", "run.chunk=25", "mpc.landing.enabled=true"]
# A straight metre, a left arc, and a goal 30 cm beside a 0.4 m push (it cannot be reached).
PATHS = [straight(1.0), arc(1.5, 0.7), np.array([[0.0, 0.3], [0.4, 0.3]])]


@pytest.fixture(scope="module")
def landed():
    settings = config_lib.override(Settings(), LANDING)
    loop = ClosedLoop(PushEnv(settings.scene, settings.sim), build_mpc(settings, "stable"), chunk=25)
    logs = loop.run([Reference.from_points(p) for p in PATHS], max_time=5.0, variations=Variations(offset=[0, 0.02, 0]))
    return loop, logs


@pytest.mark.slow
def test_a_landing_loop_stops_with_the_block_on_the_goal(landed):
    """The block comes to rest within the tolerance of the goal (well within: 1 cm), the car
    stopped, its braking gentle; no loop carries the block past its goal, and the unreachable one
    stops abreast of its goal instead of pushing on."""
    loop, logs = landed
    dt = loop.env.sim.control_dt
    for path, log in zip(PATHS[:2], logs[:2]):
        m = score(log, path)
        assert m["success"] and log["lost_reason"] == "none" and m["goal_error_m"] < 0.01, m
        speed = np.linalg.norm(np.diff(log["car"][:, :2], axis=0), axis=1) / dt
        assert speed[-1] <= loop.landing.stop_speed + 1e-6 and abs(float(log["command"][-1, 0])) < 0.05
        braking = np.convolve(np.diff(speed) / dt, np.ones(5) / 5, "valid")  # over 0.1 s, against pose jitter
        assert braking.min() > -1.5 * loop.mpc.config.landing.deceleration
        assert log["contact"][10:].all()  # the block stayed on the bumper while braking
    side = logs[2]
    assert side["lost_reason"] == STOPPED_OFF_GOAL and not side["success"] and side["finished"]
    assert side["block"][-1, 0] <= 0.4 + loop.tol and side["steps"] < 250  # stopped, not at the time limit
    for path, log in zip(PATHS, logs):
        goal, prev = path[-1, :2], path[-2, :2]
        direction = (goal - prev) / np.linalg.norm(goal - prev)
        assert np.all((log["block"][:, :2] - goal) @ direction <= loop.tol)  # never past the goal
