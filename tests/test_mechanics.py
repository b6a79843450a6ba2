"""Stable-pushing mechanics against closed forms and published values."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pushjax import mechanics as m

A, D, L = 0.1, 0.36, 0.29


def test_c_closed_forms():
    assert float(m.c_square(A)) == pytest.approx(0.0382598, abs=1e-7)
    assert float(m.c_square(1.0)) == pytest.approx(0.3825979, abs=1e-7)
    assert float(m.c_rectangle(A, A)) == pytest.approx(float(m.c_square(A)), rel=1e-6)
    assert float(m.c_disk(0.3)) == pytest.approx(0.2, rel=1e-7)
    corners = jnp.array([[1, 1], [1, -1], [-1, 1], [-1, -1]]) * A / 2
    assert float(m.c_points(corners, jnp.ones(4))) == pytest.approx(A / math.sqrt(2), rel=1e-6)


def _brute_c(width, depth, n=600):
    """NumPy midpoint rule in float64, independent of the JAX code."""
    x = (np.arange(n) + 0.5) / n * depth - depth / 2
    y = (np.arange(n) + 0.5) / n * width - width / 2
    gx, gy = np.meshgrid(x, y)
    return np.hypot(gx, gy).mean()


@pytest.mark.parametrize("w,d", [(0.1, 0.1), (0.2, 0.05), (0.03, 0.12), (0.2, 0.0), (0.0, 0.2)])
def test_rectangle_closed_form_against_integration(w, d):
    assert float(m.c_rectangle(w, d)) == pytest.approx(_brute_c(w, d), rel=1e-5)
    assert float(m.c_grid(jnp.ones((300, 300)), w, d)) == pytest.approx(float(m.c_rectangle(w, d)), rel=1e-4)


def test_grid_disk_pressure_matches_closed_form():
    n, r = 400, 0.05
    xs = (np.arange(n) + 0.5) / n * 2 * r - r
    gx, gy = np.meshgrid(xs, xs)
    disk = (np.hypot(gx, gy) <= r).astype(float)
    assert float(m.c_grid(jnp.asarray(disk), 2 * r, 2 * r)) == pytest.approx(2 * r / 3, rel=2e-3)


def test_point_push_rotation_centre():
    assert float(m.rotation_centre_distance(m.c_square(A), 0.025)) == pytest.approx(0.05855, abs=1e-5)


@settings(max_examples=30, deadline=None)
@given(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1), st.floats(0.01, 0.2))
def test_limit_surface_twist_wrench_inverse(vx, vy, w, c):
    t = jnp.array([vx, vy, w])
    if float(jnp.linalg.norm(t)) < 1e-3:
        return
    wr = m.twist_to_wrench(t, 1.0, c)
    assert float(m.limit_surface_value(wr, 1.0, c)) == pytest.approx(1.0, rel=1e-5)
    back = m.wrench_to_twist(wr, 1.0, c)
    expect = np.array([vx, vy, c * w]) / np.linalg.norm([vx, vy, c * w])
    np.testing.assert_allclose(np.asarray(back), expect, atol=1e-5)


@pytest.mark.parametrize(
    "mu,r_e,d_e,r_s,d_s",
    [(0.142, 2.887, 0.1001, 3.289, 0.0879), (0.214, 1.916, 0.1502, 2.200, 0.1311), (0.5, 0.820, 0.3399, 0.970, 0.2905)],
)
def test_reference_section_4(mu, r_e, d_e, r_s, d_s):
    out = m.stable_push_set(mu, A, D, L)
    e, s = out["ellipsoid"], out["stable"]
    # the closed forms to 1e-4, and its rounded table to its printed digits
    assert float(e["r_min"]) == pytest.approx((D + A / 2) / mu, abs=1e-4)
    assert float(s["r_min"]) == pytest.approx(A / 2 + (D + A) * max(1, 1 / mu), abs=1e-4)
    assert float(e["delta_max"]) == pytest.approx(math.atan(mu * L / (D + A / 2)), abs=1e-4)
    assert float(e["r_min"]) == pytest.approx(r_e, abs=1e-3)
    assert float(s["r_min"]) == pytest.approx(r_s, abs=1e-3)
    assert float(e["delta_max"]) == pytest.approx(d_e, abs=1e-4)
    assert float(s["delta_max"]) == pytest.approx(d_s, abs=1e-4)
    assert float(e["delta_min"]) == pytest.approx(-d_e, abs=1e-4)
    assert bool(e["feasible"]) and bool(s["feasible"])


def test_high_friction_moment_limit():
    """Above mu ~ 0.93 the ellipsoid limit comes from the moment facet, R = D + a/2 + 2 c^2 / a."""
    c = float(m.c_square(A))
    for mu in (1.0, 2.0):
        out = m.stable_push_set(mu, A, D, L)
        assert float(out["ellipsoid"]["r_min"]) == pytest.approx(D + A / 2 + 2 * c * c / A, abs=1e-4)
        assert float(out["stable"]["r_min"]) == pytest.approx(A / 2 + D + A, abs=1e-4)


def test_vmap_over_friction_and_stable_is_conservative():
    mus = jnp.linspace(0.1, 1.5, 15)
    out = jax.vmap(lambda mu: m.stable_push_set(mu, A, D, L))(mus)
    assert np.all(np.asarray(out["stable"]["r_min"]) >= np.asarray(out["ellipsoid"]["r_min"]) - 1e-6)
    np.testing.assert_allclose(
        np.asarray(out["ellipsoid"]["r_min"]),
        [max((D + A / 2) / mu, D + A / 2 + 2 * float(m.c_square(A)) ** 2 / A) for mu in mus],
        rtol=1e-5,
    )


def _cone_membership_reference(w, x_face, y_lo, y_hi, mu):
    """Line contact, by hand: fx >= 0, |fy| <= mu fx, the force line crosses the segment."""
    fx, fy, mz = w
    if fx < 0 or abs(fy) > mu * fx + 1e-12:
        return False
    # moment about the contact point (x_face, y) of the force must vanish for some y in the segment
    y = (x_face * fy - mz) / fx if fx > 0 else None
    return y is not None and y_lo - 1e-9 <= y <= y_hi + 1e-9


@settings(max_examples=60, deadline=None)
@given(st.floats(0.01, 1), st.floats(-1, 1), st.floats(-0.1, 0.1), st.floats(0.1, 1.0), st.floats(0.0, 0.04))
def test_wrench_cone_matches_hand_derivation(fx, fy, mz, mu, half):
    x_face, y_lo, y_hi = -0.05, -half - 0.005, half
    gens = m.line_contact_cone(x_face, y_lo, y_hi, mu)
    w = np.array([fx, fy, mz])
    ref = _cone_membership_reference(w, x_face, y_lo, y_hi, mu)
    got = bool(m.in_wrench_cone(jnp.asarray(w), gens, tol=1e-6))
    # skip points within rounding of the boundary
    margin = min(abs(abs(fy) - mu * fx), abs((x_face * fy - mz) / fx - y_lo), abs((x_face * fy - mz) / fx - y_hi))
    if margin > 1e-4:
        assert got == ref


@settings(max_examples=40, deadline=None)
@given(st.floats(0.15, 1.2), st.floats(-3.0, 3.0))
def test_ellipsoid_interval_by_membership(mu, kappa):
    """A curvature is inside the ellipsoid interval iff its limit-surface wrench is in the cone."""
    c = m.c_square(A)
    k_lo, k_hi, _ = m.ellipsoid_curvature_limits(c, mu, A, D)
    twist = m.block_twist(kappa, -(D + A / 2))
    wrench = m.twist_to_wrench(twist, 1.0, c)
    inside = bool(m.in_wrench_cone(wrench, m.line_contact_cone(-A / 2, -A / 2, A / 2, mu), tol=1e-6))
    if min(abs(kappa - float(k_lo)), abs(kappa - float(k_hi))) > 1e-3:
        assert inside == (float(k_lo) <= kappa <= float(k_hi))


def _bumper_wrench(points, loads, kappa, axle_x, offset):
    """NumPy: the wrench (fx, fy, m about the centre) the bumper must supply to carry the block
    rigidly at rear-axle curvature ``kappa`` when the ground's friction acts at ``points (N, 2)``
    with normal ``loads (N,)``: each point's friction opposes its velocity."""
    v = np.stack([1 - kappa * (points[:, 1] + offset), kappa * (points[:, 0] - axle_x)], 1)
    u = v / np.linalg.norm(v, axis=1, keepdims=True)
    return np.array([loads @ u[:, 0], loads @ u[:, 1], loads @ (points[:, 0] * u[:, 1] - points[:, 1] * u[:, 0])])


