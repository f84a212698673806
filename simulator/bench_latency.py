"""`driftgate bench latency`: NCOM packet arrival -> the CAN command frame computed from it.

Runs the `driftgate up --sim` stack (router and every service their own OS processes, Zenoh on
a free 127.0.0.1 port, NCOM over UDP to 127.0.0.1) for `--duration` seconds after the gateway
goes ACTIVE, and records three keys on the supervisor's session:

    ins/state        t_ns = the estimator's CLOCK_MONOTONIC right after recv() of the NCOM packet
                     (estimator/core.py: the output's t_ns is the packet's receive time), seq
    control/command  source_seq = the ins/state seq it was computed from, seq = its own
    can/vehicle      DRIFT_MODE_CMD, the last of the gateway's four command frames (the set is
                     complete on the bus), CmdSeq = low 16 bits of the ControlCommand.seq it was
                     shaped from (dbc/vehicle.dbc); t_ns = the gateway's stamp at bus.send
                     (python-can convention: CLOCK_REALTIME, converted with the REALTIME -
                     MONOTONIC offset read in this process)

Matching, by sequence number only: frame CmdSeq -> the newest command with that seq mod 2^16
whose ins/state's NCOM packet had arrived when the frame was sent (no ambiguity below 655 s of
commands; not "seen by this observer before the frame": the command and the frame reach the
observer over different links, in either order) -> its source_seq -> the ins/state. Only the
first frame carrying a CmdSeq counts (SAFE_STOP timer frames repeat the last one).

The issue's number, `end_to_end`, uses only stamps taken by the pipeline itself: NCOM arrival at
the estimator -> the gateway putting the frame on the bus. CLOCK_MONOTONIC (and REALTIME) is one
clock for every process on the machine, so they are comparable. The per-hop numbers are when the
messages reached this observer (`time.monotonic_ns()` in its Zenoh callbacks, which only append):
one more loopback hop and this process's GIL later than the real hand-over, so an upper bound:

    ncom_to_ins_state     NCOM arrival -> ins/state seen
    ins_state_to_command  ins/state seen -> control/command seen
    command_to_can        control/command seen -> DRIFT_MODE_CMD seen (negative when the frame got here first)
    end_to_end_observed   NCOM arrival -> DRIFT_MODE_CMD seen
    end_to_end            NCOM arrival -> DRIFT_MODE_CMD sent (the gateway's stamp)

Controller deadline: an ins/state without a command (the controller skipped it), or whose
command's frames went on the bus more than 10 ms after the NCOM packet arrived (the pipeline's
stamps; for a command without a frame, command seen - state seen by this observer) is a miss;
count and % of the valid ins/states in the window. This includes the gateway, so it is stricter
than the controller's own count (receive -> publish, its heartbeat), reported beside it. (Not the
observer's stamps throughout: on the normal scheduler next to the real-time services, this
process and the router may lag 10 ms between two messages that were on time.)

Writes OUT/latency.json (plus up's configs, logs and metrics.json in OUT). Numbers, not
assertions: the machine is shared; the issue's targets are printed next to them.
"""

from __future__ import annotations

import argparse
import json
import os
import math
import re
import sys
import time
from pathlib import Path

import numpy as np

from driftgate.bus import keys
from driftgate.bus import messages as m

# issue 8's targets, over consecutive 60 s runs: the median of the runs' p50 and p99, every run's
# deadline misses, and every watchdog trip explained by a stall of the machine
TARGET_P50_MS = 0.7
TARGET_P99_MS = 2.0
TARGET_DEADLINE_PCT = 0.1
DEADLINE_MS = 10.0
HOPS = ("ncom_to_ins_state", "ins_state_to_command", "command_to_can", "end_to_end_observed", "end_to_end")
MODE_FRAME = "DRIFT_MODE_CMD"
TAIL_NS = 100_000_000
MS = 1_000_000


