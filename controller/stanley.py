"""Stanley-style transitional controller (paper: "simple, Stanley-style controller for path
tracking in transitionary phases like starting from a standstill or return-to-start").

Pure and clock-free: `step(t, ...)` takes the sample time from the message (dt = t - t_prev,
clamped to (0, dt_max], the first call uses dt_default_s).

Steering (ISO signs, e > 0 = car left of the path):
    dphi    = wrap(phi - psi_ref),  phi = psi + beta (course angle; psi when V < v_course_min
              or gains.use_course_angle is False, giving the textbook (psi_path - psi) term)
    e_front = e + a * sin(dphi)     lateral offset of the point a (CG -> front axle) ahead of the
                                    CG along the direction of travel, from the tangent at s
    delta   = -k_heading * dphi - atan2(k_e * e_front, k_soft + V) + k_ff * atan(L * kappa)
              + k_yaw * (kappa * V - r)      yaw-rate damping (Hoffmann et al. 2007)
clipped to the lock and rate limited against the previous command. The yaw-damping term is zero
in steady cornering (r = kappa V) and damps the loop against the steering lag; with an
instantaneous steering actuator k_yaw V / L > 1 would chatter, so keep it modest.
Using the course angle makes a kinematic bicycle hold the CG on a circle with zero error (its
body heading lags the tangent by the kinematic sideslip b/R); with psi the CG would settle
~a*b/R inside.

Speed (PI with feed-forward): a_cmd = a_ref + kp (V_tgt - V) + I, F = m a_cmd + F_resist(V).
F >= 0: engine torque tau = F R / (gear eta). F < 0: engine drag first (down to the engine's
minimum torque), the rest as front-axle brake torque F R (<= brake_max_nm). At launch (outside
the drift, not in the "stop" zone) V_tgt >= v_launch_mps so the car leaves s = 0 where V_ref = 0.
When the matcher flags progress_done the car is braked to rest and held (brake_hold_nm).
"""

from __future__ import annotations

import math
from typing import Any

import msgspec
import numpy as np
from numba import njit

from driftgate.mission.trajectory import SEG_STOP
from driftgate.vehicle.params import VehicleParams, load_params