def _centred_loads(rng, side, depth, n):
    """``n`` random loads on three footprint points (corners half the time) whose centre is the
    block centre: barycentric weights of the origin in a triangle that contains it."""
    corners = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]]) * 0.5 * np.array([depth, side])
    out = []
    while len(out) < n:
        tri = rng.uniform(-0.5, 0.5, (3, 2)) * np.array([depth, side])
        pick = rng.random(3) < 0.5
        tri[pick] = corners[rng.integers(4, size=pick.sum())]
        mat = np.vstack([tri.T, np.ones(3)])
        if abs(np.linalg.det(mat)) < 1e-9:
            continue
        w = np.linalg.solve(mat, [0.0, 0.0, 1.0])
        if np.all(w >= 0):
            out.append((tri, w))
    return out


@pytest.mark.parametrize(
    "mu,side,offset,bumper",
    [
        (0.5, 0.1, 0.1, 0.225),  # the thesis block overhanging the bumper by 3.75 cm
        (1.0, 0.2, 0.05, 0.3),  # the original work's block
        (0.3, 0.1, -0.08, 0.2),  # overhanging on the right
        (0.5, 0.1, 0.0, 0.225),
    ],
)  # full face: the closed form binds
def test_stable_set_holds_for_every_centred_pressure(mu, side, offset, bumper):
    """Inside the STABLE interval every pressure centred on the block sticks (random 3-point loads
    against the hand-derived cone test); just beyond it some load, centred or a single point, does not."""
    k_lo, k_hi, ok = (float(v) for v in m.stable_curvature_limits(mu, side, D, None, offset, bumper))
    assert ok and k_lo < 0 < k_hi
    y_lo, y_hi = max(-bumper / 2 - offset, -side / 2), min(bumper / 2 - offset, side / 2)
    x_face, axle_x = -side / 2, -side / 2 - D
    sticks = lambda pts, w, k: _cone_membership_reference(
        _bumper_wrench(pts, w, k, axle_x, offset),
        x_face,
        y_lo,
        y_hi,
        mu,
    )
    loads = _centred_loads(np.random.default_rng(1), side, side, 400)
    for k in (0.98 * k_lo, 0.98 * k_hi, 0.5 * k_hi):
        assert all(sticks(pts, w, k) for pts, w in loads), k
    # The centre load alone bounds right turns in closed form.
    assert -k_lo <= y_hi / ((D + side / 2) * side / 2 - y_hi * offset) + 1e-9 or y_hi >= side / 2

    # Beyond: either the closed form for point loads anywhere binds (far inside corner, checked in
    # NumPy), or some centred load on a 5 x 5 footprint grid (every centred triangle) fails.
    def closed_form(sign):
        y_end = y_lo if sign > 0 else y_hi
        slope = min(mu, (side / 2 - sign * y_end) / side)
        return sign * slope / (side / 2 - axle_x + slope * (side / 2 + sign * offset))

    g = np.linspace(-0.5, 0.5, 5) * side
    grid = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    tris = [grid[[i, j, q]] for i in range(25) for j in range(i + 1, 25) for q in range(j + 1, 25)]
    for k, sign in ((k_lo, -1), (k_hi, 1)):
        failed = k == pytest.approx(closed_form(sign), rel=1e-5)
        for tri in tris:
            if failed:
                break
            mat = np.vstack([tri.T, np.ones(3)])
            if abs(np.linalg.det(mat)) > 1e-12:
                w = np.linalg.solve(mat, [0.0, 0.0, 1.0])
                failed = bool(np.all(w >= -1e-12) and not sticks(tri, np.maximum(w, 0), 1.05 * k))
        assert failed, k


