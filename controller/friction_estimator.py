"""Online estimate of the saturated rear axle's friction (driftgate's extension).

The NMI assumes the rear force has the constant magnitude mu_r F_zr. On a mixed
surface the real magnitude drops on damp and wet patches, the inversion then asks
for more rear lateral force than the tyre has, and the sideslip runs away. The
paper names sensor-based friction adaptation as future work; this is the simplest
version of it, from signals the INS already measures.

Single-track force balance with the measured body accelerations and yaw
acceleration (the front force eliminated). The front wheels carry, besides their lateral
force F_yf, the brake velocity control's force F_b = T_brk / R_w backwards in the wheel
frame (the brake acts on the front axle); in body axes the front axle pushes
(-F_b cos(delta) - F_yf sin(delta), F_yf cos(delta) - F_b sin(delta)):

    m a_y = Y_f + F_yr,    I_z r_dot = a Y_f - b F_yr + M_x,    Y_f = F_yf cos(delta) - F_b sin(delta)
    =>  F_yr = (a m a_y + M_x - I_z r_dot) / L,   Y_f = m a_y - F_yr,
        F_yf = (Y_f + F_b sin(delta)) / cos(delta)
    m a_x = F_xr - F_b cos(delta) - F_yf sin(delta) - F_drag
    =>  F_xr = m a_x + F_b cos(delta) + F_yf sin(delta) + F_drag

with M_x the yaw moment of the rear wheels' longitudinal forces (the locked axle: the outer wheel
runs faster over the ground at the same wheel speed, so the two forces differ), from the
controller's MF rear axle at the measured state times the current surface scale (`mz_model`).
Without the brake term the estimate read ~8 % low on a uniform dry surface (lower still where the
brake control works hardest); without M_x ~5 % low: on circle10, nominal plant, ~980 Nm of
M_x against a rear lateral force of ~6.4 kN.

    mu_r,meas = |(F_xr, F_yr)| / F_zr

Two readings of the measurement (`mode`):

* "force": mu_r = mu_r,meas, the rear force magnitude in use. In a drift the MF tyre
  is past its peak and the magnitude falls with the slip, so this tracks the wheel
  speed as much as the surface: through the 0.15 s filter and the 280 ms engine it
  closes a loop (estimate -> NMI -> omega_des -> wheel speed -> force -> estimate)
  that made the wheel speed oscillate at ~1.3 Hz, and on a wet patch the estimate
  swung back to the dry value while the car was still on it.
* "scale" (default): the surface's friction scale, the measured magnitude over the
  magnitude the controller's own MF rear axle gives at the same state (wheel speed,
  V, beta, r, wheel loads; `f_model`):  s = |F_meas| / |F_MF(state)|, and
  mu_r = s * mu_nominal. A change of the slip moves both, a patch only the first.

r_dot comes from a first-order filtered difference of the measured yaw rate. The
measurement is low-pass filtered and clamped to [mu_min, mu_max] times the nominal
value, and only updated while the rear axle is saturated, where the saturation
assumption holds: sliding (|beta| >= beta_min_rad, 0.25), or spinning (the rear
wheel's longitudinal slip |kappa_r| >= kappa_min, 0.15: a drift's entry from grip,
where the wheel spins up 20-45 % over the ground for ~0.5 s while beta is still small).
Through the spin alone the estimate only goes down: it learns a wet patch under the
entry ~0.3 s before beta reaches beta_min (seed 9 of figure8: the course-angle error
at the entry's end 0.104 -> 0.090 rad), while the entry's violent transient (the
front brake saturated, the engine's torque kick) cannot raise it — read both ways,
the estimate rose to 1.05 on dry asphalt in seed 3's entry and that entry over-rotated
(0.0996 -> 0.104 rad).
"""

from __future__ import annotations

import math

import msgspec


