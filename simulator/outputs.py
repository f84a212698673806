"""A run's output files (log.parquet, reference.parquet, controller.parquet, metrics.json,
scenario.json and, when asked, report.png), and a writer process that has its libraries loaded
before the run ends.

    write_outputs(result, out_dir)      in this process (runner.write_outputs)
    w = OutputWriter(plot=True)         before the run: starts `python -m driftgate.simulator.outputs`
    paths = w.write(result, out_dir, plot_path)   after it: the same files, written by that process

`driftgate sim` is a short process: of its ~1.9 s for the figure-eight, pyarrow's import took
~70 ms (matplotlib's, with --plot, ~0.4 s) and the first parquet write ~25 ms, all after the
simulation, on one core while the machine's other core sat idle. The writer process imports
them while the simulation runs, then receives the run's columns (plain numpy arrays and Python
values, pickled over its stdin: nothing of the simulator's needs importing there) and writes the
same files. `write` returns once every file is written and closed, as `write_outputs` does; if the
writer cannot start, dies, or reports an error (it prints its traceback on stderr), `write` writes
the files in this process instead, so a run's outputs never depend on it.
"""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
from pathlib import Path
from typing import Any

import msgspec

_SERVE = "--serve"
_PLOT = "--plot"


def output_payload(result) -> dict[str, Any]:
    """What the files hold, from a runner.SimResult: plain columns and values only."""
    return {
        "log": result.log,
        "reference": result.reference,
        "controller_log": result.controller_log,
        "metrics": result.metrics,
        "scenario": msgspec.to_builtins(result.scenario),
        "name": getattr(result.scenario, "name", "run"),
        "start_xy": result.start_xy,
        "equilibrium": result.equilibrium,
    }


def write_payload(payload: dict[str, Any], out_dir: str | Path, plot_path: str | Path | None = None) -> dict[str, Path]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "metrics": out / "metrics.json",
        "log": out / "log.parquet",
        "reference": out / "reference.parquet",
        "scenario": out / "scenario.json",
    }
    pq.write_table(pa.table(payload["log"]), paths["log"])
    pq.write_table(pa.table(payload["reference"]), paths["reference"])
    paths["metrics"].write_text(json.dumps(payload["metrics"], indent=2) + "\n")
    if payload["controller_log"]:
        paths["controller"] = out / "controller.parquet"
        pq.write_table(pa.table(payload["controller_log"]), paths["controller"])
    meta = {"scenario": payload["scenario"], "start_xy": payload["start_xy"], "equilibrium": payload["equilibrium"]}
    paths["scenario"].write_text(json.dumps(meta, indent=2) + "\n")
    if plot_path is not None:
        from .report import metrics_title, plot_log

        paths["plot"] = plot_log(payload["log"], payload["reference"], payload["metrics"],
                                 metrics_title(payload["name"], payload["metrics"]), Path(plot_path),
                                 controller_log=payload["controller_log"] or None)
    return paths


def write_outputs(result, out_dir: str | Path) -> dict[str, Path]:
    """Write a run's files into out_dir (created); returns their paths by name."""
    return write_payload(output_payload(result), out_dir)


class OutputWriter:
    """The writer process of one run (see the module docstring). Start it before the run."""

    def __init__(self, plot: bool = False):
        self.error: str | None = None  # why the files were written in this process instead
        try:
            self.proc: subprocess.Popen | None = subprocess.Popen(
                [sys.executable, "-m", "driftgate.simulator.outputs", _SERVE] + ([_PLOT] if plot else []),
                stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        except OSError as exc:
            self.proc, self.error = None, f"writer process not started: {exc}"

    def write(self, result, out_dir: str | Path, plot_path: str | Path | None = None) -> dict[str, Path]:
        payload = output_payload(result)
        proc = self.proc
        if proc is not None:
            self.proc = None
            try:
                pickle.dump((payload, str(out_dir), None if plot_path is None else str(plot_path)), proc.stdin,
                            protocol=pickle.HIGHEST_PROTOCOL)
                proc.stdin.close()
                reply = proc.stdout.readline()
                rc = proc.wait()
                if rc == 0:
                    return {k: Path(v) for k, v in json.loads(reply).items()}
                self.error = f"writer process exited with {rc}"
            except (OSError, ValueError) as exc:
                self.error = f"writer process failed: {exc}"
                proc.kill()
                proc.wait()
        return write_payload(payload, out_dir, plot_path)

    def close(self) -> None:
        """Stop the writer process without writing (the run failed)."""
        proc, self.proc = self.proc, None
        if proc is not None:
            proc.stdin.close()  # EOF before a payload: it exits
            proc.stdout.read()
            proc.wait()


def _serve(plot: bool) -> int:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the run's to handle: it closes our stdin
    import pyarrow  # noqa: F401  (the point of this process: loaded while the run goes on)
    import pyarrow.parquet  # noqa: F401

    if plot:
        from .report import _mpl

        _mpl()
    try:
        payload, out_dir, plot_path = pickle.load(sys.stdin.buffer)
    except EOFError:  # closed without a payload: the run did not finish
        return 0
    try:
        paths = write_payload(payload, out_dir, plot_path)
    except Exception as exc:  # the caller writes the files itself and shows the error in full
        print(f"driftgate: writer process: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    sys.stdout.write(json.dumps({k: str(v) for k, v in paths.items()}) + "\n")
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    if sys.argv[1:2] != [_SERVE]:
        sys.exit("usage: python -m driftgate.simulator.outputs --serve [--plot]  (driftgate sim's writer process)")
    rc = _serve(_PLOT in sys.argv[2:])
    sys.stderr.flush()
    os._exit(rc)  # every file is closed: no interpreter teardown (pyarrow's, numpy's) for the run to wait on