def test_offset_block_shrinks_the_stable_set():
    centred = m.stable_push_set(0.5, A, D, L, bumper_length=0.225)
    shifted = m.stable_push_set(0.5, A, D, L, offset=0.03, bumper_length=0.225)
    assert float(shifted["stable"]["kappa_max"]) < float(centred["stable"]["kappa_max"])
    off = m.stable_push_set(0.5, A, D, L, offset=0.2, bumper_length=0.225)  # block off the bumper line
    assert not bool(off["stable"]["feasible"])
    for offset in (0.2, -0.2):  # a corner exactly on the bumper's end: a contact of zero length
        corner = m.stable_push_set(0.5, A, D, L, offset=offset, bumper_length=0.3)
        assert not bool(corner["ellipsoid"]["feasible"]) and not bool(corner["stable"]["feasible"])
    frictionless = m.stable_push_set(0.0, A, D, L)  # only the straight push: no turn, R_min infinite
    for name in ("ellipsoid", "stable"):
        assert float(frictionless[name]["r_min"]) == math.inf, name


def test_geometry_errors_name_the_field():
    with pytest.raises(ValueError, match="mu_pusher"):
        m.check_push_geometry(-0.1, A, D, L)
    for c in (math.nan, -1.0, 0.0):  # the limit surface's length scale
        with pytest.raises(ValueError, match="c="):
            m.check_push_geometry(0.5, A, D, L, c=c)
    with pytest.raises(ValueError, match="side"):
        m.check_push_geometry(0.5, 0.0, D, L)
