"""Closed loop in MJX: the stable-push MPC pushes the block to the goal; batched runs; commands."""

import dataclasses
import json
import textwrap

import numpy as np
import pytest

from pushjax import config as config_lib
from pushjax import metrics
from pushjax.cli import main
from pushjax.closed_loop import TIME_LIMIT, UNFINISHED, ClosedLoop, Variations, score
from pushjax.config import ConfigError
from pushjax.controllers import build_mpc
from pushjax.models import History
from pushjax.paths import Reference, parse
from pushjax.settings import Settings
from pushjax.sim.env import PushEnv
from pushjax.sim.mocap import MocapConfig

OVERRIDES = ["scene.car_model=planar", "mpc.samples=64", "run.chunk=25"]
SETTINGS = config_lib.override(Settings(), OVERRIDES)
PATH_SPEC = "left-turn:2"
PATH = parse(PATH_SPEC)


@pytest.fixture(scope="module")
def loop():
    env = PushEnv(SETTINGS.scene, SETTINGS.sim)
    return ClosedLoop(env, build_mpc(SETTINGS, "stable"), chunk=SETTINGS.run.chunk)


@pytest.mark.slow
def test_stable_mpc_pushes_the_block_to_the_goal(loop):
    log = loop.run(Reference.from_points(PATH), max_time=20.0)[0]
    m = score(log, PATH)
    assert m["success"] and m["goal_error_m"] <= 0.03 and not m["lost_contact"]
    assert m["pte_m"] < 0.03 and m["dfc_m"] < 0.03
    assert np.all(np.abs(log["command"][:, 1]) <= max(abs(b) for b in loop.mpc.bounds) + 1e-6)
    assert log["steps"] < 1000


@pytest.mark.slow
def test_a_path_that_passes_its_own_goal_is_pushed_to_its_end(loop):
    """A closed circle starts at its goal: it is no success until the block has gone round."""
    t = np.linspace(0.0, 2 * np.pi, 200)
    circle = np.column_stack([0.5 * np.sin(t), 0.5 * (1 - np.cos(t))])
    log = loop.run(Reference.from_points(circle), max_time=1.0)[0]
    assert not log["success"] and log["steps"] >= 50  # pushed on for the whole second
    m = score(log, circle)  # the metric agrees: near the goal, but the circle was not driven
    assert not m["success"] and not m["reached_end"]
    ref = Reference.from_points(circle)
    assert bool(ref.near_end(ref.length - 0.1, 0.03)) and not bool(ref.near_end(0.0, 0.03))


# One batched run varies, per loop, the start offset, both block frictions, the block mass and the
# observation noise; loops 0 and 2 see no noise.
VARIED = Variations(
    offset=[0.02, -0.01, 0.0],
    friction_block_ground=[0.3, 0.8, 0.5],
    friction_block_bumper=[0.8, 0.3, 0.5],
    mass_scale=[2.0, 0.5, 1.0],
    noise_xy=[0.0, 0.004, 0.0],
    noise_yaw=[0.0, 0.02, 0.0],
    seed=[0, 7, 0],
)
VARIED_TIME = 3.0  # s


@pytest.fixture(scope="module")
def varied_batch(loop):
    return loop.run(Reference.from_points(PATH), variations=VARIED, max_time=VARIED_TIME)


@pytest.mark.slow
def test_batched_variations_match_single_loops(loop, varied_batch):
    ref = Reference.from_points(PATH)
    assert len(varied_batch) == VARIED.size == 3
    assert loop._chunk_batch._cache_size() == 1  # six chunks, one trace
    for i, row in enumerate(VARIED.rows()):
        # The reference: MuJoCo compiles the changed scene from scratch; one loop at a time.
        scene = dataclasses.replace(
            SETTINGS.scene,
            friction_block_ground=row["friction_block_ground"],
            friction_block_bumper=row["friction_block_bumper"],
            block_mass=SETTINGS.scene.block_mass * row["mass_scale"],
        )
        model = PushEnv(scene, SETTINGS.sim).mjx_model
        single = loop.run(
            ref,
            offset=row["offset"],
            max_time=VARIED_TIME,
            env_model=model,
            noise_xy=row["noise_xy"],
            noise_yaw=row["noise_yaw"],
            noise_seed=row["seed"],
        )[0]
        got = varied_batch[i]
        assert got["steps"] == single["steps"] == 150
        # float32 programs fused differently under vmap; MPPI's argmin amplifies the rounding a little.
        np.testing.assert_allclose(got["block"], single["block"], atol=2e-3 if row["noise_xy"] == 0 else 5e-3)
        # The noise depends on the loop's seed and the period only: identical draws in both runs.
        np.testing.assert_allclose(got["observed"] - got["block"], single["observed"] - single["block"], atol=1e-5)
    assert varied_batch[1]["slide"][0] < 0 < varied_batch[0]["slide"][0]  # the offsets took effect


