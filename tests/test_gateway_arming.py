"""Arming state machine: every (state, request) transition, table-driven, and through the core."""

from __future__ import annotations

import pytest

from driftgate.bus.messages import (
    MODE_ACTIVE,
    MODE_ARMED,
    MODE_OFF,
    MODE_SAFE_STOP,
    ControlCommand,
    OperatorArm,
    VehicleFeedback,
)
from driftgate.gateway import arming
from driftgate.gateway.arming import ArmingMachine
from driftgate.gateway.core import GatewayCore

OFF, ARMED, ACTIVE, STOP = MODE_OFF, MODE_ARMED, MODE_ACTIVE, MODE_SAFE_STOP
MS = 1_000_000

# (state, request, command stream fresh) -> (next state, accepted)
CASES = [
    (OFF, OFF, True, OFF, True),
    (OFF, ARMED, True, ARMED, True),
    (OFF, ACTIVE, True, OFF, False),
    (ARMED, OFF, True, OFF, True),
    (ARMED, ARMED, True, ARMED, True),
    (ARMED, ACTIVE, True, ACTIVE, True),
    (ARMED, ACTIVE, False, ARMED, False),  # no fresh commands: activation refused
    (ACTIVE, OFF, True, STOP, True),
    (ACTIVE, ARMED, True, STOP, True),
    (ACTIVE, ACTIVE, True, ACTIVE, True),
    (STOP, OFF, True, OFF, True),
    (STOP, ARMED, True, STOP, False),  # latched
    (STOP, ACTIVE, True, STOP, False),
    (OFF, STOP, True, OFF, True),  # the e-stop: nothing to stop, latched OFF
    (ARMED, STOP, True, OFF, True),
    (ACTIVE, STOP, True, STOP, True),
    (STOP, STOP, True, STOP, True),
]


def _machine_in(state: int) -> ArmingMachine:
    m = ArmingMachine()
    m.state = state
    return m


def test_table_covers_every_state_and_request():
    assert set(arming.TRANSITIONS) == {(s, r) for s in (OFF, ARMED, ACTIVE, STOP) for r in arming.REQUESTS}
    assert {(s, r) for s, r, *_ in CASES} == set(arming.TRANSITIONS)


@pytest.mark.parametrize("state,req,fresh,nxt,accepted", CASES)
def test_transition(state, req, fresh, nxt, accepted):
    m = _machine_in(state)
    assert m.request(req, fresh) is accepted
    assert m.state == nxt
    assert m.rejected_requests == int(not accepted)


@pytest.mark.parametrize("state,nxt", [(OFF, OFF), (ARMED, ARMED), (ACTIVE, STOP), (STOP, STOP)])
def test_fault(state, nxt):
    m = _machine_in(state)
    m.fault("watchdog_timeout")
    assert m.state == nxt
    if state == ACTIVE:
        assert m.safe_stop_reason == "watchdog_timeout"


def test_unknown_request_rejected():
    m = ArmingMachine()
    assert not m.request(7, True) and m.state == OFF


def test_safe_stop_latched_until_disarm_then_arm():
    m = _machine_in(ACTIVE)
    m.fault("watchdog_seq_back")
    assert not m.request(ARMED, True) and m.state == STOP
    assert m.request(OFF, True) and m.state == OFF and m.safe_stop_reason == ""
    assert m.request(ARMED, True) and m.request(ACTIVE, True) and m.state == ACTIVE


@pytest.mark.parametrize("state", [OFF, ARMED])
def test_an_estop_with_nothing_commanded_latches_off_until_a_disarm(state):
    m = _machine_in(state)
    assert m.request(STOP, True) and m.state == OFF and m.latched and m.safe_stop_reason == "operator_estop"
    assert not m.request(ARMED, True) and not m.request(ACTIVE, True) and m.state == OFF
    assert m.request(STOP, True) and m.latched  # a repeated e-stop (a held button) is no rejection
    assert m.rejected_requests == 2
    assert m.request(OFF, True) and not m.latched and m.safe_stop_reason == ""
    assert m.request(ARMED, True) and m.state == ARMED


def test_an_estop_while_active_is_a_latched_safe_stop():
    m = _machine_in(ACTIVE)
    assert m.request(STOP, True) and m.state == STOP and m.safe_stop_reason == "operator_estop"
    assert not m.request(ACTIVE, True) and not m.request(ARMED, True) and m.state == STOP
    assert m.request(STOP, True) and m.safe_stop_reason == "operator_estop"
    assert m.request(OFF, True) and m.state == OFF and m.request(ARMED, True) and m.state == ARMED


# --- through the core ------------------------------------------------------------------------


