"""Frames (OxTS -> ISO, ENU projection, body velocity) and the estimator core, with the emulator."""

from __future__ import annotations

import math

import numpy as np
import pymap3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from driftgate.bus.messages import VehicleFeedback
from driftgate.estimator import frames, ncom
from driftgate.estimator.core import EstimatorConfig, EstimatorCore
from driftgate.estimator.ncom import NcomPacket, decode_ncom, encode_ncom
from driftgate.simulator.ncom_emulator import NcomEmulator, NcomEmulatorConfig
from driftgate.vehicle import two_track as tt

ORIGIN = frames.GeodeticOrigin(lat_deg=48.1351, lon_deg=11.5820, alt_m=520.0)
MS = 1_000_000


def _iso(heading=0.0, pitch=0.0, roll=0.0, acc=(0.0, 0.0, 0.0), rate=(0.0, 0.0, 0.0)):
    return frames.oxts_to_iso(heading, pitch, roll, *acc, *rate)


# --- frames: hand cases -----------------------------------------------------------------------


@pytest.mark.parametrize("heading_deg,psi", [
    (0.0, math.pi / 2),  # facing north: psi = +90 deg CCW from east
    (90.0, 0.0),  # facing east
    (180.0, -math.pi / 2),  # south
    (-90.0, -math.pi),  # west (wrapped to [-pi, pi))
    (270.0, -math.pi),
    (45.0, math.pi / 4),  # north-east
])
def test_heading_to_psi(heading_deg, psi):
    got = _iso(heading=math.radians(heading_deg)).psi_rad
    assert math.isclose(frames.wrap_angle(got - psi), 0.0, abs_tol=1e-12)


def test_oxts_y_right_is_iso_y_left_and_z_flips():
    k = _iso(acc=(1.0, 2.0, 3.0), rate=(0.1, 0.2, 0.3), pitch=0.05, roll=0.07)
    assert (k.acc_x_mps2, k.acc_y_mps2, k.acc_z_mps2) == (1.0, -2.0, -3.0)
    assert (k.rate_x_radps, k.rate_y_radps, k.rate_z_radps) == (0.1, -0.2, -0.3)
    assert (k.pitch_rad, k.roll_rad) == (-0.05, 0.07)
    # a car turning left (CCW from above) yaws towards negative heading rate in OxTS (z down)
    assert _iso(rate=(0.0, 0.0, -0.6)).rate_z_radps == 0.6


def test_iso_to_oxts_inverts():
    k = frames.IsoKinematics(0.3, 0.01, -0.02, 1.0, 2.0, 3.0, 0.1, 0.2, 0.3)
    h, p, r, ax, ay, az, wx, wy, wz = frames.iso_to_oxts(k)
    assert math.isclose(h, math.pi / 2 - 0.3)
    back = frames.oxts_to_iso(h, p, r, ax, ay, az, wx, wy, wz)
    assert math.isclose(back.psi_rad, k.psi_rad, abs_tol=1e-15)
    assert back.__dict__ | {"psi_rad": 0} == k.__dict__ | {"psi_rad": 0}


def test_enu_projection_matches_pymap3d_forward_and_inverse():
    for e, n, u in [(0.0, 0.0, 0.0), (45.0, -22.0, 0.0), (-300.0, 800.0, 3.5), (1e4, 2e4, -10.0)]:
        lat, lon, alt = pymap3d.enu2geodetic(e, n, u, ORIGIN.lat_deg, ORIGIN.lon_deg, ORIGIN.alt_m)
        lat_r, lon_r, alt_r = frames.track_to_geodetic(e, n, u, ORIGIN)
        assert math.isclose(lat_r, math.radians(lat), abs_tol=1e-12)
        assert math.isclose(lon_r, math.radians(lon), abs_tol=1e-12)
        assert math.isclose(alt_r, alt, abs_tol=1e-6)
        x, y, z = frames.geodetic_to_track(math.radians(lat), math.radians(lon), alt, ORIGIN)
        ref = pymap3d.geodetic2enu(lat, lon, alt, ORIGIN.lat_deg, ORIGIN.lon_deg, ORIGIN.alt_m)
        assert np.allclose((x, y, z), ref, atol=1e-6)
        assert np.allclose((x, y, z), (e, n, u), atol=1e-6)


def test_projection_axes_point_east_and_north():
    lat0, lon0 = math.radians(ORIGIN.lat_deg), math.radians(ORIGIN.lon_deg)
    x, y, _ = frames.geodetic_to_track(lat0 + 1e-5, lon0, ORIGIN.alt_m, ORIGIN)
    assert abs(x) < 1e-6 and 63.0 < y < 64.0  # 1e-5 rad of latitude ~ 63.6 m north
    x, y, _ = frames.geodetic_to_track(lat0, lon0 + 1e-5, ORIGIN.alt_m, ORIGIN)
    assert 42.0 < x < 43.0 and abs(y) < 1e-3  # times cos(48 deg) east


def test_body_velocity_and_sideslip():
    # facing north (psi = pi/2), moving north at 10 m/s and west at 2 m/s: vx 10, vy +2 (left)
    vx, vy = frames.enu_to_body(ve=-2.0, vn=10.0, psi_rad=math.pi / 2)
    assert math.isclose(vx, 10.0, abs_tol=1e-12) and math.isclose(vy, 2.0, abs_tol=1e-12)
    v, beta = frames.speed_and_sideslip(vx, vy)
    assert math.isclose(v, math.hypot(10, 2)) and math.isclose(beta, math.atan2(2, 10))
    # the paper's CCW drift: beta = -0.7 rad at 13.8 m/s
    vx, vy = 13.8 * math.cos(-0.7), 13.8 * math.sin(-0.7)
    ve, vn = frames.body_to_enu(vx, vy, 1.0)
    assert np.allclose(frames.enu_to_body(ve, vn, 1.0), (vx, vy))
    assert math.isclose(frames.speed_and_sideslip(vx, vy)[1], -0.7)
    assert frames.speed_and_sideslip(0.1, 0.3) == (math.hypot(0.1, 0.3), 0.0)  # beta undefined at rest


