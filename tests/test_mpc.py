"""The MPC: candidates, cost against a NumPy reference, NaN handling, no recompiles, bad input."""

import dataclasses
from unittest import mock

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pushjax.config import ConfigError
from pushjax.models import History, StableModel
from pushjax.models.base import MarkovCarry, PushModel
from pushjax.mpc import (
    MPC,
    CEMConfig,
    CostConfig,
    LandingConfig,
    LatticeConfig,
    MPCConfig,
    lattice_library,
    steer_bounds,
)
from pushjax.mpc import checks as mpc_checks
from pushjax.paths import Reference, s_turn, semicircle, straight

REL = np.array([0.27, 0.0, 0.0])
CAR = np.array([-0.27, 0.0, 0.0])


def history(rel=REL, car=CAR):
    return History.from_arrays(np.asarray(rel)[None], np.zeros((0, 2)), car)


def test_lattice_library_is_the_original_one():
    cfg = MPCConfig(scheme="lattice")
    lib = lattice_library(cfg, (-0.38, 0.38))
    assert lib.shape == (9**3 + 1, 12, 2)  # 729 sequences plus a stop
    assert np.allclose(lib[:-1, :, 0], 0.5) and np.allclose(lib[-1], 0)
    blocks = lib[:-1, :, 1].reshape(729, 3, 4)
    assert np.all(np.ptp(blocks, axis=2) == 0)  # constant steering within each block of 4 steps
    np.testing.assert_allclose(np.unique(lib[:-1, :, 1]), np.linspace(-0.38, 0.38, 9), atol=1e-6)
    pruned = lattice_library(dataclasses.replace(cfg, lattice=LatticeConfig(keep=30)), (-0.38, 0.38))
    assert pruned.shape == (31, 12, 2)
    assert len({tuple(r.ravel()) for r in pruned.round(5)}) == 31  # dispersion keeps distinct ones
    single = lattice_library(dataclasses.replace(cfg, lattice=LatticeConfig(steer_levels=1)), (-0.38, 0.38))
    assert single.shape == (2, 12, 2) and np.all(single[0, :, 1] == 0)  # one level: straight, not -max
    assert np.all(
        lattice_library(dataclasses.replace(cfg, lattice=LatticeConfig(steer_levels=1)), (0.1, 0.3))[0, :, 1]
        == np.float32(0.1)
    )


def test_stable_steering_set_comes_from_the_mechanics():
    lo, hi = steer_bounds(MPCConfig(steer_set="ellipsoid"))
    assert -0.38 <= lo < 0 < hi <= 0.38 and abs(lo + hi) < 1e-6
    lo2, hi2 = steer_bounds(MPCConfig(steer_set="stable"))
    assert hi2 < hi  # STABLE is the more conservative bound


def numpy_cost(block, rel, ref, cfg):
    err = np.abs(block - ref)
    err[..., 2] = np.abs((block[..., 2] - ref[..., 2] + np.pi) % (2 * np.pi) - np.pi)
    cfg = cfg.cost
    track = cfg.q_x * err[..., 0] + cfg.q_y * err[..., 1] + cfg.q_theta * err[..., 2]
    return (track + cfg.w_slide * np.abs(rel[..., 1])).sum(-1) + cfg.w_terminal * track[..., -1]


def test_cost_matches_numpy_reference():
    cfg = MPCConfig(cost=CostConfig(q_theta=0.3, w_terminal=2.0, w_slide=1.5))
    mpc = MPC(cfg, StableModel(dt=cfg.step_dt))
    rng = np.random.default_rng(0)
    block = rng.normal(size=(64, 12, 3)).astype(np.float32)
    rel = rng.normal(size=(64, 12, 3)).astype(np.float32)
    ref = rng.normal(size=(12, 3)).astype(np.float32)
    controls = np.zeros((64, 12, 2), np.float32)
    got = np.asarray(mpc.cost(jnp.asarray(block), jnp.asarray(rel), jnp.asarray(controls), jnp.asarray(ref)))
    np.testing.assert_allclose(got, numpy_cost(block, rel, ref, cfg), rtol=1e-5, atol=1e-5)


def test_rollouts_follow_the_bicycle_model_with_the_block_glued():
    from pushjax import car as car_lib

    cfg = MPCConfig(scheme="lattice", lattice=LatticeConfig(steer_levels=3))
    mpc = MPC(cfg, StableModel(dt=0.04))  # 3 model steps per horizon step
    carry = MarkovCarry(block_rel=jnp.asarray(REL, jnp.float32), car=jnp.asarray(CAR, jnp.float32))
    cars, blocks, rels = mpc.rollouts(None, carry, jnp.asarray(CAR, jnp.float32), mpc.library)
    ref_cars = np.asarray(car_lib.rollout(jnp.asarray(CAR), jnp.asarray(mpc.library), 0.12))
    np.testing.assert_allclose(np.asarray(cars), ref_cars, atol=1e-4)
    np.testing.assert_allclose(np.asarray(rels), np.broadcast_to(REL, rels.shape), atol=1e-6)


@pytest.mark.parametrize("scheme", ["lattice", "mppi", "cem"])
def test_each_scheme_steers_towards_the_path_without_recompiling(scheme):
    cfg = MPCConfig(scheme=scheme, samples=128, cem=CEMConfig(elites=16))
    mpc = MPC(cfg, StableModel(dt=cfg.step_dt))
    state = mpc.init()
    line = Reference.from_points(straight(4.0))
    below, above = CAR + [0, -0.3, 0], CAR + [0, 0.3, 0]  # the path lies to the car's left / right
    u, state, info = mpc.step(state, history(car=below), line)
    assert np.isfinite(np.asarray(u)).all() and float(u[0]) > 0.2
    assert float(u[1]) > 0.02, "a path on the left needs left steering"
    assert int(info.num_valid) == (2 if scheme == "cem" else mpc.num_candidates) and not bool(info.stopped)
    assert info.predicted_block.shape == (12, 3)
    u, _, _ = mpc.step(mpc.init(), history(car=above), line)
    assert float(u[1]) < -0.02
    other = Reference.from_points(semicircle(2.0))
    for k in range(3):  # new observations and a new path of the same size: no new compilation
        u, state, info = mpc.step(state, history(REL + [0, 0.01 * k, 0]), other)
    assert mpc._step_packed._cache_size() == 1 and mpc._step._cache_size() == 0


