"""The drift controller core: mode machine, aborts, friction estimate, closed-loop results."""

from __future__ import annotations

import math

import msgspec
import pytest

from driftgate.bus.messages import InsState, VehicleFeedback
from driftgate.controller.base import make_controller
from driftgate.controller.friction_estimator import RearFrictionEstimator
from driftgate.bus.messages import ControllerMode as Mode
from driftgate.simulator.runner import run
from driftgate.simulator.scenario import apply_overrides, load_scenario
from driftgate.simulator.world import build_world


@pytest.fixture(scope="module")
def world():
    sc = load_scenario("figure8")
    return sc, build_world(sc)


def _ins(t, x, y, psi, V=0.0, beta=0.0, r=0.0, **kw):
    return InsState(
        t_ns=int(t * 1e9), x_m=x, y_m=y, psi_rad=psi, vx_mps=V * math.cos(beta), vy_mps=V * math.sin(beta),
        speed_mps=V, beta_rad=beta, yaw_rate_radps=r, **kw,
    )


def test_standstill_launch_and_stale_input_abort(world):
    sc, w = world
    c = make_controller(w.mission)
    x0, y0, psi0 = w.traj.start_pose
    fb = VehicleFeedback()
    c.reset(_ins(0.0, x0, y0, psi0), fb)
    cmd = c.step(_ins(0.0, x0, y0, psi0), fb)
    assert cmd.mode == Mode.LAUNCH and cmd.engine_torque_nm > 0.0  # pulls away from standstill
    cmd = c.step(_ins(0.01, x0, y0, psi0), fb)
    assert cmd.mode == Mode.LAUNCH
    # INS invalid -> ABORT: no torque, brake, latched
    cmd = c.step(_ins(0.02, x0, y0, psi0, valid=False), fb)
    assert cmd.mode == Mode.ABORT and cmd.engine_torque_nm == 0.0 and cmd.brake_torque_nm > 0.0
    cmd = c.step(_ins(0.03, x0, y0, psi0), fb)
    assert cmd.mode == Mode.ABORT


def test_a_gap_in_the_ins_stream_aborts(world):
    sc, w = world
    c = make_controller(w.mission)
    x0, y0, psi0 = w.traj.start_pose
    fb = VehicleFeedback()
    c.reset(_ins(0.0, x0, y0, psi0), fb)
    c.step(_ins(0.0, x0, y0, psi0), fb)
    assert c.step(_ins(0.2, x0, y0, psi0), fb).mode == Mode.ABORT  # 200 ms without a state


def test_invalid_vehicle_feedback_for_longer_than_50_ms_aborts(world):
    """The gateway marks vehicle/feedback invalid when a frame timed out: 50 ms of it (the INS's
    staleness bound) and the controller stops; a shorter hiccup is ridden out."""
    sc, w = world
    c = make_controller(w.mission)
    x0, y0, psi0 = w.traj.start_pose
    good, bad = VehicleFeedback(drift_mode=2), VehicleFeedback(valid=False, drift_mode=2)  # the car is ACTIVE
    c.reset(_ins(0.0, x0, y0, psi0), good)
    assert c.step(_ins(0.00, x0, y0, psi0), good).mode == Mode.LAUNCH
    for k in range(1, 6):  # invalid at 10..50 ms: 40 ms old at the last step
        assert c.step(_ins(0.01 * k, x0, y0, psi0), bad).mode == Mode.LAUNCH
    assert c.step(_ins(0.06, x0, y0, psi0), good).mode == Mode.LAUNCH  # valid again: the count restarts
    for k in range(7, 13):  # invalid from 70 ms: 50 ms old at 120 ms, not yet beyond the bound
        assert c.step(_ins(0.01 * k, x0, y0, psi0), bad).mode == Mode.LAUNCH
    cmd = c.step(_ins(0.13, x0, y0, psi0), bad)
    assert cmd.mode == Mode.ABORT and cmd.engine_torque_nm == 0.0  # 60 ms of invalid feedback
    assert c.step(_ins(0.14, x0, y0, psi0), good).mode == Mode.ABORT  # latched
    # before the hand-over (the car not in drift mode: no feedback yet, or the ECU's fallback) the
    # controller only runs in the shadow: no feedback is no reason to abort
    c = make_controller(w.mission)
    c.reset(_ins(0.0, x0, y0, psi0), good)
    for k in range(30):
        assert c.step(_ins(0.01 * k, x0, y0, psi0), VehicleFeedback(valid=False)).mode == Mode.LAUNCH


