"""State predictor for actuator-latency compensation (paper §III "Predictor for Actuator
Latency Compensation", Fig. "predictor structure"; DESIGN.md "Controller", Predictor).

The controller runs at 100 Hz on measurements that are "now", but every command it issues
acts only after the actuator dead times (steering ~70 ms, engine ~200 ms) and the actuator
dynamics. The predictor forecasts the vehicle state over a horizon (default 170 ms, the paper's; the
mission's controller uses 200 ms, mission/config.py) by
integrating a two-track model with the commands that will be in force over it, all of which
(up to the dead time) have already been issued and sit in the command history. The drift
controller then uses the predicted state in place of the measured one.

State and input
---------------
    X = [r, beta, V, omega, x, y, psi, delta, tau]          (indices P_R .. P_TAU, N_P = 9)
    U = [delta_cmd, tau_cmd]

The integrator carries three internal states on top of X (indices P_DELTA_DOT, P_AX, P_AY,
N_PI = 12): the steering PT2's rate state delta_dot, and the first-order-lagged body
accelerations a_x, a_y that drive the load transfer, exactly as in the plant
(vehicle/two_track.py: d a_lag/dt = (a - a_lag)/T_lt, T_lt = chassis.load_transfer_time_constant_s
= 60 ms, h/T_lt = 0.17 so RK2 is well inside its stability region). They start from the
measured a_x, a_y (INS body-frame specific force). Carrying the lag as states keeps f_dyn an
ODE (the alternative "a from the previous derivative evaluation" makes the RK2 result depend on
the evaluation order) and matches the plant's load response. The initial delta_dot comes from
a one-step steering-model observer: the previous call's measured delta and estimated rate,
advanced over the last 10 ms with the command that was in force then (steering is decoupled
from the chassis, so this is the plant's own rate up to model error); 0 after reset.

f_dyn (derived from the body-frame Newton–Euler equations)
-----------------------------------------------------------
Wheel-centre velocities from `two_track.wheel_kinematics` at vx = V cos(beta), vy = V sin(beta);
tyre slips at their steady-state values (no relaxation lengths: the plant's sigma/|v| time
constants are ~10-30 ms, too stiff for 10 ms steps) with the plant's low-speed floor
den = max(|v_x,wheel|, VXLOW) (tyre array `T_VXLOW`) and the plant's slip bounds:

    front (free rolling, drift mode decouples the front axle):  kappa = 0 in the tyre call,
        F_x,i = -c_rr F_z,i tanh(v_x,i/(R eps)): the force that balances the wheel's rolling
        resistance torque, i.e. the quasi-static limit of the plant's front-wheel ODE (the
        paper has F_x,f = 0; c_rr = 0.01 makes it ~60 N a wheel, but without it the predictor's
        drift equilibrium sits ~0.3 % off the plant's in r, see tests/test_predictor.py)
    rear (locked axle, one omega):  kappa_i = (R omega - v_x,i)/den_i,  v_x,RL/RR = vx -/+ r t_r/2
    tan(alpha_i) = -v_y,i/den_i;  (F_x,i, F_y,i) = mf_fx_fy(tp, F_z,i, kappa_i, alpha_i, 0, mu)
    F_z from `load_transfer.wheel_loads(cp, a_x,lag, a_y,lag)`.

Body forces (front wheel i: F_x,i^body = F_x,i cos(delta) - F_y,i sin(delta),
F_y,i^body = F_x,i sin(delta) + F_y,i cos(delta); rear wheels unsteered):
F_x = sum F_x,i^body - D V v_x,  F_y = sum F_y,i^body - D V v_y  (D = 0.5 rho c_d A, drag
along the velocity as in the plant), yaw moment M_z = sum_i (p_x,i F_y,i^body - p_y,i F_x,i^body)
with the wheel positions of `wheel_kinematics`. With v_x' = F_x/m + r v_y, v_y' = F_y/m - r v_x
and, to compare with the paper, F_x,f = 0 (F_yf = F_y,FL + F_y,FR; F_yr, F_xr the rear sums):

    V'    = cos(beta) F_x/m + sin(beta) F_y/m
          = (-F_yf sin(delta - beta) + F_yr sin(beta) + F_xr cos(beta) - D V^2)/m      (Vdot)
    beta' = (cos(beta) F_y - sin(beta) F_x)/(m V) - r
          = (F_yf cos(delta - beta) + F_yr cos(beta) - F_xr sin(beta))/(m V) - r       (betadot)
    r'    = M_z/I_z = (a F_yf cos(delta) - b F_yr + t_f/2 sin(delta)(F_y,FL - F_y,FR)
                       + t_r/2 (F_x,RR - F_x,RL))/I_z                                  (rdot)

i.e. exactly the paper's equations plus the plant's aerodynamic drag (no beta component: it
acts along the velocity). The code evaluates the general sums, so the small front rolling-
resistance force enters them too. V in the 1/(m V) of beta' is floored at VXLOW.
    omega' = (eta G tau - R (F_x,RL + F_x,RR) - c_rr R (F_z,RL + F_z,RR) tanh(omega/2))/I_r
(the paper's wheel-speed balance plus the plant's small rear rolling-resistance torque, so the
plant's drift equilibrium is also the predictor's), x' = V cos(psi + beta),
y' = V sin(psi + beta), psi' = r, (delta', delta_dot') = steer_deriv(sp, ...) with the steering
packed for the 10 ms step (`pack_steering(vp, dt)`), tau' = engine_deriv(ep, tau, tau_cmd, G omega),
a_lag' = (a - a_lag)/T_lt.
Not modelled (differences to the plant): slip relaxation, front-wheel spin dynamics (only
their quasi-static rolling resistance is kept), brakes (the brake velocity controller is a
disturbance, as in the paper), the friction map (one mu for all wheels).

Integration: Heun's method (explicit trapezoidal RK2): k1 = f(x), k2 = f(x + h k1),
x+ = x + h/2 (k1 + k2), h = dt = 10 ms, commands held over each step.

Adaptive step (`Predictor(adaptive_step=True)`, the drift controller's default,
`controller.predictor_step`): where the model allows it, one step spans SPAN = 4 samples (40 ms).
Over a span the actuators are integrated on their own, sample by sample, with the command in force
over each (`span_step`): the steering is decoupled from the chassis, so its Heun steps are the
fixed step's, bit for bit; the engine's only coupling is its power limit through the engine speed,
taken at the wheel speed's first-stage estimate (w0 + t omega'(x0)). The chassis (r, beta, V, omega,
the pose and the lagged accelerations) takes one Heun step over the span with the actuator states
at its ends, k1 = f(x, u_j), k2 = f(x + s h k1 with the actuators' end values), x+ = x + s h (k1 +
k2) / 2; the chassis rows between the span's ends are interpolated, the actuators' are their own.
What limits the span is the rear axle's speed: through a gripping tyre's slip stiffness, -d
omega'/d omega = R^2 dF_x/dkappa / (I_r |v_x|) (`wheel_stiffness`, one more rear-axle
evaluation, checked at the horizon's start and at its middle) reaches 140-150 /s in the drift's
entry from grip (500-1800 /s rolling slowly in grip); once the axle spins past its force peak (the
drift) it is 5-75 /s, a median 7 /s on the figure-eight. Every other mode of the chassis is slower:
the load transfer's 1/T_lt = 17 /s (s h / T_lt = 0.67 at four samples). So the span is four
samples where SPAN h x the stiffness <= STIFF_LIMIT = 1.6 (Heun's method is stable on the negative
real axis to 2; its factor 1 + z + z^2 / 2 at z = -1.6 is 0.68: damped, not oscillating in sign),
else two; and where even two are beyond that (the gripping axle), the wheel speed is advanced by
ROS2 (Verwer et al. 1999, gamma = 1 + 1/sqrt 2), a W-method whose W matrix has the wheel speed's
row only: d omega'/d omega = -stiffness and, through the slip kappa = (R omega - v_x)/v_x,
d omega'/d V = stiffness omega cos(beta) / v_x and d omega'/d beta = -stiffness omega V sin(beta)
/ v_x. ROS2 is second order for any W matrix, L-stable for the mode it holds, and on the rows that
W leaves zero it is Heun's method itself, so only the wheel speed's update differs. Without the
coupling terms the gripping axle lagged the car: 15 % of the speed gained over the horizon lost at
10 m/s (tests/test_predictor.py). A model whose actuators are too fast for 2 h (the latency sweep's
ideal ones: the engine's T = 10 ms, 100 /s; `actuator_stiffness`) keeps the fixed step everywhere.

Measured on the figure-eight's recorded drift against the fixed step (same inputs, open loop; p99
over the drift modes): yaw rate within 0.0071 rad/s, sideslip within 0.0011 rad, speed within
0.013 m/s and the wheel speed within 0.56 rad/s, the steering and the engine torque the fixed
step's; for 10 evaluations of the model and two of its rear axle in the drift (20 in the entry's
gripping spans) instead of 40. The spans of two samples this replaced (Heun over the actuators
too) were within 0.0023 rad/s, 0.0003 rad and 0.08 rad/s at 20 evaluations. The model's own error
over the horizon is 6-20x the span's on yaw rate and sideslip (0.045 rad/s, 0.023 rad:
LatencyScheduleGains in drift.py).

Command history and dead times
------------------------------
`push_command(delta_cmd, tau_cmd)` after each controller step stores the command in a delay
line (vehicle/actuators.py `delay_bank_init` / `delay_push_pop` / `delay_peek`). With
N_delta = delay_steps(steering.dead_time_s, dt) + delay_steps(extra_latency_s, dt) (likewise
N_tau), the command in force over prediction step j ([t_i + j h, t_i + (j+1) h)) is the one
issued at t_i + j h - N h, i.e. `delay_peek(line, N - 1 - j)` (k = 0 is the newest, issued at
t_i - h) while N - 1 - j >= 0; beyond that the command has not been computed yet and the
newest one is held (k = 0). So a command pushed just before `predict()` first moves delta_P
at horizon sample N_delta (time t_i + N_delta h), and the command pushed N steps ago acts
from the first step.

omega pre-predictor
-------------------
The rear wheel speed arrives N_omega = delay_steps(omega_delay_s, dt) steps late. Each
`predict()` stores the present (r, beta, V, delta, a_x, a_y, tau_actual) in a ring buffer; the
pre-predictor integrates omega' (same tyre forces, loads from the stored measured a_x, a_y)
from omega_meas at t_i - N_omega h to t_i over the stored states with Heun's method (state k
and k+1 both stored): omega_present = omega_meas + sum_k h (omega'_k + omega'_k+1)/2. Until N_omega
states are stored after a reset the oldest stored one stands in for the missing ones. A stored state
is passed by ~2 N_omega evaluations over N_omega + 1 calls, each at another wheel speed: what the
wheel speed does not change there (the rear loads, the wheels' speeds over the ground, their slip
angles and their tyres' coefficients, tire.fx_fy_coeffs) is computed once per state and friction
(`_rear_row`, kept in the state's history row), each evaluation then only the wheel's slip and its
F_x (`_omega_dot_row`: omega_dot's value to the last bit).

Prediction-error correction (off by default)
--------------------------------------------
With correction_gain g > 0 (the drift controller's DriftGains.prediction_correction, 0.7,
scheduled on the synthetic dead time its model knows of, controller/drift.py
LatencyScheduleGains): each call stores its
prediction X_P for t_i + n h; n calls later the present state (row 0) minus that prediction is
the model's error over one horizon, low-passed over correction_s into c, and the prediction
returned is X_P + g c on r, beta, V, omega (the pose and the actuator states are not moved). This
is the filtered Smith predictor's output correction: a steady model mismatch (the worst-case
plant's friction, stiffness, mass) no longer accumulates over a long horizon into a steady
offset of what the controller regulates. `horizon` keeps the raw prediction.

Semantics
---------
* horizon_s = 0: X_P is the present state: the measured one with omega = omega_present
  (= omega_meas exactly when omega_delay_s = 0).
* enabled = False: X_P is the raw measured state (omega = omega_meas, no pre-predictor): the
  paper's baseline (Goh, adapted) controls on measurements. History is still recorded so the
  predictor can be switched on mid-run; `omega_present` then equals omega_meas and every row
  of `horizon` is the measured state.

Hot path: `predict_core` (numba, cache=True) over preallocated arrays; allocates nothing.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from driftgate.vehicle import actuators as act
from driftgate.vehicle.load_transfer import wheel_loads
from driftgate.vehicle.params import (
    C_DRAG,
    C_ETA,
    C_GEAR,
    C_IW_R,
    C_IZ,
    C_MASS,
    C_ROLL_RES,
    C_RW,
    C_TAU_LT,
    VehicleParams,
    pack_chassis,
)
from driftgate.vehicle.tire import (
    N_FKC,
    T_VXLOW,
    fx_at,
    fx_fy_coeffs,
    load_tire,
    mf_fx_fy,
    mf_fy_free_rolling,
    rolling_resistance,
)
from driftgate.vehicle.two_track import (
    BRAKE_OMEGA_EPS,
    KAPPA_BOUND,
    TAN_ALPHA_BOUND,
    wheel_kinematics,
)

__all__ = [
    "P_R", "P_BETA", "P_V", "P_OMEGA", "P_X", "P_Y", "P_PSI", "P_DELTA", "P_TAU", "N_P",
    "P_DELTA_DOT", "P_AX", "P_AY", "N_PI",
    "F_FZ0", "F_FX0", "F_FY0", "F_KAPPA0", "F_ALPHA0", "F_AX", "F_AY", "N_F",
    "Predictor", "f_dyn", "heun_finish", "predict_core", "omega_dot", "wheel_stiffness",
    "actuator_stiffness", "STIFF_LIMIT",
]

# --- predicted state X ----------------------------------------------------------------
P_R = 0  # yaw rate [rad/s]
P_BETA = 1  # body sideslip [rad]
P_V = 2  # speed [m/s]
P_OMEGA = 3  # rear axle (wheel) speed [rad/s]
P_X = 4  # track-frame position [m]
P_Y = 5
P_PSI = 6  # yaw [rad]
P_DELTA = 7  # road-wheel angle [rad]
P_TAU = 8  # engine torque [Nm]
N_P = 9
# the states the prediction-error correction moves (Predictor(correction_gain=...)): the dynamic ones
# P_R .. P_OMEGA, not the pose (correcting x, y, psi as well moved nothing in the drift, and the
# return's stop at the path's end became less repeatable) nor the actuator states
N_CORRECTED = 4
# --- internal integration states ------------------------------------------------------
P_DELTA_DOT = 9  # steering PT2 rate state [rad/s]
P_AX = 10  # lagged body accelerations for the load transfer [m/s^2]
P_AY = 11
N_PI = 12

# --- force outputs of f_dyn (wheel order FL, FR, RL, RR) ------------------------------
F_FZ0 = 0
F_FX0 = 4  # wheel-frame longitudinal forces
F_FY0 = 8  # wheel-frame lateral forces
F_KAPPA0 = 12
F_ALPHA0 = 16
F_AX = 20  # body accelerations (unlagged) F/m
F_AY = 21
N_F = 22

# --- the measurement vector predict_core stores in its buffer from its arguments -----------
M_R, M_BETA, M_V, M_OMEGA, M_X, M_Y, M_PSI, M_DELTA, M_TAU, M_AX, M_AY = range(11)
N_M = 11

# the adaptive step: two samples (2 h) per Heun step where 2 h x the wheel-speed mode's stiffness
# (`wheel_stiffness`) is at most this; Heun's method is stable on the negative real axis to 2 (the
# factor 1 + z + z^2 / 2 at z = -1.6 is 0.68: damped, not oscillating in sign)
STIFF_LIMIT = 1.6
# the adaptive step's widest span [samples] (module docstring, "Adaptive step")
SPAN = 4
# ROS2's gamma (Verwer, Spee, Blom, Hundsdorfer 1999), 1 + 1/sqrt(2): the rear axle speed's
# L-stable update where a span is beyond Heun's stability on it
ROS2_GAMMA = 1.0 + 1.0 / math.sqrt(2.0)

# --- pre-predictor history row ------------------------------------------------------------
H_R, H_BETA, H_V, H_DELTA, H_AX, H_AY, H_TAU = range(7)
# then the rear axle at that state, computed once for every pre-prediction that passes it
# (`_rear_row`): what omega_dot keeps when only the wheel speed changes (the rear loads, the rear
# wheels' speeds over the ground and their tyres' tire.fx_fy_coeffs) at the friction H_MU (nan: not
# computed since the row was stored)
H_MU = 7
H_FZ_RL = 8
H_FZ_RR = 9
H_W0 = 10  # rear left wheel, then rear right: N_HW values each
HW_VX = 0  # its centre's longitudinal speed
HW_DEN = 1  # its slip's denominator
HW_TC = 2  # its tyre's coefficients at its load and slip angle
N_HW = HW_TC + N_FKC
N_H = H_W0 + 2 * N_HW

# --- integer meta: ring head, stored count, steering-observer valid flag -------------------
I_HEAD = 0
I_COUNT = 1
I_OBS_VALID = 2
I_NFEV = 3  # f_dyn evaluations of the last prediction's horizon
I_CMETA = 4  # predictions stored since the reset (the prediction-error correction)
N_I = 5
# steering observer floats: previous measured delta, its estimated rate
O_DELTA = 0
O_DELTA_DOT = 1
N_O = 2

# --- predict_core's fixed-size float arrays, one buffer (one argument instead of eight: numba
# unboxes every array argument on each call): the measurement, the steering observer, the
# integrator's state and stages, f_dyn's force outputs, the correction's filtered error
B_MEAS = 0
B_OBS = B_MEAS + N_M
B_XI = B_OBS + N_O
B_K1 = B_XI + N_PI
B_K2 = B_K1 + N_PI
B_XT = B_K2 + N_PI
B_F = B_XT + N_PI
B_CORR = B_F + N_F
N_B = B_CORR + N_P


@njit(cache=True)
def _clip(v, lo, hi):
    if v < lo:
        return lo
    if v > hi:
        return hi
    return v


@njit(cache=True, inline="always")
def _wheel_slip_frame(cp, tp, i, vx, vy, r, cd, sd):
    """(the wheel-frame v_x of wheel i, its slips' denominator, its slip angle) at the body velocity
    (vx, vy), yaw rate r and the steering's (cd, sd): the steady-state slips' kinematics."""
    _, _, vxw, vyw = wheel_kinematics(cp, i, vx, vy, r, cd, sd)
    den = max(abs(vxw), tp[T_VXLOW])
    return vxw, den, math.atan(_clip(-vyw / den, -TAN_ALPHA_BOUND, TAN_ALPHA_BOUND))


@njit(cache=True, inline="always")
def _rear_kappa(rw, omega, vxw, den):
    """A rear wheel's longitudinal slip at the axle speed omega (the slips' bound applied)."""
    return _clip((rw * omega - vxw) / den, -KAPPA_BOUND, KAPPA_BOUND)


@njit(cache=True)
def _tyre_forces(cp, tp, r, vx, vy, omega, cd, sd, ax, ay, mu, f, first):
    """Steady-state-slip tyre forces of the four wheels into f (F_* layout, loads too) at the body
    velocity (vx, vy) = V (cos beta, sin beta) and the steering's (cd, sd) = (cos delta, sin delta),
    which the caller has computed for its own sums; `first` = 2: the rear wheels only (and all four
    loads), what the wheel's ODE needs (cd, sd are then not used: the rear wheels are not steered)."""
    rw = cp[C_RW]
    wheel_loads(cp, ax, ay, f[F_FZ0:F_FZ0 + 4])
    for i in range(first, 4):
        vxw, den, alpha = _wheel_slip_frame(cp, tp, i, vx, vy, r, cd, sd)
        kap = 0.0 if i < 2 else _rear_kappa(rw, omega, vxw, den)
        if i < 2:
            # free rolling front wheel (kappa = 0): the tyre only balances the wheel's rolling
            # resistance torque, F_x = -c_rr F_z (quasi-static limit of the plant's wheel ODE);
            # its combined-slip Fy is mf_fx_fy's at kappa = 0 (bit for bit), without the Fx that
            # is not used and the combined-slip terms that kappa = 0 makes constants
            fyw = mf_fy_free_rolling(tp, f[F_FZ0 + i], alpha, 0.0, mu)
            fxw = -cp[C_ROLL_RES] * f[F_FZ0 + i] * math.tanh(vxw / (rw * BRAKE_OMEGA_EPS))
        else:
            fxw, fyw = mf_fx_fy(tp, f[F_FZ0 + i], kap, alpha, 0.0, mu)
        f[F_FX0 + i] = fxw
        f[F_FY0 + i] = fyw
        f[F_KAPPA0 + i] = kap
        f[F_ALPHA0 + i] = alpha


