"""Training: the CLI trains and evaluates a small model, runs resume exactly, bad names are refused."""

import json
import shutil

import numpy as np
import pytest
from test_models_data import shared_dataset

from pushjax import config as config_lib
from pushjax import train as train_lib
from pushjax.cli import main
from pushjax.models import checkpoint
from pushjax.settings import Settings


def test_cli_train_and_evaluate(tmp_path, tmp_path_factory, capsys):
    data = shared_dataset(tmp_path_factory)
    out = tmp_path / "m"
    assert (
        main(
            [
                "train",
                "lstm",
                "--data",
                str(data),
                "--out",
                str(out),
                "--small",
                "--steps",
                "40",
                "--quiet",
                "--json",
                "--set",
                "model.lstm.hidden=16",
            ]
        )
        == 0
    )
    summary = json.loads(capsys.readouterr().out)
    assert summary["model"] == "lstm" and (out / "loss_curve.png").exists() and (out / "train_state").is_dir()
    model, _, meta = checkpoint.load(out)
    assert model.config.hidden == 16 and meta["train"]["steps"] == 40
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
                "1.0",
                "--samples",
                "200",
                "--starts",
                "2",
            ]
        )
        == 0
    )
    report = json.loads(capsys.readouterr().out)
    assert set(report["models"]) == {"lstm", "stable", "constant_velocity"}
    for r in report["models"].values():
        assert r["single_step_cm"] > 0 and set(r["multi_step"]) == {"0.5", "1", "4+"}
        assert r["multi_step"]["0.5"]["mean_cm"] <= r["multi_step"]["0.5"]["final_cm"] * 10
    assert (out / "rollouts.png").exists() and (out / "evaluation.json").exists()
    evaluate = ["evaluate", "--model", str(out), "--data", str(data)]
    for bad, message in (
        (["--out", str(tmp_path)], "is a directory"),
        (["--samples", "0"], "at least 1"),
        (["--starts", "-1"], "at least 1"),
        (["--distances", "0"], "positive metres"),
    ):
        assert main(evaluate + bad) == 2  # refused before any evaluation
        assert message in capsys.readouterr().err
    assert main(["evaluate", "--model", str(tmp_path / "typo"), "--data", str(data)]) == 2
    assert "not a pushjax model" in capsys.readouterr().err and not (tmp_path / "typo").exists()
    # A different model into the same directory is refused; bad names get a clear error.
    assert main(["train", "transformer", "--data", str(data), "--out", str(out), "--small", "--quiet"]) == 2
    assert "different model" in capsys.readouterr().err
    assert main(["train", "lstm", "--data", str(data), "--out", str(out), "--small", "--quiet"]) == 2
    assert "lstm model of another config" in capsys.readouterr().err
    assert main(["train", "lstm", "--data", str(data), "--out", str(out), "--set", "train.steps=0"]) == 2


def test_resume_continues_exactly(tmp_path, tmp_path_factory, monkeypatch):
    from pushjax import data as data_lib

    data = shared_dataset(tmp_path_factory)
    base = train_lib.small_overrides("transformer") + ["train.checkpoint_every=10", "train.log_every=5"]
    settings = config_lib.override(Settings(), base + ["train.steps=20"])
    train_lib.train("transformer", data, tmp_path / "a", settings, progress=False)
    # Run b is killed right after its step-10 checkpoint (the training log is written last), then resumed.
    real = data_lib.atomic_write_bytes

    def killed_after_first_log(path, payload):
        real(path, payload)
        if path.name == "train_log.json":
            raise KeyboardInterrupt

    monkeypatch.setattr(data_lib, "atomic_write_bytes", killed_after_first_log)
    with pytest.raises(KeyboardInterrupt):
        train_lib.train("transformer", data, tmp_path / "b", settings, progress=False)
    monkeypatch.setattr(data_lib, "atomic_write_bytes", real)
    assert json.loads((tmp_path / "b" / "train_log.json").read_text())["steps"] == [5, 10]
    assert not (tmp_path / "b" / "model.json").exists()
    log_path = tmp_path / "b" / "train_log.json"
    intact = log_path.read_bytes()
    log_path.write_bytes(intact[: len(intact) // 2])  # a damaged loss history is named, not a bare JSON error
    with pytest.raises(ValueError, match="train_log.json .* cannot be read"):
        train_lib.train("transformer", data, tmp_path / "b", settings, progress=False)
    log_path.write_bytes(intact)
    moved = tmp_path / "other-data"  # the same files elsewhere: another dataset as far as a resume knows
    shutil.copytree(data, moved)
    with pytest.raises(ValueError, match="interrupted run on another dataset"):
        train_lib.train("transformer", moved, tmp_path / "b", settings, progress=False)
    for change in ("train.lr=0.05", "train.seed=7", "train.batch=4"):  # the optimiser's own settings
        with pytest.raises(ValueError, match=f"other train settings: {change.split('=')[0][6:]}"):
            train_lib.train(
                "transformer", data, tmp_path / "b", config_lib.override(settings, [change]), progress=False
            )
    train_lib.train("transformer", data, tmp_path / "b", settings, progress=False)
    _, pa, _ = checkpoint.load(tmp_path / "a")
    _, pb, _ = checkpoint.load(tmp_path / "b")
    import jax

    for x, y in zip(jax.tree.leaves(pa), jax.tree.leaves(pb)):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
    log = json.loads((tmp_path / "b" / "train_log.json").read_text())
    assert log["steps"] == [5, 10, 15, 20]


def test_diverged_or_mismatched_training_saves_nothing(tmp_path, tmp_path_factory):
    data = shared_dataset(tmp_path_factory)
    # The settings of test_cli_train_and_evaluate's model (its training program, compiled once).
    small = train_lib.small_overrides("lstm") + [
        "model.lstm.hidden=16",
        "train.steps=40",
        "train.log_every=2",
        "train.checkpoint_every=2",
    ]
    wild = config_lib.override(Settings(), small + ["train.lr=1e30", "train.clip_norm=1e30", "train.steps=4"])
    with pytest.raises(ValueError, match="diverged"):
        train_lib.train("lstm", data, tmp_path / "nan", wild, progress=False)
    assert not (tmp_path / "nan" / "model.json").exists()
    # An interrupted run of one config cannot be resumed as another: one clear error, no traceback.
    first = config_lib.override(Settings(), small)
    train_lib.train("lstm", data, tmp_path / "run", first, progress=False)
    (tmp_path / "run" / "model.json").unlink()  # as if killed before the end
    other = config_lib.override(first, ["model.lstm.hidden=12"])
    with pytest.raises(ValueError, match="interrupted run"):
        train_lib.train("lstm", data, tmp_path / "run", other, progress=False)


def test_untrainable_name_is_refused(tmp_path):
    with pytest.raises(ValueError, match="cannot be trained"):
        train_lib.train("mjx", tmp_path, tmp_path / "o", Settings(), progress=False)
