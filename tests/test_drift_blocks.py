"""Unit tests of the drift controller's blocks with hand-derived expectations:
imposed error dynamics, NMI at a drift equilibrium, tangent space, YSPP, TSMmod,
the wheel-speed loop and the brake law."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from driftgate.controller import nmi
from driftgate.controller.brake_control import BRAKE_SATURATION_NM, brake_command
from driftgate.controller.error_dynamics import imposed_error_dynamics, sideslip_integral
from driftgate.controller.slip_mapping import gamma_interval_for_domega, omega_des_tsm, tsm_terms
from driftgate.controller.wheel_speed import wheel_speed_torque
from driftgate.vehicle.equilibrium import drift_equilibrium
from driftgate.vehicle.params import load_params, pack_chassis
from driftgate.vehicle.single_track import axle_loads
from driftgate.vehicle.tire import load_tire

R_CIRCLE = 22.0


@pytest.fixture(scope="module")
def world():
    vp = load_params()
    cp = pack_chassis(vp)
    tp = load_tire(vp=vp)
    eq = drift_equilibrium(R_CIRCLE, -0.6, 1.0, vp=vp, cp=cp, tp=tp)
    return vp, cp, tp, eq


def _context(vp, cp, eq, glo=-0.5 * math.pi, ghi=0.5 * math.pi, tp=None):
    V, beta, r = eq.speed_mps, eq.beta_rad, eq.yaw_rate_radps
    ax = -V * V / R_CIRCLE * math.sin(beta)
    fzf, _ = axle_loads(cp, ax)
    c = vp.chassis
    ctx = nmi.make_context(tp, 0.5 * fzf)
    ctx[nmi.N_A] = c.cg_to_front_axle_m
    ctx[nmi.N_B] = c.cg_to_rear_axle_m
    ctx[nmi.N_IZ] = c.yaw_inertia_kgm2
    ctx[nmi.N_M] = c.mass_kg
    ctx[nmi.N_LOCK] = vp.steering.lock_rad
    ctx[nmi.N_MUFR] = math.hypot(eq.fx_rear_n, eq.fy_rear_n)
    ctx[nmi.N_V] = V
    ctx[nmi.N_BETA] = beta
    ctx[nmi.N_R] = r
    # the single-track equilibrium lumps the axle: both front wheels at half the axle load
    ctx[nmi.N_FZFL] = ctx[nmi.N_FZFR] = 0.5 * fzf
    ctx[nmi.N_MUF] = 1.0
    ctx[nmi.N_GLO] = glo
    ctx[nmi.N_GHI] = ghi
    return ctx


# -- imposed error dynamics --------------------------------------------------------
def test_ied_on_reference_reproduces_the_reference():
    V, kappa, beta_ref = 13.0, 1 / 22.0, -0.6
    phid, rdot, rsyn, phid_ref = imposed_error_dynamics(
        0.0, 0.0, beta_ref, kappa * V, V, kappa, beta_ref, 0.0, 0.0, 0.35, 1.0, 1.6, 3.5, 0.3, 3.0
    )
    assert phid_ref == pytest.approx(kappa * V)  # simplification phi_dot_ref = kappa V
    assert phid == pytest.approx(kappa * V)
    assert rsyn == pytest.approx(kappa * V)  # steady drift: r = phi_dot
    assert rdot == pytest.approx(0.0, abs=1e-12)


def test_ied_hand_values():
    # e = 1 m left of the path, dphi = 0.1, beta 0.05 rad less negative than the reference
    V, kappa = 12.0, 1 / 22.0
    k_e, k_ed, k_b, k_r = 0.35, 1.0, 1.6, 3.5
    e, dphi, beta, beta_ref, r = 1.0, 0.1, -0.55, -0.6, 0.5
    phid, rdot, rsyn, _ = imposed_error_dynamics(
        e, dphi, beta, r, V, kappa, beta_ref, 0.2, 0.1, k_e, k_ed, k_b, k_r, 0.3, 3.0
    )
    phid_hand = kappa * V - (k_e * e + k_ed * V * math.sin(dphi)) / (V * math.cos(dphi))
    rsyn_hand = phid_hand - 0.2 + k_b * (beta - beta_ref)
    assert phid == pytest.approx(phid_hand, rel=1e-12)
    assert rsyn == pytest.approx(rsyn_hand, rel=1e-12)
    assert rdot == pytest.approx(0.1 - k_r * (r - rsyn_hand), rel=1e-12)
    # left of the path -> the course must turn right (smaller course rate)
    assert phid < kappa * V


# -- NMI ------------------------------------------------------------------------------
def test_nmi_returns_the_equilibrium_inputs(world):
    vp, cp, tp, eq = world
    ctx = _context(vp, cp, eq, tp=tp)
    out = np.zeros(nmi.O_SIZE)
    status = nmi.nmi_solve(ctx, tp, 0.0, eq.speed_mps / R_CIRCLE, 0.0, out)
    assert status == nmi.STATUS_INSIDE  # the equilibrium demand lies in the tangent space
    assert out[nmi.O_DELTA] == pytest.approx(eq.steer_rad, abs=1e-8)
    assert out[nmi.O_GAMMA] == pytest.approx(eq.thrust_angle_rad, abs=1e-8)
    assert out[nmi.O_FXR] == pytest.approx(eq.fx_rear_n, rel=1e-6)
    assert out[nmi.O_FYR] == pytest.approx(eq.fy_rear_n, rel=1e-6)
    # NMI1-3 hold at the solution
    fyf = out[nmi.O_FYF]
    a, b, Iz, m = ctx[nmi.N_A], ctx[nmi.N_B], ctx[nmi.N_IZ], ctx[nmi.N_M]
    d, beta, V = out[nmi.O_DELTA], eq.beta_rad, eq.speed_mps
    assert out[nmi.O_FYR] == pytest.approx((a * fyf * math.cos(d) - Iz * 0.0) / b, rel=1e-9)
    f = fyf * math.cos(beta - d) + out[nmi.O_FYR] * math.cos(beta) - out[nmi.O_FXR] * math.sin(beta) - m * V * V / R_CIRCLE
    assert abs(f) < 1e-5 * m * V * V / R_CIRCLE


def test_nmi_solution_reproduces_the_demand_through_the_forward_map(world):
    vp, cp, tp, eq = world
    ctx = _context(vp, cp, eq, tp=tp)
    out = np.zeros(nmi.O_SIZE)
    for rd, pd in [(0.3, 0.62), (-0.5, 0.58), (0.0, 0.63)]:
        status = nmi.nmi_solve(ctx, tp, rd, pd, eq.steer_rad, out)
        assert status == nmi.STATUS_INSIDE
        r_map, p_map = nmi.ts_map(ctx, tp, out[nmi.O_DELTA], out[nmi.O_GAMMA])
        assert r_map == pytest.approx(rd, abs=1e-8)
        assert p_map == pytest.approx(pd, abs=1e-8)


def test_yspp_keeps_rdot_and_moves_phidot_to_the_boundary(world):
    vp, cp, tp, eq = world
    ctx = _context(vp, cp, eq, tp=tp)
    out = np.zeros(nmi.O_SIZE)
    status = nmi.nmi_solve(ctx, tp, 0.2, 5.0, eq.steer_rad, out)  # far too much course rate
    assert status == nmi.STATUS_YSPP
    assert out[nmi.O_RDOT] == pytest.approx(0.2)  # yaw demand kept
    assert out[nmi.O_PHIDOT] < 5.0
    # the projected point is the largest phi_dot on the line r_dot = 0.2 (to grid resolution)
    best = -1e9
    d_lo, d_hi = nmi.steering_domain(ctx)
    for d in np.linspace(d_lo, d_hi, 2001):
        ph, g, _ = nmi._phidot_on_line(ctx, tp, d, 0.2, nmi.delta_offset(ctx))
        if not math.isnan(ph):
            best = max(best, ph)
    assert out[nmi.O_PHIDOT] == pytest.approx(best, abs=2e-3)
    r_map, p_map = nmi.ts_map(ctx, tp, out[nmi.O_DELTA], out[nmi.O_GAMMA])
    assert (r_map, p_map) == pytest.approx((out[nmi.O_RDOT], out[nmi.O_PHIDOT]), abs=1e-9)


def test_unreachable_rdot_takes_the_closest_achievable(world):
    vp, cp, tp, eq = world
    # a narrow thrust-angle range around the equilibrium (as the Delta-omega constraint makes)
    g0 = eq.thrust_angle_rad
    ctx = _context(vp, cp, eq, g0 - 0.05, g0 + 0.05, tp=tp)
    out = np.zeros(nmi.O_SIZE)
    status = nmi.nmi_solve(ctx, tp, 50.0, 0.6, eq.steer_rad, out)
    assert status == nmi.STATUS_CLOSEST
    # the achieved r_dot is the maximum over the box: gamma at its low end, best steering
    d_lo, d_hi = nmi.steering_domain(ctx)
    r_best = max(nmi.ts_map(ctx, tp, d, g0 - 0.05)[0] for d in np.linspace(d_lo, d_hi, nmi.N_GRID))
    assert out[nmi.O_RDOT] == pytest.approx(r_best, rel=1e-9)
    assert out[nmi.O_GAMMA] == pytest.approx(g0 - 0.05, abs=1e-9)


def test_weighted_projection_is_the_closest_point_in_its_metric(world):
    """DriftGains.projection_w_phi: a demand outside goes to the achievable point minimising
    (r_dot - r_dot_des)^2 + (w (phi_dot - phi_dot_des))^2 (to the box grid's resolution); it gives
    up yaw acceleration for course rate where YSPP gives up only course rate; inside, the exact
    inversion is unchanged."""
    vp, cp, tp, eq = world
    ctx = _context(vp, cp, eq, tp=tp)
    out, yspp = np.zeros(nmi.O_SIZE), np.zeros(nmi.O_SIZE)
    rd, pd, w = 0.2, 5.0, 3.0
    assert nmi.nmi_solve(ctx, tp, rd, pd, eq.steer_rad, yspp) == nmi.STATUS_YSPP
    assert nmi.nmi_solve_weighted(ctx, tp, rd, pd, eq.steer_rad, out, w) == nmi.STATUS_YSPP
    J = lambda o: (o[nmi.O_RDOT] - rd) ** 2 + (w * (o[nmi.O_PHIDOT] - pd)) ** 2  # noqa: E731
    assert J(out) < J(yspp)
    assert out[nmi.O_PHIDOT] > yspp[nmi.O_PHIDOT] and out[nmi.O_RDOT] != pytest.approx(rd)
    # no box point on a fine grid is better than the solution by more than the grid's resolution
    d_lo, d_hi = nmi.steering_domain(ctx)
    best = min((nmi.ts_map(ctx, tp, d, g)[0] - rd) ** 2 + (w * (nmi.ts_map(ctx, tp, d, g)[1] - pd)) ** 2
               for d in np.linspace(d_lo, d_hi, 161) for g in np.linspace(-0.5 * math.pi, 0.5 * math.pi, 161))
    assert J(out) <= best * 1.01 + 1e-6
    r_map, p_map = nmi.ts_map(ctx, tp, out[nmi.O_DELTA], out[nmi.O_GAMMA])
    assert (r_map, p_map) == pytest.approx((out[nmi.O_RDOT], out[nmi.O_PHIDOT]), abs=1e-9)
    # inside: the exact inversion, as nmi_solve
    V = eq.speed_mps
    assert nmi.nmi_solve_weighted(ctx, tp, 0.0, V / R_CIRCLE, eq.steer_rad, out, w) == nmi.STATUS_INSIDE
    assert out[nmi.O_DELTA] == pytest.approx(eq.steer_rad, abs=1e-6)


def test_a_collapsed_thrust_range_takes_the_closest_rdot(world):
    """A thrust-angle range collapsed to a point: with N_DEGEN the solve keeps that thrust angle and
    takes the grid steering whose r_dot is closest to the demand (STATUS_COLLAPSED); without it the
    steering domain's edge (the entry's flick), scaled towards zero front slip by N_EDGE."""
    vp, cp, tp, eq = world
    g0 = eq.thrust_angle_rad
    ctx = _context(vp, cp, eq, g0, g0, tp=tp)
    out = np.zeros(nmi.O_SIZE)
    d_lo, d_hi = nmi.steering_domain(ctx)
    theta = nmi.delta_offset(ctx)
    assert nmi.nmi_solve(ctx, tp, 0.5, 0.6, eq.steer_rad, out) == nmi.STATUS_NO_SOLUTION
    edge = d_lo if abs(d_lo - eq.steer_rad) < abs(d_hi - eq.steer_rad) else d_hi
    assert out[nmi.O_DELTA] == pytest.approx(edge)
    ctx[nmi.N_EDGE] = 0.5
    nmi.nmi_solve(ctx, tp, 0.5, 0.6, eq.steer_rad, out)
    assert out[nmi.O_DELTA] == pytest.approx(theta + 0.5 * (edge - theta))
    ctx[nmi.N_DEGEN] = 1.0
    assert nmi.nmi_solve(ctx, tp, 0.5, 0.6, eq.steer_rad, out) == nmi.STATUS_COLLAPSED
    r_all = [nmi.ts_map(ctx, tp, d, g0)[0] for d in np.linspace(d_lo, d_hi, nmi.N_GRID)]
    assert out[nmi.O_RDOT] == pytest.approx(min(r_all, key=lambda r: abs(r - 0.5)), rel=1e-9)
    assert out[nmi.O_GAMMA] == pytest.approx(g0)
    r_map, p_map = nmi.ts_map(ctx, tp, out[nmi.O_DELTA], out[nmi.O_GAMMA])
    assert (r_map, p_map) == pytest.approx((out[nmi.O_RDOT], out[nmi.O_PHIDOT]), abs=1e-9)


def test_steering_domain_is_the_front_tyres_unsaturated_branch(world):
    vp, cp, tp, eq = world
    ctx = _context(vp, cp, eq, tp=tp)
    d_lo, d_hi = nmi.steering_domain(ctx)
    theta = nmi.delta_offset(ctx)
    a_pk = ctx[nmi.N_APEAK]
    # the peak of F_y at the wheel load: F_y slightly off the peak is smaller on both sides
    fz = ctx[nmi.N_FZFL]
    from driftgate.vehicle.tire import mf_fy_pure
    assert mf_fy_pure(tp, fz, a_pk, 0.0, 1.0) > mf_fy_pure(tp, fz, a_pk + 0.01, 0.0, 1.0)
    assert mf_fy_pure(tp, fz, a_pk, 0.0, 1.0) > mf_fy_pure(tp, fz, a_pk - 0.01, 0.0, 1.0)
    assert d_lo == pytest.approx(max(-vp.steering.lock_rad, theta - a_pk))
    assert d_hi == pytest.approx(min(vp.steering.lock_rad, theta + a_pk))
    # the drift equilibrium's counter-steer lies inside
    assert d_lo < eq.steer_rad < d_hi


def test_no_solution_is_reported(world):
    vp, cp, tp, eq = world
    ctx = _context(vp, cp, eq, tp=tp)
    ctx[nmi.N_MUFR] = 0.0
    out = np.zeros(nmi.O_SIZE)
    assert nmi.nmi_solve(ctx, tp, 0.0, 0.6, -0.3, out) == nmi.STATUS_NO_SOLUTION
    assert out[nmi.O_DELTA] == pytest.approx(-0.3)


def test_tangent_space_boundary_contains_images_of_the_box_corners(world):
    vp, cp, tp, eq = world
    g0 = eq.thrust_angle_rad
    ctx = _context(vp, cp, eq, g0 - 0.3, g0 + 0.3, tp=tp)
    n = 16
    edges = np.zeros((4 * n, 2))
    fold = np.zeros((n, 2))
    nmi.tangent_space_boundary(ctx, tp, n, edges, fold)
    d_lo, d_hi = nmi.steering_domain(ctx)
    for k, (d, g) in enumerate([(d_lo, g0 - 0.3), (d_hi, g0 - 0.3), (d_hi, g0 + 0.3), (d_lo, g0 + 0.3)]):
        np.testing.assert_allclose(edges[k * n], nmi.ts_map(ctx, tp, d, g), rtol=1e-12)
    # the equilibrium point (0, V/R) lies inside the closed polyline (winding number)
    p = np.array([0.0, eq.speed_mps / R_CIRCLE])
    total = 0.0
    for i in range(len(edges)):
        a0 = math.atan2(edges[i, 1] - p[1], edges[i, 0] - p[0])
        a1 = math.atan2(edges[(i + 1) % len(edges), 1] - p[1], edges[(i + 1) % len(edges), 0] - p[0])
        total += (a1 - a0 + math.pi) % (2 * math.pi) - math.pi
    assert abs(abs(total) - 2 * math.pi) < 1e-6


# -- tyre slip mapping ---------------------------------------------------------------
def test_tsm_reduces_to_goh_per_wheel_formula_when_one_rear_load_is_zero():
    V, beta, r, b, t, R, gamma = 13.0, -0.6, 0.6, 1.56, 1.66, 0.36, 0.8
    # all load on the right rear: Goh's omega_des,RR with the wheel centre at y = -t/2
    goh_rr = ((V * math.cos(beta) + r * t / 2) - (V * math.sin(beta) - b * r) / math.tan(gamma)) / R
    assert omega_des_tsm(gamma, V, beta, r, b, t, R, 0.0, 5000.0) == pytest.approx(goh_rr, rel=1e-12)
    goh_rl = ((V * math.cos(beta) - r * t / 2) - (V * math.sin(beta) - b * r) / math.tan(gamma)) / R
    assert omega_des_tsm(gamma, V, beta, r, b, t, R, 5000.0, 0.0) == pytest.approx(goh_rl, rel=1e-12)
    # equal loads: the axle-centre formula (first two terms of TSMmod)
    mid = (V * math.cos(beta) - (V * math.sin(beta) - b * r) / math.tan(gamma)) / R
    assert omega_des_tsm(gamma, V, beta, r, b, t, R, 4000.0, 4000.0) == pytest.approx(mid, rel=1e-12)


@settings(max_examples=200, deadline=None)
@given(
    st.floats(0.1, 1.4), st.floats(1.0, 30.0), st.floats(-0.9, -0.05), st.floats(0.05, 1.5),
    st.floats(0.5, 15.0), st.floats(0.0, 6000.0), st.floats(0.0, 6000.0),
)
def test_domega_interval_contains_exactly_the_admissible_gammas(gamma, omega_off, beta, r, dw, fzl, fzr):
    V, b, t, R = 13.0, 1.56, 1.66, 0.36
    if fzl + fzr <= 0:
        fzl = fzr = 1.0
    A, B = tsm_terms(V, beta, r, b, t, R, fzl, fzr)
    omega = A + omega_off  # a spinning rear axle (driving branch)
    lo, hi = gamma_interval_for_domega(omega, dw, V, beta, r, b, t, R, fzl, fzr)
    assert lo <= hi
    w = omega_des_tsm(gamma, V, beta, r, b, t, R, fzl, fzr)
    inside = lo - 1e-12 <= gamma <= hi + 1e-12
    if abs(abs(w - omega) - dw) > 1e-6 * max(1.0, dw):  # away from the interval's edge
        assert inside == (abs(w - omega) <= dw)


def test_sideslip_integral_hand_values():
    # one 10 ms step of a 0.1 rad under-drift (beta 0.5 vs beta_ref 0.6): x = -0.1 * 0.01, dr = 0.5 x
    x, dr = sideslip_integral(0.0, 0.5, 0.6, 0.0, 0.01, 0.5, 0.08)
    assert x == pytest.approx(-1e-3) and dr == pytest.approx(-5e-4)
    # clamp: |k_i x| <= 0.08 rad/s -> |x| <= 0.16 rad s
    x, dr = sideslip_integral(0.159, 1.6, 0.6, 0.0, 0.01, 0.5, 0.08)
    assert x == pytest.approx(0.16) and dr == pytest.approx(0.08)
    x, dr = sideslip_integral(-0.159, -0.4, 0.6, 0.0, 0.01, 0.5, 0.08)
    assert x == pytest.approx(-0.16) and dr == pytest.approx(-0.08)
    # frozen while the reference sideslip moves (|beta_dot_ref| >= 0.05 rad/s): x kept, still applied
    x, dr = sideslip_integral(0.03, 0.0, 0.6, -0.3, 0.01, 0.5, 0.08)
    assert x == 0.03 and dr == pytest.approx(0.015)
    # off: no state, no contribution
    assert sideslip_integral(0.03, 0.5, 0.6, 0.0, 0.01, 0.0, 0.08) == (0.0, 0.0)


def test_default_gains_sideslip_integral_and_path_stiffness():
    from driftgate.controller.drift import DriftGains

    g = DriftGains()
    assert (g.k_beta_i, g.beta_i_limit_radps, g.ied.k_e, g.ied.k_edot) == (0.5, 0.09, 0.55, 1.5)
    assert (g.entry_correction, g.entry_correction_beta_rad) == (0.0, 0.2)
    # the clamp, the NMI's rear-force margin and the prediction-error correction are tuned together
    # (DriftGains' comments)
    assert g.rear_force_margin == 0.90 and g.prediction_correction == 0.7


def test_latency_schedule_hand_values_and_identity_at_zero_latency():
    """The schedule on the model's synthetic dead time (LatencyScheduleGains): at L = 0 (every
    mission but the latency sweep) exactly the unscheduled value (DriftGains.prediction_correction),
    beyond it the prediction-error correction's weight moves linearly to 0.75 at L = 0.4 s."""
    from driftgate.controller.drift import DriftGains, LatencyScheduleGains, latency_schedule

    dg = DriftGains()
    g = dg.latency
    assert (g.correction_gain, g.correction_full_latency_s, g.correction_filter_s) == (0.75, 0.4, 0.05)
    for base in (0.0, 0.3, 0.7, 1.0):
        assert latency_schedule(g, 0.0, base).correction_gain == base  # bit for bit
    # today's default base 0.7: 0.7 + 0.05 min(L / 0.4, 1)
    for lat, w in ((0.1, 0.7125), (0.2, 0.725), (0.25, 0.73125), (0.3, 0.7375), (0.4, 0.75), (0.5, 0.75)):
        assert latency_schedule(g, lat, dg.prediction_correction).correction_gain == pytest.approx(w, abs=1e-12), lat
    # without a base (the latency sweep's first schedule): 0.75 min(L / 0.4, 1)
    for lat, w in ((0.1, 0.1875), (0.2, 0.375), (0.3, 0.5625), (0.4, 0.75), (0.5, 0.75)):
        assert latency_schedule(g, lat).correction_gain == pytest.approx(w, abs=1e-12), lat
    assert latency_schedule(LatencyScheduleGains(correction_full_latency_s=0.0), 0.05).correction_gain == 0.75
    assert latency_schedule(LatencyScheduleGains(correction_gain=0.0), 0.5).correction_gain == 0.0


