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


def _ack(service: str, seq: int, step: int, **kw):
    from driftgate.bus import messages as m

    return m.ClockAck(service=service, seq=seq, step=step, linked=True, **kw)


def test_a_silent_participant_is_waited_for_its_own_grace_then_no_longer():
    """The time master waits for a participant that has not answered the clock for the grace (on the
    wall clock), then moves on without it (False, counted, logged, the participant lagging) until
    it has caught up; a participant with a grace of its own (up's supervisor) is waited for that
    long while another's shorter grace expires without it."""
    import threading
    import time

    from driftgate.bus.clock import Conductor

    c = Conductor(participants=("gateway", "operator"), grace_s=0.05, grace_by_participant={"operator": 0.6})
    assert c.grace_of("gateway") == 0.05 and c.grace_of("operator") == 0.6 and c.grace_of("simulator") == 0.05
    for who in ("gateway", "operator"):
        c.on_ack(_ack(who, 1, 0, consumed={"sim/clock": 0}))
    # both silent at step 1: the gateway is given up after its 0.05 s, the operator after its 0.6 s
    c.own.publish("sim/clock")  # the master's clock message of step 1
    t0 = time.monotonic()
    assert c.wait_clock(1, "sim/clock") is False
    waited = time.monotonic() - t0
    assert 0.6 <= waited < 3.0, waited
    assert c.grace_expiries == 2 and c.peers["gateway"].lagging and c.peers["operator"].lagging
    assert c.log[0].startswith("step 1: gateway:") and "within 50 ms" in c.log[0], c.log
    assert c.log[1].startswith("step 1: operator:") and "within 600 ms" in c.log[1], c.log
    # caught up: waited for again
    for who in ("gateway", "operator"):
        c.on_ack(_ack(who, 2, 1, consumed={"sim/clock": 1}))
    assert c.wait_quiescent(1) is True and not c.peers["operator"].lagging and not c.peers["gateway"].lagging
    # the operator answers 0.3 s late (past the gateway's grace, within its own): waited for, no
    # expiry, and the wait is the longest on record, with whom it waited for
    c.own.publish("sim/clock")
    c.on_ack(_ack("gateway", 3, 2, consumed={"sim/clock": 2}))
    late = threading.Timer(0.3, lambda: c.on_ack(_ack("operator", 3, 2, consumed={"sim/clock": 2})))
    late.start()
    try:
        assert c.wait_clock(2, "sim/clock") is True
    finally:
        late.join()
    assert c.grace_expiries == 2 and c.longest_wait_for == "operator" and 0.3 <= c.longest_wait_s < 0.6


def test_a_participant_without_a_grace_of_its_own_has_the_default_one():
    import time

    from driftgate.bus.clock import Conductor

    c = Conductor(participants=("controller",), grace_s=0.05)
    c.on_ack(_ack("controller", 1, 0, consumed={"sim/clock": 0}))
    t0 = time.monotonic()
    assert c.wait_clock(1, "sim/clock") is False
    assert 0.05 <= time.monotonic() - t0 < 0.5
    assert c.grace_expiries == 1 and c.peers["controller"].lagging and "within 50 ms" in c.log[0]
