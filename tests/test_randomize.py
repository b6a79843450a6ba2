"""Domain randomization of generated data: per-trajectory physics and timing drawn from
``data.randomize``'s ranges, simulated per row, recorded in the shards, resumable."""

import dataclasses
import json

import numpy as np
import pytest

from pushjax import config as config_lib
from pushjax import data as data_lib
from pushjax import registry
from pushjax.cli import main
from pushjax.config import ConfigError
from pushjax.settings import Settings
from pushjax.sim import generate as gen
from pushjax.sim.env import PushEnv
from pushjax.sim.physics import PHYSICS, RANDOMIZED, RandomizeConfig, physics_defaults, varied_scene
from pushjax.sim.policies import DataConfig, episode_specs

# Planar car, 0.8 s episodes (40 controls), 3 trajectories in shards of 2: small enough for a 2-core CPU.
# The scene, sim, chunk and batch of tests/test_generate.py's dataset, so its compiled program serves
# the unrandomized runs here.
MAX_STEPS = 400
OVERRIDES = [
    "scene.car_model=planar",
    f"sim.max_steps={MAX_STEPS}",
    "data.trajectories=3",
    "data.shard_size=2",
    "data.chunk_steps=20",
]
RANGES = {
    "friction_block_ground": [0.3, 0.9],
    "friction_block_bumper": [0.3, 0.8],
    "mass_scale": [0.5, 2],
    "car_mass_scale": [0.5, 2],
    "tyre_friction": [0.5, 1.5],
    "command_delay": [0.0, 0.04],
    "steer_rate": [2.0, 6.0],
    "speed_time_constant": [0.0, 0.1],
}
RANDOM_SETS = [f"data.randomize.{k}={json.dumps(v)}" for k, v in RANGES.items()]
PLAIN = config_lib.override(Settings(), OVERRIDES)
RANDOM = config_lib.override(Settings(), OVERRIDES + RANDOM_SETS)
DT = PLAIN.scene.physics.timestep


@pytest.fixture(scope="module")
def randomized(tmp_path_factory):
    out = tmp_path_factory.mktemp("rnd") / "data"
    gen.generate(out, RANDOM, progress=False)
    return out, data_lib.load(out)


def test_draws_lie_in_their_ranges_are_reproducible_and_differ_between_trajectories():
    cfg = RANDOM.data
    spec = episode_specs(cfg, np.arange(200), MAX_STEPS, DT)
    assert sorted(spec.physics) == sorted(RANDOMIZED)
    for name, (lo, hi) in RANGES.items():
        v = spec.physics[name]
        assert v.shape == (200,) and v.min() >= lo and v.max() <= hi
        assert len(np.unique(v)) > (4 if name == "command_delay" else 190)  # a delay takes one of 21 steps
    steps = spec.physics["command_delay"] / DT
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-9)  # whole physics steps
    assert set(np.round(steps).astype(int)) == set(range(21))  # 0 .. 40 ms, every step drawn
    again = episode_specs(cfg, np.array([17, 3]), MAX_STEPS, DT)  # by seed and index, not by batch
    for name in RANGES:
        np.testing.assert_array_equal(again.physics[name], spec.physics[name][[17, 3]])
    other_seed = episode_specs(dataclasses.replace(cfg, seed=1), np.arange(200), MAX_STEPS, DT)
    assert not np.array_equal(other_seed.physics["mass_scale"], spec.physics["mass_scale"])
    # The controls and starts are those of the unrandomized data, and one range's draws do not depend on the others'.
    plain = episode_specs(PLAIN.data, np.arange(200), MAX_STEPS, DT)
    assert plain.physics == {}
    for field in ("policy", "heading", "offset", "yaw_offset", "segments"):
        np.testing.assert_array_equal(getattr(plain, field), getattr(spec, field))
    alone = dataclasses.replace(cfg, randomize=RandomizeConfig(mass_scale=(0.5, 2.0)))
    np.testing.assert_array_equal(
        episode_specs(alone, np.arange(200), MAX_STEPS, DT).physics["mass_scale"], spec.physics["mass_scale"]
    )


def test_ranges_are_validated():
    for sets, message in (
        (["data.randomize.mass_scale=[2,0.5]"], "exceeds hi"),
        (["data.randomize.mass_scale=[0,0.5]"], "outside (0.0, 100.0]"),
        (["data.randomize.friction_block_bumper=[0.3]"], "wrong type"),
        (["data.randomize.command_delay=[0,0.2]"], "sim.max_command_delay=0.1"),
        (["data.randomize.command_delay=[0.001,0.0015]"], "no whole number of physics steps"),
        (["data.randomize.car_mass_scale=[0.5,50]"], "chassis_mass"),
    ):
        with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace("[", r"\[")):
            config_lib.override(Settings(), sets)
    ok = config_lib.override(Settings(), ["sim.max_command_delay=0.2", "data.randomize.command_delay=[0,0.2]"])
    assert ok.data.randomize.command_delay == (0.0, 0.2)
    assert DataConfig().randomize == RandomizeConfig() and not RandomizeConfig().given