# --- estimator(emulator(truth)) ----------------------------------------------------------------

truth = st.tuples(
    st.floats(-300.0, 300.0), st.floats(-300.0, 300.0), st.floats(-math.pi, math.pi),
    st.floats(-5.0, 40.0), st.floats(-15.0, 15.0), st.floats(-2.0, 2.0),
    st.floats(-12.0, 12.0), st.floats(-12.0, 12.0),
)


@settings(max_examples=60, deadline=None)
@given(truth)
def test_round_trip_within_quantisation(tr):
    x, y, psi, vx, vy, r, ax, ay = tr
    em, es = NcomEmulator(ORIGIN), EstimatorCore(ORIGIN)
    s = es.on_ncom(em.packet(0, x, y, psi, vx, vy, r, ax, ay), 0)
    assert s is not None and s.valid and s.nav_status == 4
    assert math.hypot(s.x_m - x, s.y_m - y) < 1e-3
    assert abs(frames.wrap_angle(s.psi_rad - psi)) <= 0.5e-6 + 1e-12
    # body velocity: 0.5e-4 per NED component plus the heading LSB times speed
    v_tol = 0.5e-4 * math.sqrt(2) + 0.5e-6 * math.hypot(vx, vy) + 1e-9
    assert abs(s.vx_mps - vx) <= v_tol and abs(s.vy_mps - vy) <= v_tol
    assert abs(s.yaw_rate_radps - r) <= 0.5e-5 + 1e-10  # + the earth's and transport rate, removed again
    # half an LSB, plus the Coriolis term (2 Omega V, ~2e-3 m/s^2) recomputed from the quantised
    # velocity and heading (<1e-8): the emulator adds gravity and Coriolis, the estimator removes them
    assert abs(s.ax_mps2 - ax) <= 0.5e-4 + 1e-7 and abs(s.ay_mps2 - ay) <= 0.5e-4 + 1e-7
    assert math.isclose(s.speed_mps, math.hypot(s.vx_mps, s.vy_mps))


def test_lever_arm_by_hand():
    # heading along x; the INS 0.5 m ahead of the CG; yawing left at 1.2 rad/s
    x, y, vx, vy, ax, ay = frames.cg_to_ins(10.0, 20.0, 0.0, 12.0, -6.0, 1.2, 0.5, 8.0, 0.5, 0.0)
    assert (x, y) == pytest.approx((10.5, 20.0))
    assert (vx, vy) == pytest.approx((12.0, -6.0 + 1.2 * 0.5))  # v + r x l: (-r ly, r lx)
    assert (ax, ay) == pytest.approx((0.5 - 1.44 * 0.5, 8.0))  # the centripetal -r^2 l
    # heading along y (psi = 90 deg), the INS 0.3 m to the left: its offset points to -x
    x, y, vx, vy, _ax, _ay = frames.cg_to_ins(0.0, 0.0, math.pi / 2, 10.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.3)
    assert (x, y) == pytest.approx((-0.3, 0.0)) and (vx, vy) == pytest.approx((10.0 + 0.3, 0.0))


@settings(max_examples=100, deadline=None)
@given(truth, st.floats(-2.0, 2.0), st.floats(-1.0, 1.0))
def test_lever_arm_round_trip(tr, lx, ly):
    x, y, psi, vx, vy, r, ax, ay = tr
    ix, iy, ivx, ivy, iax, iay = frames.cg_to_ins(x, y, psi, vx, vy, r, ax, ay, lx, ly)
    out = frames.ins_to_cg(ix, iy, psi, ivx, ivy, r, iax, iay, lx, ly)
    assert out == pytest.approx((x, y, vx, vy, ax, ay), abs=1e-9)


@pytest.mark.parametrize("corrected", [True, False])
def test_the_estimator_publishes_the_cg_of_an_ins_mounted_off_it(corrected):
    """The issue's case: the INS 0.5 m ahead of the CG in a drift at r = 1.2 rad/s. Uncorrected,
    the state reads 0.5 m off and beta off by about r lx / V; with the calibration, the CG to the
    LSBs."""
    lx = 0.5
    x, y, psi, V, beta, r = 5.0, -8.0, 0.8, 10.5, -0.6, 1.2
    vx, vy = V * math.cos(beta), V * math.sin(beta)
    ix, iy, ivx, ivy, iax, iay = frames.cg_to_ins(x, y, psi, vx, vy, r, 0.2, 9.0, lx, 0.0)
    em = NcomEmulator(ORIGIN)
    es = EstimatorCore(ORIGIN, EstimatorConfig(lever_arm_x_m=lx if corrected else 0.0))
    s = es.on_ncom(em.packet(0, ix, iy, psi, ivx, ivy, r, iax, iay), 0)
    err_pos, err_beta = math.hypot(s.x_m - x, s.y_m - y), s.beta_rad - beta
    if corrected:
        assert err_pos < 1e-3 and abs(err_beta) < 1e-5 and s.ax_mps2 == pytest.approx(0.2, abs=1e-4)
    else:
        assert err_pos == pytest.approx(0.5, abs=1e-3)
        # the INS's beta: its lateral velocity is r lx = 0.6 m/s higher (+2.8 deg here)
        assert err_beta == pytest.approx(math.atan2(vy + r * lx, vx) - beta, abs=1e-5) and err_beta > 0.04