# -- wheel-speed loop and brake -------------------------------------------------------
def test_wheel_speed_torque_hand_value_and_limits():
    R, Ir, eta, G = 0.36, 15.0, 0.92, 9.1
    tau = wheel_speed_torque(45.0, 2.0, 43.0, 5000.0, R, Ir, eta, G, 6.0, -100.0, 900.0, 470e3, 83.8)
    assert tau == pytest.approx((R * 5000.0 + Ir * (2.0 + 6.0 * 2.0)) / (eta * G), rel=1e-12)
    assert wheel_speed_torque(200.0, 0.0, 43.0, 5e4, R, Ir, eta, G, 6.0, -100.0, 900.0, 470e3, 83.8) == 900.0
    # power limit at omega_e = G * 80 rad/s = 728 rad/s
    hi = wheel_speed_torque(200.0, 0.0, 80.0, 5e4, R, Ir, eta, G, 6.0, -100.0, 900.0, 470e3, 83.8)
    assert hi == pytest.approx(470e3 / (G * 80.0))
    assert wheel_speed_torque(0.0, 0.0, 43.0, -5e4, R, Ir, eta, G, 6.0, -100.0, 900.0, 470e3, 83.8) == -100.0


@given(st.floats(-50, 80, allow_nan=False), st.floats(0, 40), st.floats(0, 5000))
def test_brake_law_and_saturation(V, V_eq, k):
    tb = brake_command(V, V_eq, k)
    assert 0.0 <= tb <= BRAKE_SATURATION_NM
    if V <= V_eq:
        assert tb == 0.0
    else:
        assert tb == pytest.approx(min(k * (V - V_eq), BRAKE_SATURATION_NM))


