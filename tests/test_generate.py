"""Dataset generation: policies, schema, atomic and resumable writes, refusal of bad output dirs,
and the same data on one device and on four."""

import json
import os
import shutil
import stat
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from pushjax import config as config_lib
from pushjax import data as data_lib
from pushjax.cli import main
from pushjax.settings import Settings
from pushjax.sim import generate as gen
from pushjax.sim.policies import DataConfig, episode_specs, halton

# Planar car, 0.8 s episodes (40 controls), 5 trajectories in shards of 2: small enough for a 2-core CPU.
OVERRIDES = [
    "scene.car_model=planar",
    "sim.max_steps=400",
    "data.trajectories=5",
    "data.shard_size=2",
    "data.chunk_steps=20",
]
SETTINGS = config_lib.override(Settings(), OVERRIDES)


def arrays(ds):
    return [np.concatenate([t.car_pose.ravel(), t.block_pose.ravel(), t.control.ravel()]) for t in ds.trajectories]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "data"
    summary = gen.generate(out, SETTINGS, progress=False)
    return out, summary, data_lib.load(out)


def test_halton_matches_radical_inverse():
    np.testing.assert_allclose(halton(np.arange(1, 9)), [0.5, 0.25, 0.75, 0.125, 0.625, 0.375, 0.875, 0.0625])
    np.testing.assert_allclose(halton(np.arange(1, 5), 3), [1 / 3, 2 / 3, 1 / 9, 4 / 9])


def test_episode_specs_follow_the_thesis_policies():
    cfg = DataConfig(trajectories=300)
    spec = episode_specs(cfg, np.arange(300), max_steps=10000)
    assert spec.segments.shape == (300, 50, 2)  # redrawn every 200 of 10000 physics steps
    straight, curved, rnd = (spec.policy == k for k in range(3))
    assert straight.sum() > 60 and curved.sum() > 60 and rnd.sum() > 60
    assert np.all(spec.segments[straight][..., 1] == 0)
    assert np.all(np.ptp(spec.segments[curved], axis=1) == 0)  # constant speed and steer
    assert np.all(np.ptp(spec.segments[rnd][..., 0], axis=1) > 0)
    assert spec.segments[..., 0].min() >= 0.3 and spec.segments[..., 0].max() <= 1.0
    assert spec.segments[..., 1].min() >= -0.3 and spec.segments[..., 1].max() <= 0.3
    # A trajectory depends only on the seed and its index, not on the batch it is drawn in.
    again = episode_specs(cfg, np.array([17, 3]), max_steps=10000)
    np.testing.assert_array_equal(again.segments, spec.segments[[17, 3]])
    # Halton headings cover the circle evenly.
    hist, _ = np.histogram(spec.heading, bins=8, range=(-np.pi, np.pi))
    assert hist.min() >= 300 // 8 - 2


