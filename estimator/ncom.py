"""OxTS NCOM structure-A packets: encode and decode (pure, no I/O).

Layout (72 bytes, little-endian; byte indices as in OxTS's NCOM description and
its reference decoder `NComRxC`):

====  =========  ==========================================================
byte  type       field
====  =========  ==========================================================
0     u8         sync 0xE7
1-2   u16        time: milliseconds into the current GPS minute (0..59999)
3-11  3 x i24    acceleration x, y, z (OxTS body axes), 1e-4 m/s^2
12-20 3 x i24    angular rate x, y, z (OxTS body axes), 1e-5 rad/s
21    u8         navigation status (4 = locked)
22    u8         checksum 1 = sum(bytes 1..21) mod 256         -> batch A
23-30 f64        latitude [rad]
31-38 f64        longitude [rad]
39-42 f32        altitude [m]
43-51 3 x i24    velocity north, east, down, 1e-4 m/s
52-60 3 x i24    heading, pitch, roll, 1e-6 rad
61    u8         checksum 2 = sum(bytes 1..60) mod 256         -> batch B
62    u8         status channel number
63-70 8 x u8     status channel data (channel 0: u32 GPS minutes, ...)
71    u8         checksum 3 = sum(bytes 1..70) mod 256         -> batch S
====  =========  ==========================================================

Each checksum covers every byte from byte 1 up to the byte before it, so it
includes the earlier checksums (OxTS's decoder checks checksum 3 over bytes
1..70 exactly like this). A 24-bit field of 0x800000 (-8388608) is OxTS's
"invalid" marker: it decodes to NaN here and NaN encodes to it.

What batch A holds (OxTS's definition; OxTS's decoder NComRxC.c, UpdateNav and
Iso8855OutputsCompute, reads it so): the IMU's SPECIFIC FORCE, gravity included (a unit at
rest and level reads z = -g, about -9.81 m/s^2, in these z-down axes), and its INERTIAL angular
rate (the earth's rotation included), in OxTS body axes. The car's kinematic acceleration comes
from them only with the attitude of batch B: `frames.oxts_to_level` (a = R(pitch, roll) f + g -
Coriolis, as the decoder's ISO outputs). This module only decodes the fields as sent.

Checksums. Batch A is trusted when checksum 1 matches, batch B when checksums 1 and 2 match,
batch S when all three match. A packet whose checksum 1 fails carries nothing trusted and is
rejected with `NcomError("checksum1")`; a later checksum failure yields the packet with
`valid_b` / `valid_s` False (or raises in `strict` mode).

OxTS's decoder as the reference (NComRxC.c, PktStatus / NComNewChars): it checks checksum 3
only, over bytes 1..70 (so over batches A, B and S and the bytes of checksums 1 and 2), and
a packet whose checksum 3 fails is not a packet at all: the parser moves on one byte looking
for the next sync. Checksums 1 and 2 are never checked there (the header names their byte
ranges, nothing uses them); so a packet with only checksum 1, or 1 and 2, valid updates
nothing, not even time or accelerations, and checksum 3's validity does not depend on checksum
2's (an error in batch B breaks both, as checksum 3 sums the same bytes). The NCOM
description adds checksums 1 and 2 so a receiver can use batch A, or A and B, early.

Our decision (estimator/core.py applies it, EstimatorStats counts it):
- checksum 1 fails: nothing used (counted `checksum1`).
- only checksum 1 valid (batch A only): nothing is taken from it, as in OxTS's decoder: not
  its accelerations, not even its time (one garbage datagram in 256 passes checksum 1; were its
  time taken, the next true packet would read as a time jump: an invalid state, the
  controller's abort), and no state is published. Counted `partial_a_only`; the staleness timer
  turns a run of them into an invalid state after `stale_after_ns`.
- checksums 1 and 2 valid, 3 not: batches A and B are as trustworthy as in a complete packet
  (checksum 2 covers every byte of both), so the state is published from them; the status
  channel is not read (no GPS minute, no solution quality from it). Counted
  `partial_no_status`. (OxTS's decoder drops such a packet whole; we keep the navigation
  solution checksum 2 protects.)
- the status channel is only ever read from a packet whose three checksums are all valid
  (stricter than OxTS's decoder, which would take it from a packet whose checksum 3 passes even
  with a wrong checksum 1 or 2).

Navigation status values (OxTS): 0 nothing, 1 raw IMU, 2 initialising,
3 locking, 4 locked, 5 unlocked, 6 expired, 10 status only, 11 internal,
20/21/22 trigger packets (init/locking/locked), whose time comes from the
status channel. Only 4 is a valid real-time navigation solution.
"""

