"""Occupancy maps: map_server YAML + PNG loading, array maps, footprint inflation."""

import numpy as np
import pytest
from PIL import Image

from pushjax.planning import occupancy
from pushjax.settings import Settings


def test_yaml_png_round_trip_and_orientation(tmp_path):
    occ = np.zeros((6, 9), bool)
    occ[0, 8] = True  # bottom-right cell in world terms
    grid = occupancy.from_array(occ, 0.1, (1.0, -2.0))
    back = occupancy.load_yaml(occupancy.save_yaml(tmp_path / "m.yaml", grid))
    assert back.occupied.tolist() == occ.tolist()
    assert back.resolution == 0.1 and back.origin == (1.0, -2.0)
    assert back.cell_of(1.0 + 0.85, -2.0 + 0.05) == (8, 0)
    # the image itself has that cell in its last row (images start at the top)
    img = np.asarray(Image.open(tmp_path / "m.png"))
    assert img[-1, -1] == 0 and img[0, 0] > 200


def test_map_server_thresholds_and_negate(tmp_path):
    Image.fromarray(np.array([[0, 128, 254]], np.uint8)).save(tmp_path / "g.png")
    (tmp_path / "a.yaml").write_text("image: g.png\nresolution: 0.05\norigin: [0, 0, 0]\n")
    assert occupancy.load_yaml(tmp_path / "a.yaml").occupied.tolist() == [[True, True, False]]  # grey = unknown
    (tmp_path / "b.yaml").write_text("image: g.png\nresolution: 0.05\norigin: [0, 0, 0]\nnegate: 1\n")
    assert occupancy.load_yaml(tmp_path / "b.yaml").occupied.tolist() == [[False, True, True]]


@pytest.mark.parametrize(
    "text,match",
    [
        ("image: g.png\norigin: [0, 0, 0]\n", "resolution"),
        ("image: g.png\nresolution: -1\norigin: [0, 0, 0]\n", "resolution"),
        ("image: missing.png\nresolution: 0.05\norigin: [0, 0, 0]\n", "does not exist"),
        ("image: g.png\nresolution: 0.05\norigin: [0, 0, 0.5]\n", "yaw"),
        ("image: g.png\nresolution: 0.05\norigin: [0, 0, 0]\noccupied_thresh: 3\n", "occupied_thresh"),
        ("image: [g.png\n", "YAML"),
        ("image: 5\nresolution: 0.05\norigin: [0, 0, 0]\n", "image file's path"),
    ],
)
def test_malformed_map_files(tmp_path, text, match):
    Image.fromarray(np.zeros((2, 2), np.uint8)).save(tmp_path / "g.png")
    (tmp_path / "m.yaml").write_text(text)
    with pytest.raises(occupancy.MapError, match=match):
        occupancy.load_yaml(tmp_path / "m.yaml")
    (tmp_path / "junk.png").write_bytes(b"not an image")
    (tmp_path / "j.yaml").write_text("image: junk.png\nresolution: 0.05\norigin: [0, 0, 0]\n")
    with pytest.raises(occupancy.MapError, match="cannot read image"):
        occupancy.load_yaml(tmp_path / "j.yaml")


def test_point_footprint_is_the_map_itself():
    rng = np.random.default_rng(0)
    grid = occupancy.from_array(rng.random((12, 15)) < 0.3, 0.05)
    blocked = occupancy.inflate(grid, occupancy.footprint_kernels(None, 0.05, 8))
    assert all((blocked[b] == grid.occupied).all() for b in range(8))


def _brute_blocked(grid, rects, heading, res):
    """Centre cell blocked if any outline sample at any sampled heading in the bin hits an obstacle."""
    h, w = grid.shape
    out = np.zeros((h, w), bool)
    for j in range(h):
        for i in range(w):
            cx, cy = (i + 0.5) * res, (j + 0.5) * res
            for x0, x1, y0, y1 in rects:
                for x in np.linspace(x0, x1, 9):
                    for y in np.linspace(y0, y1, 9):
                        px = cx + np.cos(heading) * x - np.sin(heading) * y
                        py = cy + np.sin(heading) * x + np.cos(heading) * y
                        ci, cj = int(np.floor(px / res)), int(np.floor(py / res))
                        if not (0 <= ci < w and 0 <= cj < h) or grid.occupied[cj, ci]:
                            out[j, i] = True
    return out


def test_car_block_inflation_covers_a_brute_force_check():
    res = 0.05
    occ = np.zeros((30, 30), bool)
    occ[14:16, 14:16] = True
    grid = occupancy.from_array(occ, res)
    rects = occupancy.footprint_rectangles(Settings().scene)
    blocked = occupancy.inflate(grid, occupancy.footprint_kernels(rects, res, 8))
    for b in (0, 3):
        brute = _brute_blocked(grid, rects, b * 2 * np.pi / 8, res)
        assert not (brute & ~blocked[b]).any(), "inflation misses a colliding placement"
        # and it is not much more conservative than the exact outline (heading bin and sampling slack)
        assert blocked[b].sum() <= 1.8 * brute.sum()
    assert not blocked[0, 15, 10] and blocked[0, 15, 20]  # car behind the block: an obstacle ahead is free


def test_empty_maps_refuse_non_finite_or_oversized_extents():
    grid = occupancy.empty((-1.0, 1.0, 0.0, 0.5), 0.1)
    assert grid.occupied.shape == (5, 20) and not grid.occupied.any()
    for extent in ((0.0, float("inf"), 0.0, 1.0), (0.0, 1.0, float("nan"), 1.0), (0.0, 1.0, 0.0)):
        with pytest.raises(occupancy.MapError, match="finite"):
            occupancy.empty(extent, 0.1)
    with pytest.raises(occupancy.MapError, match="resolution"):
        occupancy.empty((0.0, 1.0, 0.0, 1.0), 0.0)
    with pytest.raises(occupancy.MapError, match="allowed"):
        occupancy.empty((0.0, 1e6, 0.0, 10.0), 0.05)


def test_plan_command_checks_the_goal_before_sizing_the_map(capsys):
    from pushjax.cli import main

    for goal in (["inf", "1.5"], ["nan", "0"]):
        assert main(["plan", "--start", "0", "0", "0", "--goal", *goal]) != 0
        assert "must be two finite numbers" in capsys.readouterr().err


def test_plan_command_refuses_a_plot_path_that_is_a_directory(tmp_path, capsys):
    from pushjax.cli import main

    assert main(["plan", "--start", "0", "0", "0", "--goal", "1", "0", "--plot", str(tmp_path)]) == 2
    assert "is a directory" in capsys.readouterr().err


def test_arrays_with_nan_cells_and_inverted_extents_are_refused():
    with pytest.raises(occupancy.MapError, match="NaN"):
        occupancy.from_array(np.full((3, 3), np.nan), 0.1)
    with pytest.raises(occupancy.MapError, match="x_max > x_min"):
        occupancy.empty((5.0, 0.0, 0.0, 1.0), 0.1)
