"""The drift controller core: mode machine + predictor + Goh & Gerdes drift control.

One `step(ins, feedback) -> ControlCommand` per 10 ms, pure and clock-free (the
time comes from the messages). Per step, in the paper's order (Figs. 2-3):

1. predictor (controller/predictor.py): the measured state brought forward over the
   actuator latency with the command history; the controller uses the predicted
   state everywhere in place of the measured one;
2. trajectory dynamics: path matching at the predicted pose -> e, dphi and the
   reference (kappa, beta_ref, r_ref, V_ref and their rates);
3. imposed error dynamics (error_dynamics.py) -> phi_dot_des, r_dot_des;
4. NMI with tangent space and YSPP (nmi.py), the thrust-angle range limited by the
   drivetrain and the Delta-omega constraint -> delta_cmd, gamma_des, F_xr,des;
5. tyre slip mapping (slip_mapping.py) -> omega_des; wheel-speed loop
   (wheel_speed.py) -> engine torque;
6. brake velocity control (brake_control.py), outside the NMI.

The mode machine hands the car between the transitional (Stanley) controller and
the drift controller along the reference's segments: STANDSTILL -> LAUNCH (approach)
-> DRIFT_ENTRY (entry) -> DRIFT (circles and figure-eight transitions) -> EXIT (exit)
-> RETURN (Stanley, back to the start) -> STOP, and ABORT on spin-out (|beta| or
|r| beyond a recoverable bound, or a lateral error beyond the abort limit) or stale /
invalid input (INS invalid or not locked, a time step missing, or the vehicle feedback invalid
for longer than `stale_s`: a feedback frame timed out at the gateway).
"""

from __future__ import annotations

import math

import msgspec
import numpy as np

from driftgate.bus.messages import MODE_ACTIVE, MODE_SAFE_STOP, ControlCommand, InsState, VehicleFeedback
from driftgate.vehicle.load_transfer import wheel_loads
from driftgate.vehicle.params import VehicleParams, pack_chassis
from driftgate.vehicle.tire import T_VXLOW, load_tire

from . import nmi
from .brake_control import BrakeGains, brake_command
from .error_dynamics import IedGains, imposed_error_dynamics, sideslip_integral
from .friction_estimator import FrictionEstimatorGains, RearFrictionEstimator
from .modes import Mode
from .recovery import RecoveryGains, recovery_command, should_recover
from .path_matching import PathMatcher, interp_column
from .predictor import P_BETA, P_OMEGA, P_PSI, P_R, P_V, P_X, P_Y, Predictor
from .slip_mapping import (
    gamma_for_omega_tsm,
    gamma_interval_for_domega,
    gamma_interval_mf,
    omega_des_mf,
    omega_des_tsm,
    rear_force_angle,
)
from .stanley import StanleyController
from driftgate.mission.trajectory import SEG_ENTRY, SEG_EXIT, Trajectory
from .wheel_speed import WheelSpeedGains, wheel_speed_torque