def test_spin_out_aborts_the_drift(world):
    sc, w = world
    c = make_controller(w.mission)
    # place the car on circle 1, in the drift phase, with an unrecoverable sideslip
    i = int(next(k for k in range(w.traj.n) if w.traj.segment[k] == "circle_ccw"))
    x, y, psi = float(w.traj.x[i]), float(w.traj.y[i]), float(w.traj.psi_path[i])
    fb = VehicleFeedback(wheel_speed_rear_radps=40.0)
    c.reset(_ins(0.0, x, y, psi + 0.6, V=12.8, beta=-0.6, r=0.58), fb)
    c.mode = Mode.DRIFT
    cmd = c.step(_ins(0.0, x, y, psi + 0.6, V=12.8, beta=-0.6, r=0.58), fb)
    assert cmd.mode == Mode.DRIFT and cmd.steer_angle_rad < 0.0  # counter-steer in a CCW drift
    cmd = c.step(_ins(0.01, x, y, psi + 1.3, V=12.0, beta=-1.3, r=1.5), fb)
    assert cmd.mode == Mode.ABORT and cmd.engine_torque_nm == 0.0


def test_friction_estimate_from_the_force_balance():
    m, iz, a, b = 2200.0, 4500.0, 1.39, 1.561
    est = RearFrictionEstimator(m, iz, a, b, 0.0, mu_nominal=0.8)
    # steady drift, no yaw acceleration: F_yr = a m a_y / L, F_xr = m a_x + F_yf sin(delta)
    ax, ay, delta, fzr = 1.5, 7.0, -0.4, 11000.0
    for _ in range(300):
        mu = est.update(0.6, ax, ay, 13.0, -0.6, delta, fzr)
    L = a + b
    fyr = a * m * ay / L
    fyf = (m * ay - fyr) / math.cos(delta)
    fxr = m * ax + fyf * math.sin(delta)
    expect = math.hypot(fxr, fyr) / fzr
    assert est.mu_meas == pytest.approx(expect, rel=1e-9)
    assert mu == pytest.approx(min(max(expect, 0.5 * 0.8), 1.2 * 0.8), rel=1e-6)
    # gripping rear axle (small sideslip): no update
    est.reset()
    assert est.update(0.6, 5.0, 9.0, 13.0, -0.05, delta, fzr) == pytest.approx(0.8)


def test_friction_estimate_as_a_surface_scale_against_the_model_force():
    m, iz, a, b = 2200.0, 4500.0, 1.39, 1.561
    ax, ay, delta, fzr = 1.5, 7.0, -0.4, 11000.0
    L = a + b
    fyr = a * m * ay / L
    fyf = (m * ay - fyr) / math.cos(delta)
    f_meas = math.hypot(m * ax + fyf * math.sin(delta), fyr)
    # the model's tyre gives 1/0.9 of the measured force at this state: a 0.9 surface
    est = RearFrictionEstimator(m, iz, a, b, 0.0, mu_nominal=0.8)
    for _ in range(300):
        mu = est.update(0.6, ax, ay, 13.0, -0.6, delta, fzr, f_meas / 0.9)
    assert est.scale == pytest.approx(0.9, rel=1e-9)
    assert mu == pytest.approx(0.9 * 0.8, rel=1e-6)
    # the force magnitude alone (f_meas / F_zr) does not enter: a slip change that
    # moves measured and model force together leaves the estimate where it is
    for _ in range(300):
        mu = est.update(0.6, ax, ay, 13.0, -0.6, delta, fzr * 0.7, f_meas / 0.9)
    assert mu == pytest.approx(0.9 * 0.8, rel=1e-6)
    # clamped to [0.5, 1.2] of the nominal value
    for _ in range(300):
        mu = est.update(0.6, ax, ay, 13.0, -0.6, delta, fzr, f_meas / 0.3)
    assert mu == pytest.approx(0.5 * 0.8, rel=1e-6)
    for _ in range(300):
        mu = est.update(0.6, ax, ay, 13.0, -0.6, delta, fzr, f_meas / 1.5)
    assert mu == pytest.approx(1.2 * 0.8, rel=1e-6)
    # no model force: the force-magnitude reading
    est.reset()
    for _ in range(300):
        mu = est.update(0.6, ax, ay, 13.0, -0.6, delta, fzr)
    assert mu == pytest.approx(min(max(f_meas / fzr, 0.5 * 0.8), 1.2 * 0.8), rel=1e-6)


