"""Friction probe in the launch (driftgate's extension, issue 9): the surface's friction measured
on the straight approach, before the drift is entered.

On an unknown surface the drift controller otherwise plans the launch and the entry on the
conservative `controller.mu_launch` and learns the surface only once the rear axle slides in the
entry; on a high-grip surface the reference then rises under the car while it initiates the
drift (the entry's lateral error was ~2.7 m at mu 1.0 against 0.9 m with the surface known).

The probe spins the locked rear axle up to a longitudinal slip past the tyre's peak for a short
time while the transitional controller steers, and reads the friction from the car's
longitudinal force balance (the front wheels roll free, no brake):

    F_x,meas = m a_x + c_d V^2 + f_rr m g b / L          (rear axle's longitudinal force)
    mu       : |F_MF(omega, V, beta, r; mu)| = F_x,meas   (the controller's own MF rear axle at
                                                           the measured state, inverted in mu by
                                                           bisection: the force grows with mu)

with the rear loads from the load-transfer model at the measured a_x, a_y. The mass cancels
(the loads scale with it as the force does): the model's mass need not be the car's. The
inversion is only taken where the measured slip is past `kappa_meas_min` (below it the force is
set by the slip stiffness, not the friction). The samples of the probe's second part are
averaged; the result replaces the prior of the friction-adaptive reference (reference_adapt.py)
and the starting value of the drift's friction estimate.

The slip loop: the wheel-speed loop (wheel_speed.py) on omega_des = V (1 + kappa_probe) / R with
the axle acceleration of the accelerating car as feed-forward, and the force feed-forward from the
last measured force (the tyre's reaction the engine must supply).
"""

from __future__ import annotations

import math

import msgspec
from numba import njit

from .pyops import pmax
from .slip_mapping import rear_force_angle


@njit(cache=True)
def wheel_slip(omega: float, V: float, R: float) -> float:
    """The rear wheel's longitudinal slip at wheel speed omega over the ground speed V along it
    (the probe's straight: the speed; the friction estimator's drift entry: v_x = V cos beta)."""
    return (R * omega - V) / pmax(V, 1.0)