@njit(cache=True)
def _omega_dot_from_forces(cp, omega, tau, f):
    rw = cp[C_RW]
    roll = cp[C_ROLL_RES] * rw * (f[F_FZ0 + 2] + f[F_FZ0 + 3]) * math.tanh(omega / BRAKE_OMEGA_EPS)
    return (cp[C_ETA] * cp[C_GEAR] * tau - rw * (f[F_FX0 + 2] + f[F_FX0 + 3]) - roll) / cp[C_IW_R]


@njit(cache=True)
def omega_dot(cp, tp, r, beta, V, omega, delta, ax, ay, tau, mu, f):
    """Rear-axle acceleration [rad/s^2] at a state (loads from a_x, a_y); f is scratch (N_F):
    the loads and the rear wheels' entries are written, the front wheels' are not (delta, the
    steering, moves only the front wheels: it does not enter)."""
    _tyre_forces(cp, tp, r, V * math.cos(beta), V * math.sin(beta), omega, 1.0, 0.0, ax, ay, mu, f, 2)
    return _omega_dot_from_forces(cp, omega, tau, f)


@njit(cache=True)
def f_dyn(x, delta_cmd, tau_cmd, mu, cp, tp, sp, ep, dx, f):
    """dX/dt of the predictor model (internal state of N_PI entries) for held commands.

    Writes dx (N_PI) and the wheel loads/forces/slips and body accelerations into f (N_F).
    """
    m = cp[C_MASS]
    vlow = tp[T_VXLOW]
    r = x[P_R]
    beta = x[P_BETA]
    V = x[P_V]
    omega = x[P_OMEGA]
    psi = x[P_PSI]
    delta = x[P_DELTA]
    cd = math.cos(delta)
    sd = math.sin(delta)
    cb = math.cos(beta)
    sb = math.sin(beta)
    vx = V * cb
    vy = V * sb
    _tyre_forces(cp, tp, r, vx, vy, omega, cd, sd, x[P_AX], x[P_AY], mu, f, 0)

    # body-frame Newton–Euler sums (as the plant: wheel_kinematics positions)
    fx_body = 0.0
    fy_body = 0.0
    mz = 0.0
    for i in range(4):
        px, py, _, _ = wheel_kinematics(cp, i, vx, vy, r, cd, sd)
        fxw = f[F_FX0 + i]
        fyw = f[F_FY0 + i]
        if i < 2:
            fxb = fxw * cd - fyw * sd
            fyb = fxw * sd + fyw * cd
        else:
            fxb = fxw
            fyb = fyw
        fx_body += fxb
        fy_body += fyb
        mz += px * fyb - py * fxb
    drag = cp[C_DRAG] * abs(V)
    fx_body -= drag * vx
    fy_body -= drag * vy
    ax = fx_body / m
    ay = fy_body / m
    f[F_AX] = ax
    f[F_AY] = ay

    v_eff = max(V, vlow)
    dx[P_R] = mz / cp[C_IZ]
    dx[P_BETA] = (cb * ay - sb * ax) / v_eff - r
    dx[P_V] = cb * ax + sb * ay
    dx[P_OMEGA] = _omega_dot_from_forces(cp, omega, x[P_TAU], f)
    course = psi + beta
    dx[P_X] = V * math.cos(course)
    dx[P_Y] = V * math.sin(course)
    dx[P_PSI] = r
    d_delta, d_delta_dot = act.steer_deriv(sp, delta, x[P_DELTA_DOT], delta_cmd)
    dx[P_DELTA] = d_delta
    dx[P_DELTA_DOT] = d_delta_dot
    dx[P_TAU] = act.engine_deriv(ep, x[P_TAU], tau_cmd, cp[C_GEAR] * omega)
    dx[P_AX] = (ax - x[P_AX]) / cp[C_TAU_LT]
    dx[P_AY] = (ay - x[P_AY]) / cp[C_TAU_LT]