from __future__ import annotations

import math
import struct

import msgspec

NCOM_LENGTH = 72
NCOM_SYNC = 0xE7

ACC_LSB_MPS2 = 1e-4
RATE_LSB_RADPS = 1e-5
VEL_LSB_MPS = 1e-4
ANGLE_LSB_RAD = 1e-6

NAV_NOTHING = 0
NAV_RAW_IMU = 1
NAV_INITIALISING = 2
NAV_LOCKING = 3
NAV_LOCKED = 4
NAV_UNLOCKED = 5
NAV_EXPIRED = 6
NAV_STATUS_ONLY = 10
NAV_TRIGGER_INIT = 20
NAV_TRIGGER_LOCKING = 21
NAV_TRIGGER_LOCKED = 22

# position / velocity modes of status channel 0 (OxTS's published NCOM description)
POSITION_MODES = {"none": 0, "search": 1, "doppler": 2, "sps": 3, "differential": 4, "rtk_float": 5,
                  "rtk_integer": 6}

# byte offsets
I_SYNC = 0
I_TIME = 1
I_ACC = 3  # x, y, z: 3, 6, 9
I_RATE = 12  # x, y, z: 12, 15, 18
I_NAV = 21
I_CHK1 = 22
I_LAT = 23
I_LON = 31
I_ALT = 39
I_VEL = 43  # n, e, d: 43, 46, 49
I_ANG = 52  # heading, pitch, roll: 52, 55, 58
I_CHK2 = 61
I_CHAN = 62
I_STATUS = 63
I_CHK3 = 71

INT24_MAX = 0x7FFFFF
INT24_INVALID = -0x800000
_INVALID24 = b"\x00\x00\x80"

_H = struct.Struct("<H")
_SYNC = bytes((NCOM_SYNC,))
_LLA = struct.Struct("<ddf")  # lat, lon, alt at byte 23
_CH0 = struct.Struct("<IBBBB")  # status channel 0: GPS minutes, sats, pos/vel/att modes


class NcomError(ValueError):
    """A byte string that is not (a trusted part of) an NCOM packet; `reason` names why."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


class NcomPacket(msgspec.Struct, frozen=True, kw_only=True):
    """One NCOM packet in OxTS units and axes (x fwd, y right, z down; heading CW from north).

    Fields of a batch that is not valid are NaN (and `channel` is -1 / `status`
    empty); a single 24-bit field marked invalid by the INS is NaN too.
    """

    time_ms: int = 0
    acc_x_mps2: float = 0.0
    acc_y_mps2: float = 0.0
    acc_z_mps2: float = 0.0
    rate_x_radps: float = 0.0
    rate_y_radps: float = 0.0
    rate_z_radps: float = 0.0
    nav_status: int = NAV_LOCKED
    lat_rad: float = 0.0
    lon_rad: float = 0.0
    alt_m: float = 0.0
    vel_n_mps: float = 0.0
    vel_e_mps: float = 0.0
    vel_d_mps: float = 0.0
    heading_rad: float = 0.0
    pitch_rad: float = 0.0
    roll_rad: float = 0.0
    channel: int = 0
    status: bytes = bytes(8)
    valid_a: bool = True
    valid_b: bool = True
    valid_s: bool = True


def checksum(buf: bytes | bytearray | memoryview, end: int) -> int:
    """8-bit sum of bytes 1 .. end-1 (the checksum stored at byte `end`)."""
    return sum(buf[1:end]) & 0xFF


# --- 24-bit helpers ------------------------------------------------------------------


def _put24(buf: bytearray, off: int, value: float, lsb: float, name: str) -> None:
    if math.isnan(value):
        buf[off : off + 3] = _INVALID24
        return
    raw = round(value / lsb)
    if not -INT24_MAX <= raw <= INT24_MAX:
        raise ValueError(f"NCOM {name}={value!r} outside the int24 range of LSB {lsb}")
    buf[off : off + 3] = raw.to_bytes(3, "little", signed=True)


_I32 = struct.Struct("<i")


def _get24(buf: bytes | bytearray | memoryview, off: int, lsb: float) -> float:
    # the signed 32-bit word that ends with the field, shifted down one byte: the field's int24
    # with its sign (every int24 field here has a byte before it)
    raw = _I32.unpack_from(buf, off - 1)[0] >> 8
    return math.nan if raw == INT24_INVALID else raw * lsb


# --- status channel 0 ----------------------------------------------------------------


def status_channel0(gps_minutes: int, num_sats: int = 12, pos_mode: int = 0, vel_mode: int = 0,
                    att_mode: int = 0) -> bytes:
    """The 8 data bytes of status channel 0 (GPS minutes since the GPS epoch, sats, modes)."""
    return _CH0.pack(gps_minutes & 0xFFFFFFFF, num_sats, pos_mode, vel_mode, att_mode)


def gps_minutes_from_channel0(status: bytes) -> int:
    """GPS minutes since 1980-01-06 from status channel 0's data bytes."""
    return _CH0.unpack_from(status, 0)[0]