@pytest.mark.slow
def test_predictor_step_setting_reaches_the_predictor(world):
    """controller.predictor_step: "adaptive" (the default) doubles the predictor's step where the
    wheel-speed mode allows it, "fixed" keeps every 10 ms step; anything else is refused."""
    from driftgate.controller import predictor as P
    from driftgate.controller.drift import DriftController

    sc, w = world
    assert make_controller(w.mission).predictor.stiff_limit == P.STIFF_LIMIT
    fixed = build_world(apply_overrides(sc, ["controller.predictor_step=fixed"]))
    assert make_controller(fixed.mission).predictor.stiff_limit == 0.0
    with pytest.raises(Exception):
        apply_overrides(sc, ["controller.predictor_step=coarse"])
    with pytest.raises(ValueError, match="predictor_step"):
        DriftController(w.mission.vp_model, w.mission.traj, predictor_step="coarse")


def test_figure8_closed_loop_holds_the_figures_reached():
    """Seed 0 of the default figure-eight, pinned ~10 % above what it reaches (e 0.602 m, Δφ 0.074
    rad, β 0.645 rad, overshoot 0.045 rad, RMS sideslip error 0.131 rad with the predictor's adaptive
    step and the slip mapping searched from its previous answer; before them 0.601 m, 0.074, 0.645,
    0.045, 0.131 with the friction estimate
    learnt downwards through the entry's wheel spin; before it 0.605 m, 0.074, 0.645, 0.045, 0.131
    with the path law's k_e 0.55
    / k_ė 1.5 and the entry's uncorrected prediction below 0.2 rad of sideslip on the merged
    transition work and prediction-error correction; the merge before them 0.780 m, 0.079, 0.647,
    0.047, 0.131; before the prediction-error correction 0.675 m, 0.079, 0.646, 0.046, 0.116; before
    the weighted projection, the collapsed thrust range's closest r_dot, the entry's 0.6 flick and
    its 0.7 force feed-forward 0.723 m, 0.089, 0.647, 0.047, 0.118; before the 200 ms horizon, the
    0.90 rear-force margin and the 0.06 rad/s sideslip-integral clamp 0.861 m, 0.083, 0.657, 0.057,
    0.097), far inside the paper's simulation column (2.4 m, 0.41 rad): a regression shows here."""
    res = run(load_scenario("figure8"))
    m = res.metrics
    assert not m["spun_out"] and m["completed"] and not m["aborted"] and not m["recovered"]
    assert m["max_lateral_error_m"] <= 0.67
    assert m["max_heading_error_rad"] <= 0.082
    assert m["max_sideslip_rad"] <= 0.71
    assert m["max_sideslip_overshoot_rad"] <= 0.050
    assert m["sideslip_error_rms_rad"] <= 0.144