def test_brake_hand_values():
    assert brake_command(14.0, 13.0, 1500.0) == 1500.0
    assert brake_command(16.0, 13.0, 1500.0) == 2000.0
    assert brake_command(12.0, 13.0, 1500.0) == 0.0
    assert brake_command(float("nan"), 13.0, 1500.0) == 0.0


def test_mf_slip_mapping_inverts_the_rear_force_direction(world):
    from driftgate.controller.slip_mapping import gamma_interval_mf, omega_des_mf, rear_axle, rear_force_angle

    vp, cp, tp, eq = world
    V, beta, r = eq.speed_mps, eq.beta_rad, eq.yaw_rate_radps
    b, t, R = vp.chassis.cg_to_rear_axle_m, vp.chassis.track_rear_m, vp.wheels.wheel_radius_m
    for fzl, fzr in ((5000.0, 5000.0), (3000.0, 7000.0)):
        ra = rear_axle(V, beta, r, b, t, R, fzl, fzr, tp, 1.0, 1.0)
        for gamma in (0.5, 0.8, 1.1):
            w = omega_des_mf(gamma, ra, tp)
            g, mag = rear_force_angle(w, V, beta, r, b, t, R, fzl, fzr, tp, 1.0, 1.0)
            assert g == pytest.approx(gamma, abs=1e-7)
            assert mag > 0.5 * (fzl + fzr)  # a saturated (sliding) rear axle
        # the angle falls with wheel speed, so the Delta-omega interval is ordered and exact
        w0 = omega_des_mf(0.8, ra, tp)
        lo, hi = gamma_interval_mf(w0, 5.0, ra, tp)
        assert lo < 0.8 < hi
        assert rear_force_angle(w0 + 5.0, V, beta, r, b, t, R, fzl, fzr, tp, 1.0, 1.0)[0] == pytest.approx(lo)
    # at the single-track equilibrium (axle-lumped loads) the mapping gives the equilibrium wheel speed
    fz = 0.5 * eq.fz_rear_n
    w = omega_des_mf(eq.thrust_angle_rad, rear_axle(V, beta, r, b, 0.0, R, fz, fz, tp, 1.0, 1.0), tp)
    assert w == pytest.approx(eq.wheel_speed_radps, rel=1e-4)