@pytest.mark.slow
def test_observation_noise_has_the_given_spread_and_zero_noise_is_exact(varied_batch):
    for i in (0, 2):  # noise 0: the controller observes the true pose bit for bit
        np.testing.assert_array_equal(varied_batch[i]["observed"], varied_batch[i]["block"])
    err = varied_batch[1]["observed"] - varied_batch[1]["block"]
    err[:, 2] = (err[:, 2] + np.pi) % (2 * np.pi) - np.pi
    std = np.array([0.004, 0.004, 0.02])
    np.testing.assert_allclose(err.std(axis=0), std, rtol=0.2)  # 150 draws: sampling error ~6 %
    assert np.all(np.abs(err.mean(axis=0)) < 0.3 * std)


@pytest.mark.slow
def test_zero_noise_batch_equals_the_noiseless_single_loop(loop, varied_batch):
    nominal = loop.run(Reference.from_points(PATH), max_time=VARIED_TIME)[0]  # offset 0, scene's physics
    np.testing.assert_allclose(varied_batch[2]["block"], nominal["block"], atol=2e-3)


# A fresh process with two host devices (started at collection, see tests/conftest.py): the batch of 3
# is padded to 8 and split 4 + 4.
TWO_DEVICES = textwrap.dedent(f"""
    import sys
    import jax, numpy as np
    from pushjax import config as config_lib
    from pushjax.closed_loop import ClosedLoop, Variations
    from pushjax.controllers import build_mpc
    from pushjax.paths import Reference, parse
    from pushjax.settings import Settings
    from pushjax.sim.env import PushEnv
    assert jax.local_device_count() == 2, jax.devices()
    settings = config_lib.override(Settings(), {OVERRIDES!r})
    loop = ClosedLoop(PushEnv(settings.scene, settings.sim), build_mpc(settings, "stable"), chunk=settings.run.chunk)
    logs = loop.run(Reference.from_points(parse({PATH_SPEC!r})), variations=Variations(**{VARIED.__dict__!r}),
                    max_time={VARIED_TIME!r})
    assert loop.last_batch == {{"loops": 3, "padded": 8, "devices": 2}}, loop.last_batch
    arrays = {{f"{{k}}{{i}}": log[k] for i, log in enumerate(logs) for k in ("block", "observed")}}
    np.savez(sys.argv[1] + ".npz", **arrays)
""")
BACKGROUND_RUNS = {"test_two_devices_shard_the_batch_and_give_the_same_loops": (TWO_DEVICES, 2)}


# One batch of 8 loops for the actuator, motion-capture and car-physics checks below (one compiled
# program with actuator and motion-capture state; tests/test_experiments.py's issue-26 grid of 8
# loops runs the same one). Loops 0-2, actuators: ideal, 40 ms of command delay (two control periods),
# a slow servo with motor lag. Loops 3-5, motion capture: 20 ms late (one period), 25 frames/s (one
# frame per two periods), frames lost. Loops 6-7, the car: its mass and tyre friction.
INF = float("inf")
ACTUATED = [
    {},
    {"command_delay": 0.04},
    {"steer_rate": 3.2, "speed_time_constant": 0.1},
]
SEEN = [
    {"observation_delay": 0.02},
    {"observation_rate": 25.0},
    {"drop_probability": 0.999},
]
CAR_PHYSICS = [
    {"car_mass_scale": 1.0, "tyre_friction": 1.0},
    {"car_mass_scale": 4.0, "tyre_friction": 0.4},
]
NEUTRAL = {
    "command_delay": 0.0,
    "steer_rate": INF,
    "speed_time_constant": 0.0,
    "observation_delay": 0.0,
    "observation_rate": INF,
    "drop_probability": 0.0,
    "car_mass_scale": 1.0,
    "tyre_friction": 1.0,
}
TIMED_ROWS = ACTUATED + SEEN + CAR_PHYSICS
TIMED = Variations(**{k: [row.get(k, v) for row in TIMED_ROWS] for k, v in NEUTRAL.items()})
TIMED_TIME = 1.0  # s


@pytest.fixture(scope="module")
def timed_loop(loop):
    """Another loop on the same env and MPC: batches with actuators or motion capture compile programs
    of their own, which ``loop``'s one-program checks must not count."""
    return ClosedLoop(loop.env, loop.mpc, chunk=SETTINGS.run.chunk)


@pytest.fixture(scope="module")
def timed_batch(timed_loop):
    logs = timed_loop.run(Reference.from_points(PATH), variations=TIMED, max_time=TIMED_TIME)
    assert timed_loop.last_batch == {"loops": 8, "padded": 8, "devices": 1}
    assert timed_loop._chunk_batch._cache_size() == 1
    return logs


@pytest.mark.slow
def test_batched_actuator_variations_delay_the_car_exactly(loop, timed_batch):
    ref = Reference.from_points(PATH)
    logs = timed_batch[:3]
    nominal = loop.run(ref, max_time=TIMED_TIME)[0]  # ideal actuators, no actuator state at all
    np.testing.assert_allclose(logs[0]["car"], nominal["car"], atol=2e-3)
    start = np.asarray(loop.env.reset().obs.car)
    # A command sent at t acts from t + 40 ms: the car stands still for the first two periods.
    moved = np.linalg.norm(logs[1]["car"][:, :2] - start[:2], axis=1)
    assert moved[1] < 1e-6 < moved[2]
    np.testing.assert_allclose(logs[1]["command"][:-2], logs[1]["command"][:-2])  # commands are logged as sent
    assert np.linalg.norm(logs[0]["car"][1, :2] - start[:2]) > 1e-4
    final = logs[2]["final_state"].actuator
    assert float(final.steer_rate) == np.float32(3.2) and float(final.speed_tau) == np.float32(0.1)
    assert np.abs(logs[2]["car"] - logs[0]["car"]).max() > 1e-3  # the slow servo and motor took effect


