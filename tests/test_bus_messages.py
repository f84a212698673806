"""bus/messages.py and bus/keys.py: round trips, strict decoding, the key table."""

from __future__ import annotations

import msgspec
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from driftgate.bus import keys
from driftgate.bus import messages as m

SAMPLES: list[msgspec.Struct] = [
    m.InsState(t_ns=1, x_m=1.5, y_m=-2.0, psi_rad=0.3, vx_mps=13.0, vy_mps=-8.0, yaw_rate_radps=0.6,
               ax_mps2=0.1, ay_mps2=9.0, speed_mps=15.3, beta_rad=-0.55, nav_status=4, valid=True, age_s=0.004, seq=9),
    m.VehicleFeedback(t_ns=2, steer_angle_rad=-0.4, engine_torque_nm=420.0, brake_torque_nm=80.0,
                      wheel_speed_rear_radps=55.0, wheel_speed_fl_radps=40.0, wheel_speed_fr_radps=41.0,
                      drift_mode=2, valid=True, seq=3),
    m.ControlCommand(t_ns=3, seq=77, steer_angle_rad=-0.5, engine_torque_nm=500.0, brake_torque_nm=0.0, mode=2, source_seq=76),
    m.ControlDebug(t_ns=4, seq=5, source_seq=4, mode=3, ts_status=1,
                   ts_boundary_rdot_radps2=[0.0, 1.0, 2.0], ts_boundary_phidot_radps=[0.5, 0.4, 0.3],
                   ts_fold_rdot_radps2=[1.0], ts_fold_phidot_radps=[2.0], ts_demand=[0.1, 0.2], ts_projected=[0.1, 0.15],
                   pred_t_s=[0.0, 0.01], pred_x_m=[1.0, 1.1], pred_y_m=[2.0, 2.1], pred_psi_rad=[0.0, 0.01],
                   pred_beta_rad=[-0.6, -0.61], gamma_des_rad=0.3, omega_des_radps=60.0, fxr_des_n=4000.0,
                   r_syn_radps=0.62, r_ref_radps=0.6, beta_ref_rad=-0.6, v_ref_mps=13.8, v_eq_mps=13.5,
                   e_lat_m=0.2, dphi_rad=0.01, s_m=33.0),
    m.GatewayStatus(t_ns=5, state=m.MODE_SAFE_STOP, safe_stop_reason="watchdog", armed_by="op", last_command_seq=10,
                    commands_rx=100, commands_rejected=1, frames_tx=400, frames_rx=500, crc_errors=2,
                    counter_errors=3, frame_timeouts=4, decode_errors=5, watchdog_trips=1, saturations=6, seq=7),
    m.Heartbeat(t_ns=6, service="gateway", seq=8, status=m.HEALTH_DEGRADED, pid=1234, decode_errors=1,
                deadline_misses=2, note="x"),
    m.SimTruth(t_ns=7, seq=1, x_m=1.0, y_m=2.0, psi_rad=0.1, vx_mps=10.0, vy_mps=-5.0, yaw_rate_radps=0.5,
               speed_mps=11.2, beta_rad=-0.46, omega_rear_radps=50.0, omega_rear_meas_radps=49.5, steer_angle_rad=-0.3,
               engine_torque_nm=300.0, brake_torque_nm=10.0, steer_cmd_rad=-0.31, engine_torque_cmd_nm=320.0,
               brake_cmd_nm=0.0, ax_mps2=0.2, ay_mps2=-7.5, fz_rl_n=5000.0, fz_rr_n=6500.0, mu=0.9, ecu_mode=2,
               gateway_mode=2, controller_mode=3),
    m.OperatorArm(t_ns=8, request=m.MODE_ACTIVE, operator="trackside", seq=2),
    m.SimClock(t_ns=5_000_000, step=2, phase=1),
    m.SimClock(step=0, hello=True, participants=["gateway", "operator"]),
    m.ClockAck(t_ns=5_000_000, service="gateway", seq=9, step=2, ready=True, linked=True,
               consumed={"sim/clock": 4, "control/command": 1}, published={"can/vehicle": 4}, next_timer_ns=10_000_000),
    m.CanFrame(t_ns=9, arbitration_id=0x1ABCDEF0, data=b"\x01\x02\x03", is_extended=True, dlc=3, sender=42),
    m.CanFrame(t_ns=10, arbitration_id=0x7FF, data=b"", dlc=4, is_remote=True),
    m.CanFrame(t_ns=11, arbitration_id=0x123, data=bytes(64), dlc=64, is_fd=True),
    m.NcomDatagram(t_ns=12, seq=4, data=bytes(range(72))),
]
TYPES = sorted({type(s) for s in SAMPLES}, key=lambda t: t.__name__)