class DriftGains(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    ied: IedGains = IedGains()
    wheel: WheelSpeedGains = WheelSpeedGains()
    brake: BrakeGains = BrakeGains()
    d_omega_max_radps: float = 14.0  # Delta-omega constraint |omega_des - omega| (tuned on figure8, worst-case plant)
    kappa_min: float = 0.12  # keep the rear axle sliding: omega_des >= V cos(beta) (1 + kappa_min) / R
    friction: FrictionEstimatorGains = FrictionEstimatorGains()
    # [1/s^2] integral of the sideslip error (error_dynamics.sideslip_integral; 0 until issue 9: the dry
    # circles' ~0.1 rad under-drift carried into every figure-eight transition, docs/CONTROLLER.md)
    k_beta_i: float = 0.5
    beta_i_limit_radps: float = 0.03  # clamp of the integral's yaw-rate contribution (0.05-0.15 wound up on the dry surface: overshoot on wet patches)
    tsm: str = "mf"  # "paper": TSMmod (isotropic tyre); "mf": invert the MF5.2 rear force direction
    # NMI rear force magnitude: "mf": s * |F_MF(predicted state)| (s the estimated surface scale);
    # "constant": mu_r_hat * F_zr (the paper's friction circle of fixed radius)
    rear_force: str = "mf"
    mu_r: float = 0.0  # rear saturated friction; 0: from the drift equilibrium at the reference
    # without a recovery (recovery.enabled false): ABORT beyond these in the drift modes; with it,
    # RECOVERY beyond them (or on recovery.py's earlier triggers), ABORT only past last_resort_beta_rad
    abort_beta_rad: float = 1.0  # recoverable sideslip bound
    abort_yaw_rate_radps: float = 2.5
    abort_lateral_m: float = 9.0
    recovery: RecoveryGains = RecoveryGains()
    last_resort_beta_rad: float = 1.2  # (the spin-out bound of metrics.py: the ABORT brakes the front, which feeds a spin)
    stale_s: float = 0.05  # INS older than this (or a gap in t), or feedback invalid this long -> ABORT
    n_boundary: int = 24  # points per edge of the tangent-space boundary output


class DriftDebug(msgspec.Struct):
    """What the trackside view draws, refreshed every step (arrays reused)."""

    demand: np.ndarray  # (r_dot_des, phi_dot_des)
    projected: np.ndarray  # achieved (r_dot, phi_dot)
    boundary: np.ndarray  # (4*n, 2) closed polyline
    fold: np.ndarray  # (n, 2), nan outside the box
    status: int = nmi.STATUS_INSIDE
    gamma_des: float = 0.0
    omega_des: float = 0.0
    fxr_des: float = 0.0
    r_syn: float = 0.0
    beta_ref: float = 0.0
    e: float = 0.0
    dphi: float = 0.0
    V_eq: float = 0.0


class DriftController:
    def __init__(
        self,
        vp: VehicleParams,
        traj: Trajectory,
        *,
        predictor: bool = True,
        brake: bool = True,
        dw_constraint: bool = True,
        horizon_s: float = 0.17,
        extra_latency_s: float = 0.0,
        mu_model: float = 1.0,
        mu_r: float | None = None,
        gains: DriftGains | None = None,
        grip_mu: float = 0.7,
        recovery: bool = True,
    ):
        self.vp = vp
        self.traj = traj
        self.g = gains or DriftGains()
        if self.g.recovery.enabled != recovery:
            self.g = msgspec.structs.replace(self.g, recovery=msgspec.structs.replace(self.g.recovery, enabled=recovery))
        self.use_brake = brake
        self.dw_constraint = dw_constraint
        self.mu_model = mu_model
        self.grip_mu = grip_mu
        self.cp = pack_chassis(vp)
        self.tp = load_tire(vp=vp)
        self.v_low = float(self.tp[T_VXLOW])
        if self.g.tsm not in ("mf", "paper"):
            raise ValueError(f"DriftGains.tsm={self.g.tsm!r}: expected 'mf' or 'paper'")
        if self.g.rear_force not in ("mf", "constant"):
            raise ValueError(f"DriftGains.rear_force={self.g.rear_force!r}: expected 'mf' or 'constant'")
        if self.g.friction.mode not in ("scale", "force"):
            raise ValueError(f"FrictionEstimatorGains.mode={self.g.friction.mode!r}: expected 'scale' or 'force'")
        self.matcher = PathMatcher(traj)
        self.stanley = StanleyController(vp)
        self.predictor = Predictor(vp, horizon_s=horizon_s, extra_latency_s=extra_latency_s, enabled=predictor)
        self.mu_r = float(mu_r if mu_r is not None else (self.g.mu_r if self.g.mu_r > 0 else 0.75 * mu_model))
        fz_front_wheel = 0.5 * vp.chassis.mass_kg * vp.chassis.gravity_mps2 * vp.chassis.cg_to_rear_axle_m / vp.chassis.wheelbase_m
        self.ctx = nmi.make_context(self.tp, fz_front_wheel)
        self.mu_est = RearFrictionEstimator(
            vp.chassis.mass_kg, vp.chassis.yaw_inertia_kgm2, vp.chassis.cg_to_front_axle_m,
            vp.chassis.cg_to_rear_axle_m, 0.5 * vp.chassis.air_density_kgpm3 * vp.chassis.drag_area_m2,
            self.mu_r, self.g.friction,
        )
        self.sol = np.zeros(nmi.O_SIZE)
        self.fz = np.zeros(4)
        c = vp.chassis
        self.ctx[nmi.N_A] = c.cg_to_front_axle_m
        self.ctx[nmi.N_B] = c.cg_to_rear_axle_m
        self.ctx[nmi.N_IZ] = c.yaw_inertia_kgm2
        self.ctx[nmi.N_M] = c.mass_kg
        self.ctx[nmi.N_LOCK] = vp.steering.lock_rad
        self.ctx[nmi.N_MUF] = mu_model
        # d r_ref / ds for r_dot_ref = V d r_ref/ds
        self._ss = np.ascontiguousarray(traj.s)
        self._dr_ds = np.ascontiguousarray(np.gradient(traj.r_ref, traj.s))
        self._beta_ref_max = float(np.max(np.abs(traj.beta_ref)))  # the recovery's bounds (recovery.py)
        self._r_ref_max = float(np.max(np.abs(traj.r_ref)))
        n = self.g.n_boundary
        self.debug = DriftDebug(
            demand=np.zeros(2), projected=np.zeros(2), boundary=np.zeros((4 * n, 2)), fold=np.zeros((n, 2))
        )
        self.mode = Mode.STANDSTILL
        self.seq = 0
        self._t_prev: float | None = None
        self._fb_bad_since: float | None = None  # INS time of the first step with invalid feedback
        self._omega_des_prev: float | None = None
        self._last_delta = 0.0
        self._omega_des_dot = 0.0
        self._beta_int = 0.0
        self._nmi_ok_t: float | None = None  # the last drift step whose NMI found a solution
        self._mu_ok_t: float | None = None  # the last drift step with the grip estimate above collapse
        self._in_grip = False  # RECOVERY: the sideslip was caught, the stop phase
        self.recovery_reason = ""  # why the last RECOVERY began
        self.last_match = None
        self.x_pred = np.zeros(9)

    # -- ControllerCore ------------------------------------------------------------
    def reset(self, ins: InsState, fb: VehicleFeedback) -> None:
        self.matcher.reset()
        self.stanley.reset(fb.steer_angle_rad)
        self.predictor.reset()
        self.mu_est.reset()
        self.mode = Mode.STANDSTILL
        self.seq = 0
        self._t_prev = None
        self._fb_bad_since = None
        self._omega_des_prev = None
        self._omega_des_dot = 0.0
        self._beta_int = 0.0
        self._nmi_ok_t = self._mu_ok_t = None
        self._in_grip = False
        self.recovery_reason = ""
        self._last_delta = fb.steer_angle_rad

    def step(self, ins: InsState, fb: VehicleFeedback) -> ControlCommand:
        t = ins.t_ns * 1e-9
        stale = (not ins.valid) or ins.nav_status != 4 or ins.age_s > self.g.stale_s
        if self._t_prev is not None and (t - self._t_prev > self.g.stale_s or t <= self._t_prev):
            stale = True  # a gap, or the state's clock went back (or stood still): no time base
        self._t_prev = t
        # the vehicle's feedback (steering angle, wheel speed, torque: the predictor's and the
        # wheel-speed loop's inputs) marked invalid by the gateway (a frame timed out) for longer
        # than the INS may be stale, while the car applies the commands (its last drift mode
        # ACTIVE or SAFE_STOP; before the hand-over the controller only runs in the shadow): ABORT
        if fb.valid or fb.drift_mode not in (MODE_ACTIVE, MODE_SAFE_STOP):
            self._fb_bad_since = None
        elif self._fb_bad_since is None:
            self._fb_bad_since = t
        elif t - self._fb_bad_since > self.g.stale_s:
            stale = True

        xp = self.predictor.predict(
            ins.yaw_rate_radps, ins.beta_rad, ins.speed_mps, fb.wheel_speed_rear_radps,
            ins.x_m, ins.y_m, ins.psi_rad, fb.steer_angle_rad, fb.engine_torque_nm,
            ins.ax_mps2, ins.ay_mps2, self.mu_model,
        )
        self.x_pred[:] = xp
        r, beta, V = float(xp[P_R]), float(xp[P_BETA]), float(xp[P_V])
        omega = float(xp[P_OMEGA])
        psi = float(xp[P_PSI])
        moving = ins.speed_mps > 0.5
        course = psi + beta if moving else ins.psi_rad
        m = self.matcher.update(float(xp[P_X]), float(xp[P_Y]), course)
        self.last_match = m

        self._update_mode(ins, m, stale, t, V)
        if self.mode in (Mode.DRIFT_ENTRY, Mode.DRIFT, Mode.EXIT):
            delta, tau, brake = self._drift_step(ins, fb, m, r, beta, V, omega)
            if self.debug.status != nmi.STATUS_NO_SOLUTION or self._nmi_ok_t is None:
                self._nmi_ok_t = t
            if self.mu_est.scale >= self.g.recovery.mu_collapse or self._mu_ok_t is None:
                self._mu_ok_t = t
        elif self.mode == Mode.RECOVERY:
            self._in_grip = self._in_grip or abs(beta) < self.g.recovery.grip_beta_rad
            delta, tau, brake = recovery_command(
                self.g.recovery, V, beta, r, omega, self.vp.chassis.cg_to_front_axle_m,
                self.vp.wheels.wheel_radius_m, self.vp.steering.lock_rad, self._in_grip)
        elif self.mode == Mode.ABORT:
            delta, tau, brake = fb.steer_angle_rad, 0.0, 2000.0 if ins.speed_mps > 0.2 else 1500.0
        elif self.mode == Mode.STOP and self.recovery_reason:  # stopped by a recovery, off the path: hold
            delta, tau, brake = 0.0, 0.0, self.g.recovery.hold_brake_nm
        else:
            delta, tau, brake = self._stanley_step(t, ins, m)
        self.predictor.push_command(delta, tau)
        self._last_delta = float(delta)
        self.seq += 1
        return ControlCommand(
            t_ns=ins.t_ns, seq=self.seq, steer_angle_rad=float(delta), engine_torque_nm=float(tau),
            brake_torque_nm=float(brake), mode=int(self.mode), source_seq=ins.seq,
        )

    # -- mode machine ----------------------------------------------------------------
    def _update_mode(self, ins: InsState, m, stale: bool, t: float, V: float) -> None:
        g = self.g
        if self.mode == Mode.ABORT:
            return
        drifting = self.mode in (Mode.DRIFT_ENTRY, Mode.DRIFT, Mode.EXIT)
        if stale and self.mode != Mode.STANDSTILL:
            self.mode = Mode.ABORT
            return
        if self.mode == Mode.RECOVERY:
            if abs(ins.beta_rad) > g.last_resort_beta_rad:
                self.mode = Mode.ABORT
            elif self._in_grip and V < g.recovery.rest_speed_mps:
                self.mode = Mode.STOP
            return
        beyond = drifting and (abs(ins.beta_rad) > g.abort_beta_rad or abs(ins.yaw_rate_radps) > g.abort_yaw_rate_radps
                               or abs(m.e) > g.abort_lateral_m)
        if drifting and g.recovery.enabled:
            why = "bounds" if beyond else should_recover(
                g.recovery, ins.beta_rad, ins.yaw_rate_radps, self._beta_ref_max, self._r_ref_max,
                t - self._nmi_ok_t if self._nmi_ok_t is not None else 0.0,
                t - self._mu_ok_t if self._mu_ok_t is not None else 0.0)
            if why:
                self.mode = Mode.ABORT if abs(ins.beta_rad) > g.last_resort_beta_rad else Mode.RECOVERY
                self.recovery_reason = why
                self._in_grip = False
                return
        elif beyond:
            self.mode = Mode.ABORT
            return
        prev = self.mode
        if self.mode == Mode.STANDSTILL and not stale:
            self.mode = Mode.LAUNCH
        if self.mode == Mode.LAUNCH and m.in_drift:
            self.mode = Mode.DRIFT_ENTRY
        if self.mode == Mode.DRIFT_ENTRY and m.segment_id != SEG_ENTRY and m.in_drift:
            self.mode = Mode.DRIFT
        if self.mode in (Mode.DRIFT_ENTRY, Mode.DRIFT) and m.segment_id == SEG_EXIT:
            self.mode = Mode.EXIT
        if self.mode in (Mode.DRIFT_ENTRY, Mode.DRIFT, Mode.EXIT) and not m.in_drift:
            self.mode = Mode.RETURN
        if self.mode == Mode.RETURN and m.progress_done and ins.speed_mps < 0.3:
            self.mode = Mode.STOP
        if prev != self.mode and self.mode == Mode.RETURN:
            self.stanley.reset(self._last_delta)

    # -- transitional controller ------------------------------------------------------
    def _stanley_step(self, t: float, ins: InsState, m):
        return self.stanley.step_grip(ins, m, self.grip_mu)

    # -- drift controller --------------------------------------------------------------
    def _drift_step(self, ins: InsState, fb: VehicleFeedback, m, r: float, beta: float, V: float, omega: float):
        g = self.g
        ig = g.ied
        vp = self.vp
        cp = self.cp
        wheel_loads(cp, ins.ax_mps2, ins.ay_mps2, self.fz)
        beta_dot_ref = m.dbeta_ref_ds * V
        r_dot_ref = interp_column(self._ss, self._dr_ds, m.s) * V
        phidot_des, rdot_des, r_syn, _ = imposed_error_dynamics(
            m.e, m.dphi, beta, r, V, m.kappa, m.beta_ref, beta_dot_ref, r_dot_ref,
            ig.k_e, ig.k_edot, ig.k_beta, ig.k_r, ig.cos_dphi_min, ig.v_min_mps,
        )
        if g.k_beta_i > 0.0:
            # integral of the sideslip error (driftgate's extension): removes the steady
            # offset that model mismatch leaves; frozen while the reference sideslip moves
            # (entry, transitions, exit) and clamped
            self._beta_int, dr = sideslip_integral(
                self._beta_int, beta, m.beta_ref, beta_dot_ref, 0.01, g.k_beta_i, g.beta_i_limit_radps)
            r_syn += dr
            rdot_des += ig.k_r * dr
        ctx = self.ctx
        fzr = self.fz[2] + self.fz[3]
        R = vp.wheels.wheel_radius_m
        b = vp.chassis.cg_to_rear_axle_m
        tr = vp.chassis.track_rear_m
        f_model = 0.0
        if g.friction.mode == "scale":
            # the model's rear force magnitude at the measured state (present wheel speed
            # from the pre-predictor): the estimate becomes the surface's friction scale
            _, f_model = rear_force_angle(
                self.predictor.omega_present, ins.speed_mps, ins.beta_rad, ins.yaw_rate_radps, b, tr, R,
                self.fz[2], self.fz[3], self.tp, self.mu_model, self.v_low,
            )
        mu_r = self.mu_est.update(
            ins.yaw_rate_radps, ins.ax_mps2, ins.ay_mps2, ins.speed_mps, ins.beta_rad, fb.steer_angle_rad, fzr,
            f_model,
        )
        if g.rear_force == "mf":
            # the saturated rear force magnitude the NMI inverts with: the controller's MF rear
            # axle at the predicted state (its slip, its loads) times the estimated surface scale
            # mu_r_hat / mu_r,nominal; the slip mapping (tsm="mf") inverts the same tyre
            _, f_pred = rear_force_angle(omega, V, beta, r, b, tr, R, self.fz[2], self.fz[3], self.tp, self.mu_model, self.v_low)
            ctx[nmi.N_MUFR] = (mu_r / self.mu_r if self.mu_r > 0.0 else 1.0) * f_pred
        else:
            ctx[nmi.N_MUFR] = mu_r * fzr
        ctx[nmi.N_V] = V
        ctx[nmi.N_BETA] = beta
        ctx[nmi.N_R] = r
        ctx[nmi.N_FZFL] = self.fz[0]
        ctx[nmi.N_FZFR] = self.fz[1]
        dt_ = vp.drivetrain
        # thrust-angle range: drivetrain force limits and the Delta-omega constraint
        glo, ghi = -0.5 * math.pi, 0.5 * math.pi
        # drift direction from the reference, not from the measured sideslip (which has the
        # wrong sign while a drift is being initiated from grip cornering)
        ccw = m.beta_ref < 0.0 or (m.beta_ref == 0.0 and m.kappa >= 0.0)
        F = ctx[nmi.N_MUFR]
        f_max = dt_.drivetrain_efficiency * dt_.drift_gear_ratio * dt_.engine_torque_max_nm / R
        if F > f_max > 0.0:
            c = math.acos(f_max / F)
            glo, ghi = (c, ghi) if ccw else (glo, -c)
        use_mf = g.tsm == "mf"
        if self.dw_constraint:
            if use_mf:
                lo, hi = gamma_interval_mf(
                    omega, g.d_omega_max_radps, V, beta, r, b, tr, R, self.fz[2], self.fz[3],
                    self.tp, self.mu_model, self.v_low,
                )
            else:
                lo, hi = gamma_interval_for_domega(
                    omega, g.d_omega_max_radps, V, beta, r, b, tr, R, self.fz[2], self.fz[3]
                )
            glo, ghi = _intersect(glo, ghi, lo, hi)
        if g.kappa_min > 0.0:
            # the NMI assumes a saturated rear axle: do not let the wheel slow towards free
            # rolling, where the rear tyre regains lateral grip and the drift snaps back
            w_min = V * math.cos(beta) * (1.0 + g.kappa_min) / R
            if use_mf:
                g_min, _ = rear_force_angle(w_min, V, beta, r, b, tr, R, self.fz[2], self.fz[3], self.tp, self.mu_model, self.v_low)
            else:
                g_min = gamma_for_omega_tsm(w_min, V, beta, r, b, tr, R, self.fz[2], self.fz[3])
            if ccw:
                glo, ghi = _intersect(glo, ghi, -0.5 * math.pi, g_min)
            else:
                glo, ghi = _intersect(glo, ghi, g_min, 0.5 * math.pi)
        ctx[nmi.N_GLO] = glo
        ctx[nmi.N_GHI] = ghi
        status = nmi.nmi_solve(ctx, self.tp, rdot_des, phidot_des, self._last_delta, self.sol)
        sol = self.sol
        delta = float(sol[nmi.O_DELTA])
        gamma = float(sol[nmi.O_GAMMA]) if status != nmi.STATUS_NO_SOLUTION else 0.5 * (glo + ghi)
        fxr = float(sol[nmi.O_FXR]) if status != nmi.STATUS_NO_SOLUTION else 0.0
        if use_mf:
            omega_des = omega_des_mf(gamma, V, beta, r, b, tr, R, self.fz[2], self.fz[3], self.tp, self.mu_model, self.v_low)
        else:
            omega_des = omega_des_tsm(gamma, V, beta, r, b, tr, R, self.fz[2], self.fz[3])
        dt = 0.01
        if self._omega_des_prev is None or not g.wheel.omega_dot_ff:
            omega_des_dot = 0.0
        else:
            raw = (omega_des - self._omega_des_prev) / dt
            raw = max(min(raw, g.wheel.omega_dot_max), -g.wheel.omega_dot_max)
            a = dt / (dt + g.wheel.omega_dot_filter_s) if g.wheel.omega_dot_filter_s > 0.0 else 1.0
            omega_des_dot = self._omega_des_dot + a * (raw - self._omega_des_dot)
        self._omega_des_dot = omega_des_dot
        self._omega_des_prev = omega_des
        tau = wheel_speed_torque(
            omega_des, omega_des_dot, omega, fxr, R, vp.wheels.rear_axle_inertia_kgm2,
            dt_.drivetrain_efficiency, dt_.drift_gear_ratio, g.wheel.k_omega,
            dt_.engine_torque_min_nm, dt_.engine_torque_max_nm, dt_.engine_power_max_w, dt_.engine_idle_speed_radps,
        )
        V_eq = m.V_ref
        brake = brake_command(V, V_eq, g.brake.k_brk, g.brake.saturation_nm) if self.use_brake else 0.0
        d = self.debug
        d.demand[0] = rdot_des
        d.demand[1] = phidot_des
        d.projected[0] = sol[nmi.O_RDOT]
        d.projected[1] = sol[nmi.O_PHIDOT]
        d.status = int(status)
        d.gamma_des = gamma
        d.omega_des = omega_des
        d.fxr_des = fxr
        d.r_syn = r_syn
        d.beta_ref = m.beta_ref
        d.e = m.e
        d.dphi = m.dphi
        d.V_eq = V_eq
        return delta, tau, brake

    def tangent_space(self) -> tuple[np.ndarray, np.ndarray]:
        """Boundary and fold of the tangent space at the last drift step (for the trackside view)."""
        d = self.debug
        nmi.tangent_space_boundary(self.ctx, self.tp, self.g.n_boundary, d.boundary, d.fold)
        return d.boundary, d.fold


def _intersect(lo1: float, hi1: float, lo2: float, hi2: float) -> tuple[float, float]:
    """Intersection of two intervals; if empty, the point of the second nearest the first
    (the later constraint wins)."""
    lo, hi = max(lo1, lo2), min(hi1, hi2)
    if hi >= lo:
        return lo, hi
    p = hi2 if hi2 < lo1 else lo2
    return p, p
