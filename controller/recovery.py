"""Recovery: from a drift that is being lost back to grip driving, then a stop.

The drift controller (drift.py) hands the car to this law (mode RECOVERY) when the state leaves
the region it can hold (`should_recover`): the sideslip or the yaw rate beyond its reference by
a margin, the lateral error beyond the abort limit, the NMI without any solution for a while, or
the estimated grip collapsed. The ABORT (the gateway's latched safe stop, which holds the
steering where it is) stays only as the last resort: stale input, or |β| past `abort_beta_rad`
even so.

The law, per 10 ms step, from the (predicted) state:

* engine: the rear axle back to free rolling, ω_free = V cos β / R (the wheel-speed loop with no
  force feed-forward): the rear tyres' whole friction becomes lateral force, which turns the car
  back towards its velocity; while the slide is caught the torque is at most `torque_max_nm`;
* steering: the front wheels along the front axle's velocity, δ_align = atan2(V sin β + a r,
  V cos β) (no front lateral force that would feed the yaw), plus `k_r` times the yaw rate's
  excess over the grip yaw rate of the course (r_grip = the course rate, the sideslip rate
  removed: V κ_course ≈ r + β̇, here r + k_beta β), within the rack's lock;
* front brake: `catch_brake_nm` while |β| > `grip_beta_rad` (speed off: less lateral force
  needed), then the stop: `stop_brake_nm` until the car is at rest, `hold_brake_nm` at rest.

Once |β| < `grip_beta_rad` the car is in grip again and the law only brakes it to rest on its
course (the steering keeps the front wheels aligned with the velocity): a straight-line stop.
Pure and clock-free: the controller's own state in, set-points out.
"""

from __future__ import annotations

import math

import msgspec


class RecoveryGains(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    enabled: bool = True  # False: the pre-recovery behaviour (ABORT at the recoverable bounds)
    # recover when |β| > the path's largest |β_ref| + this (not the local reference: in a
    # transition the sideslip lags a reference that has already turned, by design)
    beta_margin_rad: float = 0.25
    yaw_rate_margin_radps: float = 0.8  # ... or |r| > the path's largest |r_ref| + this
    infeasible_s: float = 0.3  # ... or the NMI found no solution at all for this long
    mu_collapse: float = 0.45  # ... or the friction estimate below this fraction of its prior
    mu_collapse_s: float = 0.3  # ... for this long
    grip_beta_rad: float = 0.12  # back in grip below this sideslip
    k_r: float = 0.25  # [rad/(rad/s)] steering on the yaw rate's excess
    k_beta: float = 0.0  # [1/s] the sideslip's share in the grip yaw rate (0: r_grip = 0, a straight stop)
    torque_max_nm: float = 150.0  # engine torque while the slide is caught (free rolling needs little)
    k_omega: float = 40.0  # [Nm/(rad/s)] the free-rolling wheel-speed loop
    catch_brake_nm: float = 0.0  # front brake while catching the slide (its load transfer feeds the spin: none)
    stop_brake_nm: float = 1500.0  # front brake of the stop once in grip
    hold_brake_nm: float = 1500.0  # at rest
    rest_speed_mps: float = 0.3


def should_recover(gains: RecoveryGains, beta: float, r: float, beta_ref_max: float, r_ref_max: float,
                   infeasible_for_s: float, mu_low_for_s: float) -> str:
    """Why the drift is to be given up for a recovery ("" = it is not). beta_ref_max, r_ref_max:
    the largest |β_ref|, |r_ref| of the path."""
    if not gains.enabled:
        return ""
    if abs(beta) > beta_ref_max + gains.beta_margin_rad:
        return "sideslip"
    if abs(r) > r_ref_max + gains.yaw_rate_margin_radps:
        return "yaw_rate"
    if infeasible_for_s >= gains.infeasible_s:
        return "infeasible"
    if mu_low_for_s >= gains.mu_collapse_s:
        return "grip_collapse"
    return ""


def recovery_command(gains: RecoveryGains, V: float, beta: float, r: float, omega: float, a_m: float,
                     wheel_radius_m: float, lock_rad: float, in_grip: bool) -> tuple[float, float, float]:
    """(steering [rad], engine torque [Nm], front brake [Nm]) of one recovery step. in_grip: the
    sideslip was caught (the stop phase)."""
    g = gains
    if V < g.rest_speed_mps:
        return 0.0, 0.0, g.hold_brake_nm
    vx = V * math.cos(beta)
    delta_align = math.atan2(V * math.sin(beta) + a_m * r, max(vx, 0.5))
    r_grip = g.k_beta * beta
    delta = delta_align - g.k_r * (r - r_grip)
    delta = min(max(delta, -lock_rad), lock_rad)
    omega_free = max(vx, 0.0) / wheel_radius_m
    tau = min(max(g.k_omega * (omega_free - omega), 0.0), g.torque_max_nm)
    if in_grip:
        return delta, 0.0, g.stop_brake_nm
    return delta, tau, g.catch_brake_nm
