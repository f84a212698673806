"""The simulated ECU's feedback cycle in one numba call: signals from the plant, DBC frames out.

`SimCar.feedback_frames` ran, per control period, five dictionaries of signal values
(`car.feedback_signals`) through five `FrameSender.encode` calls (~18 us of Python). Here one
kernel computes the same signal values from the plant state and the sensors' feedback sample,
clipped to the DBC ranges exactly as `feedback_signals` does, and packs the five frames with the
layouts of gateway/codec.py (the same shifts, masks, scales, ranges, cantools' rounding and the
E2E CRC and alive counter): byte-identical to `Codec.encode_frame` (a property test compares both
over random plant states; another runs whole drives both ways).

A frame whose values fail a check (NaN, out of range) is encoded again by the codec's general path,
which raises the FrameError the car counts, exactly as before (its alive counter does not
advance); a choice signal outside its range takes that path too.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from driftgate.bus import messages as m
from driftgate.gateway.codec import COUNTER_MODULUS, Codec, FrameError, _J1850
from driftgate.vehicle import two_track as tt

# the five feedback frames, VEHICLE_STATUS last (it closes the ECU's cycle), and each one's payload
# signals in the order the kernel computes them
FEEDBACK_SIGNALS = (
    ("STEER_FB", ("SteerAngle", "SteerRate", "SteerTorqueDriver")),
    ("ENGINE_FB", ("EngineTorque", "EngineSpeed", "Gear")),
    ("WHEEL_SPEEDS", ("WheelSpeedFL", "WheelSpeedFR", "WheelSpeedRL", "WheelSpeedRR")),
    ("BRAKE_FB", ("BrakeTorque", "BrakePressure", "DriverBraking")),
    ("VEHICLE_STATUS", ("DriftMode", "DriverOverride", "EscState", "CommandsAccepted", "CmdSeqEcho")),
)
ACT_CODES = {"none": 0, "override": 1, "brake": 2, "steer": 3}  # the safety driver (car.DRIVER_EVENTS)
_MAX_SIGNALS = 5
_KIND = {"identity": 0, "linear": 1, "linear_int": 2}
# int columns of a signal row, float columns
_SHIFT, _MASK, _RAW_LO, _RAW_HI, _KIND_COL = range(5)
_SCALE, _OFFSET, _LO, _HI = range(4)
# frame columns
_LEN, _CRC_BYTE, _COUNTER_SHIFT, _CRC_START, _NSIG = range(5)


@njit(cache=True, inline="always")
def _clip(v, lo, hi):
    """min(max(v, lo), hi) with Python's semantics (a NaN passes through)."""
    v = lo if lo > v else v
    return hi if hi < v else v


@njit(cache=True)
def _signal_values(vals, x, steer, tau, brake, w_rear, w_fl, w_fr, gear_ratio, mode, cmd_seq, act, drv_torque):
    """`car.feedback_signals` into rows of vals, in FEEDBACK_SIGNALS' order."""
    ws = 204.75
    w_rear = _clip(w_rear, -ws, ws)
    driver = mode == m.MODE_OFF
    brake = _clip(brake, 0.0, 6553.5)
    vals[0, 0] = _clip(steer, -3.2768, 3.2767)
    vals[0, 1] = _clip(x[tt.S_DELTA_DOT], -32.768, 32.767)
    vals[0, 2] = _clip(drv_torque, -327.68, 327.67) if act == 3 else 0.0
    vals[1, 0] = _clip(tau, -3276.8, 3276.7)
    vals[1, 1] = _clip(gear_ratio * x[tt.S_W_R], 0.0, 1310.7)
    vals[1, 2] = 2.0
    vals[2, 0] = _clip(w_fl, -ws, ws)
    vals[2, 1] = _clip(w_fr, -ws, ws)
    vals[2, 2] = w_rear
    vals[2, 3] = w_rear
    p = brake * 2000.0  # assumed 2 kPa/Nm
    vals[3, 0] = brake
    vals[3, 1] = 6553500.0 if 6553500.0 < p else p
    vals[3, 2] = 1.0 if act == 2 else 0.0
    vals[4, 0] = mode
    vals[4, 1] = 1.0 if act == 1 else 0.0
    vals[4, 2] = 1.0 if driver else 0.0
    vals[4, 3] = 0.0 if driver else 1.0
    vals[4, 4] = cmd_seq % 65536


