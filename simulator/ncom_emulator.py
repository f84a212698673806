"""OxTS RT3000 emulation: plant truth -> NCOM packets (pure, clock-free).

The exact inverse of the estimator: track-frame position -> latitude/longitude
through the inverse of the estimator's tangent-plane projection, ISO body axes
-> OxTS axes through the same single flip (estimator/frames.py), quantised by the
NCOM encoding itself (estimator/ncom.py). So estimator(emulator(truth)) equals
truth to within the NCOM LSBs. No noise here: sensor noise belongs to
simulator/sensors.py (the lockstep model); the UDP shell only sends these bytes.

What it sends is what an RT3000 sends (OxTS's NCOM definition, checked against OxTS's
decoder NComRxC.c): batch A holds the IMU's specific force (gravity included: level and at
rest, z reads -g, 9.8074 m/s^2 at the default origin) and its inertial angular rate (the earth's
rotation included), in OxTS body axes; `frames.level_to_oxts` turns the plant's kinematics into
those, with the attitude the caller gives (`roll_rad`, `pitch_rad`, ISO; the estimator removes
it again with the packet's own attitude, `frames.oxts_to_level`).

Assumptions: the plant is planar (pitch = roll = 0 unless the caller passes them, held
constant: no roll or pitch rate; vertical velocity and acceleration 0, height = origin height);
its accelerations are the kinematic ones in the level frame (ISO intermediate system).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from driftgate.estimator import frames, kernels
from driftgate.estimator.ncom import NAV_LOCKED, POSITION_MODES, encode_ncom_fields, status_channel0
from driftgate.vehicle import two_track as tt

# 2026-01-05 00:00 GPS time is about GPS week 2399: any fixed minute will do for the sim.
DEFAULT_GPS_START_MINUTES = 2399 * 7 * 24 * 60


@dataclass(frozen=True)
class NcomEmulatorConfig:
    gps_start_minutes: int = DEFAULT_GPS_START_MINUTES  # GPS time at t = 0
    nav_status: int = NAV_LOCKED
    channel0_every: int = 10  # status channel 0 (GPS minutes) every N packets, channel 1 otherwise
    num_sats: int = 14
    position_mode: int = 6  # RTK integer (status channel 0), as a locked RT3000 with RTK reports
    velocity_mode: int = 6
    degrade_at_ns: int = -1  # fault injection: from then on position/velocity mode SPS, 4 satellites


_NO_STATUS = bytes(8)
_SPS = POSITION_MODES["sps"]

# the kernel's parameters (float64): the sensors' noise and lever arm (Sensors.ins_params), then the
# tangent plane's origin ECEF and rotation (rows E, N, U) and the emulator's configuration
Q_POS, Q_VEL, Q_YAW, Q_RATE, Q_ACC, Q_LEVER_X, Q_LEVER_Y, Q_LEVER_ON = range(8)
Q_ORIGIN, Q_ROT, Q_GPS_MIN, Q_NAV, Q_SATS, Q_POS_MODE, Q_VEL_MODE, N_Q = 8, 11, 20, 21, 22, 23, 24, 25
# which status channel a packet carries
STATUS_CHANNEL1, STATUS_CHANNEL0, STATUS_CHANNEL0_DEGRADED = 0, 1, 2


class NcomEmulator:
    def __init__(self, origin: frames.GeodeticOrigin, config: NcomEmulatorConfig | None = None):
        self.origin = origin
        self.cfg = config or NcomEmulatorConfig()
        self._count = 0
        self._plane = frames.tangent_plane(origin)
        self._work = np.zeros(80, np.uint8)  # the kernel's packet (0..71) and scratch
        self._q = np.zeros(N_Q)
        self._q_of = None  # the sensor parameters self._q holds (Sensors.ins_params)
        c = self.cfg
        # the kernel takes the configuration as numbers: only integers it can write as the Python
        # path does (anything else: the Python path, which raises where it must)
        self._kernel_ok = all(type(v) is int for v in (c.gps_start_minutes, c.nav_status, c.num_sats, c.position_mode,
                                                       c.velocity_mode, c.channel0_every, c.degrade_at_ns)) and \
            all(0 <= v <= 0xFF for v in (c.nav_status, c.num_sats, c.position_mode, c.velocity_mode)) and \
            abs(c.gps_start_minutes) < 2**40
        q = self._q
        q[Q_ORIGIN:Q_ORIGIN + 3] = self._plane._o
        q[Q_ROT:Q_ROT + 9] = [v for row in self._plane._r for v in row]
        q[Q_GPS_MIN], q[Q_NAV], q[Q_SATS] = c.gps_start_minutes, c.nav_status, c.num_sats
        q[Q_POS_MODE], q[Q_VEL_MODE] = c.position_mode, c.velocity_mode
        self._every = max(c.channel0_every, 1)
        # compiled (first run) or loaded from numba's cache now, not at the first packet (a real-time
        # simulation's INS would stall there)
        _ins_packet_nb(self._work, np.zeros(8), np.zeros(tt.N_STATE), np.zeros(tt.N_AUX), self._q, 0, STATUS_CHANNEL1)

    def packet(self, t_ns: int, x_m: float, y_m: float, psi_rad: float, vx_mps: float,
               vy_mps: float, yaw_rate_radps: float, ax_mps2: float = 0.0,
               ay_mps2: float = 0.0, *, roll_rad: float = 0.0, pitch_rad: float = 0.0) -> bytes:
        """One 72-byte NCOM packet for the truth state at time t_ns (track frame, ISO axes; body
        velocity, yaw rate and accelerations in the level frame; roll and pitch ISO 8855: roll
        right side down positive, pitch nose down positive)."""
        ve, vn = frames.body_to_enu(vx_mps, vy_mps, psi_rad)
        return self.packet_enu(t_ns, x_m, y_m, psi_rad, ve, vn, yaw_rate_radps, ax_mps2, ay_mps2,
                               roll_rad=roll_rad, pitch_rad=pitch_rad)

    def packet_enu(self, t_ns: int, x_m: float, y_m: float, psi_rad: float, ve_mps: float, vn_mps: float,
                   yaw_rate_radps: float, ax_mps2: float = 0.0, ay_mps2: float = 0.0, *,
                   roll_rad: float = 0.0, pitch_rad: float = 0.0) -> bytes:
        """The same from the velocity in the track frame (east, north), as an INS measures it."""
        c = self.cfg
        gps_ms = c.gps_start_minutes * 60_000 + t_ns // 1_000_000
        minutes, time_ms = divmod(gps_ms, 60_000)
        lat, lon, alt = self._plane.to_geodetic(x_m, y_m, 0.0)
        # the plant's level-frame kinematics -> the IMU's specific force and inertial rate (OxTS axes)
        heading, pitch, roll, fx, fy, fz, wx, wy, wz = frames.level_to_oxts_fields(
            psi_rad, pitch_rad, roll_rad, ax_mps2, ay_mps2, 0.0, 0.0, 0.0, yaw_rate_radps, lat, alt, vn_mps, ve_mps, 0.0)
        if self._count % max(c.channel0_every, 1) == 0:
            if 0 <= c.degrade_at_ns <= t_ns:
                status = status_channel0(minutes, 4, POSITION_MODES["sps"], POSITION_MODES["sps"])
            else:
                status = status_channel0(minutes, c.num_sats, c.position_mode, c.velocity_mode)
            channel = 0
        else:
            channel, status = 1, _NO_STATUS  # innovations, all flagged "not valid"
        self._count += 1
        return encode_ncom_fields(time_ms, fx, fy, fz, wx, wy, wz, c.nav_status,
                                  lat, lon, alt, vn_mps, ve_mps, 0.0, heading, pitch, roll, channel, status)

    def ins_packet(self, t_ns: int, sensors, x: np.ndarray, aux: np.ndarray) -> bytes:
        """`packet_enu(t_ns, *sensors.ins_sample(x, aux))`: the noisy INS sample of the plant's state
        and auxiliary vectors as one NCOM packet, the same bytes and the same random draws, in one
        numba kernel (`_ins_packet_nb`); a sample the kernel does not encode as the Python path
        would (a NaN, a value outside its field) takes that path with the same draws."""
        g = sensors.ins_noise()
        prm = sensors.ins_params()
        if prm is not self._q_of:
            self._q[:N_Q_SENSORS] = prm
            self._q_of = prm
        c = self.cfg
        count = self._count
        if count % self._every:
            kind = STATUS_CHANNEL1
        else:
            kind = STATUS_CHANNEL0_DEGRADED if 0 <= c.degrade_at_ns <= t_ns else STATUS_CHANNEL0
        if self._kernel_ok and type(t_ns) is int and -2**62 < t_ns < 2**62 \
                and _ins_packet_nb(self._work, g, x, aux, self._q, t_ns, kind):
            sensors.ins_sampled()
            self._count = count + 1
            return self._work[:72].tobytes()
        return self.packet_enu(t_ns, *sensors.ins_sample_from(g, x, aux))

    def from_plant(self, t_ns: int, x: np.ndarray, aux: np.ndarray) -> bytes:
        """Packet from the two-track plant's state and auxiliary vectors (vehicle/two_track.py)."""
        return self.packet(t_ns, float(x[tt.S_X]), float(x[tt.S_Y]), float(x[tt.S_PSI]),
                           float(x[tt.S_VX]), float(x[tt.S_VY]), float(x[tt.S_R]),
                           float(aux[tt.A_AX]), float(aux[tt.A_AY]))