@pytest.mark.parametrize("bad", [float("nan"), 6.0, -5.5, float("inf")])
def test_a_lever_arm_off_the_car_is_refused(bad):
    with pytest.raises(ValueError):
        EstimatorConfig(lever_arm_x_m=bad)


def test_round_trip_from_plant_vectors_and_a_drift():
    x = np.zeros(tt.N_STATE)
    aux = np.zeros(tt.N_AUX)
    x[tt.S_X], x[tt.S_Y], x[tt.S_PSI] = 12.0, -30.0, 2.5
    x[tt.S_VX], x[tt.S_VY], x[tt.S_R] = 13.8 * math.cos(-0.7), 13.8 * math.sin(-0.7), 0.6
    aux[tt.A_AX], aux[tt.A_AY] = 0.3, 8.2
    em, es = NcomEmulator(ORIGIN), EstimatorCore(ORIGIN)
    s = es.on_ncom(em.from_plant(0, x, aux), 5 * MS)
    assert s.t_ns == 5 * MS
    assert s.beta_rad == pytest.approx(-0.7, abs=1e-5) and s.speed_mps == pytest.approx(13.8, abs=1e-4)
    assert s.yaw_rate_radps == pytest.approx(0.6, abs=1e-5) and s.ay_mps2 == pytest.approx(8.2, abs=1e-4)


def _stream(n, nav=4, start=0, dt=10 * MS):
    em = NcomEmulator(ORIGIN, NcomEmulatorConfig(nav_status=nav))
    # 10 m/s along x: 0.1 m per 10 ms packet (a position consistent with the velocity)
    return [(em.packet(start + k * dt, 10.0 * k * dt * 1e-9, 0.0, 0.0, 10.0, 0.0, 0.0), start + k * dt) for k in range(n)]


def test_sequence_numbers_and_gps_time():
    es = EstimatorCore(ORIGIN)
    out = [es.on_ncom(b, t) for b, t in _stream(5)]
    assert [s.seq for s in out] == [1, 2, 3, 4, 5]
    assert es.stats.time_gaps == 0
    cfg = NcomEmulatorConfig()
    assert es.gps_time_s == pytest.approx(cfg.gps_start_minutes * 60.0 + 0.04)


def test_staleness_on_the_timer():
    es = EstimatorCore(ORIGIN, EstimatorConfig(stale_after_ns=50 * MS))
    for b, t in _stream(3):
        es.on_ncom(b, t)  # last at 20 ms
    assert es.tick(70 * MS) is None  # 50 ms old: not yet stale
    s = es.tick(71 * MS)
    assert s is not None and not s.valid and s.age_s == pytest.approx(0.051) and s.seq == 4
    assert es.stats.stale_published == 1
    # fresh packets make it valid again
    b, t = _stream(1, start=80 * MS)[0]
    assert es.on_ncom(b, t).valid


def test_old_batch_b_makes_state_stale_even_with_fresh_batch_a():
    es = EstimatorCore(ORIGIN, EstimatorConfig(stale_after_ns=50 * MS))
    pkts = _stream(10)
    es.on_ncom(*pkts[0])
    for b, t in pkts[1:]:
        bad = bytearray(b)
        bad[40] ^= 0xFF  # batch B corrupted, batch A intact
        assert es.on_ncom(bytes(bad), t) is None  # batch A only: never a fresh state
    assert es.decoder.stats.errors["checksum2"] == 9 and es.stats.partial_a_only == 9
    s = es.tick(90 * MS)  # the position is 90 ms old: re-published invalid
    assert s is not None and not s.valid and s.age_s == pytest.approx(0.09)
    assert es.gps_time_s == pytest.approx(NcomEmulatorConfig().gps_start_minutes * 60.0 + 0.09)  # time went on


@pytest.mark.parametrize("nav", [0, 1, 2, 3, 5, 6])
def test_nav_status_not_locked_is_invalid(nav):
    es = EstimatorCore(ORIGIN)
    s = es.on_ncom(*_stream(1, nav=nav)[0])
    assert s is not None and not s.valid and s.nav_status == nav


def test_trigger_and_status_only_packets_are_not_states():
    es = EstimatorCore(ORIGIN)
    for nav in (10, 20, 21, 22):
        assert es.on_ncom(encode_ncom(NcomPacket(nav_status=nav)), 0) is None
    assert es.stats.trigger_ignored == 3 and es.last is None


def test_no_state_before_both_batches_are_known():
    es = EstimatorCore(ORIGIN)
    b, t = _stream(1)[0]
    bad = bytearray(b)
    bad[30] ^= 0x01
    assert es.on_ncom(bytes(bad), t) is None  # only batch A so far
    assert es.on_ncom(*_stream(1, start=10 * MS)[0]) is not None


def test_ins_invalid_field_marker_drops_the_batch():
    es = EstimatorCore(ORIGIN)
    es.on_ncom(*_stream(1)[0])
    p = decode_ncom(_stream(1, start=10 * MS)[0][0])
    nan_b = encode_ncom(NcomPacket(**{**{f: getattr(p, f) for f in p.__struct_fields__}, "heading_rad": math.nan}))
    assert es.on_ncom(nan_b, 10 * MS) is None  # no attitude of its own: no fresh state
    assert es.last.seq == 1 and math.isfinite(es.last.psi_rad) and es.stats.nonfinite_batches == 1


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=120))
def test_garbage_never_raises_and_is_counted(buf):
    es = EstimatorCore(ORIGIN)
    es.on_ncom(buf, 0)
    d = es.decoder.stats
    assert d.received == 1 and d.rejected + d.partial + d.complete == 1