@njit(cache=True)
def encode_rows(meta, sigi, sigf, crc_table, vals, counters, out, ok):
    """Pack frame i from vals[i] (its signals in the layout rows' order) with alive counter
    counters[i] into out[i]; ok[i] = 1 when every check passed (Codec.encode_frame's straight line:
    finite, within [lo, hi], the raw value within its bits), and only then the counter advances.
    Returns how many frames passed."""
    n_ok = 0
    for i in range(meta.shape[0]):
        ok[i] = 0
        good = True
        word = np.uint64(counters[i]) << np.uint64(meta[i, _COUNTER_SHIFT])
        for k in range(meta[i, _NSIG]):
            v = vals[i, k]
            if not math.isfinite(v) or v < sigf[i, k, _LO] or v > sigf[i, k, _HI]:
                good = False
                break
            kind = sigi[i, k, _KIND_COL]
            if kind == 0:
                r = round(v)
            elif kind == 1:
                r = round((v - sigf[i, k, _OFFSET]) / sigf[i, k, _SCALE])
            else:  # cantools' LinearIntegerConversion: exact when the scale divides
                d = v - sigf[i, k, _OFFSET]
                q, rem = divmod(d, sigf[i, k, _SCALE])
                r = round(q if rem == 0.0 else d / sigf[i, k, _SCALE])
            if r < sigi[i, k, _RAW_LO] or r > sigi[i, k, _RAW_HI]:
                good = False
                break
            word |= np.uint64(r & sigi[i, k, _MASK]) << np.uint64(sigi[i, k, _SHIFT])
        if not good:
            continue
        n = meta[i, _LEN]
        cb = meta[i, _CRC_BYTE]
        for b in range(n):
            out[i, b] = (word >> np.uint64(8 * b)) & np.uint64(0xFF)
        c = meta[i, _CRC_START]
        for b in range(n):
            if b != cb:
                c = crc_table[c ^ out[i, b]]
        out[i, cb] = c ^ 0xFF
        counters[i] = (counters[i] + 1) % COUNTER_MODULUS
        ok[i] = 1
        n_ok += 1
    return n_ok


@njit(cache=True)
def feedback_cycle(meta, sigi, sigf, crc_table, vals, counters, out, ok, x, steer, tau, brake, w_rear, w_fl, w_fr,
                   gear_ratio, mode, cmd_seq, act, drv_torque):
    _signal_values(vals, x, steer, tau, brake, w_rear, w_fl, w_fr, gear_ratio, mode, cmd_seq, act, drv_torque)
    return encode_rows(meta, sigi, sigf, crc_table, vals, counters, out, ok)


class FeedbackEncoder:
    """The ECU's five feedback frames per call, with their alive counters (FrameSender's)."""

    def __init__(self, codec: Codec):
        self.codec = codec
        n = len(FEEDBACK_SIGNALS)
        self.meta = np.zeros((n, 5), dtype=np.int64)
        self.sigi = np.zeros((n, _MAX_SIGNALS, 5), dtype=np.int64)
        self.sigf = np.zeros((n, _MAX_SIGNALS, 4))
        self.names = tuple(name for name, _ in FEEDBACK_SIGNALS)
        self.ids = tuple(codec.frame_id(name) for name in self.names)
        for i, (name, signals) in enumerate(FEEDBACK_SIGNALS):
            lay = codec._layout[name]
            if not lay.fast or set(signals) != lay.payload or lay.length > 8:
                raise ValueError(f"{name}: the DBC's layout is not the one this encoder packs")
            by_name = {s.name: s for s in lay.payload_sigs}
            self.meta[i] = (lay.length, lay.crc_byte, lay.counter_shift, lay.crc_start, len(signals))
            for k, sname in enumerate(signals):
                s = by_name[sname]
                self.sigi[i, k] = (s.shift, s.mask, s.raw_lo, s.raw_hi, _KIND[s.kind])
                self.sigf[i, k] = (s.scale, s.offset, s.lo, s.hi)
        self.crc_table = np.array(_J1850, dtype=np.int64)
        self.vals = np.zeros((n, _MAX_SIGNALS))
        self.counters = np.zeros(n, dtype=np.int64)
        self.out = np.zeros((n, 8), dtype=np.uint8)
        self.ok = np.zeros(n, dtype=np.uint8)
        self._lengths = tuple(int(k) for k in self.meta[:, _LEN])
        self.errors = 0

    def values(self, i: int) -> dict[str, float]:
        """Frame i's signal values of the last call (by name)."""
        return {s: float(self.vals[i, k]) for k, s in enumerate(FEEDBACK_SIGNALS[i][1])}

    def encode(self, x: np.ndarray, fb: tuple[float, ...], gear_ratio: float, ecu_mode: int, cmd_seq: int,
               act: str, driver_steer_torque_nm: float) -> list[tuple[int, bytes]]:
        """The cycle's frames, in order (a frame that cannot be encoded is left out, counted in `errors`)."""
        steer, tau, brake, w_rear, w_fl, w_fr = fb
        n_ok = feedback_cycle(self.meta, self.sigi, self.sigf, self.crc_table, self.vals, self.counters, self.out,
                              self.ok, x, steer, tau, brake, w_rear, w_fl, w_fr, gear_ratio, ecu_mode, cmd_seq,
                              ACT_CODES[act], driver_steer_torque_nm)
        ids = self.ids
        if n_ok == len(ids):
            data = self.out.tobytes()  # the rows, 8 bytes each
            return [(ids[i], data[8 * i: 8 * i + n]) for i, n in enumerate(self._lengths)]
        out = self.out
        frames = []
        for i in range(len(ids)):
            if self.ok[i]:
                frames.append((ids[i], out[i, :self.meta[i, _LEN]].tobytes()))
                continue
            try:  # the general path: the exact encoding, or the FrameError
                data = self.codec.encode_frame(self.names[i], self.values(i), int(self.counters[i]))
            except FrameError:
                self.errors += 1
                continue
            self.counters[i] = (self.counters[i] + 1) % COUNTER_MODULUS
            frames.append((ids[i], data))
        return frames

