"""The INS path's numba kernels (estimator/kernels.py, simulator/ncom_emulator._ins_packet_nb) against
their Python references: bit for bit (exact equality of every float and byte, not a tolerance), on
seeded random inputs and hypothesis' choices; garbage still takes the Python path and is counted so."""

from __future__ import annotations

import math
import struct

import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from driftgate.estimator import frames, kernels, ncom
from driftgate.estimator.core import EstimatorConfig, EstimatorCore
from driftgate.simulator.ncom_emulator import NcomEmulator, NcomEmulatorConfig
from driftgate.simulator.scenario import SensorConfig
from driftgate.simulator.sensors import NOISE_BLOCK, Sensors
from driftgate.vehicle import two_track as tt

ORIGIN = frames.GeodeticOrigin(lat_deg=48.1351, lon_deg=11.5820, alt_m=520.0)
MS = 1_000_000


def _bits(*values: float) -> tuple[int, ...]:
    """Each float's IEEE bits: equality of these is bit-identity (-0.0 differs from 0.0, NaN == NaN)."""
    return tuple(struct.unpack("<q", struct.pack("<d", v))[0] for v in values)


def _wide(rng: np.random.Generator, n: int) -> np.ndarray:
    """Floats of every sign and magnitude (2^-1074 .. 2^1023), zeros, subnormals included."""
    v = rng.uniform(1.0, 2.0, n) * np.exp2(rng.integers(-1074, 1024, n).astype(float))
    v[rng.random(n) < 0.02] = 0.0
    return np.where(rng.random(n) < 0.5, -v, v)


# --- scalars ------------------------------------------------------------------------------------


def test_py_hypot_is_cpythons_hypot():
    rng = np.random.default_rng(7)
    n = 200_000
    pairs = [(_wide(rng, n), _wide(rng, n)),  # any magnitudes, also far apart
             (rng.normal(0, 4e6, n), rng.normal(0, 5e6, n)),  # ECEF (ecef_to_geodetic)
             (rng.normal(0, 15, n), rng.normal(0, 5, n)),  # body velocities (speed)
             (rng.normal(0, 3, n) * 1e-3, rng.normal(0, 3, n) * 1e-300)]
    for xs, ys in pairs:
        for x, y in zip(xs.tolist(), ys.tolist()):
            assert _bits(kernels.py_hypot(x, y)) == _bits(math.hypot(x, y)), (x, y)
    for x, y in [(math.inf, math.nan), (math.nan, 1.0), (-math.inf, 2.0), (0.0, -0.0), (5e-324, 5e-324),
                 (1.7976931348623157e308, 1.7976931348623157e308)]:
        assert _bits(kernels.py_hypot(x, y)) == _bits(math.hypot(x, y)), (x, y)


def test_wrap_and_flip_are_the_python_ones():
    rng = np.random.default_rng(8)
    for a in np.concatenate([rng.uniform(-50, 50, 50_000), _wide(rng, 20_000), [math.pi, -math.pi, 0.0, -0.0]]):
        a = float(a)
        if math.isfinite(a):
            assert _bits(kernels.wrap_angle(a)) == _bits(frames.wrap_angle(a))
            assert _bits(*kernels.flip(a, -a, a, 1.0, -0.0, 0.0, a, a, -a)) == \
                _bits(*frames._flip(a, -a, a, 1.0, -0.0, 0.0, a, a, -a))


def test_geodesy_and_imu_terms_are_the_python_ones():
    rng = np.random.default_rng(9)
    plane = frames.tangent_plane(ORIGIN)
    o = np.array(plane._o)
    rot = np.array([v for row in plane._r for v in row])
    for _ in range(20_000):
        e, n, u = rng.normal(0, 2000, 3).tolist()
        assert _bits(*kernels.to_geodetic(o, rot, e, n, u)) == _bits(*plane.to_geodetic(e, n, u))
        lat, lon, alt = plane.to_geodetic(e, n, u)
        assert _bits(*kernels.to_enu(o, rot, lat, lon, alt)) == _bits(*plane.to_enu(lat, lon, alt))
        args = rng.normal(0, 1, 14) * [3, 0.2, 0.2, 10, 10, 10, 1, 1, 1, 1.5, 1000, 30, 30, 3]
        args[9] = math.radians(rng.uniform(-89, 89))
        a = args.tolist()
        assert _bits(*kernels.level_to_oxts_fields(*a)) == _bits(*frames.level_to_oxts_fields(*a))
        assert _bits(*kernels.oxts_to_level_fields(*a)) == _bits(*frames.oxts_to_level_fields(*a))
        m = (rng.normal(0, 1, 10) * [500, 500, 3, 15, 5, 1.5, 8, 8, 0.5, 0.3]).tolist()
        assert _bits(*kernels.ins_to_cg(*m)) == _bits(*frames.ins_to_cg(*m))
        assert _bits(*kernels.cg_to_ins(*m)) == _bits(*frames.cg_to_ins(*m))
    for lat in (-1.5707963267948966, 0.0, 0.8, 1.5707963267948966):
        for alt in (-10_000.0, 0.0, 520.0, 49_000.0):
            assert _bits(kernels.normal_gravity(lat, alt)) == _bits(frames.normal_gravity(lat, alt))


