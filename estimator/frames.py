"""Frame conversions between OxTS NCOM and driftgate's track frame (pure functions).

Axes
----
OxTS: body x forward, y right, z down; navigation frame NED; heading clockwise
from north, pitch nose-up positive about body y (right), roll right-side-down
positive about body x.
driftgate (ISO 8855, docs/CONVENTIONS.md): body x forward, y left, z up; track
frame ENU; yaw psi counter-clockwise from east (track x).

`oxts_to_iso` (its tuple form `_flip`) is the ONE place where the axis flip happens (y and z negate,
psi = pi/2 - heading, wrapped to [-pi, pi)); everything else works in ISO.
The same rotation is its own inverse, `iso_to_oxts`.

What NCOM's batch A holds is the IMU's specific force (gravity included) and inertial rate:
`oxts_to_level` turns them into the car's kinematics in the level frame with the packet's
attitude, position and velocity (gravity, Coriolis, earth and transport rate removed, as OxTS's
decoder's ISO intermediate-system outputs); `level_to_oxts`, its inverse, is what the NCOM
emulator sends (see the section at the end).

Track-frame projection
----------------------
Local ENU tangent plane at a configured geodetic origin on the WGS-84 ellipsoid
(what pymap3d.geodetic2enu / enu2geodetic compute: geodetic -> ECEF -> rotation into the
origin's east-north-up axes). Exact (not a flat-earth approximation) for the
point itself; the tangent plane departs from the ellipsoid surface by about
d^2 / (2 R), i.e. 0.2 mm "height" at 50 m, which the planar car model ignores.
The per-packet conversions are written out here (geodetic -> ECEF directly, ECEF -> geodetic
with Vermeille's exact closed form, J. Geodesy 76, 2002): ~2 us each against ~40 us through
pymap3d's general functions; tests check both against pymap3d to 1e-9 m.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass


TWO_PI = 2.0 * math.pi


def wrap_angle(a: float) -> float:
    """Wrap to [-pi, pi)."""
    return (a + math.pi) % TWO_PI - math.pi


@dataclass(frozen=True)
class GeodeticOrigin:
    """Track-frame origin: latitude / longitude in degrees, ellipsoidal height in metres."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0


# --- the one OxTS <-> ISO axis conversion -----------------------------------------------------


@dataclass(frozen=True)
class IsoKinematics:
    """Body-axis kinematics in ISO 8855 (x fwd, y left, z up) and yaw psi CCW from east."""

    psi_rad: float
    pitch_rad: float  # ISO pitch: rotation about +y (left): nose-down positive
    roll_rad: float
    acc_x_mps2: float
    acc_y_mps2: float
    acc_z_mps2: float
    rate_x_radps: float
    rate_y_radps: float
    rate_z_radps: float  # yaw rate r, CCW positive


def oxts_to_iso(heading_rad: float, pitch_rad: float, roll_rad: float,
                acc_x: float, acc_y: float, acc_z: float,
                rate_x: float, rate_y: float, rate_z: float) -> IsoKinematics:
    """OxTS (FRD body, heading CW from north) -> ISO (FLU body, psi CCW from east).

    A rotation by pi about the forward axis maps (x, y, z)_FRD to (x, -y, -z)_FLU;
    vectors and angular rates transform alike. Heading h CW from north is
    psi = pi/2 - h CCW from east; OxTS pitch (nose-up positive about y-right)
    becomes ISO pitch about y-left with the opposite sign, roll keeps its sign
    (as in OxTS's own ISO 8855 outputs).
    """
    return IsoKinematics(*_flip(heading_rad, pitch_rad, roll_rad, acc_x, acc_y, acc_z, rate_x, rate_y, rate_z))


def _flip(h: float, p: float, r: float, ax: float, ay: float, az: float, wx: float, wy: float,
          wz: float) -> tuple[float, float, float, float, float, float, float, float, float]:
    """`oxts_to_iso`'s flip as a tuple in IsoKinematics' field order (the per-packet paths use it
    without building the dataclass; the flip is an involution, so it serves both directions)."""
    return ((0.5 * math.pi - h) + math.pi) % TWO_PI - math.pi, -p, r, ax, -ay, -az, wx, -wy, -wz  # wrap_angle


