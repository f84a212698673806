"""simulator/outputs.py: the writer process writes what write_outputs writes, and a writer that
fails or dies leaves the files to this process."""

from __future__ import annotations

import json

import pyarrow.parquet as pq
import pytest

from driftgate.simulator.outputs import OutputWriter, write_outputs
from driftgate.simulator.runner import run
from driftgate.simulator.scenario import BUILTINS, apply_overrides

TABLES = ("log", "reference", "controller")


@pytest.fixture(scope="module")
def short_run():
    return run(apply_overrides(BUILTINS["circle10"], ["sim.max_time_s=3"]))


def _same_files(a, b) -> None:
    for name in TABLES:
        ta, tb = pq.read_table(a / f"{name}.parquet"), pq.read_table(b / f"{name}.parquet")
        assert ta.num_rows > 0 and ta.equals(tb), name
    for name in ("metrics", "scenario"):
        assert json.loads((a / f"{name}.json").read_text()) == json.loads((b / f"{name}.json").read_text()), name


def test_writer_process_writes_what_write_outputs_writes(short_run, tmp_path):
    ref = write_outputs(short_run, tmp_path / "here")
    w = OutputWriter(plot=True)
    paths = w.write(short_run, tmp_path / "there", tmp_path / "there" / "report.png")
    assert w.error is None and w.proc is None
    assert set(paths) == set(ref) | {"plot"}
    assert all(p.parent == tmp_path / "there" for p in paths.values())
    _same_files(tmp_path / "here", tmp_path / "there")
    assert paths["plot"].stat().st_size > 20_000


def test_dead_writer_leaves_the_files_to_this_process(short_run, tmp_path):
    w = OutputWriter()
    proc = w.proc
    proc.kill()
    proc.wait()
    paths = w.write(short_run, tmp_path / "out")
    assert w.error and "writer process" in w.error
    write_outputs(short_run, tmp_path / "ref")
    _same_files(tmp_path / "ref", tmp_path / "out")
    assert set(paths) == {"metrics", "log", "reference", "scenario", "controller"}


def test_failing_writer_leaves_the_error_to_this_process(short_run, tmp_path, capfd):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    w = OutputWriter()
    with pytest.raises(OSError):  # the writer reports and exits 1; this process tries and raises
        w.write(short_run, blocker / "out")
    assert w.error == "writer process exited with 1"
    assert "driftgate: writer process: " in capfd.readouterr().err


def test_close_without_a_run_stops_the_writer():
    w = OutputWriter(plot=False)
    proc = w.proc
    w.close()
    assert proc.returncode == 0 and w.proc is None
    w.close()  # twice: nothing left to stop