def test_garbage_between_good_packets():
    es = EstimatorCore(ORIGIN)
    good = _stream(3)
    assert es.on_ncom(*good[0]) is not None
    assert es.on_ncom(b"\x00" * 72, 5 * MS) is None
    assert es.on_ncom(b"hello", 6 * MS) is None
    assert es.on_ncom(*good[1]).seq == 2
    assert es.decoder.stats.rejected == 2


def test_rear_wheel_speed_join():
    es = EstimatorCore(ORIGIN, EstimatorConfig(feedback_stale_after_ns=50 * MS))
    assert es.fused(0) is None
    es.on_ncom(*_stream(1)[0])
    assert not es.fused(0).wheel_speed_valid
    es.on_feedback(VehicleFeedback(t_ns=2 * MS, wheel_speed_rear_radps=41.5))
    es.on_feedback(VehicleFeedback(t_ns=3 * MS, wheel_speed_rear_radps=math.nan))  # ignored
    f = es.fused(10 * MS)
    assert f.wheel_speed_rear_radps == 41.5 and f.wheel_speed_valid
    assert f.wheel_speed_age_s == pytest.approx(0.008) and f.ins.seq == 1
    assert not es.fused(60 * MS).wheel_speed_valid


def test_rear_wheel_speed_joined_into_ins_state():
    """Issue 4 item 4: the published ins/state carries the rear wheel speed from vehicle/feedback,
    flagged valid only while the feedback is fresh; invalid / non-finite feedback is not used; the
    stale re-publication re-evaluates the join; the fields survive the strict wire codec."""
    from driftgate.bus import messages as m

    es = EstimatorCore(ORIGIN, EstimatorConfig(feedback_stale_after_ns=50 * MS, stale_after_ns=50 * MS))
    pk = _stream(8)
    s = es.on_ncom(*pk[0])
    assert s.wheel_speed_valid is False and s.wheel_speed_rear_radps == 0.0 and s.wheel_speed_age_s == 0.0
    es.on_feedback(VehicleFeedback(t_ns=5 * MS, wheel_speed_rear_radps=38.2))
    es.on_feedback(VehicleFeedback(t_ns=6 * MS, wheel_speed_rear_radps=99.0, valid=False))  # not used
    es.on_feedback(VehicleFeedback(t_ns=7 * MS, wheel_speed_rear_radps=math.inf))  # not used
    s = es.on_ncom(*pk[1])  # t = 10 ms
    assert s.wheel_speed_rear_radps == 38.2 and s.wheel_speed_valid
    assert s.wheel_speed_age_s == pytest.approx(0.005)
    assert m.decode(m.encode(s), m.InsState) == s
    s = es.on_ncom(*pk[6])  # t = 60 ms: the feedback is 55 ms old
    assert s.wheel_speed_rear_radps == 38.2 and not s.wheel_speed_valid
    assert s.wheel_speed_age_s == pytest.approx(0.055)
    es.on_feedback(VehicleFeedback(t_ns=61 * MS, wheel_speed_rear_radps=39.0))
    stale = es.tick(200 * MS)  # no packet for 140 ms: re-published invalid, join at 200 ms
    assert stale is not None and not stale.valid and not stale.wheel_speed_valid
    assert stale.wheel_speed_rear_radps == 39.0 and stale.wheel_speed_age_s == pytest.approx(0.139)
    es.on_feedback(VehicleFeedback(t_ns=205 * MS, wheel_speed_rear_radps=40.0))
    s = es.on_ncom(*_stream(1, start=210 * MS)[0])  # packets again; feedback 5 ms old
    assert s.valid and s.wheel_speed_valid and s.wheel_speed_rear_radps == 40.0


# --- NCOM built byte by byte from the published layout (DESIGN.md, OxTS's NCOM description and the
# packet indexes of OxTS's NComRxC.h), not from our encoder -------------------------------------------
# byte 0 sync 0xE7; 1-2 u16 ms in the GPS minute; 3-11 acc x,y,z i24 LE 1e-4 m/s^2; 12-20 rate x,y,z
# i24 1e-5 rad/s; 21 nav status; 22 checksum 1 = sum(1..21) mod 256; 23-30 lat f64 rad; 31-38 lon f64
# rad; 39-42 alt f32 m; 43-51 vel N,E,D i24 1e-4 m/s; 52-60 heading, pitch, roll i24 1e-6 rad;
# 61 checksum 2 = sum(1..60); 62 status channel; 63-70 its data; 71 checksum 3 = sum(1..70).
def _i24(v: float, lsb: float) -> bytes:
    return int(round(v / lsb)).to_bytes(3, "little", signed=True)


def _raw24(*counts: int) -> bytes:
    return b"".join(int(c).to_bytes(3, "little", signed=True) for c in counts)


def _ncom_raw(time_ms: int, *, acc: tuple = (1000, 0, -98100), rate: tuple = (0, 0, 0), nav: int = 4,
              lat_deg: float = 48.1351, lon_deg: float = 11.5820, alt_m: float = 520.0,
              vel: tuple = (100000, 0, 0), hpr: tuple = (0, 0, 0), channel: int = 1,
              data: bytes = bytes(8)) -> bytearray:
    """One packet from raw field counts (acc in 1e-4 m/s^2, rate 1e-5 rad/s, vel 1e-4 m/s, angles
    1e-6 rad), all three checksums right."""
    import struct

    b = bytearray(72)
    b[0] = 0xE7
    b[1:3] = struct.pack("<H", time_ms)
    b[3:12] = _raw24(*acc)
    b[12:21] = _raw24(*rate)
    b[21] = nav
    b[22] = sum(b[1:22]) & 0xFF
    b[23:31] = struct.pack("<d", math.radians(lat_deg))
    b[31:39] = struct.pack("<d", math.radians(lon_deg))
    b[39:43] = struct.pack("<f", alt_m)
    b[43:52] = _raw24(*vel)
    b[52:61] = _raw24(*hpr)
    b[61] = sum(b[1:61]) & 0xFF
    b[62] = channel
    b[63:71] = data
    b[71] = sum(b[1:71]) & 0xFF
    return b


