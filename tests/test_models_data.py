"""The small dataset shared by the model tests (generated once per session), and window sampling."""

import numpy as np
import pytest

from pushjax import config as config_lib
from pushjax import data as data_lib

# Planar car, 4 s episodes (200 controls at 50 Hz), 12 trajectories: ~1 min on a 2-core CPU, once.
DATA_OVERRIDES = [
    "scene.car_model=planar",
    "sim.max_steps=2000",
    "data.trajectories=12",
    "data.shard_size=12",
    "data.chunk_steps=50",
    "data.test_fraction=0.25",
]


def shared_dataset(tmp_path_factory):
    """Path of the session's model-test dataset; generated on first use (any test module may call it)."""
    from pushjax.settings import Settings
    from pushjax.sim import generate as gen

    out = tmp_path_factory.getbasetemp() / "pushjax_models_data"
    if not (out / data_lib.MANIFEST).exists() or not data_lib.read_manifest(out).get("complete"):
        gen.generate(out, config_lib.override(Settings(), DATA_OVERRIDES), progress=False)
    return out


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return data_lib.load(shared_dataset(tmp_path_factory))


def test_teacher_windows_are_slices_of_trajectories(dataset):
    from pushjax.train import FlatData

    trajs = dataset.split("train")
    flat = FlatData(trajs)
    poses, controls, mask = flat.teacher_batch(np.random.default_rng(0), 32, 20)
    assert poses.shape == (32, 21, 3) and controls.shape == (32, 20, 2) and mask.all()
    rel = [t.block_rel for t in trajs]
    for p, u in zip(poses, controls):
        hits = [(i, s) for i, r in enumerate(rel) for s in range(len(r) - 20) if np.array_equal(r[s : s + 21], p)]
        assert hits, "a window is not a slice of a trajectory"
        i, s = hits[0]
        np.testing.assert_array_equal(trajs[i].control[s : s + 20], u)
    # Windows longer than a trajectory are masked past its end.
    long = flat.teacher_batch(np.random.default_rng(1), 8, max(len(t.control) for t in trajs) + 5)[2]
    assert not long.all() and long[:, 0].all()


def test_rollout_batches_match_evaluation_histories(dataset):
    from pushjax.models.evaluate import batch_history
    from pushjax.train import FlatData

    trajs = dataset.split("train")
    flat = FlatData(trajs)
    hr, hc, n, u, target, mask = flat.rollout_batch(np.random.default_rng(2), 16, 10, 5)
    for k in range(16):
        # Find the (trajectory, row) this sample came from and rebuild its history the evaluation way.
        cands = [
            (i, t)
            for i, tr in enumerate(trajs)
            for t in range(len(tr.control))
            if np.array_equal(tr.block_rel[t], hr[k, -1])
            and min(t + 1, 10) == n[k]
            and np.array_equal(tr.control[t : t + 5][: int(mask[k].sum())], u[k][: int(mask[k].sum())])
        ]
        assert cands
        h = batch_history(trajs, np.asarray(cands[:1]), 10)
        np.testing.assert_array_equal(np.asarray(h.block_rel[0]), hr[k])
        np.testing.assert_array_equal(np.asarray(h.control[0]), hc[k])


def test_wrong_dataset_schema_is_refused(tmp_path, tmp_path_factory):
    import json
    import shutil

    src = shared_dataset(tmp_path_factory)
    bad = tmp_path / "bad"
    shutil.copytree(src, bad)
    manifest = json.loads((bad / data_lib.MANIFEST).read_text())
    manifest["schema_version"] = 99
    (bad / data_lib.MANIFEST).write_text(json.dumps(manifest))
    from pushjax.settings import Settings
    from pushjax.train import train

    with pytest.raises(data_lib.DatasetError, match="schema_version 99"):
        train("lstm", bad, tmp_path / "out", Settings(), progress=False)