def _active_core() -> GatewayCore:
    """A core armed, activated on a fresh stream, and driving (500 Nm) at 10 ms."""
    g = GatewayCore()
    g.on_operator(OperatorArm(request=ARMED), 0)
    g.on_command(ControlCommand(seq=1), 0)
    g.on_operator(OperatorArm(request=ACTIVE), 0)
    g.on_command(ControlCommand(seq=2, engine_torque_nm=500.0), 10 * MS)
    return g


def test_core_estop_while_active_brakes_on_the_safe_stop_profile():
    g = _active_core()
    g.on_operator(OperatorArm(request=STOP, operator="trackside"), 15 * MS)
    assert g.state == STOP and g.arming.safe_stop_reason == "operator_estop"
    out = g.tick(20 * MS)
    assert out is not None and out.mode == STOP and out.engine_torque_nm == 0.0 and out.brake_torque_nm > 0.0
    out = g.on_command(ControlCommand(seq=3, engine_torque_nm=500.0), 30 * MS)
    assert out.mode == STOP and out.engine_torque_nm == 0.0  # the controller cannot undo it


def test_core_outputs_per_state():
    g = GatewayCore()
    cmd = ControlCommand(seq=1, steer_angle_rad=0.0, engine_torque_nm=400.0, brake_torque_nm=100.0)
    out = g.on_command(cmd, 0)
    assert out.mode == OFF and out.engine_torque_nm == 0.0 and out.brake_torque_nm == 0.0
    assert g.on_operator(OperatorArm(request=ARMED, operator="alice"), 1 * MS)
    out = g.on_command(ControlCommand(seq=2, engine_torque_nm=400.0), 10 * MS)
    assert out.mode == ARMED and out.engine_torque_nm == 0.0
    assert g.on_operator(OperatorArm(request=ACTIVE), 15 * MS)
    out = g.on_command(ControlCommand(seq=3, engine_torque_nm=400.0, brake_torque_nm=20.0), 20 * MS)
    assert out.mode == ACTIVE and out.engine_torque_nm == 400.0 and out.brake_torque_nm == 20.0
    assert g.status(20 * MS).armed_by == "alice"
    assert g.counters.ignored_not_active == 2


def test_core_activation_refused_without_fresh_commands():
    g = GatewayCore()
    g.on_operator(OperatorArm(request=ARMED), 0)
    assert not g.on_operator(OperatorArm(request=ACTIVE), 0)  # never a command
    g.on_command(ControlCommand(seq=1), 0)
    assert not g.on_operator(OperatorArm(request=ACTIVE), 30 * MS)  # 30 ms old: too old
    assert g.on_operator(OperatorArm(request=ACTIVE), 29 * MS)


def test_core_activation_starts_steering_from_measured_angle():
    g = GatewayCore()
    g.on_feedback(VehicleFeedback(steer_angle_rad=-0.2))
    g.on_operator(OperatorArm(request=ARMED), 0)
    g.on_command(ControlCommand(seq=1, steer_angle_rad=0.3), 0)
    g.on_operator(OperatorArm(request=ACTIVE), 0)
    out = g.on_command(ControlCommand(seq=2, steer_angle_rad=0.3), 10 * MS)
    assert out.steer_angle_rad == pytest.approx(-0.2 + 0.03)  # from the wheels, at the 3 rad/s limit


def test_core_operator_disarm_while_active_is_a_safe_stop():
    g = _active_core()
    g.on_operator(OperatorArm(request=OFF), 15 * MS)
    assert g.state == STOP and g.arming.safe_stop_reason == "operator_disarm"
    out = g.tick(20 * MS)
    assert out.mode == STOP and out.engine_torque_nm == 0.0
    assert g.counters.watchdog_trips == 0
    g.on_operator(OperatorArm(request=OFF), 30 * MS)
    assert g.state == OFF and g.tick(40 * MS) is None


def test_core_a_controller_abort_is_the_gateways_latched_safe_stop():
    from driftgate.bus.messages import ControllerMode

    g = GatewayCore()
    g.on_operator(OperatorArm(request=ARMED), 0)
    g.on_command(ControlCommand(seq=1, mode=ControllerMode.ABORT), 0)  # ARMED: nothing to stop
    assert g.state == ARMED
    g.on_operator(OperatorArm(request=ACTIVE), 0)
    g.on_command(ControlCommand(seq=2, engine_torque_nm=500.0, mode=ControllerMode.DRIFT), 10 * MS)
    out = g.on_command(ControlCommand(seq=3, engine_torque_nm=0.0, brake_torque_nm=2000.0,
                                      mode=ControllerMode.ABORT), 20 * MS)
    assert g.state == STOP and g.arming.safe_stop_reason == "controller_abort"
    assert out.mode == STOP and g.counters.controller_aborts == 1 and g.counters.watchdog_trips == 0
    out = g.on_command(ControlCommand(seq=4, engine_torque_nm=400.0, mode=ControllerMode.DRIFT), 30 * MS)
    assert out.mode == STOP and out.engine_torque_nm == 0.0  # latched: the controller cannot undo it
