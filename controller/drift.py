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
from .pyops import pmax, pmin
from .error_dynamics import IedGains, imposed_error_dynamics, sideslip_integral
from .friction_estimator import FrictionEstimatorGains, RearFrictionEstimator, friction_update
from .friction_probe import (DONE as PROBE_DONE, IDLE as PROBE_IDLE, FrictionProbe, FrictionProbeGains,
                             longitudinal_force, probe_mu, wheel_slip)
from .modes import Mode
from .recovery import RecoveryGains, recovery_command, should_recover
from .path_matching import PathMatcher, interp_column
from .predictor import N_P, P_BETA, P_OMEGA, P_PSI, P_R, P_V, P_X, P_Y, Predictor
from .reference_adapt import ReferenceAdapter, ReferenceAdaptGains, ScaledReference
from .slip_mapping import (
    N_RA,
    axle_force_angle,
    axle_forces,
    gamma_for_omega_tsm,
    gamma_interval_for_domega,
    gamma_interval_mf,
    omega_des_mf,
    omega_des_tsm,
    rear_axle_at,
    rear_force_and_moment,
)
from .stanley import StanleyController
from driftgate.mission.trajectory import SEG_ENTRY, SEG_EXIT, Trajectory
from .wheel_speed import WheelSpeedGains, wheel_speed_torque

from numba import njit

# --- the drift step after the friction estimate, in one numba call ------------------------------
# (the same operations, in the same order, as the Python it replaced: comparisons written out with
# Python's min/max semantics, so every result is bit-identical; `DriftController._tail` packs the
# constants once)
T_R, T_B, T_TR, T_MU_MODEL, T_VLOW, T_MU_R, T_FMAX, T_DOMEGA, T_KAPPA_MIN = range(9)
T_REAR_MF, T_USE_MF, T_DW, T_OMEGA_DOT_FF, T_OMEGA_DOT_MAX, T_OMEGA_DOT_FILTER = range(9, 15)
T_IR, T_ETA, T_GEAR, T_K_OMEGA, T_TQ_MIN, T_TQ_MAX, T_POWER_MAX, T_IDLE, T_MARGIN = range(15, 24)
T_ENTRY_FF = 24  # set per step: the entry's force feed-forward (DriftGains.entry_ff; 0 off)
T_W_PHI = 25  # the projection's course-rate weight (DriftGains.projection_w_phi; 0: the paper's YSPP)
# drift_step's own (DriftGains: entry_ff, entry_ff_beta_rad, collapsed_closest, entry_edge_fraction,
# brake; the brake control on or off)
T_ENTRY_FF_GAIN, T_ENTRY_FF_BETA, T_COLLAPSED, T_EDGE, T_K_BRK, T_BRK_SAT, T_BRAKE_ON = range(26, 33)
N_TAIL = 33
# drift_tail's state (st): the omega_des filter's [omega_des_prev valid (0/1), omega_des_prev,
# omega_des_dot]; then its scratch, the rear axle at the predicted state (slip_mapping.rear_axle_at)
S_PREV_OK, S_PREV, S_DOT = range(3)
S_RA0 = 3
N_TAIL_STATE = S_RA0 + N_RA
OMEGA_DES_BRACKET = 1.0  # [rad/s] half-width of the slip mapping's first bracket around the previous omega_des
_DRIFTING = frozenset((Mode.DRIFT_ENTRY, Mode.DRIFT, Mode.EXIT))  # the drift modes (the NMI's)


@njit(cache=True)
def _intersect_nb(lo1, hi1, lo2, hi2):
    """Intersection of two intervals; if empty, the point of the second nearest the first (the
    later constraint wins). Python's min/max semantics (bit-identical to the code it replaced)."""
    lo, hi = pmax(lo1, lo2), pmin(hi1, hi2)
    if hi >= lo:
        return lo, hi
    p = hi2 if hi2 < lo1 else lo2
    return p, p


H_KE, H_KEDOT, H_KBETA, H_KR, H_COS_MIN, H_V_MIN, H_KBI, H_BI_LIMIT, H_SCALE = range(9)
N_HEAD = 9


@njit(cache=True)
def drift_head(cp, tp, fz, ss, dr_ds, hp, pp, hs, ax, ay, s, dbeta_ds, e, dphi, beta, r, V, kappa, beta_ref,
               omega_present, speed_meas, beta_meas, r_meas, k_ref):
    """The drift step up to the friction estimate: the wheel loads (into fz), the imposed error
    dynamics with the sideslip integral (its state in hs[0]) on the reference scaled by k_ref (the
    friction-adaptive reference) and, in the "scale" friction mode, the model's rear force
    magnitude and the yaw moment of its longitudinal forces at the measured state (the friction
    estimator's force balance). Returns (phi_dot_des, r_dot_des, r_syn, f_model, mz_model, F_zr)."""
    wheel_loads(cp, ax, ay, fz)
    beta_dot_ref = dbeta_ds * V
    r_dot_ref = k_ref * interp_column(ss, dr_ds, s) * V
    phidot_des, rdot_des, r_syn, _ = imposed_error_dynamics(
        e, dphi, beta, r, V, kappa, beta_ref, beta_dot_ref, r_dot_ref,
        hp[H_KE], hp[H_KEDOT], hp[H_KBETA], hp[H_KR], hp[H_COS_MIN], hp[H_V_MIN],
    )
    if hp[H_KBI] > 0.0:
        # integral of the sideslip error (driftgate's extension, error_dynamics.sideslip_integral):
        # removes the steady offset that model mismatch leaves; frozen while the reference sideslip
        # moves (entry, transitions, exit) and clamped
        hs[0], dr = sideslip_integral(hs[0], beta, beta_ref, beta_dot_ref, 0.01, hp[H_KBI], hp[H_BI_LIMIT])
        r_syn += dr
        rdot_des += hp[H_KR] * dr
    f_model = 0.0
    mz_model = 0.0
    if hp[H_SCALE] != 0.0:
        # the model's rear force magnitude at the measured state (present wheel speed from the
        # pre-predictor): the estimate becomes the surface's friction scale
        f_model, mz_model = rear_force_and_moment(omega_present, speed_meas, beta_meas, r_meas, pp[T_B], pp[T_TR],
                                                  pp[T_R], fz[2], fz[3], tp, pp[T_MU_MODEL], pp[T_VLOW])
    return phidot_des, rdot_des, r_syn, f_model, mz_model, fz[2] + fz[3]


