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

from numba import njit

from driftgate.vehicle.tire import mf_fx_fy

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
def _rear_axle_forces(omega, V, beta, r, b, t_rear, R, fz_rl, fz_rr, tp, mu, v_low):
    """(F_x, F_y, M_x) of the locked rear axle's two MF tyres at wheel speed omega (body axes), and
    the yaw moment of their longitudinal forces about the CG, M_x = (t_r / 2) (F_x,rr - F_x,rl)."""
    vx = V * math.cos(beta)
    vy = V * math.sin(beta) - b * r
    fx = 0.0
    fy = 0.0
    mz = 0.0
    for side in range(2):
        vxi = vx - r * (0.5 * t_rear if side == 0 else -0.5 * t_rear)
        den = max(abs(vxi), v_low)
        kap = min(max((R * omega - vxi) / den, -KAPPA_MAX), KAPPA_MAX)
        alpha = math.atan(-vy / den)
        f1, f2 = mf_fx_fy(tp, fz_rl if side == 0 else fz_rr, kap, alpha, 0.0, mu)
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


@njit(cache=True)
def omega_range_mf(V, beta, R, t_rear, r, v_low):
    """Wheel speeds from free rolling (kappa = 0 at the slower wheel) to KAPPA_MAX."""
    vx = V * math.cos(beta)
    lo = max(vx - 0.5 * t_rear * abs(r), 0.0) / R
    hi = (vx + 0.5 * t_rear * abs(r)) * (1.0 + KAPPA_MAX) / R + KAPPA_MAX * v_low / R
    return lo, hi


@njit(cache=True)
def omega_des_mf(gamma_des, V, beta, r, b, t_rear, R, fz_rl, fz_rr, tp, mu, v_low, w_guess=-1.0, dw=0.0):
    """Rear-axle speed whose MF force direction is gamma_des. The angle falls
    monotonically with wheel speed on the driving branch, so the root is bracketed by
    the free-rolling and the KAPPA_MAX speeds; the Illinois variant of regula falsi
    converges superlinearly (typically 5-7 evaluations) and never leaves the bracket.

    w_guess, dw > 0: the root is first looked for in [w_guess - dw, w_guess + dw] (within the
    range; the previous period's answer, a drift's wheel speed moves little in 10 ms): where that
    bracket holds it, the same root to the same tolerance in fewer evaluations (the figure-eight's drift:
    a median 6 a call, 10 from the whole range); where it does not, the whole range as without a guess."""
    lo, hi = omega_range_mf(V, beta, R, t_rear, r, v_low)
    if dw > 0.0 and lo < w_guess < hi:
        a = max(w_guess - dw, lo)
        c = min(w_guess + dw, hi)
        g_a, _ = rear_force_angle(a, V, beta, r, b, t_rear, R, fz_rl, fz_rr, tp, mu, v_low)
        g_c, _ = rear_force_angle(c, V, beta, r, b, t_rear, R, fz_rl, fz_rr, tp, mu, v_low)
        sgn = 1.0 if g_a >= g_c else -1.0
        f_a = sgn * (g_a - gamma_des)
        f_c = sgn * (g_c - gamma_des)
        if f_a > 0.0 > f_c:
            return _illinois(gamma_des, sgn, a, c, f_a, f_c, V, beta, r, b, t_rear, R, fz_rl, fz_rr, tp, mu, v_low)
    g_lo, _ = rear_force_angle(lo, V, beta, r, b, t_rear, R, fz_rl, fz_rr, tp, mu, v_low)
    g_hi, _ = rear_force_angle(hi, V, beta, r, b, t_rear, R, fz_rl, fz_rr, tp, mu, v_low)
    # orientation: for a CCW drift gamma > 0 and it decreases with omega; CW mirrored
    sgn = 1.0 if g_lo >= g_hi else -1.0
    f_lo = sgn * (g_lo - gamma_des)
    f_hi = sgn * (g_hi - gamma_des)
    if f_lo <= 0.0:
        return lo
    if f_hi >= 0.0:
        return hi
    return _illinois(gamma_des, sgn, lo, hi, f_lo, f_hi, V, beta, r, b, t_rear, R, fz_rl, fz_rr, tp, mu, v_low)


@njit(cache=True)
def _illinois(gamma_des, sgn, lo, hi, f_lo, f_hi, V, beta, r, b, t_rear, R, fz_rl, fz_rr, tp, mu, v_low):
    """`omega_des_mf`'s root in the bracket [lo, hi] (f_lo > 0 > f_hi, f = sgn (gamma - gamma_des))."""
    side = 0
    w = 0.5 * (lo + hi)
    for _ in range(60):
        w = hi - f_hi * (hi - lo) / (f_hi - f_lo)
        g, _ = rear_force_angle(w, V, beta, r, b, t_rear, R, fz_rl, fz_rr, tp, mu, v_low)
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
def gamma_interval_mf(omega, d_omega, V, beta, r, b, t_rear, R, fz_rl, fz_rr, tp, mu, v_low):
    """[gamma_lo, gamma_hi] reachable with |omega_des - omega| <= d_omega under the MF map."""
    lo, hi = omega_range_mf(V, beta, R, t_rear, r, v_low)
    w1 = min(max(omega - d_omega, lo), hi)
    w2 = min(max(omega + d_omega, lo), hi)
    g1, _ = rear_force_angle(w1, V, beta, r, b, t_rear, R, fz_rl, fz_rr, tp, mu, v_low)
    g2, _ = rear_force_angle(w2, V, beta, r, b, t_rear, R, fz_rl, fz_rr, tp, mu, v_low)
    return min(g1, g2), max(g1, g2)
