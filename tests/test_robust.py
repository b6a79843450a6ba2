"""The robust and adaptive MPC options: the stable model's friction slide against NumPy, the risk
against NumPy, the robust evaluator against per-world plain evaluations, the friction estimator on
synthetic pushes with known friction, and a small randomized batched closed loop."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pushjax import mechanics
from pushjax.config import ConfigError
from pushjax.models import MarkovCarry, PushModel, StableModel
from pushjax.models.base import History
from pushjax.models.stable import StableCarry, StableConfig, friction_slide
from pushjax.mpc import MPC, MPCConfig, adaptation
from pushjax.mpc import robust as robust_lib
from pushjax.mpc.adaptation import AdaptConfig
from pushjax.mpc.evaluators import XLA
from pushjax.mpc.robust import RobustConfig
from pushjax.paths import Reference, parse
from pushjax.sim.scene import SceneConfig

L, R2O = 0.2965, 0.158  # the MuSHR car's wheelbase and rear axle to body origin, m


def numpy_friction_slide(steer, offset, axle_to_centre, mu, wheelbase):
    """Reference: the block centre's glued velocity per unit rear-axle speed, its lateral part capped
    by the friction cone, the difference as a slide (float64, scalar by scalar)."""
    out = np.empty(np.broadcast(steer, offset, mu).shape)
    for i, (d, y, m) in enumerate(np.broadcast(steer, offset, mu)):
        k = math.tan(d) / wheelbase
        vx, vy = 1.0 - k * y, k * axle_to_centre
        out.flat[i] = min(max(vy, -m * vx), m * vx) - vy
    return out


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**16))
def test_friction_slide_matches_numpy_and_vanishes_inside_the_cone(seed):
    rng = np.random.default_rng(seed)
    steer, offset = rng.uniform(-0.38, 0.38, 64), rng.uniform(-0.06, 0.06, 64)
    mu = rng.uniform(0.1, 1.0, 64)
    a = 0.27 + R2O
    got = np.asarray(friction_slide(jnp.asarray(steer), jnp.asarray(offset), a, jnp.asarray(mu), L))
    np.testing.assert_allclose(got, numpy_friction_slide(steer, offset, a, mu, L), atol=1e-6)
    kappa = np.tan(steer) / L
    inside = np.abs(kappa * a) <= mu * (1.0 - kappa * offset) - 1e-6
    assert np.all(got[inside] == 0)
    assert np.all(np.sign(got[~inside]) == -np.sign(steer[~inside]))  # to the outside of the turn


def test_friction_slide_starts_at_the_ellipsoid_stable_set():
    """The straight-on block (offset 0): the slide begins where the mechanics' ellipsoidal stable set
    ends (there the friction cone, not the moment, bounds it)."""
    scene = SceneConfig()
    for mu in (0.3, 0.5):
        out = mechanics.stable_push_set(
            mu, scene.block_side, R2O + scene.bumper_offset, L, bumper_length=scene.bumper_length
        )["ellipsoid"]
        a = scene.bumper_offset + 0.5 * scene.block_side + R2O
        edge = float(out["delta_max"])
        assert friction_slide(edge - 1e-3, 0.0, a, mu, L) == 0
        assert friction_slide(edge + 1e-3, 0.0, a, mu, L) < 0


def test_the_stable_model_slides_by_its_friction_and_stays_glued_without_one():
    rng = np.random.default_rng(0)
    controls = np.stack([rng.uniform(0.2, 0.8, 15), rng.uniform(-0.38, 0.38, 15)], -1).astype(np.float32)
    rel0, car0 = np.array([0.27, 0.01, 0.0], np.float32), np.zeros(3, np.float32)
    model = StableModel(dt=0.12, config=StableConfig(friction=0.3))
    history = History.from_arrays(rel0, np.zeros((0, 2)), car0)
    carry = model.init(None, history)
    _, rel = model.rollout_world(None, carry, car0, controls)
    # NumPy: the offset held at its start value within the rollout (the model's approximation).
    want = rel0[1] + np.cumsum(
        numpy_friction_slide(controls[:, 1], rel0[1], rel0[0] + R2O, 0.3, L) * controls[:, 0] * 0.12
    )
    np.testing.assert_allclose(rel[:, 1], want, atol=1e-6)
    # The stepwise scan updates the offset every step: within a few millimetres over 15 hard steps.
    _, scan_rel = PushModel.rollout_world(model, None, carry, car0, controls)
    np.testing.assert_allclose(rel, scan_rel, atol=3e-3)
    # with_physics sets the friction on any carry; without one the model is the glued thesis model.
    _, carry_08 = model.with_physics(None, MarkovCarry(block_rel=rel0, car=car0), {"friction_block_bumper": 0.8})
    assert isinstance(carry_08, StableCarry) and float(carry_08.friction) == pytest.approx(0.8)
    _, glued = StableModel(dt=0.12).rollout_world(None, StableModel(dt=0.12).init(None, history), car0, controls)
    assert np.all(np.asarray(glued) == rel0)
    assert StableModel().fused_cost and not model.fused_cost


def numpy_risk(costs, risk, alpha, weight):
    m = costs.shape[0]
    srt = np.sort(costs, axis=0)
    n = max(1, math.ceil(alpha * m - 1e-9))
    tail = srt[-n:].mean(axis=0)
    mean = costs.mean(axis=0)
    cvar = tail if weight == 1 else mean if weight == 0 else (1 - weight) * mean + weight * tail
    return {"mean": mean, "worst": srt[-1], "cvar": cvar}[risk]


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    m=st.integers(1, 9),
    risk=st.sampled_from(robust_lib.RISKS),
    alpha=st.floats(0.05, 1.0),
    weight=st.sampled_from([0.0, 0.3, 1.0]),
)
def test_risk_matches_numpy(seed, m, risk, alpha, weight):
    rng = np.random.default_rng(seed)
    costs = rng.exponential(size=(m, 11)).astype(np.float32)
    costs[rng.random(costs.shape) < 0.05] = np.inf  # a world whose rollout is not finite
    got = np.asarray(robust_lib.risk_cost(jnp.asarray(costs), risk, alpha, weight))
    np.testing.assert_allclose(got, numpy_risk(costs.astype(np.float64), risk, alpha, weight), rtol=1e-5)


def test_the_worlds_are_stratified_and_deterministic():
    cfg = RobustConfig(samples=8, friction_block_bumper=(0.3, 0.8), mass_scale=(0.5, 2.0), seed=3)
    a = robust_lib.physics_samples(cfg, ("friction_block_bumper", "mass_scale"))
    b = robust_lib.physics_samples(cfg, ("friction_block_bumper", "mass_scale"))
    for name, (lo, hi) in (("friction_block_bumper", (0.3, 0.8)), ("mass_scale", (0.5, 2.0))):
        np.testing.assert_array_equal(a[name], b[name])
        strata = np.floor((a[name] - lo) / (hi - lo) * 8).astype(int)
        assert sorted(strata) == list(range(8))  # one value in each of the 8 strata
    slips = robust_lib.slip_scenarios(dataclasses.replace(cfg, slide_std=0.1))
    np.testing.assert_allclose(np.sort(slips), -np.sort(slips)[::-1], atol=1e-7)  # symmetric about 0


REF = Reference.from_points(parse("semicircle:2"))
HISTORY = History.from_arrays(np.array([0.27, -0.02, 0.0]), np.zeros((0, 2)), np.array([-0.27, 0.0, 0.0]))


def test_robust_costs_are_the_risk_of_each_worlds_plain_costs():
    """The robust evaluator's cost of every candidate equals the NumPy risk of the plain XLA costs
    of models that each assume one world's friction (and one slip scenario)."""
    robust = RobustConfig(samples=5, friction_block_bumper=(0.2, 0.7), slide_std=0.2, alpha=0.4, weight=0.7)
    cfg = MPCConfig(samples=32, steer_set="ellipsoid", robust=robust, donate_state=False)
    mpc = MPC(cfg, StableModel(dt=cfg.step_dt))
    assert mpc.evaluator.name == "robust"
    steer = np.random.default_rng(1).uniform(-0.38, 0.38, (32, cfg.horizon))
    controls = jnp.asarray(np.stack([np.full_like(steer, 0.5), steer], -1), jnp.float32)
    ref = mpc.waypoints(REF, 0.0)
    carry = mpc.model.init(None, HISTORY)
    got, _ = mpc.evaluator(mpc, None, carry, HISTORY.car, ref).costs(controls)
    physics, slips = mpc.robust_worlds()
    per_world = []
    for mu, slip in zip(np.asarray(physics["friction_block_bumper"]), np.asarray(slips)):
        model = StableModel(dt=cfg.step_dt, config=StableConfig(slip=(float(slip), 0.0, 0.0), friction=float(mu)))
        plain = MPC(dataclasses.replace(cfg, robust=RobustConfig()), model)
        assert plain.evaluator is XLA
        evaluator = plain.evaluator(plain, None, model.init(None, HISTORY), HISTORY.car, ref)
        per_world.append(np.asarray(evaluator.costs(controls)[0]))
    want = numpy_risk(np.array(per_world, np.float64), "cvar", 0.4, 0.7)
    np.testing.assert_allclose(np.asarray(got), want, rtol=2e-5, atol=1e-6)


