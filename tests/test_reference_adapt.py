"""The friction-adaptive reference (issue 9): its equations against hand-derived values, the
friction estimator's force balance with the front brake, the mission's equilibrium table, the
plant's step in friction, and that no plant value reaches the controller."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from driftgate.controller.base import make_controller
from driftgate.controller.friction_estimator import FrictionEstimatorGains, RearFrictionEstimator
from driftgate.controller.path_matching import MatchResult
from driftgate.controller.reference_adapt import (
    ReferenceAdapter,
    ReferenceAdaptGains,
    ScaledReference,
    interp_table,
)
from driftgate.mission import build as B
from driftgate.simulator.scenario import apply_overrides, load_scenario, override_keys


# --- the equations -------------------------------------------------------------------------------
def test_interp_table_is_piecewise_linear_and_held_outside():
    xs, ys = (0.5, 1.0, 1.5), (2.0, 4.0, 5.0)
    assert interp_table(0.75, xs, ys) == pytest.approx(3.0)
    assert interp_table(1.25, xs, ys) == pytest.approx(4.5)
    assert interp_table(1.0, xs, ys) == pytest.approx(4.0)
    assert interp_table(0.1, xs, ys) == 2.0 and interp_table(9.0, xs, ys) == 5.0


def test_speed_scale_is_the_ratio_of_equilibrium_speeds():
    # table V_eq(0.5) = 5, V_eq(1.0) = 10: prior 1.0 -> k(0.75) = 7.5 / 10
    ra = ReferenceAdapter(1.0, mu_grid=(0.5, 1.0), v_grid=(5.0, 10.0))
    assert ra.scale(0.75) == pytest.approx(0.75)
    assert ra.scale(1.0) == 1.0 and ra.k == 1.0 and ra.mu_plan == 1.0
    # prior 0.75: k(1.0) = 10 / 7.5
    assert ReferenceAdapter(0.75, mu_grid=(0.5, 1.0), v_grid=(5.0, 10.0)).scale(1.0) == pytest.approx(4.0 / 3.0)
    # no table: the equilibrium's scaling law V ~ sqrt(mu)
    assert ReferenceAdapter(1.0).scale(0.81) == pytest.approx(0.9)


def test_mu_plan_is_a_filtered_rate_limited_estimate():
    # T = 0.09 s, dt = 0.01 s: filter weight 0.01 / (0.01 + 0.09) = 0.1; rates 0.15 / 0.06 per s
    g = ReferenceAdaptGains(time_constant_s=0.09, rate_down_per_s=0.15, rate_up_per_s=0.06, prior_band=0.0)
    ra = ReferenceAdapter(1.0, gains=g)
    ra.update(0.5, True)
    assert ra.mu_f == pytest.approx(0.95)  # 1 + 0.1 (0.5 - 1)
    assert ra.mu_plan == pytest.approx(1.0 - 0.0015)  # the fall limited to 0.15 * 0.01
    assert ra.k == pytest.approx(math.sqrt(0.9985))
    ra.update(0.5, False)  # the estimator did not measure: the filter holds, the plan keeps moving
    assert ra.mu_f == pytest.approx(0.95) and ra.mu_plan == pytest.approx(1.0 - 0.003)
    for _ in range(10_000):
        ra.update(0.5, True)
    assert ra.mu_plan == pytest.approx(0.5)
    ra.update(1.5, True)  # on the way up: 0.06 * 0.01 at most
    assert ra.mu_f == pytest.approx(0.6) and ra.mu_plan == pytest.approx(0.5006)
    ra.mu_f = ra.mu_plan + 1e-4  # a small difference is taken whole
    ra.update(ra.mu_f, False)
    assert ra.mu_plan == ra.mu_f


def test_the_plan_keeps_the_prior_inside_its_band_and_the_models_inside_theirs():
    # prior 1.0, band 0.06: mu_f = 0.97 -> target 1.0; mu_f = 0.80 -> target 0.86; mu_f = 1.10 -> 1.04
    g = ReferenceAdaptGains(time_constant_s=0.0, rate_down_per_s=1e3, rate_up_per_s=1e3, prior_band=0.06,
                            models_band=0.08)
    ra = ReferenceAdapter(1.0, gains=g)
    ra.update(0.97, True)
    assert ra.mu_f == pytest.approx(0.97) and ra.mu_plan == 1.0 and ra.k == 1.0
    ra.update(0.80, True)
    assert ra.mu_plan == pytest.approx(0.86)
    # the front tyre and predictor models: a further band of 0.08 on the plan -> 0.94
    assert ra.mu_models == pytest.approx(0.94) and ra.mu_predictor == pytest.approx(0.94)
    ra.update(1.10, True)
    assert ra.mu_plan == pytest.approx(1.04) and ra.mu_models == 1.0
    off = ReferenceAdapter(1.0, gains=msgspec.structs.replace(g, models=False))
    off.update(0.5, True)
    assert off.mu_plan == pytest.approx(0.56) and off.mu_models == 1.0
    front_only = ReferenceAdapter(1.0, gains=msgspec.structs.replace(g, models_predictor=False))
    front_only.update(0.5, True)
    assert front_only.mu_models == pytest.approx(0.64) and front_only.mu_predictor == 1.0


def test_the_plan_waits_for_a_measurement_and_learns_faster_on_an_unknown_surface():
    g = ReferenceAdaptGains(time_constant_s=0.0, prior_band=0.0, rate_up_per_s=0.06, rate_up_learn_per_s=0.3,
                            learn_s=0.02)
    ra = ReferenceAdapter(1.0, mu_start=0.7, gains=g)
    ra.update(0.9, False)
    assert ra.mu_plan == 0.7 and ra.mu_f == 0.7  # nothing measured: the plan stays at mu_start
    assert ra.mu_models == 1.0  # and the models keep the prior
    ra.update(0.9, True)  # learning: 0.3 * 0.01
    assert ra.mu_f == 0.9 and ra.mu_plan == pytest.approx(0.703)
    ra.update(0.9, True)
    assert ra.mu_plan == pytest.approx(0.706)
    ra.update(0.9, True)  # measured 0.03 s > learn_s: the normal rate 0.06 * 0.01
    assert ra.mu_plan == pytest.approx(0.7066)
    known = ReferenceAdapter(1.0, gains=g)
    known.update(1.2, True)  # a known surface never learns fast
    assert known.mu_plan == pytest.approx(1.0006)


def test_unknown_surface_starts_conservative_and_disabled_keeps_the_prior():
    ra = ReferenceAdapter(1.0, mu_start=0.64)
    assert ra.mu_plan == 0.64 and ra.k == pytest.approx(0.8)
    assert ra.k_grip == pytest.approx(0.8) and ra.grip_scale == pytest.approx(0.64)
    ra.mu_plan = 1.2
    ra.k = ra.scale(1.2)
    assert ra.k > 1.0 and ra.k_grip == 1.0 and ra.grip_scale == 1.0  # never faster than planned outside the drift
    off = ReferenceAdapter(1.0, mu_start=0.64, gains=ReferenceAdaptGains(enabled=False))
    assert off.update(0.3, True) == 1.0 and off.mu_plan == 1.0


def test_scaled_reference_scales_speed_yaw_rate_and_acceleration():
    m = MatchResult(s=1.0, e=0.2, dphi=0.01, kappa=0.1, beta_ref=-0.6, r_ref=1.2, V_ref=12.0, psi_ref=0.3,
                    idx=4, segment_id=2, in_drift=True, progress_done=False, a_ref=2.0, dbeta_ref_ds=0.05)
    s = ScaledReference(m, 0.9)
    assert s.V_ref == pytest.approx(10.8) and s.r_ref == pytest.approx(1.08) and s.a_ref == pytest.approx(1.62)
    assert s.kappa == 0.1 and s.e == 0.2 and s.beta_ref == -0.6 and s.in_drift and s.segment_id == 2


def test_friction_estimator_counts_the_front_brake_force():
    """m = 2000 kg, a = 1.4 m, b = 1.6 m, a_y = 5, a_x = 0, r constant (r_dot = 0), delta = 0.3 rad,
    720 Nm of front brake on R = 0.36 m (F_b = 2000 N), no drag, F_zr = 10 kN:
    F_yr = a m a_y / L = 4666.67 N, Y_f = m a_y - F_yr = 5333.33 N,
    F_yf = (Y_f + F_b sin 0.3) / cos 0.3, F_xr = F_b cos 0.3 + F_yf sin 0.3."""
    fe = RearFrictionEstimator(2000.0, 3000.0, 1.4, 1.6, 0.0, 0.8, FrictionEstimatorGains(mode="force"),
                               wheel_radius_m=0.36)
    for _ in range(2):  # the first call only stores r
        fe.update(0.5, 0.0, 5.0, 10.0, -0.6, 0.3, 10_000.0, 0.0, 720.0)
    fyr = 1.4 * 2000.0 * 5.0 / 3.0
    fyf = (2000.0 * 5.0 - fyr + 2000.0 * math.sin(0.3)) / math.cos(0.3)
    fxr = 2000.0 * math.cos(0.3) + fyf * math.sin(0.3)
    assert fe.mu_meas == pytest.approx(math.hypot(fxr, fyr) / 10_000.0, rel=1e-12)
    assert fe.active
    fe.update(0.5, 0.0, 5.0, 10.0, -0.1, 0.3, 10_000.0)  # not sliding: no update
    assert not fe.active
    # scale mode: the estimate is the measured over the model's force magnitude, filtered
    fs = RearFrictionEstimator(2000.0, 3000.0, 1.4, 1.6, 0.0, 0.8, FrictionEstimatorGains(time_constant_s=0.0),
                               wheel_radius_m=0.36)
    fs.initial_scale = 0.7
    fs.reset()
    assert fs.surface_scale == pytest.approx(0.7)
    for _ in range(2):
        fs.update(0.5, 0.0, 5.0, 10.0, -0.6, 0.3, 10_000.0, 0.9 * math.hypot(fxr, fyr), 720.0)
    assert fs.surface_scale == pytest.approx(1.0 / 0.9)



def test_friction_estimator_learns_through_the_wheels_spin_downwards_only():
    """Below beta_min the rear axle is saturated by its wheel's spin (|kappa| >= kappa_min, a drift's
    entry from grip): the estimate is updated there, but only downwards (a wet patch is learnt
    during the entry, the entry's transient never raises it); from beta_min on, both ways.
    Scale mode, no filter (time_constant 0): the estimate is the measured over the model's force
    magnitude, F_meas = hypot(F_xr, F_yr) with F_yr = a m a_y / L = 4666.67 N, F_xr = 0."""
    g = FrictionEstimatorGains(time_constant_s=0.0, kappa_min=0.15)
    fyr = 1.4 * 2000.0 * 5.0 / 3.0

    def est(beta, kappa, f_model):
        fe = RearFrictionEstimator(2000.0, 3000.0, 1.4, 1.6, 0.0, 0.8, g)
        for _ in range(2):  # the first call only stores r
            fe.update(0.5, 0.0, 5.0, 10.0, beta, 0.0, 10_000.0, f_model, 0.0, 0.0, kappa)
        return fe
    low, high = fyr / 0.8, fyr / 1.1  # a surface at 0.8 of the prior's, one at 1.1
    assert not est(-0.1, 0.1, low).active and est(-0.1, 0.1, low).surface_scale == 1.0  # neither gate
    spin_low = est(-0.1, 0.2, low)
    assert spin_low.active and spin_low.surface_scale == pytest.approx(0.8)
    assert est(-0.1, -0.2, low).surface_scale == pytest.approx(0.8)  # |kappa|: braking too
    spin_high = est(-0.1, 0.2, high)
    assert spin_high.active and spin_high.surface_scale == 1.0  # not raised through the spin
    assert est(-0.6, 0.0, high).surface_scale == pytest.approx(1.1)  # sliding: raised
    assert est(-0.6, 0.2, low).surface_scale == pytest.approx(0.8)
    off = FrictionEstimatorGains(time_constant_s=0.0, kappa_min=0.0)  # 0: the sideslip gate only
    fe = RearFrictionEstimator(2000.0, 3000.0, 1.4, 1.6, 0.0, 0.8, off)
    for _ in range(2):
        fe.update(0.5, 0.0, 5.0, 10.0, -0.1, 0.0, 10_000.0, low, 0.0, 0.0, 0.5)
    assert not fe.active and fe.surface_scale == 1.0

# --- the mission's table -----------------------------------------------------------------------------
def test_the_mission_tabulates_the_drift_equilibrium_over_friction():
    mission = B.build_mission(load_scenario("circle10").mission(), cache=False)
    mus, vs = mission.mu_speed
    assert mus[0] <= 0.5 and mus[-1] >= 1.2 and np.all(np.diff(vs) > 0)
    k = mus.index(1.0)
    assert vs[k] == pytest.approx(mission.equilibrium.speed_mps)  # the prior's speed is the mission's own
    circle = mission.traj.segment_mask("circle_ccw")
    assert np.allclose(mission.traj.V_ref[circle], vs[k])
    # the equilibrium's speed goes nearly as sqrt(mu) (the lateral force m V^2 / R ~ mu)
    assert vs[mus.index(0.75)] / vs[k] == pytest.approx(math.sqrt(0.75), abs=0.02)
    ctrl = make_controller(mission)
    assert ctrl.ref_adapt.scale(1.0) == 1.0 and ctrl.ref_adapt.scale(0.75) == pytest.approx(vs[mus.index(0.75)] / vs[k])


# --- no plant value reaches the controller ------------------------------------------------------------
def _fingerprint(ctrl) -> bytes:
    ra, fe = ctrl.ref_adapt, ctrl.mu_est
    parts = [ctrl.ctx, ctrl.cp, ctrl.tp, ctrl.traj.V_ref, ctrl.traj.x, ctrl.traj.r_ref, fe.params,
             np.array([ctrl.mu_model, ctrl.mu_r, ctrl.grip_mu, fe.mu, fe.mu_nominal, fe.initial_scale,
                       ra.mu_prior, ra.mu_start, ra.mu_plan, ra.k, ra.v_prior, *ra.mu_grid, *ra.v_grid])]
    return b"".join(np.ascontiguousarray(p, dtype=np.float64).tobytes() for p in parts) + msgspec.json.encode(ctrl.g)


def test_no_plant_parameter_reaches_the_controller():
    """Every plant.* key changed at once (friction, its map and step, the actuators, the worst case,
    the sensors, the mismatch): the mission the controller is built from and the controller itself
    are the same bit for bit; a controller key changes them (the check can fail)."""
    base = load_scenario("figure8")
    keys = [k for k in override_keys(base) if k.startswith("plant.")]
    assert {"plant.mu", "plant.surface", "plant.mu_step_at_s", "plant.mu_step_to"} <= set(keys)
    changed = ["plant.mu=0.7", "plant.surface=uniform", "plant.engine_rate_scale=0.7", "plant.extra_latency_s=0.1",
               "plant.ideal_actuators=true", "plant.integrator=dopri", "plant.worst_case=false",
               "plant.mu_step_at_s=5", "plant.mu_step_to=0.6", "plant.uncertainty.mass_scale=1.2",
               "plant.uncertainty.random_frac=0.1", "plant.sensors.wheel_speed_delay_s=0.05",
               "plant.surface_patches.mu_wet=0.5"]
    other = apply_overrides(base, changed)
    assert other.plant != base.plant
    assert other.mission() == base.mission()
    ma = B.build_mission(base.mission(), cache=False)
    mb = B.build_mission(other.mission(), cache=False)
    assert ma.mu_speed == mb.mu_speed and ma.equilibrium == mb.equilibrium
    assert _fingerprint(make_controller(ma)) == _fingerprint(make_controller(mb))
    # the controller's own keys do reach it: the prior, and an unknown surface
    for own in (["controller.mu_model=0.8"], ["controller.surface=unknown"]):
        mc = B.build_mission(apply_overrides(base, own).mission(), cache=False)
        assert _fingerprint(make_controller(mc)) != _fingerprint(make_controller(ma)), own


def test_an_unknown_surface_plans_the_launch_on_mu_launch():
    base = load_scenario("figure8")
    sc = apply_overrides(base, ["controller.surface=unknown", "controller.mu_launch=0.7"])
    ctrl = make_controller(B.build_mission(sc.mission()))
    ra = ctrl.ref_adapt
    assert ra.mu_plan == 0.7 and ra.k == pytest.approx(ra.v_eq(0.7) / ra.v_eq(1.0)) and ra.k < 0.9
    # the NMI's rear force starts at mu_launch too (start_estimate 1); its front tyre and the
    # predictor keep the prior until the estimator has measured
    assert ctrl.mu_est.surface_scale == pytest.approx(0.7) and ra.mu_models == 1.0
    # the fraction is a gain: half-way from the prior, 1 + 0.5 (0.7 - 1) = 0.85
    from driftgate.controller.drift import DriftController, DriftGains

    g = msgspec.structs.replace(DriftGains(), reference=ReferenceAdaptGains(start_estimate=0.5))
    m = B.build_mission(sc.mission())
    half = DriftController(m.vp_model, m.traj, mu_model=1.0, mu_r=m.rear_friction, mu_start=0.7, mu_speed=m.mu_speed,
                           gains=g)
    assert half.mu_est.surface_scale == pytest.approx(0.85) and half.ref_adapt.mu_plan == 0.7
    known = make_controller(B.build_mission(base.mission()))
    assert known.ref_adapt.mu_plan == 1.0 and known.ref_adapt.k == 1.0 and known.mu_est.surface_scale == 1.0


# --- the plant's step in friction ---------------------------------------------------------------------
def test_the_plant_steps_its_friction_at_the_given_time():
    from driftgate.simulator.plant import Plant
    from driftgate.simulator.world import build_world
    from driftgate.vehicle import two_track as tt

    sc = apply_overrides(load_scenario("circle10-mustep"), ["plant.mu_step_at_s=0.05", "plant.mu_step_to=0.6"])
    assert sc.plant.surface == "uniform" and sc.plant.mu == 1.0
    w = build_world(sc)
    p = Plant(w.vp_plant, sc.plant, w.fmap)
    p.reset(tt.initial_state(0.0, 0.0, 0.0))
    for _ in range(5):
        p.advance(0.0, 0.0, 0.0, 10)
    assert np.allclose(p.mu, 1.0)  # at t = 0.04 s: 1.0
    p.advance(0.0, 0.0, 0.0, 10)
    assert np.allclose(p.mu, 0.6)
    assert load_scenario("circle10-mustep").plant.mu_step_to == 0.75


# --- closed loop: the step in friction ----------------------------------------------------------------
def test_a_step_in_friction_halfway_round_the_circle_is_followed_without_a_spin():
    """circle10-mustep: uniform mu 1.0 stepping to 0.75 at t = 11 s (halfway round the first drift
    lap). The estimate follows within 0.5 s, the reference's plan within 3 s, the drift holds (the
    figures reached here with a small margin: max beta 0.75 rad, lateral error 1.66 m)."""
    from driftgate.simulator.runner import run

    res = run(load_scenario("circle10-mustep"))
    m, log, cl = res.metrics, res.log, res.controller_log
    assert not m["spun_out"] and m["completed"]
    assert m["max_sideslip_rad"] <= 0.78 and m["max_lateral_error_m"] <= 1.75
    t = cl["t"]
    assert np.all(log["mu_rear"][log["t"] > 11.05] == pytest.approx(0.75))
    before = (t > 9.0) & (t < 10.9) & (cl["mu_active"] > 0)
    assert np.all(cl["mu_est"][before] > 0.9) and np.all(cl["mu_plan"][before] == 1.0)
    later = (t > 11.5) & (t < 30.0) & (cl["mu_active"] > 0)
    assert np.all(np.abs(cl["mu_est"][later] - 0.75) < 0.1)  # detected within 0.5 s
    plan = (t > 14.0) & (t < 30.0)
    assert np.all(np.abs(cl["mu_plan"][plan] - 0.75) < 0.07)  # the reference re-planned within 3 s
    assert np.all(cl["k_ref"][plan] < 0.93)
    drift = (t > 14.0) & (t < 30.0)
    assert np.all(cl["V_ref_ctrl"][drift] < 0.93 * res.reference["V_ref"].max())


def test_the_debug_message_shows_the_adapted_reference_and_the_filtered_estimate():
    from driftgate.controller.node import debug_message

    ctrl = make_controller(B.build_mission(load_scenario("circle10").mission()))
    ctrl.last_match = MatchResult(s=1.0, e=0.2, dphi=0.01, kappa=0.1, beta_ref=-0.6, r_ref=1.2, V_ref=12.0,
                                  psi_ref=0.3, idx=4, segment_id=2, in_drift=True, progress_done=False)
    ctrl.ref_adapt.k = 0.8
    ctrl.mu_est.mu = 0.9 * ctrl.mu_est.mu_nominal
    d = debug_message(ctrl, 0, tangent_space=False, mode=3)  # DRIFT
    assert d.v_ref_mps == pytest.approx(9.6) and d.r_ref_radps == pytest.approx(0.96)
    assert d.mu_est == pytest.approx(0.9)
    ctrl.ref_adapt.k = 1.1
    assert debug_message(ctrl, 0, tangent_space=False, mode=3).v_ref_mps == pytest.approx(13.2)
    assert debug_message(ctrl, 0, tangent_space=False, mode=1).v_ref_mps == pytest.approx(12.0)  # LAUNCH: k <= 1


def test_the_locked_axles_yaw_moment_from_its_longitudinal_forces():
    """M_x = (t_r / 2) (F_x,rr - F_x,rl) from the MF at each rear wheel's own slip and load; in a CCW
    drift (r > 0) the right (outer) wheel carries more load and drives harder: M_x > 0 (the plant
    shows ~ +980 Nm on circle10)."""
    from driftgate.controller.slip_mapping import KAPPA_MAX, rear_force_and_moment, rear_force_angle
    from driftgate.vehicle.params import load_params
    from driftgate.vehicle.tire import T_VXLOW, load_tire, mf_fx_fy

    vp = load_params()
    tp = load_tire(vp=vp)
    b, tr, R, vlow = vp.chassis.cg_to_rear_axle_m, vp.chassis.track_rear_m, vp.wheels.wheel_radius_m, float(tp[T_VXLOW])
    V, beta, r, omega, fzl, fzr = 12.0, -0.6, 0.55, 40.0, 5000.0, 6500.0
    f, mz = rear_force_and_moment(omega, V, beta, r, b, tr, R, fzl, fzr, tp, 1.0, vlow)
    assert f == pytest.approx(rear_force_angle(omega, V, beta, r, b, tr, R, fzl, fzr, tp, 1.0, vlow)[1], rel=1e-12)
    vx, vy = V * math.cos(beta), V * math.sin(beta) - b * r
    fx = []
    for vxi, fz in ((vx - r * tr / 2, fzl), (vx + r * tr / 2, fzr)):
        kap = min(max((R * omega - vxi) / vxi, -KAPPA_MAX), KAPPA_MAX)
        fx.append(mf_fx_fy(tp, fz, kap, math.atan(-vy / vxi), 0.0, 1.0)[0])
    assert mz == pytest.approx(0.5 * tr * (fx[1] - fx[0]), rel=1e-12)
    assert mz > 0.0
    _, mz0 = rear_force_and_moment(omega, V, beta, 0.0, b, tr, R, fzl, fzl, tp, 1.0, vlow)
    assert mz0 == pytest.approx(0.0, abs=1e-9)  # no yaw rate, equal loads: equal forces


def test_friction_estimator_counts_the_yaw_moment_of_the_rear_longitudinal_forces():
    """F_yr = (a m a_y + s M_x - I_z r_dot) / L with s the current surface scale: m = 2000 kg,
    a = 1.4, b = 1.6, a_y = 5, M_x = -900 Nm at s = 0.8 (the estimate's start), no brake, delta = 0."""
    fe = RearFrictionEstimator(2000.0, 3000.0, 1.4, 1.6, 0.0, 0.8, FrictionEstimatorGains(mode="force"))
    fe.initial_scale = 0.8
    fe.reset()
    fe.update(0.5, 0.0, 5.0, 10.0, -0.6, 0.0, 10_000.0, 0.0, 0.0, -900.0)
    fe.mu = 0.8 * fe.mu_nominal  # hold the scale for the hand value
    fe.update(0.5, 0.0, 5.0, 10.0, -0.6, 0.0, 10_000.0, 0.0, 0.0, -900.0)
    fyr = (1.4 * 2000.0 * 5.0 + 0.8 * -900.0) / 3.0
    assert fe.mu_meas == pytest.approx(math.hypot(0.0, fyr) / 10_000.0, rel=1e-12)


def test_an_unknown_estimator_mode_is_refused():
    with pytest.raises(ValueError, match="expected 'scale' or 'force'"):
        RearFrictionEstimator(2000.0, 3000.0, 1.4, 1.6, 0.0, 0.8, FrictionEstimatorGains(mode="scaled"))