class LatencyProbe:
    """Subscribers on the supervisor's router session; callbacks only stamp and append."""

    def __init__(self) -> None:
        self.ins: list[tuple[int, bytes]] = []
        self.cmd: list[tuple[int, bytes]] = []
        self.can: list[tuple[int, bytes]] = []
        self._subs: list = []
        self.t_active_ns: int | None = None
        self.t_end_ns: int | None = None
        self.heartbeats: dict[str, m.Heartbeat] = {}
        self.gateway: m.GatewayStatus | None = None
        self.rt_offset_ns: int | None = None

    # --- the up.main probe protocol -----------------------------------------------------------
    def attach(self, session, vehicle: str) -> None:
        self.rt_offset_ns = 0  # the gateway stamps its frames with its injected clock: CLOCK_MONOTONIC here
        def rec(into):
            def cb(sample) -> None:
                into.append((time.monotonic_ns(), sample.payload.to_bytes()))
            return cb

        self._subs = [session.declare_subscriber(keys.key(vehicle, "ins/state"), rec(self.ins)),
                      session.declare_subscriber(keys.key(vehicle, "control/command"), rec(self.cmd)),
                      session.declare_subscriber(keys.can_key(vehicle, "vehicle"), rec(self.can))]

    def on_active(self) -> None:
        self.t_active_ns = time.monotonic_ns()

    def detach(self) -> None:
        self.t_end_ns = time.monotonic_ns()
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass
        self._subs = []

    def finish(self, heartbeats: dict, gateway: m.GatewayStatus | None) -> None:
        self.heartbeats = heartbeats
        self.gateway = gateway

    # --- analysis -----------------------------------------------------------------------------
    def analyse(self) -> dict:
        from driftgate.gateway.codec import Codec, FrameError

        return analyse(self.ins, self.cmd, self.can, Codec(), FrameError, self.t_active_ns, self.t_end_ns,
                       self.heartbeats, self.gateway, self.rt_offset_ns)


def _gaps(ts: list[int]) -> dict:
    """Inter-arrival gaps of one 100 Hz stream (ms): max, p99, how many exceed 20 / 30 ms, and
    when the five worst started (s after the window start, filled in by the caller)."""
    if len(ts) < 2:
        return {"n": len(ts), "max_ms": math.nan, "p99_ms": math.nan, "over_20ms": 0, "over_30ms": 0,
                "worst_at_ns": []}
    a = np.asarray(ts, dtype=np.int64)
    d = np.diff(a)
    worst = np.argsort(d)[::-1][:5]
    return {"n": len(ts), "max_ms": float(d.max() * 1e-6), "p99_ms": float(np.percentile(d, 99) * 1e-6),
            "over_20ms": int((d > 20 * MS).sum()), "over_30ms": int((d > 30 * MS).sum()),
            "worst_ms": [round(float(d[i] * 1e-6), 2) for i in worst], "worst_at_ns": [int(a[i]) for i in worst]}


