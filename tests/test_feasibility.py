"""experiments.feasibility: the path's demanded rear-axle curvature against the stable push set,
checked on closed-form geometry (circles, the glued block's radius) and the Lynch-Mason bound."""

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from experiments import feasibility as fz
from pushjax.settings import Settings


def circle(radius, turn=math.pi, left=True, n=400):
    t = np.linspace(0.0, turn, n)
    y = radius * (1.0 - np.cos(t))
    return np.stack([radius * np.sin(t), y if left else -y], 1)


@pytest.mark.parametrize("radius,left", [(1.5, True), (3.0, False), (7.0, True)])
def test_path_curvature_of_a_circle_is_its_inverse_radius_with_the_turns_sign(radius, left):
    pts = circle(radius, left=left)
    k = fz.path_curvature(pts)
    tangent = np.arctan2(*np.gradient(pts, axis=0).T[::-1])
    with_heading = fz.path_curvature(np.column_stack([pts, tangent]))
    inner = slice(8, -8)  # beyond half a window (and a segment) from either end: the heading is clamped there
    np.testing.assert_allclose(with_heading[inner], k[inner], rtol=1e-3)
    inner = k[inner]
    np.testing.assert_allclose(inner, (1 if left else -1) / radius, rtol=1e-3)
    assert np.all(np.abs(fz.path_curvature(np.array([[0.0, 0.0], [5.0, 0.0]]))) < 1e-9)


@settings(max_examples=60, deadline=None)
@given(
    kappa=st.floats(-1.5, 1.5).filter(lambda k: abs(k) > 1e-3),
    reach=st.floats(0.2, 0.6),
    offset=st.floats(-0.06, 0.06),
)
def test_axle_curvature_inverts_the_glued_blocks_circle(kappa, reach, offset):
    """A car on rear-axle curvature kappa carries the block (reach ahead, offset left) on a circle of
    radius sqrt((1/kappa - offset)^2 + reach^2) about the same centre: the function recovers kappa."""
    rho = math.hypot(1.0 / kappa - offset, reach)
    sign = 1.0 if (1.0 / kappa - offset) > 0 else -1.0  # the block's turn: the centre on its left or right
    got = float(fz.axle_curvature(np.array([sign / rho]), reach, offset)[0])
    assert got == pytest.approx(kappa, rel=1e-9, abs=1e-12)


def test_axle_curvature_is_infinite_where_the_blocks_circle_is_tighter_than_its_reach():
    k = fz.axle_curvature(np.array([1.0 / 0.3, -1.0 / 0.3, 0.0]), 0.4, 0.0)
    assert k[0] == np.inf and k[1] == -np.inf and k[2] == 0.0


def test_cell_counts_the_share_outside_and_the_worst_ratio():
    limits = {"kappa_min": -0.5, "kappa_max": 0.25, "feasible": True}
    c = fz.cell(np.array([0.0, 0.2, 0.5, -0.25, -1.0]), limits, spacing=0.1)
    assert c["outside_share"] == pytest.approx(0.4) and c["outside_m"] == pytest.approx(0.2)
    assert c["worst_ratio"] == pytest.approx(2.0)
    assert fz.cell(np.zeros(3), {**limits, "feasible": False})["feasible_set"] is False


def test_a_centred_block_on_an_arc_at_the_lynch_mason_radius_sits_on_the_edge():
    """The any-pressure set of a centred full-face contact ends at R_min = side/2 + (a + side) max(1, 1/mu)
    (mechanics.stable_curvature_limits' closed form): a path whose block circle matches that car arc
    gives a worst ratio of 1."""
    s = Settings()
    scene, car = s.scene, s.scene.car
    a = car.rear_to_origin + scene.bumper_offset
    reach = a + 0.5 * scene.block_side
    for mu in (0.3, 0.55):
        r_min = 0.5 * scene.block_side + (a + scene.block_side) * max(1.0, 1.0 / mu)
        rho = math.hypot(r_min, reach)
        res = fz.analyse({"arc": circle(rho, turn=2.0, n=2000)}, s, frictions=(mu,), offsets=(0.0,))
        row = res["paths"]["arc"][0]
        assert row["stable"]["worst_ratio"] == pytest.approx(1.0, abs=0.01)
        assert row["max_slip_deg"] == pytest.approx(math.degrees(math.atan(reach / r_min)), abs=0.2)


def test_main_writes_the_report_and_refuses_bad_lists(tmp_path):
    assert (
        fz.main(["--paths", "semicircle:3", "--frictions", "0.3", "--offsets", "0,0.05", "--out", str(tmp_path)]) == 0
    )
    rows = json.loads((tmp_path / "feasibility.json").read_text())["paths"]["semicircle:3"]
    assert [r["offset"] for r in rows] == [0.0, 0.05] and rows[0]["ellipsoid"]["outside_share"] == 0.0
    with pytest.raises(SystemExit, match="comma lists"):
        fz.main(["--frictions", "a", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="> 0"):
        fz.main(["--frictions", "0", "--out", str(tmp_path)])