def test_mf_slip_mapping_from_a_guess_finds_the_same_root(world):
    """omega_des_mf with the previous period's answer as a guess: the bracket around it when it holds
    the root, the whole range when it does not (a far guess, one outside the range, a target beyond
    the range's angles): the same wheel speed to the solve's tolerance."""
    from driftgate.controller.slip_mapping import axle_omega_range, omega_des_mf, omega_range_mf, rear_axle, rear_force_angle

    vp, cp, tp, eq = world
    V, beta, r = eq.speed_mps, eq.beta_rad, eq.yaw_rate_radps
    b, t, R = vp.chassis.cg_to_rear_axle_m, vp.chassis.track_rear_m, vp.wheels.wheel_radius_m
    lo, hi = omega_range_mf(V, beta, R, t, r, 1.0)
    for fzl, fzr in ((5000.0, 5000.0), (3000.0, 7000.0)):
        ra = rear_axle(V, beta, r, b, t, R, fzl, fzr, tp, 1.0, 1.0)
        assert axle_omega_range(ra) == (lo, hi)
        for gamma in (0.5, 0.8, 1.1, -0.5, 3.0):
            w0 = omega_des_mf(gamma, ra, tp)
            for guess in (w0, w0 + 0.4, w0 - 0.9, w0 + 5.0, lo - 1.0, hi + 1.0, -1.0):
                w = omega_des_mf(gamma, ra, tp, guess, 1.0)
                assert w == pytest.approx(w0, abs=2e-6)
                if lo < w0 < hi:
                    assert rear_force_angle(w, V, beta, r, b, t, R, fzl, fzr, tp, 1.0, 1.0)[0] == pytest.approx(gamma, abs=1e-7)
    # without a guess (dw = 0) the function is the cold solve itself
    ra = rear_axle(V, beta, r, b, t, R, 5000.0, 5000.0, tp, 1.0, 1.0)
    assert omega_des_mf(0.8, ra, tp, 30.0, 0.0) == omega_des_mf(0.8, ra, tp)