# --- encode / decode -----------------------------------------------------------------


def encode_ncom(p: NcomPacket) -> bytes:
    """Encode `p` into 72 bytes, quantising to the NCOM LSBs and computing all checksums.

    Raises ValueError for a value that does not fit its field (that is a bug in
    the producer, not a wire fault).
    """
    if len(p.status) != 8:
        raise ValueError("NCOM status channel data must be 8 bytes")
    return encode_ncom_fields(p.time_ms, p.acc_x_mps2, p.acc_y_mps2, p.acc_z_mps2, p.rate_x_radps, p.rate_y_radps,
                              p.rate_z_radps, p.nav_status, p.lat_rad, p.lon_rad, p.alt_m, p.vel_n_mps, p.vel_e_mps,
                              p.vel_d_mps, p.heading_rad, p.pitch_rad, p.roll_rad, p.channel, p.status)


_FIELDS24 = (("acc_x", ACC_LSB_MPS2), ("acc_y", ACC_LSB_MPS2), ("acc_z", ACC_LSB_MPS2),
             ("rate_x", RATE_LSB_RADPS), ("rate_y", RATE_LSB_RADPS), ("rate_z", RATE_LSB_RADPS),
             ("vel_n", VEL_LSB_MPS), ("vel_e", VEL_LSB_MPS), ("vel_d", VEL_LSB_MPS),
             ("heading", ANGLE_LSB_RAD), ("pitch", ANGLE_LSB_RAD), ("roll", ANGLE_LSB_RAD))


def _i24(value: float, lsb: float, k: int) -> bytes:
    if value != value:  # NaN: OxTS's "invalid" marker
        return _INVALID24
    raw = round(value / lsb)
    if not -INT24_MAX <= raw <= INT24_MAX:
        raise ValueError(f"NCOM {_FIELDS24[k][0]}={value!r} outside the int24 range of LSB {lsb}")
    return raw.to_bytes(3, "little", signed=True)


def encode_ncom_fields(time_ms: int, acc_x: float, acc_y: float, acc_z: float, rate_x: float, rate_y: float,
                       rate_z: float, nav_status: int, lat_rad: float, lon_rad: float, alt_m: float, vel_n: float,
                       vel_e: float, vel_d: float, heading: float, pitch: float, roll: float, channel: int,
                       status: bytes) -> bytes:
    """`encode_ncom` without the NcomPacket (the emulator's per-packet path): the same bytes."""
    if not 0 <= time_ms <= 0xFFFF:
        raise ValueError(f"NCOM time_ms={time_ms} outside uint16")
    if not 0 <= nav_status <= 0xFF or not 0 <= channel <= 0xFF:
        raise ValueError("NCOM nav_status / channel outside uint8")
    # the usual packet (every field finite, none INS-invalid, every value in range): each batch's int24 fields
    # packed into one little-endian word (two's complement, as int.to_bytes(signed=True)); anything
    # else takes the field-by-field path below, which also raises the errors
    if type(time_ms) is int and type(nav_status) is int and math.isfinite(
            acc_x + acc_y + acc_z + rate_x + rate_y + rate_z + vel_n + vel_e + vel_d + heading + pitch + roll):
        a, w, v, g = ACC_LSB_MPS2, RATE_LSB_RADPS, VEL_LSB_MPS, ANGLE_LSB_RAD
        try:
            raw = (round(acc_x / a), round(acc_y / a), round(acc_z / a), round(rate_x / w), round(rate_y / w),
                   round(rate_z / w), round(vel_n / v), round(vel_e / v), round(vel_d / v), round(heading / g),
                   round(pitch / g), round(roll / g))
        except OverflowError:  # a quotient beyond the floats: the field-by-field path says which
            raw = (INT24_MAX + 1,)
        if -INT24_MAX <= min(raw) and max(raw) <= INT24_MAX:
            m = 0xFFFFFF
            r0, r1, r2, r3, r4, r5, r6, r7, r8, r9, r10, r11 = raw
            batch_a = (time_ms | (r0 & m) << 16 | (r1 & m) << 40 | (r2 & m) << 64 | (r3 & m) << 88
                       | (r4 & m) << 112 | (r5 & m) << 136 | nav_status << 160).to_bytes(21, "little")
            c1 = sum(batch_a) & 0xFF
            batch_b = _LLA.pack(lat_rad, lon_rad, alt_m) + (
                (r6 & m) | (r7 & m) << 24 | (r8 & m) << 48 | (r9 & m) << 72 | (r10 & m) << 96
                | (r11 & m) << 120).to_bytes(18, "little")
            c2 = (2 * c1 + sum(batch_b)) & 0xFF
            batch_s = bytes((channel,)) + status
            c3 = (2 * c2 + sum(batch_s)) & 0xFF
            return b"".join((_SYNC, batch_a, bytes((c1,)), batch_b, bytes((c2,)), batch_s, bytes((c3,))))
    return _encode_fields_one_by_one(time_ms, acc_x, acc_y, acc_z, rate_x, rate_y, rate_z, nav_status, lat_rad,
                                     lon_rad, alt_m, vel_n, vel_e, vel_d, heading, pitch, roll, channel, status)


