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

from dataclasses import dataclass

import numpy as np

from driftgate.estimator import frames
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


class NcomEmulator:
    def __init__(self, origin: frames.GeodeticOrigin, config: NcomEmulatorConfig | None = None):
        self.origin = origin
        self.cfg = config or NcomEmulatorConfig()
        self._count = 0
        self._plane = frames.tangent_plane(origin)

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

    def from_plant(self, t_ns: int, x: np.ndarray, aux: np.ndarray) -> bytes:
        """Packet from the two-track plant's state and auxiliary vectors (vehicle/two_track.py)."""
        return self.packet(t_ns, float(x[tt.S_X]), float(x[tt.S_Y]), float(x[tt.S_PSI]),
                           float(x[tt.S_VX]), float(x[tt.S_VY]), float(x[tt.S_R]),
                           float(aux[tt.A_AX]), float(aux[tt.A_AY]))

