"""Run metrics (DESIGN.md's metrics.json contract), computed from the log alone.

`compute_metrics(log, beta_target, start_xy)` needs only columns of log.parquet,
so anyone can recompute metrics.json from log.parquet + reference.parquet
(tests/test_metrics.py does). Definitions, over the drift phase
(`in_drift_phase`):

* max_sideslip_rad            max |beta|
* max_sideslip_overshoot_rad  max(max |beta| - beta_target, 0)
* max_lateral_error_m         max |e_lat| (CG to the matched reference point)
* max_heading_error_rad       max |dphi| (course-angle error phi - phi_ref)
* max_yaw_rate_radps          max |r|
* min_speed_mps / max_speed_mps
* spun_out                    |beta| > 1.2 rad or |e_lat| > 10 m at any time after drift entry
* completed                   every planned lap driven (the matcher reached the path's end)
                              and the car at rest near the start
* sideslip_error_rms_rad      RMS of beta - beta_ref (driftgate's extra: the oscillation measure
                              of the latency sweep)
* max_sideslip_error_rad      max |beta - beta_ref|
* max_speed_overshoot_mps     max(V - V_ref) (the transitions' speed-up that brake control limits)
* aborted                     the controller's ABORT at any time (the gateway's safe stop followed)
* recovered                   the controller's RECOVERY at any time (a drift given up for grip and a
                              stop); path loss from then on is no spin-out: the stop leaves the path
"""

from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from driftgate.bus.messages import ControllerMode

SPIN_BETA_RAD = 1.2
SPIN_LATERAL_M = 10.0
REST_SPEED_MPS = 0.3
NEAR_START_M = 3.0

METRIC_KEYS = (
    "max_sideslip_rad",
    "max_sideslip_overshoot_rad",
    "max_lateral_error_m",
    "max_heading_error_rad",
    "max_yaw_rate_radps",
    "min_speed_mps",
    "max_speed_mps",
    "spun_out",
    "completed",
    "sim_time_s",
    "wall_time_s",
    "sideslip_error_rms_rad",
    "max_sideslip_error_rad",
    "max_speed_overshoot_mps",
    "aborted",
    "recovered",
)
MODE_ABORT = int(ControllerMode.ABORT)  # the log's `mode` column
MODE_RECOVERY = int(ControllerMode.RECOVERY)


def spin_out_mask(beta: np.ndarray, e_lat: np.ndarray, after_entry: np.ndarray,
                  following: np.ndarray | None = None) -> np.ndarray:
    """following: the rows where the controller follows the path (before any RECOVERY); path loss
    counts only there (all rows if None)."""
    lost = np.abs(e_lat) > SPIN_LATERAL_M
    if following is not None:
        lost &= following
    return after_entry & ((np.abs(beta) > SPIN_BETA_RAD) | lost)


def compute_metrics(
    log: Mapping[str, np.ndarray],
    beta_target_rad: float,
    start_xy: tuple[float, float],
    path_done: bool | None = None,
    wall_time_s: float = float("nan"),
) -> dict[str, float | bool]:
    t = np.asarray(log["t"], dtype=float)
    beta = np.asarray(log["beta"], dtype=float)
    e = np.asarray(log["e_lat"], dtype=float)
    dphi = np.asarray(log["dphi"], dtype=float)
    r = np.asarray(log["r"], dtype=float)
    V = np.asarray(log["V"], dtype=float)
    drift = np.asarray(log["in_drift_phase"], dtype=bool)
    after_entry = np.cumsum(drift) > 0
    mode = np.asarray(log["mode"]) if "mode" in log else np.zeros(len(t), dtype=np.int16)
    following = np.cumsum(mode == MODE_RECOVERY) == 0  # from the first RECOVERY row on: a stop off the path
    spun = bool(np.any(spin_out_mask(beta, e, after_entry, following)))

    def mx(a: np.ndarray) -> float:
        return float(np.max(np.abs(a[drift]))) if drift.any() else 0.0

    max_beta = mx(beta)
    beta_err = beta - np.asarray(log["beta_ref"], dtype=float)
    rms_err = float(np.sqrt(np.mean(beta_err[drift] ** 2))) if drift.any() else 0.0
    if path_done is None:
        path_done = bool(np.asarray(log["path_done"], dtype=bool)[-1]) if "path_done" in log else False
    x_end = float(np.asarray(log["x"])[-1])
    y_end = float(np.asarray(log["y"])[-1])
    at_rest_near_start = (
        float(V[-1]) < REST_SPEED_MPS
        and math.hypot(x_end - start_xy[0], y_end - start_xy[1]) < NEAR_START_M
    )
    return {
        "max_sideslip_rad": max_beta,
        "max_sideslip_overshoot_rad": max(max_beta - beta_target_rad, 0.0),
        "max_lateral_error_m": mx(e),
        "max_heading_error_rad": mx(dphi),
        "max_yaw_rate_radps": mx(r),
        "min_speed_mps": float(np.min(V[drift])) if drift.any() else 0.0,
        "max_speed_mps": float(np.max(V[drift])) if drift.any() else 0.0,
        "spun_out": spun,
        "completed": bool(path_done and at_rest_near_start and not spun),
        "sim_time_s": float(t[-1] - t[0]) if len(t) else 0.0,
        "wall_time_s": float(wall_time_s),
        "sideslip_error_rms_rad": rms_err,
        "max_sideslip_error_rad": mx(beta_err),
        "max_speed_overshoot_mps": float(np.max((V - np.asarray(log["V_ref"], dtype=float))[drift])) if drift.any() else 0.0,
        "aborted": bool(np.any(mode == MODE_ABORT)),
        "recovered": bool(np.any(mode == MODE_RECOVERY)),
    }