class NaNModel(StableModel):
    """A model whose rollouts blow up when steering left (or everywhere)."""

    rollout_world = PushModel.rollout_world  # step by step, through the step below

    def step(self, params, carry, car_pose, control):
        carry, rel = super().step(params, carry, car_pose, control)
        bad = (control[1] > 0.0) | params
        return carry, jnp.where(bad, jnp.nan, rel)


def test_nan_rollouts_are_discarded_and_all_nan_means_stop():
    cfg = MPCConfig(scheme="lattice")
    mpc = MPC(cfg, NaNModel(dt=cfg.step_dt), params=jnp.asarray(False))
    u, _, info = mpc.step(mpc.init(), history(), Reference.from_points(semicircle(2.0)))
    assert float(u[1]) <= 0.0 and np.isfinite(float(info.best_cost))
    assert 0 < int(info.num_valid) < mpc.num_candidates
    u, _, info = mpc.step(mpc.init(), history(), Reference.from_points(semicircle(2.0)), params=jnp.asarray(True))
    assert bool(info.stopped) and int(info.num_valid) == 0
    np.testing.assert_array_equal(np.asarray(u), [0.0, 0.0])


def _replayed(mpc, info, hist, ref):
    """(cost, block (H, 3)) of rolling ``info.plan`` out again through ``mpc``'s model."""
    carry = mpc.model.init(mpc.params, jax.tree_util.tree_map(jnp.asarray, hist))
    plan = jnp.asarray(info.plan)[None]
    cars, block, rel = mpc.rollouts(mpc.params, carry, jnp.asarray(hist.car), plan)
    return float(mpc.cost(block, rel, plan, mpc.waypoints(ref, info.progress))[0]), np.asarray(block[0])


@pytest.mark.parametrize("samples, elites", [(16, 8), (32, 32), (24, 1)])
def test_cem_sends_a_finite_rollout_and_reports_the_plan_it_sends(samples, elites):
    """Elites are finite rollouts only, and the command is the better of the final mean and the warm
    start: never a plan whose rollout was discarded. ``info`` describes the plan that is sent."""
    cfg = MPCConfig(
        scheme="cem", samples=samples, horizon=6, cem=CEMConfig(elites=elites, iterations=2), donate_state=False
    )
    ref = Reference.from_points(semicircle(2.0))  # turns left, where the model below blows up
    for model, params in ((NaNModel(dt=cfg.step_dt), jnp.asarray(False)), (StableModel(dt=cfg.step_dt), None)):
        mpc = MPC(cfg, model, params=params)
        for seed in range(3):
            u, _, info = mpc.step(mpc.init(jax.random.PRNGKey(seed)), history(), ref)
            cost, block = _replayed(mpc, info, history(), ref)
            assert np.isfinite(cost) and not bool(info.stopped)
            assert cost == pytest.approx(float(info.best_cost), rel=1e-5, abs=1e-6)
            np.testing.assert_allclose(np.asarray(info.predicted_block), block, atol=1e-5)
            np.testing.assert_array_equal(np.asarray(u), np.asarray(info.plan)[0])
            if isinstance(model, NaNModel):
                assert np.all(np.asarray(info.plan)[:, 1] <= 0.0)  # no left turn: those rollouts are NaN


def test_functional_init_and_step_drive_the_controller_that_made_the_state():
    from pushjax import mpc as mpc_lib

    cfg = MPCConfig(samples=32, horizon=5)
    ref = Reference.from_points(semicircle(2.0))
    state = mpc_lib.init(cfg, StableModel(dt=cfg.step_dt), key=jax.random.PRNGKey(2))
    controller = state.controller
    u, state, info = mpc_lib.step(state, history(), ref)
    assert state.controller is controller and np.isfinite(np.asarray(u)).all() and float(u[0]) > 0
    for k in range(3):  # the state's controller is static: it never retraces the step
        u, state, info = mpc_lib.step(state, history(REL + [0, 0.003 * k, 0]), ref)
    assert controller._step_packed._cache_size() == 1
    same = MPC(cfg, StableModel(dt=cfg.step_dt))
    u2, _, _ = same.step(same.init(jax.random.PRNGKey(2)), history(), ref)
    u1, _, _ = mpc_lib.step(mpc_lib.init(cfg, StableModel(dt=cfg.step_dt), key=jax.random.PRNGKey(2)), history(), ref)
    np.testing.assert_allclose(np.asarray(u1), np.asarray(u2), atol=1e-7)
    with pytest.raises(ValueError, match="made by pushjax.mpc.init"):
        mpc_lib.step(dataclasses.replace(state, controller=None), history(), ref)


