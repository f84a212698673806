"""The launch's friction probe (controller/friction_probe.py): the inversion of the controller's MF
rear axle, the probe's state machine, and the probe in the closed loop on an unknown surface."""

from __future__ import annotations

import math

import numpy as np
import pytest

from driftgate.controller.base import make_controller
from driftgate.controller.friction_probe import DONE, HOLD, IDLE, RAMP, FrictionProbe, FrictionProbeGains, probe_mu
from driftgate.controller.reference_adapt import ReferenceAdapter
from driftgate.controller.slip_mapping import rear_force_angle
from driftgate.mission import build as B
from driftgate.simulator.scenario import apply_overrides, load_scenario
from driftgate.vehicle.load_transfer import wheel_loads_py
from driftgate.vehicle.params import load_params, pack_chassis
from driftgate.vehicle.tire import T_VXLOW, load_tire


@pytest.mark.parametrize("mu", [0.6, 0.75, 0.9, 1.05])
@pytest.mark.parametrize("kappa", [0.1, 0.15, 0.3])
def test_probe_mu_inverts_the_rear_axles_force(mu, kappa):
    vp = load_params()
    tp = load_tire(vp=vp)
    fz = wheel_loads_py(pack_chassis(vp), 4.0, 0.0)
    R, b, tr = vp.wheels.wheel_radius_m, vp.chassis.cg_to_rear_axle_m, vp.chassis.track_rear_m
    V = 7.0
    w = V * (1.0 + kappa) / R
    _, f = rear_force_angle(w, V, 0.0, 0.0, b, tr, R, fz[2], fz[3], tp, mu, float(tp[T_VXLOW]))
    got = probe_mu(f, w, V, 0.0, 0.0, b, tr, R, fz[2], fz[3], tp, float(tp[T_VXLOW]), 0.3, 1.5)
    assert got == pytest.approx(mu, abs=1e-4)
    # beyond the bracket: clamped
    assert probe_mu(1e6, w, V, 0.0, 0.0, b, tr, R, fz[2], fz[3], tp, float(tp[T_VXLOW]), 0.3, 1.5) == 1.5
    assert probe_mu(0.0, w, V, 0.0, 0.0, b, tr, R, fz[2], fz[3], tp, float(tp[T_VXLOW]), 0.3, 1.5) == 0.3


def test_the_probe_ramps_holds_and_takes_the_median():
    g = FrictionProbeGains(ramp_npers=1000.0, ramp_slow_npers=100.0, kappa_slow=0.06, kappa_stop=0.12, n_stop=2,
                           kappa_filter_s=0.0, kappa_meas_min=0.11, hold_s=0.035, hold_fraction=0.9, min_samples=3)
    p = FrictionProbe(g)
    assert p.phase == IDLE
    f = p.step(6.0, 0.0, 5000.0, math.nan, f_brake_cmd=4000.0)  # starts at the measured force + the brake
    assert p.phase == RAMP and f == pytest.approx(9000.0 + 10.0)
    f2 = p.step(6.0, 0.07, 6000.0, math.nan)  # past kappa_slow: the slow ramp
    assert f2 == pytest.approx(f + 1.0)
    p.step(6.0, 0.13, 9000.0, 0.9)  # one period past kappa_stop: not yet
    assert p.phase == RAMP and p.samples == []
    f3 = p.step(6.0, 0.13, 10000.0, 1.0)  # two in a row: the hold, at 0.9 of the measured force
    assert p.phase == HOLD and f3 == pytest.approx(9000.0) and p.samples == [1.0]
    p.step(6.0, 0.14, 10000.0, 5.0)
    p.step(6.0, 0.14, 10000.0, 0.98)
    p.step(6.0, 0.14, 10000.0, 1.02)
    assert p.phase == HOLD
    assert math.isnan(p.step(6.0, 0.14, 10000.0, 0.99))  # hold_s over: ended
    assert p.phase == DONE and p.mu == pytest.approx(1.0)  # the median of 1.0, 5.0, 0.98, 1.02, 0.99
    p.reset()
    assert p.phase == IDLE and math.isnan(p.mu)
    few = FrictionProbe(FrictionProbeGains(ramp_max_s=0.02, min_samples=3))
    few.step(6.0, 0.0, 5000.0, math.nan)
    few.step(6.0, 0.0, 5000.0, math.nan)
    assert math.isnan(few.step(6.0, 0.0, 5000.0, math.nan)) and few.phase == DONE and math.isnan(few.mu)


def test_a_probe_recentres_the_plan_and_the_models():
    ra = ReferenceAdapter(1.0, mu_start=0.75)
    ra.set_surface(0.8)
    assert ra.mu_plan == ra.mu_f == ra.mu_center == 0.8 and ra.k == pytest.approx(ra.scale(0.8))
    assert ra.mu_models == pytest.approx(0.8)  # the models take the probe before the drift measures
    for _ in range(100):  # the estimate inside the band around the probe: the plan stays
        ra.update(0.84, True)
    assert ra.mu_plan == pytest.approx(0.8)


