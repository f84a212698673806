"""simulator/ecu_frames.py: the ECU's feedback cycle in numba against its Python reference
(car.feedback_signals + FrameSender), byte for byte."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from driftgate.bus import messages as m
from driftgate.gateway.codec import Codec, FrameError, FrameReceiver, FrameSender
from driftgate.simulator.car import DRIVER_EVENTS, EcuEmulation, feedback_signals
from driftgate.simulator.ecu_frames import FEEDBACK_SIGNALS, FeedbackEncoder
from driftgate.vehicle import two_track as tt

CODEC = Codec()
NAMES = [name for name, _ in FEEDBACK_SIGNALS]

wide = st.floats(-1e4, 1e4, allow_nan=False)
anything = st.one_of(wide, st.floats(allow_nan=True, allow_infinity=True))


def reference(sender, x, fb, gear, ecu, act):
    sig = feedback_signals(x, fb, gear, ecu, act)
    frames, errors = [], 0
    for name in NAMES:
        try:
            frames.append(sender.encode(name, sig[name]))
        except FrameError:
            errors += 1
    return frames, errors, sig


@settings(max_examples=300, deadline=None)
@given(cycles=st.lists(st.tuples(st.lists(wide, min_size=6, max_size=6), st.lists(anything, min_size=6, max_size=6),
                                 st.floats(0.5, 20.0), st.sampled_from([m.MODE_OFF, m.MODE_ARMED, m.MODE_ACTIVE,
                                                                       m.MODE_SAFE_STOP]),
                                 st.integers(0, 1 << 20), st.sampled_from(DRIVER_EVENTS), st.floats(-500.0, 500.0),
                                 st.booleans()),
                       min_size=1, max_size=20))
def test_feedback_cycle_is_byte_identical_to_the_python_reference(cycles):
    enc, sender = FeedbackEncoder(CODEC), FrameSender(CODEC)
    errors = 0
    for xs, fbs, gear, mode, cmd_seq, act, torque, garbage in cycles:
        x = np.zeros(tt.N_STATE)
        x[tt.S_DELTA_DOT], x[tt.S_W_R] = xs[0], xs[1] / 10.0
        fb = tuple(fbs) if garbage else tuple(xs)
        ecu = EcuEmulation(CODEC, driver_steer_torque_nm=torque)
        ecu.mode, ecu.cmd_seq = mode, cmd_seq
        want, n_err, sig = reference(sender, x, fb, gear, ecu, act)
        errors += n_err
        got = enc.encode(x, fb, gear, mode, cmd_seq, act, torque)
        assert got == want
        assert enc.errors == errors
        assert enc.counters.tolist() == [sender.counters[n] for n in NAMES]
        w = sig["WHEEL_SPEEDS"]["WheelSpeedRL"]
        assert float(enc.vals[2, 2]) == w or (math.isnan(w) and math.isnan(enc.vals[2, 2]))


def test_frames_decode_to_the_values_and_a_bad_frame_is_left_out():
    enc = FeedbackEncoder(CODEC)
    x = np.zeros(tt.N_STATE)
    x[tt.S_W_R] = 30.0
    frames = enc.encode(x, (0.1, 120.0, 300.0, 30.0, 31.0, 32.0), 3.0, m.MODE_ACTIVE, 70000, "brake", 5.0)
    rx = FrameReceiver(CODEC)
    got = dict(rx.receive(fid, data) for fid, data in frames)
    assert list(got) == NAMES
    assert math.isclose(got["STEER_FB"]["SteerAngle"], 0.1, abs_tol=1e-4)
    assert got["ENGINE_FB"]["EngineSpeed"] == 90.0 and got["ENGINE_FB"]["Gear"] == 2
    assert got["BRAKE_FB"]["DriverBraking"] == 1 and got["BRAKE_FB"]["BrakePressure"] == 600000
    assert got["VEHICLE_STATUS"]["CmdSeqEcho"] == 70000 % 65536 and got["VEHICLE_STATUS"]["CommandsAccepted"] == 1
    # a NaN engine torque: ENGINE_FB cannot be encoded, counted, its counter stays; the others go out
    frames = enc.encode(x, (0.1, math.nan, 300.0, 30.0, 31.0, 32.0), 3.0, m.MODE_ACTIVE, 1, "none", 5.0)
    assert [CODEC.decode_frame(fid, d)[0] for fid, d in frames] == [n for n in NAMES if n != "ENGINE_FB"]
    assert enc.errors == 1 and enc.counters.tolist() == [2, 1, 2, 2, 2]