def test_bad_input_is_refused_before_device_work():
    cfg = MPCConfig()
    mpc = MPC(cfg, StableModel(dt=cfg.step_dt))
    ref = Reference.from_points(straight(2.0))
    with pytest.raises(ValueError, match="NaN"):
        mpc.step(mpc.init(), history(rel=[np.nan, 0, 0]), ref)
    with pytest.raises(ValueError, match="car"):
        mpc.step(mpc.init(), History.from_arrays(REL[None], np.zeros((0, 2)), np.zeros(2)), ref)
    with pytest.raises(ValueError, match="at least two"):
        mpc.step(mpc.init(), history(), np.array([[0.0, 0.0]]))
    with pytest.raises(ValueError, match="shape"):
        Reference.from_points(np.zeros((5, 4)))
    with pytest.raises(ConfigError, match="step_dt"):
        MPC(MPCConfig(step_dt=0.13), StableModel(dt=0.02))
    with pytest.raises(ConfigError, match="lattice.blocks"):
        MPCConfig(scheme="lattice", horizon=10)
    with pytest.raises(ConfigError, match="speed"):
        MPCConfig(speed=2.0)
    with pytest.raises(ConfigError, match="sequences; at most"):
        MPCConfig(scheme="lattice", lattice=LatticeConfig(steer_levels=101, blocks=6), horizon=6)
    with pytest.raises(ConfigError, match="seed"):
        MPCConfig(seed=2**32)
    longer = MPC(dataclasses.replace(cfg, horizon=24), StableModel(dt=cfg.step_dt))
    with pytest.raises(ValueError, match="horizon is 12"):  # a state of another MPC
        mpc.step(longer.init(), history(), ref)
    with pytest.raises(ValueError, match="History.from_arrays"):
        mpc.step(mpc.init(), History(block_rel=[list(REL)], control=[[0.0, 0.0]], length=1, car=list(CAR)), ref)
    for not_a_history in (None, (REL, CAR), {"block_rel": REL}):
        with pytest.raises(ValueError, match="must be a pushjax.models.base.History"):
            mpc.step(mpc.init(), not_a_history, ref)
    rows = np.tile(REL, (2, 1)).astype(np.float32)
    for length in (np.nan, 1.7, "2", np.array([1, 2])):
        with pytest.raises(ValueError, match="whole number of valid rows"):
            mpc.step(mpc.init(), History(rows, np.zeros((2, 2), np.float32), length, CAR), ref)
    with pytest.raises(ValueError, match="observation has 2 rows; the stable model reads 1"):
        mpc.step(mpc.init(), History.from_arrays(rows, np.zeros((1, 2)), CAR, size=2), ref)


def test_references_built_by_hand_are_checked_once_each():
    mpc = MPC(MPCConfig(samples=16, horizon=3, donate_state=False), StableModel(dt=0.12))
    state = mpc.init()
    good = Reference.from_points(straight(2.0))
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    bad = {
        "at least two points": Reference(points=f32(np.zeros((1, 3))), s=f32(np.zeros(1)), length=f32(0.0)),
        "expected \\(5,\\) and \\(\\)": Reference(points=f32(np.zeros((5, 3))), s=f32(np.zeros(4)), length=f32(1.0)),
        "NaN or inf": good.replace(points=good.points.at[3, 0].set(jnp.nan)),
        "positive length": good.replace(length=f32(0.0)),
        "do not increase": good.replace(s=jnp.zeros_like(good.s)),
    }
    for message, ref in bad.items():
        with pytest.raises(ValueError, match=message):
            mpc.step(state, history(), ref)
    with mock.patch("pushjax.mpc.controller.check_reference", wraps=mpc_checks.check_reference) as checked:
        for _ in range(3):
            mpc.step(state, history(), good)
        mpc.step(state, history(), Reference.from_points(straight(3.0)))
    assert checked.call_count == 2  # once per new Reference object, not per call


def test_learned_models_without_or_with_foreign_params_are_refused_at_construction():
    from pushjax.models import factory
    from pushjax.models.lstm import LSTMConfig
    from pushjax.models.transformer import TransformerConfig

    with pytest.raises(ValueError, match="gp model needs its params"):
        MPC(MPCConfig(samples=8), factory.build("gp"))
    lstm = factory.build(
        "lstm", LSTMConfig(pose_features=(4,), control_features=(4,), hidden=5, head_features=(3,), history=6)
    )
    other = factory.build(
        "transformer", TransformerConfig(d_model=8, heads=2, layers=1, mlp=8, head_features=(3,), history=6)
    )
    with pytest.raises(ValueError, match="params do not match the model's config"):
        MPC(MPCConfig(samples=8), lstm, other.init_params(jax.random.key(0)))
    assert MPC(MPCConfig(samples=8), lstm, lstm.init_params(jax.random.key(0))).params is not None


def test_malformed_histories_are_refused_not_misread():
    cfg = MPCConfig(samples=16, horizon=3)
    mpc = MPC(cfg, StableModel(dt=cfg.step_dt))
    ref = Reference.from_points(straight(2.0))
    car = np.array([-0.27, 0.0, 0.0])
    bad_arrays = {
        "block_rel has shape": (np.zeros((0, 3)), np.zeros((0, 2)), car, 1),
        "block_rel has shape ": (np.zeros(6), np.zeros((1, 2)), car, 2),
        "control has shape": (np.zeros((2, 3)), np.zeros(3), car, 2),
        "controls between them": (np.zeros((3, 3)), np.zeros((0, 2)), car, 3),
        "size=0": (np.zeros((1, 3)), np.zeros((0, 2)), car, 0),
        "car has shape": (np.zeros((1, 3)), np.zeros((0, 2)), car[:2], 1),
    }
    for message, (rel, ctl, c, size) in bad_arrays.items():
        with pytest.raises(ValueError, match=message.strip()):
            History.from_arrays(rel, ctl, c, size=size)
    kept = History.from_arrays(np.tile(REL, (2, 1)), np.ones((5, 2)), car, size=2)  # older controls ignored
    assert kept.control.shape == (2, 2) and int(kept.length) == 2
    rows = lambda n: np.tile(REL, (n, 1)).astype(np.float32)
    for message, hist in {
        "3 pose rows and 2 control rows": History(rows(3), np.zeros((2, 2), np.float32), np.asarray(3), car),
        "length=0": History(rows(1), np.zeros((1, 2), np.float32), np.asarray(0), car),
        "length=9": History(rows(2), np.zeros((2, 2), np.float32), np.asarray(9), car),
    }.items():
        with pytest.raises(ValueError, match=message):
            mpc.step(mpc.init(), hist, ref)