def test_the_probe_runs_on_either_surface_and_a_known_one_keeps_a_confirmed_prior():
    base = load_scenario("figure8")
    unk = make_controller(B.build_mission(apply_overrides(base, ["controller.surface=unknown"]).mission()))
    assert unk.probe.phase == IDLE
    known = make_controller(B.build_mission(base.mission()))
    assert known.probe.phase == IDLE  # a known surface: the probe checks the prior
    off = make_controller(B.build_mission(apply_overrides(base, ["controller.adapt_reference=false"]).mission()))
    assert off.probe.phase == DONE  # no adaptive reference: nothing to hand a probe to


@pytest.mark.parametrize("mu, keeps_prior", [(1.0, True), (0.75, False)])
def test_a_known_surface_plans_on_the_probe_only_where_it_contradicts_the_prior(mu, keeps_prior):
    """The default (known, prior 1.0): on the dry surface the probe agrees (within known_band 0.04)
    and the prior is kept; on 0.75 it plans the launch and the entry on the probe's reading (before
    the probe, told 1.0 on a 0.75 surface, the figure-eight spun out)."""
    from driftgate.simulator.runner import run

    res = run(apply_overrides(load_scenario("figure8"), [f"plant.mu={mu}"]))
    m, cl = res.metrics, res.controller_log
    assert not m["spun_out"] and m["completed"] and not m["recovered"]
    t = cl["t"]
    launch = (t > 5.0) & (t < 9.0)
    if keeps_prior:
        assert np.all(cl["mu_plan"][launch] == 1.0)
    else:
        assert np.all(np.abs(cl["mu_plan"][launch] - mu) < 0.05)
        assert m["max_lateral_error_m"] <= 1.05


@pytest.mark.parametrize("mu, e_max", [(0.72, 1.0), (1.0, 0.95)])
def test_the_probe_measures_the_surface_before_the_entry(mu, e_max):
    """Unknown surface, uniform friction: the probe reads the surface within 0.05 before the drift
    (the plan holds it into the entry) and the figure-eight is driven as with the surface known
    (figures reached here with a small margin, with the entry's feed-forward: 0.91 m at 0.72, 0.88 m
    at 1.0; the probe alone 1.21 m at 0.70 (probe 0.735), 1.02 m at 1.0; neither: 1.44 m at 0.75,
    2.75 m at 1.0)."""
    from driftgate.simulator.runner import run

    sc = apply_overrides(load_scenario("figure8"), ["controller.surface=unknown", f"plant.mu={mu}"])
    res = run(sc)
    m, cl = res.metrics, res.controller_log
    assert not m["spun_out"] and m["completed"] and not m["recovered"]
    assert m["max_lateral_error_m"] <= e_max
    t = cl["t"]
    launch = (t > 5.0) & (t < 9.0)
    assert np.all(np.abs(cl["mu_plan"][launch] - mu) < 0.05)


def test_a_wobble_of_the_matched_s_back_across_the_entry_keeps_the_drift():
    """DRIFT_ENTRY, then the matched point 5 cm before the drift's first point (noisy poses): the
    drift is kept (it once went to RETURN and drove the whole path in grip); past the drift it returns."""
    from driftgate.bus.messages import InsState
    from driftgate.controller.modes import Mode
    from driftgate.controller.path_matching import MatchResult

    ctrl = make_controller(B.build_mission(load_scenario("figure8").mission()))
    ins = InsState(t_ns=10_000_000_000, speed_mps=12.0)

    def match(s, in_drift, seg):
        return MatchResult(s=s, e=0.0, dphi=0.0, kappa=0.0, beta_ref=0.0, r_ref=0.0, V_ref=12.0, psi_ref=0.0, idx=0,
                           segment_id=seg, in_drift=in_drift, progress_done=False)

    ctrl.mode = Mode.DRIFT_ENTRY
    ctrl._nmi_ok_t = ctrl._mu_ok_t = 10.0
    ctrl._update_mode(ins, match(ctrl._s_entry - 0.05, False, 0), False, 10.0, 12.0)
    assert ctrl.mode == Mode.DRIFT_ENTRY
    ctrl._update_mode(ins, match(ctrl._s_entry + 400.0, False, 7), False, 10.01, 12.0)
    assert ctrl.mode == Mode.RETURN


def test_the_entry_feed_forward_asks_for_the_gripping_tyres_force():
    """drift_tail with the entry's feed-forward: from grip (beta 0, free rolling) the wheel-speed
    loop's force is the model's longitudinal force at omega_des (times entry_ff), more torque than
    the saturated axle's F_xr,des alone; off (0) it is the NMI's force as before."""
    from driftgate.controller import drift as D
    from driftgate.vehicle.load_transfer import wheel_loads

    ctrl = make_controller(B.build_mission(load_scenario("figure8").mission()))
    V, R = 12.6, ctrl.vp.wheels.wheel_radius_m
    wheel_loads(ctrl.cp, 0.0, 0.0, ctrl.fz)
    taus = []
    for ff in (0.0, 0.6):
        pp = ctrl._tail.copy()
        pp[D.T_ENTRY_FF] = ff
        st = np.zeros(D.N_TAIL_STATE)
        out = D.drift_tail(ctrl.ctx, ctrl.tp, ctrl.fz, ctrl.sol, pp, st, ctrl.mu_r, V, 0.0, 0.2, V / R, -0.05, 1 / 22.0,
                           1.0, 0.6, 0.0)
        taus.append(out[0 + 1])
    assert taus[1] > taus[0] + 100.0  # 416 Nm against 231 Nm