@settings(max_examples=200, deadline=None)
@given(V=st.floats(0.0, 30.0), beta=st.floats(-1.2, 1.2), r=st.floats(-2.5, 2.5),
       fzl=st.one_of(st.floats(-100.0, 9000.0), st.sampled_from([0.0])), fzr=st.floats(0.0, 9000.0),
       mu=st.floats(-0.1, 1.3), omegas=st.lists(st.floats(-5.0, 120.0), min_size=1, max_size=6))
def test_the_rear_axle_at_a_state_is_the_state_functions_bit_for_bit(world, V, beta, r, fzl, fzr, mu, omegas):
    """rear_axle_at + axle_forces / axle_force_angle / axle_omega_range (the drift step's sweeps over
    the wheel speed at the predicted state) give exactly what the state-argument functions give."""
    from driftgate.controller.slip_mapping import (
        _rear_axle_forces, axle_force_angle, axle_forces, axle_omega_range, omega_range_mf, rear_axle,
        rear_force_angle)

    vp, cp, tp, eq = world
    b, t, R = vp.chassis.cg_to_rear_axle_m, vp.chassis.track_rear_m, vp.wheels.wheel_radius_m
    ra = rear_axle(V, beta, r, b, t, R, fzl, fzr, tp, mu, 1.0)
    assert axle_omega_range(ra) == omega_range_mf(V, beta, R, t, r, 1.0)
    for w in omegas:
        got = axle_forces(w, ra, tp) + axle_force_angle(w, ra, tp)
        want = _rear_axle_forces(w, V, beta, r, b, t, R, fzl, fzr, tp, mu, 1.0) + \
            rear_force_angle(w, V, beta, r, b, t, R, fzl, fzr, tp, mu, 1.0)
        assert all(x == y or (math.isnan(x) and math.isnan(y)) for x, y in zip(got, want)), (got, want)