def test_options_that_cannot_apply_are_refused():
    class NoPhysics(StableModel):
        physics = ()

    with pytest.raises(ConfigError, match="takes no friction to adapt"):
        MPC(MPCConfig(adapt=AdaptConfig(enabled=True)), NoPhysics(dt=0.12))
    with pytest.raises(ConfigError, match="every world is the same"):
        MPC(MPCConfig(robust=RobustConfig(samples=4)), NoPhysics(dt=0.12))
    MPC(MPCConfig(samples=16, robust=RobustConfig(samples=4, slide_std=0.1)), NoPhysics(dt=0.12))  # slip scenarios
    with pytest.raises(ConfigError):
        RobustConfig(friction_block_bumper=(0.8, 0.3))
    with pytest.raises(ConfigError, match="grid_lo"):
        AdaptConfig(grid_lo=1.0, grid_hi=0.5)


def synthetic_pushes(mu_bumper, steps, rng, noise=0.001, dt=0.02):
    """Observations (rel, car) of a car pushing a block whose slide along the bumper follows the
    quasi-static friction slide of ``mu_bumper``, under steering that sweeps past the cone."""
    rel, car = np.array([0.27, 0.0, 0.0]), np.zeros(3)
    out, commands = [], []
    for t in range(steps):
        command = np.array([0.5, 0.38 * math.sin(0.05 * t)])
        out.append((rel + rng.normal(0, noise, 3) * [1, 1, 0], car.copy()))
        commands.append(command)
        slide = numpy_friction_slide(command[1], rel[1], rel[0] + R2O, mu_bumper, L)
        rel = rel + np.array([0.0, float(slide) * command[0] * dt, 0.0])
        k = math.tan(command[1]) / L
        car = car + dt * command[0] * np.array([math.cos(car[2]), math.sin(car[2]), k])
    return out, commands