@njit(cache=True)
def heun_finish(x, delta_cmd, tau_cmd, mu, h, cp, tp, sp, ep, k1, k2, xt, f):
    """A Heun (explicit trapezoidal RK2) step of size h in place on x with its first stage
    k1 = f_dyn(x) already evaluated (the caller reads it first: the adaptive step's stiffness
    check): the second stage, with the commands given, and the update."""
    n = x.shape[0]
    for i in range(n):
        xt[i] = x[i] + h * k1[i]
    f_dyn(xt, delta_cmd, tau_cmd, mu, cp, tp, sp, ep, k2, f)
    for i in range(n):
        x[i] += 0.5 * h * (k1[i] + k2[i])


@njit(cache=True)
def _hist_row(hist, meta, k_back):
    """Ring row index of the state stored k_back calls ago (0 = newest), oldest if not yet stored."""
    cap = hist.shape[0]
    count = meta[I_COUNT]
    if k_back > count - 1:
        k_back = count - 1
    j = meta[I_HEAD] - 1 - k_back
    if j < 0:
        j += cap
    return j


@njit(cache=True)
def _rear_row(cp, tp, row, mu, f):
    """The rear axle at a history row's state into the row (H_MU .. N_H) for friction mu: omega_dot's
    loads, wheel kinematics and slip angles at that state (f: scratch)."""
    V = row[H_V]
    beta = row[H_BETA]
    vx = V * math.cos(beta)
    vy = V * math.sin(beta)
    wheel_loads(cp, row[H_AX], row[H_AY], f[F_FZ0:F_FZ0 + 4])
    for i in range(2, 4):
        vxw, den, alpha = _wheel_slip_frame(cp, tp, i, vx, vy, row[H_R], 1.0, 0.0)
        o = H_W0 + (i - 2) * N_HW
        row[o + HW_VX] = vxw
        row[o + HW_DEN] = den
        fx_fy_coeffs(tp, f[F_FZ0 + i], alpha, 0.0, mu, row, o + HW_TC)
    row[H_FZ_RL] = f[F_FZ0 + 2]
    row[H_FZ_RR] = f[F_FZ0 + 3]
    row[H_MU] = mu


