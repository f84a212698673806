"""Sweeps: planning/validation (no runs), a tiny parallel grid, error rows, reproducible MC."""

from __future__ import annotations

import csv

import matplotlib.image as mpimg
import pyarrow.parquet as pq
import pytest

from driftgate.simulator import sweep
from driftgate.simulator.metrics import METRIC_KEYS
from driftgate.simulator.scenario import BUILTINS, apply_overrides
from driftgate.simulator.sweep import SweepError, plan_sweep, run_sweep

TINY = apply_overrides(BUILTINS["grip60"], ["sim.max_time_s=2"])


def _kw(tmp_path, **over):
    kw = dict(grid=[], mc=[], n_mc=4, seeds=1, jobs=1, out_dir=tmp_path, progress=False,
              plot_x=None, plot_y="max_lateral_error_m")
    kw.update(over)
    return kw


def test_grid_2x1_parallel(tmp_path, capsys):
    tab = run_sweep(TINY, **_kw(tmp_path, grid=["plant.extra_latency_s=0,0.05", "controller.predictor=false"],
                                jobs=2))
    assert tab.num_rows == 2
    expected = ["run", "plant.extra_latency_s", "controller.predictor", "seed", *METRIC_KEYS, "error"]
    assert tab.column_names == expected
    on_disk = pq.read_table(tmp_path / "runs.parquet")
    assert on_disk.column_names == expected and on_disk.num_rows == 2
    rows = on_disk.to_pylist()
    assert [r["plant.extra_latency_s"] for r in rows] == [0.0, 0.05]
    assert all(r["controller.predictor"] is False for r in rows)
    assert all(r["error"] is None for r in rows), [r["error"] for r in rows]
    assert all(r["sim_time_s"] == pytest.approx(2.0) for r in rows)
    assert [r["seed"] for r in rows] == [0, 0]
    assert str(on_disk.schema.field("controller.predictor").type) == "bool"
    assert str(on_disk.schema.field("spun_out").type) == "bool"

    with open(tmp_path / "summary.csv") as f:
        summ = list(csv.DictReader(f))
    assert len(summ) == 2
    assert {"plant.extra_latency_s", "controller.predictor", "n_runs", "mean_max_lateral_error_m",
            "max_max_sideslip_rad", "spin_out_rate", "completion_rate"} <= set(summ[0])
    img = mpimg.imread(tmp_path / "summary.png")
    assert img.shape[0] > 300 and img.shape[1] > 500
    out = capsys.readouterr().out
    assert "2 runs" in out and "plant.extra_latency_s" in out


def test_unknown_key():
    with pytest.raises(SweepError, match=r"plant\.bogus"):
        plan_sweep(TINY, grid=["plant.bogus=1,2"])
    with pytest.raises(SweepError, match=r"nope\.key"):
        plan_sweep(TINY, mc=["nope.key=0:1"])


@pytest.mark.parametrize("grid, mc, key", [
    (["plant.mu=0.8,abc"], [], "plant.mu"),  # not a float
    (["plant.mu=0.8,9"], [], "plant.mu"),  # out of range
    (["controller.predictor=maybe"], [], "controller.predictor"),
    (["sim.start=flying"], [], "sim.start"),
    (["plant.mu="], [], "plant.mu"),
    ([], ["plant.mu=0.5"], "plant.mu"),  # not lo:hi
    ([], ["plant.mu=1.2:0.5"], "plant.mu"),  # lo > hi
    ([], ["controller.predictor=0:1"], "controller.predictor"),  # MC needs a number
    (["track.radius_m=10,30"], [], "track.radius_m"),  # 2R > centre distance
    (["plant.mu=0.8"], ["plant.mu=0.5:0.9"], "plant.mu"),  # twice
])
def test_bad_values_name_the_key(grid, mc, key):
    with pytest.raises(SweepError) as exc:
        plan_sweep(TINY, grid=grid, mc=mc)
    msg = str(exc.value)
    assert key in msg and "\n" not in msg


def test_bad_plot_keys_rejected_before_running(tmp_path):
    with pytest.raises(SweepError, match="--plot-x"):
        run_sweep(TINY, **_kw(tmp_path, grid=["plant.mu=0.8,1"], plot_x="plant.extra_latency_s"))
    with pytest.raises(SweepError, match="--plot-y"):
        run_sweep(TINY, **_kw(tmp_path, grid=["plant.mu=0.8,1"], plot_y="nonsense"))
    assert not (tmp_path / "runs.parquet").exists()


