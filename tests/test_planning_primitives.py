"""Motion primitives: true car arcs inside the stable steering set, ends on lattice cells; .mprim I/O."""

import math
import textwrap

import numpy as np
import pytest

from pushjax import se2
from pushjax.planning import dubins, mprim
from pushjax.planning.config import PlannerConfig
from pushjax.planning.primitives import PushGeometry, generate
from pushjax.settings import Settings

GEOM = PushGeometry(axle_to_centre=0.428, kappa_max=math.tan(0.15) / 0.2965)
CFG = PlannerConfig(resolution=0.05, num_headings=16, reconfiguration=True)


@pytest.fixture(scope="module")
def prims():
    return generate(CFG, GEOM)


def test_dubins_reaches_end_pose():
    rng = np.random.default_rng(1)
    for _ in range(50):
        start = np.array([*rng.uniform(-2, 2, 2), rng.uniform(-math.pi, math.pi)])
        end = np.array([*rng.uniform(-2, 2, 2), rng.uniform(-math.pi, math.pi)])
        for word in dubins.csc_words(start, end, 0.7):
            p = dubins.sample(start, word, 0.05)[-1]
            np.testing.assert_allclose(p[:2], end[:2], atol=1e-9)
            assert abs(float(se2.wrap_angle(p[2] - end[2]))) < 1e-9


def test_every_heading_has_straight_and_turns(prims):
    for a in range(16):
        ends = {(p.end_angle - a) % 16 for p in prims.for_angle(a) if not p.is_reconfiguration}
        assert {0, 1, 15} <= ends


def test_poses_lie_on_true_car_arcs_within_the_steering_limit(prims):
    """Rear-axle poses behind the block: each step is a pure arc (no sideways slip) with |kappa| <= max."""
    moving = [p for p in prims.primitives if not p.is_reconfiguration]
    # Every primitive's consecutive pose pairs in one array (one shape: one compile, not one per primitive).
    before = np.concatenate([p.poses[:-1] for p in moving])
    after = np.concatenate([p.poses[1:] for p in moving])
    axle = np.array([-GEOM.axle_to_centre, 0.0, 0.0])
    step = np.asarray(se2.log(se2.relative(se2.compose(before, axle), se2.compose(after, axle))))
    assert np.all(step[:, 0] > 0), "the car drives forward only"
    np.testing.assert_allclose(step[:, 1], 0.0, atol=2e-6)
    assert np.all(np.abs(step[:, 2] / step[:, 0]) <= GEOM.kappa_max * (1 + 1e-4))


def test_ends_land_on_cells_and_headings(prims):
    res = CFG.resolution
    for p in prims.primitives:
        np.testing.assert_allclose(p.poses[0, :2], 0.0, atol=1e-12)
        np.testing.assert_allclose(p.poses[-1, :2], [p.dx * res, p.dy * res], atol=1e-9)
        assert abs(float(se2.wrap_angle(p.poses[-1, 2] - prims.heading(p.end_angle)))) < 1e-6
        assert abs(float(se2.wrap_angle(p.poses[0, 2] - prims.heading(p.start_angle)))) < 1e-6
        gaps = np.hypot(*np.diff(p.poses[:, :2], axis=0).T)
        assert gaps.max() <= res / CFG.samples_per_cell + 1e-9


def test_short_and_reconfiguration_primitives(prims):
    short = sorted((p.dx, p.dy) for p in prims.for_angle(0) if p.end_angle == 0 and p.length < 0.3)
    assert short == [(1, 0), (3, 0)]  # the shortest straight and the short_length one
    recon = [p for p in prims.for_angle(0) if p.is_reconfiguration]
    assert sorted(p.end_angle for p in recon) == [4, 12]


def test_settings_steering_sources():
    base = Settings()
    assert PushGeometry.from_settings(base).kappa_max == pytest.approx(math.tan(0.15) / 0.2965)
    import dataclasses

    st = dataclasses.replace(base, planner=dataclasses.replace(base.planner, steer_source="stable"))
    # STABLE for the scene: R = a/2 + (d + a) max(1, 1/mu), d = 0.158 + 0.22, a = 0.1, mu = 0.5
    assert 1 / PushGeometry.from_settings(st).kappa_max == pytest.approx(0.05 + 0.478 * 2, rel=1e-4)


