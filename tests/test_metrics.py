"""metrics.json recomputed by hand from log.parquet + reference.parquet (DESIGN.md definitions)."""

from __future__ import annotations

import json
import math

import numpy as np
import pyarrow.parquet as pq
import pytest

from driftgate.simulator.metrics import METRIC_KEYS, compute_metrics
from driftgate.simulator.runner import run, write_outputs
from driftgate.simulator.scenario import BUILTINS, apply_overrides

# DESIGN.md "CLI contract"
LOG_COLUMNS = (
    "t", "x", "y", "psi", "beta", "r", "V", "omega", "delta", "delta_cmd", "tau", "tau_cmd",
    "brake_cmd", "mode", "s", "e_lat", "dphi", "beta_ref", "r_ref", "V_ref", "in_drift_phase",
)
REFERENCE_COLUMNS = ("s", "x", "y", "kappa", "beta_ref", "r_ref", "V_ref", "segment")
METRICS_JSON_KEYS = (
    "max_sideslip_rad", "max_sideslip_overshoot_rad", "max_lateral_error_m", "max_heading_error_rad",
    "max_yaw_rate_radps", "min_speed_mps", "max_speed_mps", "spun_out", "completed", "sim_time_s",
    "wall_time_s",
)

CASES = {
    # grip driving; the drift segment (circle 1) is reached at ~9 s after the 70 m approach
    "grip": ("grip60", ["sim.max_time_s=12"]),
    # the drift controller on low friction: usually ends in a spin-out abort (the rule is
    # checked either way, the outcome depends on the controller's tuning)
    "low_mu": ("figure8", ["sim.max_time_s=25", "plant.mu=0.62"]),
    # the whole grip manoeuvre: laps, stop, back at rest near the start
    "full": ("grip60", []),
}


def _read(path) -> dict[str, np.ndarray]:
    tab = pq.read_table(path)
    return {c: tab.column(c).to_numpy(zero_copy_only=False) for c in tab.column_names}


@pytest.fixture(scope="module", params=sorted(CASES))
def outputs(request, tmp_path_factory):
    name, sets = CASES[request.param]
    sc = apply_overrides(BUILTINS[name], sets)
    res = run(sc)
    out = tmp_path_factory.mktemp(request.param)
    write_outputs(res, out)
    return {
        "scenario": sc,
        "log": _read(out / "log.parquet"),
        "ref": _read(out / "reference.parquet"),
        "metrics": json.loads((out / "metrics.json").read_text()),
        "log_schema": pq.read_schema(out / "log.parquet"),
        "ref_schema": pq.read_schema(out / "reference.parquet"),
    }


def test_log_and_reference_columns(outputs):
    log, ref = outputs["log"], outputs["ref"]
    missing = [c for c in LOG_COLUMNS if c not in log]
    assert not missing, f"log.parquet lacks {missing}"
    missing = [c for c in REFERENCE_COLUMNS if c not in ref]
    assert not missing, f"reference.parquet lacks {missing}"
    n = len(log["t"])
    assert n > 100
    assert all(len(log[c]) == n for c in log)
    # one row per 10 ms, from t = 0
    assert log["t"][0] == 0.0
    np.testing.assert_allclose(np.diff(log["t"]), 0.01, atol=1e-9)
    np.testing.assert_allclose(log["t"], 0.01 * np.arange(n), atol=1e-9)
    assert outputs["log_schema"].field("in_drift_phase").type == "bool"
    assert str(outputs["ref_schema"].field("segment").type) == "string"
    for c in LOG_COLUMNS:
        if c not in ("mode", "in_drift_phase"):
            assert np.all(np.isfinite(log[c].astype(float))), c
    assert len(ref["s"]) > 10 and np.all(np.diff(ref["s"]) > 0)


def test_metrics_json_recomputed_by_hand(outputs):
    log, ref, m, sc = outputs["log"], outputs["ref"], outputs["metrics"], outputs["scenario"]
    assert set(METRICS_JSON_KEYS) <= set(m), set(METRICS_JSON_KEYS) - set(m)

    drift = log["in_drift_phase"].astype(bool)
    assert drift.any(), "the run never reached the drift phase: the test would check nothing"
    beta, e, dphi, r, V = (log[c].astype(float) for c in ("beta", "e_lat", "dphi", "r", "V"))

    max_beta = np.abs(beta[drift]).max()
    assert m["max_sideslip_rad"] == pytest.approx(max_beta, abs=1e-12)
    assert m["max_sideslip_overshoot_rad"] == pytest.approx(max(max_beta - sc.track.beta_ref_rad, 0.0), abs=1e-12)
    assert m["max_lateral_error_m"] == pytest.approx(np.abs(e[drift]).max(), abs=1e-12)
    assert m["max_heading_error_rad"] == pytest.approx(np.abs(dphi[drift]).max(), abs=1e-12)
    assert m["max_yaw_rate_radps"] == pytest.approx(np.abs(r[drift]).max(), abs=1e-12)
    assert m["min_speed_mps"] == pytest.approx(V[drift].min(), abs=1e-12)
    assert m["max_speed_mps"] == pytest.approx(V[drift].max(), abs=1e-12)
    assert m["sim_time_s"] == pytest.approx(log["t"][-1] - log["t"][0], abs=1e-9)
    assert m["wall_time_s"] > 0.0

    # spun_out: |beta| > 1.2 rad or |e| > 10 m at any row from the first drift row on (path loss
    # only while the controller follows the path: before its first RECOVERY row, if any)
    first = int(np.flatnonzero(drift)[0])
    after = np.arange(len(beta)) >= first
    mode = log["mode"].astype(int)
    rec_rows = np.flatnonzero(mode == 8)
    following = np.arange(len(beta)) < (rec_rows[0] if rec_rows.size else len(beta))
    bad = after & ((np.abs(beta) > 1.2) | ((np.abs(e) > 10.0) & following))
    spun = bool(np.any(bad))
    assert m["spun_out"] is spun
    if spun:  # the run aborts on the first offending row
        assert np.flatnonzero(bad)[0] == len(beta) - 1
    assert m["aborted"] is bool(np.any(mode == 7)) and m["recovered"] is bool(rec_rows.size)

    # completed: path driven to the end, at rest near the start (reference's first point), not spun
    x0, y0 = float(ref["x"][0]), float(ref["y"][0])
    at_rest_near_start = V[-1] < 0.3 and math.hypot(log["x"][-1] - x0, log["y"][-1] - y0) < 3.0
    done = bool(log["path_done"][-1]) if "path_done" in log else False
    assert m["completed"] is bool(done and at_rest_near_start and not spun)


