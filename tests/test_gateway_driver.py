"""The safety driver wins: a driver override, the brake pedal or a steering torque above the
threshold, reported in the ECU's feedback frames, hands the car back at once (drift mode OFF,
torque 0, brake 0), latched until the operator disarms. Arming machine, gateway node (frames in,
frames out) and the whole chain in `driftgate sim` with the ECU emulation injecting each input."""

from __future__ import annotations

import numpy as np
import pytest

from driftgate.bus import messages as m
from driftgate.gateway.arming import DRIVER_REASONS, ArmingMachine
from driftgate.gateway.codec import Codec, FrameSender
from driftgate.gateway.core import GatewayConfig
from driftgate.gateway.node import GatewayNode, GatewayNodeConfig

OFF, ARMED, ACTIVE, STOP = m.MODE_OFF, m.MODE_ARMED, m.MODE_ACTIVE, m.MODE_SAFE_STOP
MS = 1_000_000


# --- the arming machine ------------------------------------------------------------------------
@pytest.mark.parametrize("state", [ACTIVE, STOP])
@pytest.mark.parametrize("reason", DRIVER_REASONS)
def test_a_driver_input_while_commanding_releases_to_off_and_latches(state, reason):
    a = ArmingMachine()
    a.state = state
    assert a.driver(reason)
    assert a.state == OFF and a.safe_stop_reason == reason and a.latched
    # a key still held (ARM, ACTIVE) never re-arms: refused and counted
    assert not a.request(ARMED, True) and not a.request(ACTIVE, True)
    assert a.state == OFF and a.rejected_requests == 2
    # the deliberate disarm clears the latch; then the usual arm -> activate
    assert a.request(OFF, True) and not a.latched and a.safe_stop_reason == ""
    assert a.request(ARMED, True) and a.request(ACTIVE, True) and a.state == ACTIVE


@pytest.mark.parametrize("state", [OFF, ARMED])
def test_a_driver_input_when_nothing_is_commanded_changes_nothing(state):
    a = ArmingMachine()
    a.state = state
    assert not a.driver("driver_braking")
    assert a.state == state and not a.latched


def test_an_unknown_driver_input_is_an_error():
    with pytest.raises(ValueError):
        ArmingMachine().driver("driver_sneezed")


# --- the gateway node: frames in, frames out -----------------------------------------------------
FEEDBACK = {
    "STEER_FB": {"SteerAngle": 0.1, "SteerRate": 0.0, "SteerTorqueDriver": 0.0},
    "ENGINE_FB": {"EngineTorque": 300.0, "EngineSpeed": 400.0, "Gear": 2},
    "WHEEL_SPEEDS": {"WheelSpeedFL": 30.0, "WheelSpeedFR": 30.0, "WheelSpeedRL": 40.0, "WheelSpeedRR": 40.0},
    "BRAKE_FB": {"BrakeTorque": 0.0, "BrakePressure": 0.0, "DriverBraking": 0},
    "VEHICLE_STATUS": {"DriftMode": ACTIVE, "DriverOverride": 0, "EscState": 0, "CommandsAccepted": 1,
                       "CmdSeqEcho": 0},
}


class Bench:
    """A gateway node driven to ACTIVE, with an ECU-side sender for feedback frames."""

    def __init__(self, steer_torque_nm: float = 3.0):
        self.codec = Codec()
        self.node = GatewayNode(GatewayNodeConfig(core=GatewayConfig(driver_steer_torque_nm=steer_torque_nm)),
                                self.codec)
        self.ecu = FrameSender(self.codec)
        self.t = 0
        self.seq = 0
        self.cycle()
        self.command()
        self.node.on_operator(m.OperatorArm(t_ns=self.t, request=ARMED, operator="test", seq=1), self.t)
        self.command()
        self.node.on_operator(m.OperatorArm(t_ns=self.t, request=ACTIVE, operator="test", seq=2), self.t)
        assert self.node.state == ACTIVE

    def command(self) -> list[tuple[int, bytes]]:
        self.t += 10 * MS
        self.seq += 1
        cmd = m.ControlCommand(t_ns=self.t, seq=self.seq, steer_angle_rad=0.1, engine_torque_nm=400.0,
                               brake_torque_nm=100.0, mode=3, source_seq=self.seq)
        return self.node.on_command(cmd, self.t)

    def cycle(self, **driver) -> list[tuple[int, bytes]]:
        """One ECU feedback cycle (five frames, VEHICLE_STATUS last) with the driver's signals set;
        the frames the gateway sends back during it."""
        out = []
        for name, values in FEEDBACK.items():
            v = dict(values, **{k: x for k, x in driver.items() if k in values})
            fid, data = self.ecu.encode(name, v)
            res = self.node.on_frame(fid, data, False, self.t + 5 * MS)
            out.extend(res.frames)
        return out

    def decoded(self, frames) -> dict[str, dict[str, float]]:
        return dict(self.codec.decode_frame(fid, data) for fid, data in frames)


@pytest.mark.parametrize("signal,value,reason", [("DriverOverride", 1, "driver_override"),
                                                 ("DriverBraking", 1, "driver_braking"),
                                                 ("SteerTorqueDriver", 3.5, "driver_steering"),
                                                 ("SteerTorqueDriver", -3.5, "driver_steering")])
