"""Steady-state drift equilibria: given radius R, sideslip beta and friction mu,
find speed V, steering angle delta, rear-axle force and wheel speed.

A steady drift on a circle has constant V, beta and r = V/R, so the body-frame
velocities are constant: every derivative of the model vanishes. Two solvers:

* `drift_equilibrium` — the controller's single-track model (vehicle/single_track.py):
  unknowns (V, delta, kappa_r), residuals (r_dot, beta_dot, V_dot); engine torque
  from the wheel-speed balance.
* `drift_equilibrium_two_track` — the plant's full two-track model
  (vehicle/two_track.py) with load transfer, locked axle and slip relaxation at
  their steady values: 16 unknowns, 16 residuals, seeded by the single-track answer.

Sign: R > 0 is a counter-clockwise circle; a CCW drift has beta < 0 (pass beta with
its sign; beta = -|beta|*sign(R) is the usual drift, countersteer delta < 0).
"""

from __future__ import annotations

import math

import msgspec
import numpy as np

from .params import C_ETA, C_GEAR, C_IW_R, C_RW, C_TAU_LT, VehicleParams, pack_chassis
from .single_track import (
    N_SF,
    N_ST,
    SF_FXR,
    SF_FYF,
    SF_FYR,
    SF_FZR,
    ST_BETA,
    ST_R,
    ST_V,
    single_track_rhs,
)


class DriftEquilibrium(msgspec.Struct, frozen=True):
    radius_m: float
    beta_rad: float
    mu: float
    speed_mps: float
    yaw_rate_radps: float
    steer_rad: float
    wheel_speed_radps: float
    kappa_rear: float
    fx_rear_n: float
    fy_rear_n: float
    fy_front_n: float
    fz_rear_n: float
    engine_torque_nm: float
    thrust_angle_rad: float  # gamma = atan2(F_yr, F_xr)
    residual: float
    model: str


class NoEquilibrium(RuntimeError):
    pass


def _st_residual(z, cp, tp, R, beta, mu):
    V, delta, kappa_r = z
    V = max(V, 0.5)
    r = V / R
    vx = V * math.cos(beta)
    omega = (1.0 + kappa_r) * vx / cp[C_RW]
    ax = -V * V / R * math.sin(beta)
    x = np.array([r, beta, V, omega])
    dx = np.zeros(N_ST)
    f = np.zeros(N_SF)
    single_track_rhs(cp, tp, x, delta, 0.0, ax, mu, mu, dx, f)
    # omega_dot residual is closed by the engine torque, so only the chassis equations count
    return np.array([dx[ST_R], dx[ST_BETA], dx[ST_V] / V]), f, omega, r, ax


def drift_equilibrium(
    radius_m: float,
    beta_rad: float,
    mu: float = 1.0,
    vp: VehicleParams | None = None,
    cp: np.ndarray | None = None,
    tp: np.ndarray | None = None,
    steer_lock_rad: float | None = None,
) -> DriftEquilibrium:
    """Single-track drift equilibrium. Raises NoEquilibrium if none is found."""
    from .params import load_params
    from .tire import load_tire

    if vp is None:
        vp = load_params()
    if cp is None:
        cp = pack_chassis(vp)
    if tp is None:
        tp = load_tire(vp=vp)
    if radius_m == 0.0 or not math.isfinite(radius_m):
        raise ValueError("radius_m must be finite and non-zero")
    R = radius_m
    lock = vp.steering.lock_rad if steer_lock_rad is None else steer_lock_rad
    best = None
    g = cp[10]
    v0 = math.sqrt(max(mu, 0.05) * g * abs(R))
    for vf in (0.85, 0.7, 1.0, 0.55):
        for d0 in (-0.15, -0.3, 0.0, -0.45):
            for k0 in (0.3, 0.1, 0.8):
                z0 = np.array([vf * v0, d0 * math.copysign(1.0, R), k0])
                try:
                    from scipy.optimize import least_squares  # lazily: a cached mission needs no scipy

                    sol = least_squares(
                        lambda z: _st_residual(z, cp, tp, R, beta_rad, mu)[0],
                        z0,
                        bounds=([0.5, -lock * 1.5, -0.2], [80.0, lock * 1.5, 1.5]),
                        xtol=1e-12,
                        ftol=1e-12,
                        gtol=1e-12,
                    )
                except ValueError:
                    continue
                res = float(np.max(np.abs(sol.fun)))
                if best is None or res < best[0]:
                    best = (res, sol.x)
            if best is not None and best[0] < 1e-9:
                break
        if best is not None and best[0] < 1e-9:
            break
    if best is None or best[0] > 1e-6:
        raise NoEquilibrium(
            f"no single-track drift equilibrium for R={R} m, beta={beta_rad} rad, mu={mu}"
            + ("" if best is None else f" (best residual {best[0]:.3g})")
        )
    V, delta, kappa_r = best[1]
    resid, f, omega, r, _ = _st_residual(best[1], cp, tp, R, beta_rad, mu)
    tau = cp[C_RW] * f[SF_FXR] / (cp[C_ETA] * cp[C_GEAR])
    return DriftEquilibrium(
        radius_m=R,
        beta_rad=beta_rad,
        mu=mu,
        speed_mps=float(V),
        yaw_rate_radps=float(r),
        steer_rad=float(delta),
        wheel_speed_radps=float(omega),
        kappa_rear=float(kappa_r),
        fx_rear_n=float(f[SF_FXR]),
        fy_rear_n=float(f[SF_FYR]),
        fy_front_n=float(f[SF_FYF]),
        fz_rear_n=float(f[SF_FZR]),
        engine_torque_nm=float(tau),
        thrust_angle_rad=float(math.atan2(f[SF_FYR], f[SF_FXR])),
        residual=float(np.max(np.abs(resid))),
        model="single_track",
    )