def test_samples_cover_every_table_type():
    assert {s.type for s in keys.KEYS.values()} <= set(TYPES)


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda s: type(s).__name__)
def test_round_trip(msg):
    assert m.decode(m.encode(msg), type(msg)) == msg
    assert m.decode(m.encode(type(msg)()), type(msg)) == type(msg)()  # defaults too


@pytest.mark.parametrize("typ", TYPES, ids=lambda t: t.__name__)
def test_wrong_version_rejected(typ):
    payload = m.encode(typ(v=m.SCHEMA_VERSION + 1))
    with pytest.raises(m.MessageError, match="schema version"):
        m.decode(payload, typ)


@pytest.mark.parametrize("typ", TYPES, ids=lambda t: t.__name__)
def test_unknown_field_and_wrong_type_rejected(typ):
    d = msgspec.to_builtins(typ())
    with pytest.raises(m.MessageError):
        m.decode(msgspec.msgpack.encode({**d, "extra": 1}), typ)
    with pytest.raises(m.MessageError):
        m.decode(msgspec.msgpack.encode({**d, "t_ns": "soon"}), typ)
    with pytest.raises(m.MessageError):
        m.decode(msgspec.msgpack.encode([1, 2, 3]), typ)


@pytest.mark.parametrize(
    "fields",
    [
        dict(arbitration_id=0x800, data=b"", dlc=0),  # standard id > 11 bits
        dict(arbitration_id=0x2000_0000, data=b"", dlc=0, is_extended=True),  # > 29 bits
        dict(arbitration_id=1, data=b"\x00\x01", dlc=3),  # dlc != len(data)
        dict(arbitration_id=1, data=bytes(9), dlc=9),  # classic frame > 8 bytes
        dict(arbitration_id=1, data=b"\x00", dlc=1, is_remote=True),  # remote frame with data
        dict(arbitration_id=-1, data=b"", dlc=0),
    ],
)
def test_can_frame_validation_on_decode(fields):
    payload = msgspec.msgpack.encode({**msgspec.to_builtins(m.CanFrame()), **fields})
    with pytest.raises(m.MessageError):
        m.decode(payload, m.CanFrame)


def test_control_debug_inconsistent_arrays_rejected():
    base = msgspec.to_builtins(m.ControlDebug())
    for bad in (
        {"ts_boundary_rdot_radps2": [1.0], "ts_boundary_phidot_radps": []},
        {"ts_demand": [1.0]},
        {"pred_x_m": [1.0], "pred_y_m": [1.0], "pred_psi_rad": [], "pred_beta_rad": [1.0]},
    ):
        with pytest.raises(m.MessageError):
            m.decode(msgspec.msgpack.encode({**base, **bad}), m.ControlDebug)
    with pytest.raises(ValueError):
        m.ControlDebug(ts_demand=[1.0])


@given(st.sampled_from(TYPES), st.binary(max_size=200))
@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_arbitrary_bytes_decode_or_message_error(typ, payload):
    try:
        msg = m.decode(payload, typ)
    except m.MessageError:
        return
    assert isinstance(msg, typ)


_leaf = st.one_of(st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(), st.text(max_size=5),
                  st.binary(max_size=70))
_value = st.recursive(_leaf, lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=3), c, max_size=3),
                      max_leaves=8)