def test_mprim_round_trip(prims, tmp_path):
    path = mprim.write(tmp_path / "p.mprim", prims)
    back = mprim.read(path)
    assert back.resolution == prims.resolution and back.num_headings == prims.num_headings
    assert len(back.primitives) == len(prims.primitives)
    key = lambda p: (p.start_angle, p.dx, p.dy, p.end_angle, p.cost_mult)
    for a, b in zip(sorted(prims.primitives, key=key), sorted(back.primitives, key=key)):
        assert key(a) == key(b)
        np.testing.assert_allclose(a.poses, b.poses, atol=1e-6)
        assert a.length == pytest.approx(b.length, abs=1e-5)


SBPL_STYLE = textwrap.dedent("""\
    resolution_m: 0.100000
    numberofangles: 4
    totalnumberofprimitives: 3
    primID: 0
    startangle_c: 0
    endpose_c: 2 0 0
    additionalactioncostmult: 1
    intermediateposes: 3
    0.0000 0.0000 0.0000
    0.1000 0.0000 0.0000
    0.2000 0.0000 0.0000
    primID: 1
    startangle_c: 0
    endpose_c: 0 0 -1
    additionalactioncostmult: 5
    intermediateposes: 2
    0.0000 0.0000 0.0000
    0.0000 0.0000 -1.5708
    primID: 0
    startangle_c: 1
    endpose_c: 0 3 1
    additionalactioncostmult: 2
    intermediateposes: 4
    0.0000 0.0000 1.5708
    0.0000 0.1000 1.5708
    0.0000 0.2000 1.5708
    0.0000 0.3000 1.5708
    """)


def test_reads_a_file_laid_out_like_sbpl(tmp_path):
    f = tmp_path / "sbpl.mprim"
    f.write_text(SBPL_STYLE.replace("\n", "  \r\n"))  # trailing blanks and CRLF as some tools write
    ps = mprim.read(f)
    assert (ps.resolution, ps.num_headings, len(ps.primitives)) == (0.1, 4, 3)
    turn = ps.primitives[1]
    assert (turn.end_angle, turn.cost_mult, turn.is_reconfiguration) == (3, 5, True)
    assert ps.primitives[2].length == pytest.approx(0.3)


@pytest.mark.parametrize(
    "old,new,match",
    [
        ("numberofangles: 4", "numberofangles: four", "numberofangles"),
        ("endpose_c: 2 0 0", "endpose_c: 2 0", "endpose_c"),
        ("endpose_c: 2 0 0", "endpose_c: 5 0 0", "endpose_c"),
        ("intermediateposes: 3\n0.0000 0.0000 0.0000", "intermediateposes: 3\n0.0000 zero 0.0000", "intermediate pose"),
        ("totalnumberofprimitives: 3", "totalnumberofprimitives: 4", "file ends"),
        ("startangle_c: 1", "startangle_c: 7", "startangle_c"),
        ("0.2000 0.0000 0.0000", "0.2000 0.0000 1.0000", "last intermediate pose has theta=1.0000"),
        ("0.0000 0.0000 1.5708\n0.0000 0.1000", "0.0000 0.0000 0.0000\n0.0000 0.1000", "first intermediate pose"),
    ],
)
def test_malformed_mprim_names_the_problem(tmp_path, old, new, match):
    f = tmp_path / "bad.mprim"
    f.write_text(SBPL_STYLE.replace(old, new, 1))
    with pytest.raises(mprim.MprimError, match=match):
        mprim.read(f)


def test_binary_or_directory_mprim_is_named(tmp_path):
    f = tmp_path / "garbage.mprim"
    f.write_bytes(b"\xa1\xff\x00resolution")
    with pytest.raises(mprim.MprimError, match="garbage.mprim: not a text"):
        mprim.read(f)
    with pytest.raises(mprim.MprimError, match="is a directory"):
        mprim.read(tmp_path)
