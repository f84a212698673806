"""controller/pyops.py: Python's min, max and math.hypot compiled, bit for bit (the compiled drift
step reproduces the Python it replaced exactly)."""

from __future__ import annotations

import math
import struct
import sys

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from driftgate.controller.pyops import hypot, pmax, pmin

_ANY = st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=True)


def _bits(x: float) -> bytes:
    return struct.pack("<d", x)


@settings(max_examples=2000, deadline=None)
@given(_ANY, _ANY)
def test_min_max_are_pythons(a, b):
    """NaN and signed zeros included: min/max return the first argument unless the second compares
    strictly smaller / larger."""
    assert _bits(pmin(a, b)) == _bits(min(a, b))
    assert _bits(pmax(a, b)) == _bits(max(a, b))


def test_min_max_hand_cases():
    assert _bits(pmax(-0.0, 0.0)) == _bits(-0.0) and _bits(pmax(0.0, -0.0)) == _bits(0.0)
    assert math.isnan(pmin(math.nan, 1.0)) and pmin(1.0, math.nan) == 1.0


@pytest.mark.skipif(sys.version_info[:2] != (3, 11), reason="CPython 3.11's algorithm (later versions changed it)")
@settings(max_examples=5000, deadline=None)
@given(_ANY, _ANY)
def test_hypot_is_cpython_311s(x, y):
    ref = math.hypot(x, y)
    got = hypot(x, y)
    assert (math.isnan(got) and math.isnan(ref)) or _bits(got) == _bits(ref)


@settings(max_examples=2000, deadline=None)
@given(st.floats(-1e6, 1e6), st.floats(-1e6, 1e6))
def test_hypot_is_within_an_ulp_of_the_exact_norm(x, y):
    """On any Python: correctly rounded or next to it (the exact value from integer arithmetic)."""
    from fractions import Fraction

    got = hypot(x, y)
    exact2 = Fraction(x) ** 2 + Fraction(y) ** 2
    lo, hi = math.nextafter(got, 0.0), math.nextafter(got, math.inf)
    assert Fraction(lo) ** 2 <= exact2 <= Fraction(hi) ** 2


def test_hypot_hand_cases():
    assert hypot(3.0, 4.0) == 5.0 and hypot(-5.0, 12.0) == 13.0
    assert hypot(math.inf, math.nan) == math.inf and math.isnan(hypot(math.nan, 1.0))
    assert hypot(0.0, -0.0) == 0.0 and hypot(1.7e308, 1.7e308) == math.inf
    assert hypot(5e-324, 5e-324) == 5e-324  # deep in the subnormals: the divided branch
