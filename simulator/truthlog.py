"""Ground truth -> the rows of log.parquet (the same code in `driftgate sim` and `up --sim`).

`TruthLog.add(SimTruth)` appends one row per control period: the plant-side values the truth
carries, and the path-matching columns from its own PathMatcher (truth matched against the
reference, as the controller matches its measurements). It also decides when a run ends, with
the DESIGN.md definitions: a spin-out (|beta| > 1.2 rad or |e| > 10 m after drift entry; the row
that shows it is the last) or completion (path done and at rest for 1 s), or the time budget.
Rows after the end are ignored, so a recorder that keeps receiving truth cuts the log where the
lockstep runner stopped.
"""

from __future__ import annotations

import math

import numpy as np

from driftgate.bus.messages import SimTruth
from driftgate.controller.path_matching import PathMatcher

from .metrics import SPIN_BETA_RAD, SPIN_LATERAL_M

LOG_FLOAT_COLUMNS = (
    "t", "x", "y", "psi", "beta", "r", "V", "vx", "vy", "omega", "omega_meas",
    "delta", "delta_cmd", "tau", "tau_cmd", "brake", "brake_cmd",
    "s", "e_lat", "dphi", "beta_ref", "r_ref", "V_ref", "kappa_ref",
    "ax", "ay", "mu_rear", "fz_rl", "fz_rr",
)
LOG_INT_COLUMNS = ("mode", "ecu_mode", "gateway_mode")
LOG_BOOL_COLUMNS = ("in_drift_phase", "path_done")
REST_ROWS = 100  # at rest (V < 0.1 m/s) this many periods after the path is done: completed


class TruthLog:
    def __init__(self, traj, n_max: int):
        self.matcher = PathMatcher(traj)
        self.matcher.reset()
        self.n_max = int(n_max)
        self.cols = {k: np.zeros(self.n_max) for k in LOG_FLOAT_COLUMNS}
        self.cols.update({k: np.zeros(self.n_max, dtype=np.int16) for k in LOG_INT_COLUMNS})
        self.cols.update({k: np.zeros(self.n_max, dtype=bool) for k in LOG_BOOL_COLUMNS})
        self.n = 0
        self.entered = False
        self.spun_out = False
        self.completed = False
        self.rest_rows = 0
        self.last_t_ns: int | None = None
        self.out_of_order = 0

    @property
    def done(self) -> bool:
        return self.spun_out or self.completed or self.n >= self.n_max

    @property
    def reason(self) -> str:
        if self.spun_out:
            return "spun out"
        if self.completed:
            return "scenario completed"
        if self.n >= self.n_max:
            return "time budget spent"
        return ""

    def add(self, tr: SimTruth) -> bool:
        """Append the row of one truth message; False once the run has ended (row ignored)."""
        if self.done or tr.t_ns < 0:  # negative time: the hand-over pre-roll of a drift start
            return False
        if self.last_t_ns is not None and tr.t_ns <= self.last_t_ns:
            self.out_of_order += 1
            return False
        self.last_t_ns = tr.t_ns
        beta = tr.beta_rad
        mt = self.matcher.update(tr.x_m, tr.y_m, tr.psi_rad + beta)
        k = self.n
        c = self.cols
        c["t"][k] = tr.t_ns * 1e-9
        c["x"][k] = tr.x_m
        c["y"][k] = tr.y_m
        c["psi"][k] = tr.psi_rad
        c["beta"][k] = beta
        c["r"][k] = tr.yaw_rate_radps
        c["V"][k] = tr.speed_mps
        c["vx"][k] = tr.vx_mps
        c["vy"][k] = tr.vy_mps
        c["omega"][k] = tr.omega_rear_radps
        c["omega_meas"][k] = tr.omega_rear_meas_radps
        c["delta"][k] = tr.steer_angle_rad
        c["delta_cmd"][k] = tr.steer_cmd_rad
        c["tau"][k] = tr.engine_torque_nm
        c["tau_cmd"][k] = tr.engine_torque_cmd_nm
        c["brake"][k] = tr.brake_torque_nm
        c["brake_cmd"][k] = tr.brake_cmd_nm
        c["s"][k] = mt.s
        c["e_lat"][k] = mt.e
        c["dphi"][k] = mt.dphi
        c["beta_ref"][k] = mt.beta_ref
        c["r_ref"][k] = mt.r_ref
        c["V_ref"][k] = mt.V_ref
        c["kappa_ref"][k] = mt.kappa
        c["ax"][k] = tr.ax_mps2
        c["ay"][k] = tr.ay_mps2
        c["mu_rear"][k] = tr.mu
        c["fz_rl"][k] = tr.fz_rl_n
        c["fz_rr"][k] = tr.fz_rr_n
        c["mode"][k] = tr.controller_mode
        c["ecu_mode"][k] = tr.ecu_mode
        c["gateway_mode"][k] = tr.gateway_mode
        in_drift = bool(mt.in_drift)
        c["in_drift_phase"][k] = in_drift
        c["path_done"][k] = mt.progress_done
        self.n = k + 1
        self.entered = self.entered or in_drift
        if self.entered and (abs(beta) > SPIN_BETA_RAD or abs(mt.e) > SPIN_LATERAL_M):
            self.spun_out = True  # spun out: abort
        if mt.progress_done and tr.speed_mps < 0.1:
            self.rest_rows += 1
            self.completed = self.rest_rows >= REST_ROWS
        else:
            self.rest_rows = 0
        return True

    def log(self) -> dict[str, np.ndarray]:
        return {key: col[: self.n].copy() for key, col in self.cols.items()}

    @property
    def last(self) -> dict[str, float]:
        """The newest row (for progress lines)."""
        k = self.n - 1
        if k < 0:
            return {}
        return {key: float(col[k]) for key, col in self.cols.items() if col.dtype.kind == "f"}


def max_rows(t_max_s: float, dt_s: float) -> int:
    return int(math.ceil(t_max_s / dt_s)) + 1
