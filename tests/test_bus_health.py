"""bus/health.py: pure staleness checks and counters (simulated clock)."""

from __future__ import annotations

import pytest

from driftgate.bus import health as h
from driftgate.bus import messages as m

MS = 1_000_000


def test_staleness_transitions():
    s = h.Staleness(0.03)
    assert s.is_stale(0) and s.age_s(0) == float("inf")  # never seen
    s.update(100 * MS)
    assert not s.is_stale(100 * MS)
    assert not s.is_stale(130 * MS)  # exactly at the limit: still fresh
    assert s.is_stale(130 * MS + 1)
    assert s.age_s(115 * MS) == pytest.approx(0.015)
    s.update(90 * MS)  # older sample ignored
    assert s.last_ns == 100 * MS
    s.update(140 * MS)
    assert not s.is_stale(160 * MS)
    s.reset()
    assert s.is_stale(160 * MS)
    with pytest.raises(ValueError):
        h.Staleness(0.0)


def test_staleness_set_uses_key_table():
    ss = h.StalenessSet(["ins/state", "health/gateway", "operator/arm"], limits_s={"operator/arm": 1.0})
    assert ss.checks["ins/state"].limit_ns == 30 * MS
    assert ss.checks["health/gateway"].limit_ns == 500 * MS
    assert ss.checks["operator/arm"].limit_ns == 1000 * MS
    assert ss.stale(0) == ["ins/state", "health/gateway", "operator/arm"]
    for n in ss.checks:
        ss.update(n, 0)
    assert ss.stale(40 * MS) == ["ins/state"]
    with pytest.raises(ValueError):
        h.StalenessSet(["can/vehicle"])  # event stream: no limit in the table
    with pytest.raises(KeyError):
        h.StalenessSet(["nope"])


def test_error_counters_and_decode_counted():
    e = h.ErrorCounters()
    assert h.decode_counted("ins/state", m.encode(m.InsState(seq=3)), e).seq == 3
    assert h.decode_counted("ins/state", b"\x00garbage", e) is None
    assert h.decode_counted("ins/state", m.encode(m.Heartbeat()), e) is None
    assert e["decode/ins/state"] == 2 and e.total == 2
    e.count("crc", 3)
    assert e.snapshot() == {"decode/ins/state": 2, "crc": 3}


def test_latency_window_percentiles_and_wraparound():
    from driftgate.bus.service import LatencyWindow

    w = LatencyWindow(n=4)
    assert w.text() == ""
    for ms in (1, 2, 3, 4, 100):  # the 1 ms sample is overwritten by the fifth
        w.add(ms * 1_000_000)
    # window (2, 3, 4, 100) ms: median 3.5, p99 by linear interpolation 97.12, max 100
    assert w.text() == "lat_ms p50/p99/max=3.500/97.120/100.000 (n=4)"
    assert w.text("step_ms") == "step_ms p50/p99/max=3.500/97.120/100.000 (n=4)"
    from driftgate.monitor.rerun_bridge import _health_latency

    # the controller's note carries both; the health table shows the stage's (the first)
    assert _health_latency(f"steps=9 {w.text()} {w.text('step_ms')}") == "3.50 / 97.12"
