"""Fault injection in the whole chain (`driftgate sim`): each fault ends in a defined safe state."""

from __future__ import annotations

import numpy as np

from driftgate.bus.messages import MODE_ACTIVE, MODE_SAFE_STOP, ControllerMode
from driftgate.simulator import runner
from driftgate.simulator.scenario import apply_overrides, load_scenario


def test_a_degraded_ins_solution_mid_drift_ends_in_the_gateways_safe_stop():
    """The RT3000 drops from RTK to SPS with 4 satellites at 20 s: the estimator publishes the
    state invalid at once, the controller aborts on it, the gateway safe-stops (controller_abort)
    in the same period and brakes the car to rest, without a spin."""
    at = 20.0
    res = runner.run(apply_overrides(load_scenario("figure8"), [f"sim.ins_degrade_at_s={at}"]))
    log = res.log
    t = log["t"]
    k = int(np.searchsorted(t, at))
    assert log["in_drift_phase"][k - 1] and log["gateway_mode"][k - 1] == MODE_ACTIVE
    abort = t[np.argmax(log["mode"] == ControllerMode.ABORT)]
    stop = t[np.argmax(log["gateway_mode"] == MODE_SAFE_STOP)]
    assert at <= abort <= at + 0.011 and abort <= stop <= abort + 0.011, (abort, stop)
    assert np.all(log["gateway_mode"][t >= stop] == MODE_SAFE_STOP)
    assert abs(log["V"][-1]) < 0.1 and not res.metrics["spun_out"]
    assert t[-1] < 45.0