def test_device_history_is_not_copied_to_the_host_and_nan_on_device_stops():
    cfg = MPCConfig(samples=32, horizon=4)
    mpc = MPC(cfg, StableModel(dt=cfg.step_dt))
    ref = Reference.from_points(straight(2.0))
    good = jax.device_put(history())
    _, state, _ = mpc.step(mpc.init(), good, ref)  # compile outside the guard
    fresh = jax.device_put(history(rel=REL + [0, 0.01, 0]))

    real = np.asarray

    def no_copy(a, *args, **kwargs):
        if isinstance(a, jax.Array):
            raise AssertionError("a device history was copied to the host")
        return real(a, *args, **kwargs)

    # (jax's transfer guard does not fire on the CPU backend, so the copy itself is intercepted.)
    with mock.patch.object(np, "asarray", no_copy):
        u, state, info = mpc.step(state, fresh, ref)
    assert not bool(info.stopped) and float(u[0]) > 0
    with pytest.raises(ValueError, match="shape"):
        mpc.step(state, good.replace(car=jnp.zeros(2)), ref)
    progress = float(state.progress)
    u, state2, info = mpc.step(state, jax.device_put(history(rel=[np.nan, 0, 0])), ref)
    assert bool(info.stopped) and int(info.num_valid) == 0
    np.testing.assert_array_equal(np.asarray(u), [0.0, 0.0])
    assert float(state2.progress) == progress  # the NaN did not move the progress
    assert not good.car.is_deleted()  # the donated state never held the caller's history buffers


def test_reference_resampling_and_distance():
    pts = semicircle(3.0)
    ref = Reference.from_points(pts, size=512)
    assert ref.points.shape == (512, 3)
    np.testing.assert_allclose(float(ref.length), np.pi * 3.0, rtol=1e-3)
    np.testing.assert_allclose(np.asarray(ref.at(np.pi * 1.5)), [3.0, 3.0, np.pi / 2], atol=2e-2)
    from pushjax.metrics import distance_to_path

    q = np.random.default_rng(1).uniform(-1, 4, (50, 2))
    np.testing.assert_allclose(
        np.asarray(ref.distance(jnp.asarray(q))), distance_to_path(q, np.asarray(ref.points)), atol=1e-5
    )
    # Exact check against the circle itself (the polyline sags by at most r (1 - cos(dphi/2))).
    circle = np.abs(np.hypot(q[:, 0], q[:, 1] - 3.0) - 3.0)
    upper = q[:, 1] >= 0  # points whose nearest circle point lies on the drawn half
    near = upper & (q[:, 0] > 0.5)
    np.testing.assert_allclose(distance_to_path(q[near], pts), circle[near], atol=1e-3)


