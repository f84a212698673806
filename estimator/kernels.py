"""numba kernels of the INS path: the per-packet math of estimator/frames.py and estimator/ncom.py.

The Python functions in frames.py and ncom.py are the reference and the general path (they raise,
they take any input); these kernels are the same equations over scalars and preallocated numpy
buffers, for the two per-packet paths:

- `ncom_state` (the estimator, estimator/core.py): `decode_ncom` of one 72-byte packet, the
  checks `EstimatorCore.on_ncom` makes (checksums, finite, plausible, position jump) and the math
  of `EstimatorCore._publish`, fused;
- `encode_ncom_into` (the OxTS emulation, simulator/ncom_emulator.py): `encode_ncom_fields` into a
  preallocated buffer.

Bit-identity with the Python reference (tests/test_ncom_kernels.py checks it on random inputs,
exact equality): the same operations in the same order (no fastmath: LLVM neither reassociates nor
contracts to fma), libm's sin, cos, atan2, pow as CPython calls them, and where CPython has its own
algorithm, that algorithm: `py_hypot` is CPython 3.11's `math.hypot` (mathmodule.c vector_norm),
`np.rint` is `round()`'s half-to-even, numba's float `%` is CPython's float_rem (fmod, then the
sign of the divisor).
A kernel never raises: where the Python path would raise or take a special case (a NaN, an
invalid marker, a value outside its field), it reports that and the caller takes the Python path.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .frames import (
    EARTH_RATE_RADPS,
    G_EARTH_RADIUS_M,
    G_EQUATOR_MPS2,
    G_K1,
    G_K2,
    TWO_PI,
    WGS84_A,
    WGS84_E2,
)

_T27 = 134217729.0  # 2**27 + 1: Veltkamp's splitter

# --- scalars: frames.py ------------------------------------------------------------------------


@njit(cache=True)
def py_hypot(x, y):
    """CPython 3.11's `math.hypot(x, y)` bit for bit (Modules/mathmodule.c, vector_norm with n = 2:
    lossless power-of-two scaling, Veltkamp-Dekker squaring, compensated sums, one differential
    correction of the square root). libm's hypot, which numba's math.hypot calls, may differ in the
    last bit."""
    ax, ay = abs(x), abs(y)
    mx = ax if ax > ay else ay
    if math.isinf(ax) or math.isinf(ay):
        return math.inf
    if math.isnan(ax) or math.isnan(ay):
        return math.nan
    if mx == 0.0:
        return mx
    max_e = math.frexp(mx)[1]
    csum, frac1, frac2, frac3 = 1.0, 0.0, 0.0, 0.0
    if max_e < -1023:  # a subnormal largest component: 3.11 divides by it instead of scaling
        for v in (ax, ay):
            t = v / mx
            t = t * t
            old = csum
            csum += t
            frac1 += (old - csum) + t
        return mx * math.sqrt(csum - 1.0 + frac1)
    scale = math.ldexp(1.0, -max_e)
    for v in (ax, ay):
        t = v * scale
        s = t * _T27
        hi = s - (s - t)
        lo = t - hi
        t = hi * hi
        old = csum
        csum += t
        frac1 += (old - csum) + t
        t = 2.0 * hi * lo
        old = csum
        csum += t
        frac2 += (old - csum) + t
        frac3 += lo * lo
    h = math.sqrt(csum - 1.0 + (frac1 + frac2 + frac3))
    s = h * _T27
    hi = s - (s - h)
    lo = h - hi
    t = -hi * hi
    old = csum
    csum += t
    frac1 += (old - csum) + t
    t = -2.0 * hi * lo
    old = csum
    csum += t
    frac2 += (old - csum) + t
    t = -lo * lo
    old = csum
    csum += t
    frac3 += (old - csum) + t
    t = csum - 1.0 + (frac1 + frac2 + frac3)
    return (h + t / (2.0 * h)) / scale


@njit(cache=True)
def wrap_angle(a):
    """frames.wrap_angle: to [-pi, pi)."""
    return (a + math.pi) % TWO_PI - math.pi


@njit(cache=True)
def flip(h, p, r, ax, ay, az, wx, wy, wz):
    """frames._flip: the one OxTS <-> ISO axis flip (an involution)."""
    return ((0.5 * math.pi - h) + math.pi) % TWO_PI - math.pi, -p, r, ax, -ay, -az, wx, -wy, -wz


@njit(cache=True)
def geodetic_to_ecef(lat_rad, lon_rad, alt_m):
    """frames.geodetic_to_ecef."""
    sl, cl = math.sin(lat_rad), math.cos(lat_rad)
    n = WGS84_A / math.sqrt(1.0 - WGS84_E2 * sl * sl)
    r = (n + alt_m) * cl
    return r * math.cos(lon_rad), r * math.sin(lon_rad), (n * (1.0 - WGS84_E2) + alt_m) * sl


@njit(cache=True)
def ecef_to_geodetic(x, y, z):
    """frames.ecef_to_geodetic (Vermeille 2002)."""
    a, e2 = WGS84_A, WGS84_E2
    e4 = e2 * e2
    rho2 = x * x + y * y
    p = rho2 / (a * a)
    q = (1.0 - e2) / (a * a) * z * z
    r = (p + q - e4) / 6.0
    s = e4 * p * q / (4.0 * r * r * r)
    t = (1.0 + s + math.sqrt(s * (2.0 + s))) ** (1.0 / 3.0)
    u = r * (1.0 + t + 1.0 / t)
    v = math.sqrt(u * u + e4 * q)
    w = e2 * (u + v - q) / (2.0 * v)
    k = math.sqrt(u + v + w * w) - w
    rho = math.sqrt(rho2)
    d = k * rho / (k + e2)
    dz = py_hypot(d, z)
    lat = 2.0 * math.atan2(z, d + dz)
    h = (k + e2 - 1.0) / k * dz
    return lat, math.atan2(y, x), h


@njit(cache=True)
def to_enu(o, rot, lat_rad, lon_rad, alt_m):
    """TangentPlane.to_enu with the plane's origin ECEF `o` (3) and rotation `rot` (3 x 3 as 9,
    rows east, north, up)."""
    x, y, z = geodetic_to_ecef(lat_rad, lon_rad, alt_m)
    dx, dy, dz = x - o[0], y - o[1], z - o[2]
    return (rot[0] * dx + rot[1] * dy + rot[2] * dz, rot[3] * dx + rot[4] * dy + rot[5] * dz,
            rot[6] * dx + rot[7] * dy + rot[8] * dz)


@njit(cache=True)
def to_geodetic(o, rot, e, n, u):
    """TangentPlane.to_geodetic (the transposed rotation, then ECEF -> geodetic)."""
    x = o[0] + rot[0] * e + rot[3] * n + rot[6] * u
    y = o[1] + rot[1] * e + rot[4] * n + rot[7] * u
    z = o[2] + rot[2] * e + rot[5] * n + rot[8] * u
    return ecef_to_geodetic(x, y, z)


@njit(cache=True)
def ins_to_cg(x_m, y_m, psi_rad, vx_mps, vy_mps, r_radps, ax_mps2, ay_mps2, lx_m, ly_m):
    """frames.ins_to_cg."""
    c, s = math.cos(psi_rad), math.sin(psi_rad)
    r2 = r_radps * r_radps
    return (x_m - (lx_m * c - ly_m * s), y_m - (lx_m * s + ly_m * c), vx_mps + r_radps * ly_m,
            vy_mps - r_radps * lx_m, ax_mps2 + r2 * lx_m, ay_mps2 + r2 * ly_m)


@njit(cache=True)
def cg_to_ins(x_m, y_m, psi_rad, vx_mps, vy_mps, r_radps, ax_mps2, ay_mps2, lx_m, ly_m):
    """frames.cg_to_ins."""
    c, s = math.cos(psi_rad), math.sin(psi_rad)
    r2 = r_radps * r_radps
    return (x_m + (lx_m * c - ly_m * s), y_m + (lx_m * s + ly_m * c), vx_mps - r_radps * ly_m,
            vy_mps + r_radps * lx_m, ax_mps2 - r2 * lx_m, ay_mps2 - r2 * ly_m)


@njit(cache=True)
def normal_gravity(lat_rad, alt_m):
    """frames.normal_gravity."""
    s = math.sin(lat_rad)
    s2 = math.sin(2.0 * lat_rad)
    g0 = G_EQUATOR_MPS2 * (1.0 + G_K1 * s * s + G_K2 * s2 * s2)
    k = 1.0 + alt_m / G_EARTH_RADIUS_M
    return g0 / (k * k) if alt_m >= 0.0 else g0 * k * k * k


@njit(cache=True)
def nav_terms(heading, lat, alt, vn, ve, vd):
    """frames._nav_terms: Coriolis + transport acceleration and the navigation frame's inertial
    rate, in the level frame (OxTS axes)."""
    sl, cl = math.sin(lat), math.cos(lat)
    q = 1.0 - WGS84_E2 * sl * sl
    n_h = WGS84_A / math.sqrt(q) + alt
    m_h = WGS84_A * (1.0 - WGS84_E2) / (q * math.sqrt(q)) + alt
    win_n, win_e, win_d = EARTH_RATE_RADPS * cl, 0.0, -EARTH_RATE_RADPS * sl
    ten, tee, ted = ve / n_h, -vn / m_h, -ve * sl / (cl * n_h)
    cn, ce, cd = 2.0 * win_n + ten, 2.0 * win_e + tee, 2.0 * win_d + ted
    kn, ke, kd = ce * vd - cd * ve, cd * vn - cn * vd, cn * ve - ce * vn
    win_n, win_e, win_d = win_n + ten, win_e + tee, win_d + ted
    sh, ch = math.sin(heading), math.cos(heading)
    return (ch * kn + sh * ke, -sh * kn + ch * ke, kd,
            ch * win_n + sh * win_e, -sh * win_n + ch * win_e, win_d)


@njit(cache=True)
def oxts_to_level_fields(heading_rad, pitch_rad, roll_rad, f_x, f_y, f_z, w_x, w_y, w_z, lat_rad, alt_m,
                         vel_n, vel_e, vel_d):
    """frames.oxts_to_level_fields: specific force and inertial rate -> level-frame kinematics (ISO)."""
    sp, cp = math.sin(pitch_rad), math.cos(pitch_rad)
    sr, cr = math.sin(roll_rad), math.cos(roll_rad)
    kx, ky, kz, ix, iy, iz = nav_terms(heading_rad, lat_rad, alt_m, vel_n, vel_e, vel_d)
    t = sr * f_y + cr * f_z
    a_f = cp * f_x + sp * t - kx
    a_r = cr * f_y - sr * f_z - ky
    a_d = -sp * f_x + cp * t + normal_gravity(lat_rad, alt_m) - kz
    t = sr * w_y + cr * w_z
    return flip(heading_rad, pitch_rad, roll_rad, a_f, a_r, a_d,
                cp * w_x + sp * t - ix, cr * w_y - sr * w_z - iy, -sp * w_x + cp * t - iz)


@njit(cache=True)
def level_to_oxts_fields(psi_rad, pitch_rad, roll_rad, acc_x, acc_y, acc_z, rate_x, rate_y, rate_z, lat_rad,
                         alt_m, vel_n, vel_e, vel_d):
    """frames.level_to_oxts_fields: level-frame kinematics (ISO) -> what the IMU measures (OxTS)."""
    h, p, r, a_f, a_r, a_d, w_f, w_r, w_d = flip(psi_rad, pitch_rad, roll_rad, acc_x, acc_y, acc_z,
                                                 rate_x, rate_y, rate_z)
    sp, cp = math.sin(p), math.cos(p)
    sr, cr = math.sin(r), math.cos(r)
    kx, ky, kz, ix, iy, iz = nav_terms(h, lat_rad, alt_m, vel_n, vel_e, vel_d)
    u, v, w = a_f + kx, a_r + ky, a_d - normal_gravity(lat_rad, alt_m) + kz
    f_x = cp * u - sp * w
    t = sp * u + cp * w
    f_y, f_z = cr * v + sr * t, -sr * v + cr * t
    u, v, w = w_f + ix, w_r + iy, w_d + iz
    t = sp * u + cp * w
    return h, p, r, f_x, f_y, f_z, cp * u - sp * w, cr * v + sr * t, -sr * v + cr * t


# --- bytes: ncom.py ------------------------------------------------------------------------------
# `work` is a uint8[80]: bytes 0..71 the packet, 72..79 scratch for the float64 / float32 fields

INT24_MAX = 0x7FFFFF
ACC_LSB, RATE_LSB, VEL_LSB, ANGLE_LSB = 1e-4, 1e-5, 1e-4, 1e-6
F32_MAX = 3.4028234663852886e38


@njit(cache=True)
def _put_i24(work, off, value, lsb):
    """ncom._i24 for a finite value in range: round(value / lsb) half to even, little-endian two's
    complement. False (nothing written) for a NaN (the invalid marker) or a value outside the
    int24 range: the Python path encodes / raises those."""
    q = np.rint(value / lsb)
    if not (-INT24_MAX <= q <= INT24_MAX):  # also False for NaN
        return False
    raw = np.int64(q) & 0xFFFFFF
    work[off] = raw & 0xFF
    work[off + 1] = (raw >> 8) & 0xFF
    work[off + 2] = raw >> 16
    return True


@njit(cache=True)
def _put_f64(work, off, value):
    work[72:80].view(np.float64)[0] = value
    for i in range(8):
        work[off + i] = work[72 + i]


@njit(cache=True)
def _put_f32(work, off, value):
    work[72:76].view(np.float32)[0] = np.float32(value)
    for i in range(4):
        work[off + i] = work[72 + i]


@njit(cache=True)
def _sum(work, start, end):
    s = 0
    for i in range(start, end):
        s += work[i]
    return s & 0xFF


@njit(cache=True)
def encode_ncom_into(work, time_ms, acc_x, acc_y, acc_z, rate_x, rate_y, rate_z, nav_status, lat_rad, lon_rad,
                     alt_m, vel_n, vel_e, vel_d, heading, pitch, roll, channel):
    """ncom.encode_ncom_fields into work[0:72], the status channel's 8 data bytes already in
    work[63:71] (the caller writes them). Returns False, and the packet is not complete, where the
    Python path would do something else than quantise a finite value into its field: a NaN or a
    value outside an int24 (the invalid marker / a ValueError), time, nav status or channel
    outside their unsigned fields, latitude, longitude or altitude not finite (struct's float32
    rounding of a finite altitude beyond its range is an OverflowError there)."""
    if not (0 <= time_ms <= 0xFFFF and 0 <= nav_status <= 0xFF and 0 <= channel <= 0xFF):
        return False
    if not (math.isfinite(lat_rad) and math.isfinite(lon_rad) and abs(alt_m) <= F32_MAX):
        return False
    a, w, v, g = ACC_LSB, RATE_LSB, VEL_LSB, ANGLE_LSB
    if not (_put_i24(work, 3, acc_x, a) and _put_i24(work, 6, acc_y, a) and _put_i24(work, 9, acc_z, a)
            and _put_i24(work, 12, rate_x, w) and _put_i24(work, 15, rate_y, w) and _put_i24(work, 18, rate_z, w)
            and _put_i24(work, 43, vel_n, v) and _put_i24(work, 46, vel_e, v) and _put_i24(work, 49, vel_d, v)
            and _put_i24(work, 52, heading, g) and _put_i24(work, 55, pitch, g) and _put_i24(work, 58, roll, g)):
        return False
    _put_f32(work, 39, alt_m)
    if math.isinf(work[72:76].view(np.float32)[0]):  # a finite double rounded beyond float32's range
        return False
    work[0] = 0xE7
    work[1] = time_ms & 0xFF
    work[2] = time_ms >> 8
    work[21] = nav_status
    work[22] = _sum(work, 1, 22)  # checksum 1
    _put_f64(work, 23, lat_rad)
    _put_f64(work, 31, lon_rad)
    work[61] = _sum(work, 1, 61)  # checksum 2 (bytes 1..60, checksum 1 included)
    work[62] = channel
    work[71] = _sum(work, 1, 71)  # checksum 3
    return True


@njit(cache=True)
def _get_i24(buf, off, lsb):
    """ncom._get24: the signed int24 at `off` times its LSB; NaN for the invalid marker."""
    raw = np.int64(buf[off]) | (np.int64(buf[off + 1]) << 8) | (np.int64(buf[off + 2]) << 16)
    if raw >= 0x800000:
        raw -= 0x1000000
    return math.nan if raw == -0x800000 else raw * lsb


@njit(cache=True)
def _get_f64(buf, off, work):
    for i in range(8):
        work[72 + i] = buf[off + i]
    return work[72:80].view(np.float64)[0]


@njit(cache=True)
def _get_f32(buf, off, work):
    for i in range(4):
        work[72 + i] = buf[off + i]
    return np.float64(work[72:76].view(np.float32)[0])


# --- the estimator's per-packet kernel ----------------------------------------------------------

# prm (float64): the tangent plane's origin ECEF (0..2) and rotation (3..11, rows E, N, U), the lever
# arm x, y (12, 13; 14: 1.0 when either is non-zero), min_speed_for_beta (15)
P_ORIGIN, P_ROT, P_LEVER_X, P_LEVER_Y, P_LEVER_ON, P_MIN_SPEED, N_PRM = 0, 3, 12, 13, 14, 15, 16
# out (float64): x, y, psi, vx, vy, r, ax, ay, V, beta (0..9, what _publish publishes); the packet's
# lat, lon, vel_n, vel_e (O_REF.., the reference of the next position-jump check: `ref` is the out of
# the last accepted packet, the caller keeps two and swaps them)
O_REF, N_OUT = 10, 14
HALF_PI = 0.5 * math.pi
ALT_MIN_M, ALT_MAX_M = -11_000.0, 50_000.0  # core._ALT_MIN_M, _ALT_MAX_M
EARTH_R_M = 6_371_000.0  # core._EARTH_R_M
POSITION_JUMP_M = 3.0


@njit(cache=True)
def ncom_state(buf, work, prm, ref, dt_ns, out):
    """One 72-byte NCOM packet -> the state EstimatorCore publishes, when it is the usual packet.

    Fuses `ncom.decode_ncom`, the checks of `EstimatorCore.on_ncom` (`_finite` of both batches, the
    plausible batch B, `_position_jump`) and the math of `EstimatorCore._publish`
    (`frames.oxts_to_level_fields`, `TangentPlane.to_enu`, `ned_to_enu`, `enu_to_body`, `ins_to_cg`,
    `speed_and_sideslip`). `ref`: the last accepted packet's lat, lon, vel_n, vel_e at ref[O_REF..];
    `dt_ns`: the receive time since it, or -1 when there is none to compare with (none yet, or beyond
    POSITION_JUMP_WINDOW_NS: the caller decides).

    Returns (ok, time_ms, nav_status, channel, jump). ok is False unless the packet is the usual
    one: 72 bytes, sync, all three checksums valid, every field finite, batch B plausible; then the
    caller takes the Python path (which counts what it is). ok and jump: a position jump (nothing
    else computed). ok and not jump: out holds the state (see N_OUT).
    """
    if len(buf) != 72 or buf[0] != 0xE7:
        return False, 0, 0, 0, False
    c1 = _sum(buf, 1, 22)
    c2 = (2 * c1 + _sum(buf, 23, 61)) & 0xFF  # = sum(bytes 1..60), checksum 1 at byte 22
    c3 = (2 * c2 + _sum(buf, 62, 71)) & 0xFF
    if c1 != buf[22] or c2 != buf[61] or c3 != buf[71]:
        return False, 0, 0, 0, False
    # batch A: specific force and inertial rate; batch B: position, velocity, attitude
    a, w, v, g = ACC_LSB, RATE_LSB, VEL_LSB, ANGLE_LSB
    f_x, f_y, f_z = _get_i24(buf, 3, a), _get_i24(buf, 6, a), _get_i24(buf, 9, a)
    w_x, w_y, w_z = _get_i24(buf, 12, w), _get_i24(buf, 15, w), _get_i24(buf, 18, w)
    lat, lon, alt = _get_f64(buf, 23, work), _get_f64(buf, 31, work), _get_f32(buf, 39, work)
    vn, ve, vd = _get_i24(buf, 43, v), _get_i24(buf, 46, v), _get_i24(buf, 49, v)
    hdg, pitch, roll = _get_i24(buf, 52, g), _get_i24(buf, 55, g), _get_i24(buf, 58, g)
    # core._finite: the sums, left to right, as Python's sum() of floats (an overflow is not finite)
    s = 0.0
    for x in (f_x, f_y, f_z, w_x, w_y, w_z):
        s += x
    if not math.isfinite(s):
        return False, 0, 0, 0, False
    s = 0.0
    for x in (lat, lon, alt, vn, ve, vd, hdg, pitch, roll):
        s += x
    if not math.isfinite(s):
        return False, 0, 0, 0, False
    if not (abs(lat) <= HALF_PI and abs(lon) <= math.pi and ALT_MIN_M <= alt <= ALT_MAX_M):
        return False, 0, 0, 0, False
    time_ms = np.int64(buf[1]) | (np.int64(buf[2]) << 8)
    nav, channel = np.int64(buf[21]), np.int64(buf[62])
    if dt_ns >= 0:  # core._position_jump: flat earth between the two positions
        b_lat, b_lon, b_vn, b_ve = ref[O_REF], ref[O_REF + 1], ref[O_REF + 2], ref[O_REF + 3]
        dn = (lat - b_lat) * EARTH_R_M
        de = (lon - b_lon) * EARTH_R_M * math.cos(b_lat)
        speed = math.sqrt(b_vn * b_vn + b_ve * b_ve)
        if py_hypot(dn, de) > POSITION_JUMP_M + 2.0 * speed * (float(dt_ns) * 1e-9):
            return True, time_ms, nav, channel, True
    # _publish: specific force and inertial rates -> level-frame kinematics, with this packet's attitude
    psi, _p, _r, ax, ay, _az, _wx, _wy, rate_z = oxts_to_level_fields(
        hdg, pitch, roll, f_x, f_y, f_z, w_x, w_y, w_z, lat, alt, vn, ve, vd)
    x, y, _z = to_enu(prm[P_ORIGIN:P_ORIGIN + 3], prm[P_ROT:P_ROT + 9], lat, lon, alt)
    east, north = ve, vn  # frames.ned_to_enu
    c, s = math.cos(psi), math.sin(psi)  # frames.enu_to_body
    vx, vy = east * c + north * s, -east * s + north * c
    if prm[P_LEVER_ON] != 0.0:
        x, y, vx, vy, ax, ay = ins_to_cg(x, y, psi, vx, vy, rate_z, ax, ay, prm[P_LEVER_X], prm[P_LEVER_Y])
    speed = py_hypot(vx, vy)  # frames.speed_and_sideslip
    beta = math.atan2(vy, vx) if speed > prm[P_MIN_SPEED] else 0.0
    out[0], out[1], out[2], out[3], out[4] = x, y, psi, vx, vy
    out[5], out[6], out[7], out[8], out[9] = rate_z, ax, ay, speed, beta
    out[10], out[11], out[12], out[13] = lat, lon, vn, ve
    return True, time_ms, nav, channel, False


def warm_up() -> None:
    """Compile (first start) or load from numba's cache `ncom_state`, so the first packet does not
    wait for it (the estimator service calls this before it says ready)."""
    ncom_state(bytes(72), np.zeros(80, np.uint8), np.zeros(N_PRM), np.zeros(N_OUT), -1, np.zeros(N_OUT))