@pytest.mark.slow
def test_figure8_worst_seeds_hold_the_figures_reached():
    """The worst of seeds 0-15 (README Table I: `driftgate sweep --scenario figure8 --seeds 16`),
    pinned ~10 % above what they reach: seed 11's lateral error (0.801 m), seed 3's course-angle
    error (0.097 rad, at the entry's end), seed 9's (0.090 rad) and seed 10's sideslip overshoot
    (0.052 rad), with the predictor's adaptive step and the slip mapping searched from its previous
    answer; before them seed 6's 0.771 m (now 0.762 m; seed 11 0.747 m), seed 3's 0.097, seed 9's
    0.090 and seed 10's 0.051 rad. Before the friction estimate learnt downwards through the entry's wheel spin
    (FrictionEstimatorGains.kappa_min) seed 6's 0.788 m, seed 9's 0.104 rad (the one seed above
    issue 9's 0.1 rad: the entry's end on a wet patch, learnt 0.3 s late) and seed 3's 0.0996 rad;
    learnt both ways through the spin seed 3's 0.104 rad. Before k_e 0.55 / k_ė 1.5 and the entry's uncorrected prediction
    (DriftGains.entry_correction) the merge's worst were seed 9's 1.024 m and 0.121 rad and seed
    10's 0.053 rad; before the prediction-error correction seed 12's 0.812 m and 0.056 rad and seed
    9's 0.101 rad; with the entry's 0.6 force feed-forward (entry_ff) seed 7's 0.861 m and seed 9's
    0.104 rad; with the entry's full flick (entry_edge_fraction 1) 0.957 m and 0.106 rad (the
    turn-in); before the weighted projection and the collapsed thrust range's closest r_dot
    (DriftGains.projection_w_phi, collapsed_closest) seed 5's 1.282 m and 0.131 rad, 0.6-1.0 s after
    a figure-eight transition; before the 200 ms horizon, the 0.90 rear-force margin and the 0.06
    rad/s sideslip-integral clamp 1.672 m, 0.142 rad and 0.107 rad."""
    base = load_scenario("figure8")
    ok = lambda m: m["completed"] and not (m["spun_out"] or m["aborted"] or m["recovered"])  # noqa: E731
    m11 = run(apply_overrides(base, ["sim.seed=11"])).metrics
    assert ok(m11) and m11["max_lateral_error_m"] <= 0.88
    m3 = run(apply_overrides(base, ["sim.seed=3"])).metrics
    assert ok(m3) and m3["max_heading_error_rad"] <= 0.105
    m9 = run(apply_overrides(base, ["sim.seed=9"])).metrics
    assert ok(m9) and m9["max_heading_error_rad"] <= 0.099
    m10 = run(apply_overrides(base, ["sim.seed=10"])).metrics
    assert ok(m10) and m10["max_sideslip_overshoot_rad"] <= 0.056


@pytest.mark.slow
def test_goh_baseline_fails_and_the_predictor_saves_circle10():
    assert run(load_scenario("goh-baseline")).metrics["spun_out"]
    assert not run(load_scenario("circle10")).metrics["spun_out"]
    assert run(load_scenario("circle10-nopred")).metrics["spun_out"]


@pytest.mark.slow
def test_latency_without_predictor_becomes_catastrophic():
    base = load_scenario("latency")
    for latency, predictor, spins in ((0.05, False, False), (0.15, False, True), (0.15, True, False)):
        sc = apply_overrides(base, [f"plant.extra_latency_s={latency}", f"controller.predictor={predictor}"])
        assert run(sc).metrics["spun_out"] == spins, (latency, predictor)


@pytest.mark.slow
@pytest.mark.parametrize("latency, beta_max, rms", [(0.25, 0.65, 0.052), (0.3, 0.675, 0.054), (0.5, 0.80, 0.102)])
def test_the_predictor_holds_the_dead_time(latency, beta_max, rms):
    """The latency sweep with the predictor, pinned a few % above what it reaches (max β / RMS
    sideslip error: 250 ms 0.626 / 0.049 rad, 300 ms 0.648 / 0.051, 500 ms 0.774 / 0.098 and the
    run completes, re-measured with k_e 0.55 / k_ė 1.5; the pins kept where they were, below issue
    9's 0.70 rad up to 300 ms; 500 ms 0.772 / 0.097 before them; before the prediction-error correction (the latency schedule's, and the 0.7
    at no latency with the 0.09 rad/s sideslip-integral clamp) 0.704 / 0.068, 0.747 / 0.094, and
    500 ms aborted at β 1.03 rad; 250 ms 0.726 / 0.078 before the 0.90 rear-force margin and the
    0.06 rad/s clamp)."""
    m = run(apply_overrides(load_scenario("latency"), [f"plant.extra_latency_s={latency}"])).metrics
    assert not m["spun_out"] and not m["aborted"] and m["completed"]
    assert m["max_sideslip_rad"] <= beta_max and m["sideslip_error_rms_rad"] <= rms