@njit(cache=True)
def drift_tail(ctx, tp, fz, sol, pp, st, mu_r, V, beta, r, omega, beta_ref, kappa, rdot_des, phidot_des,
               last_delta):
    """The drift step from the estimated friction on: the NMI's rear force, the thrust-angle range
    (drivetrain limits, Delta-omega constraint, kappa_min), the NMI, the slip mapping and the
    wheel-speed loop. Writes ctx, sol and the state st; returns
    (delta, tau, gamma, fxr, omega_des, status)."""
    R = pp[T_R]
    b = pp[T_B]
    tr = pp[T_TR]
    mu_model = pp[T_MU_MODEL]
    v_low = pp[T_VLOW]
    use_mf = pp[T_USE_MF] != 0.0
    ra = st[S_RA0:S_RA0 + N_RA]  # the rear axle at the predicted state: every MF evaluation below
    if use_mf or pp[T_REAR_MF] != 0.0 or pp[T_ENTRY_FF] != 0.0:
        rear_axle_at(V, beta, r, b, tr, R, fz[2], fz[3], tp, mu_model, v_low, ra)
    if pp[T_REAR_MF] != 0.0:
        _, f_pred = axle_force_angle(omega, ra, tp)
        ctx[nmi.N_MUFR] = pp[T_MARGIN] * (mu_r / pp[T_MU_R] if pp[T_MU_R] > 0.0 else 1.0) * f_pred
    else:
        ctx[nmi.N_MUFR] = pp[T_MARGIN] * mu_r * (fz[2] + fz[3])
    ctx[nmi.N_V] = V
    ctx[nmi.N_BETA] = beta
    ctx[nmi.N_R] = r
    ctx[nmi.N_FZFL] = fz[0]
    ctx[nmi.N_FZFR] = fz[1]
    glo, ghi = -0.5 * math.pi, 0.5 * math.pi
    ccw = beta_ref < 0.0 or (beta_ref == 0.0 and kappa >= 0.0)
    F = ctx[nmi.N_MUFR]
    f_max = pp[T_FMAX]
    if F > f_max > 0.0:
        c = math.acos(f_max / F)
        if ccw:
            glo = c
        else:
            ghi = -c
    if pp[T_DW] != 0.0:
        if use_mf:
            lo, hi = gamma_interval_mf(omega, pp[T_DOMEGA], ra, tp)
        else:
            lo, hi = gamma_interval_for_domega(omega, pp[T_DOMEGA], V, beta, r, b, tr, R, fz[2], fz[3])
        glo, ghi = _intersect_nb(glo, ghi, lo, hi)
    kappa_min = pp[T_KAPPA_MIN]
    if kappa_min > 0.0:
        w_min = V * math.cos(beta) * (1.0 + kappa_min) / R
        if use_mf:
            g_min, _ = axle_force_angle(w_min, ra, tp)
        else:
            g_min = gamma_for_omega_tsm(w_min, V, beta, r, b, tr, R, fz[2], fz[3])
        if ccw:
            glo, ghi = _intersect_nb(glo, ghi, -0.5 * math.pi, g_min)
        else:
            glo, ghi = _intersect_nb(glo, ghi, g_min, 0.5 * math.pi)
    ctx[nmi.N_GLO] = glo
    ctx[nmi.N_GHI] = ghi
    if pp[T_W_PHI] > 0.0:
        status = nmi.nmi_solve_weighted(ctx, tp, rdot_des, phidot_des, last_delta, sol, pp[T_W_PHI])
    else:
        status = nmi.nmi_solve(ctx, tp, rdot_des, phidot_des, last_delta, sol)
    delta = sol[nmi.O_DELTA]
    gamma = sol[nmi.O_GAMMA] if status != nmi.STATUS_NO_SOLUTION else 0.5 * (glo + ghi)
    fxr = sol[nmi.O_FXR] if status != nmi.STATUS_NO_SOLUTION else 0.0
    if use_mf:
        # searched first next to the previous period's answer (the same root, fewer tyre evaluations)
        omega_des = omega_des_mf(gamma, ra, tp, st[S_PREV] if st[S_PREV_OK] != 0.0 else -1.0, OMEGA_DES_BRACKET)
    else:
        omega_des = omega_des_tsm(gamma, V, beta, r, b, tr, R, fz[2], fz[3])
    dt = 0.01
    if st[S_PREV_OK] == 0.0 or pp[T_OMEGA_DOT_FF] == 0.0:
        omega_des_dot = 0.0
    else:
        raw = (omega_des - st[S_PREV]) / dt
        raw = pmax(pmin(raw, pp[T_OMEGA_DOT_MAX]), -pp[T_OMEGA_DOT_MAX])
        filt = pp[T_OMEGA_DOT_FILTER]
        a = dt / (dt + filt) if filt > 0.0 else 1.0
        omega_des_dot = st[S_DOT] + a * (raw - st[S_DOT])
    st[S_DOT] = omega_des_dot
    st[S_PREV] = omega_des
    st[S_PREV_OK] = 1.0
    f_ff = fxr
    if pp[T_ENTRY_FF] != 0.0:
        # the drift being initiated from grip: the rear tyre still grips, and the wheel speed the NMI
        # asks for needs the tyre's whole longitudinal reaction at it (the model's, on the estimated
        # surface), not the saturated axle's F_xr,des: the torque that breaks the rear loose
        fx_w, _, _ = axle_forces(omega_des, ra, tp)
        sc = mu_r / pp[T_MU_R] if pp[T_MU_R] > 0.0 else 1.0
        f_ff = pmax(fxr, pp[T_ENTRY_FF] * sc * fx_w)
    tau = wheel_speed_torque(
        omega_des, omega_des_dot, omega, f_ff, R, pp[T_IR], pp[T_ETA], pp[T_GEAR], pp[T_K_OMEGA],
        pp[T_TQ_MIN], pp[T_TQ_MAX], pp[T_POWER_MAX], pp[T_IDLE],
    )
    return delta, tau, gamma, fxr, omega_des, status