@njit(cache=True)
def _omega_dot_row(cp, tp, row, omega, f):
    """`omega_dot` at a history row's state (its `_rear_row`) and wheel speed omega, bit for bit."""
    rw = cp[C_RW]
    for i in range(2, 4):
        o = H_W0 + (i - 2) * N_HW
        f[F_FX0 + i] = fx_at(tp, row, o + HW_TC, _rear_kappa(rw, omega, row[o + HW_VX], row[o + HW_DEN]))
    f[F_FZ0 + 2] = row[H_FZ_RL]
    f[F_FZ0 + 3] = row[H_FZ_RR]
    return _omega_dot_from_forces(cp, omega, row[H_TAU], f)


@njit(cache=True)
def _omega_prepredict(hist, meta, n_omega, omega_meas, mu, h, cp, tp, f):
    omega = omega_meas
    for s in range(n_omega, 0, -1):  # from k = n_omega calls ago up to the present
        a = hist[_hist_row(hist, meta, s)]
        b = hist[_hist_row(hist, meta, s - 1)]
        if not a[H_MU] == mu:
            _rear_row(cp, tp, a, mu, f)
        if not b[H_MU] == mu:
            _rear_row(cp, tp, b, mu, f)
        w1 = _omega_dot_row(cp, tp, a, omega, f)
        w2 = _omega_dot_row(cp, tp, b, omega + h * w1, f)
        omega += 0.5 * h * (w1 + w2)
    return omega