@pytest.mark.slow
def test_the_controller_sees_late_framed_and_lost_poses_exactly(timed_loop, timed_batch):
    logs = timed_batch[3:6]
    start = np.asarray(timed_loop.env.reset().obs.block)
    late, framed, lost = (log["observed"] for log in logs)
    # One period late: each period sees the true pose of the period before.
    np.testing.assert_array_equal(late[1:], logs[0]["block"][:-1])
    np.testing.assert_array_equal(late[0], start)
    # 25 frames/s with periods of 20 ms: frame k is captured after period 2k and held for two periods.
    np.testing.assert_array_equal(framed[1::2], logs[1]["block"][1::2])
    np.testing.assert_array_equal(framed[2::2], logs[1]["block"][1:-1:2])
    np.testing.assert_array_equal(framed[0], start)
    # Nearly every frame lost: the pose of the few that came through is held (mostly the start's).
    assert len({tuple(r) for r in lost}) <= 3 and np.all(lost[:5] == start)
    # Loops with ideal motion capture in the same program observe the true pose bit for bit.
    for log in timed_batch[:3] + timed_batch[6:]:
        np.testing.assert_array_equal(log["observed"], log["block"])


def test_mocap_settings_are_validated(timed_loop):
    loop = timed_loop
    ref = Reference.from_points(PATH)
    with pytest.raises(ValueError, match="whole number of physics steps"):
        loop.run(ref, variations=Variations(observation_delay=[0.003]), max_time=1.0)
    with pytest.raises(ValueError, match="exceeds mocap.max_delay"):
        loop.run(ref, variations=Variations(observation_delay=[0.2]), max_time=1.0)
    with pytest.raises(ValueError, match="below mocap.min_rate"):
        loop.run(ref, variations=Variations(observation_rate=[5.0]), max_time=1.0)
    with pytest.raises(ConfigError, match="whole number of physics steps"):
        ClosedLoop(loop.env, loop.mpc, chunk=25, mocap=MocapConfig(delay=0.005))


@pytest.mark.slow
def test_batched_car_mass_matches_the_rebuilt_scene(timed_loop, timed_batch):
    """The car's mass (and, for the wheeled car, its tyre friction) varies per loop like the block's
    physics: loop i equals a single loop on the scene rebuilt with its values."""
    ref = Reference.from_points(PATH)
    logs = timed_batch[6:]
    for log, row in zip(logs, CAR_PHYSICS):
        scene = dataclasses.replace(
            SETTINGS.scene,
            chassis_mass=SETTINGS.scene.chassis_mass * row["car_mass_scale"],
            wheel_friction=row["tyre_friction"],
        )
        single = timed_loop.run(ref, max_time=TIMED_TIME, env_model=PushEnv(scene, SETTINGS.sim).mjx_model)[0]
        np.testing.assert_allclose(log["car"], single["car"], atol=2e-3)
    assert np.abs(logs[1]["car"] - logs[0]["car"]).max() > 2e-3  # a four times heavier car moves otherwise


def test_actuator_variations_are_validated(timed_loop):
    loop = timed_loop
    ref = Reference.from_points(PATH)
    assert Variations(steer_rate=[float("inf"), 2.0]).size == 2
    with pytest.raises(ValueError, match=r"command_delay\[0\]=-0.01"):
        Variations(command_delay=[-0.01])
    with pytest.raises(ValueError, match="steer_rate"):
        Variations(steer_rate=[0.0])
    with pytest.raises(ValueError, match="whole number of physics steps"):
        loop.run(ref, variations=Variations(command_delay=[0.003]), max_time=1.0)
    with pytest.raises(ValueError, match="exceeds sim.max_command_delay"):
        loop.run(ref, variations=Variations(command_delay=[0.2]), max_time=1.0)


@pytest.mark.slow
def test_two_devices_shard_the_batch_and_give_the_same_loops(loop, varied_batch, background_run):
    returncode, stderr, out = background_run()
    assert returncode == 0, stderr
    two = np.load(f"{out}.npz")
    assert loop.last_batch["devices"] == 1 and loop.last_batch["padded"] == 4
    for i, log in enumerate(varied_batch):
        assert len(two[f"block{i}"]) == len(log["block"])
        np.testing.assert_allclose(two[f"block{i}"], log["block"], atol=2e-3)  # the batch-vs-single tolerance
        np.testing.assert_allclose(two[f"observed{i}"] - two[f"block{i}"], log["observed"] - log["block"], atol=1e-5)


