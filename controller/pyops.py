"""Python's own float operations, compiled: min, max and math.hypot bit for bit in numba.

The controller's compiled core (drift.drift_step) replaced Python code whose results it must
reproduce exactly (the figures of the README were measured on that code): Python's min/max return
the first argument unless the second compares strictly smaller/larger (NaN and -0.0 included), and
CPython's math.hypot is not the C library's hypot (numba's math.hypot): it sums the squares in
double-double and corrects the square root once, which differs from glibc's hypot in ~0.6 % of
the force pairs the friction estimator sees.
"""

from __future__ import annotations

import math

from numba import njit

_SPLIT = 134217729.0  # 2**27 + 1: Dekker's splitter for 53-bit doubles


@njit(cache=True)
def pmin(a, b):  # Python's min(a, b)
    return b if b < a else a


@njit(cache=True)
def pmax(a, b):  # Python's max(a, b)
    return b if b > a else a


@njit(cache=True)
def _square(x):
    """x*x as an exact double-double (hi, lo) (Dekker's product)."""
    t = x * _SPLIT
    hi = t - (t - x)
    lo = x - hi
    p = x * x
    return p, ((hi * hi - p) + 2.0 * hi * lo) + lo * lo


@njit(cache=True)
def _norm_scaled(x, y, scale):
    """CPython's vector_norm over two non-negative finite coordinates at a power-of-two scale."""
    csum = 1.0
    frac1 = 0.0
    frac2 = 0.0
    for v in (x * scale, y * scale):  # lossless scaling
        ph, pl = _square(v)
        s = csum + ph
        frac2 += (csum - s) + ph
        csum = s
        frac1 += pl
    h = math.sqrt(csum - 1.0 + (frac1 + frac2))
    ph, pl = _square(h)  # the differential correction on csum - h**2
    ph, pl = -ph, -pl
    s = csum + ph
    frac2 += (csum - s) + ph
    csum = s
    frac1 += pl
    h += (csum - 1.0 + (frac1 + frac2)) / (2.0 * h)
    return h / scale


@njit(cache=True)
def hypot(x, y):
    """math.hypot(x, y) as CPython 3.11 computes it (Modules/mathmodule.c, vector_norm)."""
    x = abs(x)
    y = abs(y)
    if math.isinf(x) or math.isinf(y):
        return math.inf
    if math.isnan(x) or math.isnan(y):
        return math.nan
    mx = y if y > x else x
    if mx == 0.0:
        return mx
    _, e = math.frexp(mx)
    if e >= -1023:
        return _norm_scaled(x, y, math.ldexp(1.0, -e))
    # deep in the subnormals, where 2**-e would overflow: divided by the larger one instead
    csum = 1.0
    frac = 0.0
    for v in (x, y):
        v = (v / mx) * (v / mx)
        old = csum
        csum += v
        frac += (old - csum) + v
    return mx * math.sqrt(csum - 1.0 + frac)