@njit(cache=True)
def _correct(horizon, n, past, corr, cmeta, corr_a, corr_gain, corr_scale, out):
    """The prediction-error correction (module docstring) on the prediction out = horizon[n]: the
    prediction stored n calls ago for now against the present state (row 0), low-passed into corr,
    added times corr_gain x corr_scale (the caller's share this step) on the dynamic states r, beta,
    V, omega (P_R .. P_OMEGA; the pose and the actuator states are not moved); this call's raw
    prediction stored (the error is filtered whenever corr_gain != 0)."""
    if corr_gain == 0.0 or n <= 0:
        return
    k = cmeta[0] % n  # the slot of the prediction made n steps ago (for now)
    if cmeta[0] >= n:
        for i in range(N_CORRECTED):
            corr[i] += corr_a * ((horizon[0, i] - past[k, i]) - corr[i])
    for i in range(N_CORRECTED):
        past[k, i] = out[i]
    cmeta[0] += 1
    for i in range(N_CORRECTED):
        out[i] += corr_gain * corr_scale * corr[i]


@njit(cache=True)
def _command_at(cmd_bank, n_delta, n_tau, j):
    """(delta_cmd, tau_cmd) in force over horizon sample j (module docstring: the command issued
    N - j steps before now while there is one, then the newest)."""
    kd = n_delta - 1 - j
    kt = n_tau - 1 - j
    return act.delay_peek(cmd_bank[0], kd if kd > 0 else 0), act.delay_peek(cmd_bank[1], kt if kt > 0 else 0)