@pytest.mark.slow
def test_a_batch_runs_one_reference_and_time_limit_per_loop(loop, varied_batch):
    """Loops of one batch on different paths with their own time limits equal single loops on them
    (a batch of 2 pads to the 4 loops of ``varied_batch``: the same compiled program)."""
    other = parse("straight:1")
    logs = loop.run([PATH, Reference.from_points(other)], batch_offsets=np.array([0.0, 0.01]), max_time=[1.0, 0.5])
    assert loop._chunk_batch._cache_size() == 1
    singles = [loop.run(PATH, max_time=1.0)[0], loop.run(other, offset=0.01, max_time=0.5)[0]]
    for got, single, steps in zip(logs, singles, (50, 25)):
        assert got["steps"] == single["steps"] == steps and got["finished"] and single["finished"]
        assert not got["success"] and got["lost"] == 0 and got["lost_reason"] == TIME_LIMIT
        np.testing.assert_allclose(got["block"], single["block"], atol=2e-3)
    assert logs[1]["block"][-1, 1] == pytest.approx(0.0, abs=0.03)  # the straight loop went straight


# mpc.control_dt = 5 x sim.control_dt, episodes of 0.2 s (sim.max_steps=100), no landing: one loop
# program serves the two tests below (each closed-loop program compiles for ~20 s on a CPU).
HELD = config_lib.override(SETTINGS, ["mpc.control_dt=0.1", "sim.max_steps=100", "mpc.landing.enabled=false"])


@pytest.fixture(scope="module")
def held():
    return ClosedLoop(PushEnv(HELD.scene, HELD.sim), build_mpc(HELD, "stable"), chunk=SETTINGS.run.chunk)


@pytest.mark.slow
def test_a_loop_that_passes_the_goal_ends_there(held):
    """A goal 30 cm to the side of a 0.4 m push cannot be reached: without landing (which stops
    abreast of it, tests/test_landing.py) the loop ends once the block is past it along the path's
    final heading, not at the time limit; judged every control period, also between MPC calls."""
    from pushjax.closed_loop import OVERSHOT

    side = np.array([[0.0, 0.3], [0.4, 0.3]])
    loop = held
    log = loop.run(side, max_time=6.0)[0]
    assert log["finished"] and not log["success"] and log["lost"] == 0
    assert log["lost_reason"] == OVERSHOT
    tol = loop.tol
    assert log["block"][-1, 0] > 0.4 + tol and log["steps"] < 300  # 6 s at 50 Hz
    assert np.all(log["block"][:-1, 0] - 0.4 <= tol + 0.5 * 0.02 + 1e-3)  # it stopped at the first period past
    assert score(log, side)["lost_reason"] == OVERSHOT


@pytest.mark.slow
def test_a_slower_mpc_holds_each_command_and_loops_outlast_the_episode_limit(loop, held):
    """mpc.control_dt = 5 x sim.control_dt: one MPC call per 5 periods, its command held; the first
    call sees the loop's starting state, so it sends the every-period MPC's command for it. The
    simulator's episodes here last 0.2 s (sim.max_steps=100), and the 1 s loop runs on past them."""
    assert held.hold == 5
    log = held.run(PATH, max_time=1.0)[0]
    u = log["command"]
    assert log["steps"] == 50 and u.shape == (50, 2)
    assert log["lost"] == 0  # ran the full second, five episode limits; no contact loss
    assert held._chunk._cache_size() == 1  # the first chunk and the next share one program
    blocks = u.reshape(10, 5, 2)
    np.testing.assert_array_equal(blocks, np.repeat(blocks[:, :1], 5, axis=1))
    assert np.any(np.abs(np.diff(blocks[:, 0, 1])) > 0)  # it did replan
    every = build_mpc(config_lib.override(SETTINGS, ["mpc.landing.enabled=false"]), "stable")
    assert every.config.control_dt == SETTINGS.sim.control_dt
    start = held.env.reset(0.0)
    first = History.from_arrays(np.asarray(start.obs.block_rel)[None], np.zeros((0, 2)), np.asarray(start.obs.car))
    want, _, _ = every.step(every.init(), first, Reference.from_points(PATH))
    np.testing.assert_allclose(u[0], np.asarray(want), atol=1e-6)
    slow = config_lib.override(SETTINGS, ["mpc.control_dt=0.1", "sim.max_steps=100"])
    with pytest.raises(ValueError, match="whole number of MPC calls"):
        ClosedLoop(loop.env, build_mpc(slow, "stable"), chunk=12)
    with pytest.raises(ConfigError, match="whole multiple"):
        ClosedLoop(loop.env, build_mpc(config_lib.override(SETTINGS, ["mpc.control_dt=0.05"]), "stable"))


@pytest.mark.slow
def test_stop_ends_a_run_early_and_marks_it_unfinished(loop):
    calls = []
    log = loop.run(PATH, max_time=3.0, progress=calls.append, stop=lambda: True)[0]
    assert log["steps"] == SETTINGS.run.chunk and not log["finished"] and calls == [SETTINGS.run.chunk]
    assert log["lost_reason"] == UNFINISHED


