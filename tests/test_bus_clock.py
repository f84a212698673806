"""bus/clock.py's PeriodicTimer against its definition (the grid k * period + phase)."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from driftgate.bus.clock import PeriodicTimer


def reference_due(period: int, phase: int, times: list[int]) -> list[bool]:
    """Fires once per grid point reached; the first call at the first grid point at or after it;
    after a jump over several points once, then the next point after the call's time."""
    nxt, out = None, []
    for t in times:
        if nxt is None:
            k, r = divmod(t - phase, period)
            nxt = t if r == 0 else (k + 1) * period + phase
        if t < nxt:
            out.append(False)
            continue
        k, _ = divmod(t - phase, period)
        nxt = (k + 1) * period + phase
        out.append(True)
    return out


@settings(max_examples=300, deadline=None)
@given(period=st.integers(1, 50), phase=st.integers(-100, 100), start=st.integers(-500, 500),
       steps=st.lists(st.integers(0, 120), min_size=1, max_size=60))
def test_periodic_timer_fires_on_its_grid(period, phase, start, steps):
    times, t = [], start
    for d in steps:  # non-decreasing: on the grid, between points, and jumps over several
        t += d
        times.append(t)
    timer = PeriodicTimer(period, phase)
    assert [timer.due(x) for x in times] == reference_due(period, phase % period, times)


def test_periodic_timer_on_the_grid_and_after_a_jump():
    timer = PeriodicTimer(10, 3)
    assert [timer.due(t) for t in (0, 3, 5, 13, 13, 23, 57, 60, 63)] == \
        [False, True, False, True, False, True, True, False, True]
