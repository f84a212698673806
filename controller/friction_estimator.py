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
import numpy as np
from numba import njit

from .pyops import hypot, pmax, pmin


class FrictionEstimatorGains(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    enabled: bool = True
    mode: str = "scale"  # "scale": surface friction scale vs the MF model; "force": force magnitude in use
    time_constant_s: float = 0.15
    rdot_filter_s: float = 0.05
    min_scale: float = 0.5  # of the nominal mu_r (surfaces down to half the prior)
    max_scale: float = 1.2
    beta_min_rad: float = 0.25  # sliding rear axle only
    kappa_min: float = 0.15  # or a spinning one: |kappa_r| at least this (0: sideslip only)


# the estimator's constants (`RearFrictionEstimator.params`) and state (`.state`): the arrays the
# compiled drift step (drift.drift_step) updates in place through `friction_update`
Q_M, Q_IZ, Q_A, Q_B, Q_DRAG, Q_RW, Q_MU_NOM, Q_DT, Q_ENABLED, Q_SCALE_MODE = range(10)
Q_TAU, Q_RDOT_FILTER, Q_MIN_SCALE, Q_MAX_SCALE, Q_BETA_MIN, Q_KAPPA_MIN = range(10, 16)
N_Q = 16
F_MU, F_MU_MEAS, F_SCALE, F_ACTIVE, F_R_OK, F_R_PREV, F_RDOT = range(7)
N_F = 7


@njit(cache=True)
def friction_update(q, st, r, ax, ay, V, beta, delta, fz_rear, f_model, brake_nm, mz_model, kappa):
    """One period of the estimate (the module docstring; `RearFrictionEstimator.update` has the
    arguments). Updates st in place and returns the filtered mu_r."""
    dt = q[Q_DT]
    if st[F_R_OK] != 0.0:
        raw = (r - st[F_R_PREV]) / dt
        st[F_RDOT] += dt / (dt + q[Q_RDOT_FILTER]) * (raw - st[F_RDOT])
    st[F_R_PREV] = r
    st[F_R_OK] = 1.0
    st[F_ACTIVE] = 0.0
    sliding = abs(beta) >= q[Q_BETA_MIN]
    spinning = q[Q_KAPPA_MIN] > 0.0 and abs(kappa) >= q[Q_KAPPA_MIN]
    if q[Q_ENABLED] == 0.0 or fz_rear <= 0.0 or not (sliding or spinning):
        return st[F_MU]
    st[F_ACTIVE] = 1.0
    m = q[Q_M]
    a = q[Q_A]
    mu_nominal = q[Q_MU_NOM]
    mu = st[F_MU]
    L = a + q[Q_B]
    mz = mz_model * (mu / mu_nominal if mu_nominal > 0.0 else 1.0)
    fyr = (a * m * ay + mz - q[Q_IZ] * st[F_RDOT]) / L
    fb = pmax(brake_nm, 0.0) / q[Q_RW] if q[Q_RW] > 0.0 else 0.0
    sd = math.sin(delta)
    cd = math.cos(delta)
    yf = m * ay - fyr
    fyf = (yf + fb * sd) / pmax(cd, 0.2)
    fxr = m * ax + fb * cd + fyf * sd + q[Q_DRAG] * V * V
    f_meas = hypot(fxr, fyr)
    st[F_MU_MEAS] = f_meas / fz_rear
    if q[Q_SCALE_MODE] != 0.0 and f_model > 0.0:
        st[F_SCALE] = f_meas / f_model
        meas = st[F_SCALE] * mu_nominal
    else:
        meas = st[F_MU_MEAS]
    target = pmin(pmax(meas, q[Q_MIN_SCALE] * mu_nominal), q[Q_MAX_SCALE] * mu_nominal)
    if not sliding:  # active through the wheel's spin only (an entry): downwards only
        target = pmin(target, mu)
    st[F_MU] = mu + dt / (dt + q[Q_TAU]) * (target - mu)
    return st[F_MU]


def _state_field(i: int, doc: str, kind=float) -> property:
    def get(self):
        return kind(self.state[i])

    def set_(self, value) -> None:
        self.state[i] = float(value)

    return property(get, set_, doc=doc)


class RearFrictionEstimator:
    """The estimate's state lives in `state` (the compiled drift step updates it in place); the
    attributes below read and write it."""

    mu = _state_field(F_MU, "the filtered estimate of mu_r")
    mu_meas = _state_field(F_MU_MEAS, "the last measured rear force magnitude over F_zr")
    scale = _state_field(F_SCALE, "the last measured surface scale (mode scale)")
    active = _state_field(F_ACTIVE, "the last update measured (rear axle saturated)", bool)

    def __init__(self, mass_kg: float, yaw_inertia_kgm2: float, a_m: float, b_m: float,
                 drag_coeff: float, mu_nominal: float, gains: FrictionEstimatorGains | None = None,
                 dt: float = 0.01, wheel_radius_m: float = 0.0):
        g = gains or FrictionEstimatorGains()
        if g.mode not in ("scale", "force"):
            raise ValueError(f"FrictionEstimatorGains.mode={g.mode!r}: expected 'scale' or 'force'")
        self.g = g
        q = np.zeros(N_Q)
        q[Q_M], q[Q_IZ], q[Q_A], q[Q_B], q[Q_DRAG] = mass_kg, yaw_inertia_kgm2, a_m, b_m, drag_coeff
        q[Q_RW] = wheel_radius_m  # 0: no brake force term
        q[Q_MU_NOM] = mu_nominal
        q[Q_DT] = dt
        q[Q_ENABLED] = 1.0 if g.enabled else 0.0
        q[Q_SCALE_MODE] = 1.0 if g.mode == "scale" else 0.0
        q[Q_TAU], q[Q_RDOT_FILTER] = g.time_constant_s, g.rdot_filter_s
        q[Q_MIN_SCALE], q[Q_MAX_SCALE] = g.min_scale, g.max_scale
        q[Q_BETA_MIN], q[Q_KAPPA_MIN] = g.beta_min_rad, g.kappa_min
        q.flags.writeable = False
        self.params = q
        self._mu_nominal = float(q[Q_MU_NOM])
        self.state = np.zeros(N_F)
        self.initial_scale = 1.0  # where a reset starts the estimate (an unknown surface: below 1)
        self.reset()

    def reset(self) -> None:
        s = self.state
        s[:] = 0.0  # no previous yaw rate, r_dot 0, not active
        s[F_MU] = s[F_MU_MEAS] = self.initial_scale * self.mu_nominal
        s[F_SCALE] = self.initial_scale

    @property
    def mu_nominal(self) -> float:
        """The prior's mu_r, the estimate's unit."""
        return self._mu_nominal

    @property
    def dt(self) -> float:
        return float(self.params[Q_DT])

    @property
    def surface_scale(self) -> float:
        """The filtered estimate as a scale of the nominal (times the prior: the surface's mu)."""
        mu_n = self._mu_nominal
        return float(self.state[F_MU]) / mu_n if mu_n > 0.0 else 1.0

    def update(self, r: float, ax: float, ay: float, V: float, beta: float, delta: float, fz_rear: float,
               f_model: float = 0.0, brake_nm: float = 0.0, mz_model: float = 0.0, kappa: float = 0.0) -> float:
        """f_model: the model's rear force magnitude [N] at the measured state (mode "scale";
        <= 0 falls back to "force"); brake_nm: the front axle's brake torque (measured); mz_model: the
        model's yaw moment of the rear longitudinal forces [Nm] at the measured state (scaled here by
        the current surface scale); kappa: the rear wheel's longitudinal slip (the second gate,
        `kappa_min`: below beta_min the estimate then only goes down)."""
        return float(friction_update(self.params, self.state, float(r), float(ax), float(ay), float(V), float(beta),
                                     float(delta), float(fz_rear), float(f_model), float(brake_nm), float(mz_model),
                                     float(kappa)))
