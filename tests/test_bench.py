"""`driftgate bench plant` runs end to end and reports consistent numbers (tiny spans:
the benchmark's values are printed for humans, not asserted against a clock)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from driftgate.simulator.bench import bench_plant


def test_bench_plant_reports_rtf_and_ratios(capsys):
    res = bench_plant(seconds=0.5, baseline_seconds=0.03)
    out = capsys.readouterr().out
    assert "RK4 / solve_ivp" in out and "x real time" in out
    for name in ("rk4", "dopri"):
        r = res[name]
        assert r["sim_s"] == pytest.approx(0.5, abs=0.011)
        assert math.isfinite(r["rtf"]) and r["rtf"] > 0
    assert res["rk4"]["nfev"] == round(4 * res["rk4"]["sim_s"] / 1e-3)
    assert res["dopri"]["nfev"] >= 6 * res["dopri"]["sim_s"] / 1e-3  # >= one 6-stage step per tick
    base = res["solve_ivp_pure_python"]
    assert base["sim_s"] == pytest.approx(0.03) and base["nfev"] > 0
    # the baseline integrated the recorded manoeuvre: it lands on the next recorded state
    assert base["max_speed_dev_mps"] < 0.05
    assert res["rk4_over_solve_ivp"] == pytest.approx(res["rk4"]["rtf"] / base["rtf"])


def test_bench_plant_rejects_nonpositive_spans():
    with pytest.raises(ValueError, match="positive"):
        bench_plant(seconds=0.0)


def test_bench_controller_replays_and_the_per_step_minimum():
    from driftgate.simulator.bench_controller import replay_timings

    r = replay_timings(max_steps=1400, repeats=3)
    assert len(r["replays"]) == 3 and r["steps"] > 50
    assert {x["steps"] for x in r["replays"]} == {r["per_step_min"]["steps"]} == {r["steps"]}
    for q in ("p50_us", "p99_us", "max_us"):  # a step's minimum is at most what any replay took
        assert 0 < r["per_step_min"][q] <= min(x[q] for x in r["replays"])


def test_hit_stats_counts_the_steps_the_machine_slowed():
    """A replay against its steps' own costs: the steps more than 10 us over theirs are the hit ones
    (11 us over is hit, 10 us over and faster ones are not), with their excess's median and p90."""
    from driftgate.simulator.bench_controller import hit_stats

    own = np.full(10, 50.0)
    t = own + np.array([0.0, 0.5, 10.0, 11.0, 0.0, 30.0, 0.0, 0.0, 90.0, 0.0])
    r = hit_stats(t, own)
    assert r["hit_fraction"] == pytest.approx(0.3)
    assert r["hit_excess_p50_us"] == pytest.approx(30.0)
    assert r["hit_excess_p90_us"] == pytest.approx(np.percentile([11.0, 30.0, 90.0], 90))
    assert hit_stats(own, own) == {"hit_fraction": 0.0, "hit_excess_p50_us": 0.0, "hit_excess_p90_us": 0.0}
    # the replays' own numbers: every replay's hit fraction is a fraction of its steps
    from driftgate.simulator.bench_controller import replay_timings

    rr = replay_timings(max_steps=1400, repeats=2)
    for x in rr["replays"]:
        assert 0.0 <= x["hit_fraction"] <= 1.0 and x["hit_excess_p90_us"] >= x["hit_excess_p50_us"] >= 0.0


def test_cold_cache_timings_evicts_before_every_nth_input():
    """The eviction runs before every 10th input: about a tenth of the drift steps are measured
    cold, each against its own warm cost (numbers, not a timing assertion)."""
    from driftgate.simulator import bench_controller as bc

    r = bc.cold_cache_timings(evict_mib=1.0, every=10, max_steps=1400, repeats=2)
    sc, world, inputs = bc._record(1400)
    drift = bc.replay_timings(max_steps=1400)["steps"]
    assert abs(r["steps"] - drift / 10) <= 2 and r["evict_mib"] == 1.0
    assert np.isfinite(r["excess_p50_us"]) and r["excess_p99_us"] >= r["excess_p50_us"] and r["own_p50_us"] > 0.0
    buf = np.ones(64)
    bc._touch(buf)  # one value per 64-byte line (8 float64) read and written, the others untouched
    assert np.all(buf[::8] < 1e-290) and np.all(np.delete(buf, np.arange(0, 64, 8)) == 1.0)
    times, cold = bc._replay(world, inputs, False, evict=np.ones(1024), every=10)
    assert times.shape == cold.shape and 0 < cold.sum() < cold.size


def test_machine_interruptions_counts_the_gaps_of_a_busy_loop():
    from driftgate.simulator.bench_controller import gap_stats, machine_interruptions

    # a fake clock: 1 us per reading, with two gaps (25 us and 40 us) the machine took
    stamps = iter([0, 1_000, 2_000, 27_000, 28_000, 68_000, 69_000, 70_000, 2_000_000])
    r = machine_interruptions(duration_s=0.0015, threshold_ns=10_000, clock=lambda: next(stamps))
    # the loop ended at the first reading past 1.5 ms: 2 ms; the last 1.93 ms gap counts too
    assert r["per_s"] == pytest.approx(3 / 2e-3)
    assert r["max_us"] == pytest.approx(1930.0)
    assert r["mean_us"] == pytest.approx((25 + 40 + 1930) / 3)
    assert r["busy_fraction"] == pytest.approx((25_000 + 40_000 + 1_930_000) / 2e6)
    quiet = gap_stats([], 1_000_000_000)
    assert quiet == {"per_s": 0.0, "mean_us": 0.0, "max_us": 0.0, "busy_fraction": 0.0}
    live = machine_interruptions(duration_s=0.02)  # the real clock: numbers, not a timing assertion
    assert live["per_s"] >= 0.0 and 0.0 <= live["busy_fraction"] <= 1.0


def test_constant_work_loop_is_calibrated_and_timed_like_a_replay():
    """The machine's baseline beside the replays: a loop of constant work sized for the target
    (calibrated on a fake clock here: 2 ms for its 2e6 iterations, 1 ns each), called and timed
    once per step."""
    import itertools

    from driftgate.simulator.bench_controller import constant_work_timings

    t = itertools.chain([0, 2_000_000], itertools.count(2_000_001))  # then every reading 1 ns later
    r = constant_work_timings(30.0, 40, clock=lambda: next(t))
    assert r["steps"] == 40 and r["iterations"] == 30_000 and r["target_us"] == 30.0
    assert r["p50_us"] == r["p99_us"] == r["max_us"] == pytest.approx(1e-3)  # the fake clock's 1 ns a call
    live = constant_work_timings(5.0, 20)  # the real clock: numbers, not a timing assertion
    assert live["iterations"] >= 1 and 0 < live["p50_us"] <= live["p99_us"] <= live["max_us"]