# --- the encoder ------------------------------------------------------------------------------


def _encode_nb(time_ms, *f, channel=1, status=bytes(8)):
    work = np.zeros(80, np.uint8)
    work[63:71] = np.frombuffer(status, np.uint8)
    ok = kernels.encode_ncom_into(work, time_ms, *f[:7], *f[7:], channel)
    return work[:72].tobytes() if ok else None


def test_encoder_is_encode_ncom_fields():
    rng = np.random.default_rng(10)
    lsbs = np.array([1e-4] * 3 + [1e-5] * 3 + [1e-4] * 3 + [1e-6] * 3)
    for k in range(20_000):
        raw = rng.integers(-0x7FFFFF, 0x7FFFFF, 12, endpoint=True)
        # exactly at an LSB, half way between two (ties: half to even), or anywhere
        frac = [0.0, 0.5, -0.5, 0.4999999, 0.5000001][k % 5] if k % 7 else rng.uniform(-0.5, 0.5)
        v = ((raw + frac) * lsbs).tolist()
        lat, lon = rng.uniform(-1.6, 1.6), rng.uniform(-3.2, 3.2)
        alt = float(rng.normal(0, 3e3)) if k % 3 else float(_wide(rng, 1)[0]) % 1e38
        fields = (*v[:6], int(rng.integers(0, 256)), lat, lon, alt, *v[6:])
        time_ms, channel = int(rng.integers(0, 60_000)), int(rng.integers(0, 256))
        status = rng.integers(0, 256, 8, dtype=np.uint8).tobytes()
        try:
            ref = ncom.encode_ncom_fields(time_ms, *fields, channel, status)
        except ValueError:  # a tie rounded beyond +-INT24_MAX: the kernel must decline it too
            ref = None
        assert _encode_nb(time_ms, *fields, channel=channel, status=status) == ref


def test_encoder_declines_what_python_encodes_otherwise():
    good = (0.1, 0.2, -9.8, 0.01, 0.02, 0.03, 4, 0.84, 0.2, 520.0, 1.0, 2.0, 0.0, 0.5, 0.01, -0.01)
    assert _encode_nb(100, *good) == ncom.encode_ncom_fields(100, *good, 1, bytes(8))
    for i, bad in [(0, math.nan), (2, 839.0), (10, -1e9), (13, math.inf), (7, math.nan), (9, 1e39), (9, math.inf)]:
        f = list(good)
        f[i] = bad
        assert _encode_nb(100, *f) is None  # the Python path: the invalid marker, or a ValueError
    assert _encode_nb(70_000, *good) is None and _encode_nb(100, *good, channel=256) is None


# --- the car's kernel: Sensors.ins_sample + NcomEmulator.packet_enu ---------------------------


def test_ins_noise_is_one_draw_of_eight_per_sample():
    """The block-drawn INS noise is the stream of one standard_normal(8) per sample, across blocks,
    whichever of ins / ins_noise takes it."""
    s = Sensors(SensorConfig(), np.random.default_rng(11))
    ref = np.random.default_rng(11)
    x, aux = tt.initial_state(v=10.0), np.zeros(tt.N_AUX)
    for k in range(3 * NOISE_BLOCK + 5):
        want = ref.standard_normal(8)
        if k % 7 == 3:  # ins() takes the same draw
            probe = Sensors(SensorConfig(), np.random.default_rng(0))
            probe._noise, probe._noise_next, probe._seq = want[None, :].copy(), 0, s._seq
            assert s.ins(0.0, x, aux) == probe.ins(0.0, x, aux)
        else:
            assert np.array_equal(s.ins_noise(), want)


def _sensor_pair(cfg: SensorConfig, seed: int):
    return (Sensors(cfg, np.random.default_rng(seed)), Sensors(cfg, np.random.default_rng(seed)))