class FrictionProbeGains(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    enabled: bool = True  # used on an unknown surface (controller.surface = "unknown")
    # on a known surface too, as a check of the prior: a probe within known_band of the prior keeps it,
    # beyond it the probe's surface is planned on
    known: bool = True
    known_band: float = 0.04
    v_start_mps: float = 5.0  # the probe begins once the launch reaches this speed
    # the front brake while probing: the car gains less speed while the rear axle's force rises
    brake_nm: float = 1500.0
    ramp_npers: float = 8000.0  # [N/s] the rear axle's force command rises this fast ...
    kappa_slow: float = 0.06  # ... and from this measured slip on (the tyre near its peak)
    ramp_slow_npers: float = 2000.0  # this fast
    ramp_max_s: float = 3.0  # (at most this long: then the probe gives up)
    kappa_stop: float = 0.12  # ... until the measured slip passes this (the tyre at its peak)
    n_stop: int = 3  # for this many periods in a row
    kappa_filter_s: float = 0.04  # low-pass of the measured slip (the wheel speed carries single-sample spikes)
    hold_s: float = 0.5  # then the force command falls back to hold_fraction of the measured force ...
    hold_fraction: float = 0.9  # (the wheel returns towards grip) and the samples are taken, this long
    v_end_mps: float = 11.0  # the probe ends at this speed in any case
    kappa_meas_min: float = 0.11  # samples only beyond this measured slip (n_stop periods in a row)
    torque_max_nm: float = 800.0
    rolling_resistance: float = 0.012  # of the front axle's load
    min_samples: int = 10
    mu_lo: float = 0.3  # the inversion's bracket
    mu_hi: float = 1.5


@njit(cache=True)
def probe_mu(f_meas, omega, V, beta, r, b, t_rear, R, fz_rl, fz_rr, tp, v_low, mu_lo, mu_hi):
    """The surface friction mu at which the controller's MF rear axle gives the force magnitude
    f_meas at the measured state (bisection; clamped to [mu_lo, mu_hi])."""
    _, f_lo = rear_force_angle(omega, V, beta, r, b, t_rear, R, fz_rl, fz_rr, tp, mu_lo, v_low)
    if f_meas <= f_lo:
        return mu_lo
    _, f_hi = rear_force_angle(omega, V, beta, r, b, t_rear, R, fz_rl, fz_rr, tp, mu_hi, v_low)
    if f_meas >= f_hi:
        return mu_hi
    lo, hi = mu_lo, mu_hi
    for _ in range(24):
        mid = 0.5 * (lo + hi)
        _, f = rear_force_angle(omega, V, beta, r, b, t_rear, R, fz_rl, fz_rr, tp, mid, v_low)
        if f < f_meas:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


# probe phases
IDLE, RAMP, HOLD, DONE = 0, 1, 2, 3


class FrictionProbe:
    """The probe's state machine and its samples (Python floats and one short list; a few
    operations per step plus one numba call while probing)."""

    def __init__(self, gains: FrictionProbeGains | None = None, dt: float = 0.01):
        self.g = gains or FrictionProbeGains()
        self.dt = dt
        self.reset()

    def reset(self) -> None:
        self.phase = IDLE if self.g.enabled else DONE
        self.t = 0.0  # time in the phase
        self.n_high = 0  # periods in a row with the slip past kappa_stop / kappa_meas_min
        self.kappa_f = 0.0  # the filtered slip
        self.samples: list[float] = []
        self.mu = float("nan")  # the result (nan: none)
        self.f_cmd = 0.0  # the rear force the engine is asked for
        self.f_meas = 0.0

    @property
    def active(self) -> bool:
        return self.phase in (RAMP, HOLD)

    def step(self, V: float, kappa: float, f_meas: float, mu_sample: float, f_brake_cmd: float = 0.0) -> float:
        """One period while probing: the measured slip and force, the friction sample at this state
        (nan where the slip is too low to take one). Returns the force command [N] (nan: the probe
        has ended this period)."""
        g = self.g
        self.t += self.dt
        self.f_meas = f_meas
        if self.phase == IDLE:
            self.phase = RAMP
            self.t = 0.0
            self.f_cmd = max(f_meas, 0.0) + f_brake_cmd  # the brake about to be applied, compensated
            self.kappa_f = kappa
        self.kappa_f += self.dt / (self.dt + g.kappa_filter_s) * (kappa - self.kappa_f)
        kappa = self.kappa_f
        high = kappa >= g.kappa_meas_min
        self.n_high = self.n_high + 1 if high else 0
        if self.n_high >= g.n_stop and mu_sample == mu_sample:
            self.samples.append(mu_sample)
        if self.phase == RAMP:
            if kappa >= g.kappa_stop and self.n_high >= g.n_stop:
                self.phase = HOLD
                self.t = 0.0
                self.f_cmd = g.hold_fraction * max(f_meas, 0.0)
            elif self.t >= g.ramp_max_s:
                return self._finish()
            else:
                self.f_cmd += (g.ramp_slow_npers if kappa >= g.kappa_slow else g.ramp_npers) * self.dt
        elif self.t >= g.hold_s:
            return self._finish()
        if V >= g.v_end_mps:
            return self._finish()
        return self.f_cmd

    def _finish(self) -> float:
        self.phase = DONE
        if len(self.samples) >= self.g.min_samples:
            xs = sorted(self.samples)
            n = len(xs)
            self.mu = 0.5 * (xs[(n - 1) // 2] + xs[n // 2])  # the median (robust to a stray sample)
        return float("nan")


def longitudinal_force(m: float, ax: float, drag: float, V: float, f_rr: float, fz_front: float) -> float:
    """The rear axle's longitudinal force from the longitudinal balance (front rolling free)."""
    return m * ax + drag * V * V + f_rr * fz_front


_ = math  # (kept for the module's docstring formulas)
