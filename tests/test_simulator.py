"""Friction map, parameter uncertainty, sensors, determinism and the CLI contract."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from driftgate.simulator.friction import SurfaceConfig, build_map, friction_at, uniform_map
from driftgate.simulator.plant import perturbed_params
from driftgate.simulator.runner import run
from driftgate.simulator.scenario import (
    BUILTINS,
    ScenarioError,
    UncertaintyConfig,
    apply_overrides,
    load_scenario,
    override_keys,
)
from driftgate.simulator.sensors import NCOM_ANGLE_LSB, NCOM_VEL_LSB, Sensors
from driftgate.vehicle import two_track as tt
from driftgate.vehicle.params import load_params

CLI = [sys.executable, "-m", "driftgate"]


def test_friction_map_patches_lookup_and_determinism():
    cfg = SurfaceConfig()
    m1 = build_map(cfg, 0, 100, -10, 50, 1.0, np.random.default_rng(3))
    m2 = build_map(cfg, 0, 100, -10, 50, 1.0, np.random.default_rng(3))
    np.testing.assert_array_equal(m1.grid, m2.grid)
    assert m1.grid.min() >= cfg.mu_wet - 1e-12 and m1.grid.max() <= cfg.mu_dry + 1e-12
    assert m1.grid.min() == pytest.approx(cfg.mu_wet)  # a wet patch centre exists
    h, g = m1.header, m1.grid
    # on grid nodes the lookup returns the node value; between them it interpolates bilinearly
    x0, y0, cell = h[0], h[1], h[2]
    assert friction_at(h, g, x0 + 7 * cell, y0 + 5 * cell) == pytest.approx(g[5, 7])
    mid = friction_at(h, g, x0 + 7.5 * cell, y0 + 5.5 * cell)
    assert mid == pytest.approx(0.25 * (g[5, 7] + g[5, 8] + g[6, 7] + g[6, 8]))
    assert friction_at(h, g, -1e6, 0.0) == pytest.approx(cfg.mu_dry)  # outside: base value
    half = build_map(cfg, 0, 100, -10, 50, 0.5, np.random.default_rng(3))
    np.testing.assert_allclose(half.grid, 0.5 * m1.grid)
    u = uniform_map(0.8)
    assert friction_at(u.header, u.grid, 12.3, -4.0) == 0.8


def test_parameter_uncertainty_is_the_worst_case_scaling():
    vp = load_params()
    unc = UncertaintyConfig()
    p = perturbed_params(vp, unc, None)
    assert p.chassis.mass_kg == pytest.approx(vp.chassis.mass_kg * unc.mass_scale)
    assert p.chassis.yaw_inertia_kgm2 == pytest.approx(vp.chassis.yaw_inertia_kgm2 * unc.yaw_inertia_scale)
    assert p.chassis.cg_to_front_axle_m == pytest.approx(vp.chassis.cg_to_front_axle_m + unc.cg_shift_rear_m)
    assert p.tire.lky == pytest.approx(vp.tire.lky * unc.cornering_stiffness_scale)
    rnd = UncertaintyConfig(random_frac=0.1)
    a = perturbed_params(vp, rnd, np.random.default_rng(1))
    b = perturbed_params(vp, rnd, np.random.default_rng(1))
    assert a == b and a != p


def test_robustness_keys_change_the_plant_and_never_the_controller():
    """plant.mass_kg, plant.steer_dead_time_offset_s and plant.sensors.noise_scale (issue 9's
    robustness map): the plant's mass, its steering dead time (1 ms ticks) and every INS noise
    move; the mission the controller is given does not."""
    from driftgate.simulator.plant import TICK_S, pack_plant
    from driftgate.simulator.world import build_world

    base = load_scenario("figure8")
    keys = ["plant.mass_kg=2420", "plant.steer_dead_time_offset_s=-0.02", "plant.sensors.noise_scale=2"]
    sc = apply_overrides(base, keys)
    assert sc.mission() == base.mission()
    w0, w = build_world(base), build_world(sc)
    assert w0.vp_plant.chassis.mass_kg == pytest.approx(w0.vp_model.chassis.mass_kg * UncertaintyConfig().mass_scale)
    assert w.vp_plant.chassis.mass_kg == 2420.0 and w.vp_model == w0.vp_model
    d0, d = pack_plant(w0.vp_plant, base.plant).delay_n, pack_plant(w.vp_plant, sc.plant).delay_n
    assert d[0] == d0[0] - round(0.02 / TICK_S) and list(d[1:]) == list(d0[1:])
    n0, n = base.plant.sensors, sc.plant.sensors.scaled()
    for f in ("pos_noise_m", "vel_noise_mps", "yaw_noise_rad", "rate_noise_radps", "acc_noise_mps2"):
        assert getattr(n, f) == pytest.approx(2.0 * getattr(n0, f)), f
    assert n.noise_scale == 1.0 and n.scaled() is n and n0.scaled() is n0
    # without the worst case the plant is the model's car, of the mass asked for
    ideal = build_world(apply_overrides(base, ["plant.worst_case=false", "plant.mass_kg=2100"]))
    assert ideal.vp_plant.chassis.mass_kg == 2100.0
    assert ideal.vp_plant.chassis.yaw_inertia_kgm2 == w0.vp_model.chassis.yaw_inertia_kgm2
    with pytest.raises(ScenarioError, match="noise_scale"):
        apply_overrides(base, ["plant.sensors.noise_scale=-1"])


def test_sensors_quantise_and_delay_wheel_speed():
    sc = BUILTINS["figure8"].plant.sensors
    s = Sensors(sc, np.random.default_rng(0))
    s.reset(10.0)
    x = tt.initial_state(v=12.0)
    x[tt.S_PSI] = 0.3
    aux = np.zeros(tt.N_AUX)
    ins = s.ins(0.0, x, aux)
    for v in (ins.psi_rad,):
        assert abs(v / NCOM_ANGLE_LSB - round(v / NCOM_ANGLE_LSB)) < 1e-6
    assert ins.speed_mps == pytest.approx(12.0, abs=0.1)
    assert abs(ins.beta_rad) < 0.01
    # rear wheel speed arrives wheel_speed_delay_s later (3 controller periods)
    n = round(sc.wheel_speed_delay_s / 0.01)
    seen = []
    for k in range(6):
        x[tt.S_W_R] = 20.0 + k
        seen.append(s.feedback(k * 0.01, x).wheel_speed_rear_radps)
    assert seen[n:] == pytest.approx([20.0 + k - n for k in range(n, 6)])
    assert NCOM_VEL_LSB == 1e-4


def test_override_keys_and_errors():
    keys = override_keys()
    for k in ("track.radius_m", "track.center_distance_m", "track.beta_ref_rad", "track.laps", "vehicle.mass_kg",
              "plant.mu", "plant.engine_rate_scale", "plant.extra_latency_s", "controller.predictor",
              "controller.brake", "controller.horizon_s", "sim.seed", "sim.start"):
        assert k in keys
    sc = apply_overrides(load_scenario("figure8"), ["track.laps=3", "controller.predictor=off", "sim.start=drift"])
    assert sc.track.laps == 3 and sc.controller.predictor is False and sc.sim.start == "drift"
    for bad, name in [("nope.key=1", "nope.key"), ("plant.mu=abc", "plant.mu"), ("plant.mu=9", "plant.mu"),
                      ("sim.start=flying", "sim.start"), ("track.laps=1.5", "track.laps"), ("plant.mu", "plant.mu"),
                      ("plant.mu=nan", "plant.mu")]:
        with pytest.raises(ScenarioError, match=name.replace(".", r"\.")):
            apply_overrides(load_scenario("figure8"), [bad])


def test_lockstep_run_is_deterministic_for_a_seed():
    sc = apply_overrides(load_scenario("grip60"), ["sim.max_time_s=4"])
    a = run(sc)
    b = run(sc)
    for col in ("x", "y", "psi", "V", "delta_cmd", "tau_cmd", "e_lat"):
        np.testing.assert_array_equal(a.log[col], b.log[col])
    c = run(apply_overrides(sc, ["sim.seed=7"]))
    assert not np.array_equal(a.log["x"], c.log["x"])  # sensor noise and surface follow the seed


def test_drift_start_begins_in_the_steady_drift():
    sc = apply_overrides(load_scenario("figure8"), ["sim.start=drift", "sim.max_time_s=2", "plant.surface=uniform"])
    res = run(sc)
    beta = res.log["beta"]
    assert beta[0] == pytest.approx(-0.6, abs=0.02)
    assert res.log["V"][0] > 10.0 and not res.metrics["spun_out"]


def _cli(*args, timeout=600):
    return subprocess.run(CLI + list(args), capture_output=True, text=True, timeout=timeout)


def test_cli_wrong_input_exits_2_with_one_line():
    for args, needle in [(["sim", "--set", "foo.bar=1"], "foo.bar"), (["sim", "--set", "plant.mu=abc"], "plant.mu"),
                         (["sim", "--scenario", "nowhere"], "nowhere"), (["bogus"], "bogus"),
                         (["sweep", "--grid", "plant.mu=a,b"], "plant.mu"),
                         # a duration that is not a number of seconds (nan ran the whole drive)
                         (["up", "--sim", "--duration", "nan"], "--duration nan"),
                         (["up", "--sim", "--duration", "inf"], "--duration inf"),
                         (["record", "--out", "unused", "--duration", "nan"], "--duration nan")]:
        p = _cli(*args)
        assert p.returncode == 2, (args, p.stderr)
        lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and needle in lines[0], (args, p.stderr)


def test_cli_scenarios_and_sim_outputs(tmp_path):
    p = _cli("scenarios")
    assert p.returncode == 0
    for name in ("figure8", "circle10", "goh-baseline"):
        assert name in p.stdout
    out = tmp_path / "run"
    p = _cli("sim", "--scenario", "grip60", "--set", "sim.max_time_s=3", "--out", str(out), "--plot")
    assert p.returncode == 0, p.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert set(m) >= {"max_sideslip_rad", "max_lateral_error_m", "spun_out", "completed", "sim_time_s", "wall_time_s"}
    assert m["sim_time_s"] == pytest.approx(3.0, abs=0.02)
    for f in ("log.parquet", "reference.parquet", "report.png"):
        assert (out / f).stat().st_size > 0
    assert math.isfinite(m["wall_time_s"])


def test_a_non_finite_plant_state_ends_the_run_with_its_time():
    from driftgate.simulator.car import SimCar
    from driftgate.simulator.world import build_world

    sc = apply_overrides(load_scenario("figure8"), ["sim.max_time_s=3"])
    car = SimCar(build_world(sc))
    car.advance(10)
    assert car.finite()
    nfev = car.plant.nfev
    car.plant.x[tt.S_VY] = math.nan  # one state: the pose and velocities follow within a tick
    car.advance(5)
    assert not car.finite() and car.plant.nfev == nfev
    car.plant.reset(np.asarray(tt.initial_state()))
    assert car.finite()

    class Poisoned(SimCar):
        def advance(self, n_ticks, outputs=True):
            if self.plant.t > 1.0:
                self.plant.x[tt.S_R] = math.inf
            super().advance(n_ticks, outputs)

    import driftgate.simulator.runner as runner_mod

    orig = runner_mod.SimCar
    runner_mod.SimCar = Poisoned
    try:
        with pytest.raises(FloatingPointError, match="non-finite at t=1.0"):
            run(sc)
    finally:
        runner_mod.SimCar = orig


@pytest.mark.parametrize("offset_ms", [0, 5])
def test_plant_outputs_skipped_only_where_nobody_reads_them(offset_ms, monkeypatch):
    """drive() lets the plant skip its loads and forces at the end of an advance that no INS event
    follows before the next one (simulator/drive.py): the log is that of a plant that evaluates them
    after every advance, with the feedback cycle 5 ms after the INS and at the same instant."""
    from driftgate.simulator import plant as plant_mod

    sc = apply_overrides(BUILTINS["figure8"], [f"sim.feedback_offset_ms={offset_ms}", "sim.max_time_s=12"])
    lean = run(sc).log
    orig = plant_mod.Plant.advance
    calls = []

    def always(self, steer, torque, brake, n_ticks, outputs=True):
        calls.append(outputs)
        return orig(self, steer, torque, brake, n_ticks, True)

    monkeypatch.setattr(plant_mod.Plant, "advance", always)
    full = run(sc).log
    assert lean.keys() == full.keys()
    assert all(np.array_equal(lean[k], full[k]) for k in lean)
    assert (False in calls) == (offset_ms != 0)  # with both events at one instant every advance leads to an INS
