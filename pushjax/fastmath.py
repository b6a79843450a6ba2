"""Sine and cosine in float32 that XLA vectorises on CPUs.

XLA's CPU backend lowers ``jnp.sin`` and ``jnp.cos`` to one scalar library call per element: on the
2-core CI CPU that is ~7 ns per element, against ~0.5 ns for ``exp`` or ``log``, so the trigonometry of
a rollout outweighs everything else in it. :func:`sincos` is plain arithmetic (a multiply-add range
reduction and two short polynomials), which XLA fuses and vectorises like any other elementwise op:
~1 ns per element for both values together.

    s, c = sincos(theta)      # float32 arrays shaped like theta

Range reduction: ``k = floor(x 2/pi + 1/2)`` quarter turns are taken off in three parts of pi/2
(Cody and Waite), leaving ``r`` in [-pi/4, pi/4]; then minimax polynomials for sin and cos on that
interval (degrees 7 and 8, the coefficients of Cephes' ``sinf`` and ``cosf``), swapped and signed by
``k mod 4``. Measured against float64 NumPy: under 1e-7 absolute error for ``|x| <= 1e4``, under
1e-6 for ``|x| <= 1e5`` (``k`` times the middle part of pi/2 rounds there). Beyond
``MAX_ARG`` the reduction is no longer exact (at 1e9 it would return values far outside [-1, 1]), so
larger inputs give NaN, as do NaN and infinite ones: this is for angles, not arbitrary arguments.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

# pi/2 in three parts; the first has 8 significant bits, so k * _PIO2_HI is exact for |k| < 2**16.
_PIO2_HI, _PIO2_MID, _PIO2_LO = 1.5703125, 4.837512969970703125e-4, 7.54978995489188216e-8
_TWO_OVER_PI = np.float32(2.0 / np.pi)
_SIN = (-1.6666654611e-1, 8.3321608736e-3, -1.9515295891e-4)
_COS = (4.166664568298827e-2, -1.388731625493765e-3, 2.443315711809948e-5)
MAX_ARG = 1e5  # |k| < 2**16 below this, where k * _PIO2_HI is exact


def sincos(x):
    """``(sin(x), cos(x))`` of ``x`` (radians), float32, elementwise (see the module docstring)."""
    x = jnp.asarray(x, jnp.float32)
    # floor(. + 1/2), not round: XLA's CPU round is a scalar call too.
    k = jnp.floor(x * _TWO_OVER_PI + 0.5)
    r = ((x - k * _PIO2_HI) - k * _PIO2_MID) - k * _PIO2_LO
    r2 = r * r
    s = r + r * r2 * (_SIN[0] + r2 * (_SIN[1] + r2 * _SIN[2]))
    c = 1.0 - 0.5 * r2 + r2 * r2 * (_COS[0] + r2 * (_COS[1] + r2 * _COS[2]))
    q = k - 4.0 * jnp.floor(0.25 * k)  # quadrant 0..3, in float (an int convert of NaN is undefined)
    odd = (q == 1.0) | (q == 3.0)
    s, c = jnp.where(odd, c, s), jnp.where(odd, s, c)
    s, c = jnp.where(q >= 2.0, -s, s), jnp.where((q == 1.0) | (q == 2.0), -c, c)
    ok = jnp.abs(x) <= MAX_ARG  # False for NaN too
    return jnp.where(ok, s, jnp.nan), jnp.where(ok, c, jnp.nan)


def jnp_sincos(x):
    """``(jnp.sin(x), jnp.cos(x))``: the backend's own functions (what GPU kernels use)."""
    return jnp.sin(x), jnp.cos(x)