def _ncom_by_hand(time_ms: int, *, nav: int = 4, channel: int = 1, data: bytes = bytes(8), lat_deg: float = 48.1351,
                  lon_deg: float = 11.5820, vel_n: float = 10.0) -> bytes:
    """At rest-ish and level, heading north: acc (0.1, 0, -9.81), rates 0, v north `vel_n`."""
    return bytes(_ncom_raw(time_ms, nav=nav, channel=channel, data=data, lat_deg=lat_deg, lon_deg=lon_deg,
                           vel=(int(round(vel_n / 1e-4)), 0, 0)))


def _parse(b: bytes) -> dict:
    """The test's own reading of a packet by the same table (raw counts), checksums checked."""
    import struct

    assert len(b) == 72 and b[0] == 0xE7
    for i in (22, 61, 71):
        assert b[i] == sum(b[1:i]) & 0xFF, f"checksum at byte {i}"

    def i24(o):
        return int.from_bytes(b[o:o + 3], "little", signed=True)

    return {"time_ms": struct.unpack_from("<H", b, 1)[0], "acc": tuple(i24(o) for o in (3, 6, 9)),
            "rate": tuple(i24(o) for o in (12, 15, 18)), "nav": b[21],
            "lat": struct.unpack_from("<d", b, 23)[0], "alt": struct.unpack_from("<f", b, 39)[0],
            "vel": tuple(i24(o) for o in (43, 46, 49)), "hpr": tuple(i24(o) for o in (52, 55, 58)),
            "channel": b[62], "minutes": struct.unpack_from("<I", b, 63)[0], "sats": b[67], "pos_mode": b[68],
            "vel_mode": b[69]}


def _channel0(minutes: int, sats: int, pos_mode: int, vel_mode: int = 6) -> bytes:
    import struct

    return struct.pack("<IBBBB", minutes, sats, pos_mode, vel_mode, 0)


@pytest.mark.parametrize("sats,pos_mode,valid", [(14, 6, True), (9, 5, True), (14, 3, False), (14, 4, False),
                                                 (14, 0, False), (4, 6, False)])
def test_the_state_is_valid_only_with_an_rtk_solution_and_enough_satellites(sats, pos_mode, valid):
    es = EstimatorCore(ORIGIN)
    s = es.on_ncom(_ncom_by_hand(1000, channel=0, data=_channel0(100, sats, pos_mode)), 0)
    assert s.valid is valid and s.position_mode == pos_mode and s.satellites == sats and s.nav_status == 4
    assert es.stats.rejected_quality == int(not valid)


def test_no_quality_known_yet_or_too_old_is_not_valid():
    es = EstimatorCore(ORIGIN)
    s = es.on_ncom(_ncom_by_hand(1000), 0)  # channel 1 only: the solution's quality unknown
    assert not s.valid and s.position_mode == -1 and s.satellites == -1
    s = es.on_ncom(_ncom_by_hand(1010, channel=0, data=_channel0(100, 12, 6)), 10 * MS)
    assert s.valid
    s = es.on_ncom(_ncom_by_hand(1020), int(5.02e9))  # the last channel 0 is 5.01 s old
    assert not s.valid


def test_the_quality_gate_is_configurable():
    es = EstimatorCore(ORIGIN, EstimatorConfig(accepted_position_modes=("sps", "differential", "rtk_float",
                                                                        "rtk_integer"), min_satellites=4))
    assert es.on_ncom(_ncom_by_hand(1000, channel=0, data=_channel0(100, 4, 3)), 0).valid
    with pytest.raises(ValueError):
        EstimatorConfig(accepted_position_modes=("rtk_fixed",))


def test_a_channel_0_packet_that_opens_the_minute_does_not_count_the_minute_twice():
    """GPS time across the minute: the packet at ms 0 of minute 101 carries channel 0 with minute
    101. The time must advance by 10 ms per packet, with no +60 s jump (OxTS's decoder adds the
    minute once)."""
    es = EstimatorCore(ORIGIN)
    times = []
    seq = [(59980, 100), (59990, None), (0, 101), (10, None), (20, None)]
    for k, (ms, minute) in enumerate(seq):
        pkt = _ncom_by_hand(ms, channel=0, data=_channel0(minute, 12, 6)) if minute is not None else _ncom_by_hand(ms)
        es.on_ncom(pkt, k * 10 * MS)
        times.append(es.gps_time_s)
    assert np.diff(times) == pytest.approx([0.01] * 4, abs=1e-9), times
    # and a minute wrap without channel 0 is still counted once
    es.on_ncom(_ncom_by_hand(59990 + 0, channel=0, data=_channel0(101, 12, 6)), 60 * MS)
    es.on_ncom(_ncom_by_hand(0), 70 * MS)
    assert es.gps_time_s == pytest.approx(102 * 60.0)