def test_the_controller_schedules_its_predictor_on_the_latency_it_is_told(world):
    from driftgate.controller.drift import DriftController, DriftGains

    sc, w = world
    vp = w.mission.vp_model
    c0 = DriftController(vp, w.traj)
    assert c0.predictor.correction_gain == 0.7 and c0.latency_schedule.correction_gain == 0.7
    c3 = DriftController(vp, w.traj, horizon_s=0.3, extra_latency_s=0.3)
    assert c3.predictor.correction_gain == pytest.approx(0.7375)
    assert c3.predictor.correction_a == pytest.approx(0.01 / 0.06)
    # the entry's uncorrected prediction (DriftGains.entry_correction) at the car's own dead times
    # only: under a synthetic latency the entry keeps the correction
    assert c0._entry_correction == 0.0 and c3._entry_correction == 1.0
    off = msgspec.structs.replace(DriftGains(), prediction_correction=0.0)
    assert DriftController(vp, w.traj, gains=off).predictor.correction_gain == 0.0
    # the predictor off (the paper's baselines): nothing to correct
    nopred = DriftController(vp, w.traj, predictor=False)
    assert nopred.predictor.predict(0.5, -0.5, 8.0, 30.0, 0.0, 0.0, 0.0, -0.2, 300.0, 0.0, 4.0)[0] == 0.5


def test_ablation_switches_reach_the_controller(world):
    sc, w = world
    sc2 = apply_overrides(sc, ["controller.predictor=false", "controller.brake=false", "controller.dw_constraint=false",
                               "controller.horizon_s=0.1"])
    c = make_controller(build_world(sc2).mission)
    assert c.predictor.enabled is False and c.use_brake is False and c.dw_constraint is False
    assert c.predictor.horizon_s == pytest.approx(0.1)
    c0 = make_controller(build_world(msgspec.structs.replace(sc)).mission)
    assert c0.predictor.enabled and c0.use_brake and c0.dw_constraint


def test_an_abort_in_the_shadow_run_clears_and_one_in_control_latches(world):
    """Before the hand-over the node runs the core in the shadow: a start-up gap in the INS makes
    it ABORT once, then it is cleared (the gateway takes a commanded ABORT for a safe stop). Once
    the car applies ACTIVE, an ABORT stays, invalid feedback or not."""
    from driftgate.bus import messages as bm
    from driftgate.controller.node import ControllerNode

    sc, w = world
    node = ControllerNode(make_controller(w.mission))
    x0, y0, psi0 = w.traj.start_pose
    node.on_feedback(VehicleFeedback(drift_mode=bm.MODE_OFF))  # the ECU's fallback: not ours
    assert node.on_ins(_ins(0.00, x0, y0, psi0))[0].mode == Mode.LAUNCH
    assert node.on_ins(_ins(0.08, x0, y0, psi0))[0].mode == Mode.ABORT  # an 80 ms gap
    assert node.on_ins(_ins(0.09, x0, y0, psi0))[0].mode == Mode.LAUNCH and node.shadow_aborts == 1
    node.on_feedback(VehicleFeedback(drift_mode=bm.MODE_ACTIVE))  # handed over
    assert node.on_ins(_ins(0.10, x0, y0, psi0))[0].mode == Mode.LAUNCH
    assert node.on_ins(_ins(0.20, x0, y0, psi0))[0].mode == Mode.ABORT
    node.on_feedback(VehicleFeedback(drift_mode=bm.MODE_ACTIVE, valid=False))  # a frame timed out
    assert node.on_ins(_ins(0.21, x0, y0, psi0))[0].mode == Mode.ABORT
    node.on_feedback(VehicleFeedback(drift_mode=bm.MODE_SAFE_STOP))  # the gateway's safe stop
    assert node.on_ins(_ins(0.22, x0, y0, psi0))[0].mode == Mode.ABORT and node.shadow_aborts == 1


