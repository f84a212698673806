"""NCOM codec: a hand-built packet, field round trips, checksums, partial validity, fuzzing."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from driftgate.estimator import ncom
from driftgate.estimator.ncom import NcomDecoder, NcomError, NcomPacket, decode_ncom, encode_ncom

# --- a packet built byte by byte ------------------------------------------------------------
# batch A
HAND_A = bytes.fromhex(
    "e7"  # 0 sync
    "3930"  # 1-2 time 12345 ms = 0x3039
    "102700"  # 3-5 acc x  +1.0 m/s^2  = +10000 LSB = 0x002710
    "78ecff"  # 6-8 acc y  -0.5 m/s^2  = -5000 = 0xFFEC78 (two's complement, 24 bit)
    "347f01"  # 9-11 acc z +9.81 m/s^2 = 98100 = 0x017F34
    "102700"  # 12-14 rate x +0.1 rad/s = 10000 LSB of 1e-5
    "000000"  # 15-17 rate y 0
    "a015ff"  # 18-20 rate z -0.6 rad/s = -60000 = 0xFF15A0
    "04"  # 21 nav status: locked
)
# checksum 1 = (0x39+0x30 + 0x10+0x27 + 0x78+0xEC+0xFF + 0x34+0x7F+0x01 + 0x10+0x27
#               + 0xA0+0x15+0xFF + 0x04) mod 256 = 1446 mod 256 = 166 = 0xA6
HAND_CHK1 = "a6"
HAND_B = bytes.fromhex(
    "9a9999999999e93f"  # 23-30 latitude 0.8 rad (IEEE-754 double, little-endian)
    "9a9999999999c93f"  # 31-38 longitude 0.2 rad
    "0000c942"  # 39-42 altitude 100.5 m (float32 0x42C90000)
    "a08601"  # 43-45 v north +10.0 m/s = 100000 = 0x0186A0
    "589eff"  # 46-48 v east  -2.5 m/s  = -25000 = 0xFF9E58
    "000000"  # 49-51 v down 0
    "60e316"  # 52-54 heading 1.5 rad = 1500000 = 0x16E360
    "f0d8ff"  # 55-57 pitch -0.01 rad = -10000 = 0xFFD8F0
    "204e00"  # 58-60 roll +0.02 rad = 20000 = 0x004E20
)
# checksum 2 = sum(bytes 1..60) = 1446 + 0xA6 + sum(batch B = 4627) = 6239 -> 6239 mod 256 = 95 = 0x5F
HAND_CHK2 = "5f"
HAND_S = bytes.fromhex("00" "87d61200" "0c" "05" "06" "07")  # channel 0: GPS minute 1234567, 12 sats, modes 5 6 7
# checksum 3 = 6239 + 0x5F + (0x87+0xD6+0x12 + 0x0C+5+6+7 = 397) = 6731 -> 6731 mod 256 = 75 = 0x4B
HAND_CHK3 = "4b"
HAND = HAND_A + bytes.fromhex(HAND_CHK1) + HAND_B + bytes.fromhex(HAND_CHK2) + HAND_S + bytes.fromhex(HAND_CHK3)

HAND_PACKET = NcomPacket(
    time_ms=12345, acc_x_mps2=1.0, acc_y_mps2=-0.5, acc_z_mps2=9.81,
    rate_x_radps=0.1, rate_y_radps=0.0, rate_z_radps=-0.6, nav_status=4,
    lat_rad=0.8, lon_rad=0.2, alt_m=100.5, vel_n_mps=10.0, vel_e_mps=-2.5, vel_d_mps=0.0,
    heading_rad=1.5, pitch_rad=-0.01, roll_rad=0.02,
    channel=0, status=bytes.fromhex("87d612000c050607"),
)

FLOAT_FIELDS = ("acc_x_mps2", "acc_y_mps2", "acc_z_mps2", "rate_x_radps", "rate_y_radps",
                "rate_z_radps", "lat_rad", "lon_rad", "alt_m", "vel_n_mps", "vel_e_mps",
                "vel_d_mps", "heading_rad", "pitch_rad", "roll_rad")
LSB = {"acc_x_mps2": 1e-4, "acc_y_mps2": 1e-4, "acc_z_mps2": 1e-4, "rate_x_radps": 1e-5,
       "rate_y_radps": 1e-5, "rate_z_radps": 1e-5, "vel_n_mps": 1e-4, "vel_e_mps": 1e-4,
       "vel_d_mps": 1e-4, "heading_rad": 1e-6, "pitch_rad": 1e-6, "roll_rad": 1e-6}


def test_hand_packet_is_72_bytes_with_checksum_offsets():
    assert len(HAND) == 72
    assert HAND[22] == 0xA6 and HAND[61] == 0x5F and HAND[71] == 0x4B


def test_hand_packet_decodes_to_known_values():
    p = decode_ncom(HAND)
    assert p.valid_a and p.valid_b and p.valid_s
    assert p.time_ms == 12345 and p.nav_status == 4
    for name in FLOAT_FIELDS:
        assert getattr(p, name) == pytest.approx(getattr(HAND_PACKET, name), abs=1e-12), name
    assert p.lat_rad == 0.8 and p.lon_rad == 0.2 and p.alt_m == 100.5  # exact floats
    assert p.channel == 0
    assert ncom.gps_minutes_from_channel0(p.status) == 1234567
    assert p.status[4:] == bytes([12, 5, 6, 7])


def test_encoder_produces_the_hand_built_bytes():
    assert encode_ncom(HAND_PACKET) == HAND


@pytest.mark.parametrize("name", FLOAT_FIELDS)
def test_every_field_round_trips(name):
    value = {"lat_rad": -0.61, "lon_rad": 2.9, "alt_m": -12.25}.get(name, -0.4321)
    p = decode_ncom(encode_ncom(NcomPacket(**{name: value})))
    assert getattr(p, name) == pytest.approx(value, abs=LSB.get(name, 0.0) / 2 + 1e-12)
    others = [f for f in FLOAT_FIELDS if f != name]
    assert all(getattr(p, f) == 0.0 for f in others)


def test_int24_extremes_and_invalid_marker():
    p = decode_ncom(encode_ncom(NcomPacket(vel_n_mps=838.8607, vel_e_mps=-838.8607, vel_d_mps=math.nan)))
    assert p.vel_n_mps == pytest.approx(838.8607) and p.vel_e_mps == pytest.approx(-838.8607)
    assert math.isnan(p.vel_d_mps)  # 0x800000 = OxTS "invalid"
    with pytest.raises(ValueError):
        encode_ncom(NcomPacket(vel_n_mps=900.0))


# --- rejections -----------------------------------------------------------------------------


@pytest.mark.parametrize("buf,reason", [
    (HAND[:71], "length"), (HAND + b"\x00", "length"), (b"", "length"),
    (b"\xe6" + HAND[1:], "sync"),
])
def test_length_and_sync_rejected(buf, reason):
    with pytest.raises(NcomError) as e:
        decode_ncom(buf)
    assert e.value.reason == reason


def _corrupt(i: int, delta: int = 1) -> bytes:
    b = bytearray(HAND)
    b[i] = (b[i] + delta) & 0xFF
    return bytes(b)


def test_checksum1_failure_rejects_whole_packet():
    with pytest.raises(NcomError) as e:
        decode_ncom(_corrupt(5))
    assert e.value.reason == "checksum1"
    with pytest.raises(NcomError):
        decode_ncom(_corrupt(22))  # the checksum byte itself


def test_checksum2_failure_keeps_batch_a():
    p = decode_ncom(_corrupt(40))
    assert p.valid_a and not p.valid_b and not p.valid_s
    assert p.time_ms == 12345 and p.rate_z_radps == pytest.approx(-0.6)
    assert math.isnan(p.lat_rad) and math.isnan(p.heading_rad) and p.channel == -1
    with pytest.raises(NcomError) as e:
        decode_ncom(_corrupt(40), strict=True)
    assert e.value.reason == "checksum2"


def test_checksum3_failure_keeps_batches_a_and_b():
    p = decode_ncom(_corrupt(66))
    assert p.valid_a and p.valid_b and not p.valid_s
    assert p.heading_rad == pytest.approx(1.5)
    with pytest.raises(NcomError) as e:
        decode_ncom(_corrupt(66), strict=True)
    assert e.value.reason == "checksum3"


def test_decoder_stats_count_each_error_kind():
    d = NcomDecoder()
    inputs = [HAND, HAND[:10], b"\x00" + HAND[1:], _corrupt(3), _corrupt(30), _corrupt(70), HAND]
    out = [d.decode(b) for b in inputs]
    assert [o is not None for o in out] == [True, False, False, False, True, True, True]
    s = d.stats.as_dict()
    assert s == {"received": 7, "complete": 2, "partial": 2, "rejected": 3, "err_length": 1,
                 "err_sync": 1, "err_checksum1": 1, "err_checksum2": 1, "err_checksum3": 1}


# --- properties -----------------------------------------------------------------------------

def _i24(lsb):
    return st.integers(-ncom.INT24_MAX, ncom.INT24_MAX).map(lambda k: k * lsb)


packets = st.builds(
    NcomPacket,
    time_ms=st.integers(0, 59999),
    acc_x_mps2=_i24(1e-4), acc_y_mps2=_i24(1e-4), acc_z_mps2=_i24(1e-4),
    rate_x_radps=_i24(1e-5), rate_y_radps=_i24(1e-5), rate_z_radps=_i24(1e-5),
    nav_status=st.integers(0, 255),
    lat_rad=st.floats(-math.pi / 2, math.pi / 2), lon_rad=st.floats(-math.pi, math.pi),
    alt_m=st.floats(-500.0, 9000.0, width=32),
    vel_n_mps=_i24(1e-4), vel_e_mps=_i24(1e-4), vel_d_mps=_i24(1e-4),
    heading_rad=st.floats(-math.pi, math.pi), pitch_rad=st.floats(-1.6, 1.6),
    roll_rad=st.floats(-math.pi, math.pi),
    channel=st.integers(0, 255), status=st.binary(min_size=8, max_size=8),
)


@settings(max_examples=300, deadline=None)
@given(packets)
def test_encode_decode_identity_within_lsb(p):
    q = decode_ncom(encode_ncom(p))
    assert q.valid_a and q.valid_b and q.valid_s
    assert (q.time_ms, q.nav_status, q.channel, q.status) == (p.time_ms, p.nav_status, p.channel, p.status)
    assert (q.lat_rad, q.lon_rad, q.alt_m) == (p.lat_rad, p.lon_rad, p.alt_m)
    for name, lsb in LSB.items():
        assert abs(getattr(q, name) - getattr(p, name)) <= lsb / 2 * (1 + 1e-9), name


@settings(max_examples=300, deadline=None)
@given(packets)
def test_decode_encode_is_exact_on_the_wire(p):
    b = encode_ncom(p)
    assert encode_ncom(decode_ncom(b)) == b


@settings(max_examples=500, deadline=None)
@given(st.one_of(st.binary(min_size=72, max_size=72), st.binary(max_size=200),
                 st.binary(min_size=71, max_size=71).map(lambda b: b"\xe7" + b)))
def test_any_bytes_decode_or_raise_ncom_error(buf):
    try:
        p = decode_ncom(buf)
    except NcomError as e:
        assert e.reason in ncom.NcomStats.REASONS
    else:
        assert len(buf) == 72 and buf[0] == 0xE7 and p.valid_a


@settings(max_examples=300, deadline=None)
@given(packets, st.integers(23, 60), st.integers(1, 255))
def test_single_corrupted_byte_in_batch_b_keeps_batch_a(p, index, delta):
    b = bytearray(encode_ncom(p))
    b[index] = (b[index] + delta) & 0xFF
    q = decode_ncom(bytes(b))
    assert q.valid_a and not q.valid_b and not q.valid_s
    ref = decode_ncom(encode_ncom(p))
    for name in ("acc_x_mps2", "acc_y_mps2", "acc_z_mps2", "rate_x_radps", "rate_y_radps", "rate_z_radps"):
        assert getattr(q, name) == getattr(ref, name)
    assert (q.time_ms, q.nav_status) == (p.time_ms, p.nav_status)


def _encode_outcome(fn, p, values):
    try:
        return fn(p.time_ms, *values[:6], p.nav_status, p.lat_rad, p.lon_rad, p.alt_m, *values[6:], p.channel, p.status)
    except (ValueError, OverflowError) as exc:
        return type(exc)


_FIELD_VALUE = st.one_of(st.floats(-1000.0, 1000.0), st.floats(allow_nan=True, allow_infinity=True),
                         st.sampled_from([math.nan, 838.8607, -838.8607, 838.86075, 1e9]))


@settings(max_examples=400, deadline=None)
@given(packets, st.lists(_FIELD_VALUE, min_size=12, max_size=12), st.booleans())
def test_word_packed_encoder_equals_the_field_by_field_path(p, values, mixed):
    """encode_ncom_fields' packed path gives the field-by-field path's bytes (or its error) for
    any values: in range, beyond the int24 range, NaN (the invalid marker) and inf."""
    order = ("acc_x_mps2", "acc_y_mps2", "acc_z_mps2", "rate_x_radps", "rate_y_radps", "rate_z_radps",
             "vel_n_mps", "vel_e_mps", "vel_d_mps", "heading_rad", "pitch_rad", "roll_rad")
    if not mixed:  # the emulator's case: every field a plausible value
        values = [getattr(p, k) for k in order]
    got = _encode_outcome(ncom.encode_ncom_fields, p, values)
    assert got == _encode_outcome(ncom._encode_fields_one_by_one, p, values)