def test_a_packet_of_another_layout_never_stands_in_for_a_position():
    """Navigation status 11 (OxTS internal use) lays its bytes out otherwise: its "batch B" is not a
    position. The constructed case of the issue: locked at 10 m, a status-11 packet whose bytes read
    as a position 5 km away, then a locked packet whose checksum 2 fails: the state must still be
    the last real position (or stale), never the 5 km one."""
    es = EstimatorCore(ORIGIN)
    ch0 = _channel0(100, 12, 6)
    s = es.on_ncom(_ncom_by_hand(1000, channel=0, data=ch0, vel_n=1.0, lat_deg=48.1351 + 10.0 / 111_200.0), 0)
    assert s.valid and s.y_m == pytest.approx(10.0, abs=0.05)
    s11 = es.on_ncom(_ncom_by_hand(1010, nav=11, lat_deg=48.1351 + 5000.0 / 111_200.0), 10 * MS)
    bad = bytearray(_ncom_by_hand(1020, channel=0, data=ch0))
    bad[61] ^= 0xFF  # checksum 2 fails: batch B of this packet not trusted
    bad[71] = sum(bad[1:71]) & 0xFF
    # batch A only: no state from it (ncom.py's partial-checksum policy); the last state is the real one
    assert es.on_ncom(bytes(bad), 20 * MS) is None and es.stats.partial_a_only == 1
    assert es.last.seq == 1 and abs(es.last.y_m - 10.0) < 0.1, es.last.y_m
    s = es.tick(60 * MS)  # no full packet since 0 ms: re-published invalid, still at 10 m
    assert s is not None and not s.valid and abs(s.y_m - 10.0) < 0.1
    assert s11 is None and es.stats.layout_ignored == 1


# --- conformance with OxTS's NCOM definition (issue 10; OxTS's decoder NComRxC.c as the reference) ----
# (a) batch A is specific force. The hand case: heading north (0), v = 10 m/s north, a left turn at
# r = 0.8 rad/s, so the kinematic lateral acceleration is ay = V r = 8 m/s^2 (ISO, left), ax = 0;
# the body rolls out of the turn, right side down: roll = +4 deg (OxTS and ISO alike). At 48.1351 deg,
# 520 m: sin(lat) = 0.744721, sin(2 lat) = 0.994018,
#   g0 = 9.780318 (1 + 5.3024e-3 * 0.744721^2 - 5.9e-6 * 0.994018^2) = 9.809023 m/s^2,
#   g  = g0 / (1 + 520 / 6367435.68)^2 = 9.807421 m/s^2.
# Coriolis (2 w_ie + w_en) x v for v = (10, 0, 0) NED: w = (2 W cos lat, -10 / (M + h), -2 W sin lat),
# W = 7.2921151e-5 rad/s, M + h = 6371406.7 m: (0, -2 W sin(lat) 10, 100 / (M + h))
#   = (0, -1.08612e-3, +1.5695e-5) m/s^2.
# Level-frame specific force f = a - g + Coriolis (forward, right, down):
#   (0, -8 - 0.00108612, -9.807421 + 0.0000157) = (0, -8.0010861, -9.8074049).
# Body axes: f_b = Rx(4 deg)^T f, cos 4 deg = 0.99756405, sin 4 deg = 0.06975647:
#   f_y = cos * -8.0010861 + sin * -9.8074049 = -8.6657259 -> -86657 LSB
#   f_z = -sin * -8.0010861 + cos * -9.8074049 = -9.2253870 -> -92254 LSB
# Rates: level (0, 0, -0.8) (z down: a left turn is negative) plus the navigation frame's inertial
# rate W (cos lat, 0, -sin lat) + (0, -10 / (M + h), 0) = (4.8666e-5, -1.5695e-6, -0.8000543);
# in body axes: x 4.8666e-5 -> 5 LSB, y = cos * -1.5695e-6 + sin * -0.8000543 = -0.0558105 -> -5581,
# z = -sin * -1.5695e-6 + cos * -0.8000543 = -0.7981053 -> -79811. Roll 4 deg = 0.06981317 rad -> 69813.
# Read as body axes without gravity (the old reading), ay = +8.6657: 0.666 m/s^2 off.
ROLL4_ACC = (0, -86657, -92254)
ROLL4_RATE = (5, -5581, -79811)
ROLL4_HPR = (0, 0, 69813)


def test_batch_a_is_specific_force_4_deg_of_roll_in_a_turn():
    es = EstimatorCore(ORIGIN)
    b = bytes(_ncom_raw(1000, acc=ROLL4_ACC, rate=ROLL4_RATE, hpr=ROLL4_HPR, channel=0, data=_channel0(100, 12, 6)))
    s = es.on_ncom(b, 0)
    assert s is not None and s.valid
    assert decode_ncom(b).acc_y_mps2 == pytest.approx(-8.6657)  # what the body-axis reading took for -ay
    # quantisation: half an LSB on f_y, f_z each, rotated: 0.5e-4 (cos 4 + sin 4) = 0.54e-4
    assert s.ay_mps2 == pytest.approx(8.0, abs=0.54e-4) and s.ax_mps2 == pytest.approx(0.0, abs=0.54e-4)
    assert s.yaw_rate_radps == pytest.approx(0.8, abs=0.54e-5)
    assert s.vx_mps == pytest.approx(10.0, abs=1e-9) and s.speed_mps == pytest.approx(10.0, abs=1e-9)


