"""Gateway filter chain: every limit, NaN/inf rejection, property tests on the whole chain."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from driftgate.bus.messages import MODE_ACTIVE, MODE_ARMED, ControlCommand, OperatorArm
from driftgate.gateway.core import GatewayConfig, GatewayCore
from driftgate.gateway.filters import RateLimiter, SafeStopConfig, SafeStopProfile, all_finite, saturate

MS = 1_000_000
LOCK = 0.5934


def active_gateway(cfg: GatewayConfig | None = None, t0: int = 0) -> tuple[GatewayCore, int]:
    g = GatewayCore(cfg)
    g.on_operator(OperatorArm(request=MODE_ARMED), t0)
    g.on_command(ControlCommand(seq=1), t0)
    assert g.on_operator(OperatorArm(request=MODE_ACTIVE), t0)
    return g, 2


def test_saturate_and_all_finite():
    assert saturate(5.0, -1.0, 1.0) == (1.0, True)
    assert saturate(-5.0, -1.0, 1.0) == (-1.0, True)
    assert saturate(0.5, -1.0, 1.0) == (0.5, False)
    assert all_finite(1.0, -2.0, 0.0)
    assert not all_finite(1.0, math.nan)
    assert not all_finite(math.inf) and not all_finite(-math.inf)
    assert not all_finite("1.0")  # type: ignore[arg-type]


def test_rate_limiter_on_caller_time():
    r = RateLimiter(1.2)
    assert r.step(0.5, 0) == (0.0, True)  # first sample: dt unknown, no motion
    assert r.step(0.5, 10 * MS) == pytest.approx((0.012, True))
    assert r.step(0.5, 10 * MS)[0] == pytest.approx(0.012)  # same time: no motion
    assert r.step(0.5, 5 * MS)[0] == pytest.approx(0.012)  # time going back: no motion
    assert r.step(0.0, 20 * MS) == (0.0, False)  # within 0.012 rad of the target
    with pytest.raises(ValueError):
        RateLimiter(math.nan)


@pytest.mark.parametrize("steer,expected,clipped", [
    (0.8, LOCK, True), (-0.8, -LOCK, True), (0.3, 0.3, False), (LOCK, LOCK, False)])
def test_steer_lock(steer, expected, clipped):
    g, seq = active_gateway(GatewayConfig(steer_rate_radps=1e6))
    out = g.on_command(ControlCommand(seq=seq, steer_angle_rad=steer), 10 * MS)
    assert out.steer_angle_rad == pytest.approx(expected)
    assert g.counters.clipped["steer_lock"] == int(clipped)


def test_steer_rate_limit_on_command_time():
    g, seq = active_gateway()
    outs = [g.on_command(ControlCommand(seq=seq + k, steer_angle_rad=0.5), (k + 1) * 10 * MS).steer_angle_rad
            for k in range(3)]
    assert outs == pytest.approx([0.03, 0.06, 0.09])  # 3 rad/s * 10 ms per command
    assert g.counters.clipped["steer_rate"] == 3


@pytest.mark.parametrize("torque,expected", [(1300.0, 900.0), (-140.0, -100.0), (450.0, 450.0), (-100.0, -100.0)])
def test_engine_torque_range(torque, expected):
    g, seq = active_gateway()
    out = g.on_command(ControlCommand(seq=seq, engine_torque_nm=torque), 10 * MS)
    assert out.engine_torque_nm == expected
    assert g.counters.clipped["engine_torque"] == int(torque != expected)


@pytest.mark.parametrize("brake,expected", [(2500.0, 2000.0), (-0.5, 0.0), (1999.0, 1999.0), (2000.0, 2000.0)])
def test_brake_saturation(brake, expected):
    g, seq = active_gateway()
    out = g.on_command(ControlCommand(seq=seq, brake_torque_nm=brake), 10 * MS)
    assert out.brake_torque_nm == expected
    assert g.counters.clipped["brake"] == int(brake != expected)


@pytest.mark.parametrize("field", ["steer_angle_rad", "engine_torque_nm", "brake_torque_nm"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_nonfinite_command_rejected_and_last_valid_held(field, bad):
    g, seq = active_gateway(GatewayConfig(steer_rate_radps=1e6))
    good = g.on_command(ControlCommand(seq=seq, steer_angle_rad=0.2, engine_torque_nm=300.0,
                                       brake_torque_nm=50.0), 10 * MS)
    kw = {"steer_angle_rad": 0.1, "engine_torque_nm": 100.0, "brake_torque_nm": 0.0, field: bad}
    held = g.on_command(ControlCommand(seq=seq + 1, **kw), 20 * MS)
    assert (held.steer_angle_rad, held.engine_torque_nm, held.brake_torque_nm) == \
        (good.steer_angle_rad, good.engine_torque_nm, good.brake_torque_nm)
    assert held.source_seq == seq and held.mode == MODE_ACTIVE
    assert g.counters.rejected_nonfinite == 1


def test_config_rejects_unsafe_limits():
    for kw in ({"brake_max_nm": 2500.0}, {"steer_lock_rad": 0.7}, {"steer_rate_radps": math.nan},
               {"safe_stop": SafeStopConfig(brake_target_nm=2100.0)},
               {"engine_torque_min_nm": 10.0}):
        with pytest.raises(ValueError):
            GatewayConfig(**kw)


def test_safe_stop_profile_values():
    p = SafeStopProfile(SafeStopConfig(brake_target_nm=1500.0, brake_rate_nmps=3000.0,
                                       steer_hold_s=0.3, steer_rate_radps=0.5))
    p.enter(1_000 * MS, steer_rad=-0.4, brake_nm=100.0)
    assert p.output(1_000 * MS) == (-0.4, 0.0, 100.0)
    s, e, b = p.output(1_100 * MS)  # 0.1 s: brake +300 Nm, steering still held
    assert (s, e, b) == (-0.4, 0.0, pytest.approx(400.0))
    s, e, b = p.output(1_500 * MS)  # 0.5 s: brake at 1600 -> capped 1500; steering 0.2 s * 0.5 rad/s back
    assert s == pytest.approx(-0.3) and b == 1500.0
    assert p.output(3_000 * MS) == (0.0, 0.0, 1500.0)
    p.enter(0, steer_rad=0.1, brake_nm=1900.0)  # harder braking than the target: ramp down, not a release
    assert p.output(100 * MS)[2] == pytest.approx(1600.0)


# --- properties ------------------------------------------------------------------------------

anything = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.just(math.nan),
                     st.just(math.inf), st.just(-math.inf), st.floats(-1e308, 1e308))
commands = st.lists(st.tuples(anything, anything, anything, st.integers(1, 40)), min_size=1, max_size=40)


@settings(max_examples=200, deadline=None)
@given(commands, st.booleans())
def test_outputs_always_within_limits_and_finite(cmds, activate):
    cfg = GatewayConfig()
    g = GatewayCore(cfg)
    g.on_operator(OperatorArm(request=MODE_ARMED), 0)
    g.on_command(ControlCommand(seq=1), 0)
    if activate:
        g.on_operator(OperatorArm(request=MODE_ACTIVE), 0)
    t, prev_steer, prev_t = 0, 0.0, 0
    for k, (steer, torque, brake, dt_ms) in enumerate(cmds):
        t += dt_ms * MS
        outs = [g.on_command(ControlCommand(seq=k + 2, steer_angle_rad=steer, engine_torque_nm=torque,
                                            brake_torque_nm=brake), t)]
        tick = g.tick(t)
        if tick is not None:
            outs.append(tick)
        for o in outs:
            assert all(math.isfinite(v) for v in (o.steer_angle_rad, o.engine_torque_nm, o.brake_torque_nm))
            assert abs(o.steer_angle_rad) <= cfg.steer_lock_rad
            assert cfg.engine_torque_min_nm <= o.engine_torque_nm <= cfg.engine_torque_max_nm
            assert 0.0 <= o.brake_torque_nm <= cfg.brake_max_nm
            rate = max(cfg.steer_rate_radps, cfg.safe_stop.steer_rate_radps)
            assert abs(o.steer_angle_rad - prev_steer) <= rate * (t - prev_t) * 1e-9 + 1e-12
            prev_steer, prev_t = o.steer_angle_rad, t
