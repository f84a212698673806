"""Imposed error dynamics (Goh & Gerdes 2020, with the paper's simplifications).

Second-order dynamics are imposed on the lateral path error e and first-order
dynamics on the sideslip error beta - beta_ref, giving the desired course-angle
rate and yaw acceleration:

    e_ddot + k_edot e_dot + k_e e = 0, with e_dot = V sin(dphi), e_ddot ~ V cos(dphi) (phi_dot - phi_dot_ref)
    => phi_dot_des = phi_dot_ref - (k_e e + k_edot V sin(dphi)) / (V cos(dphi))
    phi_dot_ref   = kappa_ref V                          (paper simplification 1)
    beta_dot = phi_dot - r, imposed beta_dot - beta_dot_ref = -k_beta (beta - beta_ref)
    => r_syn = phi_dot_des - beta_dot_ref + k_beta (beta - beta_ref)
    r_dot_des = r_dot_ref - k_r (r - r_syn)              (paper simplification 2: r_dot_syn = r_dot_ref)

Signs (ISO 8855, e > 0 left of the path, dphi = phi - phi_ref): a car left of the
path (e > 0) gets a smaller course rate, i.e. it turns right towards the path; a
sideslip more negative than a negative beta_ref (too much CCW drift angle) gets a
smaller r_syn, which lets beta_dot = phi_dot - r recover. cos(dphi) is floored so
the law stays finite for large heading errors (the paper's reason for dropping
the 1/(1 - kappa e) term is the same robustness argument).
"""

from __future__ import annotations

import math

import msgspec
from numba import njit


class IedGains(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    # [1/s^2] lateral error stiffness (omega_n ~ 0.74 rad/s; 0.35 before the sideslip integral, 0.45
    # before the prediction-error correction and the weighted projection were combined)
    k_e: float = 0.55
    # [1/s] the course-angle term k_edot V sin(dphi) (zeta ~ 1.0; 1.0 until the combination: each
    # transition left a course-angle error of 0.15-0.19 rad that the path law corrected too late,
    # the 200-run map's worst e 2.36 m; 1.3 / 1.5 / 1.7 measured, 1.7 overshot a wet entry)
    k_edot: float = 1.5
    k_beta: float = 1.4  # [1/s] sideslip error rate (1.6 before the surface-scale friction estimate)
    k_r: float = 3.5  # [1/s] yaw-rate error rate
    cos_dphi_min: float = 0.3  # floor of cos(dphi) in the path law
    v_min_mps: float = 3.0  # floor of V in the path law


@njit(cache=True)
def imposed_error_dynamics(
    e, dphi, beta, r, V, kappa_ref, beta_ref, beta_dot_ref, r_dot_ref,
    k_e, k_edot, k_beta, k_r, cos_min, v_min,
):
    """Returns (phi_dot_des, r_dot_des, r_syn, phi_dot_ref)."""
    v = max(V, v_min)
    phi_dot_ref = kappa_ref * V
    c = max(math.cos(dphi), cos_min)
    phi_dot_des = phi_dot_ref - (k_e * e + k_edot * v * math.sin(dphi)) / (v * c)
    r_syn = phi_dot_des - beta_dot_ref + k_beta * (beta - beta_ref)
    r_dot_des = r_dot_ref - k_r * (r - r_syn)
    return phi_dot_des, r_dot_des, r_syn, phi_dot_ref


@njit(cache=True)
def sideslip_integral(x, beta, beta_ref, beta_dot_ref, dt, k_beta_i, limit_radps, freeze_rate=0.05):
    """driftgate's integral of the sideslip error (DriftGains.k_beta_i): x += (beta - beta_ref) dt
    while the reference sideslip stands still (|beta_dot_ref| < freeze_rate: not in the entry, the
    transitions or the exit), |k_beta_i x| <= limit_radps. Returns (x, dr): dr = k_beta_i x is added
    to r_syn (and k_r dr to r_dot_des), as a k_beta_i / s term beside k_beta in the sideslip law.
    Why: the P law leaves a steady sideslip offset wherever the car's rear axle differs from the
    controller's model (the worst-case plant under-drifts ~0.1 rad on the dry surface)."""
    if k_beta_i <= 0.0:
        return 0.0, 0.0
    if abs(beta_dot_ref) < freeze_rate:
        x += (beta - beta_ref) * dt
        lim = limit_radps / k_beta_i
        if x > lim:
            x = lim
        elif x < -lim:
            x = -lim
    return x, k_beta_i * x
