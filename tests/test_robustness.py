"""The robustness map of a Monte Carlo sweep (simulator/robustness.py, `driftgate sweep --map`)."""

from __future__ import annotations

import math
import subprocess
import sys

import pyarrow as pa
import pytest

from driftgate.simulator.robustness import binned_rows, bins, markdown, write_map


def _table():
    # six runs: mu, mass, spun, max lateral error, max beta, error
    rows = [(0.71, 2100.0, True, 6.5, 0.97, None), (0.74, 2300.0, False, 2.0, 0.70, None),
            (0.76, 2200.0, False, 1.0, 0.66, None), (0.79, 2400.0, False, 1.4, 0.68, None),
            (1.05, 2090.0, False, 0.9, 0.63, None), (0.9, 2200.0, None, None, None, "RuntimeError: boom")]
    return pa.table({"plant.mu": [r[0] for r in rows], "plant.mass_kg": [r[1] for r in rows],
                     "spun_out": [r[2] for r in rows], "max_lateral_error_m": [r[3] for r in rows],
                     "max_sideslip_rad": [r[4] for r in rows], "error": [r[5] for r in rows]})


def test_bins_are_round_and_cover_the_range():
    assert list(bins(0.7012, 1.0488)) == pytest.approx([0.7, 0.75, 0.8, 0.85, 0.9, 0.95, 1.0, 1.05])
    e = bins(2090.3, 2419.9)
    assert e[0] <= 2090.3 and e[-1] >= 2419.9 and list(e[:2]) == [2050.0, 2100.0]
    assert list(bins(0.9, 0.9)) == [0.9, 1.9]  # one value: one bin


def test_binned_rows_count_spins_errors_and_the_worst_of_the_rest():
    rows = binned_rows(_table(), "plant.mu", [0.7, 0.75, 0.8, 0.95, 1.05], beta_ref_rad=0.6)
    assert [r["runs"] for r in rows] == [2, 2, 1, 1]  # the last bin closed: 1.05 counted
    first = rows[0]
    assert first["spun_out"] == 1 and first["errors"] == 0
    assert first["worst_beta_rad"] == pytest.approx(0.97) and first["worst_overshoot_rad"] == pytest.approx(0.37)
    assert first["worst_lat_m"] == pytest.approx(2.0) and first["median_lat_m"] == pytest.approx(2.0)  # no spin
    assert rows[1]["worst_lat_m"] == pytest.approx(1.4) and rows[1]["median_lat_m"] == pytest.approx(1.2)
    assert rows[2]["errors"] == 1 and math.isnan(rows[2]["worst_beta_rad"])
    text = markdown(rows, "plant.mu")
    assert text.splitlines()[2] == "| 0.7–0.75 | 2 | 1 | 0 | 0.97 | +0.37 | 2.00 | 2.00 |"
    assert "| 0.8–0.95 | 1 | 0 | 1 | – | – | – | – |" in text


def test_write_map_writes_the_png_and_the_table(tmp_path):
    png, md, text = write_map(_table(), "plant.mu", "plant.mass_kg", tmp_path, "test map", 0.6)
    assert png.stat().st_size > 20_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert text in md.read_text() and md.read_text().startswith("test map")


def test_sweep_map_flag_is_checked_before_anything_runs(tmp_path):
    cli = [sys.executable, "-m", "driftgate", "sweep", "--mc", "plant.mu=0.7:1.05", "--samples", "2",
           "--out", str(tmp_path)]
    for bad, msg in (("plant.mu", "expected two sweep keys"), ("plant.mu,controller.predictor", "not a numeric")):
        r = subprocess.run(cli + ["--map", bad], capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and msg in r.stderr, r.stderr
    assert not (tmp_path / "runs.parquet").exists()
