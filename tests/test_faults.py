"""Fault handling added for issue 10, each piece against hand-derived values, and `driftgate
faults`: every injection mid-drift through the one chain ends in its defined state."""

from __future__ import annotations

import subprocess
import sys

import pytest

from driftgate.bus import messages as m
from driftgate.bus.messages import MODE_ACTIVE, MODE_SAFE_STOP, ControlCommand
from driftgate.controller.node import ControllerNode
from driftgate.estimator.core import TIME_JUMP_MS, EstimatorCore
from driftgate.estimator.ncom import I_CHK2
from driftgate.gateway.core import GatewayConfig
from driftgate.simulator.faults import _shift_ncom_time  # the packet-time jump `driftgate faults` injects
from driftgate.simulator.ncom_emulator import NcomEmulator

from test_estimator_core import ORIGIN  # tests/ is on the path
from test_gateway_filters import active_gateway

MS = 1_000_000


class _Core:
    """A controller core that only counts its steps."""

    mode = int(m.ControllerMode.DRIFT)

    def reset(self, ins, fb):
        pass

    def step(self, ins, fb):
        return ControlCommand(t_ns=ins.t_ns, steer_angle_rad=0.1, engine_torque_nm=300.0, mode=self.mode)


def _node_in_control(steer=-0.21):
    node = ControllerNode(_Core())
    node.on_feedback(m.VehicleFeedback(t_ns=0, valid=True, drift_mode=MODE_ACTIVE, steer_angle_rad=steer))
    node.on_ins(m.InsState(t_ns=1000 * MS, seq=41, valid=True))
    return node


def test_the_ins_watch_aborts_at_most_50_ms_after_the_last_state():
    node = _node_in_control()
    # ticks every 10 ms after the last state at 1.000 s: 40 ms is still within the timeout
    assert node.on_timer(1010 * MS) is None and node.on_timer(1040 * MS) is None
    cmd = node.on_timer(1050 * MS)
    assert cmd is not None and cmd.mode == m.ControllerMode.ABORT
    assert (cmd.engine_torque_nm, cmd.brake_torque_nm, cmd.steer_angle_rad) == (0.0, 0.0, 0.1)  # the last command's
    assert cmd.seq == 2 and cmd.source_seq == 41 and node.ins_lost_at_ns == 1050 * MS
    assert node.on_timer(1060 * MS).seq == 3  # every tick while the INS is gone, seq increasing
    node.on_ins(m.InsState(t_ns=1070 * MS, seq=42, valid=True))  # states again: the watch is quiet
    assert node.on_timer(1080 * MS) is None and node.ins_lost_at_ns is None


def test_the_ins_watch_is_quiet_outside_control():
    node = ControllerNode(_Core())
    node.on_feedback(m.VehicleFeedback(t_ns=0, valid=True, drift_mode=m.MODE_ARMED))
    node.on_ins(m.InsState(t_ns=0, seq=1, valid=True))
    assert node.on_timer(10_000 * MS) is None  # before the hand-over nothing needs stopping
    assert ControllerNode(_Core()).on_timer(10_000 * MS) is None  # no state ever: nothing to judge


@pytest.mark.parametrize("jump_ms, invalid", [(+1000, True), (-500, True), (+150, True), (+60, False), (-60, False)])
def test_an_ins_packet_time_jump_publishes_that_state_invalid(jump_ms, invalid):
    """Packets every 10 ms of arrival time; the third one's NCOM time moved by jump_ms: beyond
    TIME_JUMP_MS (100 ms) against the arrival times it is a jump (state invalid, counted); the
    next packet, 10 ms on in both, is valid again. 60 ms either way (a late or bunched packet) is not."""
    em, es = NcomEmulator(ORIGIN), EstimatorCore(ORIGIN)
    out = []
    for k in range(5):
        t = 5000 * MS + k * 10 * MS
        pkt = em.packet(t, 0.1 * k, 0.0, 0.0, 10.0, 0.0, 0.0)
        out.append(es.on_ncom(_shift_ncom_time(pkt, jump_ms) if k == 2 else pkt, t))
    assert abs(jump_ms) - 10 > TIME_JUMP_MS or not invalid
    assert [s.valid for s in out] == [True, True, not invalid, not invalid, True]
    assert es.stats.time_jumps == (2 if invalid else 0)  # into the jump, and back out of it


