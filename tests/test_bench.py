"""`driftgate bench plant` runs end to end and reports consistent numbers (tiny spans:
the benchmark's values are printed for humans, not asserted against a clock)."""

from __future__ import annotations

import math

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
