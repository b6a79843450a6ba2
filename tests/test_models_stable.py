"""The stable model's slip law: rollouts against NumPy, the least-squares fit, training, and the MPC."""

import json
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_models_data import shared_dataset

from pushjax import config as config_lib
from pushjax.cli import main
from pushjax.config import ConfigError
from pushjax.controllers import build_mpc
from pushjax.data import Trajectory
from pushjax.models import MarkovCarry, PushModel, StableModel
from pushjax.models.stable import StableConfig, fit_slip
from pushjax.settings import Settings

SLIP = (0.05, -0.2, 3.6)


def numpy_slides(y0, controls, slip, dt):
    """Reference: the offset along the bumper after each control, by an explicit loop."""
    c1, c2, c3 = slip
    out, y = [], y0
    for v, d in controls:
        y = y - (c1 * d + c2 * d * abs(d) + c3 * d**3) * v * dt
        out.append(y)
    return np.array(out)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**16), horizon=st.sampled_from([1, 7, 20]))  # few shapes: each compiles
def test_slip_rollout_matches_numpy_and_the_stepwise_scan(seed, horizon):
    rng = np.random.default_rng(seed)
    controls = np.stack([rng.uniform(-0.5, 1.0, horizon), rng.uniform(-0.38, 0.38, horizon)], -1).astype(np.float32)
    rel0 = np.array([0.27, rng.uniform(-0.05, 0.05), rng.uniform(-0.1, 0.1)], np.float32)
    car0 = rng.normal(size=3).astype(np.float32)
    model = StableModel(dt=0.12, config=StableConfig(slip=SLIP))
    carry = MarkovCarry(block_rel=rel0, car=car0)
    cars, rel = model.rollout_world(None, carry, car0, controls)
    np.testing.assert_allclose(rel[:, 1], numpy_slides(rel0[1], controls, SLIP, 0.12), atol=1e-6)
    np.testing.assert_allclose(rel[:, [0, 2]], np.broadcast_to(rel0[[0, 2]], (horizon, 2)), atol=1e-7)
    # The closed-form rollout equals the generic scan over ``step`` (the interface's contract).
    scan_cars, scan_rel = PushModel.rollout_world(model, None, carry, car0, controls)
    np.testing.assert_allclose(rel, scan_rel, atol=1e-6)
    np.testing.assert_allclose(cars, scan_cars, atol=1e-5)


def test_slip_direction_and_the_glued_default():
    glued, slipping = StableModel(dt=0.1), StableModel(dt=0.1, config=StableConfig(slip=SLIP))
    carry = MarkovCarry(block_rel=np.zeros(3, np.float32), car=np.zeros(3, np.float32))
    left_turn = np.tile([[0.5, 0.2]], (10, 1)).astype(np.float32)
    assert np.all(glued.rollout(None, carry, np.zeros(3), left_turn) == 0)
    slide = np.asarray(slipping.rollout(None, carry, np.zeros(3), left_turn))[:, 1]
    assert np.all(np.diff(slide) < 0)  # a left turn slides the block to the car's right
    right_turn = left_turn * np.array([1.0, -1.0], np.float32)
    np.testing.assert_allclose(
        np.asarray(slipping.rollout(None, carry, np.zeros(3), right_turn))[:, 1], -slide, atol=1e-7
    )
    # Only the glued model is the one the fused GPU kernels compute.
    assert glued.fused_cost and not slipping.fused_cost


def _synthetic(rng, slip, n=6, steps=300, dt=0.02, noise=1e-6):
    trajs = []
    for i in range(n):
        control = np.stack([rng.uniform(0.2, 1.0, steps), rng.uniform(-0.35, 0.35, steps)], -1)
        contact = np.ones(steps + 1, bool)
        contact[rng.integers(0, steps, 20)] = False  # periods out of contact carry junk
        y = np.zeros(steps + 1)
        y[1:] = numpy_slides(0.0, control, slip, dt) + rng.normal(0, noise, steps)
        for j in np.flatnonzero(~contact):
            y[j:] += rng.normal(0, 0.05)
        block = np.stack([np.full(steps + 1, 0.27), y, np.zeros(steps + 1)], -1)
        trajs.append(
            Trajectory(
                index=i,
                policy=2,
                lost=0,
                dt=dt,
                car_pose=np.zeros((steps + 1, 3)),
                block_pose=block,
                contact=contact,
                control=control,
            )
        )
    return trajs


def test_fit_slip_recovers_the_law_and_skips_periods_out_of_contact():
    rng = np.random.default_rng(0)
    fitted = fit_slip(_synthetic(rng, SLIP))
    np.testing.assert_allclose(fitted, SLIP, rtol=0.02, atol=2e-3)
    with pytest.raises(ValueError, match="at least 10"):
        fit_slip(_synthetic(rng, SLIP, n=1, steps=5))


def test_slip_config_is_validated_and_settable():
    with pytest.raises(ConfigError, match="finite"):
        StableConfig(slip=(0.0, float("nan"), 0.0))
    s = config_lib.override(Settings(), ["model.stable.slip=[0.1,0,2]"])
    assert s.model.stable.slip == (0.1, 0.0, 2.0)
    assert build_mpc(s, "stable").model.config.slip == (0.1, 0.0, 2.0)


def test_cli_fits_the_slip_and_the_controller_and_evaluation_use_it(tmp_path, tmp_path_factory, capsys):
    data = shared_dataset(tmp_path_factory)
    out = tmp_path / "stable"
    assert main(["train", "stable", "--data", str(data), "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["model"] == "stable" and len(summary["slip"]) == 3 and summary["rms_m"] > 0
    assert main(["train", "stable", "--data", str(data), "--out", str(out), "--steps", "5"]) == 0
    said = capsys.readouterr()
    assert "model.stable.slip=[" in said.out and "--steps apply to the networks only" in said.err
    settings_ = config_lib.override(Settings(), ["mpc.samples=32", "mpc.horizon=4"])
    with pytest.warns(
        UserWarning, match=r"another scene than this run's: car_model \('planar' on disk, 'wheeled' now\)"
    ):
        mpc = build_mpc(settings_, "stable", model_dir=str(out))  # trained on the planar car's data
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the data's own scene: no warning
        build_mpc(config_lib.override(settings_, ["scene.car_model=planar"]), "stable", model_dir=str(out))
    assert mpc.model.config.slip == pytest.approx(tuple(summary["slip"]))
    assert mpc.model.dt == settings_.mpc.step_dt  # the law is per metre: the controller's own step
    assert (
        main(
            [
                "evaluate",
                "--model",
                str(out),
                "--data",
                str(data),
                "--json",
                "--distances",
                "0.5",
                "--samples",
                "100",
                "--starts",
                "1",
                "--full-min",
            ]
        )
        == 0
    )
    report = json.loads(capsys.readouterr().out)
    assert set(report["models"]) == {"stable-fitted", "stable", "constant_velocity"}
    lstm_dir = tmp_path / "nothing"
    with pytest.raises(ConfigError, match="no such directory"):
        build_mpc(settings_, "stable", model_dir=str(lstm_dir))