def test_implausible_commands_are_dropped_like_nan_and_plausible_ones_saturated():
    g, seq = active_gateway(GatewayConfig(steer_rate_radps=1e6))
    good = g.on_command(ControlCommand(seq=seq, steer_angle_rad=0.2, engine_torque_nm=300.0), 10 * MS)
    # 950 Nm (above the 900 Nm limit, inside 1.5 x): saturated
    sat = g.on_command(ControlCommand(seq=seq + 1, steer_angle_rad=0.2, engine_torque_nm=950.0), 20 * MS)
    assert sat.engine_torque_nm == 900.0 and g.counters.rejected_range == 0
    # 1e6 Nm, 3 rad (beyond 1350 Nm / 0.89 rad), -5 Nm of brake: dropped, the last valid held
    for k, kw in enumerate(({"engine_torque_nm": 1e6}, {"steer_angle_rad": 3.0}, {"brake_torque_nm": -5.0},
                            {"engine_torque_nm": -151.0}, {"brake_torque_nm": 3001.0})):
        held = g.on_command(ControlCommand(seq=seq + 2 + k, **kw), 21 * MS + k)
        assert (held.steer_angle_rad, held.engine_torque_nm) == (sat.steer_angle_rad, 900.0)
    assert g.counters.rejected_range == 5 and good.mode == MODE_ACTIVE
    # no plausible command since 20 ms: the watchdog trips at 50 ms, whatever keeps arriving
    g.on_command(ControlCommand(seq=seq + 10, engine_torque_nm=1e6), 45 * MS)
    g.tick(51 * MS)
    assert g.state == MODE_SAFE_STOP


def test_a_safe_stop_leaving_the_path_is_no_spin_out():
    from driftgate.simulator.truthlog import TruthLog
    from driftgate.simulator.world import build_world
    from driftgate.simulator.scenario import load_scenario

    traj = build_world(load_scenario("figure8")).traj
    x0, y0 = float(traj.x[0]), float(traj.y[0])
    for gw_mode, spun in ((MODE_ACTIVE, True), (MODE_SAFE_STOP, False)):
        log = TruthLog(traj, 100)
        log.entered = True  # mid-drift
        log.add(m.SimTruth(t_ns=1, x_m=x0, y_m=y0 + 12.0, speed_mps=10.0, gateway_mode=gw_mode))  # 12 m off, beta 0
        assert log.spun_out is spun