# the drift step's values for the trackside view (written by drift_step, read through DriftDebug)
D_RDOT_DES, D_PHIDOT_DES, D_RDOT, D_PHIDOT, D_STATUS, D_GAMMA, D_OMEGA_DES, D_FXR = range(8)
D_R_SYN, D_BETA_REF, D_E, D_DPHI, D_V_EQ = range(8, 13)
N_DEBUG = 13


@njit(cache=True)
def drift_step(cp, tp, fz, ss, dr_ds, hp, pp, hs, ctx, sol, st, fq, fst, dbg,
               ax, ay, speed_meas, beta_meas, r_meas, steer_meas, brake_meas, omega_present,
               s, dbeta_ds, e, dphi, kappa, beta_ref, V_ref, r, beta, V, omega, k_ref, mu_front, entry, last_delta):
    """One step of a drift mode from the predicted state (r, beta, V, omega) and the path match (s,
    e, dphi and the reference at s) on, in one call: drift_head; the friction estimate from the
    measured state (friction_update, the estimator's state in fst); the front tyre on the planned
    surface (mu_front), the entry's force feed-forward while the predicted rear axle still grips
    (sideslip below entry_ff_beta_rad, longitudinal slip below kappa_min; once it slides the NMI's
    force is the axle's again) and the collapsed thrust-angle range's closest yaw acceleration once
    the drift is established (entry: True in DRIFT_ENTRY, whose flick keeps the paper's edge
    steering; DriftGains.collapsed_closest); drift_tail; the brake velocity control on the speed
    the friction-adaptive reference asks for (k_ref V_ref). The trackside values into dbg (D_*).
    Returns (delta, tau, brake)."""
    phidot_des, rdot_des, r_syn, f_model, mz_model, fzr = drift_head(
        cp, tp, fz, ss, dr_ds, hp, pp, hs, ax, ay, s, dbeta_ds, e, dphi, beta, r, V, kappa, beta_ref,
        omega_present, speed_meas, beta_meas, r_meas, k_ref)
    R = pp[T_R]
    kappa_r = wheel_slip(omega_present, speed_meas * math.cos(beta_meas), R)
    mu_r = friction_update(fq, fst, r_meas, ax, ay, speed_meas, beta_meas, steer_meas, fzr, f_model, brake_meas,
                           mz_model, kappa_r)
    ctx[nmi.N_MUF] = mu_front
    vx = V * math.cos(beta)
    gripping = entry and abs(beta) < pp[T_ENTRY_FF_BETA] and (omega * R < vx * (1.0 + pp[T_KAPPA_MIN]))
    pp[T_ENTRY_FF] = pp[T_ENTRY_FF_GAIN] if gripping else 0.0
    ctx[nmi.N_DEGEN] = 1.0 if pp[T_COLLAPSED] != 0.0 and not entry else 0.0
    ctx[nmi.N_EDGE] = pp[T_EDGE]
    delta, tau, gamma, fxr, omega_des, status = drift_tail(
        ctx, tp, fz, sol, pp, st, mu_r, V, beta, r, omega, beta_ref, kappa, rdot_des, phidot_des, last_delta)
    V_eq = k_ref * V_ref
    brake = brake_command(V, V_eq, pp[T_K_BRK], pp[T_BRK_SAT]) if pp[T_BRAKE_ON] != 0.0 else 0.0
    dbg[D_RDOT_DES] = rdot_des
    dbg[D_PHIDOT_DES] = phidot_des
    dbg[D_RDOT] = sol[nmi.O_RDOT]
    dbg[D_PHIDOT] = sol[nmi.O_PHIDOT]
    dbg[D_STATUS] = status
    dbg[D_GAMMA] = gamma
    dbg[D_OMEGA_DES] = omega_des
    dbg[D_FXR] = fxr
    dbg[D_R_SYN] = r_syn
    dbg[D_BETA_REF] = beta_ref
    dbg[D_E] = e
    dbg[D_DPHI] = dphi
    dbg[D_V_EQ] = V_eq
    return delta, tau, brake