@pytest.mark.parametrize("mu", [0.25, 0.4, 0.9])
def test_the_bumper_friction_estimate_converges_on_synthetic_pushes(mu):
    """Steering up to 0.38 rad needs a friction of up to 0.57 (k a = tan(0.38) / L * 0.428 m): below
    it the estimate converges to the truth, above it the posterior keeps to frictions above that."""
    cfg = AdaptConfig(enabled=True, slide_noise=0.0015, forgetting=1.0)
    update = jax.jit(lambda est, rel, car: adaptation.update(cfg, est, rel, car, 0.02, StableModel()))
    est = adaptation.start(cfg)
    observations, commands = synthetic_pushes(mu, 400, np.random.default_rng(7))
    for (rel, car), command in zip(observations, commands):
        est = adaptation.sent(update(est, rel, car), command)
    needed = math.tan(0.38) / L * (0.27 + R2O)
    if mu < needed:
        assert float(adaptation.value(cfg, adaptation.log_posterior(est, "friction_block_bumper"))) == pytest.approx(
            mu, abs=0.03
        )
    else:
        assert (
            float(adaptation.quantiles(cfg, adaptation.log_posterior(est, "friction_block_bumper"), 0.05))
            > needed - 0.05
        )
    assert int(est.informative[0]) > 300 and int(est.informative[1]) == 0  # never free of the bumper


def test_the_ground_friction_estimate_converges_on_a_free_slide():
    """A block pushed, then released: it slides ahead of the car and stops under mu g."""
    cfg = AdaptConfig(enabled=True, travel_noise=0.0005, forgetting=1.0)
    update = jax.jit(lambda est, rel, car: adaptation.update(cfg, est, rel, car, 0.02, StableModel()))
    rng, mu_g, dt = np.random.default_rng(3), 0.45, 0.02
    est = adaptation.start(cfg)
    for _release in range(3):
        x, v = 0.27, 1.0
        for _t in range(40):
            car = np.zeros(3)  # the car stopped at the origin, the block sliding ahead
            rel = np.array([x + rng.normal(0, 0.0002), rng.normal(0, 0.0002), 0.0])
            est = adaptation.sent(update(est, rel, car), np.zeros(2))
            x, v = x + max(v * dt - 0.5 * mu_g * 9.81 * dt**2, 0.0), max(v - mu_g * 9.81 * dt, 0.0)
    assert float(adaptation.value(cfg, adaptation.log_posterior(est, "friction_block_ground"))) == pytest.approx(
        mu_g, abs=0.05
    )
    assert int(est.informative[1]) >= 10