def test_driftgate_faults_every_injection_ends_in_its_defined_state(tmp_path):
    """The whole table (17 injections at t = 20 s of the figure-eight, ~16 s): every fault detected
    and the car at rest, latched, never ACTIVE again; the tolerated one rejected with the drift going on.
    The detection times are the design's: the watchdog 30 ms after the last command, the driver's
    input in the next frame, the operator's e-stop at its next key message."""
    r = subprocess.run([sys.executable, "-m", "driftgate", "faults", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "every one ended in its defined state" in r.stdout
    import json

    res = {x["fault"]: x for x in json.loads((tmp_path / "faults.json").read_text())}
    assert len(res) == 17 and all(x["ok"] for x in res.values())
    assert res["controller crash"]["detected_after_ms"] <= 30.0
    assert res["controller crash"]["gateway"] == "SAFE_STOP (watchdog_timeout)"
    for name in ("estimator crash", "INS dropout"):
        assert res[name]["controller_abort_after_ms"] <= 50.0 and res[name]["at_rest_after_s"] is not None
    for name in ("driver override", "driver brakes", "driver steers"):
        assert res[name]["detected_after_ms"] <= 10.0 and res[name]["first_reaction"] == "gateway OFF"
    assert res["operator e-stop"]["gateway"] == "SAFE_STOP (operator_estop)"
    assert res["command non-finite"]["detected_after_ms"] is None
    assert not any(x["active_again"] for x in res.values())
    assert (tmp_path / "faults.md").read_text().startswith("| fault |")


def test_a_restarted_gateway_refuses_a_key_held_since_before_it_started():
    """A new gateway process (systemd restarted it) receives the operator's held key mid-hold:
    seq 37, ARM then ACTIVE, 10 Hz, with a fresh command stream: it stays OFF, says why once, and
    arms only after it has seen the key released (here: an OFF request, then a new press)."""
    from driftgate.gateway.codec import Codec
    from driftgate.gateway.node import GatewayNode, GatewayNodeConfig

    gw = GatewayNode(GatewayNodeConfig(), Codec())
    for k in range(20):
        t = k * 100 * MS
        gw.on_command(ControlCommand(t_ns=t, seq=k + 1), t)
        gw.on_operator(m.OperatorArm(request=m.MODE_ARMED if k < 5 else MODE_ACTIVE, seq=37 + k), t)
        gw.on_timer(t)
    assert gw.state == m.MODE_OFF and gw.refused_held_key == 20
    assert sum("held since before this gateway started" in e for e in gw.events) == 1
    gw.on_operator(m.OperatorArm(request=m.MODE_OFF, seq=57), 2000 * MS)  # let go
    gw.on_command(ControlCommand(t_ns=2010 * MS, seq=30), 2010 * MS)
    gw.on_operator(m.OperatorArm(request=m.MODE_ARMED, seq=1), 2010 * MS)  # a new press
    assert gw.state == m.MODE_ARMED


def test_a_restarted_controller_never_takes_the_car_back():
    """The controller restarts mid-drift (its seq starts at 1 again): the gateway's watchdog sees
    the sequence go back: SAFE_STOP, latched; the operator's key still held on ACTIVE and the new
    controller's fresh stream do not make it ACTIVE again."""
    g, seq = active_gateway()
    for k in range(10):
        g.on_command(ControlCommand(seq=seq + k, engine_torque_nm=300.0), (10 + k) * MS)
    assert g.state == MODE_ACTIVE
    g.on_command(ControlCommand(seq=1), 30 * MS)  # the restarted controller's first command
    assert g.state == MODE_SAFE_STOP and g.counters.trip_reasons == {"seq_back": 1}
    for k in range(2, 50):
        g.on_command(ControlCommand(seq=k), (30 + k) * MS)
        g.on_operator(m.OperatorArm(request=MODE_ACTIVE, seq=100 + k), (30 + k) * MS)
    assert g.state == MODE_SAFE_STOP


def _stream_at(em, t_ms: int, x_m: float) -> tuple[bytes, int]:
    return em.packet(t_ms * MS, x_m, 0.0, 0.0, 10.0, 0.0, 0.0), t_ms * MS


def test_garbage_passing_checksum_1_cannot_make_the_next_true_packet_a_time_jump():
    """One garbage datagram in 256 passes checksum 1. Its time (here 30 s ahead) is not taken: the
    next true packet is valid, no time jump."""
    em, es = NcomEmulator(ORIGIN), EstimatorCore(ORIGIN)
    assert es.on_ncom(*_stream_at(em, 5000, 0.0)).valid
    junk = bytearray(_shift_ncom_time(em.packet(5010 * MS, 0.1, 0.0, 0.0, 10.0, 0.0, 0.0), 30_000))
    junk[I_CHK2] ^= 0xFF  # batch B broken: batch A alone passes
    assert es.on_ncom(bytes(junk), 5010 * MS) is None and es.stats.partial_a_only == 1
    s = es.on_ncom(*_stream_at(em, 5020, 0.2))
    assert s.valid and es.stats.time_jumps == 0


def test_a_position_farther_than_the_car_can_move_is_dropped():
    """At 10 m/s, 10 ms apart: 3 m + 2 x 10 m/s x 0.01 s = 3.2 m is the most a batch B may move.
    50 m: dropped, counted; the stream goes on from the last good position; after 1 s without
    an accepted position any position is taken again."""
    em, es = NcomEmulator(ORIGIN), EstimatorCore(ORIGIN)
    assert es.on_ncom(*_stream_at(em, 5000, 0.0)).valid
    assert es.on_ncom(*_stream_at(em, 5010, 50.0)) is None and es.stats.position_jumps == 1
    assert es.on_ncom(*_stream_at(em, 5020, 3.1)) is not None  # 3.1 m in 20 ms: within 3.4 m
    assert es.on_ncom(*_stream_at(em, 5030, 6.5)) is None and es.stats.position_jumps == 2  # 3.4 m > 3.2
    s = es.on_ncom(*_stream_at(em, 6100, 500.0))  # 1.08 s after the last accepted one
    assert s is not None and s.x_m == pytest.approx(500.0, abs=0.01)


def test_clock_jumps_at_the_gateway_never_open_a_limit_or_freshen_a_command():
    """The gateway's own clock jumps back 5 s: its core time never goes back (the rate limit does
    not open, an old command does not become fresh: the watchdog still trips 30 ms after the last
    command); a jump forward is time without commands: the watchdog trips at once."""
    from driftgate.gateway.codec import Codec
    from driftgate.gateway.node import GatewayNode, GatewayNodeConfig

    def active(t0):
        gw = GatewayNode(GatewayNodeConfig(), Codec())
        gw.on_command(ControlCommand(seq=1), t0)
        gw.on_operator(m.OperatorArm(request=m.MODE_ARMED, seq=1), t0)
        gw.on_operator(m.OperatorArm(request=MODE_ACTIVE, seq=2), t0)
        assert gw.state == MODE_ACTIVE
        return gw

    gw = active(10_000 * MS)
    gw.on_command(ControlCommand(seq=2, steer_angle_rad=0.5), 10_010 * MS)  # rate-limited: 0.03 rad
    gw.on_command(ControlCommand(seq=3, steer_angle_rad=0.5), 5_010 * MS)  # the clock went back 5 s
    assert gw.core._steer == pytest.approx(0.03)  # no time passed for the limiter: no opening
    gw.on_timer(5_050 * MS)  # still "10.010 s" for the core: fresh
    gw.on_operator(m.OperatorArm(request=MODE_ACTIVE, seq=3), 5_050 * MS)
    assert gw.state == MODE_ACTIVE
    gw = active(10_000 * MS)
    gw.on_command(ControlCommand(seq=2), 10_010 * MS)
    gw.on_timer(11_010 * MS)  # a jump forward by 1 s
    assert gw.state == MODE_SAFE_STOP


def test_the_drift_controller_aborts_when_the_state_clock_goes_back():
    from driftgate.controller.base import make_controller
    from driftgate.mission.build import build_mission
    from driftgate.mission.config import mission_with_overrides

    ctl = make_controller(build_mission(mission_with_overrides("figure8", [])))
    fb = m.VehicleFeedback(t_ns=0, valid=True, drift_mode=MODE_ACTIVE)
    s0 = m.InsState(t_ns=1000 * MS, seq=1, valid=True, nav_status=4, vx_mps=0.1)
    ctl.reset(s0, fb)
    assert ctl.step(s0, fb).mode != m.ControllerMode.ABORT
    assert ctl.step(msgspec_replace(s0, t_ns=1010 * MS, seq=2), fb).mode != m.ControllerMode.ABORT
    assert ctl.step(msgspec_replace(s0, t_ns=1005 * MS, seq=3), fb).mode == m.ControllerMode.ABORT


def msgspec_replace(s, **kw):
    import msgspec

    return msgspec.structs.replace(s, **kw)