@njit(cache=True)
def wheel_stiffness(cp, tp, x, dx, mu, f):
    """-d omega' / d omega [1/s] at state x (dx = f_dyn(x), f scratch): how stiff the rear axle's
    speed is through its tyres' longitudinal slip stiffness (R^2 dF_x/dkappa / (I_r |v_x|) for a
    gripping tyre, near 0 or below once the axle spins past its force peak). A one-sided
    difference over 0.1 % of omega (at least 1e-3 rad/s), the loads and the other states held."""
    w = x[P_OMEGA]
    eps = 1e-3 * max(abs(w), 1.0)
    w2 = omega_dot(cp, tp, x[P_R], x[P_BETA], x[P_V], w + eps, x[P_DELTA], x[P_AX], x[P_AY], x[P_TAU], mu, f)
    return -(w2 - dx[P_OMEGA]) / eps


def actuator_stiffness(cp: np.ndarray, sp: np.ndarray, ep: np.ndarray) -> float:
    """The fastest of the model's modes besides the wheel speed's [1/s]: the steering PT2's
    natural frequency, its rate state's 2 zeta omega_n + k_aw while the rate limit binds and 1 /
    t_stop at the lock (the numerical anti-windup and end stop, `actuators._pt2_limited`), the
    engine's 1 / T and the load transfer's 1 / T_lt."""
    wn, zeta = sp[act.S_WN], sp[act.S_ZETA]
    return float(max(wn, 2.0 * zeta * wn + sp[act.S_AW], 1.0 / sp[act.S_STOP_T], 1.0 / ep[act.E_T],
                     1.0 / cp[C_TAU_LT]))


@njit(cache=True)
def _steer_heun(sp, d, v, u, h):
    """The steering model's Heun step of h from (delta, delta_dot) = (d, v) under the command u:
    f_dyn's steering rows in a fixed step, to the last bit (the steering is decoupled)."""
    a1, b1 = act.steer_deriv(sp, d, v, u)
    a2, b2 = act.steer_deriv(sp, d + h * a1, v + h * b1, u)
    return d + 0.5 * h * (a1 + a2), v + 0.5 * h * (b1 + b2)


@njit(cache=True)
def span_step(xi, j, s, mu, h, cmd_bank, n_delta, n_tau, cp, tp, sp, ep, k1, k2, xt, f, horizon, lam):
    """One step of the chassis over s samples (s h) from horizon sample j, k1 = f_dyn(xi) already
    evaluated, the actuators (steering, engine) integrated on their own at every sample (module
    docstring, "Adaptive step"): Heun's method, and for lam > 0 (the rear axle speed's stiffness,
    beyond Heun's stability over the span) ROS2 on the wheel speed. Writes horizon rows j+1 .. j+s
    and xi; two f_dyn evaluations in all (k1 the caller's)."""
    d = xi[P_DELTA]
    v = xi[P_DELTA_DOT]
    tq = xi[P_TAU]
    w0 = xi[P_OMEGA]
    wd = k1[P_OMEGA]
    gear = cp[C_GEAR]
    u_d = 0.0
    u_t = 0.0
    for m in range(s):
        u_d, u_t = _command_at(cmd_bank, n_delta, n_tau, j + m)
        d, v = _steer_heun(sp, d, v, u_d, h)
        # the engine speed's limit (power) at the wheel speed's first-stage estimate over the span
        e1 = act.engine_deriv(ep, tq, u_t, gear * (w0 + m * h * wd))
        e2 = act.engine_deriv(ep, tq + h * e1, u_t, gear * (w0 + (m + 1) * h * wd))
        tq += 0.5 * h * (e1 + e2)
        horizon[j + m + 1, P_DELTA] = d
        horizon[j + m + 1, P_TAU] = tq
    H = s * h
    n = xi.shape[0]
    # ROS2 on the wheel speed (lam > 0): its row of the W matrix, d omega'/d omega = -lam and, through
    # the slip kappa = (R omega - v_x)/v_x, d omega'/d v_x = lam omega / v_x with v_x = V cos(beta)
    c = 1.0
    jv = 0.0
    jb = 0.0
    if lam > 0.0:
        c = 1.0 / (1.0 + ROS2_GAMMA * H * lam)
        V = xi[P_V]
        cb = math.cos(xi[P_BETA])
        vx = max(V * cb, tp[T_VXLOW])
        g = ROS2_GAMMA * H * lam * xi[P_OMEGA] / vx
        jv = g * cb
        jb = -g * V * math.sin(xi[P_BETA])
    k1w = c * (k1[P_OMEGA] + jv * k1[P_V] + jb * k1[P_BETA])
    for i in range(n):
        xt[i] = xi[i] + H * k1[i]
    xt[P_OMEGA] = xi[P_OMEGA] + H * k1w
    xt[P_DELTA] = d
    xt[P_DELTA_DOT] = v
    xt[P_TAU] = tq
    f_dyn(xt, u_d, u_t, mu, cp, tp, sp, ep, k2, f)
    k2w = c * (k2[P_OMEGA] - 2.0 * k1w + jv * (k2[P_V] - 2.0 * k1[P_V]) + jb * (k2[P_BETA] - 2.0 * k1[P_BETA]))
    w_next = xi[P_OMEGA] + 1.5 * H * k1w + 0.5 * H * k2w
    for i in range(n):
        xi[i] += 0.5 * H * (k1[i] + k2[i])
    xi[P_OMEGA] = w_next
    xi[P_DELTA] = d
    xi[P_DELTA_DOT] = v
    xi[P_TAU] = tq
    for m in range(1, s):  # the chassis between the span's ends: interpolated
        w = m / s
        for i in range(N_P):
            if i != P_DELTA and i != P_TAU:
                horizon[j + m, i] = (1.0 - w) * horizon[j, i] + w * xi[i]
    for i in range(N_P):
        horizon[j + s, i] = xi[i]