class FrictionEstimatorGains(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    enabled: bool = True
    mode: str = "scale"  # "scale": surface friction scale vs the MF model; "force": force magnitude in use
    time_constant_s: float = 0.15
    rdot_filter_s: float = 0.05
    min_scale: float = 0.5  # of the nominal mu_r (surfaces down to half the prior)
    max_scale: float = 1.2
    beta_min_rad: float = 0.25  # sliding rear axle only
    kappa_min: float = 0.15  # or a spinning one: |kappa_r| at least this (0: sideslip only)


class RearFrictionEstimator:
    def __init__(self, mass_kg: float, yaw_inertia_kgm2: float, a_m: float, b_m: float,
                 drag_coeff: float, mu_nominal: float, gains: FrictionEstimatorGains | None = None,
                 dt: float = 0.01, wheel_radius_m: float = 0.0):
        self.m = mass_kg
        self.iz = yaw_inertia_kgm2
        self.a = a_m
        self.b = b_m
        self.drag = drag_coeff
        self.rw = wheel_radius_m  # 0: no brake force term
        self.mu_nominal = mu_nominal
        self.g = gains or FrictionEstimatorGains()
        self.dt = dt
        self.initial_scale = 1.0  # where a reset starts the estimate (an unknown surface: below 1)
        self.reset()

    def reset(self) -> None:
        self.mu = self.initial_scale * self.mu_nominal
        self.mu_meas = self.mu
        self.scale = self.initial_scale
        self.active = False  # the last update measured (rear axle sliding)
        self._r_prev: float | None = None
        self._rdot = 0.0

    @property
    def surface_scale(self) -> float:
        """The filtered estimate as a scale of the nominal (times the prior: the surface's mu)."""
        return self.mu / self.mu_nominal if self.mu_nominal > 0.0 else 1.0

    def update(self, r: float, ax: float, ay: float, V: float, beta: float, delta: float, fz_rear: float,
               f_model: float = 0.0, brake_nm: float = 0.0, mz_model: float = 0.0, kappa: float = 0.0) -> float:
        """f_model: the model's rear force magnitude [N] at the measured state (mode "scale";
        <= 0 falls back to "force"); brake_nm: the front axle's brake torque (measured); mz_model: the
        model's yaw moment of the rear longitudinal forces [Nm] at the measured state (scaled here by
        the current surface scale); kappa: the rear wheel's longitudinal slip (the second gate,
        `kappa_min`: below beta_min the estimate then only goes down)."""
        g = self.g
        dt = self.dt
        if self._r_prev is not None:
            raw = (r - self._r_prev) / dt
            self._rdot += dt / (dt + g.rdot_filter_s) * (raw - self._rdot)
        self._r_prev = r
        self.active = False
        sliding = abs(beta) >= g.beta_min_rad
        spinning = g.kappa_min > 0.0 and abs(kappa) >= g.kappa_min
        if not g.enabled or fz_rear <= 0.0 or not (sliding or spinning):
            return self.mu
        self.active = True
        L = self.a + self.b
        mz = mz_model * (self.mu / self.mu_nominal if self.mu_nominal > 0.0 else 1.0)
        fyr = (self.a * self.m * ay + mz - self.iz * self._rdot) / L
        fb = max(brake_nm, 0.0) / self.rw if self.rw > 0.0 else 0.0
        sd = math.sin(delta)
        cd = math.cos(delta)
        yf = self.m * ay - fyr
        fyf = (yf + fb * sd) / max(cd, 0.2)
        fxr = self.m * ax + fb * cd + fyf * sd + self.drag * V * V
        f_meas = math.hypot(fxr, fyr)
        self.mu_meas = f_meas / fz_rear
        if g.mode == "scale" and f_model > 0.0:
            self.scale = f_meas / f_model
            meas = self.scale * self.mu_nominal
        else:
            meas = self.mu_meas
        lo = g.min_scale * self.mu_nominal
        hi = g.max_scale * self.mu_nominal
        target = min(max(meas, lo), hi)
        if not sliding:  # active through the wheel's spin only (an entry): downwards only
            target = min(target, self.mu)
        self.mu += dt / (dt + g.time_constant_s) * (target - self.mu)
        return self.mu
