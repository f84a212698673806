"""State predictor (controller/predictor.py): paper equations, dead-time bookkeeping, the
omega pre-predictor, and consistency with the plant (simulator/plant.py)."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from driftgate.controller import predictor as P
from driftgate.simulator.plant import Plant
from driftgate.simulator.scenario import PlantConfig
from driftgate.vehicle import actuators as act
from driftgate.vehicle import two_track as tt
from driftgate.vehicle.equilibrium import drift_equilibrium, two_track_steady_state
from driftgate.vehicle.params import C_DRAG, C_ROLL_RES, load_params
from driftgate.vehicle.tire import T_VXLOW, mf_fx_fy

DT = 0.01
R_CIRCLE = 22.0
BETA_EQ = -0.6  # counter-clockwise drift


# ---------------------------------------------------------------------------
# fixtures and helpers
# ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def vp():
    return load_params()


@pytest.fixture(scope="module")
def vp0(vp):
    """The same car with zero steering and engine dead times."""
    return vp.replace(
        steering=msgspec.structs.replace(vp.steering, dead_time_s=0.0),
        engine=msgspec.structs.replace(vp.engine, dead_time_s=0.0),
    )


@pytest.fixture(scope="module")
def drift(vp):
    """Two-track steady drift on R 22 m (dead times do not enter the equilibrium)."""
    eq = drift_equilibrium(R_CIRCLE, BETA_EQ, vp=vp)
    eq2, xs = two_track_steady_state(eq, vp=vp)
    return eq2, xs


def measured(x: np.ndarray, omega: float | None = None, ax=None, ay=None) -> dict:
    """Predictor inputs from a plant state (loads' lagged a_x, a_y unless given)."""
    vx, vy = float(x[tt.S_VX]), float(x[tt.S_VY])
    return dict(
        r=float(x[tt.S_R]), beta=math.atan2(vy, vx), V=math.hypot(vx, vy),
        omega_meas=float(x[tt.S_W_R]) if omega is None else omega,
        x=float(x[tt.S_X]), y=float(x[tt.S_Y]), psi=float(x[tt.S_PSI]),
        delta=float(x[tt.S_DELTA]), tau=float(x[tt.S_TAU]),
        ax=float(x[tt.S_AX]) if ax is None else ax, ay=float(x[tt.S_AY]) if ay is None else ay,
    )


def as_x(m: dict) -> np.ndarray:
    return np.array([m["r"], m["beta"], m["V"], m["omega_meas"], m["x"], m["y"], m["psi"], m["delta"], m["tau"]])


def plant_run(vp_plant, cfg, xs, cmd0, cmd, n_steps):
    """Plant trajectory sampled every 10 ms (row 0 = start) in the predictor's X layout."""
    plant = Plant(vp_plant, cfg)
    plant.reset(xs, (cmd0[0], cmd0[1], 0.0))
    out = [as_x(measured(plant.x))]
    for _ in range(n_steps):
        plant.advance(cmd[0], cmd[1], 0.0, 10)
        out.append(as_x(measured(plant.x)))
    return np.array(out)


# ---------------------------------------------------------------------------
# API semantics
# ---------------------------------------------------------------------------
def test_index_constants():
    assert (P.P_R, P.P_BETA, P.P_V, P.P_OMEGA, P.P_X, P.P_Y, P.P_PSI, P.P_DELTA, P.P_TAU) == tuple(range(9))
    assert P.N_P == 9 and P.N_PI == 12


def test_horizon_zero_returns_measured_state_exactly(vp, drift):
    _, xs = drift
    m = measured(xs)
    m.update(delta=-0.3, tau=123.0, omega_meas=40.0)  # off-equilibrium: nothing may move
    pr = P.Predictor(vp, horizon_s=0.0, omega_delay_s=0.0)
    pr.reset(0.1, 500.0)
    xp = pr.predict(**m)
    assert xp.shape == (9,)
    assert np.array_equal(xp, as_x(m))
    assert pr.horizon.shape == (1, 9)
    assert pr.omega_present == 40.0


def test_horizon_zero_with_wheel_speed_delay_only_replaces_omega(vp, drift):
    _, xs = drift
    m = measured(xs)
    m.update(tau=600.0)  # actual torque above the equilibrium's: the wheel accelerates
    pr = P.Predictor(vp, horizon_s=0.0)  # omega_delay_s = 0.03
    pr.reset(0.0, 600.0)
    xp = pr.predict(**m)
    expect = as_x(m)
    expect[P.P_OMEGA] = pr.omega_present
    assert np.array_equal(xp, expect)
    assert pr.omega_present > m["omega_meas"] + 1.0  # ~180 rad/s^2 over the 30 ms


def test_disabled_returns_raw_measured_state(vp, drift):
    _, xs = drift
    m = measured(xs)
    m.update(tau=600.0)  # omega would be pre-predicted if enabled
    pr = P.Predictor(vp, enabled=False)
    pr.reset(0.2, 900.0)
    for _ in range(5):
        pr.push_command(0.3, 900.0)
        xp = pr.predict(**m)
    assert np.array_equal(xp, as_x(m))
    assert pr.omega_present == m["omega_meas"]
    assert pr.horizon.shape == (18, 9)
    assert np.all(pr.horizon == as_x(m))


def test_horizon_must_be_whole_steps(vp):
    with pytest.raises(ValueError):
        P.Predictor(vp, horizon_s=0.175)
    with pytest.raises(ValueError):
        P.Predictor(vp, horizon_s=-0.01)
    assert P.Predictor(vp, horizon_s=0.25).horizon.shape == (26, 9)


def test_dead_time_steps_from_parameters(vp):
    pr = P.Predictor(vp, extra_latency_s=0.05)
    assert pr.n_delta == act.delay_steps(vp.steering.dead_time_s, DT) + 5 == 12  # 66 ms -> 7
    assert pr.n_tau == act.delay_steps(vp.engine.dead_time_s, DT) + 5 == 25  # 196 ms -> 20
    assert pr.n_omega == 3


# ---------------------------------------------------------------------------
# the paper's equations
# ---------------------------------------------------------------------------
def _hand_forces(vp, tp, r, beta, V, omega, delta, ax, ay, mu):
    """Wheel loads, slips and MF forces derived by hand (not via the predictor's helpers)."""
    c, w = vp.chassis, vp.wheels
    m, g, h = c.mass_kg, c.gravity_mps2, c.cg_height_m
    a = c.cg_to_front_axle_m
    b = c.wheelbase_m - a
    L = a + b
    tf, tr = c.track_front_m, c.track_rear_m
    kf = c.roll_stiffness_front_share
    dlong = 0.5 * m * ax * h / L
    fz = [
        0.5 * m * g * b / L - dlong - kf * m * ay * h / tf,
        0.5 * m * g * b / L - dlong + kf * m * ay * h / tf,
        0.5 * m * g * a / L + dlong - (1 - kf) * m * ay * h / tr,
        0.5 * m * g * a / L + dlong + (1 - kf) * m * ay * h / tr,
    ]
    vx, vy = V * math.cos(beta), V * math.sin(beta)
    # wheel-centre velocities: v + r x p, p = (px, py)
    pos = [(a, tf / 2), (a, -tf / 2), (-b, tr / 2), (-b, -tr / 2)]
    fx, fy = [], []
    for i, (px, py) in enumerate(pos):
        ux, uy = vx - r * py, vy + r * px
        if i < 2:  # steered: rotate into the wheel frame
            ux, uy = ux * math.cos(delta) + uy * math.sin(delta), -ux * math.sin(delta) + uy * math.cos(delta)
            kappa = 0.0
        else:
            kappa = (w.wheel_radius_m * omega - ux) / abs(ux)
        alpha = math.atan(-uy / abs(ux))
        fxi, fyi = mf_fx_fy(tp, fz[i], kappa, alpha, 0.0, mu)
        fx.append(fxi if i >= 2 else 0.0)
        fy.append(fyi)
    return fz, fx, fy


def test_f_dyn_equals_paper_equations(vp):
    pr = P.Predictor(vp)
    cp = pr.cp.copy()
    cp[C_DRAG] = 0.0  # the paper's eqs have neither drag ...
    cp[C_ROLL_RES] = 0.0  # ... nor rolling resistance
    c = vp.chassis
    m, Iz = c.mass_kg, c.yaw_inertia_kgm2
    a = c.cg_to_front_axle_m
    b = c.wheelbase_m - a
    t = c.track_front_m
    assert c.track_rear_m == t
    eta, G = vp.drivetrain.drivetrain_efficiency, vp.drivetrain.drift_gear_ratio
    Rw, Ir = vp.wheels.wheel_radius_m, vp.wheels.rear_axle_inertia_kgm2
    for (r, beta, V, omega, delta, tau, ax, ay, mu) in [
        (0.62, -0.55, 12.5, 46.0, -0.40, 300.0, 1.2, 5.5, 1.0),  # CCW drift
        (-0.50, 0.45, 14.0, 50.0, 0.35, 420.0, -0.8, -6.0, 0.8),  # CW drift
        (0.10, -0.02, 20.0, 56.0, 0.05, 80.0, 0.3, 2.0, 1.0),  # grip cornering
    ]:
        x = np.zeros(P.N_PI)
        x[P.P_R], x[P.P_BETA], x[P.P_V], x[P.P_OMEGA] = r, beta, V, omega
        x[P.P_PSI], x[P.P_DELTA], x[P.P_TAU] = 0.7, delta, tau
        x[P.P_AX], x[P.P_AY] = ax, ay
        dx = np.zeros(P.N_PI)
        f = np.zeros(P.N_F)
        P.f_dyn(x, delta, tau, mu, cp, pr.tp, pr.sp, pr.ep, dx, f)
        fz, fx, fy = _hand_forces(vp, pr.tp, r, beta, V, omega, delta, ax, ay, mu)
        np.testing.assert_allclose(f[P.F_FZ0:P.F_FZ0 + 4], fz, rtol=1e-12)
        np.testing.assert_allclose(f[P.F_FY0:P.F_FY0 + 4], fy, rtol=1e-10, atol=1e-9)
        fyf = fy[0] + fy[1]
        fyr = fy[2] + fy[3]
        fxr = fx[2] + fx[3]
        r_dot = (a * fyf * math.cos(delta) - b * fyr + t / 2 * math.sin(delta) * (fy[0] - fy[1])
                 + t / 2 * (fx[3] - fx[2])) / Iz
        beta_dot = (fyf * math.cos(delta - beta) + fyr * math.cos(beta) - fxr * math.sin(beta)) / (m * V) - r
        V_dot = (-fyf * math.sin(delta - beta) + fyr * math.sin(beta) + fxr * math.cos(beta)) / m
        omega_dot = (eta * G * tau - Rw * fxr) / Ir
        assert dx[P.P_R] == pytest.approx(r_dot, rel=1e-10, abs=1e-12)
        assert dx[P.P_BETA] == pytest.approx(beta_dot, rel=1e-10, abs=1e-12)
        assert dx[P.P_V] == pytest.approx(V_dot, rel=1e-10, abs=1e-12)
        assert dx[P.P_OMEGA] == pytest.approx(omega_dot, rel=1e-10, abs=1e-12)
        # kinematics
        assert dx[P.P_X] == pytest.approx(V * math.cos(0.7 + beta), rel=1e-14)
        assert dx[P.P_Y] == pytest.approx(V * math.sin(0.7 + beta), rel=1e-14)
        assert dx[P.P_PSI] == r
        # drag: along the velocity, so only V_dot changes, by -D V^2 / m
        cpd = cp.copy()
        cpd[C_DRAG] = pr.cp[C_DRAG]
        dxd = np.zeros(P.N_PI)
        P.f_dyn(x, delta, tau, mu, cpd, pr.tp, pr.sp, pr.ep, dxd, f)
        assert dxd[P.P_V] == pytest.approx(V_dot - pr.cp[C_DRAG] * V * V / m, rel=1e-10)
        assert dxd[P.P_BETA] == pytest.approx(beta_dot, rel=1e-9, abs=1e-12)
        assert dxd[P.P_R] == pytest.approx(r_dot, rel=1e-12, abs=1e-12)


def test_low_speed_floor_keeps_derivatives_finite(vp):
    pr = P.Predictor(vp)
    x = np.zeros(P.N_PI)
    x[P.P_V] = 0.0
    x[P.P_BETA] = 0.3
    x[P.P_OMEGA] = 5.0
    x[P.P_TAU] = 200.0
    dx = np.zeros(P.N_PI)
    f = np.zeros(P.N_F)
    P.f_dyn(x, 0.0, 200.0, 1.0, pr.cp, pr.tp, pr.sp, pr.ep, dx, f)
    assert np.all(np.isfinite(dx))
    # the rear slip uses the VXLOW floor: kappa = R omega / VXLOW, bounded by the plant's bound
    assert f[P.F_KAPPA0 + 2] == pytest.approx(min(vp.wheels.wheel_radius_m * 5.0 / pr.tp[T_VXLOW], tt.KAPPA_BOUND))
    xp = P.Predictor(vp).predict(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert np.all(np.isfinite(xp))


# ---------------------------------------------------------------------------
# zero latency: predictor vs plant
# ---------------------------------------------------------------------------
def test_zero_latency_forecast_stays_at_the_drift_equilibrium_and_matches_plant(vp0, drift):
    eq2, xs = drift
    cmd = (eq2.steer_rad, eq2.engine_torque_nm)
    pr = P.Predictor(vp0)  # default horizon 0.17 s, omega delay 0.03 s
    assert pr.n_delta == pr.n_tau == 0
    pr.reset(*cmd)
    m = measured(xs)
    xp = pr.predict(**m)
    H = pr.horizon
    assert H.shape == (18, 9)
    # pre-predictor at equilibrium: omega_dot ~ 0
    assert abs(pr.omega_present - m["omega_meas"]) < 1e-3
    # stays at the equilibrium (the residual is the plant's front slip ~1e-3 vs kappa_f = 0)
    assert np.max(np.abs(H[:, P.P_R] - eq2.yaw_rate_radps)) < 2e-4
    assert np.max(np.abs(H[:, P.P_BETA] - BETA_EQ)) < 2e-5
    assert np.max(np.abs(H[:, P.P_V] - eq2.speed_mps)) < 1e-4
    assert np.max(np.abs(H[:, P.P_OMEGA] - eq2.wheel_speed_radps)) < 2e-3
    assert np.max(np.abs(H[:, P.P_DELTA] - eq2.steer_rad)) < 1e-12
    assert np.max(np.abs(H[:, P.P_TAU] - eq2.engine_torque_nm)) < 1e-9
    # kinematics: psi advances by r T, course along the circle
    T = 0.17
    assert xp[P.P_PSI] == pytest.approx(eq2.yaw_rate_radps * T, abs=5e-5)
    # plant with ideal actuators over the same 170 ms
    ref = plant_run(vp0, PlantConfig(ideal_actuators=True), xs, cmd, cmd, 17)
    err = np.max(np.abs(H - ref), axis=0)
    assert err[P.P_R] < 2e-4
    assert err[P.P_BETA] < 2e-5
    assert err[P.P_V] < 1e-4
    assert err[P.P_OMEGA] < 2e-3
    assert max(err[P.P_X], err[P.P_Y]) < 1e-3
    assert err[P.P_PSI] < 5e-5


def _relaxation_time(vp, xs) -> float:
    """Largest slip relaxation time sigma/|v_x,wheel| of the plant at the state (lateral)."""
    cp = P.Predictor(vp).cp
    cd, sd = math.cos(xs[tt.S_DELTA]), math.sin(xs[tt.S_DELTA])
    vxw = [abs(tt.wheel_kinematics(cp, i, xs[tt.S_VX], xs[tt.S_VY], xs[tt.S_R], cd, sd)[2]) for i in range(4)]
    return vp.wheels.relaxation_length_lat_m / min(vxw)


@pytest.mark.parametrize("d_delta", [0.05, -0.05])
def test_steering_step_predictor_vs_plant(vp0, drift, d_delta):
    """A steering step at t = 0 (zero dead time; the plant with the same PT2 steering).

    The predictor has no slip relaxation: the plant's lateral slips lag the kinematic ones by
    tau_y = sigma_y/|v_x,wheel| (~35-40 ms here), so its yaw response trails the predictor's
    by about tau_y and the r error is bounded by ~tau_y * max|r_dot|. With the relaxation
    lengths cut to 2 cm (tau ~2 ms) the same comparison agrees ~5x better, which shows the
    remaining difference is the relaxation (plus the front wheels' spin dynamics), not a
    modelling inconsistency.
    """
    eq2, xs = drift
    cmd0 = (eq2.steer_rad, eq2.engine_torque_nm)
    cmd = (eq2.steer_rad + d_delta, eq2.engine_torque_nm)
    pr = P.Predictor(vp0, omega_delay_s=0.0)
    pr.reset(*cmd0)
    pr.push_command(*cmd)  # N_delta = 0: acts from the first step
    pr.predict(**measured(xs))
    H = pr.horizon.copy()
    r_dot_max = np.max(np.abs(np.diff(H[:, P.P_R]))) / DT
    response = abs(H[-1, P.P_R] - H[0, P.P_R])
    assert response > 0.05  # a real yaw response, not a no-op
    assert np.sign(H[-1, P.P_R] - H[0, P.P_R]) == np.sign(d_delta)  # less countersteer -> more yaw

    ref = plant_run(vp0, PlantConfig(ideal_actuators=False), xs, cmd0, cmd, 17)
    err = np.max(np.abs(H - ref), axis=0)
    tau_y = _relaxation_time(vp0, xs)
    assert 0.025 < tau_y < 0.05
    assert err[P.P_DELTA] < 1e-3  # same actuator model, RK2 10 ms vs RK4 1 ms
    assert err[P.P_R] < tau_y * r_dot_max  # first-order lag tau_y on a ramp of slope <= r_dot_max
    assert err[P.P_R] < 0.35 * response
    assert err[P.P_BETA] < 2e-3
    assert err[P.P_V] < 1e-2
    assert max(err[P.P_X], err[P.P_Y]) < 5e-3
    assert err[P.P_PSI] < 3e-3

    stiff = vp0.replace(wheels=msgspec.structs.replace(
        vp0.wheels, relaxation_length_long_m=0.02, relaxation_length_lat_m=0.02))
    ref_s = plant_run(stiff, PlantConfig(ideal_actuators=False), xs, cmd0, cmd, 17)
    err_s = np.max(np.abs(H - ref_s), axis=0)
    assert err_s[P.P_R] < 0.25 * err[P.P_R]
    assert err_s[P.P_R] < 0.05 * response


# ---------------------------------------------------------------------------
# latency bookkeeping
# ---------------------------------------------------------------------------
def _at_rest(drift, delta, tau):
    """Measurements of the equilibrium with the actuators at rest at (delta, tau)."""
    _, xs = drift
    m = measured(xs)
    m.update(delta=delta, tau=tau)
    return m


def test_new_command_acts_only_after_its_dead_time(vp, drift):
    eq2, _ = drift
    d0, t0 = eq2.steer_rad, eq2.engine_torque_nm
    pr = P.Predictor(vp, horizon_s=0.30)
    nd, nt = pr.n_delta, pr.n_tau
    assert (nd, nt) == (7, 20)
    pr.reset(d0, t0)
    m = _at_rest(drift, d0, t0)
    base = pr.predict(**m)
    H0 = pr.horizon.copy()
    pr.push_command(d0 + 0.1, t0 + 200.0)  # issued now (after this step's predict)
    pr.predict(**m)  # next step, same measurements
    H1 = pr.horizon
    # the new command was issued one step before this predict: it acts from t + (N - 1) h,
    # so samples 0..N-1 equal the hold-the-old-command forecast exactly
    assert np.array_equal(H1[:nd, P.P_DELTA], H0[:nd, P.P_DELTA])
    assert np.all(H1[:nd, P.P_DELTA] == d0)  # at rest, command = position: nothing moves
    assert H1[nd, P.P_DELTA] > d0 + 1e-4
    assert H1[-1, P.P_DELTA] > d0 + 0.05
    assert np.array_equal(H1[:nt, P.P_TAU], H0[:nt, P.P_TAU])
    assert H1[nt, P.P_TAU] > t0 + 1.0
    # the chassis only starts to differ once the steering has moved
    assert np.array_equal(H1[:nd, :], H0[:nd, :])
    assert not np.array_equal(base, H1[-1])
    for j in range(30):
        u_d, u_t = pr.command_in_force(j)
        assert u_d == (d0 if j < nd - 1 else d0 + 0.1)
        assert u_t == (t0 if j < nt - 1 else t0 + 200.0)


def test_command_history_drives_the_forecast(vp, drift):
    """Commands issued N steps ago act at the start; the forecast's delta_P equals a hand
    Heun integration of the steering PT2 with the commands of the history."""
    eq2, _ = drift
    d0, t0 = eq2.steer_rad, eq2.engine_torque_nm
    pr = P.Predictor(vp)  # 0.17 s = 17 steps; N_delta = 7, N_tau = 20
    nd, nt, n = pr.n_delta, pr.n_tau, pr.n_steps
    pr.reset(d0, t0)
    hist_d = [d0 + 0.01 * ((k * 7) % 11 - 5) for k in range(25)]  # pushed oldest first
    hist_t = [t0 + 15.0 * ((k * 5) % 9 - 4) for k in range(25)]
    for ud, ut in zip(hist_d, hist_t):
        pr.push_command(ud, ut)
    m = _at_rest(drift, d0, t0)
    pr.predict(**m)
    H = pr.horizon
    # step j uses the command issued N - j steps before now (N - 1 - j pushes ago), then the newest
    exp_d = [hist_d[-1 - max(nd - 1 - j, 0)] for j in range(n)]
    exp_t = [hist_t[-1 - max(nt - 1 - j, 0)] for j in range(n)]
    for j in range(n):
        assert pr.command_in_force(j) == (exp_d[j], exp_t[j])
    assert exp_d[0] == hist_d[-nd] and exp_t[0] == hist_t[-nt]
    # hand integration of the steering (decoupled from the chassis)
    sp = act.pack_steering(vp, DT)
    d, v = d0, 0.0
    for j in range(n):
        a1, b1 = act.steer_deriv(sp, d, v, exp_d[j])
        a2, b2 = act.steer_deriv(sp, d + DT * a1, v + DT * b1, exp_d[j])
        d, v = d + 0.5 * DT * (a1 + a2), v + 0.5 * DT * (b1 + b2)
        assert H[j + 1, P.P_DELTA] == pytest.approx(d, abs=1e-14)
    # the first step already moves towards the command issued N_delta steps ago
    assert np.sign(H[1, P.P_DELTA] - d0) == np.sign(exp_d[0] - d0)
    assert np.sign(H[1, P.P_TAU] - t0) == np.sign(exp_t[0] - t0)


def test_extra_latency_shifts_the_history(vp, drift):
    eq2, _ = drift
    d0, t0 = eq2.steer_rad, eq2.engine_torque_nm
    a = P.Predictor(vp)
    b = P.Predictor(vp, extra_latency_s=0.03)
    assert b.n_delta == a.n_delta + 3 and b.n_tau == a.n_tau + 3
    for pr in (a, b):
        pr.reset(d0, t0)
        for k in range(30):
            pr.push_command(d0 + 0.005 * k, t0)
    # b acts on commands 3 steps older
    for j in range(5):
        assert b.command_in_force(j + 3)[0] == a.command_in_force(j)[0]


# ---------------------------------------------------------------------------
# omega pre-predictor
# ---------------------------------------------------------------------------
def test_omega_prepredictor_is_heun_over_omega_dot_bit_for_bit(vp, drift):
    """The pre-predictor's rear axle kept per stored state (_rear_row, _omega_dot_row) is Heun's
    method over omega_dot at the stored states to the last bit, also when the model's friction
    changes between calls (every stored row's axle is then computed again for it)."""
    _, xs = drift
    pr = P.Predictor(vp)
    pr.reset(0.1, 400.0)
    rng = np.random.default_rng(3)
    stored = []
    for k, mu in enumerate([1.0] * 6 + [0.8, 0.8, 1.05, 1.0]):
        m = measured(xs)
        m.update(r=m["r"] + 0.1 * rng.standard_normal(), beta=m["beta"] + 0.05 * rng.standard_normal(),
                 V=m["V"] + rng.standard_normal(), omega_meas=m["omega_meas"] + 2.0 * rng.standard_normal(),
                 tau=400.0 + 100.0 * rng.standard_normal(), ax=rng.standard_normal(), ay=8.0 + rng.standard_normal())
        stored.append(m)
        pr.predict(**m, mu=mu)
        pr.push_command(0.1, 400.0)
        f = np.zeros(P.N_F)
        omega = m["omega_meas"]
        n = pr.n_omega
        for s in range(n, 0, -1):  # the states stored s and s - 1 calls ago (the oldest while too few)
            a, b = stored[max(len(stored) - 1 - s, 0)], stored[max(len(stored) - s, 0)]
            w1 = P.omega_dot(pr.cp, pr.tp, a["r"], a["beta"], a["V"], omega, a["delta"], a["ax"], a["ay"], a["tau"], mu, f)
            w2 = P.omega_dot(pr.cp, pr.tp, b["r"], b["beta"], b["V"], omega + pr.dt * w1, b["delta"], b["ax"], b["ay"],
                             b["tau"], mu, f)
            omega += 0.5 * pr.dt * (w1 + w2)
        assert pr.omega_present == omega, k


def test_omega_prepredictor_on_an_accelerating_wheel(vp, drift):
    """Closed loop with the plant (nominal dead times): a torque step spins the rear wheel up;
    the 30 ms late wheel speed lags by ~2.5 rad/s, omega_present must be much closer."""
    eq2, xs = drift
    plant = Plant(vp, PlantConfig())
    d0, t0 = eq2.steer_rad, eq2.engine_torque_nm
    plant.reset(xs, (d0, t0, 0.0))
    pr = P.Predictor(vp)
    pr.reset(d0, t0)
    n_om = pr.n_omega
    omega_hist = [float(xs[tt.S_W_R])] * (n_om + 1)
    e_meas, e_pres = [], []
    for k in range(60):
        x = plant.x
        omega_hist.append(float(x[tt.S_W_R]))
        om_meas = omega_hist[-1 - n_om]
        m = measured(x, omega=om_meas, ax=float(plant.aux[tt.A_AX]), ay=float(plant.aux[tt.A_AY]))
        pr.predict(**m)
        e_meas.append(om_meas - x[tt.S_W_R])
        e_pres.append(pr.omega_present - x[tt.S_W_R])
        tau_cmd = t0 + (300.0 if k >= 5 else 0.0)
        pr.push_command(d0, tau_cmd)
        plant.advance(d0, tau_cmd, 0.0, 10)
    e_meas, e_pres = np.abs(e_meas), np.abs(e_pres)
    spin_up = e_meas > 0.5  # the steps where the wheel is accelerating noticeably
    assert spin_up.sum() > 20
    assert np.all(e_pres[spin_up] < e_meas[spin_up])
    assert e_pres[spin_up].mean() < 0.15 * e_meas[spin_up].mean()
    assert e_pres.max() < 0.3
    assert np.all(e_pres[:20] < 1e-2)  # at the equilibrium before the step


# ---------------------------------------------------------------------------
# prediction-error correction (the latency schedule's, controller/drift.py LatencyScheduleGains)
# ---------------------------------------------------------------------------
def test_correction_off_by_default_and_the_raw_prediction_unchanged(vp, drift):
    _, xs = drift
    m = measured(xs)
    m.update(tau=600.0)
    a = P.Predictor(vp, horizon_s=0.2)
    b = P.Predictor(vp, horizon_s=0.2, correction_s=0.05, correction_gain=0.0)
    assert a.correction_gain == 0.0
    for _ in range(30):
        a.push_command(-0.3, 600.0)
        b.push_command(-0.3, 600.0)
        assert np.array_equal(a.predict(**m), b.predict(**m))
    assert not np.any(b.correction)  # nothing accumulated with the gain 0


def test_correction_removes_a_steady_model_error(vp, drift):
    """A car that stands still in a state the model moves away from: after one horizon the
    corrected prediction of r, beta, V, omega is the present state (the error of the prediction
    made one horizon ago, unfiltered, gain 1), the pose and the actuator states are not moved;
    half the gain moves them half way."""
    _, xs = drift
    m = measured(xs)
    m.update(delta=-0.2, tau=600.0, omega_meas=40.0)  # off-equilibrium: the model moves
    n = 10
    full = P.Predictor(vp, horizon_s=n * DT, omega_delay_s=0.0, correction_s=0.0, correction_gain=1.0)
    half = P.Predictor(vp, horizon_s=n * DT, omega_delay_s=0.0, correction_s=0.0, correction_gain=0.5)
    raw = P.Predictor(vp, horizon_s=n * DT, omega_delay_s=0.0)
    for p in (full, half, raw):
        p.reset(-0.2, 600.0)
    for k in range(n + 1):
        xf, xh, xr = (p.predict(**m) for p in (full, half, raw))
        if k < n:  # no prediction for now yet: the raw one
            assert np.array_equal(xf, xr) and np.array_equal(xh, xr)
    dyn = [P.P_R, P.P_BETA, P.P_V, P.P_OMEGA]
    rest = [P.P_X, P.P_Y, P.P_PSI, P.P_DELTA, P.P_TAU]
    x0 = as_x(m)
    assert np.max(np.abs(xr[dyn] - x0[dyn])) > 0.05  # the model's drift over the horizon
    np.testing.assert_allclose(xf[dyn], x0[dyn], atol=1e-9)
    np.testing.assert_allclose(xh[dyn], 0.5 * (xr[dyn] + x0[dyn]), atol=1e-9)
    assert np.array_equal(xf[rest], xr[rest]) and np.array_equal(xh[rest], xr[rest])
    full.reset(-0.2, 600.0)  # forgets the error
    assert not np.any(full.correction)
    assert np.array_equal(full.predict(**m), xr)


def test_correction_scale_withholds_the_correction_but_keeps_filtering(vp, drift):
    """Predictor.correction_scale (the drift controller's entry, DriftGains.entry_correction): at 0
    the output is the raw prediction while the error is filtered on, so at 1 again the correction is
    the one the unscaled predictor has."""
    _, xs = drift
    m = measured(xs)
    m.update(delta=-0.2, tau=600.0, omega_meas=40.0)
    n = 10
    kw = dict(horizon_s=n * DT, omega_delay_s=0.0, correction_s=0.05, correction_gain=0.7)
    held, ref = P.Predictor(vp, **kw), P.Predictor(vp, **kw)
    raw = P.Predictor(vp, horizon_s=n * DT, omega_delay_s=0.0)
    for p in (held, ref, raw):
        p.reset(-0.2, 600.0)
    held.correction_scale = 0.0
    for _ in range(2 * n):
        xh, xf, xr = (p.predict(**m) for p in (held, ref, raw))
        assert np.array_equal(xh, xr)
    assert np.array_equal(held.correction, ref.correction) and np.any(ref.correction)
    held.correction_scale = 1.0
    assert np.array_equal(held.predict(**m), ref.predict(**m))


def test_correction_arguments_checked(vp):
    with pytest.raises(ValueError):
        P.Predictor(vp, correction_s=-0.1, correction_gain=1.0)
    with pytest.raises(ValueError):
        P.Predictor(vp, correction_s=0.05, correction_gain=math.nan)



# ---------------------------------------------------------------------------
# the adaptive step (module docstring "Adaptive step")
# ---------------------------------------------------------------------------
def _straight_grip(vp, tau=100.0) -> dict:
    """Straight-line driving at 10 m/s, the rear wheels rolling at the ground speed (gripping)."""
    V = 10.0
    return dict(r=0.0, beta=0.0, V=V, omega_meas=V / vp.wheels.wheel_radius_m, x=0.0, y=0.0, psi=0.0,
                delta=0.0, tau=tau, ax=0.0, ay=0.0)


def test_wheel_stiffness_of_a_gripping_axle_is_its_slip_stiffness(vp):
    """-d omega'/d omega of rear tyres at zero slip, by hand: R^2 (Kx,RL + Kx,RR) / (I_r V) (their
    slip stiffness dF_x/dkappa through kappa = (R omega - v_x)/v_x; the rolling resistance's tanh is
    flat at omega / 2 rad/s = 14), and far beyond what a doubled step could integrate."""
    from driftgate.vehicle.tire import mf_slip_stiffness

    pr = P.Predictor(vp)
    g = _straight_grip(vp)
    x = np.zeros(P.N_PI)
    x[P.P_V], x[P.P_OMEGA], x[P.P_TAU] = g["V"], g["omega_meas"], g["tau"]
    dx, f = np.zeros(P.N_PI), np.zeros(P.N_F)
    P.f_dyn(x, 0.0, g["tau"], 1.0, pr.cp, pr.tp, pr.sp, pr.ep, dx, f)
    lam = P.wheel_stiffness(pr.cp, pr.tp, x, dx, 1.0, f)
    k = mf_slip_stiffness(pr.tp, f[P.F_FZ0 + 2]) + mf_slip_stiffness(pr.tp, f[P.F_FZ0 + 3])
    R = vp.wheels.wheel_radius_m
    assert lam == pytest.approx(R * R * k / (vp.wheels.rear_axle_inertia_kgm2 * g["V"]), rel=1e-3)
    assert 2.0 * DT * lam > 2.0 > P.STIFF_LIMIT  # Heun's stability limit at 2h exceeded


@pytest.mark.parametrize("tau", [100.0, 400.0])
def test_adaptive_step_on_a_gripping_axle_takes_ros2_spans_and_keeps_the_speed_gained(vp, tau):
    """A gripping axle stays stiff over the whole horizon (2h x its stiffness > 2): the adaptive
    predictor takes spans of two samples with ROS2 on the wheel speed, 20 model evaluations instead
    of the fixed step's 40. The speed gained over the horizon is within 4 % of a 1 ms fixed-step
    reference (the 10 ms fixed step: 1.1 / 0.2 %), the wheel speed within 0.05 rad/s; the steering
    and the engine torque are the fixed step's, bit for bit (integrated on their own, sample by
    sample). Without the W matrix's coupling of the wheel speed to V (its diagonal only) the axle
    lagged the car: 15 / 7 % of the speed gained lost."""
    g = _straight_grip(vp, tau=tau)
    fixed = P.Predictor(vp, horizon_s=0.2)
    adaptive = P.Predictor(vp, horizon_s=0.2, adaptive_step=True)
    fine = P.Predictor(vp, horizon_s=0.2, dt=0.001)
    for p in (fixed, adaptive, fine):
        p.reset(0.0, g["tau"])
    xf, xa, xr = fixed.predict(**g), adaptive.predict(**g), fine.predict(**g)
    assert (fixed.evaluations, adaptive.evaluations) == (40, 20)
    gained = xr[P.P_V] - g["V"]
    assert gained > 0.15  # the car accelerates over the horizon
    assert abs(xf[P.P_V] - xr[P.P_V]) < 0.015 * gained
    assert abs(xa[P.P_V] - xr[P.P_V]) < 0.04 * gained
    assert abs(xa[P.P_OMEGA] - xr[P.P_OMEGA]) < 0.05
    assert np.array_equal(adaptive.horizon[:, P.P_DELTA], fixed.horizon[:, P.P_DELTA])
    assert np.array_equal(adaptive.horizon[:, P.P_TAU], fixed.horizon[:, P.P_TAU])


def test_adaptive_step_in_a_drift_spans_four_samples_and_follows_the_fixed_step(vp, drift):
    """In the steady drift (the rear axle spinning past its force peak: 6 /s) every step spans
    four samples: 10 evaluations instead of 40. With a steering step and a torque step in the
    horizon (issued 4 and 10 periods ago) the prediction stays within 3e-3 of the fixed step's on
    r, beta, V and within 0.5 rad/s on omega, against moves of 0.07 rad/s of r, 4.6 rad/s of omega
    and 166 Nm over the horizon; the steering and the torque are the fixed step's, bit for bit, at
    every sample, and the chassis between a span's ends is interpolated."""
    eq2, xs = drift
    cmd = (eq2.steer_rad, eq2.engine_torque_nm)
    fixed = P.Predictor(vp, horizon_s=0.2)
    adaptive = P.Predictor(vp, horizon_s=0.2, adaptive_step=True)
    for p in (fixed, adaptive):
        p.reset(*cmd)
    for k in range(20):
        for p in (fixed, adaptive):
            p.push_command(cmd[0] + (0.04 if k >= 16 else 0.0), cmd[1] + (250.0 if k >= 10 else 0.0))
    m = measured(xs)
    xf, xa = fixed.predict(**m), adaptive.predict(**m)
    assert (fixed.evaluations, adaptive.evaluations) == (40, 10)
    d = np.abs(xa - xf)
    assert max(d[P.P_R], d[P.P_BETA], d[P.P_V]) < 3e-3
    assert d[P.P_OMEGA] < 0.5
    assert max(d[P.P_X], d[P.P_Y], d[P.P_PSI]) < 1e-3
    assert abs(xf[P.P_R] - m["r"]) > 0.05 and abs(xf[P.P_OMEGA] - m["omega_meas"]) > 4.0  # the horizon moves
    H, F = adaptive.horizon, fixed.horizon
    assert np.array_equal(H[:, P.P_DELTA], F[:, P.P_DELTA]) and np.array_equal(H[:, P.P_TAU], F[:, P.P_TAU])
    # the torque step starts inside the span [8, 12] (at sample 10 -> 11), where the rows are the engine's own
    assert H[10, P.P_TAU] == H[8, P.P_TAU] and H[11, P.P_TAU] - H[10, P.P_TAU] > 20.0
    assert np.allclose(H[1, :P.P_DELTA], 0.75 * H[0, :P.P_DELTA] + 0.25 * H[4, :P.P_DELTA], rtol=0.0, atol=1e-12)
    assert np.array_equal(H[-1], xa)


def test_adaptive_step_only_where_the_actuator_model_is_slow_enough(vp):
    """The identified AMG model's fastest mode besides the wheel speed is the steering's rate state
    while its rate limit binds, 2 zeta omega_n + k_aw = 2 x 0.607 x 17.67 + 0.5 / 10 ms = 71.45 /s:
    2h x that = 1.43 <= 1.6, the step may double. The latency sweep's ideal actuators (the engine's
    T = 10 ms, the steering's 60 rad/s at zeta 0.8: 2 x 0.8 x 60 + 50 = 146 /s) keep the fixed step."""
    from driftgate.controller.base import ideal_actuator_model

    amg = P.Predictor(vp, horizon_s=0.2, adaptive_step=True)
    assert amg.actuator_stiffness == pytest.approx(2.0 * 0.607 * 17.67 + 50.0, rel=1e-6)
    assert amg.stiff_limit == P.STIFF_LIMIT
    ideal = P.Predictor(ideal_actuator_model(vp), horizon_s=0.2, adaptive_step=True)
    assert ideal.actuator_stiffness == pytest.approx(146.0) and ideal.stiff_limit == 0.0
    assert P.Predictor(vp, horizon_s=0.2).stiff_limit == 0.0  # the predictor's default: fixed