def test_per_loop_references_and_limits_are_validated(loop):
    ref = Reference.from_points(PATH)
    with pytest.raises(ValueError, match="2 references given"):
        loop.run([ref, ref])
    with pytest.raises(ValueError, match="2 references given"):
        loop.run([ref, ref], batch_offsets=np.zeros(3))
    with pytest.raises(ValueError, match="one size"):
        loop.run([ref, Reference.from_points(PATH, size=64)], batch_offsets=np.zeros(2))
    with pytest.raises(ValueError, match="one per loop"):
        loop.run(ref, batch_offsets=np.zeros(3), max_time=[1.0, 2.0])
    with pytest.raises(ValueError, match="positive"):
        loop.run(ref, batch_offsets=np.zeros(2), max_time=[1.0, 0.0])
    with pytest.raises(ValueError, match="sequence of them"):
        loop.run("left-turn:2")
    for kwargs, message in (
        ({"offset": float("nan")}, "offset=nan is outside"),
        ({"offset": 5.0}, "offset=5.0"),
        ({"heading": float("inf")}, "heading=inf"),
    ):
        with pytest.raises(ValueError, match=message):  # a single loop is checked like a batch
            loop.run(ref, max_time=0.1, **kwargs)
    # Within Variations' bounds for any bumper, but off this scene's (half of 0.225 m): refused.
    with pytest.raises(ValueError, match=r"offset=0.15 m puts the block off the bumper: it must lie within \+-0.1125"):
        loop.run(ref, offset=0.15, max_time=0.1)
    with pytest.raises(ValueError, match="offset\\[1\\]=-0.12 m puts the block off the bumper"):
        loop.run(ref, variations=Variations(offset=[0.0, -0.12]), max_time=0.1)


def test_variations_are_validated():
    with pytest.raises(ValueError, match="differ in length"):
        Variations(offset=[0.0, 0.01], mass_scale=[1.0])
    with pytest.raises(ValueError, match=r"friction_block_ground\[1\]=-0.2"):
        Variations(friction_block_ground=[0.5, -0.2])
    with pytest.raises(ValueError, match="mass_scale"):
        Variations(mass_scale=[float("nan")])
    with pytest.raises(ValueError, match="noise_xy"):
        Variations(noise_xy=[-0.01])
    with pytest.raises(ValueError, match="seed must hold integers"):
        Variations(seed=[0.5])
    with pytest.raises(ValueError, match="at least one"):
        Variations()
    with pytest.raises(ValueError, match="unknown Variations fields"):
        Variations.from_rows([{"offset": 0.0, "mu": 0.3}])
    grid = Variations.grid(offset=[-0.03, 0.03], mass_scale=[0.5, 1.0, 2.0])
    assert grid.size == 6 and grid.offset == (-0.03, -0.03, -0.03, 0.03, 0.03, 0.03)
    assert Variations.from_rows([{"offset": 0.01}, {"offset": 0.02, "noise_xy": 0.01}]).noise_xy == (0.0, 0.01)


def test_run_rejects_mixed_batch_arguments(loop):
    ref = Reference.from_points(PATH)
    with pytest.raises(ValueError, match="not both"):
        loop.run(ref, batch_offsets=np.zeros(2), variations=Variations(offset=[0.0]))
    with pytest.raises(ValueError, match="single loop"):
        loop.run(ref, variations=Variations(offset=[0.0]), env_model=loop.env.mjx_model)
    with pytest.raises(ValueError, match="noise_xy"):
        loop.run(ref, noise_xy=-1.0)


def test_metrics_against_direct_computation():
    path = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    pts = np.array([[0.5, 0.2], [1.3, 0.5], [2.0, 2.0], [-1.0, 0.0]])
    np.testing.assert_allclose(metrics.distance_to_path(pts, path), [0.2, 0.3, np.hypot(1, 1), 1.0])
    m = metrics.episode_metrics(np.array([[0, 0], [1.0, 0.98]]), np.array([0.01, -0.03]), path, lost=False)
    assert m["success"] and np.isclose(m["dfc_m"], 0.02) and np.isclose(m["goal_error_m"], 0.02)
    assert np.isclose(m["dfc_std_m"], 0.01) and m["pte_m"] == 0.0 and m["pte_std_m"] == 0.0
    off = metrics.episode_metrics(pts[:2], np.zeros(2), path, lost=False)  # 0.2 and 0.3 m off the path
    assert np.isclose(off["pte_m"], 0.25) and np.isclose(off["pte_std_m"], 0.05)
    assert not metrics.episode_metrics(np.array([[1.0, 1.0]]), np.zeros(1), path, lost=True)["success"]
    agg = metrics.aggregate([m, {**m, "success": False, "pte_m": 0.0}])
    assert agg["successes"] == 1 and agg["success_rate"] == 0.5


def test_success_needs_the_path_followed_to_its_end():
    t = np.linspace(0.0, 2 * np.pi, 400)
    circle = np.column_stack([np.sin(t), 1 - np.cos(t)])  # ends where it starts
    staying = np.zeros((50, 2)) + 0.01
    m = metrics.episode_metrics(staying, np.zeros(50), circle, lost=False)
    assert m["goal_error_m"] < 0.03 and not m["reached_end"] and not m["success"]
    rng = np.random.default_rng(0)
    driven = circle[::3] + rng.normal(0, 0.005, (len(circle[::3]), 2))
    m = metrics.episode_metrics(driven, np.zeros(len(driven)), circle, lost=False)
    assert m["reached_end"] and m["success"]
    assert metrics.path_progress(driven[:70], circle) == pytest.approx(70 * 3 * 2 * np.pi / 399, abs=0.05)
    # A hairpin whose end lies 4 cm beside its start: a block that stays at the start has not pushed it.
    hairpin = np.concatenate(
        [
            np.column_stack([np.linspace(0, 1, 50), np.zeros(50)]),
            np.column_stack([np.linspace(1, 0, 50), np.full(50, 0.04)]),
        ]
    )
    assert not metrics.episode_metrics(np.zeros((5, 2)) + [0.0, 0.03], np.zeros(5), hairpin, False)["success"]
    # Sparse logs are credited with the path between their rows (here 1.4 m apart).
    corner = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    assert metrics.episode_metrics(np.array([[0.0, 0.0], [1.0, 0.99]]), np.zeros(2), corner, False)["success"]
    with pytest.raises(ValueError, match="slide must be \\(2,\\)"):
        metrics.episode_metrics(np.zeros((2, 2)), np.zeros(3), corner, False)


