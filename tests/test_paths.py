"""Path specs (``--path``): analytic shapes against closed-form end poses, files, and clear errors."""

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pushjax.paths import parse


@settings(max_examples=25, deadline=None)
@given(radius=st.floats(0.2, 20.0))
def test_shapes_end_where_geometry_says(radius):
    semi = parse(f"semicircle:{radius}")
    np.testing.assert_allclose(semi[-1], [0.0, 2 * radius, math.pi], atol=1e-9)
    np.testing.assert_allclose(np.hypot(semi[:, 0], semi[:, 1] - radius), radius, atol=1e-9)
    line = parse(f"straight:{radius}")
    np.testing.assert_allclose(line[-1], [radius, 0.0, 0.0], atol=1e-12)
    turn = parse(f"left-turn:{radius}")  # 1 m lead, quarter circle, 1 m exit
    np.testing.assert_allclose(turn[-1], [1.0 + radius, radius + 1.0, math.pi / 2], atol=1e-9)
    s = parse(f"s-turn:{radius}")
    assert s[-1, 1] > 0 and abs(s[-1, 2]) < 1e-9  # shifted left, heading +x again


def test_file_paths_load_points_and_refuse_anything_else(tmp_path):
    good = tmp_path / "path.json"
    good.write_text(json.dumps([[0, 0], [1, 0.5], [2, 1.0]]))
    np.testing.assert_array_equal(parse(f"file:{good}"), [[0, 0], [1, 0.5], [2, 1.0]])
    cases = {
        "object.json": json.dumps({"points": [[0, 0], [1, 0]]}),
        "ragged.json": "[[0, 0], [1]]",
        "flat.json": "[0, 1, 2]",
        "wide.json": "[[0, 0, 0, 0]]",
        "broken.json": "[[0, 0],",
        "null.json": "[[0, null], [1, 0]]",
        "nan.json": "[[0, NaN], [1, 0]]",
        "huge.json": "[[0, 1e400], [1, 0]]",
        "strings.json": '[["0", "0"], ["1", "0"]]',
        "bools.json": "[[true, false], [1, 0]]",
        "one.json": "[[0, 0]]",
        "empty.json": "[]",
    }
    for name, text in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(ValueError, match=name):
            parse(f"file:{tmp_path / name}")
    for missing in (str(tmp_path), str(tmp_path / "absent.json"), ""):
        with pytest.raises(ValueError, match="is not a file"):
            parse(f"file:{missing}")


@pytest.mark.parametrize(
    "spec, message",
    [
        ("semicircle", "needs its radius"),
        ("wiggle:3", "unknown shape"),
        ("straight:abc", "must be a number"),
        ("s-turn:-1", "positive"),
        ("left-turn:inf", "positive"),
        ("semicircle:nan", "positive"),
    ],
)
def test_bad_specs_say_what_is_wrong(spec, message):
    with pytest.raises(ValueError, match=message):
        parse(spec)


def test_huge_shapes_stay_small_and_paths_beyond_float32_are_refused():
    from pushjax.paths import MAX_SHAPE_POINTS, Reference

    big = parse("semicircle:2e5")  # 1 cm spacing would be 63 million points
    assert len(big) <= MAX_SHAPE_POINTS and np.hypot(*big[-1, :2]) == pytest.approx(4e5)
    with pytest.raises(ValueError, match="at most 1e6 m"):
        Reference.from_points(parse("straight:1e7"))


def test_reference_refuses_what_it_cannot_represent():
    from pushjax.paths import Reference

    for size in (0, 1, 2.5):
        with pytest.raises(ValueError, match="size"):
            Reference.from_points([[0.0, 0.0], [1.0, 0.0]], size=size)
    with pytest.raises(ValueError, match="at most 1e6 m"):
        Reference.from_points([[0.0, 0.0], [1e39, 0.0]])
    ref = Reference.from_points([[0.0, 0.0, 1.0], [0.0, 2.0, 1.0]], size=2)  # heading from the tangent
    np.testing.assert_allclose(np.asarray(ref.points), [[0, 0, math.pi / 2], [0, 2, math.pi / 2]], atol=1e-6)


def test_shape_builders_refuse_what_parse_refuses():
    from pushjax.paths import arc, left_turn, s_turn, semicircle, straight

    for build, arg in (
        (semicircle, -3.0),
        (semicircle, 0.0),
        (straight, -2.0),
        (s_turn, -3.0),
        (left_turn, float("nan")),
        (straight, None),
    ):
        with pytest.raises(ValueError, match="must be"):
            build(arg)
    with pytest.raises(ValueError, match="angle"):
        arc(1.0, 0.0)
    with pytest.raises(ValueError, match="size"):
        from pushjax.paths import Reference

        Reference.from_points([[0.0, 0.0], [1.0, 0.0]], size=float("inf"))


@pytest.mark.parametrize("radius", [0.5, 3.0])
def test_reference_headings_follow_the_arc(radius):
    """The heading of a resampled semicircle is the circle's tangent within 3 mrad, wrapped to [-pi, pi)."""
    from pushjax.paths import Reference

    ref = Reference.from_points(parse(f"semicircle:{radius}"))
    s = np.linspace(0.0, float(ref.length), 97)
    got = np.asarray(ref.at(s))[:, 2]
    exact = s / radius  # the tangent of a left circle starting along +x
    assert np.all(np.abs((got - exact + math.pi) % (2 * math.pi) - math.pi) < 3e-3)
    assert np.all((got >= -math.pi) & (got < math.pi))


def test_nearest_in_a_window_past_either_end_gives_that_end():
    from pushjax.paths import Reference

    ref = Reference.from_points(parse("semicircle:1"))
    length = float(ref.length)
    assert float(ref.nearest(np.array([0.0, 0.0]), length + 1, length + 2)) == pytest.approx(length)
    assert float(ref.nearest(np.array([0.0, 2.0]), -3.0, -1.0)) == pytest.approx(0.0)
    assert float(ref.nearest(np.array([1.0, 1.0]), 0.0, length)) == pytest.approx(0.5 * length, abs=1e-2)


def test_metrics_refuse_paths_of_one_point_and_empty_logs():
    from pushjax import metrics

    with pytest.raises(ValueError, match="at least two points"):
        metrics.distance_to_path(np.zeros((3, 2)), [[0.0, 0.0]])
    np.testing.assert_allclose(metrics.distance_to_path([[0.5, 1.0]], [[0.0, 0.0], [1.0, 0.0]]), [1.0])
    rng = np.random.default_rng(0)  # chunks of points give what one pass gives
    pts, path = rng.normal(size=(600, 2)), np.cumsum(rng.normal(size=(40, 2)), axis=0)
    np.testing.assert_array_equal(
        metrics.distance_to_path(pts, path, chunk=7), metrics.distance_to_path(pts, path, 10**4)
    )
    with pytest.raises(ValueError, match="T >= 1"):
        metrics.episode_metrics(np.zeros((0, 2)), np.zeros(0), [[0.0, 0.0], [1.0, 0.0]], False)