@st.composite
def near_valid(draw):
    typ = draw(st.sampled_from(TYPES))
    d = msgspec.to_builtins(typ())
    fields = list(d) + ["bogus"]
    for f in draw(st.lists(st.sampled_from(fields), max_size=3)):
        d[f] = draw(_value)
    for f in draw(st.lists(st.sampled_from(list(d)), max_size=2)):
        d.pop(f, None)
    return typ, msgspec.msgpack.encode(d)


@given(near_valid())
@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_near_valid_payloads_decode_or_message_error(case):
    typ, payload = case
    try:
        msg = m.decode(payload, typ)
    except m.MessageError:
        return
    assert isinstance(msg, typ) and msg.v == m.SCHEMA_VERSION


# ----------------------------------------------------------------------------- decode_for_key
@pytest.mark.parametrize("msg", SAMPLES, ids=lambda s: type(s).__name__)
def test_decode_for_key(msg):
    names = [s.name.replace("/*", "/x") for s in keys.KEYS.values() if s.type is type(msg)]
    assert names, type(msg)
    for n in names:
        assert m.decode_for_key(n, m.encode(msg)) == msg


@given(st.sampled_from([s.name.replace("/*", "/gateway") for s in keys.KEYS.values()]), st.binary(max_size=100))
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_decode_for_key_arbitrary_bytes(name, payload):
    try:
        msg = m.decode_for_key(name, payload)
    except m.MessageError:
        return
    assert isinstance(msg, keys.spec(name).type)


def test_decode_for_key_rejects_unknown_and_mismatched():
    with pytest.raises(m.MessageError, match="no message type"):
        m.decode_for_key("nope/nope", m.encode(m.Heartbeat()))
    with pytest.raises(m.MessageError):
        m.decode_for_key("health/*/x", m.encode(m.Heartbeat()))
    with pytest.raises(m.MessageError):  # an InsState is not a ControlCommand (unknown fields)
        m.decode_for_key("control/command", m.encode(m.InsState()))


# ----------------------------------------------------------------------------- key table
def test_key_table_consistency():
    names = [s.name for s in keys._TABLE]
    assert len(names) == len(set(names))
    assert set(names) == {"ins/state", "ins/ncom", "vehicle/feedback", "control/command", "control/debug", "gateway/status",
                          "health/*", "sim/truth", "sim/clock", "sim/ack/*", "can/*", "operator/arm"}
    publishers = set(keys.SERVICES) | {"*", "operator"}
    for s in keys._TABLE:
        assert issubclass(s.type, m._Msg) and "v" in s.type.__struct_fields__, s.name
        assert s.rate_hz > 0 and s.decimation >= 1, s.name
        assert s.stale_s is None or s.stale_s > 0, s.name
        assert s.stale_s is None or s.stale_s >= 1.0 / s.rate_hz, s.name  # a limit shorter than the period
        assert s.publisher in publishers, s.name
        assert s.name.count("*") <= 1 and (not s.is_family or s.name.endswith("/*"))
    for svc in ("gateway", "estimator", "controller", "simulator"):
        assert any(s.name == "health/*" for s in keys.published_by(svc))
    assert [s.name for s in keys.published_by("estimator")] == ["ins/state", "ins/ncom", "health/*", "sim/ack/*"]
    assert {s.name for s in keys.published_by("simulator")} == {"health/*", "sim/truth", "sim/clock", "sim/ack/*", "can/*"}
    for s in keys._TABLE:  # readers are services or the tools the table names
        assert set(s.subscribers) <= set(keys.SERVICES) | {"operator", "recorder"}, s.name


