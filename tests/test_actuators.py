"""Actuator models: hand-derived unit tests, delay line properties, and the paper's delays."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from driftgate.vehicle import actuators as A
from driftgate.vehicle.params import ParamError, load_params

DT = 1e-3
LOCK = math.radians(34.0)


@pytest.fixture(scope="module")
def vp():
    return load_params()


def steer_array(dead=0.0, wn=20.0, zeta=0.5, rate=1.2, lock=LOCK):
    return A.make_steering(dead, lock, wn, zeta, rate)


def engine_array(dead=0.0, T=0.05, bps=(0.0, 100.0, 300.0, 600.0), up=(1000.0, 1000.0, 5000.0, 2000.0),
                 dn=(3000.0, 2000.0, 8000.0, 4000.0)):
    return A.make_engine(dead, T, -100.0, 900.0, 470e3, 83.8, bps, up, dn)


def brake_array(dead=0.0, wn=30.0, zeta=0.5, rate=20000.0, tmax=8000.0):
    return A.make_brake(dead, wn, zeta, rate, tmax)


# ---------------------------------------------------------------------------
# Paper: mean peak-to-peak phase delay (the TOML values, a sine the fit did not tune on alone)
# ---------------------------------------------------------------------------
def test_steering_delay_matches_paper_on_0p8hz_sine(vp):
    t = np.arange(0, 12.0, DT)
    cmd = -0.2 + 0.15 * np.sin(2 * np.pi * 0.8 * t)
    act = A.simulate_actuator(A.ACT_STEER, A.pack_steering(vp), cmd)
    d = A.peak_delays(t, cmd, act)
    assert d.size >= 15  # both maxima and minima matched over ~8.8 periods
    assert abs(np.mean(d) - 0.140) <= 0.15 * 0.140


def test_engine_delay_matches_paper_on_0p8hz_sine(vp):
    t = np.arange(0, 12.0, DT)
    cmd = 400.0 + 300.0 * np.sin(2 * np.pi * 0.8 * t)
    act = A.simulate_actuator(A.ACT_ENGINE, A.pack_engine(vp), cmd, DT, 0, 350.0)
    d = A.peak_delays(t, cmd, act)
    assert d.size >= 15
    assert abs(np.mean(d) - 0.280) <= 0.15 * 0.280


def test_fitted_values_are_physically_sensible(vp):
    s, e = vp.steering, vp.engine
    assert 0.040 <= s.dead_time_s <= 0.200 and 0.040 <= e.dead_time_s <= 0.200
    assert 0.0 < s.damping_ratio < 1.0  # underdamped: the rack overshoots
    up = np.asarray(e.rate_limit_up_nmps)
    assert up.max() >= 2000.0  # fast mid-range ...
    assert up[0] < up.max() and up[-1] < up.max()  # ... slow at both ends


# ---------------------------------------------------------------------------
# Steering
# ---------------------------------------------------------------------------
def test_pt2_gain_one_and_step_overshoot():
    zeta, a0, h = 0.5, 0.1, 0.01  # small step: peak rack speed ~0.12 rad/s << 1.2 rad/s
    sp = steer_array(zeta=zeta)
    cmd = np.full(3000, a0)
    cmd[100:] = a0 + h
    act = A.simulate_actuator(A.ACT_STEER, sp, cmd)
    assert act[-1] == pytest.approx(a0 + h, abs=1e-9)
    expected = math.exp(-math.pi * zeta / math.sqrt(1.0 - zeta * zeta))  # 0.1630
    assert A.step_overshoot(act, a0, a0 + h) == pytest.approx(expected, abs=2e-4)
    assert A.pt2_overshoot(zeta) == pytest.approx(expected)


def test_pt2_is_linear_where_no_limit_is_active():
    sp = steer_array()
    d1, dd1 = A.steer_deriv(sp, 0.1, 0.3, 0.2)
    # d_delta = delta_dot, d_delta_dot = wn^2 (u - delta) - 2 zeta wn delta_dot = 400*0.1 - 20*0.3
    assert d1 == 0.3
    assert dd1 == pytest.approx(40.0 - 6.0)


def test_rate_limit_holds_the_slope_during_a_big_step():
    sp = steer_array(rate=1.2)
    cmd = np.zeros(1500)
    cmd[100:] = 0.5
    act = A.simulate_actuator(A.ACT_STEER, sp, cmd)
    slope = np.diff(act) / DT
    assert slope.max() <= 1.2 + 1e-9
    at_limit = np.abs(slope - 1.2) < 1e-9
    assert at_limit.sum() >= 250  # 0.5 rad at 1.2 rad/s takes ~0.42 s; most of it at the limit
    run = np.flatnonzero(at_limit)
    assert np.all(np.diff(run) == 1)  # one contiguous stretch at constant slope
    # the rack speed state above the limit is clipped in the derivative
    d, _ = A.steer_deriv(sp, 0.0, 5.0, 0.5)
    assert d == 1.2


def test_lock_holds_at_34_deg():
    sp = steer_array(zeta=0.3)  # strong PT2 overshoot that the end stop must absorb
    cmd = np.full(3000, -0.3)
    cmd[50:1500] = 1.0  # beyond the lock: clipped to +lock
    cmd[1500:] = -1.0
    act = A.simulate_actuator(A.ACT_STEER, sp, cmd)
    assert act.max() <= LOCK + 1e-12 and act.min() >= -LOCK - 1e-12
    assert act[1499] == pytest.approx(LOCK, abs=1e-6)
    assert act[-1] == pytest.approx(-LOCK, abs=1e-6)
    # at the lock: outward motion is stopped, inward motion is free
    assert A.steer_deriv(sp, LOCK, 0.5, LOCK)[0] == 0.0
    assert A.steer_deriv(sp, LOCK, -0.5, LOCK)[0] == -0.5
    assert A.steer_deriv(sp, -LOCK, -0.5, -LOCK)[0] == 0.0


def test_steering_command_is_clipped_to_the_lock():
    sp = steer_array()
    _, acc_far = A.steer_deriv(sp, 0.0, 0.0, 5.0)
    _, acc_lock = A.steer_deriv(sp, 0.0, 0.0, LOCK)
    assert acc_far == acc_lock == pytest.approx(400.0 * LOCK)


# ---------------------------------------------------------------------------
# Engine
# ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    "tau, up, dn",
    [
        (-50.0, 1000.0, 3000.0),  # below the table: first entry
        (0.0, 1000.0, 3000.0),
        (50.0, 1000.0, 2500.0),  # halfway 0..100
        (200.0, 3000.0, 5000.0),  # halfway 100..300: 1000 + 0.5*4000, 2000 + 0.5*6000
        (300.0, 5000.0, 8000.0),  # on a breakpoint
        (450.0, 3500.0, 6000.0),  # halfway 300..600
        (700.0, 2000.0, 4000.0),  # above the table: last entry
    ],
)
def test_engine_rate_tables_interpolate(tau, up, dn):
    ep = engine_array(T=1e-3)  # (target - tau)/T far beyond the rate limits
    assert A.engine_rate_limits(ep, tau) == (pytest.approx(up), pytest.approx(dn))
    assert A.engine_deriv(ep, tau, 900.0, 0.0) == pytest.approx(up)  # far above: +rate_up
    assert A.engine_deriv(ep, tau, -100.0, 0.0) == pytest.approx(-dn)  # far below: -rate_down


def test_engine_first_order_inside_the_rate_limit():
    ep = engine_array(T=0.05)
    assert A.engine_deriv(ep, 400.0, 410.0, 0.0) == pytest.approx(10.0 / 0.05)


def test_engine_power_limit():
    ep = engine_array()
    cap = 470e3 / 700.0  # 671.4 Nm
    assert A.engine_target(ep, 900.0, 700.0) == pytest.approx(cap)
    assert A.engine_target(ep, 500.0, 700.0) == 500.0
    assert A.engine_target(ep, 900.0, 50.0) == 900.0  # below idle: 470e3/83.8 > 900
    assert A.engine_target(ep, -500.0, 700.0) == -100.0
    act = A.simulate_actuator(A.ACT_ENGINE, ep, np.full(3000, 900.0), DT, 0, 700.0)
    assert act.max() <= cap + 1e-9
    assert act[-1] == pytest.approx(cap, abs=1e-6)


def test_engine_table_validation():
    with pytest.raises(ParamError):
        engine_array(bps=(0.0, 100.0, 100.0, 600.0))
    with pytest.raises(ParamError):
        engine_array(up=(1000.0, 0.0, 5000.0, 2000.0))
    with pytest.raises(ParamError):
        A.make_engine(0.1, 0.05, -100.0, 900.0, 470e3, 83.8, list(range(9)), [1.0] * 9, [1.0] * 9)


# ---------------------------------------------------------------------------
# Brake
# ---------------------------------------------------------------------------
def test_brake_clipped_to_zero_and_max():
    bp = brake_array(zeta=0.4, tmax=8000.0)
    cmd = np.full(4000, -500.0)  # negative command: nothing happens
    cmd[1000:2500] = 1e5  # far above the hydraulic limit: settles at max, never above
    act = A.simulate_actuator(A.ACT_BRAKE, bp, cmd)
    assert np.all(act[:1000] == 0.0)
    assert act.max() <= 8000.0 + 1e-9 and act.min() >= -1e-9
    assert act[2499] == pytest.approx(8000.0, abs=1e-6)
    assert act[-1] == pytest.approx(0.0, abs=1e-6)


def test_brake_pt2_gain_one():
    bp = brake_array(zeta=0.5)
    cmd = np.full(2000, 500.0)
    cmd[100:] = 600.0
    act = A.simulate_actuator(A.ACT_BRAKE, bp, cmd)
    assert act[-1] == pytest.approx(600.0, abs=1e-6)
    assert A.step_overshoot(act, 500.0, 600.0) == pytest.approx(A.pt2_overshoot(0.5), abs=2e-4)


# ---------------------------------------------------------------------------
# Delay line
# ---------------------------------------------------------------------------
@settings(max_examples=60, deadline=None)
@given(
    values=st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=1, max_size=80),
    n_max=st.integers(0, 40),
    data=st.data(),
)
def test_delay_line_returns_value_pushed_n_steps_ago(values, n_max, data):
    n = data.draw(st.integers(0, n_max))
    fill = -7.5
    buf = A.delay_init(n_max, fill)
    for k, v in enumerate(values):
        out = A.delay_push_pop(buf, v, n)
        assert out == (values[k - n] if k >= n else fill)
        for j in range(min(k, n_max) + 1):
            assert A.delay_peek(buf, j) == values[k - j]


def test_delay_bank_rows_are_independent_and_limits_raise():
    bank = A.delay_bank_init(3, 5, 0.0)
    for k in range(10):
        A.delay_push_pop(bank[A.ACT_STEER], float(k), 2)
        A.delay_push_pop(bank[A.ACT_ENGINE], 100.0 + k, 5)
    assert A.delay_push_pop(bank[A.ACT_STEER], 10.0, 2) == 8.0
    assert A.delay_push_pop(bank[A.ACT_ENGINE], 110.0, 5) == 105.0
    assert A.delay_push_pop(bank[A.ACT_BRAKE], 1.0, 0) == 1.0
    with pytest.raises(ValueError):
        A.delay_push_pop(bank[A.ACT_BRAKE], 1.0, 6)
    A.delay_fill(bank[A.ACT_STEER], 3.0)
    assert A.delay_push_pop(bank[A.ACT_STEER], 9.0, 5) == 3.0


def test_delay_steps_round_to_whole_steps():
    assert A.delay_steps(0.066, 1e-3) == 66
    assert A.delay_steps(0.196, 1e-3) == 196
    assert A.delay_steps(0.0004, 1e-3) == 0
    assert A.delay_steps(0.0006, 1e-3) == 1
    assert A.delay_steps(0.14, 0.01) == 14
    assert A.delay_steps(-0.1, 1e-3) == 0


def test_extra_delay_shifts_the_response_by_whole_steps(vp):
    t = np.arange(0, 3.0, DT)
    cmd = -0.2 + 0.1 * np.sin(2 * np.pi * 0.8 * t)
    sp = A.pack_steering(vp)
    a0 = A.simulate_actuator(A.ACT_STEER, sp, cmd)
    a7 = A.simulate_actuator(A.ACT_STEER, sp, cmd, DT, 7)
    np.testing.assert_array_equal(a7[7:], a0[:-7])


# ---------------------------------------------------------------------------
# Integrators agree (the limits are Lipschitz, no switching)
# ---------------------------------------------------------------------------
def test_rk4_and_dormand_prince_agree_with_limits_active():
    from scipy.integrate import solve_ivp

    sp = steer_array(zeta=0.3)  # rate limit and lock both active on this step
    t_end, u = 1.0, 1.0
    n = int(round(t_end / DT))
    rk4 = A.simulate_actuator(A.ACT_STEER, sp, np.r_[np.full(1, -0.3), np.full(n, u)])
    # simulate_actuator starts in equilibrium with cmd[0] = -0.3 and applies u from t = DT on
    sol = solve_ivp(lambda _t, y: A.steer_deriv(sp, y[0], y[1], u), (0.0, t_end), [-0.3, 0.0],
                    method="RK45", max_step=DT, rtol=1e-9, atol=1e-12, t_eval=np.arange(n) * DT)
    np.testing.assert_allclose(rk4[1:], sol.y[0], atol=1e-5)

    ep = engine_array(T=0.05)
    rk4 = A.simulate_actuator(A.ACT_ENGINE, ep, np.r_[np.full(1, 50.0), np.full(n, 800.0)])
    sol = solve_ivp(lambda _t, y: [A.engine_deriv(ep, y[0], 800.0, 0.0)], (0.0, t_end), [50.0],
                    method="RK45", max_step=DT, rtol=1e-9, atol=1e-9, t_eval=np.arange(n) * DT)
    np.testing.assert_allclose(rk4[1:], sol.y[0], atol=2e-2)  # Nm, kinks of the rate table


# ---------------------------------------------------------------------------
# The metric
# ---------------------------------------------------------------------------
def test_phase_delay_of_a_pure_time_shift():
    t = np.arange(0, 10.0, DT)
    shift = 0.1234
    for f in (0.5, 1.2):
        cmd = np.sin(2 * np.pi * f * t)
        act = np.sin(2 * np.pi * f * (t - shift))
        assert A.phase_delay_peak_to_peak(t, cmd, act) == pytest.approx(shift, abs=1e-5)
    # a band-limited signal with minor wiggles: still the shift
    rng = np.random.default_rng(3)
    from scipy.signal import butter, sosfiltfilt

    y = sosfiltfilt(butter(4, [0.3, 1.5], btype="bandpass", fs=1 / DT, output="sos"), rng.standard_normal(t.size))
    k = int(round(shift / DT))
    assert A.phase_delay_peak_to_peak(t[k:], y[k:], y[:-k]) == pytest.approx(k * DT, abs=1e-6)


def test_phase_delay_ignores_the_first_period_and_unmatched_peaks():
    t = np.arange(0, 6.0, DT)
    cmd = np.sin(2 * np.pi * 1.0 * t)
    act = np.sin(2 * np.pi * 1.0 * (t - 0.2))
    act[:1000] = 0.0  # a wrong start inside the first period is ignored
    assert A.phase_delay_peak_to_peak(t, cmd, act) == pytest.approx(0.2, abs=1e-5)
    assert math.isnan(A.phase_delay_peak_to_peak(t, np.zeros_like(t), act))
    assert math.isnan(A.phase_delay_peak_to_peak(t, cmd, np.zeros_like(t)))


def test_python_twins_of_the_delay_line_set_up_are_the_compiled_ones():
    for d, dt in ((0.0, 1e-3), (-0.01, 1e-3), (0.0665, 1e-3), (0.0665, 0.01), (0.0005, 1e-3), (0.196, 0.01),
                  (0.015, 0.01), (1e-12, 1e-3)):
        assert A.delay_steps_py(d, dt) == A.delay_steps(d, dt)
    a, b = A.delay_bank_init_py(3, 7, 0.25), A.delay_bank_init(3, 7, 0.25)
    assert a.shape == b.shape == (3, 9) and np.array_equal(a, b)
    A.delay_push_pop(a[1], 4.0, 2)
    A.delay_push_pop(b[1], 4.0, 2)
    A.delay_fill_py(a[1], -1.5)
    A.delay_fill(b[1], -1.5)
    assert np.array_equal(a, b) and a[1, 0] == 0.0 and np.all(a[1, 1:] == -1.5)
