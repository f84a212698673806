"""Actuator models: steering rack, engine torque, front-axle brake (numba, allocation-free).

Every actuator is   command -> [dead time] -> [continuous dynamics] -> actual.

* The dead time lives OUTSIDE the ODE, as a ring-buffer delay line of commands sampled once per
  integration tick (1 kHz in the plant). Each tick the plant pushes the newest command, pops the
  one pushed ``n`` ticks ago and holds it constant over the tick.
* The dynamics are continuous-time state derivatives for the plant's ODE vector (RK4 at 1 ms, or
  Dormand-Prince with max step 1 ms). They are Lipschitz continuous (no discontinuous switching),
  so the fixed- and variable-step integrators agree.

Parameter arrays (float64, built by ``pack_*`` from ``load_params()`` or by ``make_*`` from plain
numbers). Index 0 is the dead time [s] in all three arrays (``S_DEAD == E_DEAD == B_DEAD == 0``).

Steering (road-wheel angle ``delta`` [rad]; states ``delta, delta_dot``)::

    S_DEAD S_LOCK S_WN S_ZETA S_RATE S_AW S_STOP_T          (S_SIZE)
    steer_deriv(sp, delta, delta_dot, delta_cmd_delayed) -> (d_delta, d_delta_dot)

  u = clip(cmd, -lock, +lock); the realised rack speed is
  v = clip(clip(delta_dot, -rate, +rate), (-lock - delta)/t_stop, (lock - delta)/t_stop):
  the rate limit, and the mechanical end stop, which lets the wheel approach the lock no faster
  than (distance to the lock)/t_stop, so delta never passes the lock (and is pushed back if it
  starts beyond it); d_delta = v;
  d_delta_dot = wn^2 (u - delta) - 2 zeta wn delta_dot - k_aw (delta_dot - v).
  Where neither limit is active ``v == delta_dot`` and this is exactly the PT2
  wn^2/(s^2 + 2 zeta wn s + wn^2) (the stop acts only within rate * t_stop of the lock, and there
  only on motion faster than the distance allows); the anti-windup term ``k_aw`` (``S_AW``)
  pulls the internal rack-speed state back to the realised speed while a limit is active.
  ``S_AW`` and ``S_STOP_T`` are numerical, not physical: ``pack_steering(vp, step_s)`` sets
  k_aw = 0.5/step_s and t_stop = 2 step_s so that their eigenvalues stay at h*lambda = -0.5 for
  the integration step ``step_s`` (1 ms plant; pass 0.01 for the 10 ms RK2 predictor).

Engine (crankshaft torque ``tau`` [Nm]; state ``tau``)::

    E_DEAD E_T E_TQ_MIN E_TQ_MAX E_PWR_MAX E_IDLE E_NBP
    E_BP + i, E_UP + i, E_DN + i   for i < E_MAX_BP (= 8; padded with the last entry)   (E_SIZE)
    engine_target(ep, tau_cmd, omega_engine) -> target
    engine_rate_limits(ep, tau) -> (rate_up, rate_down)        (both > 0, Nm/s)
    engine_deriv(ep, tau, tau_cmd_delayed, omega_engine) -> d_tau

  target = min(max(cmd, tq_min), min(tq_max, P_max / max(omega_engine, idle)));
  d_tau = clip((target - tau)/T, -rate_down(tau), +rate_up(tau)), the rates piecewise linear in
  the CURRENT torque over the breakpoint table and constant beyond its ends.

Brake (front-axle total brake torque ``T_b`` [Nm] >= 0; states ``T_b, T_b_dot``)::

    B_DEAD B_WN B_ZETA B_RATE B_MAX B_AW B_STOP_T            (B_SIZE)
    brake_deriv(bp, T_b, T_b_dot, T_b_cmd_delayed) -> (d_T_b, d_T_b_dot)

  As the steering with the command clipped to [0, max] and end stops at 0 and max.

RK4 steps with the command held over the step: ``steer_rk4(sp, delta, delta_dot, u, h)``,
``engine_rk4(ep, tau, u, omega_engine, h)``, ``brake_rk4(bp, T_b, T_b_dot, u, h)``.

Delay line (one float64 array per line; element 0 is the write head, the rest the ring)::

    buf = delay_init(n_max, fill=0.0)          # holds delays 0..n_max steps (Python or njit)
    bank = delay_bank_init(n_lines, n_max, fill=0.0)   # 2-D; row k (bank[k]) is one line
    y = delay_push_pop(buf, x, n)              # push x, return the value pushed n calls ago
                                               # (n = 0 returns x; the fill value until n pushes)
    y = delay_peek(buf, k)                     # value pushed k calls ago (k = 0: the newest)
    delay_fill(buf, value)                     # reset every slot (e.g. start in steady drift)
    n = delay_steps(delay_s, dt_s)             # whole steps, round(delay_s / dt_s)

  ``n > n_max`` raises ValueError. The plant holds ``delay_bank_init(3, n_max)`` (rows
  ACT_STEER, ACT_ENGINE, ACT_BRAKE) and each 1 ms tick uses
  ``n = delay_steps(p[0], 1e-3) + delay_steps(extra_latency_s, 1e-3)``. The predictor uses the
  same functions on a line of 10 ms controller commands (``delay_steps(.., 0.01)``) and reads
  the command history with ``delay_peek``.

Analysis helpers (plain numpy, not hot path):
``simulate_actuator(kind, p, cmd_1khz, dt=1e-3, extra_delay_steps=0, omega_engine=0.0)`` (njit:
RK4 with the held delayed command, starting in equilibrium with ``cmd[0]``; ``out[k]`` is the
actual value at ``t = k dt``), ``step_overshoot(...)`` and ``phase_delay_peak_to_peak(t, cmd,
actual)``, the paper's mean peak-to-peak phase delay.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from driftgate.vehicle.params import ParamError, VehicleParams

# ---------------------------------------------------------------------------
# Index constants
# ---------------------------------------------------------------------------
ACT_STEER = 0
ACT_ENGINE = 1
ACT_BRAKE = 2

# Steering
S_DEAD = 0  # dead time [s]
S_LOCK = 1  # road-wheel lock [rad]
S_WN = 2  # PT2 natural frequency [rad/s]
S_ZETA = 3  # PT2 damping ratio [-]
S_RATE = 4  # road-wheel rate limit [rad/s]
S_AW = 5  # anti-windup gain [1/s] (numerical)
S_STOP_T = 6  # end-stop time constant at the lock [s] (numerical)
S_SIZE = 7

# Engine
E_MAX_BP = 8
E_DEAD = 0  # dead time [s]
E_T = 1  # first-order time constant inside the rate limit [s]
E_TQ_MIN = 2  # [Nm]
E_TQ_MAX = 3  # [Nm]
E_PWR_MAX = 4  # [W]
E_IDLE = 5  # below this engine speed the power limit uses idle [rad/s]
E_NBP = 6  # number of valid breakpoints (2..E_MAX_BP)
E_BP = 7  # E_BP .. E_BP+7: torque breakpoints [Nm], increasing
E_UP = E_BP + E_MAX_BP  # rate-up limits at the breakpoints [Nm/s]
E_DN = E_UP + E_MAX_BP  # rate-down limits (positive numbers) [Nm/s]
E_SIZE = E_DN + E_MAX_BP

# Brake
B_DEAD = 0  # dead time [s]
B_WN = 1  # PT2 natural frequency [rad/s]
B_ZETA = 2  # PT2 damping ratio [-]
B_RATE = 3  # rate limit [Nm/s]
B_MAX = 4  # maximum total front-axle torque [Nm]
B_AW = 5  # anti-windup gain [1/s] (numerical)
B_STOP_T = 6  # end-stop time constant at 0 and max [s] (numerical)
B_SIZE = 7

# Numerical regularisation relative to the integration step h: h * k_aw = AW_STEP_GAIN and
# t_stop = STOP_STEPS * h, i.e. both eigenvalues at h*lambda = -0.5 (stable for RK2, RK4 and
# Dormand-Prince, accurate enough at 1 ms).
AW_STEP_GAIN = 0.5
STOP_STEPS = 2.0
DEFAULT_STEP_S = 1e-3


# ---------------------------------------------------------------------------
# Packing
# ---------------------------------------------------------------------------
def make_steering(
    dead_time_s: float,
    lock_rad: float,
    natural_frequency_radps: float,
    damping_ratio: float,
    rate_limit_radps: float,
    step_s: float = DEFAULT_STEP_S,
) -> np.ndarray:
    arr = np.zeros(S_SIZE)
    arr[S_DEAD] = dead_time_s
    arr[S_LOCK] = lock_rad
    arr[S_WN] = natural_frequency_radps
    arr[S_ZETA] = damping_ratio
    arr[S_RATE] = rate_limit_radps
    arr[S_AW] = AW_STEP_GAIN / step_s
    arr[S_STOP_T] = STOP_STEPS * step_s
    _check_positive("steering", arr[1:S_SIZE])
    if dead_time_s < 0.0:
        raise ParamError("steering.dead_time_s must be >= 0")
    return arr


def make_engine(
    dead_time_s: float,
    time_constant_s: float,
    torque_min_nm: float,
    torque_max_nm: float,
    power_max_w: float,
    idle_speed_radps: float,
    breakpoints_nm,
    rate_up_nmps,
    rate_down_nmps,
) -> np.ndarray:
    bp = np.asarray(breakpoints_nm, dtype=np.float64)
    up = np.asarray(rate_up_nmps, dtype=np.float64)
    dn = np.asarray(rate_down_nmps, dtype=np.float64)
    n = bp.shape[0]
    if not (up.shape == dn.shape == bp.shape) or bp.ndim != 1:
        raise ParamError("engine: rate tables must have one entry per torque breakpoint")
    if not 2 <= n <= E_MAX_BP:
        raise ParamError(f"engine: need 2..{E_MAX_BP} torque breakpoints, got {n}")
    if np.any(np.diff(bp) <= 0.0):
        raise ParamError("engine.rate_torque_breakpoints_nm must be strictly increasing")
    if np.any(~np.isfinite(up)) or np.any(up <= 0.0) or np.any(~np.isfinite(dn)) or np.any(dn <= 0.0):
        raise ParamError("engine: rate limits must be positive finite numbers (Nm/s)")
    if not time_constant_s > 0.0 or dead_time_s < 0.0:
        raise ParamError("engine: time_constant_s must be > 0 and dead_time_s >= 0")
    if not torque_min_nm < torque_max_nm:
        raise ParamError("engine: torque_min must be below torque_max")
    arr = np.zeros(E_SIZE)
    arr[E_DEAD] = dead_time_s
    arr[E_T] = time_constant_s
    arr[E_TQ_MIN] = torque_min_nm
    arr[E_TQ_MAX] = torque_max_nm
    arr[E_PWR_MAX] = power_max_w
    arr[E_IDLE] = idle_speed_radps
    arr[E_NBP] = n
    for i in range(E_MAX_BP):
        j = min(i, n - 1)
        arr[E_BP + i] = bp[j]
        arr[E_UP + i] = up[j]
        arr[E_DN + i] = dn[j]
    return arr


def make_brake(
    dead_time_s: float,
    natural_frequency_radps: float,
    damping_ratio: float,
    rate_limit_nmps: float,
    max_torque_nm: float,
    step_s: float = DEFAULT_STEP_S,
) -> np.ndarray:
    arr = np.zeros(B_SIZE)
    arr[B_DEAD] = dead_time_s
    arr[B_WN] = natural_frequency_radps
    arr[B_ZETA] = damping_ratio
    arr[B_RATE] = rate_limit_nmps
    arr[B_MAX] = max_torque_nm
    arr[B_AW] = AW_STEP_GAIN / step_s
    arr[B_STOP_T] = STOP_STEPS * step_s
    _check_positive("brake", arr[1:B_SIZE])
    if dead_time_s < 0.0:
        raise ParamError("brake.dead_time_s must be >= 0")
    return arr


def _check_positive(section: str, vals: np.ndarray) -> None:
    if np.any(~np.isfinite(vals)) or np.any(vals <= 0.0):
        raise ParamError(f"{section}: parameters must be positive finite numbers, got {vals!r}")


def pack_steering(vp: VehicleParams, step_s: float = DEFAULT_STEP_S) -> np.ndarray:
    s = vp.steering
    return make_steering(
        s.dead_time_s, s.lock_rad, s.natural_frequency_radps, s.damping_ratio,
        s.rate_limit_radps, step_s,
    )


def pack_engine(vp: VehicleParams) -> np.ndarray:
    e, d = vp.engine, vp.drivetrain
    return make_engine(
        e.dead_time_s, e.time_constant_s, d.engine_torque_min_nm, d.engine_torque_max_nm,
        d.engine_power_max_w, d.engine_idle_speed_radps,
        e.rate_torque_breakpoints_nm, e.rate_limit_up_nmps, e.rate_limit_down_nmps,
    )


def pack_brake(vp: VehicleParams, step_s: float = DEFAULT_STEP_S) -> np.ndarray:
    b = vp.brake
    return make_brake(
        b.dead_time_s, b.natural_frequency_radps, b.damping_ratio, b.rate_limit_nmps,
        b.max_torque_nm, step_s,
    )


# ---------------------------------------------------------------------------
# Continuous dynamics
# ---------------------------------------------------------------------------
@njit(cache=True)
def _clip(x, lo, hi):
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


@njit(cache=True)
def _pt2_limited(x, xd, u, wn, zeta, rate, lo, hi, t_stop, kaw):
    """PT2 towards clip(u, lo, hi) with realised speed clip(xd, +-rate) and end stops lo/hi."""
    u = _clip(u, lo, hi)
    v = _clip(_clip(xd, -rate, rate), (lo - x) / t_stop, (hi - x) / t_stop)
    acc = wn * wn * (u - x) - 2.0 * zeta * wn * xd - kaw * (xd - v)
    return v, acc


@njit(cache=True)
def steer_deriv(sp, delta, delta_dot, delta_cmd_delayed):
    lock = sp[S_LOCK]
    return _pt2_limited(
        delta, delta_dot, delta_cmd_delayed, sp[S_WN], sp[S_ZETA], sp[S_RATE],
        -lock, lock, sp[S_STOP_T], sp[S_AW],
    )


@njit(cache=True)
def brake_deriv(bp, t_b, t_b_dot, t_b_cmd_delayed):
    return _pt2_limited(
        t_b, t_b_dot, t_b_cmd_delayed, bp[B_WN], bp[B_ZETA], bp[B_RATE],
        0.0, bp[B_MAX], bp[B_STOP_T], bp[B_AW],
    )


@njit(cache=True)
def engine_target(ep, tau_cmd, omega_engine):
    om = omega_engine if omega_engine > ep[E_IDLE] else ep[E_IDLE]
    hi = ep[E_PWR_MAX] / om
    if ep[E_TQ_MAX] < hi:
        hi = ep[E_TQ_MAX]
    lo_clipped = tau_cmd if tau_cmd > ep[E_TQ_MIN] else ep[E_TQ_MIN]
    return lo_clipped if lo_clipped < hi else hi


@njit(cache=True)
def engine_rate_limits(ep, tau):
    n = int(ep[E_NBP])
    if tau <= ep[E_BP]:
        return ep[E_UP], ep[E_DN]
    last = n - 1
    if tau >= ep[E_BP + last]:
        return ep[E_UP + last], ep[E_DN + last]
    i = 0
    while i < last - 1 and tau >= ep[E_BP + i + 1]:
        i += 1
    x0 = ep[E_BP + i]
    w = (tau - x0) / (ep[E_BP + i + 1] - x0)
    up = ep[E_UP + i] + w * (ep[E_UP + i + 1] - ep[E_UP + i])
    dn = ep[E_DN + i] + w * (ep[E_DN + i + 1] - ep[E_DN + i])
    return up, dn


@njit(cache=True)
def engine_deriv(ep, tau, tau_cmd_delayed, omega_engine):
    target = engine_target(ep, tau_cmd_delayed, omega_engine)
    up, dn = engine_rate_limits(ep, tau)
    return _clip((target - tau) / ep[E_T], -dn, up)


# ---------------------------------------------------------------------------
# RK4 steps (command held constant over the step)
# ---------------------------------------------------------------------------
@njit(cache=True)
def steer_rk4(sp, x, xd, u, h):
    k1x, k1v = steer_deriv(sp, x, xd, u)
    k2x, k2v = steer_deriv(sp, x + 0.5 * h * k1x, xd + 0.5 * h * k1v, u)
    k3x, k3v = steer_deriv(sp, x + 0.5 * h * k2x, xd + 0.5 * h * k2v, u)
    k4x, k4v = steer_deriv(sp, x + h * k3x, xd + h * k3v, u)
    return (x + h / 6.0 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x),
            xd + h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v))


@njit(cache=True)
def brake_rk4(bp, x, xd, u, h):
    k1x, k1v = brake_deriv(bp, x, xd, u)
    k2x, k2v = brake_deriv(bp, x + 0.5 * h * k1x, xd + 0.5 * h * k1v, u)
    k3x, k3v = brake_deriv(bp, x + 0.5 * h * k2x, xd + 0.5 * h * k2v, u)
    k4x, k4v = brake_deriv(bp, x + h * k3x, xd + h * k3v, u)
    return (x + h / 6.0 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x),
            xd + h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v))


@njit(cache=True)
def engine_rk4(ep, tau, u, omega_engine, h):
    k1 = engine_deriv(ep, tau, u, omega_engine)
    k2 = engine_deriv(ep, tau + 0.5 * h * k1, u, omega_engine)
    k3 = engine_deriv(ep, tau + 0.5 * h * k2, u, omega_engine)
    k4 = engine_deriv(ep, tau + h * k3, u, omega_engine)
    return tau + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


# ---------------------------------------------------------------------------
# Delay line
# ---------------------------------------------------------------------------
@njit(cache=True)
def delay_init(n_max, fill=0.0):
    buf = np.empty(n_max + 2)
    buf[0] = 0.0
    for i in range(1, n_max + 2):
        buf[i] = fill
    return buf


@njit(cache=True)
def delay_bank_init(n_lines, n_max, fill=0.0):
    bank = np.empty((n_lines, n_max + 2))
    for k in range(n_lines):
        bank[k, 0] = 0.0
        for i in range(1, n_max + 2):
            bank[k, i] = fill
    return bank


@njit(cache=True)
def delay_fill(buf, value):
    buf[0] = 0.0
    for i in range(1, buf.shape[0]):
        buf[i] = value


@njit(cache=True)
def delay_push_pop(buf, value, n_delay):
    cap = buf.shape[0] - 1
    if n_delay < 0 or n_delay > cap - 1:
        raise ValueError("delay_push_pop: n_delay outside 0..n_max")
    h = int(buf[0])
    buf[1 + h] = value
    j = h - n_delay
    if j < 0:
        j += cap
    out = buf[1 + j]
    h += 1
    if h == cap:
        h = 0
    buf[0] = h
    return out


@njit(cache=True)
def delay_peek(buf, k):
    cap = buf.shape[0] - 1
    if k < 0 or k > cap - 1:
        raise ValueError("delay_peek: k outside 0..n_max")
    j = int(buf[0]) - 1 - k
    if j < 0:
        j += cap
    return buf[1 + j]


@njit(cache=True)
def delay_steps(delay_s, dt_s):
    if delay_s <= 0.0:
        return 0
    return int(np.floor(delay_s / dt_s + 0.5))


# The set-up's calls from Python (the plant's and the predictor's delay lines): the same bodies run
# by the interpreter, so that a process does not load three compiled functions from numba's cache
# (~2 ms each) for a handful of calls before the run; the kernels call the compiled ones.
delay_steps_py = getattr(delay_steps, "py_func", delay_steps)
delay_bank_init_py = getattr(delay_bank_init, "py_func", delay_bank_init)
delay_fill_py = getattr(delay_fill, "py_func", delay_fill)


# ---------------------------------------------------------------------------
# Standalone simulation (tests, fit)
# ---------------------------------------------------------------------------
@njit(cache=True)
def simulate_actuator(kind, p, cmd, dt=1e-3, extra_delay_steps=0, omega_engine=0.0):
    n = cmd.shape[0]
    out = np.empty(n)
    if n == 0:
        return out
    nd = delay_steps(p[0], dt) + extra_delay_steps
    buf = delay_init(nd, cmd[0])
    if kind == ACT_STEER:
        x = _clip(cmd[0], -p[S_LOCK], p[S_LOCK])
    elif kind == ACT_BRAKE:
        x = _clip(cmd[0], 0.0, p[B_MAX])
    elif kind == ACT_ENGINE:
        x = engine_target(p, cmd[0], omega_engine)
    else:
        raise ValueError("simulate_actuator: unknown kind")
    xd = 0.0
    for k in range(n):
        out[k] = x
        u = delay_push_pop(buf, cmd[k], nd)
        if kind == ACT_STEER:
            x, xd = steer_rk4(p, x, xd, u, dt)
        elif kind == ACT_BRAKE:
            x, xd = brake_rk4(p, x, xd, u, dt)
        else:
            x = engine_rk4(p, x, u, omega_engine, dt)
    return out


def pt2_overshoot(damping_ratio: float) -> float:
    """Fractional step overshoot of an ideal PT2: exp(-pi zeta / sqrt(1 - zeta^2))."""
    z = float(damping_ratio)
    if z >= 1.0:
        return 0.0
    return float(np.exp(-np.pi * z / np.sqrt(1.0 - z * z)))


def step_overshoot(actual: np.ndarray, start: float, final: float) -> float:
    """Peak overshoot of a step response as a fraction of the step height."""
    a = np.asarray(actual, dtype=np.float64)
    height = final - start
    if height == 0.0:
        return 0.0
    return float(max(np.max((a - start) / height) - 1.0, 0.0))


# ---------------------------------------------------------------------------
# The paper's metric: mean peak-to-peak phase delay command -> actual
# ---------------------------------------------------------------------------
def _extrema(y: np.ndarray, prominence: float):
    from scipy.signal import find_peaks

    imax, _ = find_peaks(y, prominence=prominence)
    imin, _ = find_peaks(-y, prominence=prominence)
    return imax, imin


def _refine(t: np.ndarray, y: np.ndarray, i: int) -> float:
    """Sub-sample peak time by a parabola through the three samples around index i."""
    if i <= 0 or i >= y.shape[0] - 1:
        return float(t[i])
    ym, y0, yp = y[i - 1], y[i], y[i + 1]
    den = ym - 2.0 * y0 + yp
    if den == 0.0:
        return float(t[i])
    off = 0.5 * (ym - yp) / den
    off = min(max(off, -0.5), 0.5)
    return float(t[i] + off * (t[i + 1] - t[i]))


def peak_delays(t, cmd, actual, prominence_frac: float = 0.2) -> np.ndarray:
    """Delays [s] from each command extremum (max and min) to the matching actual extremum.

    Extrema are found with a prominence of at least ``prominence_frac`` x the command's robust
    peak-to-peak range (5th..95th percentile) in both signals. The period P is twice the median
    spacing of successive command extrema. A command extremum after the first period is matched
    to the first actual extremum of the same kind at or after it and within P/2, and only if no
    other command extremum of that kind lies between them (so a command wiggle the actuator
    smooths out is not paired with the next real peak). Peak times are refined by a parabola.
    """
    t = np.asarray(t, dtype=np.float64)
    c = np.asarray(cmd, dtype=np.float64)
    a = np.asarray(actual, dtype=np.float64)
    if not (t.shape == c.shape == a.shape) or t.ndim != 1 or t.shape[0] < 5:
        raise ValueError("t, cmd and actual must be 1-D arrays of equal length >= 5")
    rng = float(np.percentile(c, 95) - np.percentile(c, 5))
    if not rng > 0.0:
        return np.empty(0)
    prom = prominence_frac * rng
    cmax, cmin = _extrema(c, prom)
    amax, amin = _extrema(a, prom)
    cext = np.sort(np.concatenate([cmax, cmin]))
    if cext.shape[0] < 3:
        return np.empty(0)
    period = 2.0 * float(np.median(np.diff(t[cext])))
    t_start = t[0] + period
    delays = []
    for cidx, aidx in ((cmax, amax), (cmin, amin)):
        tc_all = np.array([_refine(t, c, i) for i in cidx])
        ta_all = np.array([_refine(t, a, i) for i in aidx]) if aidx.shape[0] else np.empty(0)
        for k, tc in enumerate(tc_all):
            if tc < t_start:
                continue
            j = np.searchsorted(ta_all, tc - 1e-12)
            if j >= ta_all.shape[0]:
                continue
            ta = ta_all[j]
            if ta - tc > 0.5 * period:
                continue
            if k + 1 < tc_all.shape[0] and tc_all[k + 1] <= ta:
                continue
            delays.append(ta - tc)
    return np.sort(np.asarray(delays, dtype=np.float64))


def phase_delay_peak_to_peak(t, cmd, actual, prominence_frac: float = 0.2) -> float:
    """The paper's metric: mean time from each command peak to the matching actual peak [s].

    NaN when no pair matched. See ``peak_delays`` for the matching rules.
    """
    d = peak_delays(t, cmd, actual, prominence_frac)
    return float(np.mean(d)) if d.shape[0] else float("nan")