def iso_to_oxts(k: IsoKinematics) -> tuple[float, float, float, float, float, float, float, float, float]:
    """Inverse of `oxts_to_iso` (the flip is an involution): returns heading, pitch, roll,
    acc x/y/z, rate x/y/z in OxTS axes, heading wrapped to [-pi, pi)."""
    return _flip(k.psi_rad, k.pitch_rad, k.roll_rad, k.acc_x_mps2, k.acc_y_mps2,
                 k.acc_z_mps2, k.rate_x_radps, k.rate_y_radps, k.rate_z_radps)


# --- position ---------------------------------------------------------------------------------


WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)


def geodetic_to_ecef(lat_rad: float, lon_rad: float, alt_m: float) -> tuple[float, float, float]:
    """WGS-84 geodetic -> ECEF [m]."""
    sl, cl = math.sin(lat_rad), math.cos(lat_rad)
    n = WGS84_A / math.sqrt(1.0 - WGS84_E2 * sl * sl)
    r = (n + alt_m) * cl
    return r * math.cos(lon_rad), r * math.sin(lon_rad), (n * (1.0 - WGS84_E2) + alt_m) * sl


def ecef_to_geodetic(x: float, y: float, z: float) -> tuple[float, float, float]:
    """ECEF [m] -> WGS-84 latitude, longitude [rad], ellipsoidal height [m] (Vermeille 2002,
    exact closed form; valid away from the earth's centre, i.e. anywhere a car drives)."""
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
    dz = math.hypot(d, z)
    lat = 2.0 * math.atan2(z, d + dz)
    h = (k + e2 - 1.0) / k * dz
    return lat, math.atan2(y, x), h


class TangentPlane:
    """Local ENU tangent plane at `origin` (WGS-84).

    Forward: geodetic -> ECEF, minus the origin's ECEF, rotated into the origin's
    east-north-up axes -- the computation of pymap3d.geodetic2enu, with the origin's
    ECEF position and rotation computed once. Inverse: the transposed rotation and
    ECEF -> geodetic. Tests check both against pymap3d's own geodetic2enu / enu2geodetic.
    """

    def __init__(self, origin: GeodeticOrigin):
        self.origin = origin
        lat0, lon0 = math.radians(origin.lat_deg), math.radians(origin.lon_deg)
        self._o = geodetic_to_ecef(lat0, lon0, origin.alt_m)
        sl, cl = math.sin(lat0), math.cos(lat0)
        so, co = math.sin(lon0), math.cos(lon0)
        # rows: east, north, up unit vectors in ECEF
        self._r = ((-so, co, 0.0), (-sl * co, -sl * so, cl), (cl * co, cl * so, sl))

    def to_enu(self, lat_rad: float, lon_rad: float, alt_m: float) -> tuple[float, float, float]:
        x, y, z = geodetic_to_ecef(lat_rad, lon_rad, alt_m)
        dx, dy, dz = x - self._o[0], y - self._o[1], z - self._o[2]
        (e0, e1, e2), (n0, n1, n2), (u0, u1, u2) = self._r
        return (e0 * dx + e1 * dy + e2 * dz, n0 * dx + n1 * dy + n2 * dz, u0 * dx + u1 * dy + u2 * dz)

    def to_geodetic(self, e: float, n: float, u: float) -> tuple[float, float, float]:
        (e0, e1, e2), (n0, n1, n2), (u0, u1, u2) = self._r
        x = self._o[0] + e0 * e + n0 * n + u0 * u
        y = self._o[1] + e1 * e + n1 * n + u1 * u
        z = self._o[2] + e2 * e + n2 * n + u2 * u
        return ecef_to_geodetic(x, y, z)


@functools.lru_cache(maxsize=8)
def tangent_plane(origin: GeodeticOrigin) -> TangentPlane:
    return TangentPlane(origin)


def geodetic_to_track(lat_rad: float, lon_rad: float, alt_m: float,
                      origin: GeodeticOrigin) -> tuple[float, float, float]:
    """Latitude / longitude [rad] and height [m] -> track-frame ENU (x east, y north, z up) [m]."""
    return tangent_plane(origin).to_enu(lat_rad, lon_rad, alt_m)


