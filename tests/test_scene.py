"""The MJCF scene: loads in CPU MuJoCo, carries every parameter, refuses bad input."""

import math

import mujoco
import numpy as np
import pytest

from pushjax.cli import main
from pushjax.config import ConfigError
from pushjax.sim.scene import UNIFORM_SQUARE_C, PhysicsConfig, SceneConfig, build_mjcf, preset


def load(cfg):
    return mujoco.MjModel.from_xml_string(build_mjcf(cfg))


@pytest.mark.parametrize(
    "cfg",
    [
        SceneConfig(),
        preset("original"),
        SceneConfig(car_model="planar"),
        SceneConfig(block_support="box", block_joints="free"),
        SceneConfig(feet_count=4, feet_circle_radius=0.03),
        SceneConfig(physics=PhysicsConfig(integrator="euler", solver="cg")),
    ],
)
def test_scene_loads_and_steps_in_cpu_mujoco(cfg):
    m = load(cfg)
    assert m.opt.integrator == getattr(mujoco.mjtIntegrator, f"mjINT_{cfg.physics.integrator.upper()}")
    d = mujoco.MjData(m)
    for _ in range(50):
        mujoco.mj_step(m, d)
    assert np.all(np.isfinite(d.qpos))


def test_geometry_and_masses_follow_the_config():
    cfg = SceneConfig()
    m = load(cfg)
    assert math.isclose(m.body("block").mass[0], 0.5)
    assert math.isclose(m.body_subtreemass[m.body("car").id], 3.54 + 0.05 + 4 * 0.08 + 2 * 0.02, rel_tol=1e-6)
    size = m.geom("block").size
    np.testing.assert_allclose(size, [0.05] * 3)
    np.testing.assert_allclose(m.geom("bumper").size[1] * 2, 0.225)
    # Wheel placement: wheelbase and track of the real car.
    fl = m.body("front_left_steer").pos
    rl = m.body("rear_left").pos
    fr = m.body("front_right_steer").pos
    np.testing.assert_allclose(fl[0] - rl[0], 0.2965, atol=1e-9)
    np.testing.assert_allclose(fl[1] - fr[1], 0.23, atol=1e-9)
    np.testing.assert_allclose(m.geom("rear_left").size[0], 0.0488)
    # The inner wheel of the Ackermann pair reaches the angle needed at the 0.38 rad bicycle limit.
    assert m.jnt_range[m.joint("front_left_steer").id][1] > 0.38


def test_friction_is_set_per_pair():
    cfg = SceneConfig(friction_block_ground=0.3, friction_block_bumper=0.7)
    m = load(cfg)
    names = lambda i: {
        mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, m.pair_geom1[i]),
        mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, m.pair_geom2[i]),
    }
    bumper = [i for i in range(m.npair) if names(i) == {"block", "bumper"}]
    ground = [i for i in range(m.npair) if "floor" in names(i) and any("block" in n for n in names(i))]
    assert len(bumper) == 1 and len(ground) == cfg.feet_count
    np.testing.assert_allclose(m.pair_friction[bumper[0], :2], [0.7, 0.7])
    np.testing.assert_allclose(m.pair_friction[ground, 0], 0.3)
    # No geom collides outside the listed pairs, so MuJoCo's max-of-two mixing never applies.
    assert not np.any(m.geom_contype) and not np.any(m.geom_conaffinity)


def test_feet_sit_on_the_uniform_pressure_circle():
    m = load(SceneConfig())
    feet = [m.geom(f"block_foot{i}").pos for i in range(8)]
    r = np.linalg.norm(np.array(feet)[:, :2], axis=1)
    np.testing.assert_allclose(r, UNIFORM_SQUARE_C * 0.1, rtol=1e-5)
    np.testing.assert_allclose(UNIFORM_SQUARE_C * 0.1, 0.0382598, atol=1e-7)


def test_original_preset():
    cfg = preset("original")
    assert cfg.block_side == 0.2 and cfg.friction_block_ground == 1.0 and cfg.friction_block_bumper == 1.0
    with pytest.raises(ConfigError, match="preset"):
        preset("nope")


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(friction_block_ground=-0.1), "friction_block_ground"),
        (dict(block_side=0.3), "block_side"),
        (dict(block_support="sand"), "block_support"),
        (dict(feet_circle_radius=0.08), "feet_circle_radius"),
        (dict(chassis_size=(0.4, -0.1, 0.05)), "chassis_size"),
        (dict(block_mass=float("nan")), "block_mass"),
    ],
)
def test_bad_scene_input_names_the_field(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        SceneConfig(**kwargs)


def test_scene_command_writes_loadable_mjcf(tmp_path, capsys):
    out = tmp_path / "scene.xml"
    assert main(["scene", "--preset", "original", "--out", str(out), "--set", "scene.block_mass=1.2"]) == 0
    m = mujoco.MjModel.from_xml_path(str(out))
    assert math.isclose(m.body("block").mass[0], 1.2)
    np.testing.assert_allclose(m.geom("block").size, [0.1] * 3)
    # A value given on top of the preset stands even where it equals the thesis default.
    assert (
        main(
            [
                "scene",
                "--preset",
                "original",
                "--out",
                str(out),
                "--set",
                "scene.block_side=0.1",
                "--set",
                "scene.block_support=feet",
            ]
        )
        == 0
    )
    m = mujoco.MjModel.from_xml_path(str(out))
    np.testing.assert_allclose(m.geom("block").size, [0.05] * 3)
    assert m.geom("block_foot0").type == mujoco.mjtGeom.mjGEOM_SPHERE
    with pytest.raises(SystemExit):
        main(["scene", "--preset", "bogus"])
