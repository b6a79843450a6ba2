"""The configuration mechanism: defaults, JSON files, --set overrides and their errors."""

import json
import subprocess
import sys

import pytest

from pushjax import config as config_lib
from pushjax.cli import main
from pushjax.config import ConfigError
from pushjax.settings import Settings


def test_defaults_follow_the_thesis():
    s = Settings()
    assert s.scene.block_side == 0.1
    assert s.scene.bumper_length == 0.225
    assert s.scene.friction_block_ground == 0.5 and s.scene.friction_block_bumper == 0.5
    assert s.scene.car.wheelbase == 0.2965 and s.scene.car.max_steer == 0.38
    assert s.sim.gap == 0.04 and s.sim.control_dt == 0.02 and s.scene.physics.timestep == 0.002
    assert s.data.trajectories == 536 and s.data.redraw_every == 200 and s.sim.max_steps == 10000
    assert (s.data.speed_min, s.data.speed_max, s.data.steer_min, s.data.steer_max) == (0.3, 1.0, -0.3, 0.3)


def test_override_nested_fields_and_types():
    s = config_lib.override(
        Settings(),
        [
            "scene.block_mass=0.9",
            "scene.car.wheelbase=0.3",
            "data.policy_weights=[1, 0, 2]",
            "scene.block_support=box",
            "scene.feet_circle_radius=0.03",
            "sim.max_steps=200",
        ],
    )
    assert s.scene.block_mass == 0.9 and isinstance(s.scene.block_mass, float)
    assert s.scene.car.wheelbase == 0.3
    assert s.data.policy_weights == (1.0, 0.0, 2.0)
    assert s.scene.block_support == "box" and s.scene.feet_circle_radius == 0.03
    assert s.sim.max_steps == 200
    assert Settings().scene.block_mass == 0.5  # defaults untouched