def test_the_emulator_sends_specific_force_like_a_real_unit():
    """The same turn through the emulator (roll 4 deg given): the hand-derived raw counts (+-1 LSB for
    the float path), and at rest on the flat plant z = -g = -9.807421 m/s^2 -> -98074 LSB with the
    earth's rate W sin(lat) = 5.43e-5 rad/s -> -5 LSB about z (down), W cos(lat) = 4.87e-5 -> 5 LSB
    on x when facing north."""
    em = NcomEmulator(ORIGIN)
    b = em.packet(0, 0.0, 0.0, math.pi / 2, 10.0, 0.0, 0.8, 0.0, 8.0, roll_rad=math.radians(4.0))
    q = _parse(b)
    assert q["hpr"] == ROLL4_HPR and q["vel"] == (100000, 0, 0) and q["nav"] == 4
    assert all(abs(x - y) <= 1 for x, y in zip(q["acc"] + q["rate"], ROLL4_ACC + ROLL4_RATE)), (q["acc"], q["rate"])
    s = EstimatorCore(ORIGIN).on_ncom(b, 0)
    assert s.ay_mps2 == pytest.approx(8.0, abs=0.54e-4) and s.yaw_rate_radps == pytest.approx(0.8, abs=0.54e-5)
    rest = _parse(NcomEmulator(ORIGIN).packet(0, 0.0, 0.0, math.pi / 2, 0.0, 0.0, 0.0))
    assert rest["acc"] == (0, 0, -98074) and rest["rate"] == (5, 0, -5)


@pytest.mark.parametrize("roll_deg,pitch_deg", [(4.0, 0.0), (-3.0, 2.0), (0.0, -5.0)])
def test_roll_and_pitch_round_trip_through_emulator_and_estimator(roll_deg, pitch_deg):
    """Kinematic accelerations and yaw rate come back to the quantisation with any roll / pitch (the
    old body-axis reading was off by g sin(angle): 0.68 m/s^2 at 4 deg)."""
    em, es = NcomEmulator(ORIGIN), EstimatorCore(ORIGIN)
    x, y, psi, vx, vy, r, ax, ay = 12.0, -30.0, 2.5, 13.8 * math.cos(-0.7), 13.8 * math.sin(-0.7), 0.6, 0.3, 8.2
    s = es.on_ncom(em.packet(0, x, y, psi, vx, vy, r, ax, ay, roll_rad=math.radians(roll_deg),
                             pitch_rad=math.radians(pitch_deg)), 0)
    tol = 0.5e-4 * 3 ** 0.5 + 1e-7  # three quantised body components rotated into one level axis
    assert s.ax_mps2 == pytest.approx(ax, abs=tol) and s.ay_mps2 == pytest.approx(ay, abs=tol)
    assert s.yaw_rate_radps == pytest.approx(r, abs=0.5e-5 * 3 ** 0.5 + 1e-9)
    assert s.beta_rad == pytest.approx(-0.7, abs=1e-5) and s.speed_mps == pytest.approx(13.8, abs=1e-4)


def test_normal_gravity_by_hand():
    assert frames.normal_gravity(0.0, 0.0) == pytest.approx(9.780318, abs=1e-9)
    # at the pole sin(2 lat) = 0: 9.780318 * 1.0053024
    assert frames.normal_gravity(math.pi / 2, 0.0) == pytest.approx(9.780318 * 1.0053024, abs=1e-9)
    assert frames.normal_gravity(math.radians(48.1351), 520.0) == pytest.approx(9.807421, abs=1e-6)
    # below the ellipsoid the cube law: 100 m down at the equator, 9.780318 (1 - 100 / 6367435.68)^3
    assert frames.normal_gravity(0.0, -100.0) == pytest.approx(9.780318 * (1 - 100 / 6367435.68) ** 3, abs=1e-12)


@settings(max_examples=100, deadline=None)
@given(st.floats(-math.pi, math.pi), st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(-12.0, 12.0),
       st.floats(-12.0, 12.0), st.floats(-2.0, 2.0), st.floats(-40.0, 40.0), st.floats(-40.0, 40.0),
       st.floats(-1.4, 1.4), st.floats(-400.0, 4000.0))
def test_level_to_oxts_inverts_oxts_to_level(psi, pitch, roll, ax, ay, r, vn, ve, lat, alt):
    k = frames.IsoKinematics(psi, pitch, roll, ax, ay, 0.1, 0.02, -0.03, r)
    h, p, rl, fx, fy, fz, wx, wy, wz = frames.level_to_oxts(k, lat, alt, vn, ve, 0.5)
    back = frames.oxts_to_level(h, p, rl, fx, fy, fz, wx, wy, wz, lat, alt, vn, ve, 0.5)
    assert abs(frames.wrap_angle(back.psi_rad - psi)) < 1e-12
    got = (back.acc_x_mps2, back.acc_y_mps2, back.acc_z_mps2, back.rate_x_radps, back.rate_y_radps, back.rate_z_radps)
    assert got == pytest.approx((ax, ay, 0.1, 0.02, -0.03, r), abs=1e-12)


# (b) GPS time across the minute: test_a_channel_0_packet_that_opens_the_minute_does_not_count_the_minute_twice
# above (bytes by hand). A late or repeated packet, a few ms back, is not a new minute either:
def test_a_late_packet_is_not_a_new_minute():
    es = EstimatorCore(ORIGIN)
    es.on_ncom(_ncom_by_hand(30000, channel=0, data=_channel0(100, 12, 6)), 0)
    es.on_ncom(_ncom_by_hand(30010), 10 * MS)
    es.on_ncom(_ncom_by_hand(30000), 11 * MS)  # the 30000 ms packet again, late
    assert es.gps_time_s == pytest.approx(100 * 60.0 + 30.0)  # no +60 s
    es.on_ncom(_ncom_by_hand(30020), 20 * MS)
    assert es.gps_time_s == pytest.approx(100 * 60.0 + 30.02)


# (c) status 11 then a locked packet failing checksum 2:
# test_a_packet_of_another_layout_never_stands_in_for_a_position above (bytes by hand).