def _stats(xs_ns: list[int]) -> dict:
    if not xs_ns:
        return {"n": 0, "min_ms": math.nan, "p50_ms": math.nan, "p99_ms": math.nan, "max_ms": math.nan,
                "mean_ms": math.nan}
    a = np.asarray(xs_ns, dtype=float) * 1e-6
    return {"n": int(a.size), "min_ms": float(a.min()), "p50_ms": float(np.percentile(a, 50)),
            "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max()), "mean_ms": float(a.mean())}


def realtime_offset_ns(samples: int = 101) -> int:
    """CLOCK_REALTIME - CLOCK_MONOTONIC (median of back-to-back reads): converts the CAN frames'
    sender stamps (python-can convention: time.time at send) to the monotonic clock of the rest."""
    d = []
    for _ in range(samples):
        a = time.monotonic_ns()
        w = time.time_ns()
        b = time.monotonic_ns()
        d.append(w - (a + b) // 2)
    return int(np.median(d))


def _decoded(raw, typ, key: str, errors: dict[str, int]):
    """(seen ns, message) of each recorded payload that decodes as `typ`; the others counted."""
    for t, p in raw:
        try:
            yield t, m.decode(p, typ)
        except m.MessageError:
            errors[key] += 1


def analyse(ins_raw, cmd_raw, can_raw, codec, frame_error, t_start_ns, t_end_ns, heartbeats=None,
            gateway=None, rt_offset_ns: int | None = None) -> dict:
    """Match the recorded (receive ns, payload) lists; see the module docstring."""
    decode_errors = {"ins/state": 0, "control/command": 0, "can/vehicle": 0}
    t_start_ns = t_start_ns if t_start_ns is not None else 0
    t_end_ns = t_end_ns if t_end_ns is not None else 2**63 - 1
    # an NCOM packet that arrived just before the subscribers were undeclared may not have its
    # frame yet: the window of arrivals ends TAIL_NS before that
    t_last_arrival_ns = t_end_ns - TAIL_NS

    # ins/state: valid states computed from a packet (a stale re-publication has valid=False and
    # t_ns = the timer's time, not an arrival); inside the window by arrival time
    ins: dict[int, tuple[int, int]] = {}  # seq -> (arrival ns, seen ns)
    arrival: dict[int, int] = {}  # seq -> arrival ns, every valid state (also outside the window)
    n_ins_invalid = 0
    for t, s in _decoded(ins_raw, m.InsState, "ins/state", decode_errors):
        if not s.valid:
            n_ins_invalid += 1
            continue
        arrival.setdefault(s.seq, s.t_ns)
        if t_start_ns <= s.t_ns <= t_last_arrival_ns and s.seq not in ins:
            ins[s.seq] = (s.t_ns, t)

    cmd_by_src: dict[int, tuple[int, int]] = {}  # ins seq -> (cmd seq, seen ns), first command
    cmd_seen: dict[int, tuple[int, int]] = {}  # cmd seq -> (source seq, seen ns)
    by_low16: dict[int, list[int]] = {}
    for t, c in _decoded(cmd_raw, m.ControlCommand, "control/command", decode_errors):
        if c.seq in cmd_seen:
            continue
        cmd_seen[c.seq] = (c.source_seq, t)
        by_low16.setdefault(c.seq % 65536, []).append(c.seq)
        cmd_by_src.setdefault(c.source_seq, (c.seq, t))

    frame_of_cmd: dict[int, int] = {}  # cmd seq -> seen ns of the first DRIFT_MODE_CMD carrying it
    frame_sent: dict[int, int] = {}  # cmd seq -> that frame's send time (gateway's stamp, monotonic ns)
    mode_id = codec.frame_id(MODE_FRAME)
    status_id = codec.frame_id("VEHICLE_STATUS")
    fb_times: list[int] = []
    n_frames = 0
    for t, f in _decoded(can_raw, m.CanFrame, "can/vehicle", decode_errors):
        if f.arbitration_id == status_id and t_start_ns <= t <= t_end_ns:
            fb_times.append(t)  # the simulator's (ECU's) 100 Hz cycle, closed by VEHICLE_STATUS
        if f.arbitration_id != mode_id:
            continue
        try:
            _name, values = codec.decode_frame(f.arbitration_id, f.data, is_extended=f.is_extended)
        except frame_error:
            decode_errors["can/vehicle"] += 1
            continue
        n_frames += 1
        sent = f.t_ns - rt_offset_ns if rt_offset_ns is not None else None

        def caused(c: int) -> bool:
            # the frame can only be computed from a command whose NCOM packet had arrived when
            # the gateway sent it (the pipeline's own stamps; this observer may well see the
            # command after the frame: they reach it over different links); without the send
            # stamp, the command must have been seen first
            if sent is None:
                return cmd_seen[c][1] <= t
            t_arr = arrival.get(cmd_seen[c][0])
            return t_arr is not None and t_arr <= sent

        cands = [c for c in by_low16.get(int(values["CmdSeq"]), ()) if caused(c)]
        if not cands:
            continue
        s = max(cands)
        if s not in frame_of_cmd:
            frame_of_cmd[s] = t
            if sent is not None:
                frame_sent[s] = sent

    gaps = {"ncom_arrival": _gaps(sorted(a for a, _ in ins.values())),
            "ins_state": _gaps(sorted(t for _, t in ins.values())),
            "command": _gaps([t for s, (_src, t) in sorted(cmd_seen.items()) if t_start_ns <= t <= t_end_ns]),
            "mode_frame": _gaps(sorted(t for t in frame_of_cmd.values() if t_start_ns <= t <= t_end_ns)),
            "feedback_frame": _gaps(fb_times)}
    for g in gaps.values():
        g["worst_at_s"] = [round((t - t_start_ns) * 1e-9, 3) for t in g.pop("worst_at_ns")]

    hops: dict[str, list[int]] = {h: [] for h in HOPS}
    late = no_command = no_frame = 0
    for seq, (t_arr, t_ins) in sorted(ins.items()):
        hops["ncom_to_ins_state"].append(t_ins - t_arr)
        c = cmd_by_src.get(seq)
        if c is None:
            no_command += 1
            continue
        cseq, t_cmd = c
        hops["ins_state_to_command"].append(t_cmd - t_ins)
        t_sent = frame_sent.get(cseq)
        if t_sent is not None:  # the pipeline's own stamps: NCOM arrival -> its frames on the bus
            late += (t_sent - t_arr) > DEADLINE_MS * 1e6
        else:  # no frame (e.g. SAFE_STOP): this observer's stamps, an upper bound
            late += (t_cmd - t_ins) > DEADLINE_MS * 1e6
        t_can = frame_of_cmd.get(cseq)
        if t_can is None:
            no_frame += 1
            continue
        hops["command_to_can"].append(t_can - t_cmd)
        hops["end_to_end_observed"].append(t_can - t_arr)
        if cseq in frame_sent:
            hops["end_to_end"].append(frame_sent[cseq] - t_arr)
    n = len(ins)
    misses = late + no_command
    hb = heartbeats or {}
    ctrl = hb.get("controller")
    out = {
        "window_s": (t_end_ns - t_start_ns) * 1e-9 if t_end_ns < 2**63 - 1 else math.nan,
        "ins_states": n,
        "ins_states_invalid": n_ins_invalid,
        "commands": len(cmd_seen),
        "mode_frames": n_frames,
        "matched": len(hops["end_to_end_observed"]),
        "unmatched": {"no_command": no_command, "no_frame": no_frame, "total": n - len(hops["end_to_end_observed"])},
        "hops": {h: _stats(v) for h, v in hops.items()},
        "deadline": {"threshold_ms": DEADLINE_MS, "late": late, "no_command": no_command, "misses": misses,
                     "pct": 100.0 * misses / n if n else math.nan},
        "controller_heartbeat": ({"deadline_misses": ctrl.deadline_misses, "note": ctrl.note} if ctrl else None),
        "gateway": ({"state": m.MODE_NAMES.get(gateway.state, str(gateway.state)),
                     "safe_stop_reason": gateway.safe_stop_reason, "watchdog_trips": gateway.watchdog_trips}
                    if gateway is not None else None),
        "gaps": gaps,
        "decode_errors": decode_errors,
        "targets": {"end_to_end_p50_ms": TARGET_P50_MS, "end_to_end_p99_ms": TARGET_P99_MS,
                    "deadline_pct": TARGET_DEADLINE_PCT},
    }
    e2e = out["hops"]["end_to_end"]
    out["meets_targets"] = bool(e2e["n"] and e2e["p50_ms"] <= TARGET_P50_MS and e2e["p99_ms"] <= TARGET_P99_MS
                                and out["deadline"]["pct"] < TARGET_DEADLINE_PCT)
    return out


def scheduling_from_logs(out: Path, services) -> dict[str, str]:
    """What each service reported about its scheduling (bus/service.apply_realtime's line in its
    log: applied, or refused and why); "normal" when it logged none (no [realtime] section)."""
    found = {}
    for name in services:
        found[name] = "normal"
        try:
            text = (out / f"{name}.log").read_text(errors="replace")
        except OSError:
            continue
        for line in text.splitlines():
            if line.startswith(f"{name}: ") and ("SCHED_FIFO" in line or "CPUs" in line or "normal scheduling" in line):
                found[name] = line[len(name) + 2:]
                break
    return found


def _fmt(x: float) -> str:
    return f"{x:7.3f}" if isinstance(x, float) and math.isfinite(x) else "    nan"


def report(res: dict) -> str:
    lines = [f"bench latency: {res['ins_states']} ins/state in {res['window_s']:.1f} s, "
             f"matched {res['matched']}, unmatched {res['unmatched']['total']} "
             f"(no command {res['unmatched']['no_command']}, no frame {res['unmatched']['no_frame']})",
             f"  {'hop':24s} {'n':>6s} {'p50 ms':>8s} {'p99 ms':>8s} {'max ms':>8s}"]
    for h in HOPS:
        s = res["hops"][h]
        lines.append(f"  {h:24s} {s['n']:6d} {_fmt(s['p50_ms'])}  {_fmt(s['p99_ms'])}  {_fmt(s['max_ms'])}")
    d = res["deadline"]
    lines.append(f"  controller deadline misses (> {d['threshold_ms']:.0f} ms NCOM -> frames, or no command): {d['misses']} "
                 f"({d['pct']:.3f} %; late {d['late']}, no command {d['no_command']})")
    if res.get("controller_heartbeat"):
        lines.append(f"  controller's own count (receive -> publish): {res['controller_heartbeat']['deadline_misses']}")
    if res.get("gateway"):
        g = res["gateway"]
        lines.append(f"  gateway {g['state']} {g['safe_stop_reason']} (watchdog trips {g['watchdog_trips']})")
    if res.get("scheduling"):
        lines.append("  scheduling: " + "; ".join(f"{k} {v}" for k, v in res["scheduling"].items()))
    g = res.get("gaps", {})
    if g:
        lines.append("  max gaps (ms): " + ", ".join(
            f"{k} {_fmt(v['max_ms']).strip()} (>30 ms: {v['over_30ms']})" for k, v in g.items()))
    t = res["targets"]
    e2e = res["hops"]["end_to_end"]
    lines.append(f"  this run against the targets: end-to-end p50 <= {t['end_to_end_p50_ms']} ms "
                 f"({_fmt(e2e['p50_ms']).strip()}), p99 <= {t['end_to_end_p99_ms']} ms ({_fmt(e2e['p99_ms']).strip()}), "
                 f"deadline misses < {t['deadline_pct']} % ({d['pct']:.3f})")
    return "\n".join(lines)


def _measure(duration_s: float, out: Path, endpoint: str | None, ncom_port: int, scenario: str,
             realtime: bool, softirq_priority: int | None = None) -> tuple[dict | None, int]:
    """One `up --sim --clock wall` run with the probe and a stall probe per CPU beside it: (result,
    up's exit status); result None if never ACTIVE."""
    from driftgate.simulator import up
    from driftgate.simulator.stallprobe import SoftirqPriority, StallProbes, coincides, softirq_policy

    probe = LatencyProbe()
    # the plant's time starts before the gateway is armed: drive long enough for `duration_s` after
    args = argparse.Namespace(sim=True, scenario=scenario, set=[], duration=float(duration_s) + 120.0, out=str(out),
                              endpoint=endpoint, ncom_port=int(ncom_port), startup_timeout=180.0,
                              stop_on_complete=False, realtime=realtime, clock="wall",
                              active_duration_s=float(duration_s))
    out.mkdir(parents=True, exist_ok=True)
    stalls = StallProbes(out / "stall-probe")
    if not os.environ.get("DRIFTGATE_NO_STALL_PROBE"):
        stalls.start()
    try:
        with SoftirqPriority(softirq_priority):
            softirq = softirq_policy()
            rc = up.main(args, probe=probe)
    finally:
        stalls.stop()
    if probe.t_active_ns is None:
        print("driftgate: bench latency: the gateway never became ACTIVE; nothing measured", file=sys.stderr)
        return None, rc or 1
    res = probe.analyse()
    res["duration_s"] = float(duration_s)
    res["up_exit_status"] = rc
    res["scheduling"] = scheduling_from_logs(out, up.SERVICES)
    res["scheduling"]["softirq"] = softirq
    t0, t1 = probe.t_active_ns, probe.t_end_ns
    res["stalls"] = stalls.summary(t0, t1)
    seen = stalls.stalls()
    trips = [int(float(t) * 1e9) for t in re.findall(r"SAFE_STOP \(watchdog_\w+\) on \w+ at t=([0-9.]+) s",
                                                     _read(out / "gateway.log"))]
    res["watchdog_trips"] = [{"at_s": round((t - t0) * 1e-9, 3), "on_a_stall": coincides(t, seen)} for t in trips]
    res["ended_early_s"] = round(res["window_s"], 1) if res["window_s"] < duration_s - 1.0 else None
    (out / "latency.json").write_text(json.dumps(res, indent=2) + "\n")
    return res, rc


def _read(p: Path) -> str:
    try:
        return p.read_text(errors="replace")
    except OSError:
        return ""


def summary_row(k: int, res: dict) -> str:
    e = res["hops"]["end_to_end"]
    st = res["stalls"]
    trips = res["watchdog_trips"]
    tr = ", ".join(f"{t['at_s']:.1f} s ({'on a stall' if t['on_a_stall'] else 'NO stall'})" for t in trips) or "-"
    early = f" (ended at {res['ended_early_s']:.1f} s)" if res.get("ended_early_s") else ""
    return (f"  run {k}: {res['window_s']:5.1f} s{early}  p50 {_fmt(e['p50_ms']).strip()}  p99 {_fmt(e['p99_ms']).strip()}  "
            f"max {_fmt(e['max_ms']).strip()} ms  misses {res['deadline']['misses']} ({res['deadline']['pct']:.3f} %)  "
            f"stalls >10/>20/>30 ms: {st['stalls_over_10ms']}/{st['stalls_over_20ms']}/{st['stalls_over_30ms']} "
            f"(longest {st['longest_ms']:.1f} ms)  watchdog trips: {tr}")


def verdict(results: list[dict]) -> dict:
    """The issue's targets over the runs: median p50 and p99, misses of every run, trips on stalls."""
    p50 = [r["hops"]["end_to_end"]["p50_ms"] for r in results]
    p99 = [r["hops"]["end_to_end"]["p99_ms"] for r in results]
    med50, med99 = float(np.median(p50)), float(np.median(p99))
    worst_miss = max(r["deadline"]["pct"] for r in results)
    trips = [t for r in results for t in r["watchdog_trips"]]
    unexplained = [t for t in trips if not t["on_a_stall"]]
    return {"runs": len(results), "median_p50_ms": med50, "median_p99_ms": med99, "worst_deadline_pct": worst_miss,
            "watchdog_trips": len(trips), "trips_without_a_stall": len(unexplained),
            "meets_targets": bool(med50 <= TARGET_P50_MS and med99 <= TARGET_P99_MS and worst_miss < TARGET_DEADLINE_PCT
                                  and not unexplained)}


def bench_latency(duration_s: float = 60.0, out: str | Path = "out/bench-latency", endpoint: str | None = None,
                  ncom_port: int = 0, scenario: str = "figure8", realtime: bool = True,
                  baseline: bool = False, runs: int = 1, softirq_priority: int | None = None) -> int:
    """`runs` consecutive runs (OUT/run-K), every one reported, tripped or not, with the stalls the
    probes saw; then the targets over them. `softirq_priority`: the kernel's softirq threads at
    SCHED_FIFO of that priority during the runs (put back afterwards). `baseline`: afterwards one more run with every service
    on the normal scheduler (OUT/baseline, free ports), and the ratio of the end-to-end latencies."""
    # the observer's callbacks stamp arrivals: let them get the GIL soon (supervisor process only)
    sys.setswitchinterval(0.0005)
    outp = Path(out)
    results: list[dict] = []
    rc = 0
    for k in range(1, max(1, runs) + 1):
        folder = outp if runs <= 1 else outp / f"run-{k}"
        res, rc_k = _measure(duration_s, folder, endpoint if k == 1 else None, ncom_port if k == 1 else 0, scenario,
                             realtime, softirq_priority)
        rc = rc or rc_k
        if res is None:
            continue
        results.append(res)
        print(report(res))
        print(summary_row(k, res))
        print(f"  wrote {folder / 'latency.json'}", flush=True)
    if not results:
        return rc or 1
    v = verdict(results)
    if runs > 1:
        print(f"bench latency: {len(results)} runs of {duration_s:.0f} s")
        for k, res in enumerate(results, 1):
            print(summary_row(k, res))
    print(f"  targets (issue 8): median p50 <= {TARGET_P50_MS} ms ({v['median_p50_ms']:.3f}), median p99 <= "
          f"{TARGET_P99_MS} ms ({v['median_p99_ms']:.3f}), deadline misses < {TARGET_DEADLINE_PCT} % in every run "
          f"(worst {v['worst_deadline_pct']:.3f}), every watchdog trip on a measured stall ({v['watchdog_trips']} trips, "
          f"{v['trips_without_a_stall']} without): {'met' if v['meets_targets'] else 'NOT met'}")
    (outp / "summary.json").parent.mkdir(parents=True, exist_ok=True)
    (outp / "summary.json").write_text(json.dumps({"verdict": v, "runs": [
        {"end_to_end": r["hops"]["end_to_end"], "deadline": r["deadline"], "stalls": r["stalls"],
         "watchdog_trips": r["watchdog_trips"], "window_s": r["window_s"]} for r in results]}, indent=2) + "\n")
    if not baseline:
        return rc
    print("bench latency: baseline, the same run on the normal scheduler (--no-realtime)", flush=True)
    base, rc_b = _measure(duration_s, outp / "baseline", None, 0, scenario, False)
    if base is None:
        return rc or rc_b
    print(report(base))
    res = results[0]
    a, b = res["hops"]["end_to_end"], base["hops"]["end_to_end"]
    ratio = {q: b[q] / a[q] if a[q] > 0 else math.nan for q in ("p50_ms", "p99_ms")}
    print(f"  end-to-end, {'real-time layout' if realtime else 'normal'} vs the normal scheduler: "
          f"p50 {a['p50_ms']:.3f} vs {b['p50_ms']:.3f} ms (x{ratio['p50_ms']:.2f}), "
          f"p99 {a['p99_ms']:.3f} vs {b['p99_ms']:.3f} ms (x{ratio['p99_ms']:.2f})")
    res["baseline_normal_scheduler"] = {"end_to_end": b, "ratio": ratio, "out": str(outp / "baseline")}
    return rc