@pytest.mark.slow
def test_run_command_writes_metrics_and_plot(tmp_path, capsys, monkeypatch):
    args = ["run", "--controller", "stable", "--path", "straight:1", "--out", str(tmp_path), "--json"]
    for o in OVERRIDES:
        args += ["--set", o]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["success"] and out["controller"] == "stable"
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["pte_m"] == out["pte_m"]
    assert (tmp_path / "push.png").stat().st_size > 5000
    assert main(["run", "--path", "spiral:3", "--out", str(tmp_path)]) == 2
    assert "spiral" in capsys.readouterr().err
    assert main(args[:6] + [str(tmp_path / "metrics.json")] + args[7:]) == 2  # refused before the loop
    assert "is a file" in capsys.readouterr().err
    # With recovery on, a push that never loses the block is one push and no approach. Its plot
    # is drawn and then the disk fills: the run's metrics were saved before the plots.
    from pushjax.cli import run as run_command

    real_plot = run_command.plot_run

    def plot_then_fail(*a, **kw):
        real_plot(*a, **kw)
        raise OSError("No space left on device")

    monkeypatch.setattr(run_command, "plot_run", plot_then_fail)
    assert main(args[:6] + [str(tmp_path / "recover")] + args[7:] + ["--set", "run.recover=2"]) == 2
    assert "No space left" in capsys.readouterr().err
    rec = json.loads((tmp_path / "recover" / "metrics.json").read_text())
    assert rec["success"] and rec["attempts"] == 0 and rec["pushes"] == 1
    assert (tmp_path / "recover" / "push.png").exists() and (tmp_path / "recover" / "log.npz").exists()
    from pushjax.plots import animate_push

    gif = animate_push(
        np.load(tmp_path / "log.npz"), np.array([[0.0, 0.0], [1.0, 0.0]]), tmp_path / "push.gif", frames=8
    )
    from PIL import Image

    with Image.open(gif) as im:
        assert im.n_frames == 8 and im.size[0] > 100


@pytest.mark.slow
def test_run_command_batched_mode_equals_the_python_batch(tmp_path, capsys, loop):
    """`pushjax run --vary ...` runs the full factorial of the levels in one batch (the fields varied
    and the batch size of VARIED, so the fixture's program serves) and writes each loop's metrics,
    their aggregate and one plot."""
    levels = {
        "offset": [0.02, -0.01, 0.0],
        "friction_block_ground": [0.3],
        "friction_block_bumper": [0.8],
        "mass_scale": [2.0],
        "noise_xy": [0.004],
        "noise_yaw": [0.02],
        "seed": [7],
    }
    args = [
        "run",
        "--controller",
        "stable",
        "--path",
        PATH_SPEC,
        "--out",
        str(tmp_path),
        "--json",
        "--set",
        f"run.max_time={VARIED_TIME}",
    ] + [a for o in OVERRIDES for a in ("--set", o)]
    args += [a for k, v in levels.items() for a in ("--vary", f"{k}={','.join(map(str, v))}")]
    assert main(args) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["loops"] == 3 and [r["offset"] for r in result["runs"]] == levels["offset"]
    assert all(r["mass_scale"] == 2.0 and r["seed"] == 7 for r in result["runs"])
    logs = loop.run(Reference.from_points(PATH), variations=Variations.grid(**levels), max_time=VARIED_TIME)
    for got, log in zip(result["runs"], logs):
        want = score(log, PATH)
        assert got["success"] == want["success"] and got["pte_m"] == pytest.approx(want["pte_m"], abs=1e-6)
        assert got["dfc_m"] == pytest.approx(want["dfc_m"], abs=1e-6)
    agg = result["aggregate"]
    assert agg["runs"] == 3 and agg["pte_m"]["mean"] == pytest.approx(np.mean([r["pte_m"] for r in result["runs"]]))
    assert json.loads((tmp_path / "metrics.json").read_text())["plot"] == str(tmp_path / "push.png")
    assert (tmp_path / "push.png").stat().st_size > 5000 and "loop2_block" in np.load(tmp_path / "log.npz")


