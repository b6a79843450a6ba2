"""Quasi-static mechanics of stable pushing with a flat bumper (thesis section 4.3).

Frames and units. Block frame: origin at the block's centre of friction, x along the push (the car's
heading), y to the car's left; lengths in m, angles in rad, forces normalised so that the ground's
maximum friction force mu N is 1. The bumper face touches the block face at ``x = -depth / 2``. The car
is a rear-axle bicycle whose rear axle sits ``axle_to_face`` m behind that face; it drives with path
curvature ``kappa`` (1/m, positive = left turn) of the rear axle, so its steering is
``atan(wheelbase * kappa)``. Working in curvature keeps the straight push (kappa = 0) regular.

Pieces:

* limit-surface size ``c = m_max / (mu N)`` (closed forms for a square, rectangle, disk; any pressure on
  a grid or on points by numerical integration);
* the ellipsoidal limit surface (thesis eq. 4.14) and its wrench <-> body-twist maps;
* the composite wrench cone of the bumper/block line contact (friction cones at the two ends);
* the stable push set: the curvature interval for which the block stays fixed on the bumper, by the
  ellipsoid (needs the pressure, through c) and by a conservative Lynch-Mason STABLE bound that holds
  for any pressure distribution on the block's footprint centred on the block, also when the block
  overhangs the bumper's end.

Every function is pure ``jax.numpy`` on scalars or arrays, so it jits and vmaps over parameters.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

_SQRT2 = math.sqrt(2.0)
_SQUARE_FACTOR = (_SQRT2 + math.log(1.0 + _SQRT2)) / 6.0  # c / side for a uniform square


# --------------------------------------------------------------------------------------------------
# Limit-surface size c = m_max / (mu N): pressure-weighted mean distance from the centre of friction.


def c_square(side):
    """c (m) of uniform pressure on a square of ``side`` m: ``side (sqrt 2 + ln(1 + sqrt 2)) / 6``."""
    return _SQUARE_FACTOR * jnp.asarray(side)


def c_rectangle(width, depth):
    """c (m) of uniform pressure on a ``width`` x ``depth`` m rectangle (closed form).

    Mean of r over [0, A] x [0, B] (A, B half sides, D = hypot(A, B)) is
    ``(2 A B D + A^3 ln((B + D) / A) + B^3 ln((A + D) / B)) / (6 A B)``.
    """
    a = 0.5 * jnp.asarray(width, dtype=float)
    b = 0.5 * jnp.asarray(depth, dtype=float)
    thin = (a == 0) | (b == 0)  # a rod: the mean distance along it, half its half-length
    a_s, b_s = jnp.where(thin, 1.0, a), jnp.where(thin, 1.0, b)  # keeps the closed form (and its grad) finite
    d = jnp.hypot(a_s, b_s)
    full = (2.0 * a_s * b_s * d + a_s**3 * jnp.log((b_s + d) / a_s) + b_s**3 * jnp.log((a_s + d) / b_s)) / (
        6.0 * a_s * b_s
    )
    return jnp.where(thin, 0.5 * (a + b), full)


def c_disk(radius):
    """c (m) of uniform pressure on a disk of ``radius`` m: ``2 R / 3``."""
    return 2.0 * jnp.asarray(radius) / 3.0


def c_points(points, weights):
    """c (m) of point supports ``points (N, 2)`` m with normal loads ``weights (N,)`` (any scale).

    The centre of friction is the load-weighted centroid; c is the load-weighted mean distance to it.
    """
    w = jnp.asarray(weights)
    p = jnp.asarray(points)
    centre = jnp.sum(w[:, None] * p, axis=0) / jnp.sum(w)
    return jnp.sum(w * jnp.linalg.norm(p - centre, axis=-1)) / jnp.sum(w)


def c_grid(pressure, width, depth):
    """c (m) of a pressure map ``pressure (ny, nx)`` on a ``width`` (y) x ``depth`` (x) m rectangle.

    Midpoint-rule integration: each entry is the mean pressure of its cell (any scale, >= 0).
    """
    pressure = jnp.asarray(pressure)
    ny, nx = pressure.shape
    xs = (jnp.arange(nx) + 0.5) / nx * depth - 0.5 * depth
    ys = (jnp.arange(ny) + 0.5) / ny * width - 0.5 * width
    gx, gy = jnp.meshgrid(xs, ys)
    return c_points(jnp.stack([gx.ravel(), gy.ravel()], axis=-1), pressure.ravel())


def rotation_centre_distance(c, offset):
    """Distance (m) from the centre of friction to the centre of rotation for a point push.

    A force through the block at lateral ``offset`` m from the centre makes it rotate about a point
    ``c^2 / offset`` m from the centre on the other side (ellipsoidal limit surface).
    """
    return jnp.asarray(c) ** 2 / jnp.asarray(offset)


# --------------------------------------------------------------------------------------------------
# Ellipsoidal limit surface  fx^2 / f_max^2 + fy^2 / f_max^2 + m^2 / m_max^2 = 1  (thesis eq. 4.14).


def limit_surface_value(wrench, f_max, m_max):
    """Left side of eq. 4.14 for ``wrench (..., 3)`` = (fx N, fy N, m N m): 1 on the surface."""
    w = jnp.asarray(wrench)
    return (w[..., 0] ** 2 + w[..., 1] ** 2) / f_max**2 + w[..., 2] ** 2 / m_max**2


def wrench_to_twist(wrench, f_max, m_max):
    """Unit body twist direction ``(vx, vy, omega * c) (..., 3)`` of the block sliding under ``wrench``.

    The twist is normal to the limit surface at the wrench (maximum dissipation); its magnitude is not
    fixed by quasi-static mechanics, so the result is scaled to unit length with omega multiplied by
    ``c = m_max / f_max`` (units of m/s throughout). Divide component 2 by c to get omega.
    """
    w = jnp.asarray(wrench)
    c = m_max / f_max
    g = jnp.stack([w[..., 0] / f_max**2, w[..., 1] / f_max**2, c * w[..., 2] / m_max**2], axis=-1)
    return g / jnp.linalg.norm(g, axis=-1, keepdims=True)


def twist_to_wrench(twist, f_max, m_max):
    """The friction-opposing wrench on the limit surface whose normal is body ``twist (..., 3)``.

    ``twist`` = (vx m/s, vy m/s, omega rad/s), not all zero. Returns (fx, fy, m) with eq. 4.14 = 1.
    """
    t = jnp.asarray(twist)
    w = jnp.stack([f_max**2 * t[..., 0], f_max**2 * t[..., 1], m_max**2 * t[..., 2]], axis=-1)
    return w / jnp.sqrt(limit_surface_value(w, f_max, m_max))[..., None]


# --------------------------------------------------------------------------------------------------
# Composite wrench cone of the line contact.


def line_contact_cone(x_face, y_lo, y_hi, mu):
    """Generators ``(4, 3)`` of the composite wrench cone of a flat pusher on the block face.

    The pusher touches the face ``x = x_face`` (m, block frame) along ``[y_lo, y_hi]`` and pushes in +x;
    each end carries a friction cone of half-angle ``atan(mu)``. Rows: wrenches (fx, fy, m about the
    block centre) of the unit-normal forces (1, +-mu) at the two ends, ordered around the cone.
    """

    def w(y, s):
        return jnp.stack([jnp.ones_like(y), s * mu, x_face * s * mu - y])

    y_lo, y_hi, mu, x_face = (jnp.asarray(v, dtype=float) for v in (y_lo, y_hi, mu, x_face))
    return jnp.stack([w(y_lo, 1.0), w(y_hi, 1.0), w(y_hi, -1.0), w(y_lo, -1.0)])


def cone_facets(generators):
    """Inward facet normals ``(6, 3)`` of the convex cone spanned by ``generators (4, 3)``.

    Every pair of generators gives a candidate plane; it is a facet when the other two generators lie
    on one side of it. Non-facet pairs get a zero normal (their constraint always holds).
    """
    pairs = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    normals = []
    for i, j in pairs:
        n = jnp.cross(generators[i], generators[j])
        others = jnp.stack([generators[k] for k in range(4) if k not in (i, j)]) @ n
        scale = jnp.max(jnp.abs(others)) + 1e-30
        sign = jnp.where(jnp.sum(others) >= 0.0, 1.0, -1.0)
        facet = jnp.all(sign * others >= -1e-9 * scale)
        normals.append(jnp.where(facet, sign * n, 0.0))
    return jnp.stack(normals)


def in_wrench_cone(wrench, generators, tol=1e-9):
    """True where ``wrench (..., 3)`` lies in the cone of ``generators (4, 3)`` (relative ``tol``)."""
    n = cone_facets(generators)
    w = jnp.asarray(wrench)
    d = w @ n.T
    return jnp.all(d >= -tol * jnp.linalg.norm(w, axis=-1, keepdims=True) * jnp.linalg.norm(n, axis=-1), axis=-1)


# --------------------------------------------------------------------------------------------------
# The car pushing the block: curvature -> block twist, and the stable curvature interval.


def contact_segment(side, offset, bumper_length):
    """Contact segment ``(y_lo, y_hi)`` m in the block frame for a block of ``side`` m whose centre
    sits ``offset`` m left of the car axis, on a bumper ``bumper_length`` m long centred on the axis."""
    half = 0.5 * side
    return (jnp.maximum(-0.5 * bumper_length - offset, -half), jnp.minimum(0.5 * bumper_length - offset, half))


def block_twist(kappa, axle_x, offset=0.0):
    """Block body twist ``(vx, vy, omega) (..., 3)`` per unit rear-axle speed, for curvature ``kappa``.

    ``axle_x`` < 0 is the rear axle's x in the block frame; ``offset`` the block centre's lateral
    position on the car (m). The car (and the glued block) rotates about ``(axle_x, 1/kappa - offset)``.
    """
    kappa = jnp.asarray(kappa, dtype=float)
    return jnp.stack([1.0 - kappa * offset, -kappa * axle_x * jnp.ones_like(kappa), kappa], axis=-1)


def _interval_from_linear(a, b):
    """Curvatures with ``a_i + b_i kappa >= 0`` for all i: returns (kappa_min, kappa_max, feasible)."""
    tiny = 1e-12
    neg, pos = b < -tiny, b > tiny
    bound = -a / jnp.where(jnp.abs(b) > tiny, b, 1.0)
    k_max = jnp.min(jnp.where(neg, bound, jnp.inf))
    k_min = jnp.max(jnp.where(pos, bound, -jnp.inf))
    flat_ok = jnp.all(jnp.where(neg | pos, True, a >= -1e-12))
    return k_min, k_max, flat_ok & (k_min <= k_max)


def ellipsoid_curvature_limits(c, mu, side, axle_to_face, depth=None, offset=0.0, bumper_length=jnp.inf):
    """Stable rear-axle curvature interval by the ellipsoidal limit surface.

    The block rides with the car iff the wrench whose limit-surface normal is the block's twist lies in
    the composite wrench cone. With f_max = 1 and m_max = c that wrench is ``(vx, vy, c^2 omega)``,
    linear in kappa, so each cone facet bounds kappa on one side.

    Args (m unless noted): c: limit-surface size; mu: bumper-block friction; side: block width along
    the bumper; axle_to_face: rear axle to bumper face; depth: block length along the push (default
    side); offset: block centre left of the car axis; bumper_length: default unbounded.
    Returns ``(kappa_min, kappa_max, feasible)`` in 1/m (kappa_min <= 0 <= kappa_max when feasible).
    """
    depth = side if depth is None else depth
    y_lo, y_hi = contact_segment(side, offset, bumper_length)
    x_face = -0.5 * jnp.asarray(depth)
    axle_x = x_face - axle_to_face
    n = cone_facets(line_contact_cone(x_face, y_lo, y_hi, mu))
    # n . (1 - k e, -k axle_x, c^2 k) >= 0  ->  a + b k >= 0
    a = n[:, 0]
    b = -n[:, 0] * offset - n[:, 1] * axle_x + n[:, 2] * jnp.asarray(c) ** 2
    k_min, k_max, ok = _interval_from_linear(a, b)
    # A contact of zero length (a corner on the bumper's end) holds nothing; and, as for the stable
    # bound, the set is feasible only when the straight push is in it.
    return k_min, k_max, ok & (y_hi > y_lo) & (k_min <= 0.0) & (k_max >= 0.0)


def stable_curvature_limits(mu, side, axle_to_face, depth=None, offset=0.0, bumper_length=jnp.inf, grid: int = 5):
    """Conservative stable curvature interval for any pressure on the block (Lynch-Mason STABLE).

    With the pressure unknown, the ground friction on the block can act anywhere on its footprint.
    Two bounds are intersected:

    * **Point loads anywhere** (a closed form). For every footprint point ``p`` the block must not
      slide on the bumper (``p`` moves inside the contact friction cone, ``|v_t| <= mu v_n``) nor
      rotate off about the contact's far end (``p``'s line of motion crosses the contact segment).
      Both are tightest at the block's far corner on the inside of the turn:
      ``kappa_max = s / (depth/2 - axle_x + s (side/2 + offset))`` with ``s = min(mu, slope)``, and
      the mirror image for right turns. For a centred full-face contact this is
      ``R_min = side/2 + (axle_to_face + depth) max(1, 1/mu)``, Lynch and Mason's bound.
    * **Any pressure centred on the block** (a linear programme). When the block overhangs the
      bumper, a load on the overhang alone could not be pushed even straight, so the closed form
      above is no bound there; what holds is that the pressure's centre is the block's centre (its
      centre of mass). The bumper must then supply ``sum_i l_i w(p_i)`` for every load ``l >= 0`` on
      footprint points with ``sum_i l_i p_i = 0``, where ``w(p)`` is the unit wrench along ``p``'s
      velocity. For each cone facet ``n`` that holds iff some ``a`` in R^2 has
      ``a . p <= n . w(p)`` at every point (LP duality), a 2-D feasibility test done exactly at the
      pairwise vertices on a ``grid x grid`` sample of the footprint (corners included), and
      bisected in kappa. For a full-face contact it never binds before the closed form.

    Arguments and return as :func:`ellipsoid_curvature_limits`; ``grid`` (static, >= 2) is the
    footprint sampling of the second bound.
    """
    depth = side if depth is None else depth
    side, depth, mu, offset = (jnp.asarray(v, dtype=float) for v in (side, depth, mu, offset))
    y_lo, y_hi = contact_segment(side, offset, bumper_length)
    half_w, half_d = 0.5 * side, 0.5 * depth
    axle_x = -half_d - axle_to_face
    s_left = jnp.minimum(mu, (half_w - y_lo) / depth)
    s_right = jnp.minimum(mu, (y_hi + half_w) / depth)
    k_max = s_left / (half_d - axle_x + s_left * (half_w + offset))
    k_min = -s_right / (half_d - axle_x + s_right * (half_w - offset))
    holds = _centred_pressure_test(mu, side, depth, axle_x, offset, y_lo, y_hi, grid)
    k_max, k_min = _bisect_stable(holds, k_max), _bisect_stable(holds, k_min)
    # A straight push must be stable too: the push line through the centre crosses the contact.
    feasible = (y_lo <= 0.0) & (y_hi >= 0.0) & (y_hi > y_lo)
    return k_min, k_max, feasible


def _centred_pressure_test(mu, side, depth, axle_x, offset, y_lo, y_hi, grid: int):
    """``holds(kappa) -> bool``: whether every footprint pressure centred on the block sticks at
    rear-axle curvature ``kappa`` (see :func:`stable_curvature_limits`)."""
    if grid < 2:
        raise ValueError(f"grid={grid} must be >= 2 footprint samples per side")
    u = jnp.linspace(-0.5, 0.5, grid)
    gx, gy = jnp.meshgrid(u * depth, u * side)
    pts = jnp.stack([gx.ravel(), gy.ravel()], axis=-1)  # (M, 2) m, block frame
    i, k = jnp.triu_indices(pts.shape[0], 1)  # static pairs of constraints -> candidate vertices
    det = pts[i, 0] * pts[k, 1] - pts[i, 1] * pts[k, 0]
    usable = jnp.abs(det) > 1e-12 * (side * depth)
    det = jnp.where(usable, det, 1.0)
    normals = cone_facets(line_contact_cone(-0.5 * depth, y_lo, y_hi, mu))  # (6, 3)

    def holds(kappa):
        vx, vy, w = block_twist(kappa, axle_x, offset)
        vel = jnp.stack([vx - w * pts[:, 1], vy + w * pts[:, 0]], axis=-1)
        unit = vel / (jnp.linalg.norm(vel, axis=-1, keepdims=True) + 1e-30)
        wrench = jnp.concatenate([unit, (pts[:, 0] * unit[:, 1] - pts[:, 1] * unit[:, 0])[:, None]], -1)
        f = wrench @ normals.T  # (M, 6): n_j . w(p_i)
        # vertex a of {a : a . p_i <= f_i} through constraints i and k, per facet
        ax = (f[i] * pts[k, 1, None] - f[k] * pts[i, 1, None]) / det[:, None]
        ay = (pts[i, 0, None] * f[k] - pts[k, 0, None] * f[i]) / det[:, None]
        slack = pts[:, 0, None, None] * ax + pts[:, 1, None, None] * ay - f[:, None, :]  # (M, pairs, 6)
        vertex_ok = usable[:, None] & (jnp.max(slack, axis=0) <= 1e-9)
        return jnp.all(jnp.any(vertex_ok, axis=0) | jnp.all(f >= -1e-9, axis=0))

    return holds


def _bisect_stable(holds, bound, iters: int = 40):
    """The largest curvature of the same sign as ``bound`` and no larger in size for which
    ``holds`` (assumed to hold on an interval from 0): ``bound`` itself when it holds there."""

    def body(_, lo_hi):
        lo, hi = lo_hi
        mid = 0.5 * (lo + hi)
        ok = holds(mid)
        return jnp.where(ok, mid, lo), jnp.where(ok, hi, mid)

    lo, _ = jax.lax.fori_loop(0, iters, body, (jnp.zeros_like(bound), bound))
    return jnp.where(holds(bound), bound, lo)


def steering_limits(kappa_min, kappa_max, wheelbase):
    """Steering interval ``(delta_min, delta_max)`` rad for a rear-axle curvature interval (1/m)."""
    return jnp.arctan(wheelbase * kappa_min), jnp.arctan(wheelbase * kappa_max)


@jax.jit
def stable_push_set(mu, side, axle_to_face, wheelbase, c=None, offset=0.0, bumper_length=jnp.inf):
    """Both stable sets for the car, as a dict of arrays (vmappable over any argument).

    ``c`` defaults to uniform pressure on the square block. Keys: ``c``, and for ``ellipsoid`` and
    ``stable``: ``kappa_min``, ``kappa_max`` (1/m), ``delta_min``, ``delta_max`` (rad), ``r_min`` (m,
    the rear-axle radius both turns can reach) and ``feasible``.
    """
    c = c_square(side) if c is None else jnp.asarray(c, dtype=float)
    out = {"c": c}
    for name, (k_lo, k_hi, ok) in (
        ("ellipsoid", ellipsoid_curvature_limits(c, mu, side, axle_to_face, None, offset, bumper_length)),
        ("stable", stable_curvature_limits(mu, side, axle_to_face, None, offset, bumper_length)),
    ):
        d_lo, d_hi = steering_limits(k_lo, k_hi, wheelbase)
        out[name] = {
            "kappa_min": k_lo,
            "kappa_max": k_hi,
            "delta_min": d_lo,
            "delta_max": d_hi,
            "r_min": _radius(jnp.minimum(k_hi, -k_lo)),
            "feasible": ok,
        }
    return out


def _radius(kappa):
    """1 / kappa for kappa > 0; inf otherwise (no turn, or -0.0 from a zero interval)."""
    kappa = jnp.asarray(kappa)
    return jnp.where(kappa > 0.0, 1.0 / jnp.where(kappa > 0.0, kappa, 1.0), jnp.inf)


def check_push_geometry(mu, side, axle_to_face, wheelbase, offset=0.0, bumper_length=None, c=None) -> None:
    """Raises ValueError naming the field when concrete push-geometry inputs are out of range
    (``c``, the limit surface's length scale, when given: a finite number > 0 m)."""
    if c is not None and not (math.isfinite(float(c)) and float(c) > 0.0):
        raise ValueError(f"c={c} must be a finite number > 0 m (the limit surface's length scale)")
    checks = [
        ("mu_pusher", mu, 0.0),
        ("side", side, 0.0),
        ("wheelbase", wheelbase, 0.0),
        ("axle_to_face", axle_to_face, -1e-300),
    ]
    for name, value, lo in checks:
        if not math.isfinite(float(value)) or float(value) <= lo:
            raise ValueError(
                f"{name}={value} must be a finite number > {max(lo, 0.0)}" + (" m" if name != "mu_pusher" else "")
            )
    if bumper_length is not None and not float(bumper_length) > 0.0:
        raise ValueError(f"bumper_length={bumper_length} must be > 0 m")
    if not math.isfinite(float(offset)):
        raise ValueError(f"offset={offset} must be finite")
