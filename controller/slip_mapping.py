"""Tyre slip mapping for the locked rear axle (paper eq. TSMmod).

For a saturated tyre the force opposes the slip velocity, so the rear thrust
angle gamma fixes the direction of the rear axle's slip velocity
(V cos(beta) - R omega, V sin(beta) - b r). With one wheel speed for both rear
wheels (locked eLSD) only the axle as a whole can be given the thrust angle; the
wheel-centre speeds differ by r t / 2, and weighting them by the wheel loads gives

    omega_des = V cos(beta) / R - (V sin(beta) - b r) / (R tan(gamma_des))
                + (t r / R) (F_z,RR / (F_z,RL + F_z,RR) - 0.5)           (TSMmod)

With F_z,RL = 0 this is Goh & Gerdes' per-wheel formula for the right rear wheel.
`gamma_interval_for_domega` inverts the same map: the thrust angles whose wheel
speed lies within +-d_omega of the present one (the paper's Delta-omega constraint).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from driftgate.vehicle.tire import N_FKC, fx_fy_at, fx_fy_coeffs, mf_fx_fy

GAMMA_EPS = 1e-6


@njit(cache=True)
def tsm_terms(V, beta, r, b, t_rear, R, fz_rl, fz_rr):
    """(A, B): omega_des = A - B / tan(gamma), A including the load-transfer term."""
    fz = fz_rl + fz_rr
    w_rr = fz_rr / fz if fz > 0.0 else 0.5
    A = V * math.cos(beta) / R + t_rear * r / R * (w_rr - 0.5)
    B = (V * math.sin(beta) - b * r) / R
    return A, B


@njit(cache=True)
def omega_des_tsm(gamma, V, beta, r, b, t_rear, R, fz_rl, fz_rr):
    """Desired rear-axle speed [rad/s] for thrust angle gamma (TSMmod)."""
    A, B = tsm_terms(V, beta, r, b, t_rear, R, fz_rl, fz_rr)
    tg = math.tan(gamma)
    if abs(tg) < GAMMA_EPS:
        tg = GAMMA_EPS if tg >= 0.0 else -GAMMA_EPS
    return A - B / tg


@njit(cache=True)
def _gamma_of_omega(omega, A, B):
    """Thrust angle in [-pi/2, pi/2] whose TSM wheel speed is omega (driving branch);
    +-pi/2 where omega would need the rear force to point backwards."""
    u = omega - A
    if u > 0.0:
        return math.atan(-B / u)
    return -0.5 * math.pi if B > 0.0 else 0.5 * math.pi


@njit(cache=True)
def gamma_for_omega_tsm(omega, V, beta, r, b, t_rear, R, fz_rl, fz_rr):
    """Inverse of TSMmod: the thrust angle whose desired wheel speed is omega."""
    A, B = tsm_terms(V, beta, r, b, t_rear, R, fz_rl, fz_rr)
    return _gamma_of_omega(omega, A, B)


@njit(cache=True)
def gamma_interval_for_domega(omega, d_omega, V, beta, r, b, t_rear, R, fz_rl, fz_rr):
    """[gamma_lo, gamma_hi] with |omega_des(gamma) - omega| <= d_omega."""
    A, B = tsm_terms(V, beta, r, b, t_rear, R, fz_rl, fz_rr)
    g1 = _gamma_of_omega(omega - d_omega, A, B)
    g2 = _gamma_of_omega(omega + d_omega, A, B)
    return min(g1, g2), max(g1, g2)


# ---------------------------------------------------------------------------------
# MF-consistent mapping (driftgate's extension). TSMmod assumes the force opposes the
# slip velocity (an isotropic tyre). The MF5.2 tyre the plant and the NMI use is not
# isotropic: at the drift operating point TSMmod asks for ~20 % more wheel speed than
# the rear axle needs for the thrust angle it was given, the rear force turns too far
# forwards, and the sideslip settles beyond its target with the steering at the lock.
# This mapping inverts the controller's own tyre model instead: the rear-axle speed
# at which the MF force of both rear wheels (their loads, their track-width
# kinematics) points along gamma_des.
# ---------------------------------------------------------------------------------
KAPPA_MAX = 1.5


@njit(cache=True)
def _rear_wheel(vx, r, t_rear, v_low, side):
    """(v_x, the slip's denominator) of rear wheel `side` (0: left, 1: right) at the axle's v_x."""
    vxi = vx - r * (0.5 * t_rear if side == 0 else -0.5 * t_rear)
    return vxi, max(abs(vxi), v_low)


@njit(cache=True)
def _wheel_kappa(omega, vxi, den, R):
    return min(max((R * omega - vxi) / den, -KAPPA_MAX), KAPPA_MAX)


@njit(cache=True)
def _rear_axle_forces(omega, V, beta, r, b, t_rear, R, fz_rl, fz_rr, tp, mu, v_low):
    """(F_x, F_y, M_x) of the locked rear axle's two MF tyres at wheel speed omega (body axes), and
    the yaw moment of their longitudinal forces about the CG, M_x = (t_r / 2) (F_x,rr - F_x,rl)."""
    vx = V * math.cos(beta)
    vy = V * math.sin(beta) - b * r
    fx = 0.0
    fy = 0.0
    mz = 0.0
    for side in range(2):
        vxi, den = _rear_wheel(vx, r, t_rear, v_low, side)
        alpha = math.atan(-vy / den)
        f1, f2 = mf_fx_fy(tp, fz_rl if side == 0 else fz_rr, _wheel_kappa(omega, vxi, den, R), alpha, 0.0, mu)
        fx += f1
        fy += f2
        mz += (-0.5 * t_rear if side == 0 else 0.5 * t_rear) * f1
    return fx, fy, mz


@njit(cache=True)
def rear_force_angle(omega, V, beta, r, b, t_rear, R, fz_rl, fz_rr, tp, mu, v_low):
    """(gamma, |F|): direction and magnitude of the rear axle's MF force at wheel speed omega."""
    fx, fy, _ = _rear_axle_forces(omega, V, beta, r, b, t_rear, R, fz_rl, fz_rr, tp, mu, v_low)
    return math.atan2(fy, fx), math.hypot(fx, fy)


@njit(cache=True)
def rear_force_and_moment(omega, V, beta, r, b, t_rear, R, fz_rl, fz_rr, tp, mu, v_low):
    """(|F|, M_x): the rear axle's MF force magnitude at wheel speed omega (as rear_force_angle) and
    the yaw moment of its longitudinal forces about the CG: on the locked axle the outer wheel runs
    faster over the ground than the inner one at the same wheel speed, so the two longitudinal
    forces differ and turn the car."""
    fx, fy, mz = _rear_axle_forces(omega, V, beta, r, b, t_rear, R, fz_rl, fz_rr, tp, mu, v_low)
    return math.hypot(fx, fy), mz


# The rear axle at one state (V, beta, r, the loads, the friction) for a sweep over its speed (the
# drift step's thrust-angle range, kappa_min limit, slip-mapping root and feed-forward: ~10
# evaluations at the predicted state each period): `rear_axle_at` keeps what the wheel speed does not
# change (the wheels' speeds over the ground, their slip angles and their tyres' `fx_fy_coeffs`), and
# every `axle_*` evaluation at a wheel speed is then bit for bit the state-argument function's
# (`_rear_axle_forces`, `rear_force_angle`) for 10 instead of 19 transcendental functions a wheel.
RA_VX = 0  # the axle's V cos(beta)
RA_R = 1  # yaw rate
RA_TR = 2  # rear track
RA_RW = 3  # wheel radius
RA_VLOW = 4  # the slip's low-speed floor
RA_W0 = 5  # rear left wheel, then rear right: N_RAW values each
RAW_VX = 0  # its centre's longitudinal speed
RAW_DEN = 1  # its slip's denominator
RAW_TC = 2  # its tyre's coefficients at its load and slip angle (tire.fx_fy_coeffs)
N_RAW = RAW_TC + N_FKC
N_RA = RA_W0 + 2 * N_RAW


@njit(cache=True)
def rear_axle_at(V, beta, r, b, t_rear, R, fz_rl, fz_rr, tp, mu, v_low, ra):
    """The rear axle at a state into ra (N_RA) for the `axle_*` evaluations."""
    vx = V * math.cos(beta)
    vy = V * math.sin(beta) - b * r
    ra[RA_VX] = vx
    ra[RA_R] = r
    ra[RA_TR] = t_rear
    ra[RA_RW] = R
    ra[RA_VLOW] = v_low
    for side in range(2):
        o = RA_W0 + side * N_RAW
        vxi, den = _rear_wheel(vx, r, t_rear, v_low, side)
        ra[o + RAW_VX] = vxi
        ra[o + RAW_DEN] = den
        fx_fy_coeffs(tp, fz_rl if side == 0 else fz_rr, math.atan(-vy / den), 0.0, mu, ra, o + RAW_TC)


def rear_axle(V, beta, r, b, t_rear, R, fz_rl, fz_rr, tp, mu, v_low) -> np.ndarray:
    """`rear_axle_at` into a new array (tests, analysis; not for hot paths)."""
    ra = np.empty(N_RA)
    rear_axle_at(float(V), float(beta), float(r), float(b), float(t_rear), float(R), float(fz_rl), float(fz_rr),
                 tp, float(mu), float(v_low), ra)
    return ra


@njit(cache=True)
def axle_forces(omega, ra, tp):
    """`_rear_axle_forces` at wheel speed omega on the axle `rear_axle_at` wrote into ra."""
    t_rear = ra[RA_TR]
    R = ra[RA_RW]
    fx = 0.0
    fy = 0.0
    mz = 0.0
    for side in range(2):
        o = RA_W0 + side * N_RAW
        f1, f2 = fx_fy_at(tp, ra, o + RAW_TC, _wheel_kappa(omega, ra[o + RAW_VX], ra[o + RAW_DEN], R))
        fx += f1
        fy += f2
        mz += (-0.5 * t_rear if side == 0 else 0.5 * t_rear) * f1
    return fx, fy, mz


@njit(cache=True)
def axle_force_angle(omega, ra, tp):
    """`rear_force_angle` at wheel speed omega on the axle in ra."""
    fx, fy, _ = axle_forces(omega, ra, tp)
    return math.atan2(fy, fx), math.hypot(fx, fy)


@njit(cache=True)
def _omega_range(vx, R, t_rear, r, v_low):
    lo = max(vx - 0.5 * t_rear * abs(r), 0.0) / R
    hi = (vx + 0.5 * t_rear * abs(r)) * (1.0 + KAPPA_MAX) / R + KAPPA_MAX * v_low / R
    return lo, hi


@njit(cache=True)
def omega_range_mf(V, beta, R, t_rear, r, v_low):
    """Wheel speeds from free rolling (kappa = 0 at the slower wheel) to KAPPA_MAX."""
    return _omega_range(V * math.cos(beta), R, t_rear, r, v_low)


@njit(cache=True)
def axle_omega_range(ra):
    """`omega_range_mf` of the axle in ra."""
    return _omega_range(ra[RA_VX], ra[RA_RW], ra[RA_TR], ra[RA_R], ra[RA_VLOW])


@njit(cache=True)
def omega_des_mf(gamma_des, ra, tp, w_guess=-1.0, dw=0.0):
    """Rear-axle speed whose MF force direction is gamma_des, on the axle `rear_axle_at` wrote into
    ra. The angle falls monotonically with wheel speed on the driving branch, so the root is
    bracketed by the free-rolling and the KAPPA_MAX speeds; the Illinois variant of regula falsi
    converges superlinearly (typically 5-7 evaluations) and never leaves the bracket.

    w_guess, dw > 0: the root is first looked for in [w_guess - dw, w_guess + dw] (within the
    range; the previous period's answer, a drift's wheel speed moves little in 10 ms): where that
    bracket holds it, the same root to the same tolerance in fewer evaluations (the figure-eight's drift:
    a median 6 a call, 10 from the whole range); where it does not, the whole range as without a guess."""
    lo, hi = axle_omega_range(ra)
    if dw > 0.0 and lo < w_guess < hi:
        a = max(w_guess - dw, lo)
        c = min(w_guess + dw, hi)
        g_a, _ = axle_force_angle(a, ra, tp)
        g_c, _ = axle_force_angle(c, ra, tp)
        sgn = 1.0 if g_a >= g_c else -1.0
        f_a = sgn * (g_a - gamma_des)
        f_c = sgn * (g_c - gamma_des)
        if f_a > 0.0 > f_c:
            return _illinois(gamma_des, sgn, a, c, f_a, f_c, ra, tp)
    g_lo, _ = axle_force_angle(lo, ra, tp)
    g_hi, _ = axle_force_angle(hi, ra, tp)
    # orientation: for a CCW drift gamma > 0 and it decreases with omega; CW mirrored
    sgn = 1.0 if g_lo >= g_hi else -1.0
    f_lo = sgn * (g_lo - gamma_des)
    f_hi = sgn * (g_hi - gamma_des)
    if f_lo <= 0.0:
        return lo
    if f_hi >= 0.0:
        return hi
    return _illinois(gamma_des, sgn, lo, hi, f_lo, f_hi, ra, tp)


@njit(cache=True)
def _illinois(gamma_des, sgn, lo, hi, f_lo, f_hi, ra, tp):
    """`omega_des_mf`'s root in the bracket [lo, hi] (f_lo > 0 > f_hi, f = sgn (gamma - gamma_des))."""
    side = 0
    w = 0.5 * (lo + hi)
    for _ in range(60):
        w = hi - f_hi * (hi - lo) / (f_hi - f_lo)
        g, _ = axle_force_angle(w, ra, tp)
        f = sgn * (g - gamma_des)
        if abs(f) < 1e-9 or hi - lo < 1e-6:
            break
        if f > 0.0:
            lo, f_lo = w, f
            if side == -1:
                f_hi *= 0.5
            side = -1
        else:
            hi, f_hi = w, f
            if side == 1:
                f_lo *= 0.5
            side = 1
    return w


@njit(cache=True)
def gamma_interval_mf(omega, d_omega, ra, tp):
    """[gamma_lo, gamma_hi] reachable with |omega_des - omega| <= d_omega under the MF map (the axle
    in ra)."""
    lo, hi = axle_omega_range(ra)
    w1 = min(max(omega - d_omega, lo), hi)
    w2 = min(max(omega + d_omega, lo), hi)
    g1, _ = axle_force_angle(w1, ra, tp)
    g2, _ = axle_force_angle(w2, ra, tp)
    return min(g1, g2), max(g1, g2)