def test_run_command_batched_mode_refuses_bad_levels_before_any_work(tmp_path, capsys):
    base = ["run", "--path", "straight:1", "--out", str(tmp_path / "out")]
    for vary, message in (
        ("spin=1,2", "FIELD one of offset"),
        ("offset=a,b", "numbers separated by commas"),
        ("offset=", "no values"),
        ("offset=0.5", "offset"),
        ("mass_scale=0", "mass_scale"),
    ):
        assert main(base + ["--vary", vary]) == 2
        assert message in capsys.readouterr().err
    assert main(base + ["--vary", "offset=0", "--vary", "offset=0.01"]) == 2
    assert "given twice" in capsys.readouterr().err
    assert main(base + ["--vary", "offset=0", "--set", "run.recover=1"]) == 2
    assert "run.recover applies to a single run" in capsys.readouterr().err
    assert (
        main(
            base
            + [
                "--vary",
                "seed=" + ",".join(map(str, range(70))),
                "--vary",
                "offset=" + ",".join(str(0.001 * i) for i in range(70)),
            ]
        )
        == 2
    )
    assert "at most 4096" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_learned_controller_without_checkpoint_says_how_to_train(tmp_path):
    with pytest.raises(ConfigError, match="pushjax train gp"):
        build_mpc(SETTINGS, "gp")
    with pytest.raises(ConfigError, match="missing: no such directory.*pushjax train lstm"):
        build_mpc(SETTINGS, "lstm", model_dir=str(tmp_path / "missing"))


def test_hardware_binding_returns_finite_commands():
    from hardware.controllers import Observation, make_controller

    ctrl = make_controller("mpc_stable", {"set": {"mpc.samples": 32}})
    obs = Observation(0.0, (-0.27, 0.05, 0.0), (0.0, 0.05, 0.0), (2.0, 0.5))
    ctrl.reset(obs)
    speed, steer = ctrl(obs)
    assert np.isfinite([speed, steer]).all() and speed > 0.1 and steer > 0.0  # goal is up and to the left
    assert ctrl.status == "push"
    # the push ends, with a stop, at the goal (run.goal_tolerance, 3 cm; landing: once car and block
    # rest there, so the goal pose comes twice), past it, or with the block lost
    ctrl(Observation(0.05, (1.75, 0.49, 0.0), (2.02, 0.5, 0.0), (2.0, 0.5)))
    ends = {
        "goal": ((1.75, 0.49, 0.0), (2.02, 0.5, 0.0)),
        "passed": ((2.0, 0.6, 0.0), (2.3, 0.6, 0.0)),
        "lost": ((0.0, 0.0, 0.0), (0.1, 0.4, 0.0)),
    }
    for status, (car, block) in ends.items():
        assert ctrl(Observation(0.1, car, block, (2.0, 0.5))) == (0.0, 0.0) and ctrl.status == status
    with pytest.raises(ValueError, match="mpc_stable.goal_tolerance"):
        make_controller("mpc_stable", {"goal_tolerance": -1.0})
    # without landing the block entering the tolerance stops the car at once, moving or not
    plain = make_controller("mpc_stable", {"set": {"mpc.samples": 32, "mpc.landing.enabled": False}})
    plain.reset(obs)
    assert plain(Observation(0.1, (1.75, 0.49, 0.0), (2.02, 0.5, 0.0), (2.0, 0.5))) == (0.0, 0.0)
    assert plain.status == "goal"
    with pytest.raises(ConfigError, match="unknown controller params"):
        make_controller("mpc_stable", {"tolerance": 0.1})
    listed = make_controller("mpc_stable", {"set": ["mpc.samples=32"]})  # the CLI's form works too
    assert listed.mpc.config.samples == 32 and listed.mpc.config.command_on_host
    for bad in ("mpc.samples=32", {"mpc.nosuch": 1}, [32]):
        with pytest.raises(ConfigError):
            make_controller("mpc_stable", {"set": bad})


def test_hardware_landing_brakes_inside_the_tolerance_and_ends_at_rest():
    """The onboard MPC with landing: the block arriving at speed is not stopped at once (the MPC
    brakes it onto the goal); at rest inside the tolerance the push ends ``goal``, at rest at the
    path's end outside it ``stopped_off_goal`` (terminal: the loop does not wait for its time limit)."""
    import jax.numpy as jnp

    from hardware.controllers import Observation, PushMonitor, make_controller

    ctrl = make_controller("mpc_stable", {"set": {"mpc.samples": 32}, "path": [[0.0, 0.0], [2.0, 0.0]]})
    goal = (2.0, 0.0)
    ctrl.reset(Observation(0.0, (-0.27, 0.0, 0.0), (0.0, 0.0, 0.0), goal))
    ctrl(Observation(0.0, (-0.27, 0.0, 0.0), (0.0, 0.0, 0.0), goal))
    ctrl.state = ctrl.state.replace(
        progress=jnp.array(float(ctrl.reference.length))
    )  # at the path's end (a new buffer: the step donates its state)
    car, block = (1.71, 0.0, 0.0), (1.98, 0.0, 0.0)  # the block 2 cm short of the goal
    moving = ctrl(Observation(0.02, car, block, goal))  # it moved 1.98 m in 20 ms: not at rest
    assert ctrl.status in ("push", "goal") and (ctrl.status == "goal") == (moving == (0.0, 0.0))
    assert ctrl(Observation(0.04, car, block, goal)) == (0.0, 0.0) and ctrl.status == "goal"
    # the same at rest 10 cm short of the goal: the MPC plans no more speed there, and the push ends
    ctrl.reset(Observation(0.1, (-0.27, 0.0, 0.0), (0.0, 0.0, 0.0), goal))
    ctrl(Observation(0.1, (-0.27, 0.0, 0.0), (0.0, 0.0, 0.0), goal))
    ctrl.state = ctrl.state.replace(progress=jnp.array(float(ctrl.reference.length)))
    short_car, short_block = (1.63, 0.0, 0.0), (1.90, 0.0, 0.0)
    ctrl(Observation(0.12, short_car, short_block, goal))
    assert ctrl(Observation(0.14, short_car, short_block, goal)) == (0.0, 0.0)
    assert ctrl.status == "stopped_off_goal" and ctrl.status in PushMonitor.TERMINAL


