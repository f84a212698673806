"""Estimator core: NCOM bytes (+ vehicle feedback) -> `ins/state` (pure, clock-free).

`EstimatorCore.on_ncom(packet_bytes, t_rx_ns)` decodes one UDP payload, keeps the
last trusted batch A (time, specific force, inertial rates, nav status) and batch B
(position, NED velocity, attitude), converts them to the track frame and ISO
axes (estimator/frames.py) and returns an `InsState` for a packet whose batches A and B are
both trusted and usable. `tick(t_ns)` is the service's timer: when no packet arrived for
`stale_after_ns` it re-publishes the last state with `valid=False` and its age.
Nothing here raises on bad input: garbage is counted (`stats`) and dropped. The usual packet's
decode, checks and math run in one numba kernel (estimator/kernels.py, `ncom_state`); everything
else in the Python reference path (`_on_ncom_py`), with the same results to the bit.

Accelerations and yaw rate: NCOM's batch A is the IMU's specific force (gravity included) and
inertial rate; `frames.oxts_to_level` turns them, with the same packet's heading, pitch, roll,
position and velocity, into the kinematic acceleration and the angular velocity relative to the
earth in the level frame (ISO intermediate system: the frame vx, vy are in), as OxTS's decoder's
IsoAhX / IsoAhY / IsoWhZ. With 4 deg of roll in a turn the body-axis reading is off by
g sin(4 deg) = 0.68 m/s^2 in ay; this is not.

Partial packets (the policy and OxTS's decoder's behaviour: estimator/ncom.py): batch A only
(checksum 2 failed) advances the GPS time and keeps the accelerations, never position, velocity
or attitude, and publishes nothing (`partial_a_only`); batches A and B without the status
channel (checksum 3 failed) publish the state, the status channel unread (`partial_no_status`).
A batch B outside the earth (|lat| > 90 deg, |lon| > 180 deg, height outside -11..50 km) is
garbage that passed checksum 2: dropped and counted (`implausible_batches`).

The INS's lever arm (`EstimatorConfig.lever_arm_x_m`, `_y_m`: where the INS sits relative to
the CG, ISO body axes) is taken out before anything is published: position, body velocity (so
V and beta) and the centripetal part of the accelerations are the CG's (frames.ins_to_cg).

Validity = navigation status 4 (locked), both batches fresher than the staleness limit, and
the solution's quality from status channel 0 (no older than `quality_stale_after_ns`): a
position mode among `accepted_position_modes` (default RTK float or integer: a drift at 1 m of
lateral error cannot use SPS's metres) and at least `min_satellites`. Until channel 0 has been
seen the quality is unknown: not valid. The state carries the mode and satellite count. `t_ns` of the output is the receive time of the packet (the
system's time base; GPS time is kept separately in `gps_time_s`). `seq` counts
published states.

The rear wheel speed from `vehicle/feedback` (`on_feedback`: the latest valid, finite one) is
joined into every published InsState (`wheel_speed_rear_radps`, `wheel_speed_valid`: a feedback
no older than `feedback_stale_after_ns` at the state's t_ns, `wheel_speed_age_s`); both stamps
are the receiving processes' CLOCK_MONOTONIC (one clock on one machine). `fused(t_ns)` is the
same join evaluated at another time (local struct `FusedState`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import msgspec
import numpy as np

from driftgate.bus.messages import InsState, VehicleFeedback

from . import frames, kernels
from .ncom import (
    I_STATUS,
    NAV_EXPIRED,
    NAV_INITIALISING,
    NAV_LOCKED,
    POSITION_MODES,
    NAV_STATUS_ONLY,
    NAV_TRIGGER_INIT,
    NAV_TRIGGER_LOCKED,
    NcomDecoder,
    NcomPacket,
    channel0_quality,
    gps_minutes_from_channel0,
)


# a packet time that moves this much more (or less) than the arrival times: a time jump
TIME_JUMP_MS = 100.0
# a position this much (plus twice the distance the car can have moved) from the last one: not ours
POSITION_JUMP_M = 3.0
POSITION_JUMP_WINDOW_NS = 1_000_000_000
_EARTH_R_M = 6_371_000.0


@dataclass(frozen=True)
class EstimatorConfig:
    stale_after_ns: int = 50_000_000  # 5 missed 100 Hz packets
    feedback_stale_after_ns: int = 50_000_000
    min_speed_for_beta_mps: float = 0.5
    lever_arm_x_m: float = 0.0  # the INS relative to the CG, forward (the car's calibration)
    lever_arm_y_m: float = 0.0  # ... to the left
    accepted_position_modes: tuple[str, ...] = ("rtk_float", "rtk_integer")
    min_satellites: int = 5
    quality_stale_after_ns: int = 5_000_000_000  # channel 0 comes every 0.1 s from an RT3000

    def __post_init__(self) -> None:
        for name in ("lever_arm_x_m", "lever_arm_y_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and abs(v) <= 5.0):
                raise ValueError(f"{name}={v}: expected a finite offset within 5 m of the CG")
        unknown = [m for m in self.accepted_position_modes if m not in POSITION_MODES]
        if unknown or not self.accepted_position_modes:
            raise ValueError(f"accepted_position_modes={list(self.accepted_position_modes)}: expected some of "
                             f"{list(POSITION_MODES)}")
        if not 0 <= self.min_satellites <= 64:
            raise ValueError(f"min_satellites={self.min_satellites}: expected 0..64")


class FusedState(msgspec.Struct, frozen=True, kw_only=True):
    """InsState with the rear-wheel join evaluated at a given time (`fused(t_ns)`)."""

    ins: InsState
    wheel_speed_rear_radps: float = 0.0
    wheel_speed_valid: bool = False
    wheel_speed_age_s: float = math.inf


class EstimatorStats:
    def __init__(self) -> None:
        self.published = 0
        self.stale_published = 0
        self.trigger_ignored = 0  # OxTS trigger packets (nav status 20..22): not periodic samples
        self.layout_ignored = 0  # nav status 7..9, 11..19, 23..: another internal layout, never decoded as ours
        self.nonfinite_batches = 0  # a batch with an INS-invalid field, not used
        self.implausible_batches = 0  # a batch B off the earth (garbage that passed checksum 2)
        self.partial_a_only = 0  # checksum 2 failed: time and accelerations kept, no state published
        self.partial_no_status = 0  # checksum 3 failed: state from batches A and B, status channel unread
        self.time_gaps = 0  # consecutive packets whose GPS ms did not advance by 10 ms
        self.time_jumps = 0  # packet time moved against the arrival times by > TIME_JUMP_MS: invalid
        self.position_jumps = 0  # batch B farther than the car can have moved: dropped
        self.rejected_quality = 0  # states published invalid: position mode, satellites, or no channel 0
        self.feedback_received = 0


class EstimatorCore:
    def __init__(self, origin: frames.GeodeticOrigin, config: EstimatorConfig | None = None):
        self.origin = origin
        self._plane = frames.tangent_plane(origin)
        self.cfg = config or EstimatorConfig()
        self.decoder = NcomDecoder()
        self.stats = EstimatorStats()
        # the last packet taken (batches A and B valid, both from it: a batch A alone gives nothing):
        # its receive time and, for the next position-jump check, its lat, lon, vel_n, vel_e
        self._have_p = False
        self._p_t_ns = 0
        self._p_ref = np.zeros(kernels.N_OUT)  # ... at kernels.O_REF: the `out` of that packet
        # the per-packet kernel's buffers (kernels.ncom_state): parameters, scratch, outputs
        plane = self._plane
        prm = np.zeros(kernels.N_PRM)
        prm[kernels.P_ORIGIN:kernels.P_ORIGIN + 3] = plane._o
        prm[kernels.P_ROT:kernels.P_ROT + 9] = [v for row in plane._r for v in row]
        c = self.cfg
        prm[kernels.P_LEVER_X], prm[kernels.P_LEVER_Y] = c.lever_arm_x_m, c.lever_arm_y_m
        prm[kernels.P_LEVER_ON] = 1.0 if (c.lever_arm_x_m or c.lever_arm_y_m) else 0.0
        prm[kernels.P_MIN_SPEED] = c.min_speed_for_beta_mps
        self._prm = prm
        self._work = np.zeros(80, np.uint8)
        self._out = np.zeros(kernels.N_OUT)
        self._last: InsState | None = None
        self._seq = 0
        self._gps_minutes: int | None = None
        self._quality: tuple[int, int, int] | None = None  # (satellites, position mode, velocity mode)
        self._quality_t_ns = 0
        self._accepted_modes = frozenset(POSITION_MODES[m] for m in self.cfg.accepted_position_modes)
        self._prev_time_ms: int | None = None
        self._prev_time_rx_ns: int | None = None
        self._time_jump = False  # the current batch A's packet time jumped (see _update_time)
        self.gps_time_s: float | None = None  # seconds since the GPS epoch, once channel 0 was seen
        self._wheel: float = 0.0
        self._wheel_t_ns: int | None = None

    # --- inputs ---------------------------------------------------------------------------

    def on_ncom(self, packet_bytes: bytes | bytearray | memoryview, t_rx_ns: int) -> InsState | None:
        """One UDP payload received at t_rx_ns: the state it gives, or None (counted why).

        The usual packet (72 bytes, all checksums valid, every field finite, batch B plausible)
        takes one numba kernel (kernels.ncom_state: the decode, the checks and `_publish`'s math);
        anything else, and any other type than bytes, `_on_ncom_py`, the reference (the same
        decisions, counters and floats: tests/test_ncom_kernels.py)."""
        if type(packet_bytes) is not bytes or type(t_rx_ns) is not int:
            return self._on_ncom_py(packet_bytes, t_rx_ns)
        dt_ns = t_rx_ns - self._p_t_ns
        if not self._have_p or dt_ns > POSITION_JUMP_WINDOW_NS:
            dt_ns = -1  # no position-jump check (see _position_jump)
        elif dt_ns < 0:
            dt_ns = 0
        out = self._out
        ok, time_ms, nav, channel, jump = kernels.ncom_state(packet_bytes, self._work, self._prm, self._p_ref, dt_ns,
                                                             out)
        if not ok:
            return self._on_ncom_py(packet_bytes, t_rx_ns)
        # from here what _on_ncom_py does with a complete, finite, plausible packet
        ds = self.decoder.stats
        ds.received += 1
        ds.complete += 1
        if not self._nav_usable(nav):
            return None
        timed = nav >= NAV_INITIALISING
        minute_from_channel0 = self._read_status(channel, packet_bytes[I_STATUS:I_STATUS + 8], timed, t_rx_ns)
        if nav == NAV_STATUS_ONLY:
            return None
        if jump:
            self.stats.position_jumps += 1
            return None
        if timed:
            self._update_time(time_ms, minute_from_channel0, t_rx_ns)
        x, y, psi, vx, vy, rate_z, ax, ay, speed, beta = out.tolist()[:kernels.O_REF]
        # accepted: this packet's out (its lat, lon, vel_n, vel_e) is the next reference (_accept)
        self._have_p, self._p_t_ns = True, t_rx_ns
        self._p_ref, self._out = out, self._p_ref
        return self._publish(t_rx_ns, nav, x, y, psi, vx, vy, rate_z, ax, ay, speed, beta)

    def _accept(self, t_rx_ns: int, lat: float, lon: float, vel_n: float, vel_e: float) -> None:
        """The packet received at t_rx_ns is taken (the reference of staleness and of the next
        position-jump check)."""
        self._have_p, self._p_t_ns = True, t_rx_ns
        ref, k = self._p_ref, kernels.O_REF
        ref[k], ref[k + 1], ref[k + 2], ref[k + 3] = lat, lon, vel_n, vel_e

    def _on_ncom_py(self, packet_bytes: bytes | bytearray | memoryview, t_rx_ns: int) -> InsState | None:
        """`on_ncom` in Python: any packet, any buffer type (the reference of the kernel's path)."""
        p = self.decoder.decode(packet_bytes)
        if p is None:
            return None
        if not self._nav_usable(p.nav_status):
            return None
        st = self.stats
        # GPS time only from status 2 (initialising) up, as OxTS's decoder: before, the INS's clock
        # is not yet GPS time
        timed = p.nav_status >= NAV_INITIALISING
        minute_from_channel0 = False
        if p.valid_s:
            minute_from_channel0 = self._read_status(p.channel, p.status, timed, t_rx_ns)
        elif p.valid_b:
            st.partial_no_status += 1  # checksum 3 failed: the status channel is not read
        else:
            st.partial_a_only += 1  # checksum 2 failed: batch A only, no state from this packet
        if p.nav_status == NAV_STATUS_ONLY:
            return None  # only the status channel carries data
        if not p.valid_b:
            # batch A alone (checksum 2 failed): nothing from it, not even its time. One garbage
            # datagram in 256 passes checksum 1: were its time taken, the next true packet would
            # read as a time jump (an invalid state, the controller's abort)
            return None
        a_ok = _finite(p.acc_x_mps2, p.acc_y_mps2, p.acc_z_mps2, p.rate_x_radps, p.rate_y_radps, p.rate_z_radps)
        if not a_ok:
            st.nonfinite_batches += 1
            return None  # this packet's accelerations / rates are INS-invalid: no full solution
        if not _finite(p.lat_rad, p.lon_rad, p.alt_m, p.vel_n_mps, p.vel_e_mps, p.vel_d_mps,
                       p.heading_rad, p.pitch_rad, p.roll_rad):
            st.nonfinite_batches += 1
            return None
        if not (abs(p.lat_rad) <= _HALF_PI and abs(p.lon_rad) <= math.pi and _ALT_MIN_M <= p.alt_m <= _ALT_MAX_M):
            st.implausible_batches += 1
            return None
        if self._position_jump(p, t_rx_ns):
            st.position_jumps += 1
            return None
        if timed:
            self._update_time(p.time_ms, minute_from_channel0, t_rx_ns)
        self._accept(t_rx_ns, p.lat_rad, p.lon_rad, p.vel_n_mps, p.vel_e_mps)
        return self._publish(t_rx_ns, p.nav_status, *self._level_state(p))

    def _nav_usable(self, nav: int) -> bool:
        """False (and counted) for a trigger packet and for a packet of another layout (both paths)."""
        if NAV_TRIGGER_INIT <= nav <= NAV_TRIGGER_LOCKED:
            self.stats.trigger_ignored += 1
            return False
        if nav > NAV_EXPIRED and nav != NAV_STATUS_ONLY:
            # e.g. 11 ("internal"): the bytes after the status byte follow another layout; its
            # "batch B" must never stand in for a position (a locked packet failing checksum 2
            # next would publish it)
            self.stats.layout_ignored += 1
            return False
        return True

    def _read_status(self, channel: int, status: bytes, timed: bool, t_rx_ns: int) -> bool:
        """A valid status channel (both paths): channel 0 gives the GPS minutes (`timed`: from nav
        status 2 up) and the fix quality. Returns whether this packet carried the minute."""
        if channel != 0:
            return False
        if timed:
            self._gps_minutes = gps_minutes_from_channel0(status)
        self._quality, self._quality_t_ns = channel0_quality(status), t_rx_ns
        return timed

    def _position_jump(self, p: NcomPacket, t_rx_ns: int) -> bool:
        """A position farther from the last accepted one than the car can have moved (POSITION_JUMP_M
        plus twice the speed times the time between them), within POSITION_JUMP_WINDOW_NS of it:
        not this car's INS (a garbage batch B that passed checksum 2: one in 65536). After that
        window any position is taken again (the state went stale meanwhile: the controller aborted)."""
        if not self._have_p or t_rx_ns - self._p_t_ns > POSITION_JUMP_WINDOW_NS:
            return False
        b_lat, b_lon, b_vn, b_ve = self._p_ref.tolist()[kernels.O_REF:kernels.O_REF + 4]
        # local metres from the two latitudes / longitudes (small differences: a flat earth suffices)
        dn = (p.lat_rad - b_lat) * _EARTH_R_M
        de = (p.lon_rad - b_lon) * _EARTH_R_M * math.cos(b_lat)
        v = math.sqrt(b_vn * b_vn + b_ve * b_ve)
        dt = max(t_rx_ns - self._p_t_ns, 0) * 1e-9
        return math.hypot(dn, de) > POSITION_JUMP_M + 2.0 * v * dt

    def on_feedback(self, fb: VehicleFeedback) -> None:
        self.stats.feedback_received += 1
        w = fb.wheel_speed_rear_radps
        if fb.valid and math.isfinite(w):
            self._wheel, self._wheel_t_ns = w, fb.t_ns

    def tick(self, t_ns: int) -> InsState | None:
        """Timer: re-publish the last state as invalid once no fresh packet arrived in time."""
        if self._last is None or not self._stale(t_ns):
            return None
        self.stats.stale_published += 1
        self._seq += 1
        self._last = msgspec.structs.replace(
            self._last, t_ns=t_ns, valid=False, age_s=self._age_s(t_ns), seq=self._seq, **self._wheel_join(t_ns))
        return self._last

    # --- outputs --------------------------------------------------------------------------

    @property
    def last(self) -> InsState | None:
        return self._last

    def fused(self, t_ns: int) -> FusedState | None:
        if self._last is None:
            return None
        if self._wheel_t_ns is None:
            return FusedState(ins=self._last)
        age_ns = t_ns - self._wheel_t_ns
        return FusedState(ins=self._last, wheel_speed_rear_radps=self._wheel,
                          wheel_speed_valid=0 <= age_ns <= self.cfg.feedback_stale_after_ns,
                          wheel_speed_age_s=age_ns * 1e-9)

    # --- internals ------------------------------------------------------------------------

    def _update_time(self, time_ms: int, minute_from_channel0: bool = False, t_rx_ns: int | None = None) -> None:
        prev = self._prev_time_ms
        if prev is not None and (time_ms - prev) % 60000 != 10:
            self.stats.time_gaps += 1
        # a packet-time jump: the INS's time moved (either way, mod the minute) by more than
        # TIME_JUMP_MS beyond what the arrival times moved. Arrival jitter, a lost or a late packet
        # stay far below it; a reset INS clock, a replayed or a forged packet do not. The state of
        # that packet is published invalid (the controller aborts on it); the next consistent
        # packet is valid again
        self._time_jump = False
        if prev is not None and t_rx_ns is not None and self._prev_time_rx_ns is not None:
            moved = (time_ms - prev) % 60000
            moved = moved - 60000 if moved > 30000 else moved
            if abs(moved - (t_rx_ns - self._prev_time_rx_ns) * 1e-6) > TIME_JUMP_MS:
                self._time_jump = True
                self.stats.time_jumps += 1
        if t_rx_ns is not None:
            self._prev_time_rx_ns = t_rx_ns
        if self._gps_minutes is not None and prev is not None and prev - time_ms > 30000 and not minute_from_channel0:
            # the millisecond field wrapped into the next minute (it went back by more than half a
            # minute: a late or repeated packet, a few ms back, is not a new minute); a channel-0
            # packet that opens the minute already carries the new one (counted twice before: +60 s)
            self._gps_minutes += 1
        self._prev_time_ms = time_ms
        if self._gps_minutes is not None:
            self.gps_time_s = self._gps_minutes * 60.0 + time_ms * 1e-3

    def _wheel_tuple(self, t_ns: int) -> tuple[float, bool, float]:
        if self._wheel_t_ns is None:
            return 0.0, False, 0.0
        age_ns = t_ns - self._wheel_t_ns
        return self._wheel, 0 <= age_ns <= self.cfg.feedback_stale_after_ns, age_ns * 1e-9

    def _wheel_join(self, t_ns: int) -> dict:
        w, ok, age = self._wheel_tuple(t_ns)
        return {"wheel_speed_rear_radps": w, "wheel_speed_valid": ok, "wheel_speed_age_s": age}

    def _age_s(self, t_ns: int) -> float:
        return max(t_ns - self._p_t_ns, 0) * 1e-9

    def _stale(self, t_ns: int) -> bool:
        return t_ns - self._p_t_ns > self.cfg.stale_after_ns

    def _level_state(self, p: NcomPacket) -> tuple[float, float, float, float, float, float, float, float, float,
                                                    float]:
        """The state of one packet (batches A and B from it): x, y, psi, vx, vy, yaw rate, ax, ay, V,
        beta, in the track frame and ISO axes at the CG (the Python reference of kernels.ncom_state)."""
        a = b = p
        # specific force and inertial rates -> level-frame kinematics, with this packet's attitude
        psi, _pitch, _roll, ax, ay, _az, _wx, _wy, rate_z = frames.oxts_to_level_fields(
            b.heading_rad, b.pitch_rad, b.roll_rad, a.acc_x_mps2, a.acc_y_mps2, a.acc_z_mps2,
            a.rate_x_radps, a.rate_y_radps, a.rate_z_radps, b.lat_rad, b.alt_m, b.vel_n_mps, b.vel_e_mps, b.vel_d_mps)
        x, y, _z = self._plane.to_enu(b.lat_rad, b.lon_rad, b.alt_m)  # frames.geodetic_to_track
        ve, vn, _vu = frames.ned_to_enu(b.vel_n_mps, b.vel_e_mps, b.vel_d_mps)
        vx, vy = frames.enu_to_body(ve, vn, psi)
        cfg = self.cfg
        if cfg.lever_arm_x_m or cfg.lever_arm_y_m:
            x, y, vx, vy, ax, ay = frames.ins_to_cg(x, y, psi, vx, vy, rate_z, ax, ay,
                                                    cfg.lever_arm_x_m, cfg.lever_arm_y_m)
        speed, beta = frames.speed_and_sideslip(vx, vy, cfg.min_speed_for_beta_mps)
        return x, y, psi, vx, vy, rate_z, ax, ay, speed, beta

    def _publish(self, t_ns: int, nav: int, x: float, y: float, psi: float, vx: float, vy: float, rate_z: float,
                 ax: float, ay: float, speed: float, beta: float) -> InsState:
        cfg = self.cfg
        q = self._quality if self._quality is not None and t_ns - self._quality_t_ns <= cfg.quality_stale_after_ns \
            else None
        quality_ok = q is not None and q[1] in self._accepted_modes and q[0] >= cfg.min_satellites
        valid = nav == NAV_LOCKED and not self._stale(t_ns) and not self._time_jump
        if valid and not quality_ok:
            self.stats.rejected_quality += 1
        w, w_ok, w_age = self._wheel_tuple(t_ns)
        self._seq += 1
        self.stats.published += 1
        self._last = InsState(
            t_ns=t_ns,
            x_m=x,
            y_m=y,
            psi_rad=psi,
            vx_mps=vx,
            vy_mps=vy,
            yaw_rate_radps=rate_z,
            ax_mps2=ax,
            ay_mps2=ay,
            speed_mps=speed,
            beta_rad=beta,
            nav_status=nav,
            valid=valid and quality_ok,
            position_mode=-1 if q is None else q[1],
            satellites=-1 if q is None else q[0],
            age_s=self._age_s(t_ns),
            seq=self._seq,
            wheel_speed_rear_radps=w, wheel_speed_valid=w_ok, wheel_speed_age_s=w_age,
        )
        return self._last


_HALF_PI = 0.5 * math.pi
_ALT_MIN_M = -11_000.0  # below the deepest point of the earth's surface
_ALT_MAX_M = 50_000.0


def _finite(*values: float) -> bool:
    # NaN and inf propagate through a sum (inf - inf is NaN); the fields are far below overflow
    return math.isfinite(sum(values))