def test_key_helpers():
    assert keys.key("amg", "ins/state") == "drift/amg/ins/state"
    assert keys.health_key("amg", "gateway") == "drift/amg/health/gateway"
    assert keys.can_key("amg", "vehicle") == "drift/amg/can/vehicle"
    assert keys.wildcard("amg") == "drift/amg/**"
    assert keys.wildcard("amg", "health/*") == "drift/amg/health/*"
    assert keys.split_key("drift/amg/health/gateway") == ("amg", "health/gateway")
    assert keys.spec("health/monitor") is keys.KEYS["health/*"]
    assert keys.spec("can/chassis").type is m.CanFrame
    for bad in (lambda: keys.key("amg", "health/*"), lambda: keys.key("a/b", "ins/state"),
                lambda: keys.key("*", "ins/state"), lambda: keys.health_key("amg", "a/b"),
                lambda: keys.split_key("other/amg/ins/state"), lambda: keys.split_key("drift/amg")):
        with pytest.raises(ValueError):
            bad()
    with pytest.raises(KeyError):
        keys.key("amg", "ins/status")
    with pytest.raises(KeyError):
        keys.spec("health/**")
    assert keys.staleness_limits()["control/command"] == pytest.approx(0.03)
    assert "can/*" not in keys.staleness_limits()


def test_deploy_readme_carries_the_key_table():
    """deploy/README.md's key list is the table in bus/keys.py, not a copy that drifts."""
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "deploy" / "README.md").read_text()
    assert keys.markdown_table() in readme


def test_a_service_publishes_only_the_keys_it_owns():
    assert keys.check_owner("estimator", "ins/state").name == "ins/state"
    assert keys.check_owner("controller", "health/controller").name == "health/*"  # its own instance
    assert keys.check_owner("simulator", "can/vehicle").name == "can/*"  # the car is a node of its bus
    for service, name in (("controller", "ins/state"), ("monitor", "control/command"), ("gateway", "operator/arm"),
                          ("estimator", "can/vehicle"), ("controller", "sim/clock")):
        with pytest.raises(keys.NotOwner, match=service):
            keys.check_owner(service, name)
    # what the relay lets into the car's mesh: the operator's keys only
    assert {s.name for s in keys.published_by("operator")} == {"operator/arm", "health/*", "sim/ack/*"}


def test_a_put_that_holds_the_caller_is_logged_on_the_wall_clock_only(capsys):
    import time as _time

    from driftgate.bus.service import CountedPublisher

    class SlowPub:
        def put(self, payload):
            _time.sleep(0.008)  # longer than SLOW_NS whatever the machine

    watched = CountedPublisher(SlowPub(), None, "ins/state", "estimator", watch_slow=True)
    watched.put(b"x")
    assert watched.slow_puts == 1
    assert "estimator: a put of ins/state held the caller" in capsys.readouterr().out
    quiet = CountedPublisher(SlowPub(), None, "ins/state", "estimator", watch_slow=False)  # simulated clock
    quiet.put(b"x")
    assert quiet.slow_puts == 0 and capsys.readouterr().out == ""


def test_the_lockstep_balance_tolerates_outside_operators_and_nothing_else():
    """An operator tool joining through the router publishes operator/arm too: the gateway then
    consumed more than the participants published, which must not stall simulated time; on a key
    only participants publish, a count that does not balance still blocks."""
    from driftgate.bus.clock import OUTSIDE_KEYS, Conductor

    assert OUTSIDE_KEYS == {"operator/arm"}
    c = Conductor(participants=("gateway", "operator", "controller"))
    c.on_ack(m.ClockAck(service="operator", seq=1, step=3, published={"operator/arm": 2}))
    c.on_ack(m.ClockAck(service="controller", seq=1, step=3, published={"control/command": 5}))
    gw = dict(service="gateway", seq=1, step=3)
    c.on_ack(m.ClockAck(**gw, consumed={"operator/arm": 3, "control/command": 5}))
    assert c.blockers(3) == []  # one e-stop from outside: balanced
    c.on_ack(m.ClockAck(**dict(gw, seq=2), consumed={"operator/arm": 1, "control/command": 5}))
    assert c.blockers(3) == [("gateway", "operator/arm", 1, 2)]  # the supervisor's own still in flight
    c.on_ack(m.ClockAck(**dict(gw, seq=3), consumed={"operator/arm": 2, "control/command": 6}))
    assert c.blockers(3) == [("gateway", "control/command", 6, 5)]