def test_randomized_shards_round_trip_their_drawn_parameters(randomized):
    out, ds = randomized
    spec = episode_specs(RANDOM.data, np.arange(3), MAX_STEPS, DT)
    assert [t.index for t in ds.trajectories] == [0, 1, 2]
    for t in ds.trajectories:
        assert t.physics == {name: float(spec.physics[name][t.index]) for name in RANDOMIZED}
    with np.load(out / "shard-00000.npz") as z:
        assert {f"physics_{n}" for n in RANDOMIZED} <= set(z.files)
        assert z["physics_mass_scale"].dtype == np.float64 and z["physics_mass_scale"].shape == (2,)
    # Each trajectory simulated its own physics: the block paths differ beyond the batch's rounding.
    a, b = ds.trajectories[0], ds.trajectories[1]
    n = min(len(a.block_pose), len(b.block_pose))
    assert not np.allclose(a.block_rel[:n], b.block_rel[:n], atol=2e-3)


def test_a_randomized_trajectory_equals_its_episode_alone_on_the_rebuilt_scene(randomized):
    _, ds = randomized
    got = ds.trajectories[1]  # row 1 of the first shard's batch
    v = got.physics
    scene = varied_scene(PLAIN.scene, *(v[n] for n in PHYSICS))
    sim = dataclasses.replace(
        PLAIN.sim,
        command_delay=v["command_delay"],
        steer_rate=v["steer_rate"],
        speed_time_constant=v["speed_time_constant"],
    )
    runner = gen.BatchRunner(PushEnv(scene, sim), PLAIN.data.redraw_every, PLAIN.data.chunk_steps)
    assert runner.env.actuated  # the sim's own (drawn) actuators on every row
    alone = runner.run(episode_specs(PLAIN.data, [1], MAX_STEPS, DT))[0]
    assert "physics" not in alone and alone["length"] == len(got.control)
    # The same batch size (one row) through the randomized path: the same numbers (measured: equal bits;
    # in batches of two they differ by float32 rounding, as below).
    ours = gen.cached_runner(RANDOM.scene, RANDOM.sim, RANDOM.data.redraw_every, RANDOM.data.chunk_steps)
    one = ours.run(episode_specs(RANDOM.data, [1], MAX_STEPS, DT), batch=1)[0]
    assert one["physics"] == v
    for key in ("car_pose", "block_pose", "control"):
        np.testing.assert_allclose(one[key], alone[key], atol=1e-6)
    # The shard's row, simulated in a batch of two: float32 rounding of another batch size, which
    # contacts amplify (mm in position, a few mrad in yaw; see tests/test_generate.py).
    np.testing.assert_array_equal(alone["control"], got.control)
    np.testing.assert_allclose(alone["car_pose"], got.car_pose, atol=2e-3)
    np.testing.assert_allclose(alone["block_pose"][:, :2], got.block_pose[:, :2], atol=2e-3)
    np.testing.assert_allclose(alone["block_pose"][:, 2], got.block_pose[:, 2], atol=1e-2)


def test_resume_keeps_the_ranges_and_refuses_others(randomized, tmp_path):
    out, ds = randomized
    summary = gen.generate(out, RANDOM, progress=False)  # the same ranges: complete, nothing to do
    assert summary["complete"] and summary["shards_written"] == 0
    other = config_lib.override(RANDOM, ["data.randomize.mass_scale=[0.5,3]"])
    with pytest.raises(data_lib.DatasetError, match="another config.*randomize"):
        gen.prepare_output(out, other)
    assert gen.config_hash(other) != gen.config_hash(RANDOM) != gen.config_hash(PLAIN)


def test_default_settings_take_todays_path_and_write_todays_shards(tmp_path, monkeypatch):
    runner = gen.cached_runner(PLAIN.scene, PLAIN.sim, PLAIN.data.redraw_every, PLAIN.data.chunk_steps)

    def refuse(*args):
        raise AssertionError("an unrandomized dataset took the randomized path")

    monkeypatch.setattr(runner, "_chunk_varied", refuse)
    monkeypatch.setattr(runner, "_actuators", refuse)
    out = tmp_path / "plain"
    gen.generate(out, PLAIN, progress=False)
    ds = data_lib.load(out)
    assert all(t.physics is None for t in ds.trajectories)
    with np.load(out / "shard-00000.npz") as z:
        assert not [f for f in z.files if f.startswith("physics_")]
    # The shard is the schema of before: exactly the old columns, packed from the old run's dicts.
    spec = episode_specs(PLAIN.data, np.arange(2), MAX_STEPS, DT)
    assert spec.physics == {}
    assert (out / "shard-00000.npz").read_bytes() == data_lib.pack_shard(runner.run(spec, batch=2))
    # The config hash is that of the settings without the randomize section (a dataset of an older
    # pushjax keeps its hash and resumes).
    record = gen._config_record(PLAIN)
    assert record["data"]["randomize"] == {n: None for n in RANDOMIZED}
    del record["data"]["randomize"]
    old = {**record, "data": {k: v for k, v in record["data"].items() if k != "chunk_steps"}}
    assert gen.config_hash(PLAIN) == __import__("hashlib").sha256(json.dumps(old, sort_keys=True).encode()).hexdigest()
    assert physics_defaults(PLAIN.scene) == (0.5, 0.5, 1.0, 1.0, 1.0)