@njit(cache=True)
def predict_core(buf, meta, mu, enabled, n_steps, n_delta, n_tau, n_omega, h,
                 cmd_bank, hist, cp, tp, sp, ep, horizon, past, corr_a, corr_gain, corr_scale, out,
                 stiff_limit, r, beta, V, omega_meas, x, y, psi, delta, tau, ax, ay):
    """One predictor call from the measurements r .. ay (`Predictor.predict`'s; scalar arguments:
    numba unboxes a float in a fraction of what a NumPy item assignment from Python costs), which
    it stores as the M_* vector at B_MEAS of buf (N_B, B_*: the call's state and scratch). Writes
    horizon (n_steps+1, N_P), the prediction returned to the controller into out (N_P: the
    horizon's last row, with the prediction-error correction when corr_gain != 0; `_correct`) and
    returns omega_present;
    stiff_limit > 0: the adaptive step (module docstring), the f_dyn evaluations in meta[I_NFEV].
    Allocation-free."""
    meas = buf[B_MEAS:B_MEAS + N_M]
    meas[M_R] = r
    meas[M_BETA] = beta
    meas[M_V] = V
    meas[M_OMEGA] = omega_meas
    meas[M_X] = x
    meas[M_Y] = y
    meas[M_PSI] = psi
    meas[M_DELTA] = delta
    meas[M_TAU] = tau
    meas[M_AX] = ax
    meas[M_AY] = ay
    obs = buf[B_OBS:B_OBS + N_O]
    xi = buf[B_XI:B_XI + N_PI]
    k1 = buf[B_K1:B_K1 + N_PI]
    k2 = buf[B_K2:B_K2 + N_PI]
    xt = buf[B_XT:B_XT + N_PI]
    f = buf[B_F:B_F + N_F]
    corr = buf[B_CORR:B_CORR + N_P]
    # 1) record the present state for the omega pre-predictor
    cap = hist.shape[0]
    head = meta[I_HEAD]
    hist[head, H_R] = meas[M_R]
    hist[head, H_BETA] = meas[M_BETA]
    hist[head, H_V] = meas[M_V]
    hist[head, H_DELTA] = meas[M_DELTA]
    hist[head, H_AX] = meas[M_AX]
    hist[head, H_AY] = meas[M_AY]
    hist[head, H_TAU] = meas[M_TAU]
    hist[head, H_MU] = math.nan  # its rear axle not computed yet (_rear_row)
    head += 1
    if head == cap:
        head = 0
    meta[I_HEAD] = head
    if meta[I_COUNT] < cap:
        meta[I_COUNT] += 1

    # 2) steering-rate observer: previous measured delta advanced over the last step with the
    #    command that was in force then (issued n_delta + 1 pushes ago -> peek k = n_delta)
    delta_dot0 = 0.0
    if meta[I_OBS_VALID] != 0:
        u_prev = act.delay_peek(cmd_bank[0], n_delta)
        d0 = obs[O_DELTA]
        v0 = obs[O_DELTA_DOT]
        _, delta_dot0 = _steer_heun(sp, d0, v0, u_prev, h)
    obs[O_DELTA] = meas[M_DELTA]
    obs[O_DELTA_DOT] = delta_dot0
    meta[I_OBS_VALID] = 1

    meta[I_NFEV] = 0
    if not enabled:
        for i in range(N_P):
            horizon[0, i] = meas[i]
            out[i] = meas[i]
        return meas[M_OMEGA]

    # 3) omega pre-predictor
    omega_present = _omega_prepredict(hist, meta, n_omega, meas[M_OMEGA], mu, h, cp, tp, f)

    # 4) main prediction
    for i in range(N_P):
        xi[i] = meas[i]
    xi[P_OMEGA] = omega_present
    xi[P_DELTA_DOT] = delta_dot0
    xi[P_AX] = meas[M_AX]
    xi[P_AY] = meas[M_AY]
    for i in range(N_P):
        horizon[0, i] = xi[i]
    nfev = 0
    j = 0
    check = 0  # the horizon sample at which the wheel-speed mode's stiffness is (next) checked
    lam = 0.0  # the rear axle speed's stiffness (wheel_stiffness), checked at the start and the middle
    while j < n_steps:
        u_d, u_t = _command_at(cmd_bank, n_delta, n_tau, j)
        f_dyn(xi, u_d, u_t, mu, cp, tp, sp, ep, k1, f)
        if stiff_limit > 0.0:
            if j >= check:
                lam = wheel_stiffness(cp, tp, xi, k1, mu, f)
                check = j + n_steps // 2 if j == 0 else n_steps
            # the span: SPAN samples where Heun's method is stable on the wheel speed's mode, else
            # two; beyond Heun's stability at two, the wheel speed by ROS2 (L-stable)
            s = SPAN if SPAN * h * lam <= stiff_limit else 2
            s = min(s, n_steps - j)
            span_step(xi, j, s, mu, h, cmd_bank, n_delta, n_tau, cp, tp, sp, ep, k1, k2, xt, f, horizon,
                      lam if s * h * lam > stiff_limit else 0.0)
            j += s
        else:
            heun_finish(xi, u_d, u_t, mu, h, cp, tp, sp, ep, k1, k2, xt, f)
            for i in range(N_P):
                horizon[j + 1, i] = xi[i]
            j += 1
        nfev += 2
    meta[I_NFEV] = nfev
    for i in range(N_P):
        out[i] = horizon[n_steps, i]
    _correct(horizon, n_steps, past, corr, meta[I_CMETA:I_CMETA + 1], corr_a, corr_gain, corr_scale, out)
    return omega_present


@njit(cache=True)
def _push_pair(cmd_bank, delta_cmd, tau_cmd):
    """`push_command`'s two delay lines in one call."""
    act.delay_push_pop(cmd_bank[0], delta_cmd, 0)
    act.delay_push_pop(cmd_bank[1], tau_cmd, 0)


def _whole_steps(value_s: float, dt: float, name: str) -> int:
    if not math.isfinite(value_s) or value_s < 0.0:
        raise ValueError(f"{name} must be a finite number >= 0 s, got {value_s!r}")
    n = int(round(value_s / dt))
    if abs(n * dt - value_s) > 1e-9 * max(1.0, value_s) + 1e-12:
        raise ValueError(f"{name}={value_s!r} s is not a whole multiple of dt={dt!r} s")
    return n