def test_shipped_lstm_checkpoint_drives_the_mpc():
    from pushjax.controllers import SHIPPED
    from pushjax.models import History

    assert (SHIPPED["lstm"] / "model.json").exists()
    mpc = build_mpc(config_lib.override(SETTINGS, ["mpc.samples=16"]), "lstm")
    n = mpc.model.history_size
    hist = History.from_arrays(
        np.tile([0.27, 0.0, 0.0], (n, 1)), np.tile([0.5, 0.0], (n - 1, 1)), np.array([-0.27, 0.0, 0.0]), size=n
    )
    u, _, info = mpc.step(mpc.init(), hist, Reference.from_points(parse("straight:2")))
    assert np.isfinite(np.asarray(u)).all() and float(u[0]) > 0.1 and not bool(info.stopped)
    assert np.isfinite(np.asarray(info.predicted_block)).all()
    # Its history rows are 0.02 s apart: a loop recording them every 0.04 s is refused, not run.
    slow = config_lib.override(SETTINGS, ["sim.control_dt=0.04", "mpc.control_dt=0.04"])
    with pytest.raises(ConfigError, match="history rows 0.02 s apart.*sim.control_dt=0.04"):
        ClosedLoop(PushEnv(slow.scene, slow.sim), mpc)


@pytest.mark.parametrize("suffix", [".jsonl", ".csv"])
def test_cycle_logs_of_the_control_loop_are_scored(tmp_path, suffix):
    from pushjax.cyclelog import CycleLog

    path = tmp_path / f"loop{suffix}"
    log = CycleLog(path)
    for k in range(11):  # the car pushes the block 1 m along x with the block 1 cm left of centre
        x = 0.1 * k
        log.write(
            {
                "t": 0.02 * k,
                "cycle": k,
                "car_x": x - 0.27,
                "car_y": 0.0,
                "car_theta": 0.0,
                "block_x": x,
                "block_y": 0.01,
                "block_theta": 0.0,
                "goal_x": 1.0,
                "goal_y": 0.0,
                "pose_age": 0.001,
                "speed": 0.5,
                "steer": 0.0,
                "cycle_time": 0.004,
                "lateness": 0.0,
                "overrun": k == 3,
                "status": "goal" if k == 10 else "push",
            }
        )
    log.write({"t": 0.3, "cycle": 11, "status": "no_pose"})
    log.close()
    m = metrics.score_cycle_log(path, reference=np.array([[0.0, 0.0], [1.0, 0.0]]))
    assert m["success"] and np.isclose(m["dfc_m"], 0.01) and np.isclose(m["pte_m"], 0.01)
    assert m["cycles"] == 12 and m["overruns"] == 1 and np.isclose(m["cycle_ms_p50"], 4.0)


@pytest.mark.slow
def test_streamed_lstm_history_runs_in_the_scan_and_starts_like_the_windowed_mpc(loop, tmp_path):
    """A closed loop whose LSTM MPC carries its state between periods: ClosedLoop.init primes the
    carry, so the periods' scan keeps one carry structure (else it would refuse to trace), and the
    first command is the windowed MPC's (later periods are compared in tests/test_mpc_models.py)."""
    import jax

    from pushjax.models import History, checkpoint
    from pushjax.models.factory import build
    from pushjax.models.lstm import LSTMConfig

    model = build(
        "lstm",
        LSTMConfig(hidden=8, history=30, pose_features=(8,), control_features=(8,), head_features=(8,)),
        dt=SETTINGS.sim.control_dt,
    )
    checkpoint.save(tmp_path / "lstm", model, model.init_params(jax.random.PRNGKey(5)))
    mpcs = {}
    for stream in ("false", "true"):
        s = config_lib.override(SETTINGS, ["mpc.samples=16", "run.chunk=10", f"mpc.stream_history={stream}"])
        mpcs[stream] = build_mpc(s, "lstm", model_dir=str(tmp_path / "lstm"))
    assert mpcs["true"].streaming and not mpcs["false"].streaming
    streamed = ClosedLoop(loop.env, mpcs["true"], chunk=10)
    ref = Reference.from_points(PATH)
    log = streamed.run(ref, max_time=0.4)[0]
    assert log["steps"] == 20 and np.isfinite(log["command"]).all()
    start = loop.env.reset(0.0)
    first = History.from_arrays(
        np.asarray(start.obs.block_rel)[None], np.zeros((0, 2)), np.asarray(start.obs.car), size=model.history_size
    )
    u, _, _ = mpcs["false"].step(mpcs["false"].init(), first, ref)
    np.testing.assert_allclose(log["command"][0], np.asarray(u), atol=1e-5)