class StanleyGains(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    k_e: float = 1.5  # [1/s] cross-track gain (atan2(k_e e, k_soft + V))
    k_soft_mps: float = 1.0  # softening speed
    k_heading: float = 1.0  # heading-error gain
    k_ff: float = 1.0  # curvature feed-forward scale (delta_ff = k_ff atan(L kappa))
    k_yaw_s: float = 0.15  # yaw-rate damping k (kappa V - r) (Hoffmann et al. 2007, against the 140 ms steering lag)
    use_course_angle: bool = False  # False: yaw angle + kinematic sideslip b*kappa (see stanley_kernel)
    v_course_min_mps: float = 1.0  # below: course angle := yaw angle
    steer_rate_limit_radps: float = 1.0  # command rate limit (plant rack: 1.2 rad/s)
    steer_lock_rad: float | None = None  # None: vehicle lock (34 deg)
    kp_speed: float = 1.0  # [1/s]
    ki_speed: float = 0.4  # [1/s^2]
    integ_limit_mps2: float = 1.5
    a_max_mps2: float = 4.0
    a_min_mps2: float = -6.0
    use_accel_ff: bool = True
    rolling_resistance: float = 0.012  # feed-forward only
    v_launch_mps: float = 1.5
    brake_max_nm: float = 2000.0  # gateway saturation
    brake_hold_nm: float = 1500.0
    v_stop_mps: float = 0.2
    dt_default_s: float = 0.01
    dt_max_s: float = 0.1


# packed gains / vehicle constants for the kernel
K_KE = 0
K_KSOFT = 1
K_KH = 2
K_KFF = 3
K_COURSE = 4
K_VCOURSE = 5
K_RATE = 6
K_LOCK = 7
K_KP = 8
K_KI = 9
K_ILIM = 10
K_AMAX = 11
K_AMIN = 12
K_AFF = 13
K_CRR = 14
K_VLAUNCH = 15
K_BMAX = 16
K_BHOLD = 17
K_VSTOP = 18
K_MASS = 19
K_A = 20
K_L = 21
K_RW = 22
K_GEAR = 23
K_ETA = 24
K_TQMIN = 25
K_TQMAX = 26
K_DRAG = 27  # 0.5 rho CdA
K_G = 28
K_KYAW = 29
K_SIZE = 30

# kernel state
S_DELTA = 0
S_INTEG = 1
S_SIZE = 2


def pack_gains(vp: VehicleParams, gains: StanleyGains) -> np.ndarray:
    c, w, d = vp.chassis, vp.wheels, vp.drivetrain
    k = np.zeros(K_SIZE)
    k[K_KE] = gains.k_e
    k[K_KSOFT] = gains.k_soft_mps
    k[K_KH] = gains.k_heading
    k[K_KFF] = gains.k_ff
    k[K_COURSE] = 1.0 if gains.use_course_angle else 0.0
    k[K_VCOURSE] = gains.v_course_min_mps
    k[K_RATE] = gains.steer_rate_limit_radps
    k[K_LOCK] = vp.steering.lock_rad if gains.steer_lock_rad is None else gains.steer_lock_rad
    k[K_KP] = gains.kp_speed
    k[K_KI] = gains.ki_speed
    k[K_ILIM] = gains.integ_limit_mps2
    k[K_AMAX] = gains.a_max_mps2
    k[K_AMIN] = gains.a_min_mps2
    k[K_AFF] = 1.0 if gains.use_accel_ff else 0.0
    k[K_CRR] = gains.rolling_resistance
    k[K_VLAUNCH] = gains.v_launch_mps
    k[K_BMAX] = gains.brake_max_nm
    k[K_BHOLD] = gains.brake_hold_nm
    k[K_VSTOP] = gains.v_stop_mps
    k[K_MASS] = c.mass_kg
    k[K_A] = c.cg_to_front_axle_m
    k[K_L] = c.wheelbase_m
    k[K_RW] = w.wheel_radius_m
    k[K_GEAR] = d.drift_gear_ratio
    k[K_ETA] = d.drivetrain_efficiency
    k[K_TQMIN] = d.engine_torque_min_nm
    k[K_TQMAX] = d.engine_torque_max_nm
    k[K_DRAG] = 0.5 * c.air_density_kgpm3 * c.drag_area_m2
    k[K_G] = c.gravity_mps2
    k[K_KYAW] = gains.k_yaw_s
    return k


@njit(cache=True)
def _wrap(a):
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@njit(cache=True)
def stanley_kernel(k, st, dt, psi, vx, vy, r, V, e, psi_ref, kappa, V_ref, a_ref, launch_ok, done):
    """One controller step. k: packed gains, st: state (updated in place).
    Returns (delta_cmd, tau_cmd, brake_cmd)."""
    # ---- steering -----------------------------------------------------------
    # course angle: measured (psi + beta) or, by default, the yaw angle plus the kinematic
    # sideslip b*kappa of a car on the path's curvature (noise-free; the measured beta
    # feeds back too directly through the 140 ms steering lag and excites a ~1 Hz weave)
    phi = psi + (k[K_L] - k[K_A]) * kappa
    if k[K_COURSE] > 0.5 and V > k[K_VCOURSE]:
        phi = psi + math.atan2(vy, vx)
    dphi = _wrap(phi - psi_ref)
    e_front = e + k[K_A] * math.sin(dphi)
    delta = (-k[K_KH] * dphi - math.atan2(k[K_KE] * e_front, k[K_KSOFT] + abs(V))
             + k[K_KFF] * math.atan(k[K_L] * kappa) + k[K_KYAW] * (kappa * V - r))
    lock = k[K_LOCK]
    if delta > lock:
        delta = lock
    elif delta < -lock:
        delta = -lock
    dmax = k[K_RATE] * dt
    prev = st[S_DELTA]
    if delta > prev + dmax:
        delta = prev + dmax
    elif delta < prev - dmax:
        delta = prev - dmax
    st[S_DELTA] = delta

    # ---- speed ----------------------------------------------------------------
    m = k[K_MASS]
    rw = k[K_RW]
    gear = k[K_GEAR]
    if done:
        st[S_INTEG] = 0.0
        brake = k[K_BHOLD] if abs(V) < k[K_VSTOP] else k[K_BMAX]
        return delta, 0.0, brake
    v_tgt = V_ref
    if launch_ok and v_tgt < k[K_VLAUNCH]:
        v_tgt = k[K_VLAUNCH]
    err = v_tgt - V
    a_cmd = k[K_AFF] * a_ref + k[K_KP] * err + st[S_INTEG]
    sat_hi = a_cmd >= k[K_AMAX]
    sat_lo = a_cmd <= k[K_AMIN]
    if not ((sat_hi and err > 0.0) or (sat_lo and err < 0.0)):  # conditional integration
        integ = st[S_INTEG] + k[K_KI] * err * dt
        lim = k[K_ILIM]
        if integ > lim:
            integ = lim
        elif integ < -lim:
            integ = -lim
        st[S_INTEG] = integ
    if a_cmd > k[K_AMAX]:
        a_cmd = k[K_AMAX]
    elif a_cmd < k[K_AMIN]:
        a_cmd = k[K_AMIN]
    roll = k[K_CRR] * m * k[K_G] * min(abs(V) / 0.5, 1.0)
    force = m * a_cmd + roll + k[K_DRAG] * V * abs(V)
    if force >= 0.0:
        tau = force * rw / (gear * k[K_ETA])
        if tau > k[K_TQMAX]:
            tau = k[K_TQMAX]
        return delta, tau, 0.0
    tau = force * rw / gear  # engine drag first
    if tau < k[K_TQMIN]:
        tau = k[K_TQMIN]
    rest = force - tau * gear / rw  # <= 0
    brake = -rest * rw
    if brake > k[K_BMAX]:
        brake = k[K_BMAX]
    if V_ref <= 0.0 and abs(V) < k[K_VSTOP] and not launch_ok:
        brake = k[K_BHOLD]
        tau = 0.0
    return delta, tau, brake


class StanleyController:
    """Transitional controller: launch from standstill, path tracking in grip, return to start.

    step(t, x, y, psi, vx, vy, r, V, ref) -> (delta_cmd [rad], tau_cmd [Nm engine],
    brake_cmd [Nm front axle]). `ref` is a MatchResult (or anything with e, psi_ref, kappa,
    V_ref, segment_id, in_drift, progress_done and optionally a_ref). x, y are accepted for
    interface symmetry with the drift controller and not used; r feeds the yaw damping.
    """

    def __init__(self, params: VehicleParams | None = None, gains: StanleyGains | None = None) -> None:
        self.params = params if params is not None else load_params()
        self.gains = gains if gains is not None else StanleyGains()
        self._k = pack_gains(self.params, self.gains)
        self._st = np.zeros(S_SIZE)
        self._t_prev: float | None = None

    def reset(self, delta: float = 0.0) -> None:
        """Start afresh from the current road-wheel angle (call on every hand-over)."""
        self._st[:] = 0.0
        self._st[S_DELTA] = float(delta)
        self._t_prev = None

    @property
    def last_delta(self) -> float:
        return float(self._st[S_DELTA])

    def step(self, t: float, x: float, y: float, psi: float, vx: float, vy: float, r: float,
             V: float, ref: Any) -> tuple[float, float, float]:
        g = self.gains
        if self._t_prev is None:
            dt = g.dt_default_s
        else:
            dt = t - self._t_prev
            if dt < 0.0:
                dt = g.dt_default_s
            elif dt > g.dt_max_s:
                dt = g.dt_max_s
        self._t_prev = float(t)
        done = bool(ref.progress_done)
        launch_ok = (not bool(ref.in_drift)) and int(ref.segment_id) != SEG_STOP and not done
        a_ref = float(getattr(ref, "a_ref", 0.0))
        d, tau, brake = stanley_kernel(
            self._k, self._st, float(dt), float(psi), float(vx), float(vy), float(r), float(V), float(ref.e),
            float(ref.psi_ref), float(ref.kappa), float(ref.V_ref), a_ref, launch_ok, done,
        )
        return float(d), float(tau), float(brake)

    def step_grip(self, ins: Any, ref: Any, grip_mu: float) -> tuple[float, float, float]:
        """One step from an InsState with the reference speed capped at the grip limit
        sqrt(grip_mu g / |kappa|) — the transitional controller's use on a drift path."""
        v_grip = math.sqrt(grip_mu * self.params.chassis.gravity_mps2 / max(abs(ref.kappa), 1e-4))
        capped = _SpeedCapped(ref, min(ref.V_ref, v_grip))
        return self.step(ins.t_ns * 1e-9, ins.x_m, ins.y_m, ins.psi_rad, ins.vx_mps, ins.vy_mps,
                         ins.yaw_rate_radps, ins.speed_mps, capped)


class _SpeedCapped:
    """A reference (MatchResult, frozen) seen with another V_ref."""

    __slots__ = ("_ref", "V_ref")

    def __init__(self, ref: Any, v_ref: float):
        self._ref = ref
        self.V_ref = v_ref

    def __getattr__(self, name: str) -> Any:
        return getattr(self._ref, name)
