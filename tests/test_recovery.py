"""Recovery (controller/recovery.py): a drift being lost given up for grip and a stop, instead of the
ABORT, which is left as the last resort."""

from __future__ import annotations

import math

import numpy as np
import pytest

from driftgate.bus.messages import ControllerMode as Mode
from driftgate.controller.recovery import RecoveryGains, recovery_command, should_recover
from driftgate.simulator.metrics import compute_metrics
from driftgate.simulator.runner import run
from driftgate.simulator.scenario import BUILTINS, apply_overrides, load_scenario

G = RecoveryGains()


def test_triggers_by_hand():
    # the path's largest |beta_ref| 0.6 rad, |r_ref| 1.5 rad/s; margins 0.25 rad, 0.8 rad/s
    assert should_recover(G, -0.84, 0.5, 0.6, 1.5, 0.0, 0.0) == ""
    assert should_recover(G, -0.86, 0.5, 0.6, 1.5, 0.0, 0.0) == "sideslip"
    assert should_recover(G, 0.86, 0.5, 0.6, 1.5, 0.0, 0.0) == "sideslip"  # either direction
    assert should_recover(G, 0.3, -2.31, 0.6, 1.5, 0.0, 0.0) == "yaw_rate"
    assert should_recover(G, 0.3, 0.5, 0.6, 1.5, 0.29, 0.0) == ""
    assert should_recover(G, 0.3, 0.5, 0.6, 1.5, 0.30, 0.0) == "infeasible"
    assert should_recover(G, 0.3, 0.5, 0.6, 1.5, 0.0, 0.30) == "grip_collapse"
    off = RecoveryGains(enabled=False)
    assert should_recover(off, 1.1, 3.0, 0.6, 1.5, 9.0, 9.0) == ""


def test_command_by_hand():
    """The front wheels along the front axle's velocity, minus k_r r; torque to free rolling;
    no front brake while catching, the stop's brake once in grip, the hold at rest."""
    V, beta, r, a, R, lock = 12.0, -0.5, 0.6, 1.5, 0.35, 0.6
    delta_align = math.atan2(V * math.sin(beta) + a * r, V * math.cos(beta))  # atan(-4.853 / 10.531)
    omega_free = V * math.cos(beta) / R  # 30.09 rad/s
    d, tau, brake = recovery_command(G, V, beta, r, omega_free - 1.0, a, R, lock, in_grip=False)
    assert delta_align == pytest.approx(-0.43183, abs=1e-5)
    assert d == pytest.approx(delta_align - G.k_r * r) and d == pytest.approx(-0.58183, abs=1e-5)
    assert tau == pytest.approx(G.k_omega * 1.0) and brake == G.catch_brake_nm == 0.0
    # beyond the lock: clipped; a wheel faster than free rolling: no torque
    d, tau, _ = recovery_command(G, V, -0.9, 1.0, omega_free + 5.0, a, R, lock, in_grip=False)
    assert d == -lock and tau == 0.0
    # torque capped
    _, tau, _ = recovery_command(G, V, beta, r, 0.0, a, R, lock, in_grip=False)
    assert tau == G.torque_max_nm
    # in grip: the stop, no torque
    d, tau, brake = recovery_command(G, 8.0, -0.05, 0.2, 20.0, a, R, lock, in_grip=True)
    assert tau == 0.0 and brake == G.stop_brake_nm
    assert d == pytest.approx(math.atan2(8.0 * math.sin(-0.05) + a * 0.2, 8.0 * math.cos(-0.05)) - G.k_r * 0.2)
    assert recovery_command(G, 0.2, 0.0, 0.0, 0.0, a, R, lock, in_grip=True) == (0.0, 0.0, G.hold_brake_nm)


def _perturbed(recovery: bool):
    sc = apply_overrides(load_scenario("figure8"), [
        "sim.start=drift", "sim.max_time_s=8", "sim.start_beta_offset_rad=0.3", f"controller.recovery={str(recovery).lower()}"])
    return run(sc)


def test_a_drift_started_at_0_9_rad_is_recovered_and_stopped_where_the_abort_spins():
    """From the steady drift with 0.3 rad more sideslip (0.9 rad): the recovery keeps |beta| below
    1.2 rad, never aborts, and brings the car to rest in STOP; without it (the ABORT at 1.0 rad,
    the gateway's safe stop) the same state spins out."""
    res = _perturbed(True)
    m, log = res.metrics, res.log
    assert m["recovered"] and not m["aborted"] and not m["spun_out"]
    assert np.abs(log["beta"]).max() < 1.2
    modes = log["mode"].astype(int)
    assert modes[0] == Mode.RECOVERY and modes[-1] == Mode.STOP
    assert set(np.unique(modes)) <= {int(Mode.RECOVERY), int(Mode.STOP)}
    assert log["V"][-1] < 0.1 and log["brake_cmd"][-1] == RecoveryGains().hold_brake_nm
    assert log["t"][-1] < 7.9  # the run ended at rest (the controller's stop), not on the time budget
    old = _perturbed(False)
    assert old.metrics["aborted"] and old.metrics["spun_out"] and not old.metrics["recovered"]
    assert np.abs(old.log["beta"]).max() > 1.2


def test_the_papers_experiments_run_without_the_recovery():
    for name in ("goh-baseline", "circle10-nopred", "figure8-nobrake", "latency"):
        assert BUILTINS[name].controller.recovery is False, name
    assert BUILTINS["figure8"].controller.recovery is True


def test_path_loss_after_a_recovery_is_no_spin_out():
    n = 50
    log = {"t": 0.01 * np.arange(n), "x": np.zeros(n), "y": np.zeros(n), "beta": np.zeros(n), "beta_ref": np.zeros(n),
           "V_ref": np.zeros(n), "e_lat": np.zeros(n), "dphi": np.zeros(n), "r": np.zeros(n), "V": np.ones(n),
           "in_drift_phase": np.ones(n, bool), "path_done": np.zeros(n, bool), "mode": np.full(n, int(Mode.DRIFT))}
    log["mode"][20:40] = int(Mode.RECOVERY)
    log["mode"][40:] = int(Mode.STOP)
    log["e_lat"][30:] = 12.0  # the straight-line stop leaves the path
    m = compute_metrics(log, 0.6, (0.0, 0.0))
    assert m["recovered"] and not m["spun_out"] and not m["aborted"]
    log["e_lat"][10] = 11.0  # lost before the recovery: a spin-out
    assert compute_metrics(log, 0.6, (0.0, 0.0))["spun_out"]
    log["e_lat"][10] = 0.0
    log["beta"][45] = 1.25  # a sideslip beyond 1.2 rad is one whatever the mode
    assert compute_metrics(log, 0.6, (0.0, 0.0))["spun_out"]


def test_no_recovery_in_the_nominal_drift_nor_at_its_entry():
    """circle10: the drift is initiated from grip (the NMI starts outside its tangent space, which
    is no reason to recover) and held for three laps without a recovery or an abort."""
    res = run(load_scenario("circle10"))
    assert not res.metrics["recovered"] and not res.metrics["aborted"] and res.metrics["completed"]
    assert int(Mode.RECOVERY) not in set(res.log["mode"].astype(int))