def track_to_geodetic(x_m: float, y_m: float, z_m: float,
                      origin: GeodeticOrigin) -> tuple[float, float, float]:
    """Track-frame ENU [m] -> latitude / longitude [rad] and height [m] (inverse projection)."""
    return tangent_plane(origin).to_geodetic(x_m, y_m, z_m)


# --- velocity ---------------------------------------------------------------------------------


def ned_to_enu(vn: float, ve: float, vd: float) -> tuple[float, float, float]:
    return ve, vn, -vd


def enu_to_body(ve: float, vn: float, psi_rad: float) -> tuple[float, float]:
    """Horizontal ENU velocity -> ISO body (vx forward, vy left) with yaw psi."""
    c, s = math.cos(psi_rad), math.sin(psi_rad)
    return ve * c + vn * s, -ve * s + vn * c


def body_to_enu(vx: float, vy: float, psi_rad: float) -> tuple[float, float]:
    """ISO body (vx, vy) -> ENU (ve, vn) with yaw psi."""
    c, s = math.cos(psi_rad), math.sin(psi_rad)
    return vx * c - vy * s, vx * s + vy * c


def speed_and_sideslip(vx: float, vy: float, min_speed_mps: float = 0.5) -> tuple[float, float]:
    """V = |v| and beta = atan2(vy, vx); beta is 0 below `min_speed_mps` (undefined at rest)."""
    v = math.hypot(vx, vy)
    beta = math.atan2(vy, vx) if v > min_speed_mps else 0.0
    return v, beta


def ins_to_cg(x_m: float, y_m: float, psi_rad: float, vx_mps: float, vy_mps: float, r_radps: float,
              ax_mps2: float, ay_mps2: float, lx_m: float, ly_m: float) -> tuple[float, float, float, float, float, float]:
    """The INS's kinematics at its mount -> the CG's (planar). (lx, ly): the INS's position
    relative to the CG in ISO body axes (x forward, y left). Position p_cg = p_ins - R(psi) l;
    body velocity v_cg = v_ins - r x l = (vx + r ly, vy - r lx); acceleration without the
    centripetal part r x (r x l) = -r^2 l: a_cg = a_ins + r^2 l (the yaw-acceleration term r_dot x l
    needs r_dot, which one sample does not give: neither emulated nor corrected).
    Returns (x, y, vx, vy, ax, ay) at the CG."""
    c, s = math.cos(psi_rad), math.sin(psi_rad)
    r2 = r_radps * r_radps
    return (x_m - (lx_m * c - ly_m * s), y_m - (lx_m * s + ly_m * c), vx_mps + r_radps * ly_m,
            vy_mps - r_radps * lx_m, ax_mps2 + r2 * lx_m, ay_mps2 + r2 * ly_m)


def cg_to_ins(x_m: float, y_m: float, psi_rad: float, vx_mps: float, vy_mps: float, r_radps: float,
              ax_mps2: float, ay_mps2: float, lx_m: float, ly_m: float) -> tuple[float, float, float, float, float, float]:
    """The inverse of `ins_to_cg`: what an INS mounted at (lx, ly) from the CG measures."""
    c, s = math.cos(psi_rad), math.sin(psi_rad)
    r2 = r_radps * r_radps
    return (x_m + (lx_m * c - ly_m * s), y_m + (lx_m * s + ly_m * c), vx_mps - r_radps * ly_m,
            vy_mps + r_radps * lx_m, ax_mps2 - r2 * lx_m, ay_mps2 - r2 * ly_m)



# --- what the IMU measures: specific force and inertial rates ------------------------------------
#
# NCOM's batch A carries the IMU's specific force f (the acceleration the accelerometers feel: the
# kinematic acceleration minus gravity, so a unit at rest and level reads z = -g in OxTS's z-down
# axes) and its inertial angular rate (the earth's rotation included), both in OxTS body axes.
# OxTS's decoder (NComRxC.c, Iso8855OutputsCompute with Lib__compute_imu_b2n_corrections /
# Lib__apply_imu_b2n_corrections_a/_w) takes them to the car's kinematics in the navigation frame:
# a_n = C_bn f + g_n - (2 w_ie + w_en) x v_n and w_nb = w_ib - w_in, with g_n = (0, 0, g) down
# from the normal-gravity formula below. Its "level frame" outputs (Af, Al, Ad: f rotated by pitch
# and roll only) still hold gravity in the down component; its ISO intermediate-system outputs
# (IsoAhX/Y, IsoWhZ) are what the planar car model needs. `oxts_to_level` computes those (written
# from the formulas, not from OxTS's code) and `level_to_oxts` is its exact inverse, for the
# emulator.