@pytest.mark.parametrize("lever", [(0.0, 0.0), (0.35, -0.12)])
@pytest.mark.parametrize("emu_cfg", [NcomEmulatorConfig(), NcomEmulatorConfig(channel0_every=3, degrade_at_ns=2 * 10**9,
                                                                              gps_start_minutes=17)])
def test_ins_packet_is_packet_enu_of_ins_sample(lever, emu_cfg):
    rng = np.random.default_rng(11)
    cfg = SensorConfig(ins_lever_arm_x_m=lever[0], ins_lever_arm_y_m=lever[1])
    s_py, s_nb = _sensor_pair(cfg, 3)
    e_py, e_nb = NcomEmulator(ORIGIN, emu_cfg), NcomEmulator(ORIGIN, emu_cfg)
    x, aux = np.zeros(tt.N_STATE), np.zeros(tt.N_AUX)
    for k in range(5000):
        x[:6] = rng.normal(0, 1, 6) * [400, 400, 20, 30, 10, 2]
        aux[tt.A_AX], aux[tt.A_AY] = rng.normal(0, 10, 2)
        t = -3 * 10**9 + k * 7_000_001
        assert e_nb.ins_packet(t, s_nb, x, aux) == e_py.packet_enu(t, *s_py.ins_sample(x, aux))
    assert s_nb._seq == s_py._seq == 5000 and e_nb._count == e_py._count == 5000
    assert s_nb.rng.random() == s_py.rng.random()  # the same random stream


def test_ins_packet_falls_back_where_python_encodes_otherwise_or_raises():
    s_py, s_nb = _sensor_pair(SensorConfig(), 4)
    e_py, e_nb = NcomEmulator(ORIGIN), NcomEmulator(ORIGIN)
    x, aux = np.zeros(tt.N_STATE), np.zeros(tt.N_AUX)
    x[tt.S_VX] = 10.0
    # NaN: OxTS's invalid markers (and a NaN position), as the Python path encodes them
    for i in (tt.S_X, tt.S_VY, tt.S_R, tt.S_PSI):
        x2 = x.copy()
        x2[i] = math.nan
        assert e_nb.ins_packet(10 * MS, s_nb, x2, aux) == e_py.packet_enu(10 * MS, *s_py.ins_sample(x2, aux))
    # out of its int24 (900 m/s), an infinite yaw: the Python path's errors
    for i, v in ((tt.S_VX, 900.0), (tt.S_PSI, math.inf)):
        x2 = x.copy()
        x2[i] = v
        with pytest.raises(ValueError) as ref:
            e_py.packet_enu(10 * MS, *s_py.ins_sample(x2, aux))
        with pytest.raises(ValueError) as got:
            e_nb.ins_packet(10 * MS, s_nb, x2, aux)
        assert str(got.value) == str(ref.value)
    assert s_nb.rng.random() == s_py.rng.random()


# --- the estimator's kernel: on_ncom's usual packet against _on_ncom_py ------------------------


def _same_state(a, b) -> bool:
    """Both None, or the same InsState bit for bit."""
    if a is None or b is None:
        return a is None and b is None
    fa, fb = msgspec.structs.asdict(a), msgspec.structs.asdict(b)
    return fa.keys() == fb.keys() and all(
        _bits(fa[k]) == _bits(fb[k]) if isinstance(fa[k], float) else fa[k] == fb[k] for k in fa)


def _stats(core: EstimatorCore) -> tuple[dict, dict]:
    return vars(core.stats), core.decoder.stats.as_dict()