def test_mf_rear_force_magnitude_at_the_equilibrium_is_the_friction_circle(world):
    """rear_force="mf": the NMI's rear force magnitude is the MF rear axle's at the state;
    at the drift equilibrium (surface scale 1) it is the equilibrium's |F_r|, so the NMI
    context equals the paper's friction circle there and returns the equilibrium inputs."""
    from driftgate.controller.slip_mapping import rear_force_angle

    vp, cp, tp, eq = world
    V, beta, r = eq.speed_mps, eq.beta_rad, eq.yaw_rate_radps
    b, R = vp.chassis.cg_to_rear_axle_m, vp.wheels.wheel_radius_m
    fz = 0.5 * eq.fz_rear_n
    g, mag = rear_force_angle(eq.wheel_speed_radps, V, beta, r, b, 0.0, R, fz, fz, tp, 1.0, 1.0)
    assert mag == pytest.approx(math.hypot(eq.fx_rear_n, eq.fy_rear_n), rel=1e-4)
    assert g == pytest.approx(eq.thrust_angle_rad, abs=1e-4)
    ctx = _context(vp, cp, eq, tp=tp)
    ctx[nmi.N_MUFR] = mag
    sol = np.zeros(nmi.O_SIZE)
    status = nmi.nmi_solve(ctx, tp, 0.0, V / R_CIRCLE, eq.steer_rad, sol)
    assert status == nmi.STATUS_INSIDE
    assert sol[nmi.O_DELTA] == pytest.approx(eq.steer_rad, abs=1e-4)
    assert sol[nmi.O_GAMMA] == pytest.approx(eq.thrust_angle_rad, abs=1e-4)


