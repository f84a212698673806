"""Ground truth -> the rows of log.parquet (the same code in `driftgate sim` and `up --sim`).

`TruthLog.add(SimTruth)` appends one row per control period: the plant-side values the truth
carries, and the path-matching columns from its own PathMatcher (truth matched against the
reference, as the controller matches its measurements). It also decides when a run ends, with
the DESIGN.md definitions: a spin-out (|beta| > 1.2 rad or |e| > 10 m after drift entry; the row
that shows it is the last) or completion (path done and at rest for 1 s), or a stop (the
gateway left ACTIVE, for a safe stop or for the driver, or the controller's RECOVERY stopped the car,
and the car has been at rest for 1 s),
or the time budget.
Rows after the end are ignored, so a recorder that keeps receiving truth cuts the log where the
lockstep runner stopped.
"""

from __future__ import annotations

import math

import numpy as np

from driftgate.bus.messages import MODE_ACTIVE, ControllerMode, SimTruth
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
_COLUMN_TYPES = tuple([(k, np.float64) for k in LOG_FLOAT_COLUMNS] + [(k, np.int16) for k in LOG_INT_COLUMNS]
                      + [(k, np.bool_) for k in LOG_BOOL_COLUMNS])
REST_ROWS = 100  # at rest (V < 0.1 m/s) this many periods after the path is done: completed


class TruthLog:
    def __init__(self, traj, n_max: int):
        self.matcher = PathMatcher(traj)
        self.matcher.reset()
        self.n_max = int(n_max)
        # one tuple per add, the columns in _COLUMN_TYPES' order (a list append; the columns are made
        # once, by `log`: a numpy row write per period cost ~1 us more)
        self._rows: list[tuple] = []
        self.entered = False
        self.recovering = False  # the controller gave the drift up (RECOVERY): it no longer follows the path
        self.spun_out = False
        self.completed = False
        self.rest_rows = 0
        self.was_active = False
        self.stopped = False  # the gateway left ACTIVE and the car came to rest
        self.stop_rows = 0
        self.last_t_ns: int | None = None
        self.out_of_order = 0

    @property
    def n(self) -> int:
        """Rows so far."""
        return len(self._rows)

    @property
    def done(self) -> bool:
        return self.spun_out or self.completed or self.stopped or self.n >= self.n_max

    @property
    def reason(self) -> str:
        if self.spun_out:
            return "spun out"
        if self.completed:
            return "scenario completed"
        if self.stopped:
            return ("the controller recovered the car from the drift; it is at rest" if self.recovering
                    else "the gateway left ACTIVE; the car is at rest")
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
        in_drift = bool(mt.in_drift)
        self._rows.append((
            tr.t_ns * 1e-9, tr.x_m, tr.y_m, tr.psi_rad, beta, tr.yaw_rate_radps, tr.speed_mps, tr.vx_mps, tr.vy_mps,
            tr.omega_rear_radps, tr.omega_rear_meas_radps, tr.steer_angle_rad, tr.steer_cmd_rad, tr.engine_torque_nm,
            tr.engine_torque_cmd_nm, tr.brake_torque_nm, tr.brake_cmd_nm, mt.s, mt.e, mt.dphi, mt.beta_ref, mt.r_ref,
            mt.V_ref, mt.kappa, tr.ax_mps2, tr.ay_mps2, tr.mu, tr.fz_rl_n, tr.fz_rr_n,
            tr.controller_mode, tr.ecu_mode, tr.gateway_mode, in_drift, mt.progress_done))
        self.entered = self.entered or in_drift
        self.recovering = self.recovering or tr.controller_mode == ControllerMode.RECOVERY
        # spun out: the sideslip beyond SPIN_BETA_RAD, or the path lost while the controller drives
        # (after the gateway left ACTIVE the car stops where it is: its safe stop leaves the path; so
        # does the controller's RECOVERY, a straight-line stop from where the slide was caught)
        if self.entered and (abs(beta) > SPIN_BETA_RAD
                             or (abs(mt.e) > SPIN_LATERAL_M and tr.gateway_mode == MODE_ACTIVE
                                 and not self.recovering)):
            self.spun_out = True
        if mt.progress_done and tr.speed_mps < 0.1:
            self.rest_rows += 1
            self.completed = self.rest_rows >= REST_ROWS
        else:
            self.rest_rows = 0
        if tr.gateway_mode == MODE_ACTIVE and not (self.recovering and tr.speed_mps < 0.1):
            self.was_active = True
            self.stop_rows = 0
        elif self.was_active and tr.speed_mps < 0.1:
            self.stop_rows += 1
            self.stopped = self.stop_rows >= REST_ROWS and not self.completed
        else:
            self.stop_rows = 0
        return True

    def log(self) -> dict[str, np.ndarray]:
        """The columns of every row so far (float64, int16 and bool as LOG_*_COLUMNS say)."""
        cols = zip(*self._rows) if self._rows else ((),) * len(_COLUMN_TYPES)
        return {key: np.array(col, dtype=dtype) for (key, dtype), col in zip(_COLUMN_TYPES, cols)}

    @property
    def last(self) -> dict[str, float]:
        """The newest row (for progress lines)."""
        if not self._rows:
            return {}
        return dict(zip(LOG_FLOAT_COLUMNS, map(float, self._rows[-1])))


def max_rows(t_max_s: float, dt_s: float) -> int:
    return int(math.ceil(t_max_s / dt_s)) + 1
