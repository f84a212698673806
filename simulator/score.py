"""`driftgate report DIR`: score a recorded drive from the car's own measurements.

A real drive has no simulator truth, so its metrics come from what the car measured: every valid
`ins/state` (the INS's pose, sideslip, yaw rate and speed) becomes one row of log.parquet, matched
against the mission's reference path by the same PathMatcher and cut by the same end-of-run
rules (simulator/truthlog.py's TruthLog: spin-out, completion, a stop after the gateway left
ACTIVE) as a simulated run, and the same `compute_metrics` and report PNG follow. The other
columns come from the messages of the same instant:

- the command computed from that state (`control/command` whose `source_seq` is the state's seq):
  the controller's mode and its set-points (before the gateway's shaping);
- the newest `vehicle/feedback` at or before it: the measured steering, torque, brake, the rear
  wheel speed and the ECU's drift mode;
- the newest `gateway/status`: the gateway's state.

Unknown on the car, NaN in the log: the true friction (`mu_rear`), the wheel loads, the body
velocities' truth. On the simulated clock (`up --sim --record`) the recording also holds
`sim/truth`; it is never used for the score, only shown beside it (`truth_metrics`) so that the
INS-based figures can be checked against the simulator's own: they differ by the INS's noise.

Time is the recording's own: on the simulated clock the plant's time; on the car
CLOCK_MONOTONIC, shifted so that the first state is at t = 0.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from driftgate.bus import messages as m

from .metrics import METRIC_KEYS, compute_metrics
from .replay import Recording, load
from .truthlog import TruthLog


@dataclass
class DriveScore:
    log: dict[str, np.ndarray]
    reference: dict[str, np.ndarray]
    metrics: dict[str, Any]
    truth_metrics: dict[str, Any] | None  # from sim/truth when the recording holds it (simulation)
    reason: str  # why the scored drive ended (TruthLog.reason), "" = the recording ended first
    states: int  # ins/state messages in the recording
    invalid_states: int  # of them not valid (not scored)
    unpaired_states: int  # valid states without the command computed from them


def _newest_before(msgs: list[Any], t_ns: int, i: int) -> int:
    """Index of the newest of the (time-ordered) msgs at or before t_ns, from index i on; -1 if none."""
    while i + 1 < len(msgs) and msgs[i + 1].t_ns <= t_ns:
        i += 1
    return i if i >= 0 and msgs[i].t_ns <= t_ns else -1


def _mission(rec: Recording, mission: str | None, overrides: list[str]):
    from driftgate.mission.build import build_mission
    from driftgate.mission.config import mission_with_overrides

    src = mission or (str(rec.dir / "mission.toml") if (rec.dir / "mission.toml").exists() else None)
    if src is None:
        raise FileNotFoundError(f"{rec.dir}: no mission.toml in the recording: name the mission that was driven "
                                "with --mission NAME|FILE")
    mc = mission_with_overrides(src, list(overrides))
    return mc, build_mission(mc)


def score(directory: str | Path | Recording, mission: str | None = None,
          overrides: list[str] | None = None) -> DriveScore:
    """Score a recording (a folder or a loaded one); mission: its name or file (default: the
    recording's mission.toml)."""
    rec = directory if isinstance(directory, Recording) else load(directory)
    mc, ms = _mission(rec, mission, overrides or [])
    traj = ms.traj
    states = sorted(rec.get("ins/state"), key=lambda x: (x.t_ns, x.seq))
    if not states:
        raise ValueError(f"{rec.dir}: the recording holds no ins/state: nothing to score")
    cmd_of = {c.source_seq: c for c in rec.get("control/command")}
    feedback = sorted(rec.get("vehicle/feedback"), key=lambda x: x.t_ns)
    status = sorted(rec.get("gateway/status"), key=lambda x: x.t_ns)
    on_sim_clock = bool(rec.get("sim/clock"))
    t0 = 0 if on_sim_clock else states[0].t_ns
    log = TruthLog(traj, len(states) + 1)  # room for every state: the recording ends the log, not a budget
    i_fb = i_gw = -1
    invalid = unpaired = 0
    cmd = m.ControlCommand()
    for st in states:
        if not st.valid:
            invalid += 1
            continue
        i_fb = _newest_before(feedback, st.t_ns, i_fb)
        i_gw = _newest_before(status, st.t_ns, i_gw)
        fb = feedback[i_fb] if i_fb >= 0 else m.VehicleFeedback(valid=False)
        c = cmd_of.get(st.seq)
        if c is None:
            unpaired += 1  # the controller's last command holds (as the gateway would)
        else:
            cmd = c
        row = m.SimTruth(
            t_ns=st.t_ns - t0, seq=st.seq, x_m=st.x_m, y_m=st.y_m, psi_rad=st.psi_rad, vx_mps=st.vx_mps,
            vy_mps=st.vy_mps, yaw_rate_radps=st.yaw_rate_radps, speed_mps=st.speed_mps, beta_rad=st.beta_rad,
            omega_rear_radps=fb.wheel_speed_rear_radps, omega_rear_meas_radps=fb.wheel_speed_rear_radps,
            steer_angle_rad=fb.steer_angle_rad, engine_torque_nm=fb.engine_torque_nm,
            brake_torque_nm=fb.brake_torque_nm, steer_cmd_rad=cmd.steer_angle_rad,
            engine_torque_cmd_nm=cmd.engine_torque_nm, brake_cmd_nm=cmd.brake_torque_nm, ax_mps2=st.ax_mps2,
            ay_mps2=st.ay_mps2, fz_rl_n=math.nan, fz_rr_n=math.nan, mu=math.nan, ecu_mode=fb.drift_mode,
            gateway_mode=status[i_gw].state if i_gw >= 0 else 0, controller_mode=cmd.mode)
        if not log.add(row):
            break
    cols = log.log()
    start_xy = (float(traj.x[0]), float(traj.y[0]))
    metrics = compute_metrics(cols, mc.track.beta_ref_rad, start_xy, wall_time_s=_wall_span_s(rec))
    truth = None
    truths = sorted(rec.get("sim/truth"), key=lambda x: x.t_ns)
    if truths:
        tl = TruthLog(traj, len(truths))
        for tr in truths:
            if not tl.add(tr):
                break
        truth = compute_metrics(tl.log(), mc.track.beta_ref_rad, start_xy)
    return DriveScore(cols, traj.to_table(), metrics, truth, log.reason if log.done else "", len(states),
                      invalid, unpaired)


def _wall_span_s(rec: Recording) -> float:
    """wall_time_s of a drive: the wall-clock time its recording spans (recording.json), else NaN."""
    from driftgate.monitor.recorder import SUMMARY_FILE

    try:
        summary = json.loads((rec.dir / SUMMARY_FILE).read_text())
        return (int(summary["last_rx_ns"]) - int(summary["first_rx_ns"])) * 1e-9
    except (OSError, ValueError, KeyError, TypeError):
        return math.nan


def write(res: DriveScore, out_dir: str | Path, title: str) -> dict[str, Path]:
    """log.parquet, reference.parquet, metrics.json (+ truth_metrics.json in simulation), report.png."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from .report import metrics_title, plot_log

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"log": out / "log.parquet", "reference": out / "reference.parquet", "metrics": out / "metrics.json",
             "report": out / "report.png"}
    pq.write_table(pa.table(res.log), paths["log"])
    pq.write_table(pa.table(res.reference), paths["reference"])
    paths["metrics"].write_text(json.dumps(res.metrics, indent=2) + "\n")
    if res.truth_metrics is not None:
        paths["truth_metrics"] = out / "truth_metrics.json"
        paths["truth_metrics"].write_text(json.dumps(res.truth_metrics, indent=2) + "\n")
    plot_log(res.log, res.reference, res.metrics, metrics_title(title, res.metrics) + " (from the INS)",
             paths["report"])
    return paths


def table(res: DriveScore) -> str:
    """The metrics, with the simulator's own beside them when the recording holds its truth."""
    lines = []
    head = f"  {'metric':<30} {'INS':>10}"
    if res.truth_metrics is not None:
        head += f" {'sim truth':>10} {'diff':>9}"
    lines.append(head)
    for k in METRIC_KEYS:
        if k == "wall_time_s":
            continue
        v = res.metrics.get(k)
        line = f"  {k:<30} {_fmt(v):>10}"
        if res.truth_metrics is not None:
            w = res.truth_metrics.get(k)
            diff = f"{v - w:+.3f}" if isinstance(v, float) and isinstance(w, float) else ""
            line += f" {_fmt(w):>10} {diff:>9}"
        lines.append(line)
    return "\n".join(lines)


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, float):
        return f"{v:.3f}"
    return str(v)