def test_weighted_projection_searches_the_grid_it_states(world):
    """nmi_solve_weighted's search (its thrust-angle terms computed once per grid angle, per
    steering row only the interval of thrust angles whose r_dot term alone is below the best found
    scanned) against the plain evaluation at every point of the N_GRID x N_GRID box grid: the same
    image point, to the last bit, and as the solution the grid point itself, an exact preimage (the
    model maps it to that image; a fresh solve for it finds the same steering to 1e-9 rad)."""
    vp, cp, tp, eq = world
    w = 3.0
    found = 0
    for rd, pd in ((0.2, 5.0), (-3.0, 0.2), (4.0, -1.0), (1.0, 2.0)):
        ctx = _context(vp, cp, eq, tp=tp)
        out = np.zeros(nmi.O_SIZE)
        nmi.nmi_solve_weighted(ctx, tp, rd, pd, eq.steer_rad, out, w)
        ref = np.zeros(nmi.O_SIZE)
        ctx2 = _context(vp, cp, eq, tp=tp)
        nmi.nmi_solve(ctx2, tp, rd, pd, eq.steer_rad, ref)
        best = (ref[nmi.O_RDOT] - rd) ** 2 + (w * (ref[nmi.O_PHIDOT] - pd)) ** 2
        d_lo, d_hi = nmi.steering_domain(ctx2)
        step = (d_hi - d_lo) / (nmi.N_GRID - 1)
        glo, ghi, F, beta = ctx2[nmi.N_GLO], ctx2[nmi.N_GHI], ctx2[nmi.N_MUFR], ctx2[nmi.N_BETA]
        V = max(ctx2[nmi.N_V], nmi.V_FLOOR)
        point = None
        for k in range(nmi.N_GRID):
            d = d_lo + k * step
            fyf = ctx2[nmi.N_FY0 + k]
            for jg in range(nmi.N_GRID):
                g = glo + (ghi - glo) * jg / (nmi.N_GRID - 1)
                r_ = (ctx2[nmi.N_A] * fyf * math.cos(d) - ctx2[nmi.N_B] * F * math.sin(g)) / ctx2[nmi.N_IZ]
                p_ = (fyf * math.cos(d - beta) + F * math.sin(g - beta)) / (ctx2[nmi.N_M] * V)
                J = (r_ - rd) ** 2 + (w * (p_ - pd)) ** 2
                if J < best:
                    best, point = J, (r_, p_, d, g)
        if point is None:  # no grid point beats YSPP's: its solution stands
            assert np.array_equal(out, ref)
            continue
        found += 1
        assert out[nmi.O_RDOT] == point[0] and out[nmi.O_PHIDOT] == point[1]
        assert out[nmi.O_DELTA] == point[2] and out[nmi.O_GAMMA] == point[3]
        assert out[nmi.O_STATUS] == nmi.STATUS_YSPP
        assert nmi.ts_map(ctx2, tp, point[2], point[3]) == pytest.approx((point[0], point[1]), rel=1e-12, abs=1e-9)
        nmi.nmi_solve(ctx2, tp, point[0], point[1], point[2], ref)
        assert ref[nmi.O_DELTA] == pytest.approx(point[2], abs=1e-9)
        assert ref[nmi.O_GAMMA] == pytest.approx(point[3], abs=1e-9)
    assert found >= 2  # the search moved the solution in most of the cases


@settings(max_examples=300, deadline=None)
@given(
    terms=st.lists(st.floats(-1e5, 1e5), min_size=nmi.N_GRID, max_size=nmi.N_GRID),
    af=st.floats(-1e5, 1e5),
    iz=st.floats(1.0, 1e4),
    rdot_des=st.floats(-50.0, 50.0),
    j_best=st.floats(0.0, 1e3),
)
def test_improving_range_is_exactly_the_points_below_the_best(terms, af, iz, rdot_des, j_best):
    """nmi._improving_range against every point: with the thrust-angle terms non-decreasing over the
    grid (nmi_solve_weighted checks it), the interval it returns holds exactly the grid angles whose
    r_dot term (the search's own expression) is below j_best."""
    ctx = np.zeros(nmi.N_SIZE)
    ctx[nmi.N_WR0:nmi.N_WR0 + nmi.N_GRID] = np.sort(np.asarray(terms))
    lo, hi = nmi._improving_range(ctx, af, iz, rdot_des, j_best, nmi.N_GRID)
    below = [jg for jg in range(nmi.N_GRID) if ((af - ctx[nmi.N_WR0 + jg]) / iz - rdot_des) ** 2 < j_best]
    assert list(range(lo, hi)) == below