def _synthetic(n: int = 10) -> dict[str, np.ndarray]:
    t = 0.01 * np.arange(n)
    return {
        "t": t, "x": np.zeros(n), "y": np.zeros(n),
        "beta": np.zeros(n), "beta_ref": np.zeros(n), "V_ref": np.full(n, 12.0), "e_lat": np.zeros(n), "dphi": np.zeros(n), "r": np.zeros(n),
        "V": np.full(n, 10.0), "in_drift_phase": np.zeros(n, dtype=bool), "path_done": np.zeros(n, dtype=bool),
    }


def test_synthetic_definitions():
    log = _synthetic()
    log["in_drift_phase"][3:7] = True
    log["beta"][:] = [0, 0, -2.0, -0.3, -0.7, 0.66, -0.5, 0, 0, 0]  # |beta|=2 before entry: not counted
    log["e_lat"][:] = [0, 0, 0, 1.0, -2.5, 0.5, 0.1, 0, 0, 0]
    log["dphi"][:] = [0, 0, 0, 0.1, -0.2, 0.05, 0, 0, 0, 0]
    log["r"][:] = [0, 0, 0, 0.6, 0.7, -0.65, 0.1, 0, 0, 0]
    log["V"][:] = [0, 5, 9, 12, 13.5, 11, 12.5, 8, 4, 0.1]
    log["beta_ref"][:] = [0, 0, 0, -0.6, -0.6, 0.6, -0.6, 0, 0, 0]
    m = compute_metrics(log, 0.6, (0.0, 0.0))
    err = np.array([0.3, -0.1, 0.06, 0.1])  # beta - beta_ref over the drift rows
    assert m["sideslip_error_rms_rad"] == pytest.approx(float(np.sqrt(np.mean(err**2))))
    assert m["max_sideslip_error_rad"] == pytest.approx(0.3)
    assert m["max_speed_overshoot_mps"] == pytest.approx(1.5)  # 13.5 - 12 within the drift rows
    assert m["max_sideslip_rad"] == pytest.approx(0.7)
    assert m["max_sideslip_overshoot_rad"] == pytest.approx(0.1)
    assert m["max_lateral_error_m"] == pytest.approx(2.5)
    assert m["max_heading_error_rad"] == pytest.approx(0.2)
    assert m["max_yaw_rate_radps"] == pytest.approx(0.7)
    assert m["min_speed_mps"] == pytest.approx(11.0)
    assert m["max_speed_mps"] == pytest.approx(13.5)
    assert m["spun_out"] is False  # the |beta| = 2 row is before drift entry
    assert m["completed"] is False  # path not done
    assert m["sim_time_s"] == pytest.approx(0.09)
    assert set(m) == set(METRIC_KEYS)

    log["path_done"][-1] = True
    assert compute_metrics(log, 0.6, (0.0, 0.0))["completed"] is True
    assert compute_metrics(log, 0.6, (5.0, 0.0))["completed"] is False  # 5 m from the start
    assert compute_metrics(log, 0.8, (0.0, 0.0))["max_sideslip_overshoot_rad"] == 0.0

    # after entry, even outside the drift phase: |beta| > 1.2 or |e| > 10 is a spin-out
    spun = dict(log, beta=log["beta"].copy())
    spun["beta"][8] = 1.21
    m2 = compute_metrics(spun, 0.6, (0.0, 0.0))
    assert m2["spun_out"] is True and m2["completed"] is False
    spun = dict(log, e_lat=log["e_lat"].copy())
    spun["e_lat"][9] = -10.5
    assert compute_metrics(spun, 0.6, (0.0, 0.0))["spun_out"] is True
    edge = dict(log, beta=log["beta"].copy())
    edge["beta"][8] = 1.2  # the rule is strict
    assert compute_metrics(edge, 0.6, (0.0, 0.0))["spun_out"] is False


def test_no_drift_phase():
    m = compute_metrics(_synthetic(), 0.6, (0.0, 0.0))
    assert m["max_sideslip_rad"] == 0.0 and m["spun_out"] is False