def _encode_fields_one_by_one(time_ms: int, acc_x: float, acc_y: float, acc_z: float, rate_x: float, rate_y: float,
                              rate_z: float, nav_status: int, lat_rad: float, lon_rad: float, alt_m: float,
                              vel_n: float, vel_e: float, vel_d: float, heading: float, pitch: float, roll: float,
                              channel: int, status: bytes) -> bytes:
    """`encode_ncom_fields`' general path: field by field, NaN as the invalid marker, errors."""
    a = ACC_LSB_MPS2
    w = RATE_LSB_RADPS
    batch_a = b"".join((_H.pack(time_ms), _i24(acc_x, a, 0), _i24(acc_y, a, 1), _i24(acc_z, a, 2),
                        _i24(rate_x, w, 3), _i24(rate_y, w, 4), _i24(rate_z, w, 5), bytes((nav_status,))))
    c1 = sum(batch_a) & 0xFF
    v = VEL_LSB_MPS
    g = ANGLE_LSB_RAD
    batch_b = b"".join((_LLA.pack(lat_rad, lon_rad, alt_m), _i24(vel_n, v, 6), _i24(vel_e, v, 7),
                        _i24(vel_d, v, 8), _i24(heading, g, 9), _i24(pitch, g, 10), _i24(roll, g, 11)))
    c2 = (2 * c1 + sum(batch_b)) & 0xFF  # checksum 2 covers bytes 1..60: batch A, checksum 1, batch B
    batch_s = bytes((channel,)) + status
    c3 = (2 * c2 + sum(batch_s)) & 0xFF
    return b"".join((_SYNC, batch_a, bytes((c1,)), batch_b, bytes((c2,)), batch_s, bytes((c3,))))


_NAN = math.nan