@pytest.mark.parametrize("size", [3, 8, 1024])
def test_nearest_point_projects_onto_the_polyline_however_coarse(size):
    """Against a dense NumPy sampling of the same polyline, within a window or not; a window narrower
    than the grid spacing still finds its point (progress along a coarse reference advances)."""
    rng = np.random.default_rng(size)
    ref = Reference.from_points(np.cumsum(rng.normal(size=(12, 2)), axis=0), size=size)
    p, s = np.asarray(ref.points[:, :2], np.float64), np.asarray(ref.s, np.float64)
    f = np.linspace(0.0, 1.0, max(41, 40000 // (len(p) - 1)))[:, None]  # ~40k dense points in all
    dense = np.concatenate([p[i] + f * (p[i + 1] - p[i]) for i in range(len(p) - 1)])
    dense_s = np.concatenate([s[i] + f[:, 0] * (s[i + 1] - s[i]) for i in range(len(p) - 1)])
    nearest = jax.jit(lambda r, q, lo, hi: r.nearest(q, lo, hi))  # one program, not one per eager op
    for _ in range(20):
        q = rng.normal(size=2) * 3.0
        lo = rng.uniform(0.0, s[-1])
        hi = lo + rng.uniform(0.05, 1.0)
        for window in ((-np.inf, np.inf), (lo, hi)):  # an unbounded window is no window
            inside = (dense_s >= window[0]) & (dense_s <= window[1])
            best = np.argmin(np.where(inside, np.sum((dense - q) ** 2, axis=1), np.inf))
            got = float(nearest(ref, jnp.asarray(q, jnp.float32), *map(np.float32, window)))
            d_got = np.interp(got, dense_s, dense[:, 0]) - q[0], np.interp(got, dense_s, dense[:, 1]) - q[1]
            assert np.hypot(*d_got) <= np.hypot(*(dense[best] - q)) + 2e-3 * max(1.0, s[-1] / 1000)
    coarse = Reference.from_points(straight(10.0), size=8)  # grid points 1.43 m apart
    progress = 0.0
    for x in (0.3, 1.0, 2.0, 3.0):
        s_near = nearest(coarse, jnp.array([x, 0.0]), np.float32(progress - 0.25), np.float32(progress + 1.0))
        progress = max(progress, float(s_near))
        assert progress == pytest.approx(x, abs=1e-5)


def test_reference_lookup_interpolates_like_numpy():
    pts = s_turn(2.0)
    ref = Reference.from_points(pts, size=300)
    grid, p = np.asarray(ref.s, np.float64), np.asarray(ref.points, np.float64)
    s = np.random.default_rng(2).uniform(-0.5, float(ref.length) + 0.5, (4, 9))
    got = np.asarray(ref.at(jnp.asarray(s, jnp.float32)))
    assert got.shape == (4, 9, 3)
    for k in range(2):
        np.testing.assert_allclose(got[..., k], np.interp(s, grid, p[:, k]), atol=1e-4)
    heading = np.interp(s, grid, np.unwrap(p[:, 2]))
    np.testing.assert_allclose(np.cos(got[..., 2] - heading), 1.0, atol=1e-6)
    # extend=True: the same inside the path, and past the end a straight line along the goal's heading.
    ext = np.asarray(ref.at(jnp.asarray(s, jnp.float32), extend=True))
    beyond = np.maximum(s - float(ref.length), 0.0)
    goal = p[-1]
    for k, trig in ((0, np.cos), (1, np.sin)):
        np.testing.assert_allclose(ext[..., k], np.interp(s, grid, p[:, k]) + beyond * trig(goal[2]), atol=1e-4)
    np.testing.assert_allclose(ext[..., 2], got[..., 2], atol=1e-6)
    assert np.any(beyond > 0.1)  # the draw reaches past the end


@pytest.mark.parametrize("extend, land", [(False, False), (True, False), (True, True)])
def test_waypoints_past_the_end_follow_the_setting(extend, land):
    ref = Reference.from_points(straight(1.0))
    cfg = MPCConfig(samples=8, horizon=5, cost=CostConfig(extend_reference=extend), landing=LandingConfig(enabled=land))
    mpc = MPC(cfg, StableModel(dt=0.12))
    way = np.asarray(mpc.waypoints(ref, jnp.float32(0.9)))
    t = 0.12 * np.arange(1, 6)
    expected_x = 0.9 + 0.5 * t  # timed: speed x step_dt per horizon step
    if land:  # braking at 1 m/s^2 from 0.5 m/s within the last 0.125 m: stopped at the goal
        v0 = np.sqrt(2 * 1.0 * 0.1)
        expected_x = 1.0 - np.maximum(v0 - t, 0.0) ** 2 / 2
    elif not extend:
        expected_x = np.minimum(expected_x, 1.0)
    np.testing.assert_allclose(way[:, 0], expected_x, atol=1e-5)
    np.testing.assert_allclose(way[:, 1:], 0.0, atol=1e-6)


def test_donated_state_gives_the_same_steps_and_a_consumed_state_is_refused():
    from pushjax.models.factory import build
    from pushjax.models.lstm import LSTMConfig

    model = build(
        "lstm", LSTMConfig(hidden=8, history=4, pose_features=(8,), control_features=(8,), head_features=(8,)), dt=0.02
    )
    params = model.init_params(jax.random.PRNGKey(1))
    cfg = MPCConfig(samples=32, horizon=5, step_dt=0.02, stream_history=True)
    kept, donated = (MPC(dataclasses.replace(cfg, donate_state=d), model, params) for d in (False, True))
    ref = Reference.from_points(semicircle(2.0))
    rng = np.random.default_rng(0)
    rows = REL + rng.normal(0, 0.005, (6, 3))
    key = jax.random.PRNGKey(3)
    first = jax.device_put(History.from_arrays(rows[:1], np.zeros((0, 2)), CAR, size=4))
    states = [m.init(key, history=first) for m in (kept, donated)]
    kept_outputs = []
    for t in range(1, 6):  # the same chain through both; the histories alternate host and device
        hist = History.from_arrays(rows[max(0, t - 3) : t + 1], np.full((min(t, 3), 2), [0.5, 0.02]), CAR, size=4)
        hist = jax.device_put(hist) if t % 2 else hist
        (u0, states[0], i0), (u1, new, i1) = (m.step(s, hist, ref) for m, s in zip((kept, donated), states))
        np.testing.assert_allclose(np.asarray(u0), np.asarray(u1), atol=1e-6)
        np.testing.assert_allclose(np.asarray(i0.predicted_block), np.asarray(i1.predicted_block), atol=1e-6)
        consumed, states[1] = states[1], new
        with pytest.raises(ValueError, match="consumed by an earlier mpc.step"):
            donated.step(consumed, hist, ref)
        if t % 2:
            assert not hist.car.is_deleted()  # the caller's device history is never donated
        kept_outputs.append((u1, i1))
        assert not any(a.is_deleted() for a in jax.tree_util.tree_leaves(kept_outputs))  # nor earlier outputs
    assert not key.is_deleted() and not first.car.is_deleted()  # nor init's key and history
    assert donated._step._cache_size() == 1 and donated._step_packed._cache_size() == 1


def test_packed_host_history_gives_the_same_step():
    mpc = MPC(MPCConfig(samples=64, horizon=6, donate_state=False), StableModel(dt=0.12))  # one state, twice
    hist = History.from_arrays(np.array([[0.27, 0.01, 0.02]]), np.zeros((0, 2)), np.array([0.1, -0.2, 0.3]))
    ref = Reference.from_points(semicircle(3.0))
    state = mpc.init()
    a = mpc.step(state, hist, ref)
    b = mpc.step(state, jax.device_put(hist), ref)
    np.testing.assert_allclose(np.asarray(a[0]), np.asarray(b[0]), atol=1e-6)
    np.testing.assert_allclose(np.asarray(a[2].predicted_block), np.asarray(b[2].predicted_block), atol=1e-6)


@pytest.mark.parametrize("option", ["command_on_host", "pinned_observation"])
def test_pinned_host_memory_options_give_the_same_step(option):
    ref = Reference.from_points(semicircle(2.0))
    cfg = MPCConfig(samples=64)
    plain, host = (
        MPC(cfg, StableModel(dt=cfg.step_dt)),
        MPC(dataclasses.replace(cfg, **{option: True}), StableModel(dt=cfg.step_dt)),
    )
    sp, sh = plain.init(), host.init()
    for k in range(3):
        h = history(REL + [0, 0.005 * k, 0])
        up, sp, ip = plain.step(sp, h, ref)
        uh, sh, ih = host.step(sh, h, ref)
        np.testing.assert_allclose(np.asarray(uh), np.asarray(up), atol=1e-6)
        np.testing.assert_allclose(ih.predicted_block, ip.predicted_block, atol=1e-6)
    on_host = "pinned_host" if option == "command_on_host" else "device"
    assert uh.sharding.memory_kind == on_host and sh.nominal.sharding.memory_kind != "pinned_host"
    assert (host._observation_sharding is not None) == (option == "pinned_observation")
    assert host._step_packed._cache_size() == 1


def test_stable_parallel_prefix_equals_the_sequential_scan():
    rng = np.random.default_rng(5)
    model = StableModel(dt=0.12)
    carry = MarkovCarry(block_rel=jnp.asarray([0.27, 0.01, 0.02]), car=jnp.zeros(3))
    for h in (1, 7, 100):
        u = jnp.asarray(rng.uniform([-1, -0.38], [1, 0.38], (h, 2)), jnp.float32)
        pose = jnp.asarray(rng.normal(size=3), jnp.float32)
        fast = model.rollout_world(None, carry, pose, u)
        slow = PushModel.rollout_world(model, None, carry, pose, u)
        np.testing.assert_allclose(np.asarray(fast[0][:, :2]), np.asarray(slow[0][:, :2]), atol=1e-4)
        np.testing.assert_allclose(np.cos(np.asarray(fast[0][:, 2] - slow[0][:, 2])), 1.0, atol=1e-7)


def test_obstacle_cost_steers_around_an_occupied_cell():
    from pushjax.mpc import ObstacleMap

    occupied = np.zeros((40, 60))
    occupied[18:22, 8:14] = 1.0  # a wall ahead of the block, 0.4-0.7 m along x, |y| < 0.1 m
    obstacles = ObstacleMap(
        occupied=jnp.asarray(occupied), origin=jnp.asarray([0.0, -1.0]), resolution=jnp.asarray(0.05)
    )
    np.testing.assert_array_equal(
        np.asarray(obstacles.lookup(jnp.array([[0.5, 0.0], [0.5, 0.5], [-1.0, 0.0]]))), [1.0, 0.0, 0.0]
    )
    cfg = MPCConfig(scheme="lattice", cost=CostConfig(w_obstacle=50.0, q_x=0.1, q_y=0.1))
    ref = Reference.from_points(straight(3.0))
    free = MPC(cfg, StableModel(dt=cfg.step_dt))
    blocked = MPC(cfg, StableModel(dt=cfg.step_dt), obstacles=obstacles)
    _, _, info_free = free.step(free.init(), history(), ref)
    _, _, info = blocked.step(blocked.init(), history(), ref)
    assert float(np.abs(info_free.predicted_block[:, 1]).max()) < 0.05
    hits = np.asarray(obstacles.lookup(jnp.asarray(info.predicted_block[:, :2])))
    assert hits.sum() < np.asarray(obstacles.lookup(jnp.asarray(info_free.predicted_block[:, :2]))).sum()


@pytest.mark.slow
def test_candidates_split_over_four_devices_give_the_same_command():
    import subprocess
    import sys
    import textwrap

    script = textwrap.dedent("""
        import jax, numpy as np
        from pushjax.models import History, StableModel
        from pushjax.mpc import MPC, MPCConfig
        from pushjax.paths import Reference, semicircle
        assert jax.local_device_count() == 4
        out = []
        for shard in (False, True):
            mpc = MPC(MPCConfig(samples=256, shard_candidates=shard), StableModel(dt=0.12))
            h = History.from_arrays(np.array([[0.27, 0.01, 0.0]]), np.zeros((0, 2)), np.array([-0.27, 0.0, 0.0]))
            u, s, info = mpc.step(mpc.init(), h, Reference.from_points(semicircle(3.0)))
            out.append(np.asarray(u))
        np.testing.assert_allclose(out[0], out[1], atol=1e-5)
        print("same", out[1])
    """)
    import os

    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    res = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "same" in res.stdout


def numpy_stable_cost(car, rel, controls, ref, dt, cfg, car_params):
    """The stable model's cost by a plain per-step loop in float64: the car's body twist integrated
    exactly over each step (sin/cos differences), the block glued to the bumper."""
    wrap = lambda a: (a + np.pi) % (2 * np.pi) - np.pi
    out = np.zeros(len(controls))
    for k, seq in enumerate(controls.astype(np.float64)):
        x, y, th = car
        cost = track = 0.0
        for t, (v, phi) in enumerate(seq):
            w = v * np.tan(phi) / car_params.wheelbase
            vx, vy = v, car_params.rear_to_origin * w
            if abs(w) > 1e-9:
                th1 = th + w * dt
                x += (vx * (np.sin(th1) - np.sin(th)) + vy * (np.cos(th1) - np.cos(th))) / w
                y += (vy * (np.sin(th1) - np.sin(th)) - vx * (np.cos(th1) - np.cos(th))) / w
                th = th1
            else:
                x, y = x + dt * (vx * np.cos(th) - vy * np.sin(th)), y + dt * (vx * np.sin(th) + vy * np.cos(th))
            bx = x + np.cos(th) * rel[0] - np.sin(th) * rel[1]
            by = y + np.sin(th) * rel[0] + np.cos(th) * rel[1]
            track = (
                cfg.q_x * abs(bx - ref[t, 0])
                + cfg.q_y * abs(by - ref[t, 1])
                + cfg.q_theta * abs(wrap(th + rel[2] - ref[t, 2]))
            )
            cost += track + cfg.w_slide * abs(rel[1])
            if t:
                cost += cfg.w_smooth * abs(phi - seq[t - 1, 1])
        out[k] = cost + cfg.w_terminal * track
    return out


@pytest.mark.parametrize("impl", ["kernel", "loop"])
@settings(max_examples=6, deadline=None)
@given(k=st.integers(1, 300), h=st.integers(1, 20), seed=st.integers(0, 2**31 - 1))
def test_fused_stable_cost_matches_numpy(impl, k, h, seed):
    """The GPU kernel (interpreted here) and the CPU loop give the float64 per-step cost."""
    from pushjax.car import CarParams
    from pushjax.mpc.cost import CostTerms
    from pushjax.mpc.evaluators import fused_cpu, fused_gpu

    rng = np.random.default_rng(seed)
    cfg = CostConfig(
        q_theta=rng.uniform(0, 1), w_slide=rng.uniform(0, 3), w_terminal=rng.uniform(0, 2), w_smooth=rng.uniform(0, 1)
    )
    car_params = CarParams(wheelbase=rng.uniform(0.2, 0.5), rear_to_origin=rng.uniform(0.0, 0.2))
    car = np.array([*rng.normal(size=2), rng.uniform(-np.pi, np.pi)])
    rel = np.array([0.27, rng.normal() * 0.03, rng.normal() * 0.1])
    controls = np.stack([rng.uniform(-0.5, 1.0, (k, h)), rng.uniform(-0.4, 0.4, (k, h))], -1).astype(np.float32)
    controls[0, :, 1] = 0.0  # straight
    ref = np.stack([*rng.normal(size=(2, h)), rng.uniform(-np.pi, np.pi, h)], -1).astype(np.float32)
    terms = CostTerms(**{f: getattr(cfg, f) for f in ("q_x", "q_y", "q_theta", "w_slide", "w_terminal", "w_smooth")})
    extra = {"block": 64} if impl == "kernel" else {}
    rollout_cost = (fused_gpu if impl == "kernel" else fused_cpu).rollout_cost
    got = rollout_cost(
        jnp.asarray(car, jnp.float32),
        jnp.asarray(rel, jnp.float32),
        jnp.asarray(controls),
        jnp.asarray(ref),
        terms,
        0.12,
        car_params,
        **extra,
    )
    want = numpy_stable_cost(car, rel, controls, ref, 0.12, cfg, car_params)
    np.testing.assert_allclose(np.asarray(got), want, rtol=2e-5, atol=2e-4 * h)


def test_fused_stable_cost_kernel_gives_the_same_step():
    """The MPC through the kernel (interpreted off GPUs) and, on a CPU, through the loop (auto)
    returns the XLA path's command and prediction."""
    ref = Reference.from_points(semicircle(2.0))
    out = {}
    modes = ("off", "ieee", "auto")
    for mode in modes:
        for scheme in ("mppi", "lattice", "cem"):
            cfg = MPCConfig(
                scheme=scheme,
                samples=96,
                horizon=6,
                lattice=LatticeConfig(steer_levels=4, blocks=2),
                cem=CEMConfig(elites=8),
                fused_kernel=mode,
                cost=CostConfig(w_smooth=0.3),
                step_dt=0.12,
            )
            mpc = MPC(cfg, StableModel(dt=0.04))
            fused_on_gpu = mode == "ieee" or (mode == "auto" and jax.default_backend() == "gpu")
            assert (mpc.evaluator.name == "fused_gpu") == fused_on_gpu
            assert (mpc.evaluator.name == "fused_cpu") == (mode == "auto" and jax.default_backend() == "cpu")
            state = mpc.init()
            for _ in range(2):
                u, state, info = mpc.step(state, history(REL + [0, 0.01, 0.02]), ref)
            out[mode, scheme] = (np.asarray(u), np.asarray(info.predicted_block), float(info.best_cost))
    for mode in modes[1:]:
        for scheme in ("mppi", "lattice", "cem"):
            np.testing.assert_allclose(out[mode, scheme][0], out["off", scheme][0], rtol=1e-4, atol=1e-5)
            np.testing.assert_allclose(out[mode, scheme][1], out["off", scheme][1], atol=1e-4)
            np.testing.assert_allclose(out[mode, scheme][2], out["off", scheme][2], rtol=1e-4)
    # auto runs it on GPUs only; a subclass with its own motion never does.
    assert (MPC(MPCConfig(), StableModel()).evaluator.name == "fused_gpu") == (jax.default_backend() == "gpu")
    assert MPC(MPCConfig(fused_kernel="ieee"), NaNModel(dt=0.12), params=jnp.asarray(False)).evaluator.name == "xla"


def test_a_non_finite_heading_on_the_device_stops_every_path():
    """The heading's tracking weight is 0 by default, yet a NaN or inf heading (the block's or the
    car's) discards every rollout on the XLA path, the kernel (interpreted here) and the CPU loop alike."""
    ref = Reference.from_points(semicircle(2.0))
    observations = []
    for field in (0, 1):
        for bad in (np.nan, np.inf):
            poses = [REL.copy(), CAR.copy()]
            poses[field][2] = bad
            observations.append(jax.device_put(history(rel=poses[0], car=poses[1])))  # skips the host check
    for mode in ("off", "ieee", "auto"):
        for scheme in ("mppi", "lattice"):
            cfg = MPCConfig(
                scheme=scheme, samples=16, horizon=3, lattice=LatticeConfig(steer_levels=3, blocks=1), fused_kernel=mode
            )
            mpc = MPC(cfg, StableModel(dt=cfg.step_dt))
            for obs in observations:
                u, _, info = mpc.step(mpc.init(), obs, ref)
                assert bool(info.stopped) and int(info.num_valid) == 0, (mode, scheme)
                np.testing.assert_array_equal(np.asarray(u), [0.0, 0.0])


def test_fused_stable_step_under_vmap_equals_the_xla_path():
    """Batched closed loops vmap the step: the kernels' batching must give the per-loop results."""
    ref = Reference.from_points(semicircle(2.0))
    hists = [history(REL + [0, d, 0.01 * i]) for i, d in enumerate((-0.02, 0.0, 0.015))]
    batch = jax.tree_util.tree_map(lambda *a: jnp.stack([jnp.asarray(x) for x in a]), *hists)
    out = {}
    for mode in ("off", "ieee", "auto"):
        mpc = MPC(MPCConfig(samples=40, horizon=5, fused_kernel=mode), StableModel(dt=0.12))
        states = jax.vmap(mpc.init)(jax.random.split(jax.random.PRNGKey(0), 3))
        u, _, info = jax.jit(jax.vmap(mpc._step_impl, in_axes=(None, 0, 0, None)))(None, states, batch, ref)
        out[mode] = (np.asarray(u), np.asarray(info.predicted_block))
    for mode in ("ieee", "auto"):
        np.testing.assert_allclose(out[mode][0], out["off"][0], rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(out[mode][1], out["off"][1], atol=1e-4)
    assert len({tuple(r) for r in out["off"][0].round(6)}) == 3  # the loops really differ


def test_schemes_are_registered_with_their_sections_and_carry_their_own_state():
    """Every scheme module registers itself and brings its config section; a scheme's own state
    (``Scheme.init``) travels in the MPC state from step to step without recompiling."""
    from pushjax.mpc import schemes

    assert {"lattice", "mppi", "cem"} <= set(schemes.names())
    for name in schemes.names():
        cls = schemes.get(name)
        if cls.Config is not None:
            assert isinstance(getattr(MPCConfig(), name), cls.Config)
    with pytest.raises(ValueError, match="not a registered scheme"):
        schemes.get("nosuch")

    @schemes.register
    class Counting(schemes.Scheme):
        """The warm start itself, counting the steps it has taken."""

        name = "counting_test"

        def init(self):
            return jnp.zeros((), jnp.int32)

        def update(self, evaluator, nominal, key, state):
            costs, pick = evaluator.costs(nominal[None])
            return schemes.Plan(nominal, costs, jnp.int32(0), pick, state + 1)

    mpc = MPC(MPCConfig(scheme="counting_test", horizon=4), StableModel(dt=0.12))
    state = mpc.init()
    for _ in range(3):
        u, state, info = mpc.step(state, history(), Reference.from_points(straight(2.0)))
    assert int(state.scheme_state) == 3 and int(info.num_valid) == 1
    np.testing.assert_allclose(np.asarray(u), [0.5, 0.0])
    assert mpc._step_packed._cache_size() == 1


def numpy_car_step(pose, control, dt, car_params):
    """The car's origin after holding ``control`` for ``dt`` s: the body twist integrated exactly."""
    x, y, th = (float(v) for v in pose)
    v, phi = (float(u) for u in control)
    w = v * np.tan(phi) / car_params.wheelbase
    vx, vy = v, car_params.rear_to_origin * w
    if abs(w) < 1e-9:
        return np.array(
            [x + dt * (vx * np.cos(th) - vy * np.sin(th)), y + dt * (vx * np.sin(th) + vy * np.cos(th)), th]
        )
    th1 = th + w * dt
    x += (vx * (np.sin(th1) - np.sin(th)) + vy * (np.cos(th1) - np.cos(th))) / w
    y += (vy * (np.sin(th1) - np.sin(th)) - vx * (np.cos(th1) - np.cos(th))) / w
    return np.array([x, y, th1])


@pytest.mark.parametrize("delay", [0.04, 0.03])
def test_delay_compensation_plans_from_the_state_its_command_will_meet(delay):
    """With ``command_delay`` the step equals the plain step from the car pose that the commands in
    flight lead to (NumPy), and it queues its own command; 0.03 s takes half of the older command."""
    from pushjax.mpc.controller import in_flight_durations

    model = StableModel(dt=0.12)
    base = dict(samples=64, horizon=6, donate_state=False)
    late = MPC(MPCConfig(command_delay=delay, **base), model)
    plain = MPC(MPCConfig(**base), model)
    sent = np.array([[0.5, 0.3], [0.6, -0.2]], np.float32)
    durations = in_flight_durations(delay, late.config.control_dt)
    np.testing.assert_allclose(durations.sum(), delay)
    car = CAR + [0.1, -0.05, 0.2]
    predicted = car.copy()
    for u, d in zip(sent, durations):
        predicted = numpy_car_step(predicted, u, d, model.car_params)
    ref = Reference.from_points(semicircle(2.0))
    u_late, s_late, info_late = late.step(late.init().replace(sent=jnp.asarray(sent)), history(car=car), ref)
    u_plain, _, info_plain = plain.step(plain.init(), history(car=predicted.astype(np.float32)), ref)
    np.testing.assert_allclose(np.asarray(u_late), np.asarray(u_plain), atol=1e-4)
    np.testing.assert_allclose(np.asarray(info_late.predicted_car), np.asarray(info_plain.predicted_car), atol=2e-4)
    np.testing.assert_array_equal(np.asarray(s_late.sent), np.stack([sent[1], np.asarray(u_late)]))
    assert plain.init().sent is None and late.init().sent.shape == (2, 2)