def test_plan_factorial_mixed_types_and_seeds():
    plan = plan_sweep(TINY, grid=["controller.predictor=false,true", "sim.start=standstill,drift",
                                  "plant.extra_latency_s=0,0.1,0.2"], seeds=2)
    assert len(plan.points) == 2 * 2 * 3 * 2
    p = plan.points[-1]
    assert p.values == {"controller.predictor": True, "sim.start": "drift", "plant.extra_latency_s": 0.2}
    assert p.scenario.controller.predictor is True and p.scenario.sim.start == "drift"
    assert p.scenario.plant.extra_latency_s == 0.2
    assert [q.seed for q in plan.points[:2]] == [0, 1]
    assert [q.index for q in plan.points] == list(range(len(plan.points)))


def test_plan_seed_axis_and_base_only():
    plan = plan_sweep(TINY, grid=["sim.seed=3,7"], seeds=5)  # seed is an axis: one run per value
    assert [q.seed for q in plan.points] == [3, 7]
    plan = plan_sweep(TINY, seeds=3)
    assert [q.seed for q in plan.points] == [0, 1, 2] and all(q.values == {} for q in plan.points)


def test_mc_reproducible_and_in_range():
    a = plan_sweep(TINY, mc=["plant.mu=0.6:1.2", "track.laps=1:3"], n_mc=20, mc_seed=1)
    b = plan_sweep(TINY, mc=["plant.mu=0.6:1.2", "track.laps=1:3"], n_mc=20, mc_seed=1)
    c = plan_sweep(TINY, mc=["plant.mu=0.6:1.2", "track.laps=1:3"], n_mc=20, mc_seed=2)
    va, vb, vc = ([p.values for p in x.points] for x in (a, b, c))
    assert va == vb and va != vc
    mus = [v["plant.mu"] for v in va]
    assert all(0.6 <= m <= 1.2 for m in mus) and len(set(mus)) == 20
    assert {v["track.laps"] for v in va} <= {1, 2, 3}
    assert all(isinstance(v["track.laps"], int) for v in va)
    assert all(p.scenario.plant.mu == p.values["plant.mu"] for p in a.points)
    # with a grid: the same MC samples at every grid point
    g = plan_sweep(TINY, grid=["controller.brake=false,true"], mc=["plant.mu=0.6:1.2"], n_mc=3)
    mus = [p.values["plant.mu"] for p in g.points]
    assert mus[:3] == mus[3:]


def test_failed_run_is_recorded(tmp_path, monkeypatch):
    import driftgate.simulator.runner as runner

    real = runner.run

    def flaky(sc, *a, **k):
        if sc.plant.mu < 0.9:
            raise FloatingPointError("plant state became non-finite at t=1.00 s")
        return real(sc, *a, **k)

    monkeypatch.setattr(runner, "run", flaky)  # jobs=1 runs in this process
    tab = run_sweep(TINY, **_kw(tmp_path, grid=["plant.mu=0.8,1.0"], keep_logs=True))
    rows = tab.to_pylist()
    assert rows[0]["error"].startswith("FloatingPointError: plant state")
    assert rows[0]["max_lateral_error_m"] is None and rows[0]["spun_out"] is None
    assert rows[1]["error"] is None and rows[1]["sim_time_s"] == pytest.approx(2.0)
    assert (tmp_path / "runs" / "0001" / "log.parquet").exists()
    assert not (tmp_path / "runs" / "0000").exists()
    summ = sweep.summarize(tab, ["plant.mu"])
    assert summ[0]["n_errors"] == 1 and summ[1]["n_errors"] == 0
    assert (tmp_path / "summary.png").exists()


def test_tail_work_runs_once_in_a_thread_and_is_joined():
    """_execute's on_tail runs once, in a thread of its own, after the last point was submitted and
    fewer runs than workers were in flight, and has finished when _execute returns; the sweep in
    this process (one job) has no tail to fill."""
    import threading
    import time

    plan = plan_sweep(TINY, [], ["sim.seed=0:100"], 3, 1, 0)
    seen = []

    def tail():
        time.sleep(0.2)
        seen.append(threading.current_thread().name)

    rows, interrupted = sweep._execute(plan, 2, None, False, on_tail=tail)
    assert not interrupted and len(rows) == 3 and all(r["error"] is None for r in rows)
    assert seen == ["sweep-tail"]
    seen.clear()
    sweep._execute(plan_sweep(TINY, [], [], 0, 1, 0), 1, None, False, on_tail=tail)
    assert seen == []