def test_generate_command_with_randomized_mass(tmp_path, capsys, randomized):
    out = tmp_path / "cli"
    args = ["generate", "--out", str(out), "--seed", "0", "--json", "--quiet"]
    for o in OVERRIDES + RANDOM_SETS:  # mass_scale=[0.5, 2] among them
        args += ["--set", o]
    assert "data.randomize.mass_scale=[0.5, 2]" in args
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["trajectories"] == 3 and summary["complete"]
    ds = data_lib.load(out)
    assert ds.manifest["config"]["data"]["randomize"]["mass_scale"] == [0.5, 2.0]
    for a, b in zip(ds.trajectories, randomized[1].trajectories):  # the Python run's data, bit for bit
        assert a.physics == b.physics
        np.testing.assert_array_equal(a.block_pose, b.block_pose)
    assert main(["generate", "--out", str(tmp_path / "bad"), "--set", "data.randomize.mass_scale=[2,1]"]) == 2
    assert "mass_scale" in capsys.readouterr().err


def test_randomized_slip_compares_the_fits_on_held_out_physics(randomized, tmp_path):
    """experiments.randomized_slip on the randomized shards: the three laws, a report per friction bin,
    the randomized fit saved as a stable model that the MPC builder loads."""
    from experiments import randomized_slip
    from pushjax.controllers import build_mpc

    out, ds = randomized
    if not ds.split("test") or not ds.split("train"):
        pytest.skip("the fixture's split holds no held-out trajectory")
    assert randomized_slip.main(["--data", str(out), "--out", str(tmp_path), "--save", str(tmp_path / "m")]) == 0
    payload = json.loads((tmp_path / "slip.json").read_text())
    assert [r["model"] for r in payload["rows"]] == ["glued", "nominal law", "randomized law"]
    assert len(payload["fits"]["randomized law"]) == 9 and all(
        np.isfinite(r["period rms (mm)"]) for r in payload["rows"]
    )
    settings = config_lib.override(PLAIN, [f"run.model_dir={tmp_path / 'm'}", "mpc.samples=16"])
    mpc = build_mpc(settings, "stable")
    assert tuple(mpc.model.config.slip_bumper) == tuple(payload["fits"]["randomized law"][3:6])


def test_randomized_models_bins_the_held_out_errors_by_the_drawn_physics(randomized, tmp_path):
    """experiments.randomized_models: its overall rows equal pushjax.models.evaluate's on the same plan,
    every bin holds the rollouts of its trajectories (n adds up), and bad arguments name the option."""
    from experiments import randomized_models as rm
    from pushjax.models import evaluate, factory

    out, ds = randomized
    test = ds.split("test") or ds.split("train")  # the fixture may hold out none: then judge the train split
    args = rm.build_parser().parse_args(["--data", f"x={out}", "--baselines", "--samples", "40", "--starts", "2"])
    models = {"stable": (factory.build("stable", dt=test[0].dt), None)}
    res = rm.evaluate_set(models, test, args)
    plan = evaluate.make_plan(test, (0.5, 4.0), 40, 2, 0)
    ref = evaluate.evaluate(models["stable"][0], None, test, plan)
    got = res["overall"]["stable"]
    assert got["single_cm"] == pytest.approx(ref["single_step_cm"], rel=1e-6)
    for g in ("0.5", "4+"):
        m = ref["multi_step"][g]
        assert got[f"{g}m_n"] == m["n"]
        assert got[f"{g}m_cm"] == (None if m["n"] == 0 else pytest.approx(m["mean_cm"], rel=1e-6))
    assert sorted(res["bins"]) == sorted(rm.BINS)  # the fixture draws all three
    for bins in res["bins"].values():
        assert sum(b["trajectories"] for b in bins.values()) == len(test)
        assert sum(b["stable"]["0.5m_n"] for b in bins.values()) == got["0.5m_n"]
    assert rm.bin_label((0.3, 0.45, 0.65, 0.8), 0.2) == "0.3-0.45" and rm.bin_label((0.3, 0.45, 0.8), 0.9) == "0.45-0.8"
    assert rm.main(["--data", f"x={out}", "--baselines", "--samples", "40", "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "randomized_models.json").read_text())
    assert sorted(report["sets"]["x"]["overall"]) == sorted(registry.BASELINES)
    assert "by friction_block_bumper" in (tmp_path / "randomized_models.md").read_text()
    with pytest.raises(SystemExit, match="NAME=PATH"):
        rm.main(["--data", str(out), "--baselines"])
    with pytest.raises(SystemExit, match="nothing to evaluate"):
        rm.main(["--data", f"x={out}"])
