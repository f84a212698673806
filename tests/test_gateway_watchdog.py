"""Command watchdog on a simulated clock, and the safe stop it triggers in the core."""

from __future__ import annotations

import math

import pytest

from driftgate.bus.messages import MODE_ACTIVE, MODE_ARMED, MODE_SAFE_STOP, ControlCommand, OperatorArm
from driftgate.gateway.core import GatewayConfig, GatewayCore
from driftgate.gateway.filters import SafeStopConfig
from driftgate.gateway.watchdog import TRIP_SEQ_BACK, TRIP_SEQ_STALL, TRIP_TIMEOUT, CommandWatchdog

MS = 1_000_000


def test_watchdog_timer_29ms_ok_30ms_trips():
    w = CommandWatchdog(30 * MS)
    assert w.on_command(1, 100 * MS) is None
    assert w.check(129 * MS) is None
    assert w.check(130 * MS - 1) is None
    assert w.check(130 * MS) == TRIP_TIMEOUT  # 30 ms of silence: the 100 Hz tick at +30 ms stops the car


def test_watchdog_late_command_trips():
    w = CommandWatchdog(30 * MS)
    w.on_command(1, 0)
    assert w.on_command(2, 29 * MS) is None
    assert w.on_command(3, 60 * MS) == TRIP_TIMEOUT  # 31 ms after the previous one


def test_watchdog_sequence_stall_and_back():
    w = CommandWatchdog(30 * MS)
    w.on_command(5, 0)
    assert w.on_command(5, 10 * MS) == TRIP_SEQ_STALL
    assert w.on_command(4, 20 * MS) == TRIP_SEQ_BACK
    assert w.on_command(5, 25 * MS) is None  # baseline follows the newest number
    assert w.on_command(9, 30 * MS) is None  # gaps forward are fine (lost messages)


def test_watchdog_rejected_payloads_are_not_fresh():
    w = CommandWatchdog(30 * MS)
    w.on_command(1, 0)
    for k, t in enumerate(range(10, 40, 10)):
        w.on_command(2 + k, t * MS, payload_ok=False)
    assert w.check(31 * MS) == TRIP_TIMEOUT


def _active(cfg: GatewayConfig | None = None) -> GatewayCore:
    g = GatewayCore(cfg)
    g.on_operator(OperatorArm(request=MODE_ARMED), 0)
    g.on_command(ControlCommand(seq=1), 0)
    assert g.on_operator(OperatorArm(request=MODE_ACTIVE), 0)
    return g


@pytest.mark.parametrize("gap_ms,trips", [(20, False), (29, False), (30, True), (31, True)])
def test_core_watchdog_timing_on_simulated_clock(gap_ms, trips):
    g = _active()
    g.on_command(ControlCommand(seq=2, engine_torque_nm=300.0), 10 * MS)
    out = g.tick((10 + gap_ms) * MS)
    assert (g.state == MODE_SAFE_STOP) is trips
    assert (out is not None) is trips
    assert g.counters.watchdog_trips == int(trips)
    if trips:
        assert out.engine_torque_nm == 0.0 and out.mode == MODE_SAFE_STOP
        assert g.arming.safe_stop_reason == "watchdog_timeout"


@pytest.mark.parametrize("seq,reason", [(2, "seq_stall"), (1, "seq_back")])
def test_core_sequence_faults_trip(seq, reason):
    g = _active()
    g.on_command(ControlCommand(seq=2, engine_torque_nm=300.0), 10 * MS)
    out = g.on_command(ControlCommand(seq=seq, engine_torque_nm=800.0), 20 * MS)
    assert g.state == MODE_SAFE_STOP and out.mode == MODE_SAFE_STOP and out.engine_torque_nm == 0.0
    assert g.counters.trip_reasons == {reason: 1} and g.counters.rejected_sequence == 1
    # latched: good commands do not bring it back
    out = g.on_command(ControlCommand(seq=10, engine_torque_nm=800.0), 30 * MS)
    assert out.mode == MODE_SAFE_STOP and out.engine_torque_nm == 0.0


def test_core_persistent_nan_trips_the_watchdog():
    g = _active()
    g.on_command(ControlCommand(seq=2, engine_torque_nm=300.0), 10 * MS)
    for k in range(1, 5):
        g.on_command(ControlCommand(seq=2 + k, steer_angle_rad=math.nan), (10 + 10 * k) * MS)
        g.tick((10 + 10 * k) * MS)
    assert g.state == MODE_SAFE_STOP and g.counters.rejected_nonfinite == 4


def test_core_safe_stop_ramp_values():
    cfg = GatewayConfig(steer_rate_radps=1e6, safe_stop=SafeStopConfig(
        brake_target_nm=1200.0, brake_rate_nmps=2000.0, steer_hold_s=0.2, steer_rate_radps=0.4))
    g = _active(cfg)
    g.on_command(ControlCommand(seq=2, steer_angle_rad=-0.5, engine_torque_nm=600.0,
                                brake_torque_nm=200.0), 10 * MS)
    first = g.tick(41 * MS)  # trips: 31 ms without a command; safe stop starts at 41 ms
    assert (first.steer_angle_rad, first.engine_torque_nm, first.brake_torque_nm) == (-0.5, 0.0, 200.0)
    frames = {t: g.tick(t * MS) for t in (141, 241, 341, 741, 2000)}
    assert frames[141].brake_torque_nm == pytest.approx(400.0)  # +2000 Nm/s * 0.1 s
    assert frames[141].steer_angle_rad == -0.5  # held for 0.2 s
    assert frames[341].steer_angle_rad == pytest.approx(-0.46)  # 0.1 s of 0.4 rad/s towards 0
    assert frames[741].brake_torque_nm == 1200.0  # reached the target and stays there
    assert frames[2000].steer_angle_rad == 0.0 and frames[2000].engine_torque_nm == 0.0
    assert all(f.mode == MODE_SAFE_STOP for f in frames.values())
    # a command during the safe stop gets the same profile, not its own set-points
    out = g.on_command(ControlCommand(seq=3, steer_angle_rad=0.3, engine_torque_nm=900.0), 141 * MS)
    assert out.engine_torque_nm == 0.0 and out.brake_torque_nm == pytest.approx(400.0)


def test_tick_is_silent_when_healthy_or_not_active():
    g = GatewayCore()
    assert g.tick(0) is None and g.tick(10**12) is None  # OFF: no watchdog
    g = _active()
    g.on_command(ControlCommand(seq=2), 10 * MS)
    assert g.tick(20 * MS) is None


def test_status_counters():
    g = _active()
    g.on_command(ControlCommand(seq=2, brake_torque_nm=2500.0), 10 * MS)  # saturated (5000: implausible, dropped)
    g.on_command(ControlCommand(seq=3, engine_torque_nm=math.inf), 20 * MS)
    g.tick(60 * MS)
    s = g.status(60 * MS)
    assert s.state == MODE_SAFE_STOP and s.watchdog_trips == 1 and s.saturations >= 1
    assert s.commands_rx == 3 and s.last_command_seq == 3 and s.safe_stop_reason == "watchdog_timeout"
    assert s.commands_rejected == 1 and s.commands_ignored == 1  # the NaN one; the one sent before activation