G_EQUATOR_MPS2 = 9.780318  # normal gravity at the equator (Steiler & Winter; Titterton & Weston 3.89)
G_K1 = 5.3024e-3  # sin^2(lat) coefficient
G_K2 = -5.9e-6  # sin^2(2 lat) coefficient
G_EARTH_RADIUS_M = 6367435.68  # the mean radius the height term uses (as OxTS's decoder)
EARTH_RATE_RADPS = 7.2921151467e-5  # the earth's rotation rate (WGS-84 / IERS)


def normal_gravity(lat_rad: float, alt_m: float) -> float:
    """Gravity magnitude [m/s^2] at a latitude and ellipsoidal height: g0(lat) / (1 + h/R)^2 above
    the ellipsoid, g0(lat) (1 + h/R)^3 below it (the model of OxTS's decoder). 9.8077 m/s^2 at
    48.1351 deg, 520 m."""
    s = math.sin(lat_rad)
    s2 = math.sin(2.0 * lat_rad)
    g0 = G_EQUATOR_MPS2 * (1.0 + G_K1 * s * s + G_K2 * s2 * s2)
    k = 1.0 + alt_m / G_EARTH_RADIUS_M
    return g0 / (k * k) if alt_m >= 0.0 else g0 * k * k * k


def _nav_terms(heading: float, lat: float, alt: float, vn: float, ve: float, vd: float):
    """In the level frame (OxTS forward-right-down, heading-aligned): the Coriolis and transport
    acceleration (2 w_ie + w_en) x v and the navigation frame's inertial rate w_ie + w_en.
    w_ie = Omega (cos lat, 0, -sin lat) in NED; the transport rate w_en = (ve / (N + h),
    -vn / (M + h), -ve tan(lat) / (N + h)) with the WGS-84 radii of curvature N (prime vertical)
    and M (meridian)."""
    sl, cl = math.sin(lat), math.cos(lat)
    q = 1.0 - WGS84_E2 * sl * sl
    n_h = WGS84_A / math.sqrt(q) + alt
    m_h = WGS84_A * (1.0 - WGS84_E2) / (q * math.sqrt(q)) + alt
    win_n, win_e, win_d = EARTH_RATE_RADPS * cl, 0.0, -EARTH_RATE_RADPS * sl
    ten, tee, ted = ve / n_h, -vn / m_h, -ve * sl / (cl * n_h)
    cn, ce, cd = 2.0 * win_n + ten, 2.0 * win_e + tee, 2.0 * win_d + ted  # 2 w_ie + w_en
    # (2 w_ie + w_en) x v
    kn, ke, kd = ce * vd - cd * ve, cd * vn - cn * vd, cn * ve - ce * vn
    win_n, win_e, win_d = win_n + ten, win_e + tee, win_d + ted  # w_in = w_ie + w_en
    sh, ch = math.sin(heading), math.cos(heading)
    return (ch * kn + sh * ke, -sh * kn + ch * ke, kd,
            ch * win_n + sh * win_e, -sh * win_n + ch * win_e, win_d)


def oxts_to_level(heading_rad: float, pitch_rad: float, roll_rad: float,
                  f_x: float, f_y: float, f_z: float, w_x: float, w_y: float, w_z: float,
                  lat_rad: float, alt_m: float, vel_n: float, vel_e: float, vel_d: float) -> IsoKinematics:
    """NCOM's specific force and inertial rates (OxTS body axes) with the packet's attitude,
    position and velocity -> the car's kinematic acceleration and angular velocity relative to the
    earth in the LEVEL frame (ISO intermediate system: x forward and y left in the horizontal
    plane, z up; the frame of the body velocity `enu_to_body` gives), gravity, Coriolis, earth and
    transport rate removed. With pitch p and roll r, f_level = Ry(p) Rx(r) f_body:
      f_fwd = cos p f_x + sin p (sin r f_y + cos r f_z)
      f_rgt = cos r f_y - sin r f_z
      f_dn  = -sin p f_x + cos p (sin r f_y + cos r f_z)
    then a = f_level + (0, 0, g) - (2 w_ie + w_en) x v and w = R w_body - w_in, and the one axis
    flip (`oxts_to_iso`). At rest and level (f = (0, 0, -g)) this gives a = 0."""
    return IsoKinematics(*oxts_to_level_fields(heading_rad, pitch_rad, roll_rad, f_x, f_y, f_z, w_x, w_y, w_z,
                                               lat_rad, alt_m, vel_n, vel_e, vel_d))