def test_dataset_schema_and_contents(dataset):
    out, summary, ds = dataset
    assert summary["complete"] and summary["trajectories"] == 5 and summary["shards"] == 3
    assert summary["train"] == 4 and summary["test"] == 1
    assert sorted(ds.manifest["split"]["train"] + ds.manifest["split"]["test"]) == list(range(5))
    assert ds.manifest["schema_version"] == data_lib.SCHEMA_VERSION and ds.manifest["dt"] == 0.02
    assert ds.manifest["config"]["scene"]["car_model"] == "planar"
    assert "mujoco" in ds.manifest["packages"]
    spec = episode_specs(SETTINGS.data, np.arange(5), 400)
    for t in ds.trajectories:
        assert t.car_pose.shape == (len(t.control) + 1, 3) and t.block_pose.shape == t.car_pose.shape
        assert 1 <= len(t.control) <= 40  # 400 physics steps = 40 controls
        np.testing.assert_allclose(t.block_pose[0, :2], 0.0, atol=1e-6)  # the block starts at the origin
        assert t.policy == spec.policy[t.index]
        # The applied controls are the policy's (speed redrawn every 200 physics steps = 10 controls).
        seg = spec.segments[t.index][np.arange(len(t.control)) * 10 // 200]
        np.testing.assert_allclose(t.control, seg, atol=1e-6)
        if t.lost == 0:
            assert len(t.control) == 40
        # The car drives the block forward: it ends ahead of where it started, in the car's frame.
        assert t.block_rel[-1, 0] > 0.2 and t.path_length > 0.05
    assert len(ds.split("train")) == 4 and len(ds.split("test")) == 1
    # Shards of 2, 2 and 1: the short last shard is padded, so one chunk program serves all three, and
    # a later run with these settings (as in the tests below) reuses the traced runner.
    runner = gen.cached_runner(SETTINGS.scene, SETTINGS.sim, SETTINGS.data.redraw_every, SETTINGS.data.chunk_steps)
    assert runner._chunk._cache_size() == 1


def test_killed_run_leaves_whole_shards_and_resumes(tmp_path, dataset, monkeypatch):
    out = tmp_path / "data"
    real = data_lib.atomic_write_bytes
    calls = {"n": 0}

    def dying(path, payload):
        if path.name.startswith("shard-") and calls["n"] == 1:  # die while writing the 2nd shard
            with open(path.parent / f".{path.name}.partial.tmp", "wb") as f:
                f.write(payload[: len(payload) // 2])
            raise KeyboardInterrupt
        if path.name.startswith("shard-"):
            calls["n"] += 1
        real(path, payload)

    monkeypatch.setattr(data_lib, "atomic_write_bytes", dying)
    with pytest.raises(KeyboardInterrupt):
        gen.generate(out, SETTINGS, progress=False)
    monkeypatch.setattr(data_lib, "atomic_write_bytes", real)
    partial = data_lib.load(out)  # what is on disk is a valid, incomplete dataset
    assert not partial.manifest["complete"] and len(partial.trajectories) == 2
    from pushjax.train import train

    with pytest.warns(UserWarning, match="incomplete dataset"):  # usable, but said
        train("stable", out, tmp_path / "fit", SETTINGS, progress=False)
    assert sorted(p.name for p in out.glob("shard-*")) == ["shard-00000.npz"]
    (out / "shard-00001.json").write_text("{}")  # a stray sidecar, not a shard record: made again

    summary = gen.generate(out, SETTINGS, progress=False)
    assert summary["shards_written"] == 2 and summary["complete"]
    assert not list(out.glob(".*.tmp"))
    resumed = data_lib.load(out)
    for a, b in zip(arrays(resumed), arrays(dataset[2])):
        np.testing.assert_array_equal(a, b)
    # Running again on a complete dataset writes nothing.
    assert gen.generate(out, SETTINGS, progress=False)["shards_written"] == 0
    umask = os.umask(0o022)
    os.umask(umask)
    for name in ("manifest.json", "shard-00000.npz"):  # atomic writes get the mode open() would give
        assert stat.S_IMODE((out / name).stat().st_mode) == 0o666 & ~umask, name


def test_refuses_other_config_schema_and_foreign_dirs(dataset, tmp_path):
    out = dataset[0]
    before = {p.name: data_lib.sha256(p) for p in out.iterdir()}
    other = config_lib.override(SETTINGS, ["data.seed=1"])
    with pytest.raises(data_lib.DatasetError, match="data.seed"):
        gen.generate(out, other, progress=False)
    assert {p.name: data_lib.sha256(p) for p in out.iterdir()} == before

    old = tmp_path / "old"
    old.mkdir()
    (old / "manifest.json").write_text(json.dumps({"schema_version": 99}))
    with pytest.raises(data_lib.DatasetError, match="schema_version 99"):
        gen.generate(old, SETTINGS, progress=False)

    unnumbered = tmp_path / "unnumbered"  # a manifest whose shard records are not generate's
    shutil.copytree(out, unnumbered)
    manifest = json.loads((unnumbered / "manifest.json").read_text())
    for rec in manifest["shards"]:
        del rec["shard"]
    (unnumbered / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(data_lib.DatasetError, match=r"shards\[0\] is not a shard record"):
        gen.generate(unnumbered, SETTINGS, progress=False)

    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(data_lib.DatasetError, match="not a pushjax dataset"):
        gen.generate(foreign, SETTINGS, progress=False)
    assert (foreign / "notes.txt").read_text() == "mine"


def test_resume_may_change_pacing_and_warns_of_other_versions(dataset, tmp_path):
    """data.chunk_steps only paces the device calls, so a resume may change it; a manifest started
    under other package versions is continued with a warning, and each shard records its own."""
    out = _tampered(dataset, tmp_path, "versions", lambda m: {**m, "packages": {**m["packages"], "mujoco": "3.1.0"}})
    faster = config_lib.override(SETTINGS, ["data.chunk_steps=7"])
    with pytest.warns(UserWarning, match="mujoco"):
        manifest = gen.prepare_output(out, faster)
    assert manifest["config"]["data"]["chunk_steps"] == 7
    assert all(
        rec["packages"]["mujoco"] == data_lib.package_versions()["mujoco"]
        and rec["config_sha256"] == gen.config_hash(faster)
        for rec in manifest["shards"]
    )
    assert (
        gen.config_hash(faster)
        == gen.config_hash(SETTINGS)
        != gen.config_hash(config_lib.override(SETTINGS, ["scene.block_mass=0.3"]))
    )


def test_damaged_shard_is_detected(dataset, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(dataset[0], copy)
    shard = copy / "shard-00001.npz"
    shard.write_bytes(shard.read_bytes()[:100])
    with pytest.raises(data_lib.DatasetError, match="shard-00001"):
        data_lib.load(copy)
    with pytest.raises(data_lib.DatasetError, match="cannot be read"):
        data_lib.unpack_shard(shard, 0.02)


def _tampered(dataset, tmp_path, name, edit):
    """A copy of the dataset with its manifest edited by ``edit(manifest) -> manifest``."""
    copy = tmp_path / name
    shutil.copytree(dataset[0], copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    (copy / "manifest.json").write_text(json.dumps(edit(manifest)))
    return copy


def _with(key, value):
    return lambda m: {**m, key: value}


def _shards(edit):
    return lambda m: {**m, "shards": edit(m["shards"])}


@pytest.mark.parametrize(
    "name, edit, message",
    [
        ("list", lambda m: [], "JSON object"),
        ("no-dt", lambda m: {k: v for k, v in m.items() if k != "dt"}, "dt=None"),
        ("nan-dt", _with("dt", float("nan")), "dt=nan"),
        ("neg-dt", _with("dt", -1), "dt=-1"),
        ("no-split", _with("split", None), "split"),
        (
            "shared-index",
            lambda m: {
                **m,
                "split": {"train": m["split"]["train"] + m["split"]["test"][:1], "test": m["split"]["test"]},
            },
            "distinct",
        ),
        ("shards-dict", _with("shards", {}), "shards must be a list"),
        ("twice", _shards(lambda s: s + s[:1]), "overlap"),
        ("dropped", _shards(lambda s: s[1:]), "marked complete"),
        ("outside", _shards(lambda s: [{**s[0], "file": "../elsewhere.npz"}] + s[1:]), "inside the dataset"),
        ("no-hash", _shards(lambda s: [{k: v for k, v in s[0].items() if k != "sha256"}] + s[1:]), "sha256"),
        ("count", _shards(lambda s: [{**s[0], "count": 99}] + s[1:]), "overlap|holds trajectories"),
    ],
)
def test_inconsistent_manifests_are_refused(dataset, tmp_path, name, edit, message):
    with pytest.raises(data_lib.DatasetError, match=message):
        data_lib.load(_tampered(dataset, tmp_path, name, edit))


def test_unreadable_manifests_and_bad_shard_contents_are_refused(dataset, tmp_path):
    binary = _tampered(dataset, tmp_path, "binary", lambda m: m)
    (binary / "manifest.json").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(data_lib.DatasetError, match="cannot be read"):
        data_lib.load(binary)
    folder = _tampered(dataset, tmp_path, "folder", lambda m: m)
    shard = folder / json.loads((folder / "manifest.json").read_text())["shards"][0]["file"]
    shard.unlink()
    shard.mkdir()
    with pytest.raises(data_lib.DatasetError, match="not a file"):
        data_lib.load(folder)
    for field, damage in (
        ("car_pose", lambda a: a[:, :2]),
        ("block_pose", lambda a: np.where(a == a.max(), np.nan, a)),
    ):
        copy = _tampered(dataset, tmp_path, f"bad-{field}", lambda m: m)
        manifest = json.loads((copy / "manifest.json").read_text())
        path = copy / manifest["shards"][0]["file"]
        with np.load(path) as z:
            cols = {k: z[k] for k in z.files}
        cols[field] = damage(cols[field])
        np.savez(path, **cols)
        manifest["shards"][0]["sha256"] = data_lib.sha256(path)  # re-hashed: only the contents are wrong
        (copy / "manifest.json").write_text(json.dumps(manifest))
        with pytest.raises(data_lib.DatasetError, match=field):
            data_lib.load(copy)


def test_generate_command_json_summary(tmp_path, capsys, dataset):
    out = tmp_path / "cli"
    args = [
        "generate",
        "--trajectories",
        "5",
        "--out",
        str(out),
        "--seed",
        "0",
        "--json",
        "--quiet",
        "--plot",
        str(tmp_path / "p.png"),
    ]
    for o in OVERRIDES[:2] + OVERRIDES[3:]:
        args += ["--set", o]
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["trajectories"] == 5 and summary["complete"]
    assert (tmp_path / "p.png").stat().st_size > 1000
    for a, b in zip(arrays(data_lib.load(out)), arrays(dataset[2])):
        np.testing.assert_array_equal(a, b)
    assert main(["generate", "--out", str(out), "--set", "scene.friction_block_ground=-1"]) == 2
    assert "friction_block_ground" in capsys.readouterr().err
    # Two trajectories (one shard, the program above) hold out round(0.2 * 2) = 0 of them.
    few = ["generate", "--trajectories", "2", "--out", str(tmp_path / "few"), "--quiet", "--seed", "0"]
    for o in OVERRIDES[:2] + OVERRIDES[3:]:
        few += ["--set", o]
    assert main(few) == 0
    assert "the test split is empty" in capsys.readouterr().err
    assert main(["generate", "--out", str(tmp_path / "x"), "--coordinator", "host0:1234", "--process-id", "1"]) == 2
    assert "--coordinator, --process-id need --distributed" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    for count in ("0", "-3"):
        assert main(["plot-data", str(out), "--out", str(tmp_path / "c.png"), "--count", count]) == 2
        assert "at least one" in capsys.readouterr().err


# A fresh process with four host devices (started at collection, see tests/conftest.py).
FOUR_DEVICES = textwrap.dedent(f"""
    import sys
    from pushjax import config as config_lib
    from pushjax.settings import Settings
    from pushjax.sim import generate as gen
    import jax
    assert jax.local_device_count() == 4, jax.devices()
    gen.generate(sys.argv[1], config_lib.override(Settings(), {OVERRIDES!r}), progress=False)
""")
BACKGROUND_RUNS = {"test_four_devices_give_the_same_data": (FOUR_DEVICES, 4)}


@pytest.mark.slow
def test_four_devices_give_the_same_data(dataset, background_run):
    returncode, stderr, out = background_run(600)
    assert returncode == 0, stderr
    four = data_lib.load(out)
    assert [t.index for t in four.trajectories] == [t.index for t in dataset[2].trajectories]
    for a, b in zip(arrays(four), arrays(dataset[2])):
        # float32 rounding of differently batched programs, grown through contacts: with jax 0.10.2
        # one block heading of 326 values differs by 1.2e-3 rad, the rest by well under 1e-3
        np.testing.assert_allclose(a, b, atol=3e-3)
        assert np.mean(np.abs(a - b) > 1e-3) < 0.02


def test_processes_split_the_shards_and_process_zero_writes_the_manifest(dataset, tmp_path):
    """Two processes of a multi-host run (here one after the other, without a real barrier)."""
    out = tmp_path / "two"
    part = gen.generate(out, SETTINGS, progress=False, process_index=1, process_count=2, barrier=lambda name: None)
    assert part["shards_written"] == 1 and not part["complete"]  # shard 1 of shards 0, 1, 2
    assert sorted(p.name for p in out.iterdir()) == ["shard-00001.json", "shard-00001.npz"]
    # A run of other settings in that directory (no manifest yet) refuses the sidecar, touching nothing.
    leftover = tmp_path / "leftover"
    shutil.copytree(out, leftover)
    for other in (["data.seed=7"], ["data.trajectories=4"]):
        with pytest.raises(data_lib.DatasetError, match="shard of another dataset"):
            gen.generate(
                leftover,
                config_lib.override(SETTINGS, other),
                progress=False,
                process_index=0,
                process_count=2,
                barrier=lambda name: None,
            )
    assert sorted(p.name for p in leftover.iterdir()) == ["shard-00001.json", "shard-00001.npz"]
    summary = gen.generate(out, SETTINGS, progress=False, process_index=0, process_count=2, barrier=lambda name: None)
    assert summary["complete"] and summary["shards_written"] == 2
    assert not list(out.glob("shard-*.json")), "sidecars are folded into the manifest"
    ds = data_lib.load(out)
    assert [t.index for t in ds.trajectories] == [t.index for t in dataset[2].trajectories]
    for a, b in zip(arrays(ds), arrays(dataset[2])):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="process_index"):
        gen.generate(out, SETTINGS, progress=False, process_index=2, process_count=2)


def test_each_process_removes_only_the_stale_temp_files_it_would_write(tmp_path):
    """A write in flight by another process of a multi-host run must survive this one's start."""
    names = [
        ".shard-00000.npz.a1.tmp",
        ".shard-00001.npz.b2.tmp",
        ".shard-00001.json.c3.tmp",
        ".shard-00002.npz.d4.tmp",
        ".manifest.json.e5.tmp",
    ]
    for name in names:
        (tmp_path / name).write_bytes(b"partial")
    gen._remove_stale_temps(tmp_path, index=1, count=2)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(set(names) - set(names[1:3]))
    gen._remove_stale_temps(tmp_path, index=0, count=2)
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize(
    "given", ["", "--xla_cpu_enable_concurrency_optimized_scheduler=true --xla_cpu_enable_fast_math=false"]
)
def test_importing_pushjax_turns_off_the_cpu_scheduler_that_deadlocked_large_batches(given):
    """The workaround is in XLA_FLAGS before any backend starts, and a user's own setting stands."""
    env = dict(os.environ, XLA_FLAGS=given)
    code = "import os, pushjax, jax; jax.devices(); print(os.environ['XLA_FLAGS'])"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    flags = out.stdout.strip()
    if given:
        assert flags == given
    else:
        assert flags == "--xla_cpu_enable_concurrency_optimized_scheduler=false"
