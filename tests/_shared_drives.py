"""One `up --sim --record` drive of the default figure-eight whose outside clients are killed
mid-drift, read by two tests (`conftest.killed_clients_drive`) instead of two drives of the same
scenario (each ~45 s of the suite's wall time on this machine's two cores):

- up's own recorder, killed (kill -9) 2 s into the drift once its MCAP holds 2 MB (tests/
  test_record_replay.py);
- the monitor service, a router client streaming to a real Rerun gRPC server process
  (`rerun --serve-grpc --save`), killed (kill -9) once its heartbeat reports 2000 messages drawn
  since the drift began (tests/test_monitor_service.py).

On the simulated clock nothing an outside client does reaches the drive, so one drive carries
both, and each test asserts its part.

The drives whose outside clients must see every message stay drives of their own. On this
machine's two cores, the router does not deliver every message in time to that many clients:
- two stock observers, two recorders and the monitor beside one drive: the supervisor answered
  the clock later than 250 ms twice (the reason for its grace of its own, bus/clock.py); with the
  supervisor at SCHED_FIFO (an experiment, not kept) every client missed about the same ~400 of
  5191 states (~8 %) though the relay's own queue dropped none, where the observers must see
  99.9 %;
- two observers and up's recorder: the observers saw everything in 4 drives, and so did the
  recorder in 3; in the fourth (in the full suite) it missed 990 of ~5190 commands, where a whole
  recording must miss none.

Every process is started here and stopped here, by its id, before any test reads the result.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from _procs import stop_all, terminate
from driftgate.bus import keys
from driftgate.bus import messages as m
from driftgate.bus import session as zs

MONITOR_DRAWN = 2000  # messages the monitor draws in the drift before it is killed (~4 s of it)
RECORDER_KILL_S = 2.0  # wall seconds into the drift before up's recorder is killed, and
RECORDER_KILL_BYTES = 2_000_000  # what its MCAP holds by then (~690 periods of ~2.9 kB, > 500 states)


@dataclass
class KilledClientsDrive:
    rc: int
    text: str  # up's output
    out: Path  # up's --out: log.parquet, metrics.json, the services' logs
    rec: Path  # up's recording (its recorder killed)
    rerun_saved: Path  # what the Rerun server received from the monitor
    monitor_log: Path
    notes: dict = field(default_factory=dict)  # what happened when (for a failing test's message)


def note_count(note: str, word: str) -> int | None:
    """A count a heartbeat note carries (`received=N dropped=M`); None without it."""
    return int(note.split(f"{word}=")[1].split()[0]) if f"{word}=" in note else None


def run_killed_clients_drive(tmp: Path) -> KilledClientsDrive:
    from driftgate.bus.service import ZenohSection, write_config
    from driftgate.monitor.service import MonitorServiceConfig
    from test_monitor import RERUN, rerun_binary
    from test_services_up import _pids, _start, _stock_client, _text, _wait_for

    subprocess.run([RERUN, "analytics", "disable"], capture_output=True, timeout=60)
    port = zs.free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    rec = tmp / "rec"
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        rport = s.getsockname()[1]
    server = subprocess.Popen([rerun_binary(), "--serve-grpc", "--bind", "127.0.0.1", "--port", str(rport), "--save",
                               str(tmp / "server.rrd")], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    d = KilledClientsDrive(rc=-1, text="", out=tmp / "up", rec=rec, rerun_saved=tmp / "server.rrd",
                           monitor_log=tmp / "monitor.log")
    monitor = watch = proc = None
    try:
        proc, _, _ = _start(tmp, "--record", str(rec), port=port)  # up --sim: --out tmp/up, its output tmp/up.txt
        deadline = time.monotonic() + 600

        def wait_for(pattern: str) -> None:
            assert _wait_for(tmp, proc, pattern, deadline - time.monotonic()), _text(tmp)

        wait_for("Zenoh router on")
        cfg = MonitorServiceConfig(zenoh=ZenohSection(mode="client", connect=[endpoint]),
                                   grpc_addr=f"rerun+http://127.0.0.1:{rport}/proxy")
        write_config(cfg, tmp / "monitor.toml")
        with open(d.monitor_log, "wb") as mlog:
            monitor = subprocess.Popen([sys.executable, "-m", "driftgate", "monitor", "--config",
                                        str(tmp / "monitor.toml")], stdout=mlog, stderr=subprocess.STDOUT)
        # what the monitor has drawn, from its heartbeat (through the router, as a trackside tool)
        watch = _stock_client(port)
        drawn = [0]

        def on_beat(sample):
            n = note_count(m.decode(sample.payload.to_bytes(), m.Heartbeat).note, "received")
            drawn[0] = drawn[0] if n is None else n

        watch.declare_subscriber(keys.health_key("amg", "monitor"), on_beat)
        wait_for("controller mode DRIFT\n")
        recorder = int(re.search(r"started recorder pid (\d+)", _text(tmp)).group(1))
        mcap = d.rec / "drive.mcap"
        t_drift, start = time.monotonic(), drawn[0]
        d.notes["monitor_drawn_at_drift"] = start
        # Counted, not timed: the monitor is killed once it has drawn MONITOR_DRAWN messages of the
        # drift (it runs at normal priority beside the services' SCHED_FIFO: on a loaded machine it
        # drew 4 tangent spaces in 3 s of wall time), the recorder once RECORDER_KILL_S have passed
        # and its MCAP holds RECORDER_KILL_BYTES (a recorder starved beside the monitor, in a run with
        # the supervisor at SCHED_FIFO, had written 437 states 2 s into the drift, where the test
        # asks for 500). A monitor that ends by itself, or a drive that ends first, ends the loop:
        # the tests read what happened from `notes`.
        while (monitor.poll() is None or "recorder_killed_after_s" not in d.notes) and proc.poll() is None \
                and time.monotonic() < deadline:
            if "recorder_killed_after_s" not in d.notes and time.monotonic() - t_drift >= RECORDER_KILL_S \
                    and mcap.exists() and mcap.stat().st_size >= RECORDER_KILL_BYTES:
                os.kill(recorder, signal.SIGKILL)  # up's child: up reaps it
                d.notes["recorder_killed_after_s"] = round(time.monotonic() - t_drift, 2)
            if monitor.poll() is None and drawn[0] >= start + MONITOR_DRAWN:
                monitor.send_signal(signal.SIGKILL)
                monitor.wait(timeout=30)
                d.notes["monitor_killed_after_s"] = round(time.monotonic() - t_drift, 2)
                d.notes["monitor_drawn"] = drawn[0]
            time.sleep(0.05)
        d.notes["monitor_rc"] = monitor.poll()
        d.rc = proc.wait(timeout=900)
        return d
    finally:
        if watch is not None:
            watch.close()
        if proc is not None:
            stop_all(proc, _pids(tmp))
        if monitor is not None:
            terminate(monitor)
        server.send_signal(signal.SIGINT)
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait(timeout=10)
        if proc is not None:
            d.text = _text(tmp)