def test_the_gateway_hands_the_car_back_in_the_frame_that_reports_the_driver(signal, value, reason):
    b = Bench()
    sent = b.cycle(**{signal: value})
    # at once: four command frames out during the feedback cycle itself, not at the next command
    assert len(sent) == 4
    f = b.decoded(sent)
    assert f["DRIFT_MODE_CMD"]["Mode"] == OFF
    assert f["DRIFT_TORQUE_CMD"]["EngineTorqueCmd"] == 0.0
    assert f["DRIFT_BRAKE_CMD"]["BrakeTorqueCmd"] == 0.0  # no brake fighting the driver
    assert b.node.state == OFF and b.node.core.arming.safe_stop_reason == reason
    assert any(f"released to the driver ({reason})" in e for e in b.node.events)
    # latched: the controller's commands and the still-held key change nothing
    for k in range(20):
        f = b.decoded(b.command())
        assert f["DRIFT_MODE_CMD"]["Mode"] == OFF and f["DRIFT_TORQUE_CMD"]["EngineTorqueCmd"] == 0.0
        b.node.on_operator(m.OperatorArm(t_ns=b.t, request=ACTIVE if k % 2 else ARMED, operator="test", seq=3 + k),
                           b.t)
        assert b.node.state == OFF
    assert b.node.status(b.t).safe_stop_reason == reason
    # the driver lets go, the operator disarms, arms, activates: ACTIVE again
    b.cycle()
    b.node.on_operator(m.OperatorArm(t_ns=b.t, request=OFF, operator="test", seq=30), b.t)
    b.node.on_operator(m.OperatorArm(t_ns=b.t, request=ARMED, operator="test", seq=31), b.t)
    b.command()
    b.node.on_operator(m.OperatorArm(t_ns=b.t, request=ACTIVE, operator="test", seq=32), b.t)
    assert b.node.state == ACTIVE


def test_a_hand_resting_on_the_wheel_below_the_threshold_is_not_a_takeover():
    b = Bench(steer_torque_nm=3.0)
    assert b.cycle(SteerTorqueDriver=2.9) == [] and b.node.state == ACTIVE
    assert b.cycle(SteerTorqueDriver=-3.0) == [] and b.node.state == ACTIVE  # "above", strictly


def test_the_driver_also_ends_a_safe_stop_and_its_brake_profile():
    b = Bench()
    for _ in range(5):  # the controller falls silent: the watchdog trips
        b.t += 10 * MS
        b.node.on_timer(b.t)
    assert b.node.state == STOP
    sent = b.cycle(DriverBraking=1)
    f = b.decoded(sent)
    assert f["DRIFT_MODE_CMD"]["Mode"] == OFF and f["DRIFT_BRAKE_CMD"]["BrakeTorqueCmd"] == 0.0
    assert b.node.core.arming.safe_stop_reason == "driver_braking"


def test_the_steering_torque_threshold_is_validated():
    for bad in (0.0, -1.0, float("nan"), 51.0):
        with pytest.raises(ValueError):
            GatewayConfig(driver_steer_torque_nm=bad)


# --- the whole chain: the ECU emulation injects the driver ---------------------------------------
@pytest.mark.parametrize("event,reason", [("override", "driver_override"), ("brake", "driver_braking"),
                                          ("steer", "driver_steering")])
def test_a_driver_taking_over_mid_drift_in_the_whole_chain(event, reason):
    from driftgate.simulator import runner
    from driftgate.simulator.scenario import apply_overrides, load_scenario

    at = 20.0  # mid-drift on the figure-eight
    sc = apply_overrides(load_scenario("figure8"), [f"sim.driver_event={event}", f"sim.driver_event_at_s={at}"])
    res = runner.run(sc)
    log = res.log
    t = log["t"]
    k = int(np.searchsorted(t, at))
    assert log["in_drift_phase"][k] and log["gateway_mode"][k - 1] == ACTIVE  # it was drifting
    # released within one ECU cycle (the feedback 5 ms after the INS sample): the next row sees it
    after = slice(k + 1, None)
    assert np.all(log["gateway_mode"][after] == OFF), log["gateway_mode"][k - 1:k + 4]
    assert np.all(log["ecu_mode"][after] == OFF)  # the ECU hands the car to the driver
    assert np.all(log["tau_cmd"][after] == 0.0)  # zero torque from then on, never ACTIVE again
    # the car came to rest under the driver, without a spin, and the run ended there
    assert abs(log["V"][-1]) < 0.1 and not res.metrics["spun_out"]
    assert np.max(np.abs(log["beta"][after])) < 1.0
    assert t[-1] < 45.0  # the stop ended the run (the figure-eight alone takes 51 s)


def test_a_feedback_dropout_mid_drift_ends_in_the_gateways_safe_stop():
    """Fault injection in the whole chain: the ECU's feedback cycle stops mid-drift. The gateway's
    50 ms frame timeout marks vehicle/feedback invalid, the controller aborts 50 ms later, the
    gateway safe-stops (controller_abort) and brakes the car to rest; no spin-out."""
    from driftgate.bus.messages import ControllerMode
    from driftgate.simulator import runner
    from driftgate.simulator.scenario import apply_overrides, load_scenario

    at = 20.0
    res = runner.run(apply_overrides(load_scenario("figure8"), [f"sim.feedback_dropout_at_s={at}"]))
    log = res.log
    t = log["t"]
    k = int(np.searchsorted(t, at))
    assert log["in_drift_phase"][k] and log["gateway_mode"][k] == ACTIVE
    abort = t[np.argmax(log["mode"] == ControllerMode.ABORT)]
    stop = t[np.argmax(log["gateway_mode"] == STOP)]
    assert at + 0.05 < abort <= at + 0.12, abort  # the frame timeout, then the 50 ms bound
    assert abort <= stop <= abort + 0.011, (abort, stop)  # the ECU sees it in the next period
    assert np.all(log["gateway_mode"][t >= stop] == STOP)
    assert abs(log["V"][-1]) < 0.1 and not res.metrics["spun_out"]
    assert t[-1] < 45.0  # at rest: the run ended there