def two_track_steady_state(
    eq: DriftEquilibrium,
    vp: VehicleParams | None = None,
    mu: float | None = None,
) -> tuple[DriftEquilibrium, np.ndarray]:
    """Refine a single-track equilibrium on the plant's two-track model.

    Returns the two-track equilibrium and the full plant state vector at it
    (positioned at the origin with psi = 0), usable as an initial condition
    (`sim.start = drift`).
    """
    from . import actuators as act
    from . import two_track as tt
    from .params import load_params
    from .tire import load_tire

    if vp is None:
        vp = load_params()
    cp = pack_chassis(vp)
    tp = load_tire(vp=vp)
    sp = act.pack_steering(vp)
    ep = act.pack_engine(vp)
    bp = act.pack_brake(vp)
    mu_v = eq.mu if mu is None else mu
    R = eq.radius_m
    beta = eq.beta_rad
    mus = np.full(4, mu_v)
    aux = np.zeros(tt.N_AUX)
    dx = np.zeros(tt.N_STATE)
    rw = cp[C_RW]

    def build(z):
        """z = [V, delta, omega_fl, omega_fr, omega_r, ax, ay]; slips at their fixed point,
        engine torque closing the rear-axle balance."""
        V, delta, wfl, wfr, wr, ax, ay = z
        x = np.zeros(tt.N_STATE)
        x[tt.S_VX] = V * math.cos(beta)
        x[tt.S_VY] = V * math.sin(beta)
        x[tt.S_R] = V / R
        x[tt.S_W_FL] = wfl
        x[tt.S_W_FR] = wfr
        x[tt.S_W_R] = wr
        x[tt.S_AX] = ax
        x[tt.S_AY] = ay
        x[tt.S_DELTA] = delta
        tt.set_steady_slips(x, cp, tp)
        u = np.array([delta, 0.0, 0.0])
        tt.two_track_rhs(x, u, mus, cp, tp, sp, ep, bp, dx, aux)
        # engine torque that makes omega_r stationary
        tau = dx[tt.S_W_R] * -cp[C_IW_R] / (cp[C_ETA] * cp[C_GEAR])
        x[tt.S_TAU] = tau
        u[1] = tau
        return x, u

    def resid(z):
        x, u = build(z)
        tt.two_track_rhs(x, u, mus, cp, tp, sp, ep, bp, dx, aux)
        return np.array([
            dx[tt.S_VX], dx[tt.S_VY], dx[tt.S_R], dx[tt.S_W_FL] * 0.01, dx[tt.S_W_FR] * 0.01,
            dx[tt.S_AX] * cp[C_TAU_LT], dx[tt.S_AY] * cp[C_TAU_LT],
        ])

    V = eq.speed_mps
    vx = V * math.cos(beta)
    # free-rolling front wheels: omega = wheel-frame speed / radius
    cd, sd = math.cos(eq.steer_rad), math.sin(eq.steer_rad)
    w_front = [
        tt.wheel_kinematics(cp, i, vx, V * math.sin(beta), V / R, cd, sd)[2] / rw for i in (0, 1)
    ]
    z0 = np.array([
        V, eq.steer_rad, w_front[0], w_front[1], eq.wheel_speed_radps,
        -V * V / R * math.sin(beta), V * V / R * math.cos(beta),
    ])
    from scipy.optimize import fsolve

    sol, info, ier, msg = fsolve(resid, z0, full_output=True, xtol=1e-13, maxfev=4000)
    r_max = float(np.max(np.abs(resid(sol))))
    if ier != 1 and r_max > 1e-6:
        raise NoEquilibrium(f"two-track equilibrium did not converge for R={R}, beta={beta}: {msg}")
    x, u = build(sol)
    tt.two_track_rhs(x, u, mus, cp, tp, sp, ep, bp, dx, aux)
    fxr = aux[tt.A_FX0 + 2] + aux[tt.A_FX0 + 3]
    fyr = aux[tt.A_FY0 + 2] + aux[tt.A_FY0 + 3]
    fyf = aux[tt.A_FY0] + aux[tt.A_FY0 + 1]
    ss = DriftEquilibrium(
        radius_m=R,
        beta_rad=beta,
        mu=mu_v,
        speed_mps=float(sol[0]),
        yaw_rate_radps=float(sol[0] / R),
        steer_rad=float(sol[1]),
        wheel_speed_radps=float(sol[4]),
        kappa_rear=float(0.5 * (x[tt.S_K0 + 2] + x[tt.S_K0 + 3])),
        fx_rear_n=float(fxr),
        fy_rear_n=float(fyr),
        fy_front_n=float(fyf),
        fz_rear_n=float(aux[tt.A_FZ0 + 2] + aux[tt.A_FZ0 + 3]),
        engine_torque_nm=float(x[tt.S_TAU]),
        thrust_angle_rad=float(math.atan2(fyr, fxr)),
        residual=r_max,
        model="two_track",
    )
    return ss, x