def _stream(seed: int, n: int, emu_cfg: NcomEmulatorConfig | None = None):
    """Packets of a car driving circles, with the garbage a wire gives: flipped bytes, cut and
    lengthened datagrams, position jumps, NaN fields, odd nav statuses, repeated and late packets."""
    rng = np.random.default_rng(seed)
    emu = NcomEmulator(ORIGIN, emu_cfg or NcomEmulatorConfig())
    out = []
    t_rx = 0
    for k in range(n):
        t = k * 10 * MS
        psi = 0.4 * k * 0.01
        x, y = 40 * math.cos(psi), 40 * math.sin(psi)
        if k % 97 == 50:
            x += 30.0  # a position jump
        vx, vy = 16.0, rng.normal(0, 3)
        if k % 89 == 3:
            vy = math.nan
        pkt = bytearray(emu.packet(t, x, y, psi + 1.5, vx, vy, 0.4, *rng.normal(0, 3, 2),
                                   roll_rad=rng.normal(0, 0.03), pitch_rad=rng.normal(0, 0.02)))
        r = rng.random()
        if r < 0.04:
            pkt[int(rng.integers(0, 72))] ^= 1 << int(rng.integers(0, 8))
        elif r < 0.05:
            pkt = pkt[: int(rng.integers(0, 72))]
        elif r < 0.06:
            pkt += b"\x00"
        elif r < 0.09:  # another nav status, or a position off the earth, the checksums made good again
            if r < 0.08:
                pkt[21] = int(rng.choice([0, 1, 2, 3, 5, 6, 7, 10, 11, 20, 21, 22, 99]))
            else:
                pkt[23:31] = struct.pack("<d", float(rng.choice([2.0, -1.6, 1e308])))
            pkt[22] = sum(pkt[1:22]) & 0xFF
            pkt[61] = sum(pkt[1:61]) & 0xFF
            pkt[71] = sum(pkt[1:71]) & 0xFF
        t_rx += int(rng.choice([10 * MS, 10 * MS, 10 * MS, 0, 3 * MS, 25 * MS, 1200 * MS], p=[.5, .3, .1, .02, .03, .03, .02]))
        out.append((bytes(pkt), t_rx))
    return out


@pytest.mark.parametrize("seed,lever", [(1, (0.0, 0.0)), (2, (0.4, -0.2)), (3, (0.0, 0.0))])
def test_on_ncom_is_the_python_path_on_a_stream_with_garbage(seed, lever):
    cfg = EstimatorConfig(lever_arm_x_m=lever[0], lever_arm_y_m=lever[1])
    nb, py = EstimatorCore(ORIGIN, cfg), EstimatorCore(ORIGIN, cfg)
    emu_cfg = NcomEmulatorConfig(channel0_every=4) if seed == 3 else None
    stream = _stream(seed, 3000, emu_cfg)
    fast = 0
    for pkt, t in stream:
        a, b = nb.on_ncom(pkt, t), py._on_ncom_py(pkt, t)
        assert _same_state(a, b), (pkt.hex(), t)
        assert _same_state(nb.tick(t + 5 * MS), py.tick(t + 5 * MS))
        fast += a is not None
    assert _stats(nb) == _stats(py)
    assert nb.gps_time_s == py.gps_time_s
    s = nb.stats
    # the stream had every kind of garbage and the usual packets
    assert s.position_jumps and s.nonfinite_batches and s.implausible_batches and s.trigger_ignored
    assert s.layout_ignored and s.partial_a_only and s.partial_no_status and s.time_jumps and fast > 2000
    assert nb.decoder.stats.errors["checksum1"] and nb.decoder.stats.errors["length"]


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 71), st.integers(0, 255)), max_size=4), st.booleans())
def test_on_ncom_is_the_python_path_for_any_byte_edits(edits, fix_checksums):
    emu = NcomEmulator(ORIGIN, NcomEmulatorConfig(channel0_every=1))
    good = [emu.packet(k * 10 * MS, 3.0 + k, -2.0, 0.3, 12.0, 1.0, 0.3) for k in range(3)]
    pkt = bytearray(emu.packet(30 * MS, 6.0, -2.0, 0.3, 12.0, 1.0, 0.3))
    for i, v in edits:
        pkt[i] = v
    if fix_checksums:
        pkt[22] = sum(pkt[1:22]) & 0xFF
        pkt[61] = sum(pkt[1:61]) & 0xFF
        pkt[71] = sum(pkt[1:71]) & 0xFF
    nb, py = EstimatorCore(ORIGIN), EstimatorCore(ORIGIN)
    for k, g in enumerate(good):
        assert _same_state(nb.on_ncom(g, k * 10 * MS), py._on_ncom_py(g, k * 10 * MS))
    assert _same_state(nb.on_ncom(bytes(pkt), 30 * MS), py._on_ncom_py(bytes(pkt), 30 * MS))
    assert _stats(nb) == _stats(py)


def test_other_buffer_types_take_the_python_path():
    emu = NcomEmulator(ORIGIN)
    pkt = emu.packet(0, 1.0, 2.0, 0.3, 12.0, 1.0, 0.3)
    for buf in (bytearray(pkt), memoryview(pkt), "not bytes", None):
        nb, py = EstimatorCore(ORIGIN), EstimatorCore(ORIGIN)
        assert _same_state(nb.on_ncom(buf, 0), py._on_ncom_py(buf, 0))
        assert _stats(nb) == _stats(py)