def _drift_step_by_parts(c, a, ins, fb, m, r, beta, V, omega):
    """The drift step as the Python it was before it became one compiled call (drift.drift_step):
    drift_head, the estimator, the entry's switches, drift_tail and the brake, on the copies a."""
    from driftgate.controller import drift as D, nmi
    from driftgate.controller.brake_control import brake_command
    from driftgate.controller.friction_estimator import friction_update

    g, ra = c.g, c.ref_adapt
    om = c.predictor.omega_present
    phidot_des, rdot_des, r_syn, f_model, mz_model, fzr = D.drift_head(
        c.cp, c.tp, a["fz"], c._ss, c._dr_ds, c._head, a["tail"], a["head_state"], ins.ax_mps2, ins.ay_mps2, m.s,
        m.dbeta_ref_ds, m.e, m.dphi, beta, r, V, m.kappa, m.beta_ref, om, ins.speed_mps, ins.beta_rad,
        ins.yaw_rate_radps, ra.k)
    R = c.vp.wheels.wheel_radius_m
    vx_meas = ins.speed_mps * math.cos(ins.beta_rad)
    kappa_r = (R * om - vx_meas) / max(vx_meas, 1.0)
    mu_r = friction_update(c.mu_est.params, a["fe"], ins.yaw_rate_radps, ins.ax_mps2, ins.ay_mps2, ins.speed_mps,
                           ins.beta_rad, fb.steer_angle_rad, fzr, f_model, fb.brake_torque_nm, mz_model, kappa_r)
    a["ctx"][nmi.N_MUF] = ra.mu_models
    entry = c.mode == Mode.DRIFT_ENTRY
    gripping = entry and abs(beta) < g.entry_ff_beta_rad and omega * R < V * math.cos(beta) * (1.0 + g.kappa_min)
    a["tail"][D.T_ENTRY_FF] = g.entry_ff if gripping else 0.0
    a["ctx"][nmi.N_DEGEN] = 1.0 if g.collapsed_closest and not entry else 0.0
    a["ctx"][nmi.N_EDGE] = g.entry_edge_fraction
    delta, tau, gamma, fxr, omega_des, status = D.drift_tail(
        a["ctx"], c.tp, a["fz"], a["sol"], a["tail"], a["tail_state"], mu_r, V, beta, r, omega, m.beta_ref, m.kappa,
        rdot_des, phidot_des, c._last_delta)
    V_eq = ra.k * m.V_ref
    brake = brake_command(V, V_eq, g.brake.k_brk, g.brake.saturation_nm) if c.use_brake else 0.0
    debug = [rdot_des, phidot_des, a["sol"][nmi.O_RDOT], a["sol"][nmi.O_PHIDOT], status, gamma, omega_des, fxr,
             r_syn, m.beta_ref, m.e, m.dphi, V_eq]
    return (delta, tau, brake), debug


def test_the_compiled_drift_step_is_its_parts(world):
    """drift.drift_step (one numba call) against its parts called one by one from Python, at every
    drift step of the figure-eight (entry, circles, transitions, exit; the friction estimate
    learning): the command, the debug values and every state array it updates, bit for bit."""
    sc, w = world
    c = make_controller(w.mission)
    arrays = {"fz": c.fz, "head_state": c._head_state, "tail": c._tail, "ctx": c.ctx, "sol": c.sol,
              "tail_state": c._tail_state, "fe": c.mu_est.state}
    orig = c._drift_step
    seen = set()

    def checked(ins, fb, m, r, beta, V, omega):
        a = {k: v.copy() for k, v in arrays.items()}
        want, want_debug = _drift_step_by_parts(c, a, ins, fb, m, r, beta, V, omega)
        got = orig(ins, fb, m, r, beta, V, omega)
        assert got == want
        assert c.debug.values.tolist() == want_debug
        for k, v in arrays.items():
            assert v.tobytes() == a[k].tobytes(), k
        seen.add(int(c.mode))
        return got

    c._drift_step = checked
    res = run(sc, controller=c, world=w)
    assert res.metrics["completed"] and seen == {Mode.DRIFT_ENTRY, Mode.DRIFT, Mode.EXIT}
    assert isinstance(c.mu_est.active, bool) and isinstance(c.debug.status, int)