class LatencyScheduleGains(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """What the controller changes with the synthetic dead time its model knows of
    (`ControllerConfig.extra_latency_s`, L; the latency sweep tells it openly). At L = 0 (every
    mission but the latency sweep) the schedule is the identity: the unscheduled gains, bit for bit.

    The predictor's error correction (`Predictor.correction_gain`, a filtered Smith predictor's):
    the present measurement of r, beta, V, omega minus what was predicted for now one horizon ago
    is added to the prediction, weighted w0 + (correction_gain - w0) * min(L /
    correction_full_latency_s, 1), w0 = DriftGains.prediction_correction (the weight over the car's
    own dead times).
    Why: over a horizon of L the model's mismatch to the worst-case plant (friction, cornering
    stiffness, mass, inertia) accumulates: at 200 / 300 / 400 ms the predicted sideslip was 0.023 /
    0.038 / 0.056 rad short of the one reached a horizon later (the yaw rate 0.045 / 0.097 / 0.159
    rad/s), and the controller regulated the prediction, not the car, to the reference."""

    correction_gain: float = 0.75  # the weight from correction_full_latency_s on (0: off)
    correction_full_latency_s: float = 0.4
    correction_filter_s: float = 0.05  # first-order low-pass of the prediction error


class LatencySchedule(msgspec.Struct, frozen=True):
    """The scheduled values at one latency (`latency_schedule`)."""

    correction_gain: float = 0.0


def _ramp(lat: float, full_s: float) -> float:
    """0 at no latency, rising linearly to 1 at full_s (a step if full_s <= 0)."""
    if lat <= 0.0:
        return 0.0
    return 1.0 if full_s <= 0.0 else min(lat / full_s, 1.0)


def latency_schedule(g: LatencyScheduleGains, extra_latency_s: float, correction_base: float = 0.0) -> LatencySchedule:
    """The schedule at the model's synthetic dead time (LatencyScheduleGains; identity at 0: the
    prediction-error correction's weight is then correction_base, DriftGains.prediction_correction)."""
    lat = max(float(extra_latency_s), 0.0)
    w = _ramp(lat, g.correction_full_latency_s)
    return LatencySchedule(correction_gain=correction_base + (g.correction_gain - correction_base) * w)


class DriftGains(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    ied: IedGains = IedGains()
    wheel: WheelSpeedGains = WheelSpeedGains()
    brake: BrakeGains = BrakeGains()
    d_omega_max_radps: float = 14.0  # Delta-omega constraint |omega_des - omega| (tuned on figure8, worst-case plant)
    kappa_min: float = 0.12  # keep the rear axle sliding: omega_des >= V cos(beta) (1 + kappa_min) / R
    friction: FrictionEstimatorGains = FrictionEstimatorGains()
    reference: ReferenceAdaptGains = ReferenceAdaptGains()  # the friction-adaptive reference
    probe: FrictionProbeGains = FrictionProbeGains()  # the launch's friction probe (an unknown surface)
    # the entry's force feed-forward: in DRIFT_ENTRY while |beta| < entry_ff_beta_rad the wheel-speed
    # loop's force is at least entry_ff times the model's longitudinal force at omega_des (0: off);
    # 0.6 -> 0.7 with the entry's 0.6 flick (entry_edge_fraction): the smaller flick turns in on less
    # yaw and the rear must break loose on more thrust (seeds 0-15 worst e 0.861 -> 0.812 m; 0.5 /
    # 0.8 / 0.9: 0.882 / 0.811 / 0.827 m)
    entry_ff: float = 0.7
    entry_ff_beta_rad: float = 0.15
    # [1/s^2] integral of the sideslip error (error_dynamics.sideslip_integral; 0 until issue 9: the dry
    # circles' ~0.1 rad under-drift carried into every figure-eight transition, docs/CONTROLLER.md)
    k_beta_i: float = 0.5
    # clamp of the integral's yaw-rate contribution (0.05-0.15 wound up on the dry surface with the 0.95
    # margin: overshoot on wet patches; 0.03 -> 0.06 with the 0.92 -> 0.90 margin, which holds the
    # wet patches: seeds 0-15 worst e 1.46 -> 1.28 m, worst overshoot 0.069 -> 0.056 rad; 0.06 -> 0.09
    # with the prediction-error correction (prediction_correction), which takes the overshoot: seeds
    # 0-15 worst e 1.28 -> 1.12 m, the 200-run map's worst beta 0.769 -> 0.695 rad)
    beta_i_limit_radps: float = 0.09
    tsm: str = "mf"  # "paper": TSMmod (isotropic tyre); "mf": invert the MF5.2 rear force direction
    # NMI rear force magnitude: "mf": s * |F_MF(predicted state)| (s the estimated surface scale);
    # "constant": mu_r_hat * F_zr (the paper's friction circle of fixed radius)
    rear_force: str = "mf"
    # the NMI's rear force: the estimated one times this margin (the estimator is unbiased since it
    # counts the brake force and the locked axle's yaw moment; the drift was tuned on an estimate
    # ~5 % low, and a rear believed a little weaker than it is keeps the sideslip from overshooting;
    # 0.95 -> 0.92 with the 200 ms horizon, whose earlier steering tracks the path better but
    # overshot the sideslip on the wet patches: seeds 0-15 worst overshoot 0.085 -> 0.069 rad; 0.92
    # -> 0.90 with the sideslip integral's clamp 0.03 -> 0.06, which takes the steady under-drift
    # on the dry surface back: beta_i_limit_radps)
    rear_force_margin: float = 0.90
    # [1/s] the projection of a demand outside the tangent space (nmi.nmi_solve_weighted): the
    # achievable point closest to it in (r_dot - r_dot_des)^2 + (w (phi_dot - phi_dot_des))^2; 0: the
    # paper's YSPP (r_dot_des kept, phi_dot given up). Issue 9 item 4: through a figure-eight
    # transition the demand is infeasible ~1.3 s and YSPP gave up 0.3-0.6 rad/s of course rate for a
    # yaw acceleration the 280 ms engine could not deliver in time: Delta phi 0.13 rad and the lateral
    # error 0.6-1.0 s later (docs/CONTROLLER.md). 2 / 3 / 5 measured alike; 10 overshot
    projection_w_phi: float = 3.0
    # a thrust-angle range collapsed to a point (the drivetrain, Delta-omega and kappa_min limits
    # disjoint): solve at that thrust angle for the closest r_dot (nmi._fill_degenerate) instead of
    # the steering domain's edge, once the drift is established (DRIFT and EXIT: the edge steering
    # was a 0.2-0.35 rad flick at the exit and at a transition's end); the entry keeps the edge (its
    # flick initiates the drift from grip: with the closest r_dot seed 9 turned in late, e 2.3 m)
    collapsed_closest: bool = True
    # the entry's edge steering at a collapsed thrust-angle range (its drift-initiating flick, while
    # the rear still rolls freely): theta + this x (edge - theta), theta the zero-front-slip steering,
    # the edge the front tyre's peak slip angle (1: the paper's solve). The full flick (~0.36 rad on
    # seed 9) over-rotated the turn-in: Delta phi 0.10 rad 0.6 s later, every seed's worst after the
    # weighted projection; 0.5 / 0.6 / 0.7 / 0.85 measured alike (docs/CONTROLLER.md)
    entry_edge_fraction: float = 0.6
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
    latency: LatencyScheduleGains = LatencyScheduleGains()  # the schedule on the model's extra dead time
    # the predictor's prediction-error correction at no synthetic latency (the car's own dead times;
    # Predictor.correction_gain, filter latency.correction_filter_s; 0: off). 0 -> 0.7 with the
    # sideslip-integral clamp 0.06 -> 0.09 (issue 9, the 200-run map's sideslip overshoot: the
    # predicted state's bias against the worst-case plant, docs/CONTROLLER.md)
    prediction_correction: float = 0.7
    # the prediction-error correction's share in DRIFT_ENTRY while the measured |beta| is below
    # entry_correction_beta_rad (the drift being initiated from grip; the error is filtered on
    # regardless, Predictor.correction_scale; 1: the whole entry corrected). The flick's transient
    # is a model error of the moment, not a bias: corrected, the turn-in over-rotated at the
    # entry's end (seeds 9 and 3: Delta phi 0.121 / 0.110 rad). Off over the whole entry the
    # 200-run map's entries on wet patches overshot (max beta 0.760 rad, 4 runs above 0.70): on
    # again from 0.2 rad of sideslip (0.3: map run 744 0.701-0.710 rad; docs/CONTROLLER.md). Not
    # under a synthetic latency (controller.extra_latency_s > 0: the whole entry corrected)
    entry_correction: float = 0.0
    entry_correction_beta_rad: float = 0.2


def _debug_field(i: int, kind=float) -> property:
    return property(lambda self: kind(self.values[i]))


class DriftDebug:
    """What the trackside view draws, refreshed every drift step: the values drift_step writes
    (`values`, D_*; demand and projected are views of it) and the tangent space's boundary and fold
    (DriftController.tangent_space)."""

    status = _debug_field(D_STATUS, int)
    gamma_des = _debug_field(D_GAMMA)
    omega_des = _debug_field(D_OMEGA_DES)
    fxr_des = _debug_field(D_FXR)
    r_syn = _debug_field(D_R_SYN)
    beta_ref = _debug_field(D_BETA_REF)
    e = _debug_field(D_E)
    dphi = _debug_field(D_DPHI)
    V_eq = _debug_field(D_V_EQ)

    def __init__(self, n_boundary: int):
        self.values = np.zeros(N_DEBUG)
        self.values[D_STATUS] = nmi.STATUS_INSIDE
        self.demand = self.values[D_RDOT_DES:D_PHIDOT_DES + 1]  # (r_dot_des, phi_dot_des)
        self.projected = self.values[D_RDOT:D_PHIDOT + 1]  # achieved (r_dot, phi_dot)
        self.boundary = np.zeros((4 * n_boundary, 2))  # closed polyline
        self.fold = np.zeros((n_boundary, 2))  # nan outside the box


class DriftController:
    def __init__(
        self,
        vp: VehicleParams,
        traj: Trajectory,
        *,
        predictor: bool = True,
        brake: bool = True,
        dw_constraint: bool = True,
        horizon_s: float = 0.20,  # ControllerConfig.horizon_s has why
        predictor_step: str = "adaptive",  # ControllerConfig.predictor_step
        extra_latency_s: float = 0.0,
        mu_model: float = 1.0,
        mu_r: float | None = None,
        gains: DriftGains | None = None,
        grip_mu: float = 0.7,
        recovery: bool = True,
        adapt_reference: bool = True,
        mu_start: float | None = None,
        mu_speed: list[list[float]] | None = None,
    ):
        """mu_model: the prior surface friction; mu_start: the surface unknown, plan the launch and
        the entry's speed on this friction (the NMI's front and predictor models keep the prior until
        the estimator has measured, its rear force starts part of the way down); mu_speed: the mission's drift
        equilibrium speed over friction [[mu...], [V...]] (the adaptive reference's table)."""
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
        self.matcher = PathMatcher(traj)
        self.stanley = StanleyController(vp)
        self.latency_schedule = latency_schedule(self.g.latency, extra_latency_s, self.g.prediction_correction)
        if predictor_step not in ("adaptive", "fixed"):
            raise ValueError(f"predictor_step={predictor_step!r}: expected 'adaptive' or 'fixed'")
        self.predictor = Predictor(vp, horizon_s=horizon_s, extra_latency_s=extra_latency_s, enabled=predictor,
                                   adaptive_step=predictor_step == "adaptive",
                                   correction_s=self.g.latency.correction_filter_s,
                                   correction_gain=self.latency_schedule.correction_gain)
        # the entry's share of the correction (DriftGains.entry_correction) at the car's own dead
        # times only: under a synthetic latency the entry keeps it (the latency sweep without it:
        # 200 ms e 0.92 -> 2.27 m, 500 ms beta 0.774 -> 0.847 rad)
        self._entry_correction = self.g.entry_correction if extra_latency_s <= 0.0 else 1.0
        self.mu_r = float(mu_r if mu_r is not None else (self.g.mu_r if self.g.mu_r > 0 else 0.75 * mu_model))
        fz_front_wheel = 0.5 * vp.chassis.mass_kg * vp.chassis.gravity_mps2 * vp.chassis.cg_to_rear_axle_m / vp.chassis.wheelbase_m
        self.ctx = nmi.make_context(self.tp, fz_front_wheel)
        self.mu_est = RearFrictionEstimator(
            vp.chassis.mass_kg, vp.chassis.yaw_inertia_kgm2, vp.chassis.cg_to_front_axle_m,
            vp.chassis.cg_to_rear_axle_m, 0.5 * vp.chassis.air_density_kgpm3 * vp.chassis.drag_area_m2,
            self.mu_r, self.g.friction, wheel_radius_m=vp.wheels.wheel_radius_m,
        )
        rg = self.g.reference
        if not adapt_reference:
            rg = msgspec.structs.replace(rg, enabled=False)
        grid = (mu_speed[0], mu_speed[1]) if mu_speed is not None else (None, None)
        self.ref_adapt = ReferenceAdapter(mu_model, mu_start if rg.enabled else None, grid[0], grid[1], rg)
        if rg.enabled and mu_start is not None and mu_model > 0.0:
            # an unknown surface: the friction estimate (the NMI's rear force) starts between the
            # prior and mu_launch
            w = rg.start_estimate
            self.mu_est.initial_scale = 1.0 + w * (mu_start / mu_model - 1.0)
            self.mu_est.reset()
        self._mu_est_scale0 = self.mu_est.initial_scale
        # the friction probe in the launch: on an unknown surface, and on a known one as a check of the
        # prior (FrictionProbeGains.known)
        pg = self.g.probe
        self._surface_known = mu_start is None
        if not (rg.enabled and mu_model > 0.0 and (mu_start is not None or pg.known)):
            pg = msgspec.structs.replace(pg, enabled=False)
        self.probe = FrictionProbe(pg)
        idx = np.flatnonzero(np.asarray(traj.in_drift))
        self._s_entry = float(traj.s[idx[0]]) if idx.size else math.inf  # where the drift begins
        self.sol = np.zeros(nmi.O_SIZE)
        self.fz = np.zeros(4)
        self._tail = self._pack_tail()
        self._tail_state = np.zeros(N_TAIL_STATE)
        ig = self.g.ied
        self._head = np.array([ig.k_e, ig.k_edot, ig.k_beta, ig.k_r, ig.cos_dphi_min, ig.v_min_mps, self.g.k_beta_i,
                               self.g.beta_i_limit_radps, 1.0 if self.g.friction.mode == "scale" else 0.0])
        self._head_state = np.zeros(1)  # the sideslip integral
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
        self.debug = DriftDebug(n)
        self.mode = Mode.STANDSTILL
        self.seq = 0
        self._t_prev: float | None = None
        self._fb_bad_since: float | None = None  # INS time of the first step with invalid feedback
        self._last_delta = 0.0
        self._nmi_ok_t: float | None = None  # the last drift step whose NMI found a solution
        self._mu_ok_t: float | None = None  # the last drift step with the grip estimate above collapse
        self._in_grip = False  # RECOVERY: the sideslip was caught, the stop phase
        self.recovery_reason = ""  # why the last RECOVERY began
        self.last_match = None
        self.x_pred = np.zeros(N_P)  # the prediction of the last step

    def _pack_tail(self) -> np.ndarray:
        """The constants of `drift_tail` (from the vehicle, the gains and the switches)."""
        g, vp = self.g, self.vp
        dt_ = vp.drivetrain
        R = vp.wheels.wheel_radius_m
        pp = np.zeros(N_TAIL)
        pp[T_R] = R
        pp[T_B] = vp.chassis.cg_to_rear_axle_m
        pp[T_TR] = vp.chassis.track_rear_m
        pp[T_MU_MODEL] = self.mu_model
        pp[T_VLOW] = self.v_low
        pp[T_MU_R] = self.mu_r
        pp[T_FMAX] = dt_.drivetrain_efficiency * dt_.drift_gear_ratio * dt_.engine_torque_max_nm / R
        pp[T_DOMEGA] = g.d_omega_max_radps
        pp[T_KAPPA_MIN] = g.kappa_min
        pp[T_REAR_MF] = 1.0 if g.rear_force == "mf" else 0.0
        pp[T_USE_MF] = 1.0 if g.tsm == "mf" else 0.0
        pp[T_DW] = 1.0 if self.dw_constraint else 0.0
        pp[T_OMEGA_DOT_FF] = 1.0 if g.wheel.omega_dot_ff else 0.0
        pp[T_OMEGA_DOT_MAX] = g.wheel.omega_dot_max
        pp[T_OMEGA_DOT_FILTER] = g.wheel.omega_dot_filter_s
        pp[T_IR] = vp.wheels.rear_axle_inertia_kgm2
        pp[T_ETA] = dt_.drivetrain_efficiency
        pp[T_GEAR] = dt_.drift_gear_ratio
        pp[T_K_OMEGA] = g.wheel.k_omega
        pp[T_TQ_MIN] = dt_.engine_torque_min_nm
        pp[T_TQ_MAX] = dt_.engine_torque_max_nm
        pp[T_POWER_MAX] = dt_.engine_power_max_w
        pp[T_IDLE] = dt_.engine_idle_speed_radps
        pp[T_MARGIN] = g.rear_force_margin
        pp[T_W_PHI] = g.projection_w_phi
        pp[T_ENTRY_FF_GAIN] = g.entry_ff
        pp[T_ENTRY_FF_BETA] = g.entry_ff_beta_rad
        pp[T_COLLAPSED] = 1.0 if g.collapsed_closest else 0.0
        pp[T_EDGE] = g.entry_edge_fraction
        pp[T_K_BRK] = g.brake.k_brk
        pp[T_BRK_SAT] = g.brake.saturation_nm
        pp[T_BRAKE_ON] = 1.0 if self.use_brake else 0.0
        return pp

    # -- ControllerCore ------------------------------------------------------------
    def reset(self, ins: InsState, fb: VehicleFeedback) -> None:
        self.matcher.reset()
        self.stanley.reset(fb.steer_angle_rad)
        self.predictor.reset()
        self.mu_est.initial_scale = self._mu_est_scale0
        self.mu_est.reset()
        self.ref_adapt.reset()
        self.probe.reset()
        self.mode = Mode.STANDSTILL
        self.seq = 0
        self._t_prev = None
        self._fb_bad_since = None
        self._tail_state[:] = 0.0  # drift_tail's omega_des filter: no previous value
        self._head_state[:] = 0.0  # drift_head's sideslip integral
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

        if self._entry_correction != 1.0:  # DriftGains.entry_correction (the previous period's mode)
            self.predictor.correction_scale = self._entry_correction if (
                self.mode == Mode.DRIFT_ENTRY and abs(ins.beta_rad) < self.g.entry_correction_beta_rad) else 1.0
        xp = self.predictor.predict(
            ins.yaw_rate_radps, ins.beta_rad, ins.speed_mps, fb.wheel_speed_rear_radps,
            ins.x_m, ins.y_m, ins.psi_rad, fb.steer_angle_rad, fb.engine_torque_nm,
            ins.ax_mps2, ins.ay_mps2, self.ref_adapt.mu_predictor, self.x_pred,
        )
        xs = xp.tolist()
        r, beta, V, omega, psi = xs[P_R], xs[P_BETA], xs[P_V], xs[P_OMEGA], xs[P_PSI]
        moving = ins.speed_mps > 0.5
        course = psi + beta if moving else ins.psi_rad
        m = self.matcher.update(xs[P_X], xs[P_Y], course)
        self.last_match = m

        self._update_mode(ins, m, stale, t, V)
        self.mu_est.active = False  # set by this period's update (in the drift modes only)
        if self.mode in _DRIFTING:
            delta, tau, brake = self._drift_step(ins, fb, m, r, beta, V, omega)
            # the NMI's infeasibility counts once the drift is established: initiating it from grip
            # (DRIFT_ENTRY) starts outside the tangent space by nature
            # (a collapsed thrust-angle range solved at its point, STATUS_COLLAPSED, is a solution: counted
            # as "none" the exit's ~0.3 s at the collapsed range triggered the recovery on 6 of 16 seeds)
            if self.debug.status != nmi.STATUS_NO_SOLUTION or self.mode == Mode.DRIFT_ENTRY or self._nmi_ok_t is None:
                self._nmi_ok_t = t
            if self.mu_est.surface_scale >= self.g.recovery.mu_collapse or self._mu_ok_t is None:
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
            delta, tau, brake = self._stanley_step(t, ins, m, fb)
        # the reference's speed scale for the next period from this period's estimate
        self.ref_adapt.update(self.mu_est.surface_scale * self.mu_model, self.mu_est.active)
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
        drifting = self.mode in _DRIFTING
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
        # out of the drift phase past its start (not a wobble of the matched s back across the entry's
        # first point: with noisy poses it went back 5 cm one period after the entry began, and the
        # drift was given up for the return)
        if self.mode in _DRIFTING and not m.in_drift and m.s > self._s_entry:
            self.mode = Mode.RETURN
        if self.mode == Mode.RETURN and m.progress_done and ins.speed_mps < 0.3:
            self.mode = Mode.STOP
        if prev != self.mode and self.mode == Mode.RETURN:
            self.stanley.reset(self._last_delta)

    # -- transitional controller ------------------------------------------------------
    def _stanley_step(self, t: float, ins: InsState, m, fb: VehicleFeedback | None = None):
        ra = self.ref_adapt
        delta, tau, brake = self.stanley.step_grip(ins, ScaledReference(m, ra.k_grip), self.grip_mu * ra.grip_scale)
        if self.mode == Mode.LAUNCH and self.probe.phase != PROBE_DONE:
            tau, brake = self._probe_step(ins, fb, tau, brake)
        return delta, tau, brake

    def _probe_step(self, ins: InsState, fb: VehicleFeedback | None, tau: float, brake: float):
        """The launch's friction probe (friction_probe.py): the engine torque of its force ramp while
        it runs (the Stanley steering kept), its friction samples, and at its end the surface
        handed to the reference and the friction estimate."""
        p = self.probe
        pg = p.g
        V = ins.speed_mps
        if p.phase == PROBE_IDLE and V < pg.v_start_mps:
            return tau, brake
        vp = self.vp
        c = vp.chassis
        R = vp.wheels.wheel_radius_m
        fz = self.fz
        wheel_loads(self.cp, ins.ax_mps2, ins.ay_mps2, fz)
        f_brake = max(fb.brake_torque_nm, 0.0) / R if fb is not None else 0.0  # the front brake (measured)
        f_meas = longitudinal_force(c.mass_kg, ins.ax_mps2, 0.5 * c.air_density_kgpm3 * c.drag_area_m2, V,
                                    pg.rolling_resistance, fz[0] + fz[1]) + f_brake
        omega_m = self.predictor.omega_present
        kappa = wheel_slip(omega_m, V, R)
        sample = float("nan")
        if kappa >= pg.kappa_meas_min:
            sample = float(probe_mu(f_meas, omega_m, V, ins.beta_rad, ins.yaw_rate_radps, c.cg_to_rear_axle_m,
                                    c.track_rear_m, R, fz[2], fz[3], self.tp, self.v_low, pg.mu_lo, pg.mu_hi))
        brake_nm = pg.brake_nm if self.use_brake else 0.0
        f_cmd = p.step(V, kappa, f_meas, sample, brake_nm / R)
        if f_cmd != f_cmd:  # the probe ended
            mu = p.mu
            if self._surface_known and mu == mu and abs(mu - self.mu_model) <= pg.known_band:
                mu = math.nan  # a known surface, the probe agrees with the prior: the prior is kept
            if mu == mu:  # enough samples: the surface as measured
                self.ref_adapt.set_surface(mu)
                me = self.mu_est
                if self.mu_model > 0.0:
                    me.initial_scale = mu / self.mu_model
                    me.mu = me.mu_meas = me.initial_scale * me.mu_nominal
                    me.scale = me.initial_scale
            return tau, brake
        dt_ = vp.drivetrain
        tq = R * f_cmd / (dt_.drivetrain_efficiency * dt_.drift_gear_ratio)
        return float(min(max(tq, dt_.engine_torque_min_nm), pg.torque_max_nm, dt_.engine_torque_max_nm)), brake_nm

    # -- drift controller --------------------------------------------------------------
    def _drift_step(self, ins: InsState, fb: VehicleFeedback, m, r: float, beta: float, V: float, omega: float):
        # the saturated rear force magnitude the NMI inverts with (g.rear_force == "mf": the
        # controller's MF rear axle at the predicted state (its slip, its loads) times the estimated
        # surface scale mu_r_hat / mu_r,nominal; the slip mapping (tsm="mf") inverts the same tyre;
        # "constant": mu_r_hat F_zr); the thrust-angle range: drivetrain force limits and the
        # Delta-omega constraint, and kappa_min (the NMI assumes a saturated rear axle: the wheel
        # must not slow towards free rolling, where the rear tyre regains lateral grip and the
        # drift snaps back); the drift direction from the reference, not from the measured
        # sideslip (which has the wrong sign while a drift is being initiated from grip cornering);
        # then the NMI, the slip mapping and the wheel-speed loop: drift_step, one numba call
        ra = self.ref_adapt
        me = self.mu_est
        return drift_step(
            self.cp, self.tp, self.fz, self._ss, self._dr_ds, self._head, self._tail, self._head_state, self.ctx,
            self.sol, self._tail_state, me.params, me.state, self.debug.values,
            ins.ax_mps2, ins.ay_mps2, ins.speed_mps, ins.beta_rad, ins.yaw_rate_radps, fb.steer_angle_rad,
            fb.brake_torque_nm, self.predictor.omega_present, m.s, m.dbeta_ref_ds, m.e, m.dphi, m.kappa, m.beta_ref,
            m.V_ref, r, beta, V, omega, ra.k, ra.mu_models, self.mode == Mode.DRIFT_ENTRY, self._last_delta)

    def tangent_space(self) -> tuple[np.ndarray, np.ndarray]:
        """Boundary and fold of the tangent space at the last drift step (for the trackside view)."""
        d = self.debug
        nmi.tangent_space_boundary(self.ctx, self.tp, self.g.n_boundary, d.boundary, d.fold)
        return d.boundary, d.fold