N_Q_SENSORS = Q_ORIGIN  # Sensors.ins_params' length


@njit(cache=True)
def _ins_packet_nb(work, g, x, aux, q, t_ns, kind):
    """`Sensors.ins_sample_from` (noise on the plant's truth, at the INS's mount: frames.cg_to_ins)
    + `NcomEmulator.packet_enu` (GPS time, `TangentPlane.to_geodetic`, `frames.level_to_oxts_fields`
    with roll = pitch = 0, `status_channel0`) + `encode_ncom_fields`, fused: the packet in work[0:72].

    g: the 8 standard-normal draws (velocity east, north, yaw, x, y, yaw rate, ax, ay), drawn by
    the caller from the sensors' Generator; q: the parameters (Q_*); kind: STATUS_CHANNEL*.
    Returns False when the packet is not complete (a field the Python path encodes otherwise or
    raises on: see kernels.encode_ncom_into); the caller then takes that path."""
    # Sensors.ins_sample
    psi = x[tt.S_PSI]
    px, py, vx, vy, r = x[tt.S_X], x[tt.S_Y], x[tt.S_VX], x[tt.S_VY], x[tt.S_R]
    ax, ay = aux[tt.A_AX], aux[tt.A_AY]
    if not math.isfinite(psi):  # math.cos raises on an infinity there
        return False
    if q[Q_LEVER_ON] != 0.0:  # the INS measures at its mount
        px, py, vx, vy, ax, ay = kernels.cg_to_ins(px, py, psi, vx, vy, r, ax, ay, q[Q_LEVER_X], q[Q_LEVER_Y])
    cs, sn = math.cos(psi), math.sin(psi)
    x_m, y_m = px + q[Q_POS] * g[3], py + q[Q_POS] * g[4]
    psi_m = kernels.wrap_angle(psi + q[Q_YAW] * g[2])
    ve = vx * cs - vy * sn + q[Q_VEL] * g[0]
    vn = vx * sn + vy * cs + q[Q_VEL] * g[1]
    rate = r + q[Q_RATE] * g[5]
    ax_m, ay_m = ax + q[Q_ACC] * g[6], ay + q[Q_ACC] * g[7]
    # NcomEmulator.packet_enu
    gps_ms = np.int64(q[Q_GPS_MIN]) * 60_000 + t_ns // 1_000_000
    minutes, time_ms = gps_ms // 60_000, gps_ms % 60_000  # divmod: floor, as Python's
    lat, lon, alt = kernels.to_geodetic(q[Q_ORIGIN:Q_ORIGIN + 3], q[Q_ROT:Q_ROT + 9], x_m, y_m, 0.0)
    if not math.isfinite(psi_m):  # math.sin raises on an infinity in level_to_oxts_fields
        return False
    heading, pitch, roll, fx, fy, fz, wx, wy, wz = kernels.level_to_oxts_fields(
        psi_m, 0.0, 0.0, ax_m, ay_m, 0.0, 0.0, 0.0, rate, lat, alt, vn, ve, 0.0)
    # status channel 0: u32 GPS minutes, satellites, position / velocity / attitude mode; channel 1:
    # the innovations, all flagged "not valid" (zeros)
    if kind == STATUS_CHANNEL1:
        channel = 1
        for i in range(63, 71):
            work[i] = 0
    else:
        channel = 0
        m = minutes & 0xFFFFFFFF
        for i in range(4):
            work[63 + i] = (m >> (8 * i)) & 0xFF
        if kind == STATUS_CHANNEL0_DEGRADED:
            work[67], work[68], work[69] = 4, _SPS, _SPS
        else:
            work[67], work[68], work[69] = np.int64(q[Q_SATS]), np.int64(q[Q_POS_MODE]), np.int64(q[Q_VEL_MODE])
        work[70] = 0
    return kernels.encode_ncom_into(work, time_ms, fx, fy, fz, wx, wy, wz, np.int64(q[Q_NAV]), lat, lon, alt,
                                    vn, ve, 0.0, heading, pitch, roll, channel)
