"""Stanley transitional controller: sign conventions, limits, speed loop, closed loop on a
kinematic bicycle (simple Euler, in this file) along straights, circles and the figure-eight."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from driftgate.mission import trajectory as T
from driftgate.controller.path_matching import MatchResult, PathMatcher
from driftgate.controller.stanley import StanleyController, StanleyGains
from driftgate.vehicle.params import load_params

VP = load_params()
L = VP.chassis.wheelbase_m
A = VP.chassis.cg_to_front_axle_m
LOCK = VP.steering.lock_rad


def ref(e=0.0, psi_ref=0.0, kappa=0.0, V_ref=10.0, a_ref=0.0, seg=T.SEG_APPROACH,
        in_drift=False, done=False) -> MatchResult:
    return MatchResult(s=10.0, e=e, dphi=0.0, kappa=kappa, beta_ref=0.0, r_ref=kappa * V_ref,
                       V_ref=V_ref, psi_ref=psi_ref, idx=0, segment_id=seg, in_drift=in_drift,
                       progress_done=done, a_ref=a_ref)


def fresh(delta0=0.0, **gains) -> StanleyController:
    c = StanleyController(VP, StanleyGains(**gains))
    c.reset(delta=delta0)
    return c


def test_zero_error_gives_feedforward():
    for kappa in (0.0, 1 / 22.0, -1 / 10.0):
        ff = math.atan(L * kappa)
        c = fresh(delta0=ff)
        # on the path, course aligned (yaw = path heading - kinematic sideslip b*kappa),
        # yawing at the path's rate r = kappa V
        psi = 0.3 - (L - A) * kappa
        d, _, _ = c.step(0.0, 0.0, 0.0, psi, 10.0, 0.0, kappa * 10.0, 10.0, ref(psi_ref=0.3, kappa=kappa))
        assert d == pytest.approx(ff, abs=1e-12)


def test_steering_signs_iso():
    # car left of the path (e > 0) -> steer right (negative), and vice versa
    c = fresh()
    d, _, _ = c.step(0.0, 0, 0, 0.0, 10.0, 0.0, 0.0, 10.0, ref(e=1.0))
    assert d < 0.0
    c = fresh()
    d, _, _ = c.step(0.0, 0, 0, 0.0, 10.0, 0.0, 0.0, 10.0, ref(e=-1.0))
    assert d > 0.0
    # pointing left of the path (psi > psi_path) -> steer right
    c = fresh()
    d, _, _ = c.step(0.0, 0, 0, 0.1, 10.0, 0.0, 0.0, 10.0, ref(psi_ref=0.0))
    assert d < 0.0
    # hand value without rate limiting: e = 0.5 m, V = 10 m/s, straight, aligned
    c = fresh(steer_rate_limit_radps=1e9)
    d, _, _ = c.step(0.0, 0, 0, 0.0, 10.0, 0.0, 0.0, 10.0, ref(e=0.5))
    assert d == pytest.approx(-math.atan2(1.5 * 0.5, 1.0 + 10.0))
    # with use_course_angle the heading term uses the course angle: sideslip to the right
    # compensates a yaw to the left (the default uses the yaw angle, checked next)
    c = fresh(steer_rate_limit_radps=1e9, use_course_angle=True)
    beta = -0.05
    d, _, _ = c.step(0.0, 0, 0, 0.05, 10 * math.cos(beta), 10 * math.sin(beta), 0.0, 10.0, ref())
    assert d == pytest.approx(0.0, abs=1e-12)
    c = fresh(steer_rate_limit_radps=1e9)
    d, _, _ = c.step(0.0, 0, 0, 0.05, 10 * math.cos(beta), 10 * math.sin(beta), 0.0, 10.0, ref())
    assert d == pytest.approx(-0.05 - math.atan2(1.5 * A * math.sin(0.05), 11.0))


def test_lock_and_rate_limit():
    c = fresh()
    out = [c.step(0.01 * i, 0, 0, 0.0, 5.0, 0.0, 0.0, 5.0, ref(e=30.0))[0] for i in range(120)]
    rate = StanleyGains().steer_rate_limit_radps
    assert out[0] == pytest.approx(-rate * 0.01)  # first call: default dt = 0.01 s
    assert np.all(np.abs(np.diff(out)) <= rate * 0.01 + 1e-12)
    assert out[-1] == pytest.approx(-LOCK)  # saturates at the 34 deg lock, not beyond
    assert min(out) >= -LOCK - 1e-12
    # dt from the message time stamps: a 50 ms gap allows 5 times the step
    c = fresh()
    c.step(0.0, 0, 0, 0.0, 5.0, 0.0, 0.0, 5.0, ref(e=-30.0))
    d1 = c.last_delta
    d2, _, _ = c.step(0.05, 0, 0, 0.0, 5.0, 0.0, 0.0, 5.0, ref(e=-30.0))
    assert d2 - d1 == pytest.approx(rate * 0.05)
    # no lock override: a larger wish stays clipped even without the rate limit
    c = fresh(steer_rate_limit_radps=1e9)
    assert c.step(0.0, 0, 0, 0, 5.0, 0, 0, 5.0, ref(e=-30.0))[0] == pytest.approx(LOCK)


def test_speed_loop_torque_and_brake():
    m, R, gear, eta = VP.chassis.mass_kg, VP.wheels.wheel_radius_m, VP.drivetrain.drift_gear_ratio, \
        VP.drivetrain.drivetrain_efficiency
    # too slow -> engine torque, no brake; P part: F = m kp dV (+ resistances)
    c = fresh()
    _, tau, brk = c.step(0.0, 0, 0, 0, 8.0, 0, 0, 8.0, ref(V_ref=10.0))
    assert brk == 0.0
    f_res = 0.012 * m * 9.81 + 0.5 * 1.2 * 0.69 * 64.0
    assert tau == pytest.approx((m * 1.0 * 2.0 + f_res) * R / (gear * eta), rel=1e-2)
    # too fast -> engine drag torque first, then front brake
    c = fresh()
    _, tau, brk = c.step(0.0, 0, 0, 0, 12.0, 0, 0, 12.0, ref(V_ref=9.0))
    assert tau == pytest.approx(VP.drivetrain.engine_torque_min_nm) and brk > 0.0
    assert brk <= 2000.0
    # integral action: a persistent small error grows the torque
    c = fresh()
    taus = [c.step(0.01 * i, 0, 0, 0, 9.9, 0, 0, 9.9, ref(V_ref=10.0))[1] for i in range(201)]
    ki = StanleyGains().ki_speed  # 2 s of a 0.1 m/s error: I = ki * 0.1 * 2 [m/s^2]
    assert taus[-1] - taus[0] == pytest.approx(m * ki * 0.1 * 2.0 * R / (gear * eta), rel=1e-6)
    # launch from standstill where V_ref = 0 at s = 0: the reference acceleration pulls away
    c = fresh()
    _, tau, brk = c.step(0.0, 0, 0, 0, 0, 0, 0, 0.0, ref(V_ref=0.0, a_ref=3.0))
    assert tau > 0.0 and brk == 0.0
    c = fresh(use_accel_ff=False)  # even without feed-forward (launch floor speed)
    assert c.step(0.0, 0, 0, 0, 0, 0, 0, 0.0, ref(V_ref=0.0))[1] > 0.0
    # at the end: brake to rest and hold
    c = fresh()
    _, tau, brk = c.step(0.0, 0, 0, 0, 2.0, 0, 0, 2.0, ref(V_ref=0.5, seg=T.SEG_STOP, done=True))
    assert tau == 0.0 and brk == StanleyGains().brake_max_nm
    _, tau, brk = c.step(0.01, 0, 0, 0, 0, 0, 0, 0.0, ref(V_ref=0.0, seg=T.SEG_STOP, done=True))
    assert tau == 0.0 and brk == StanleyGains().brake_hold_nm


def test_gains_struct_is_tunable():
    g = msgspec.convert({"k_e": 2.0, "kp_speed": 0.5}, StanleyGains)
    assert g.k_e == 2.0 and g.kp_speed == 0.5 and g.k_soft_mps == 1.0
    with pytest.raises(msgspec.ValidationError):
        msgspec.convert({"k_typo": 1.0}, StanleyGains)


# ---------------------------------------------------------------------------
# closed loop on a kinematic bicycle (CG reference) + point-mass longitudinal dynamics
# ---------------------------------------------------------------------------
def simulate(tr, x0, y0, psi0, t_max, dt=0.01):
    """Kinematic bicycle at the CG; steering = dead time + PT2 + rate limit + lock with the
    vehicle file's values (the plant's ~140 ms lag); longitudinal point mass."""
    m, R = VP.chassis.mass_kg, VP.wheels.wheel_radius_m
    gear, eta = VP.drivetrain.drift_gear_ratio, VP.drivetrain.drivetrain_efficiency
    st = VP.steering
    wn, zeta = st.natural_frequency_radps, st.damping_ratio
    b = L - A
    pm, ctl = PathMatcher(tr), StanleyController(VP)
    x, y, psi, V, delta, ddelta = x0, y0, psi0, 0.0, 0.0, 0.0
    queue = [0.0] * int(round(st.dead_time_s / dt))
    log = []
    t = 0.0
    while t < t_max:
        beta = math.atan(b * math.tan(delta) / L)
        r = pm.update(x, y, psi + beta if V > 0.5 else psi)
        d_cmd, tau, brk = ctl.step(t, x, y, psi, V * math.cos(beta), V * math.sin(beta),
                                   V * math.cos(beta) * math.tan(delta) / L, V, r)
        log.append((t, r.s, r.e, V, r.V_ref, d_cmd, tau, brk, r.progress_done, x, y))
        queue.append(d_cmd)
        u = queue.pop(0)
        ddelta += (wn * wn * (u - delta) - 2.0 * zeta * wn * ddelta) * dt
        ddelta = min(max(ddelta, -st.rate_limit_radps), st.rate_limit_radps)
        delta = min(max(delta + ddelta * dt, -st.lock_rad), st.lock_rad)
        f = tau * gear * eta / R - 0.012 * m * 9.81 * min(V / 0.5, 1.0) - 0.414 * V * V
        if V > 1e-3:
            f -= brk / R
        elif f < 0.0:
            f = 0.0  # static: brakes and resistance cannot push backwards
        V = max(0.0, V + f / m * dt)
        x += V * math.cos(psi + beta) * dt
        y += V * math.sin(psi + beta) * dt
        psi += V * math.cos(beta) * math.tan(delta) / L * dt
        t += dt
        if r.progress_done and V < 0.02:
            break
    return np.array(log, dtype=float)


COLS = dict(t=0, s=1, e=2, V=3, V_ref=4, delta=5, tau=6, brake=7, done=8, x=9, y=10)


def test_closed_loop_straight_from_standstill_with_offset():
    tr = T.build_trajectory([T.straight(120.0, "approach")], v_cruise_mps=10.0)
    log = simulate(tr, 0.0, 1.0, 0.1, 40.0)
    e, s, V, Vr = (log[:, COLS[k]] for k in ("e", "s", "V", "V_ref"))
    assert e[0] == pytest.approx(1.0)
    settled = s > 30.0
    assert np.all(np.abs(e[settled]) < 0.2)
    assert abs(e[-1]) < 0.02
    # the speed loop follows the acceleration-limited profile and stops at the end
    cruise = (s > 30.0) & (s < 90.0)
    assert np.max(np.abs(V[cruise] - Vr[cruise])) < 1.0
    assert log[-1, COLS["done"]] == 1.0 and V[-1] < 0.05
    assert abs(log[-1, COLS["x"]] - 120.0) < 1.0
    assert log[-1, COLS["brake"]] == StanleyGains().brake_hold_nm


def test_closed_loop_circle_converges():
    R = 20.0
    els = [T.straight(20.0, "approach"), T.clothoid(0.0, 1 / R, 10.0, "return"),
           T.arc(1 / R, 2 * math.pi * R, "return"), T.clothoid(1 / R, 0.0, 10.0, "return"),
           T.straight(40.0, "return")]
    tr = T.build_trajectory(els, v_cruise_mps=9.0)
    log = simulate(tr, -0.5, -0.8, 0.0, 60.0)
    s, e = log[:, COLS["s"]], log[:, COLS["e"]]
    on_arc = (s > 40.0) & (s < 30.0 + 2 * math.pi * R)
    assert np.any(on_arc)
    assert np.all(np.abs(e[on_arc]) < 0.2)
    steady = (s > 60.0) & (s < 30.0 + 2 * math.pi * R)
    assert np.max(np.abs(e[steady])) < 0.05  # course-angle Stanley: no steady CG offset
    assert log[-1, COLS["done"]] == 1.0 and log[-1, COLS["V"]] < 0.05


def test_closed_loop_figure_eight_path_in_grip_returns_to_start():
    """The geometry of the whole figure-eight (crossing, coincident approach/return line) driven
    end to end by Stanley on the kinematic model: checks matcher + controller together."""
    tr = T.figure_eight()
    log = simulate(tr, 0.0, 0.0, 0.0, 80.0)
    s, e = log[:, COLS["s"]], log[:, COLS["e"]]
    assert np.all(np.diff(s) >= 0.0)
    assert np.max(np.abs(e)) < 0.3
    assert log[-1, COLS["done"]] == 1.0 and log[-1, COLS["V"]] < 0.05
    assert math.hypot(log[-1, COLS["x"]], log[-1, COLS["y"]]) < 1.0