def test_the_adaptive_mpc_reports_and_uses_its_estimate():
    cfg = MPCConfig(samples=32, steer_set="ellipsoid", adapt=AdaptConfig(enabled=True))
    mpc = MPC(cfg, StableModel(dt=cfg.step_dt))
    assert mpc.evaluator is XLA and mpc.adapted == ("friction_block_bumper", "friction_block_ground")
    state = mpc.init()
    _, state, info = mpc.step(state, HISTORY, REF)
    prior_mean = float(np.mean(AdaptConfig().grid))
    np.testing.assert_allclose(np.asarray(info.estimate), [prior_mean, prior_mean], rtol=1e-5)
    assert int(state.estimate.seen) == 1


def test_the_slip_law_fitted_on_randomized_data_recovers_its_friction_dependence():
    """Trajectories whose slip law depends on their drawn frictions (1/mu terms): train_stable finds
    the nine coefficients, and the fitted model's slide rate equals the law at any friction."""
    from pushjax.data import Trajectory
    from pushjax.train import train_stable

    base, gain_b, gain_g, ref = (0.05, -0.2, 3.6), (0.02, 0.1, 1.0), (0.01, -0.05, 0.5), (0.5, 0.5)
    rng, dt, trajs = np.random.default_rng(4), 0.1, []
    for i in range(30):
        mu_b, mu_g = rng.uniform(0.3, 0.8, 2)
        c = [b + gb * (1 / mu_b - 1 / ref[0]) + gg * (1 / mu_g - 1 / ref[1]) for b, gb, gg in zip(base, gain_b, gain_g)]
        control = np.stack([rng.uniform(0.2, 1.0, 80), rng.uniform(-0.35, 0.35, 80)], -1)
        steer = control[:, 1]
        slide = -(c[0] * steer + c[1] * steer * np.abs(steer) + c[2] * steer**3) * control[:, 0] * dt
        y = np.concatenate([[0.0], np.cumsum(slide)]) + rng.normal(0, 1e-5, 81)
        block = np.stack([np.full(81, 0.27), y, np.zeros(81)], -1)
        trajs.append(
            Trajectory(
                index=i,
                policy=2,
                lost=0,
                dt=dt,
                car_pose=np.zeros((81, 3)),
                block_pose=block,
                contact=np.ones(81, bool),
                control=control,
                physics={"friction_block_bumper": float(mu_b), "friction_block_ground": float(mu_g)},
            )
        )
    model, log = train_stable(StableModel(dt=dt), trajs, ref)
    for got, want in (
        (model.config.slip, base),
        (model.config.slip_bumper, gain_b),
        (model.config.slip_ground, gain_g),
    ):
        np.testing.assert_allclose(got, want, rtol=0.05, atol=5e-3)
    assert "slip_bumper" in log and model.config.slip_reference == ref and not model.fused_cost
    steer = jnp.linspace(-0.3, 0.3, 7)
    rate = np.asarray(model.slide_rate(steer, jnp.array([0.27, 0.0, 0.0]), None, 0.35))  # no friction slide
    c = [b + gg * (1 / 0.35 - 1 / ref[1]) for b, gg in zip(model.config.slip, model.config.slip_ground)]
    s = np.asarray(steer)
    np.testing.assert_allclose(rate, -(c[0] * s + c[1] * s * np.abs(s) + c[2] * s**3), rtol=1e-5, atol=1e-7)


def test_a_slow_creep_in_two_millimetres_of_pose_noise_reveals_the_bumper_friction():
    """The slip law scaled by mu_b0 / mu_b (creep grows as the bumper friction falls): steering inside
    the friction cone (no friction slide), a creep of about 0.1 mm per period under 2 mm of pose
    noise; the per-pair Kalman filters find the friction over a few metres of pushing."""
    slip = (0.0526, -0.1997, 3.601)
    config = StableConfig(slip=slip, slip_bumper=tuple(0.5 * c for c in slip))  # c(mu_b) = slip * 0.5 / mu_b
    model = StableModel(dt=0.02, config=config)
    cfg = AdaptConfig(enabled=True, slide_noise=0.002, slide_process=0.0002, forgetting=1.0)
    update = jax.jit(lambda est, rel, car: adaptation.update(cfg, est, rel, car, 0.02, model))
    for mu in (0.3, 1.0):
        rng, est = np.random.default_rng(11), adaptation.start(cfg)
        y, car = 0.0, np.zeros(3)
        for t in range(600):  # 6 m
            command = np.array([0.5, 0.15 * math.sin(0.02 * t)])
            rel = np.array([0.27, y + rng.normal(0, 0.002), 0.0])
            est = adaptation.sent(update(est, rel, car), command)
            rate = float(model.slide_rate(command[1], jnp.array([0.27, y, 0.0]), mu, None))
            y += rate * command[0] * 0.02 + rng.normal(0, 0.0001)
        assert float(adaptation.value(cfg, adaptation.log_posterior(est, "friction_block_bumper"))) == pytest.approx(
            mu, abs=0.05
        )