# (d) the status channel's position / velocity modes
def test_channel_0_modes_and_satellites_read_from_the_bytes():
    # channel 0: bytes 63-66 u32 GPS minutes, 67 satellites, 68 position mode, 69 velocity mode, 70
    # orientation mode; bit 7 of 67..70 = "not valid" (OxTS)
    b = bytes(_ncom_raw(1000, channel=0, data=bytes.fromhex("64000000" "0c" "06" "05" "00")))
    p = decode_ncom(b)
    assert ncom.gps_minutes_from_channel0(p.status) == 100
    assert ncom.channel0_quality(p.status) == (12, 6, 5)  # 12 satellites, RTK integer, RTK float velocity
    es = EstimatorCore(ORIGIN)
    s = es.on_ncom(b, 0)
    assert s.valid and s.position_mode == 6 and s.satellites == 12
    # satellites 0x8C: bit 7 set, not valid (it would read 140): the quality is unknown, not valid
    s = EstimatorCore(ORIGIN).on_ncom(bytes(_ncom_raw(1000, channel=0, data=bytes.fromhex("64000000" "8c" "06" "06" "00"))), 0)
    assert not s.valid and s.satellites == -1 and s.position_mode == 6
    s = EstimatorCore(ORIGIN).on_ncom(bytes(_ncom_raw(1000, channel=0, data=bytes.fromhex("64000000" "0c" "86" "06" "00"))), 0)
    assert not s.valid and s.position_mode == -1


def test_the_emulator_sends_status_4_with_rtk_integer_on_channel_0():
    em = NcomEmulator(ORIGIN)
    cfg = em.cfg
    qs = [_parse(em.packet(k * 10 * MS, 1.0 * k, 0.0, 0.0, 10.0, 0.0, 0.0)) for k in range(20)]
    assert all(q["nav"] == 4 for q in qs)
    ch0 = [q for q in qs if q["channel"] == 0]
    assert len(ch0) == 2  # every 10th packet
    for q in ch0:
        assert (q["sats"], q["pos_mode"], q["vel_mode"]) == (14, 6, 6)  # RTK integer position and velocity
        assert q["minutes"] == cfg.gps_start_minutes
    es = EstimatorCore(ORIGIN)
    s = es.on_ncom(em.packet(200 * MS, 0.0, 0.0, 0.0, 10.0, 0.0, 0.0), 200 * MS)  # packet 20: channel 0
    assert s.valid and s.position_mode == 6 and s.satellites == 14


# the partial-checksum policy (estimator/ncom.py)
def test_what_a_packet_with_only_some_checksums_valid_may_update():
    es = EstimatorCore(ORIGIN)
    north = 1.0 / 111_200.0  # about 1 m of latitude, in degrees
    s = es.on_ncom(bytes(_ncom_raw(1000, channel=0, data=_channel0(100, 12, 6))), 0)
    assert s.valid and s.seq == 1 and s.y_m == pytest.approx(0.0, abs=1e-6)
    g0 = es.gps_time_s
    # 1. checksum 1 wrong: nothing (not even time)
    b = _ncom_raw(1010, acc=(50000, 0, -98100))
    b[22] ^= 0x01
    assert es.on_ncom(bytes(b), 10 * MS) is None and es.gps_time_s == g0
    assert es.decoder.stats.errors["checksum1"] == 1
    # 2. only checksum 1 valid: nothing, not even its time (OxTS's decoder takes nothing without
    # checksum 3; a garbage datagram passes checksum 1 once in 256: its time must not become ours)
    b = _ncom_raw(1020, lat_deg=48.1351 + 5000 * north, hpr=(1_000_000, 0, 0))
    b[61] ^= 0x01  # checksum 2 wrong (and checksum 3, over it, fixed up: still not trusted)
    b[71] = sum(b[1:71]) & 0xFF
    assert es.on_ncom(bytes(b), 20 * MS) is None and es.stats.partial_a_only == 1
    assert es.gps_time_s == g0 and es.last.seq == 1
    # 3. checksums 1 and 2 valid, 3 not: the state is published from batches A and B; its status channel
    # (here SPS, 4 satellites, a new minute) is not read
    b = _ncom_raw(1030, lat_deg=48.1351 + 2 * north, channel=0, data=_channel0(200, 4, 3))
    b[71] ^= 0x01
    s = es.on_ncom(bytes(b), 30 * MS)
    assert s is not None and s.seq == 2 and s.y_m == pytest.approx(2.0, abs=0.05)
    assert s.valid and s.position_mode == 6 and s.satellites == 12  # the quality of the last trusted channel 0
    assert es.gps_time_s == pytest.approx(100 * 60.0 + 1.03) and es.stats.partial_no_status == 1
    # a status-only packet failing checksum 3: nothing
    b = _ncom_raw(1040, nav=10, channel=0, data=_channel0(300, 4, 3))
    b[71] ^= 0x01
    assert es.on_ncom(bytes(b), 40 * MS) is None and es.stats.partial_no_status == 2 and es.last.satellites == 12
    # 4. a batch B off the earth that passed checksum 2 (garbage): counted, not a state
    assert es.on_ncom(bytes(_ncom_raw(1050, alt_m=-7.0e6)), 50 * MS) is None and es.stats.implausible_batches == 1
    assert es.on_ncom(bytes(_ncom_raw(1060, lat_deg=91.0)), 60 * MS) is None and es.stats.implausible_batches == 2
    s = es.on_ncom(bytes(_ncom_raw(1070)), 70 * MS)
    assert s.valid and s.seq == 3
    d = es.decoder.stats
    assert (d.complete, d.partial, d.rejected) == (4, 3, 1)