def decode_ncom(buf: bytes | bytearray | memoryview, *, strict: bool = False) -> NcomPacket:
    """Decode one 72-byte NCOM packet.

    Raises `NcomError` with reason "length", "sync" or "checksum1" when nothing
    in `buf` can be trusted. A checksum 2 / 3 failure returns the packet with
    `valid_b` / `valid_s` False (batch A / A+B kept); with `strict=True` it raises
    `NcomError("checksum2")` / `NcomError("checksum3")` instead.
    """
    try:
        n = len(buf)
    except TypeError as exc:  # not a buffer at all
        raise NcomError("length", f"not a byte string ({type(buf).__name__})") from exc
    if n != NCOM_LENGTH:
        raise NcomError("length", f"{n} bytes, expected {NCOM_LENGTH}")
    if buf[I_SYNC] != NCOM_SYNC:
        raise NcomError("sync", f"0x{buf[I_SYNC]:02X}")
    if checksum(buf, I_CHK1) != buf[I_CHK1]:
        raise NcomError("checksum1")
    valid_b = checksum(buf, I_CHK2) == buf[I_CHK2]
    valid_s = valid_b and checksum(buf, I_CHK3) == buf[I_CHK3]
    if strict and not valid_b:
        raise NcomError("checksum2")
    if strict and not valid_s:
        raise NcomError("checksum3")

    u = _I32.unpack_from  # _get24, inline: the int32 ending with the field, shifted down a byte
    inv = INT24_INVALID
    if valid_b:
        lat, lon, alt = _LLA.unpack_from(buf, I_LAT)
        v, g = VEL_LSB_MPS, ANGLE_LSB_RAD
        r = u(buf, I_VEL - 1)[0] >> 8
        vn = _NAN if r == inv else r * v
        r = u(buf, I_VEL + 2)[0] >> 8
        ve = _NAN if r == inv else r * v
        r = u(buf, I_VEL + 5)[0] >> 8
        vd = _NAN if r == inv else r * v
        r = u(buf, I_ANG - 1)[0] >> 8
        hdg = _NAN if r == inv else r * g
        r = u(buf, I_ANG + 2)[0] >> 8
        pitch = _NAN if r == inv else r * g
        r = u(buf, I_ANG + 5)[0] >> 8
        roll = _NAN if r == inv else r * g
    else:
        lat = lon = alt = vn = ve = vd = hdg = pitch = roll = _NAN
    if valid_s:
        channel = buf[I_CHAN]
        status = bytes(buf[I_STATUS : I_STATUS + 8])
    else:
        channel, status = -1, b""

    a, w = ACC_LSB_MPS2, RATE_LSB_RADPS
    r = u(buf, I_ACC - 1)[0] >> 8
    ax = _NAN if r == inv else r * a
    r = u(buf, I_ACC + 2)[0] >> 8
    ay = _NAN if r == inv else r * a
    r = u(buf, I_ACC + 5)[0] >> 8
    az = _NAN if r == inv else r * a
    r = u(buf, I_RATE - 1)[0] >> 8
    wx = _NAN if r == inv else r * w
    r = u(buf, I_RATE + 2)[0] >> 8
    wy = _NAN if r == inv else r * w
    r = u(buf, I_RATE + 5)[0] >> 8
    wz = _NAN if r == inv else r * w
    return NcomPacket(
        time_ms=_H.unpack_from(buf, I_TIME)[0],
        acc_x_mps2=ax,
        acc_y_mps2=ay,
        acc_z_mps2=az,
        rate_x_radps=wx,
        rate_y_radps=wy,
        rate_z_radps=wz,
        nav_status=buf[I_NAV],
        lat_rad=lat,
        lon_rad=lon,
        alt_m=alt,
        vel_n_mps=vn,
        vel_e_mps=ve,
        vel_d_mps=vd,
        heading_rad=hdg,
        pitch_rad=pitch,
        roll_rad=roll,
        channel=channel,
        status=status,
        valid_a=True,
        valid_b=valid_b,
        valid_s=valid_s,
    )


class NcomStats:
    """Counters of a stream of NCOM byte strings (for `health/estimator`)."""

    REASONS = ("length", "sync", "checksum1", "checksum2", "checksum3")

    def __init__(self) -> None:
        self.received = 0
        self.complete = 0  # all three batches valid
        self.partial = 0  # batch A (and maybe B) kept, a later checksum failed
        self.rejected = 0  # nothing trusted
        self.errors: dict[str, int] = dict.fromkeys(self.REASONS, 0)

    def as_dict(self) -> dict[str, int]:
        return {"received": self.received, "complete": self.complete, "partial": self.partial,
                "rejected": self.rejected, **{f"err_{k}": v for k, v in self.errors.items()}}


class NcomDecoder:
    """`decode_ncom` that never raises: bad input is counted in `stats` and yields None."""

    def __init__(self) -> None:
        self.stats = NcomStats()

    def decode(self, buf: bytes | bytearray | memoryview) -> NcomPacket | None:
        s = self.stats
        s.received += 1
        try:
            p = decode_ncom(buf)
        except NcomError as exc:
            s.rejected += 1
            s.errors[exc.reason] += 1
            return None
        if p.valid_s:
            s.complete += 1
        else:
            s.partial += 1
            s.errors["checksum2" if not p.valid_b else "checksum3"] += 1
        return p


def channel0_quality(status: bytes) -> tuple[int, int, int]:
    """(satellites, position mode, velocity mode) from status channel 0's data bytes (bytes 4, 5,
    6). A byte with bit 7 set is OxTS's "not valid" for that field: -1 (not known) here."""
    _minutes, sats, pos_mode, vel_mode, _att = _CH0.unpack(bytes(status))
    return (-1 if sats & 0x80 else sats, -1 if pos_mode & 0x80 else pos_mode,
            -1 if vel_mode & 0x80 else vel_mode)