class Predictor:
    """The paper's state predictor (see the module docstring for model and semantics).

    Per controller step: ``xp = pred.predict(...)`` with the present measurements, then the
    controller computes its command from ``xp`` and calls ``pred.push_command(delta, tau)``.
    ``pred.horizon`` (n_steps+1, N_P) holds the predicted trajectory (row 0 = present state),
    ``pred.omega_present`` the pre-predicted wheel speed.
    """

    def __init__(
        self,
        vp: VehicleParams,
        horizon_s: float = 0.17,
        dt: float = 0.01,
        extra_latency_s: float = 0.0,
        omega_delay_s: float = 0.03,
        enabled: bool = True,
        correction_s: float = 0.0,
        correction_gain: float = 0.0,
        adaptive_step: bool = False,
    ):
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be a positive finite number, got {dt!r}")
        if not (math.isfinite(extra_latency_s) and extra_latency_s >= 0.0):
            raise ValueError(f"extra_latency_s must be >= 0, got {extra_latency_s!r}")
        self.vp = vp
        self.dt = float(dt)
        self.enabled = bool(enabled)
        self.n_steps = _whole_steps(horizon_s, self.dt, "horizon_s")
        self.horizon_s = self.n_steps * self.dt
        self.n_omega = act.delay_steps_py(omega_delay_s, self.dt) if omega_delay_s > 0.0 else 0
        self.tp = load_tire(vp=vp)
        self.cp = pack_chassis(vp, rolling_resistance=rolling_resistance(self.tp))
        self.sp = act.pack_steering(vp, self.dt)
        self.ep = act.pack_engine(vp)
        # the adaptive step (module docstring): two samples per Heun step where the wheel-speed mode
        # allows it, if the actuators' and the load transfer's modes always do; 0: one sample per step
        self.actuator_stiffness = actuator_stiffness(self.cp, self.sp, self.ep)
        self.stiff_limit = STIFF_LIMIT if (
            adaptive_step and 2.0 * self.dt * self.actuator_stiffness <= STIFF_LIMIT) else 0.0
        extra = act.delay_steps_py(extra_latency_s, self.dt)
        self.n_delta = int(act.delay_steps_py(self.sp[act.S_DEAD], self.dt) + extra)
        self.n_tau = int(act.delay_steps_py(self.ep[act.E_DEAD], self.dt) + extra)
        n_max = max(self.n_delta, self.n_tau, 1)
        self._cmd = act.delay_bank_init_py(2, n_max, 0.0)
        self._hist = np.zeros((self.n_omega + 1, N_H))
        self._meta = np.zeros(N_I, dtype=np.int64)
        self._buf = np.zeros(N_B)
        self._obs = self._buf[B_OBS:B_OBS + N_O]
        self.horizon = np.zeros((self.n_steps + 1, N_P))
        self.omega_present = 0.0
        # the prediction-error correction (a filtered Smith predictor's): the present measurement
        # minus what was predicted for now one horizon ago, low-passed over correction_s, added
        # times correction_gain to the prediction (0: off)
        if not (math.isfinite(correction_s) and correction_s >= 0.0 and math.isfinite(correction_gain)):
            raise ValueError(f"correction_s={correction_s!r}, correction_gain={correction_gain!r}")
        self.correction_gain = float(correction_gain)
        # the weight's share the caller applies per step (the drift controller's entry:
        # DriftGains.entry_correction); the error is filtered on regardless
        self.correction_scale = 1.0
        self.correction_a = self.dt / (self.dt + correction_s) if correction_s > 0.0 else 1.0
        self._past = np.zeros((max(self.n_steps, 1), N_P))
        self.correction = self._buf[B_CORR:B_CORR + N_P]  # (a view: predict_core updates it)
        self.reset()

    # -- history -------------------------------------------------------------------------
    def reset(self, delta_cmd: float = 0.0, tau_cmd: float = 0.0) -> None:
        """Forget all history: command lines filled with (delta_cmd, tau_cmd) as if held for
        ever (e.g. the equilibrium commands when starting in a steady drift), no stored states,
        steering rate observer at rest."""
        act.delay_fill_py(self._cmd[0], float(delta_cmd))
        act.delay_fill_py(self._cmd[1], float(tau_cmd))
        self._hist[:] = 0.0
        self._hist[:, H_MU] = math.nan
        self._meta[:] = 0
        self._obs[:] = 0.0
        self.horizon[:] = 0.0
        self.omega_present = 0.0
        self._past[:] = 0.0
        self.correction[:] = 0.0

    @property
    def evaluations(self) -> int:
        """The f_dyn evaluations of the last prediction's horizon (2 n_steps with fixed steps)."""
        return int(self._meta[I_NFEV])

    def push_command(self, delta_cmd: float, tau_cmd: float) -> None:
        """Record the command the controller just issued (once per step, after predict)."""
        _push_pair(self._cmd, float(delta_cmd), float(tau_cmd))

    def command_in_force(self, j: int) -> tuple[float, float]:
        """(delta_cmd, tau_cmd) the prediction uses over sample j (diagnostics, tests)."""
        d, t = _command_at(self._cmd, self.n_delta, self.n_tau, int(j))
        return float(d), float(t)

    # -- prediction ------------------------------------------------------------------------
    def predict(self, r, beta, V, omega_meas, x, y, psi, delta, tau, ax, ay, mu=1.0, out=None) -> np.ndarray:
        """Predicted state X_P (N_P values) at t + horizon_s from the present measurements
        (omega_meas is the delayed rear wheel speed, tau the actual engine torque feedback,
        ax/ay the body accelerations, mu the friction the model assumes); into out (N_P float64)
        if given, else a new array."""
        n = self.n_steps if self.enabled else 0
        if out is None:
            out = np.empty(N_P)
        self.omega_present = float(predict_core(
            self._buf, self._meta, float(mu), self.enabled, n, self.n_delta, self.n_tau, self.n_omega, self.dt,
            self._cmd, self._hist, self.cp, self.tp, self.sp, self.ep, self.horizon, self._past,
            self.correction_a, self.correction_gain, float(self.correction_scale), out, self.stiff_limit,
            float(r), float(beta), float(V), float(omega_meas), float(x), float(y), float(psi), float(delta), float(tau),
            float(ax), float(ay),
        ))
        if not self.enabled:
            self.horizon[1:] = self.horizon[0]
        return out