@pytest.mark.parametrize(
    "item, field",
    [
        ("scene.block_mas=1", "scene.block_mas"),
        ("scene.block_mass=heavy", "block_mass"),
        ("scene.block_mass=-1", "block_mass"),
        ("scene.friction_block_ground=-0.2", "friction_block_ground"),
        ("scene.block_support=sponge", "block_support"),
        ("sim.max_steps=1.5", "max_steps"),
        ("data.trajectories=true", "trajectories"),
        ("scene.block_side=0.3", "block_side"),  # wider than the bumper
        ("data.speed_min=2.0", "speed_min"),  # above speed_max
        ("scene.car.max_steer=nan", "max_steer"),
        ("scene=3", "scene"),
        ("scene.block_mass", "field.sub=value"),
    ],
)
def test_bad_overrides_name_the_field(item, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        config_lib.override(Settings(), [item])


def test_json_file_then_overrides(tmp_path):
    path = tmp_path / "cfg.json"
    path.write_text(json.dumps({"scene": {"block_mass": 1.2, "car": {"track": 0.25}}, "data": {"seed": 7}}))
    s = config_lib.load(Settings, path, ["data.seed=8"])
    assert s.scene.block_mass == 1.2 and s.scene.car.track == 0.25 and s.data.seed == 8
    # On another base the file's values land on it and the rest of the base stays.
    from pushjax.sim.scene import preset

    path.write_text(json.dumps({"scene": {"block_mass": 1.2, "block_side": 0.1}}))
    on_preset = config_lib.load(Settings, path, base=Settings(scene=preset("original")))
    assert on_preset.scene.block_mass == 1.2 and on_preset.scene.block_side == 0.1
    assert on_preset.scene.friction_block_bumper == 1.0 and on_preset.scene.block_support == "box"
    path.write_text(json.dumps({"scene": {"colour": "red"}}))
    with pytest.raises(ConfigError, match="scene.colour"):
        config_lib.load(Settings, path)
    path.write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        config_lib.load(Settings, path)
    with pytest.raises(ConfigError, match="does not exist"):
        config_lib.load(Settings, tmp_path / "missing.json")
    with pytest.raises(ConfigError, match="is a directory"):
        config_lib.load(Settings, tmp_path)
    path.write_bytes(b"\xff\xfe{")
    with pytest.raises(ConfigError, match="cannot be read"):
        config_lib.load(Settings, path)


def test_round_trip_through_json():
    s = config_lib.override(Settings(), ["scene.block_mass=0.7", "data.policy_weights=[0, 1, 1]"])
    again = config_lib.from_dict(Settings, json.loads(json.dumps(config_lib.to_dict(s))))
    assert again == s
    assert hash(again) == hash(s)  # frozen and hashable: usable as a static jit argument


def test_config_show_cli(capsys):
    assert main(["config", "show", "--set", "scene.block_mass=0.9"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["scene"]["block_mass"] == 0.9
    assert main(["config", "show", "--doc"]) == 0
    out = capsys.readouterr().out
    assert "scene.block_mass = 0.5" in out and "[0.001, 100.0]" in out
    assert main(["config", "show", "--set", "scene.nope=1"]) == 2
    assert "scene.nope" in capsys.readouterr().err


def test_the_block_must_start_on_the_bumper():
    assert config_lib.override(Settings(), ["run.offset=0.1"]).run.offset == 0.1
    with pytest.raises(config_lib.ConfigError, match="off the bumper"):
        config_lib.override(Settings(), ["run.offset=0.15"])


def test_output_paths_are_checked_before_the_work(tmp_path, monkeypatch, capsys):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pushjax import outputs
    from pushjax.plots import save_figure

    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["generate", "--out", str(blocker / "data"), "--trajectories", "2"]) == 2  # no traceback
    assert "pushjax: error:" in capsys.readouterr().err

    def refuses(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(outputs.tempfile, "TemporaryFile", refuses)  # a read-only directory or mount
    with pytest.raises(ValueError, match="cannot write into the directory"):
        outputs.make_out_dir(tmp_path / "ro")
    monkeypatch.undo()
    # A command that fails after making its --out leaves no empty directories; one that held files stays.
    nested = tmp_path / "new" / "deeper"
    assert main(["run", "--controller", "gp", "--path", "straight:1", "--out", str(nested)]) == 2
    assert "needs a trained model" in capsys.readouterr().err and not (tmp_path / "new").exists()
    (tmp_path / "kept").mkdir()
    assert main(["run", "--controller", "gp", "--path", "straight:1", "--out", str(tmp_path / "kept")]) == 2
    assert (tmp_path / "kept").is_dir()
    written = save_figure(plt.figure(), tmp_path / "plot")  # no suffix: .png, and the path says so
    assert written == tmp_path / "plot.png" and written.exists()


def test_console_script_entry_point():
    out = subprocess.run(
        [sys.executable, "-m", "pushjax.cli", "config", "show", "--set", "sim.gap=0.02"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["sim"]["gap"] == 0.02


def test_command_line_compilation_cache(tmp_path, monkeypatch):
    import jax

    from pushjax.cli import use_compilation_cache

    before = jax.config.jax_compilation_cache_dir
    min_time = jax.config.jax_persistent_cache_min_compile_time_secs
    monkeypatch.setenv("PUSHJAX_NO_CACHE", "1")
    assert use_compilation_cache() is None
    monkeypatch.delenv("PUSHJAX_NO_CACHE")
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "explicit"))
    assert use_compilation_cache() == str(tmp_path / "explicit")
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    try:
        jax.config.update("jax_compilation_cache_dir", None)
        assert use_compilation_cache() == str(tmp_path / "xdg" / "pushjax" / "jax")
        assert (tmp_path / "xdg" / "pushjax" / "jax").is_dir()
        assert use_compilation_cache() == str(tmp_path / "xdg" / "pushjax" / "jax")  # already set: kept
    finally:
        jax.config.update("jax_compilation_cache_dir", before)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", min_time)


def test_every_seed_is_32_bits():
    for field in ("train.seed", "data.seed", "mpc.seed"):
        assert config_lib.override(Settings(), [f"{field}={2**32 - 1}"]) is not None
        with pytest.raises(ConfigError, match=field):
            config_lib.override(Settings(), [f"{field}={2**32}"])