def oxts_to_level_fields(heading_rad: float, pitch_rad: float, roll_rad: float,
                         f_x: float, f_y: float, f_z: float, w_x: float, w_y: float, w_z: float,
                         lat_rad: float, alt_m: float, vel_n: float, vel_e: float,
                         vel_d: float) -> tuple[float, float, float, float, float, float, float, float, float]:
    """`oxts_to_level` as a tuple in IsoKinematics' field order (the estimator's per-packet path)."""
    sp, cp = math.sin(pitch_rad), math.cos(pitch_rad)
    sr, cr = math.sin(roll_rad), math.cos(roll_rad)
    kx, ky, kz, ix, iy, iz = _nav_terms(heading_rad, lat_rad, alt_m, vel_n, vel_e, vel_d)
    t = sr * f_y + cr * f_z
    a_f = cp * f_x + sp * t - kx
    a_r = cr * f_y - sr * f_z - ky
    a_d = -sp * f_x + cp * t + normal_gravity(lat_rad, alt_m) - kz
    t = sr * w_y + cr * w_z
    return _flip(heading_rad, pitch_rad, roll_rad, a_f, a_r, a_d,
                 cp * w_x + sp * t - ix, cr * w_y - sr * w_z - iy, -sp * w_x + cp * t - iz)


def level_to_oxts(k: IsoKinematics, lat_rad: float, alt_m: float, vel_n: float, vel_e: float,
                  vel_d: float) -> tuple[float, float, float, float, float, float, float, float, float]:
    """The inverse of `oxts_to_level`: what an IMU with attitude (k.psi, k.pitch, k.roll) measures
    for the level-frame kinematics in `k` (ISO, acc and rates relative to the earth). Returns
    heading, pitch, roll (OxTS) and the specific force and inertial rate in OxTS body axes:
    f_level = a - (0, 0, g) + (2 w_ie + w_en) x v, f_body = Rx(r)^T Ry(p)^T f_level; rates alike
    with + w_in."""
    return level_to_oxts_fields(k.psi_rad, k.pitch_rad, k.roll_rad, k.acc_x_mps2, k.acc_y_mps2, k.acc_z_mps2,
                                k.rate_x_radps, k.rate_y_radps, k.rate_z_radps, lat_rad, alt_m, vel_n, vel_e, vel_d)


def level_to_oxts_fields(psi_rad: float, pitch_rad: float, roll_rad: float, acc_x: float, acc_y: float,
                         acc_z: float, rate_x: float, rate_y: float, rate_z: float, lat_rad: float, alt_m: float,
                         vel_n: float, vel_e: float,
                         vel_d: float) -> tuple[float, float, float, float, float, float, float, float, float]:
    """`level_to_oxts` from the IsoKinematics fields (the emulator's per-packet path)."""
    h, p, r, a_f, a_r, a_d, w_f, w_r, w_d = _flip(psi_rad, pitch_rad, roll_rad, acc_x, acc_y, acc_z,
                                                  rate_x, rate_y, rate_z)
    sp, cp = math.sin(p), math.cos(p)
    sr, cr = math.sin(r), math.cos(r)
    kx, ky, kz, ix, iy, iz = _nav_terms(h, lat_rad, alt_m, vel_n, vel_e, vel_d)
    u, v, w = a_f + kx, a_r + ky, a_d - normal_gravity(lat_rad, alt_m) + kz
    f_x = cp * u - sp * w
    t = sp * u + cp * w
    f_y, f_z = cr * v + sr * t, -sr * v + cr * t
    u, v, w = w_f + ix, w_r + iy, w_d + iz
    t = sp * u + cp * w
    return h, p, r, f_x, f_y, f_z, cp * u - sp * w, cr * v + sr * t, -sr * v + cr * t
