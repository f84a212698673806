"""`driftgate bench latency`: matching logic on hand-built records (unit) and a short real run
(integration: every service a real process, Zenoh on a free 127.0.0.1 port). No timing
assertions against the issue's targets: the machine is shared and noisy."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys

import pytest

from _procs import pids_in, stop_all  # tests/_procs.py
from driftgate.bus import messages as m
from driftgate.bus import session as zs
from driftgate.gateway.codec import Codec, FrameError, FrameSender
from driftgate.simulator.bench_latency import HOPS, analyse

MS = 1_000_000


OFFSET = 1_700_000_000 * 10**9  # CLOCK_REALTIME - CLOCK_MONOTONIC of the hand-built records
SEND_BEFORE_SEEN = MS // 2  # the gateway stamps a frame half a millisecond before the observer sees it


def _mode_frame(sender: FrameSender, cmd_seq: int, t_seen: int) -> tuple[int, bytes]:
    fid, data = sender.encode("DRIFT_MODE_CMD", {"Mode": m.MODE_ACTIVE, "CtrlMode": 3, "CmdSeq": cmd_seq % 65536})
    sent_wall = t_seen - SEND_BEFORE_SEEN + OFFSET
    return t_seen, m.encode(m.CanFrame(t_ns=sent_wall, arbitration_id=fid, data=data, dlc=len(data), sender=1))


def test_analyse_matches_by_sequence_and_counts_misses():
    codec = Codec()
    sender = FrameSender(codec)
    ins, cmd, can = [], [], []
    base = 1_000 * MS
    for k in range(1, 6):  # ins/state seq k arrives at base + 10 ms k
        t = base + 10 * MS * k
        ins.append((t + 1 * MS, m.encode(m.InsState(t_ns=t, seq=k))))
    # a stale re-publication (invalid) and garbage: not counted as samples
    ins.append((base + 70 * MS, m.encode(m.InsState(t_ns=base + 70 * MS, seq=6, valid=False))))
    ins.append((base + 71 * MS, b"\x00garbage"))
    # commands: seq 100+k from state k; state 3 is late (12 ms), state 5 is skipped
    for k, delay in ((1, 2), (2, 2), (3, 12), (4, 2)):
        t = base + 10 * MS * k + 1 * MS + delay * MS
        cmd.append((t, m.encode(m.ControlCommand(t_ns=base + 10 * MS * k, seq=65536 + 100 + k, source_seq=k))))
    # frames 1 ms after each command except command 104 (no frame); a repeated frame of 102 later
    for k in (1, 2, 3):
        t_cmd = next(t for t, p in cmd if m.decode(p, m.ControlCommand).source_seq == k)
        can.append(_mode_frame(sender, 65536 + 100 + k, t_cmd + 1 * MS))
    can.append(_mode_frame(sender, 65536 + 102, base + 200 * MS))
    # a frame sent before the NCOM packet of the only command with its seq arrived: unmatched
    can.insert(0, _mode_frame(sender, 65536 + 101, base))
    # the observer may see a frame before its command (different links): still matched, by the
    # pipeline's stamps; here the frame of 103 comes in 0.2 ms before command 103 does
    k3 = 3  # can = [early 101, 101, 102, 103, repeat of 102]
    i3 = next(i for i, (_t, p) in enumerate(cmd) if m.decode(p, m.ControlCommand).source_seq == 3)
    cmd[i3] = (can[k3][0] + MS // 5, cmd[i3][1])
    res = analyse(ins, cmd, can, codec, FrameError, base, base + 1_000 * MS, rt_offset_ns=OFFSET)
    assert res["ins_states"] == 5 and res["ins_states_invalid"] == 1
    assert res["decode_errors"]["ins/state"] == 1
    assert res["matched"] == 3
    assert res["unmatched"] == {"no_command": 1, "no_frame": 1, "total": 2}
    assert res["deadline"]["late"] == 1 and res["deadline"]["no_command"] == 1 and res["deadline"]["misses"] == 2
    assert res["deadline"]["pct"] == pytest.approx(40.0)
    h = res["hops"]
    assert h["ncom_to_ins_state"]["p50_ms"] == pytest.approx(1.0)
    assert h["command_to_can"]["max_ms"] == pytest.approx(1.0)  # the late repeat of 102 is not used
    assert h["end_to_end_observed"]["max_ms"] == pytest.approx(1 + 12 + 1)
    assert h["command_to_can"]["min_ms"] == pytest.approx(-0.2)  # the frame of 103 was seen first
    # the end-to-end: NCOM arrival -> the frame's own send stamp (sender clock converted)
    assert h["end_to_end"]["max_ms"] == pytest.approx(1 + 12 + 1 - 0.5)
    assert h["end_to_end"]["n"] == 3
    assert not res["meets_targets"]


def test_realtime_offset_converts_wall_stamps():
    import time

    from driftgate.simulator.bench_latency import realtime_offset_ns

    off = realtime_offset_ns()
    assert abs((time.time_ns() - off) - time.monotonic_ns()) < 5 * MS


def test_analyse_empty_is_nan_not_an_error():
    res = analyse([], [], [], Codec(), FrameError, None, None)
    assert res["matched"] == 0 and math.isnan(res["hops"]["end_to_end"]["p50_ms"])
    assert math.isnan(res["deadline"]["pct"])


def test_bench_latency_flags_one_line_exit_2():
    for argv in (["--duration", "0"], ["--ncom-port", "70000"], ["--endpoint", "tcp/10.1.2.3:7447"], ["--nope"]):
        r = subprocess.run([sys.executable, "-m", "driftgate", "bench", "latency", *argv],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 2, (argv, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    r = subprocess.run([sys.executable, "-m", "driftgate", "bench", "plant", "--duration", "3"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--duration only applies to `bench latency`" in r.stderr
    r = subprocess.run([sys.executable, "-m", "driftgate", "bench", "controller", "--no-realtime", "--out", "x"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--out, --no-realtime only apply to `bench latency`" in r.stderr


def test_bench_plant_and_controller_flags_one_line_exit_2():
    """Each benchmark's own flags: a value out of range or a flag of another benchmark is one line
    and status 2, before anything runs (an infinite span ended in a traceback; a negative step count ran)."""
    cases = {
        ("plant", "--seconds", "inf"): "--seconds inf: expected simulated seconds in (0, 3600]",
        ("plant", "--seconds", "nan"): "--seconds nan: expected",
        ("plant", "--baseline-seconds", "0"): "--baseline-seconds 0.0: expected",
        ("plant", "--baseline-steps", "5"): "--baseline-steps only applies to `bench controller`",
        ("controller", "--baseline-steps", "-5"): "--baseline-steps -5: expected 1..100000",
        ("controller", "--baseline-steps", "100001"): "--baseline-steps 100001: expected 1..100000",
        ("controller", "--seconds", "3"): "--seconds only applies to `bench plant`",
        ("latency", "--baseline-seconds", "1"): "--baseline-seconds only applies to `bench plant`",
    }
    for argv, msg in cases.items():
        r = subprocess.run([sys.executable, "-m", "driftgate", "bench", *argv], capture_output=True, text=True,
                           timeout=120)
        assert r.returncode == 2, (argv, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and msg in r.stderr, (argv, r.stderr)


@pytest.mark.integration
def test_bench_latency_short_run(tmp_path):
    out = tmp_path / "bench"
    port = zs.free_tcp_port()
    log = tmp_path / "bench.txt"
    with open(log, "wb") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "driftgate", "bench", "latency", "--duration", "5",
                                 "--out", str(out), "--endpoint", f"tcp/127.0.0.1:{port}"],
                                stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    try:
        rc = proc.wait(timeout=400)
        text = log.read_text(errors="replace")
        if rc != 0 and "the gateway never became ACTIVE" in text:
            # the wall clock: the 30 ms watchdog may trip during the hand-over on this machine (seen
            # once in CI: ARMED -> SAFE_STOP watchdog_timeout, the controller's worst period 24 ms).
            # Not retried: the safety event must have been handled, and the bench must say so
            assert rc == 1, text
            assert "gateway SAFE_STOP (watchdog_timeout" in text, text
            assert re.search(r"services stopped: \{'gateway': 0, 'estimator': 0, 'controller': 0, 'simulator': 0\}",
                             text), text
            assert "nothing measured" in text and not (out / "latency.json").exists(), text
            print("bench latency: the watchdog tripped before the hand-over; the safe stop was handled")
            return
        assert rc == 0, text
        res = json.loads((out / "latency.json").read_text())
        for key in ("ins_states", "commands", "matched", "unmatched", "hops", "deadline", "targets",
                    "meets_targets", "window_s", "controller_heartbeat", "gateway", "stalls", "watchdog_trips"):
            assert key in res, key
        # the machine-stall probe ran beside it, on every CPU, and its trips (if any) are judged
        assert len(res["stalls"]["probe"]) == len(os.sched_getaffinity(0)), res["stalls"]
        assert all(set(t) == {"at_s", "on_a_stall"} for t in res["watchdog_trips"])
        assert "stalls >10/>20/>30 ms" in text and "targets (issue 8)" in text
        assert res["matched"] > 0, text
        for hop in HOPS:
            s = res["hops"][hop]
            assert set(s) >= {"n", "p50_ms", "p99_ms", "max_ms"}
            assert math.isfinite(s["p50_ms"]), (hop, s)
        # causal by construction (each later stamp is taken after the earlier one happened); the
        # observed hops between two links (state -> command -> frame) may come in either order
        for hop in ("ncom_to_ins_state", "end_to_end_observed", "end_to_end"):
            assert res["hops"][hop]["min_ms"] > 0, (hop, res["hops"][hop])
        assert set(res["scheduling"]) == {"gateway", "estimator", "controller", "simulator", "softirq"}
        assert "ksoftirqd/" in res["scheduling"]["softirq"]  # what the kernel's delivery ran at
        assert {"misses", "pct", "late", "no_command"} <= set(res["deadline"])
        assert "end_to_end" in text and "deadline misses" in text
    finally:
        stop_all(proc, pids_in(log.read_text(errors="replace") if log.exists() else ""))
