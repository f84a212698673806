"""dbc/vehicle.dbc + gateway/codec.py: hand-built frames, E2E checks, properties."""

from __future__ import annotations

import math

import cantools
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from driftgate.gateway import codec as C

CODEC = C.Codec()


def ref_crc8(data: bytes) -> int:
    """Bitwise CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xorout 0xFF), independent of the codec's table."""
    crc = 0xFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def with_crc(frame_id: int, body7: bytes) -> bytes:
    """Byte 0 = CRC over (id low byte, bytes 1..7)."""
    assert len(body7) == 7
    return bytes([ref_crc8(bytes([frame_id & 0xFF]) + body7)]) + body7


def le16(v: int) -> bytes:
    return (v & 0xFFFF).to_bytes(2, "little")


def test_crc_reference_values():
    assert ref_crc8(b"123456789") == 0x4B  # CRC catalogue check value of CRC-8/SAE-J1850
    assert C.crc8_j1850(b"123456789") == 0x4B
    assert C.crc8_j1850(b"") == 0x00  # 0xFF ^ 0xFF
    for data in (b"\x00", b"\xff" * 7, bytes(range(8))):
        assert C.crc8_j1850(data) == ref_crc8(data)


# (frame, values, counter, expected bytes 1..7 built by hand from the DBC scaling)
HAND = [
    # Mode 2 (ACTIVE) in byte 2, CmdSeq 0x1234 LE in bytes 4-5
    # Mode in byte 2, CtrlMode in byte 3's low nibble, CmdSeq in bytes 4-5
    ("DRIFT_MODE_CMD", {"Mode": 2, "CtrlMode": 3, "CmdSeq": 0x1234}, 5, bytes([0x05, 0x02, 0x03, 0x34, 0x12, 0x00, 0x00])),
    # -0.5 rad / 1e-4 = -5000 = 0xEC78; CmdSeq 258 = 0x0102
    ("DRIFT_STEER_CMD", {"SteerAngleCmd": -0.5, "CmdSeq": 258}, 3, bytes([0x03]) + le16(-5000) + le16(258) + bytes(2)),
    # 450.5 Nm / 0.1 = 4505 = 0x1199
    ("DRIFT_TORQUE_CMD", {"EngineTorqueCmd": 450.5, "CmdSeq": 7}, 15, bytes([0x0F]) + le16(4505) + le16(7) + bytes(2)),
    # -100 Nm -> -1000 = 0xFC18
    ("DRIFT_TORQUE_CMD", {"EngineTorqueCmd": -100.0, "CmdSeq": 65535}, 0, bytes([0x00]) + le16(-1000) + le16(65535) + bytes(2)),
    # 2500 Nm (above the gateway's 2000 Nm saturation, still encodable) -> 25000 = 0x61A8
    ("DRIFT_BRAKE_CMD", {"BrakeTorqueCmd": 2500.0, "CmdSeq": 1}, 9, bytes([0x09]) + le16(25000) + le16(1) + bytes(2)),
    # 0.1 rad -> 1000; -1.5 rad/s / 1e-3 -> -1500; 2.5 Nm / 0.01 -> 250
    ("STEER_FB", {"SteerAngle": 0.1, "SteerRate": -1.5, "SteerTorqueDriver": 2.5}, 1,
     bytes([0x01]) + le16(1000) + le16(-1500) + le16(250)),
    # 300 Nm -> 3000; 500 rad/s / 0.02 -> 25000; gear 2 in the low nibble of byte 6
    ("ENGINE_FB", {"EngineTorque": 300.0, "EngineSpeed": 500.0, "Gear": 2}, 2,
     bytes([0x02]) + le16(3000) + le16(25000) + bytes([0x02, 0x00])),
    # 1999.9 Nm -> 19999; 5 MPa / 100 Pa -> 50000; DriverBraking bit 48
    ("BRAKE_FB", {"BrakeTorque": 1999.9, "BrakePressure": 5.0e6, "DriverBraking": 1}, 4,
     bytes([0x04]) + le16(19999) + le16(50000) + bytes([0x01, 0x00])),
    # byte 2: DriftMode 2 (bits 0-1) | DriverOverride 1 (bit 2) | EscState 2 (bits 3-4) | CommandsAccepted 1 (bit 5)
    ("VEHICLE_STATUS", {"DriftMode": 2, "DriverOverride": 1, "EscState": 2, "CommandsAccepted": 1, "CmdSeqEcho": 0xBEEF}, 6,
     bytes([0x06, 2 | 1 << 2 | 2 << 3 | 1 << 5, 0x00]) + le16(0xBEEF) + bytes(2)),
]


def _wheel_speeds_body(counter: int, raws: list[int]) -> bytes:
    """Bits 8-11 counter, then four 13-bit two's-complement fields from bit 12 (Intel order)."""
    word = counter << 8
    for i, r in enumerate(raws):
        word |= (r & 0x1FFF) << (12 + 13 * i)
    return word.to_bytes(8, "little")[1:]


HAND.append(
    ("WHEEL_SPEEDS", {"WheelSpeedFL": 10.0, "WheelSpeedFR": -10.05, "WheelSpeedRL": 204.75, "WheelSpeedRR": -204.8}, 11,
     _wheel_speeds_body(11, [200, -201, 4095, -4096]))
)


def test_hand_built_cover_every_frame():
    assert {h[0] for h in HAND} == {m.name for m in CODEC.db.messages}


@pytest.mark.parametrize("name,values,counter,body", HAND, ids=[f"{h[0]}-{i}" for i, h in enumerate(HAND)])
def test_hand_built_frames(name, values, counter, body):
    fid = CODEC.frame_id(name)
    expected = with_crc(fid, body)
    assert CODEC.encode_frame(name, values, counter) == expected
    got_name, got = CODEC.decode_frame(fid, expected)
    assert got_name == name
    assert got["AliveCounter"] == counter and got["Crc"] == expected[0]
    for k, v in values.items():
        assert got[k] == pytest.approx(v, abs=1e-9)


def test_one_crc_literal():
    # DRIFT_STEER_CMD, counter 3, -0.5 rad, seq 258: CRC over 01 03 78 EC 02 01 00 00
    data = CODEC.encode_command("DRIFT_STEER_CMD", {"SteerAngleCmd": -0.5, "CmdSeq": 258}, 3)
    assert data[1:] == bytes.fromhex("0378ec02010000")
    assert data[0] == ref_crc8(bytes.fromhex("01" "0378ec02010000"))


def test_frame_table():
    ids = {m.name: m.frame_id for m in CODEC.db.messages}
    assert ids == {
        "DRIFT_MODE_CMD": 0x100, "DRIFT_STEER_CMD": 0x101, "DRIFT_TORQUE_CMD": 0x102, "DRIFT_BRAKE_CMD": 0x103,
        "STEER_FB": 0x201, "ENGINE_FB": 0x202, "WHEEL_SPEEDS": 0x203, "BRAKE_FB": 0x204, "VEHICLE_STATUS": 0x205,
    }
    assert set(CODEC.command_names()) == {n for n in ids if n.startswith("DRIFT_")}
    brake = CODEC.message("DRIFT_BRAKE_CMD").get_signal_by_name("BrakeTorqueCmd")
    assert brake.maximum > 2000.0  # saturation is the gateway's job
    steer = CODEC.message("DRIFT_STEER_CMD").get_signal_by_name("SteerAngleCmd")
    assert steer.maximum > math.radians(34) and steer.minimum < -math.radians(34)
    mode = CODEC.message("DRIFT_MODE_CMD").get_signal_by_name("Mode")
    assert {int(k): str(v) for k, v in mode.choices.items()} == {0: "OFF", 1: "ARMED", 2: "ACTIVE", 3: "SAFE_STOP"}
    for m in CODEC.db.messages:
        assert m.length == 8 and not m.is_extended_frame
        assert m.get_signal_by_name("Crc").start == 0 and m.get_signal_by_name("AliveCounter").length == 4


def _points(sig):
    lo, hi = sig.minimum, sig.maximum
    return [lo, hi, 0.5 * (lo + hi), lo + sig.scale]


def test_every_signal_round_trips_at_limits():
    for m in CODEC.db.messages:
        payload = CODEC.payload_signals(m.name)
        for i in range(4):
            values = {s: _points(m.get_signal_by_name(s))[i] for s in payload}
            for s in payload:  # integer signals take integers
                sig = m.get_signal_by_name(s)
                if sig.scale == 1 and sig.offset == 0:
                    values[s] = int(round(values[s]))
            _, got = CODEC.decode_frame(m.frame_id, CODEC.encode_frame(m.name, values, i))
            for s, v in values.items():
                assert got[s] == pytest.approx(v, abs=0.5 * m.get_signal_by_name(s).scale + 1e-9), (m.name, s)


@st.composite
def frame_values(draw):
    m = draw(st.sampled_from(CODEC.db.messages))
    values = {}
    for s in CODEC.payload_signals(m.name):
        sig = m.get_signal_by_name(s)
        if sig.scale == 1 and sig.offset == 0:
            values[s] = draw(st.integers(int(sig.minimum), int(sig.maximum)))
        else:
            values[s] = draw(st.floats(sig.minimum, sig.maximum, allow_nan=False, allow_infinity=False))
    return m, values, draw(st.integers(0, 15))


@given(frame_values())
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_encode_decode_identity_within_scaling(case):
    m, values, counter = case
    data = CODEC.encode_frame(m.name, values, counter)
    name, got = CODEC.decode_frame(m.frame_id, data)
    assert name == m.name and got["AliveCounter"] == counter
    for s, v in values.items():
        assert abs(got[s] - v) <= 0.5 * m.get_signal_by_name(s).scale + 1e-9


KNOWN_IDS = [m.frame_id for m in CODEC.db.messages]


@given(frame_values())
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_patched_crc_byte_equals_encoding_the_crc_signal(case):
    """The codec encodes once and writes the CRC into its byte; that must be exactly what
    cantools gives with the Crc signal set to that CRC (the DBC's definition of the frame), and
    the CRC must be the reference CRC-8 over the frame id's low byte and the other bytes."""
    m, values, counter = case
    data = CODEC.encode_frame(m.name, values, counter)
    again = m.encode({**values, "AliveCounter": counter, "Crc": data[0]}, scaling=True, padding=False, strict=True)
    assert data == bytes(again)
    assert data[0] == ref_crc8(bytes([m.frame_id & 0xFF]) + data[1:])


@given(st.sampled_from(KNOWN_IDS + [0x000, 0x7FF, 0x1FFFFFFF]), st.binary(max_size=12), st.booleans())
@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_any_bytes_decoded_or_frame_error(fid, data, ext):
    try:
        name, values = CODEC.decode_frame(fid, data, is_extended=ext)
    except C.FrameError as exc:
        assert exc.reason in {C.UNKNOWN_ID, C.WRONG_LENGTH, C.EXTENDED_MISMATCH, C.BAD_CRC, C.OUT_OF_RANGE}
    else:
        assert CODEC.frame_id(name) == fid


@given(st.sampled_from(KNOWN_IDS), st.binary(min_size=7, max_size=7))
@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_any_body_with_valid_crc_decoded_or_frame_error(fid, body):
    """Past the CRC check: random signal contents are decoded or rejected as out of range."""
    data = with_crc(fid, body)
    try:
        name, values = CODEC.decode_frame(fid, data)
    except C.FrameError as exc:
        assert exc.reason == C.OUT_OF_RANGE
    else:
        assert values["Crc"] == data[0]


def test_every_single_bit_error_is_a_bad_crc():
    data = CODEC.encode_command("DRIFT_BRAKE_CMD", {"BrakeTorqueCmd": 1234.5, "CmdSeq": 42}, 7)
    for bit in range(64):
        bad = bytearray(data)
        bad[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(C.FrameError) as ei:
            CODEC.decode_frame(0x103, bytes(bad))
        assert ei.value.reason == C.BAD_CRC


def test_crc_covers_frame_id():
    """The same bytes under another id fail: the id's low byte is part of the CRC."""
    data = CODEC.encode_command("DRIFT_TORQUE_CMD", {"EngineTorqueCmd": 0.0, "CmdSeq": 0}, 0)
    with pytest.raises(C.FrameError) as ei:
        CODEC.decode_frame(0x103, data)  # same layout, brake id
    assert ei.value.reason == C.BAD_CRC


@pytest.mark.parametrize(
    "fid,data,ext,reason",
    [
        (0x7FF, bytes(8), False, C.UNKNOWN_ID),
        (0x101, bytes(7), False, C.WRONG_LENGTH),
        (0x101, bytes(9), False, C.WRONG_LENGTH),
        (0x101, bytes(8), True, C.EXTENDED_MISMATCH),
        (0x101, bytes(8), False, C.BAD_CRC),
        (0x100, with_crc(0x100, bytes([0x00, 0x04, 0, 0, 0, 0, 0])), False, C.OUT_OF_RANGE),  # Mode 4
    ],
)
def test_decode_rejections(fid, data, ext, reason):
    with pytest.raises(C.FrameError) as ei:
        C.decode_frame(fid, data, is_extended=ext)
    assert ei.value.reason == reason


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_encode_rejects_non_finite(bad):
    for name, sig in [("DRIFT_STEER_CMD", "SteerAngleCmd"), ("DRIFT_TORQUE_CMD", "EngineTorqueCmd"),
                      ("DRIFT_BRAKE_CMD", "BrakeTorqueCmd")]:
        with pytest.raises(C.FrameError) as ei:
            C.encode_command(name, {sig: bad, "CmdSeq": 1}, 0)
        assert ei.value.reason == C.NON_FINITE


def test_encode_rejections():
    def reason(fn):
        with pytest.raises(C.FrameError) as ei:
            fn()
        return ei.value.reason

    assert reason(lambda: C.encode_command("DRIFT_BRAKE_CMD", {"BrakeTorqueCmd": 7000.0, "CmdSeq": 1}, 0)) == C.OUT_OF_RANGE
    assert reason(lambda: C.encode_command("DRIFT_BRAKE_CMD", {"BrakeTorqueCmd": -1.0, "CmdSeq": 1}, 0)) == C.OUT_OF_RANGE
    assert reason(lambda: C.encode_command("DRIFT_MODE_CMD", {"Mode": 4, "CtrlMode": 0, "CmdSeq": 1}, 0)) == C.OUT_OF_RANGE
    assert reason(lambda: C.encode_command("DRIFT_MODE_CMD", {"Mode": 1, "CtrlMode": 16, "CmdSeq": 1}, 0)) == C.OUT_OF_RANGE
    assert reason(lambda: C.encode_command("DRIFT_BRAKE_CMD", {"BrakeTorqueCmd": 1.0}, 0)) == C.BAD_SIGNALS
    assert reason(lambda: C.encode_command("DRIFT_BRAKE_CMD", {"BrakeTorqueCmd": 1.0, "CmdSeq": 1, "X": 0}, 0)) == C.BAD_SIGNALS
    assert reason(lambda: C.encode_command("DRIFT_BRAKE_CMD", {"BrakeTorqueCmd": "1", "CmdSeq": 1}, 0)) == C.BAD_SIGNALS
    assert reason(lambda: C.encode_command("DRIFT_BRAKE_CMD", {"BrakeTorqueCmd": 1.0, "CmdSeq": 1}, 16)) == C.COUNTER
    assert reason(lambda: C.encode_command("STEER_FB", {"SteerAngle": 0, "SteerRate": 0, "SteerTorqueDriver": 0}, 0)) == C.NOT_A_COMMAND
    assert reason(lambda: C.encode_command("NOPE", {}, 0)) == C.UNKNOWN_ID


# ----------------------------------------------------------------------------- counters
def test_counter_check_transitions():
    cc = C.CounterCheck(max_delta=2, sync_frames=1)
    assert cc.check(14) == "initial"
    assert cc.check(15) == "ok"
    assert cc.check(0) == "ok"  # wraps
    assert cc.check(0) == "repeated"  # state unchanged
    assert cc.check(2) == "ok" and cc.lost == 1  # one frame lost, within the window
    assert cc.check(1) == "wrong_sequence"  # stale (behind)
    assert cc.check(2) == "sync"  # re-synchronising on 1
    assert cc.check(3) == "ok"
    assert cc.check(9) == "wrong_sequence"  # jump beyond the window
    assert cc.check(10) == "sync"
    assert cc.check(11) == "ok"
    cc.reset()
    assert cc.check(5) == "initial"


def test_counter_check_accept_and_params():
    cc = C.CounterCheck(max_delta=1, sync_frames=0)
    assert cc.accept(0) and cc.accept(1)
    assert not cc.accept(1)  # repeated
    assert not cc.accept(3)  # +2 > max_delta
    assert cc.accept(4)  # no sync frames needed
    with pytest.raises(ValueError):
        C.CounterCheck(max_delta=8)
    with pytest.raises(ValueError):
        cc.check(16)


def test_receiver_rejects_replay_and_counts():
    sender, rx = C.FrameSender(CODEC), C.FrameReceiver(CODEC)
    vals = {"SteerAngleCmd": 0.2, "CmdSeq": 1}
    fid, d0 = sender.encode("DRIFT_STEER_CMD", vals)
    _, d1 = sender.encode("DRIFT_STEER_CMD", vals)
    assert rx.receive(fid, d0)[1]["AliveCounter"] == 0
    assert rx.receive(fid, d1)[1]["AliveCounter"] == 1
    with pytest.raises(C.FrameError) as ei:
        rx.receive(fid, d1)  # replayed frame
    assert ei.value.reason == C.COUNTER
    with pytest.raises(C.FrameError):
        rx.receive(fid, bytes(8))
    assert rx.errors == {C.COUNTER: 1, C.BAD_CRC: 1}


def test_sender_counter_wraps_and_skips_failed_encodes():
    sender = C.FrameSender(CODEC)
    counters = []
    for _ in range(17):
        _, d = sender.encode("DRIFT_MODE_CMD", {"Mode": 1, "CtrlMode": 0, "CmdSeq": 0})
        counters.append(d[1] & 0x0F)
    assert counters == list(range(16)) + [0]
    with pytest.raises(C.FrameError):
        sender.encode("DRIFT_MODE_CMD", {"Mode": math.nan, "CtrlMode": 0, "CmdSeq": 0})
    assert sender.counters["DRIFT_MODE_CMD"] == 1


def test_dbc_loads_with_plain_cantools():
    db = cantools.database.load_file(str(C.DEFAULT_DBC), strict=True)
    assert len(db.messages) == 9


def test_send_frames_puts_frames_on_a_bus_in_order_and_skips_refused_ones():
    import can

    sender, rx = C.FrameSender(CODEC), C.FrameReceiver(CODEC)
    channel = f"codec-send-{id(sender)}"
    frames = [sender.encode("DRIFT_STEER_CMD", {"SteerAngleCmd": 0.1, "CmdSeq": 7}),
              sender.encode("DRIFT_MODE_CMD", {"Mode": 2, "CtrlMode": 3, "CmdSeq": 7})]
    with pytest.raises(C.FrameError):  # NaN: not encoded, the counter does not advance
        sender.encode("DRIFT_BRAKE_CMD", {"BrakeTorqueCmd": float("nan"), "CmdSeq": 7})
    assert sender.counters["DRIFT_BRAKE_CMD"] == 0

    class Refusing:
        def __init__(self, bus):
            self.bus, self.n = bus, 0

        def send(self, msg):
            self.n += 1
            if self.n == 2:
                raise can.CanOperationError("bus off")
            self.bus.send(msg)

    with can.Bus(interface="virtual", channel=channel) as tx, can.Bus(interface="virtual", channel=channel) as bus_rx:
        assert C.send_frames(tx, frames) == (2, 0)
        got = [bus_rx.recv(1.0) for _ in range(2)]
        assert C.send_frames(Refusing(tx), frames + frames[:1]) == (2, 1)
        more = [bus_rx.recv(1.0) for _ in range(2)]
        assert bus_rx.recv(0.05) is None
    names = [rx.receive(g.arbitration_id, bytes(g.data))[0] for g in got]
    assert names == ["DRIFT_STEER_CMD", "DRIFT_MODE_CMD"]
    assert [g.arbitration_id for g in more] == [frames[0][0], frames[0][0]]


# ----------------------------------------------------------------------------- compiled codec
_ROUND = st.sampled_from(sorted(m.name for m in CODEC.db.messages))


@settings(max_examples=400, deadline=None)
@given(name=_ROUND, data=st.data(), counter=st.integers(0, 15))
def test_compiled_codec_is_byte_identical_to_cantools(name, data, counter):
    """The codec packs frames itself (layouts compiled from cantools' database): for any signal
    values in range, the bytes equal cantools' own encode (with the CRC written into its byte),
    and decoding gives cantools' values, of the same types."""
    msg = CODEC.message(name)
    values = {}
    for sig in msg.signals:
        if sig.name in ("Crc", "AliveCounter"):
            continue
        if sig.scale == 1 and sig.offset == 0:
            values[sig.name] = data.draw(st.integers(int(sig.minimum), int(sig.maximum)), label=sig.name)
        else:
            values[sig.name] = data.draw(st.floats(sig.minimum, sig.maximum, allow_nan=False), label=sig.name)
    ours = CODEC.encode_frame(name, values, counter)
    ref = bytearray(msg.encode({**values, "AliveCounter": counter, "Crc": 0}, scaling=True, padding=False, strict=True))
    ref[0] = C.crc8_j1850(bytes([msg.frame_id & 0xFF]) + bytes(ref[1:]))
    assert ours == bytes(ref)
    _, got = CODEC.decode_frame(msg.frame_id, ours)
    want = msg.decode(ours, decode_choices=False, scaling=True)
    assert got == dict(want) and all(type(got[k]) is type(want[k]) for k in want)


@settings(max_examples=300, deadline=None)
@given(name=_ROUND, raw=st.binary(min_size=8, max_size=8))
def test_compiled_decoder_agrees_with_cantools_on_any_bytes(name, raw):
    """Any 8 bytes with a good CRC: our decoder returns cantools' values or rejects the frame as
    out of range, exactly when a cantools value lies outside the DBC range."""
    msg = CODEC.message(name)
    data = bytes([C.crc8_j1850(bytes([msg.frame_id & 0xFF]) + raw[1:])]) + raw[1:]
    want = msg.decode(data, decode_choices=False, scaling=True)
    outside = any((s.minimum is not None and want[s.name] < s.minimum - 0.5 * abs(s.scale)) or
                  (s.maximum is not None and want[s.name] > s.maximum + 0.5 * abs(s.scale)) for s in msg.signals)
    if outside:
        with pytest.raises(C.FrameError) as ei:
            CODEC.decode_frame(msg.frame_id, data)
        assert ei.value.reason == C.OUT_OF_RANGE
    else:
        assert CODEC.decode_frame(msg.frame_id, data) == (name, dict(want))


def _outcome(fn, *args):
    try:
        return ("ok", fn(*args))
    except C.FrameError as exc:
        return ("error", exc.reason, str(exc))


@settings(max_examples=400, deadline=None)
@given(name=_ROUND, data=st.data(), counter=st.one_of(st.integers(-2, 18), st.sampled_from([1.0, 2.5, True])))
def test_straight_line_codec_equals_the_general_path(name, data, counter):
    """Each layout's straight-line encoder/decoder (codec._compile_layout) gives the general
    path's result on anything: in-range and out-of-range values, NaN/inf, wrong types, bad
    counters, missing signals; bytes with good and bad CRCs. Where the straight line declines
    (returns None) the general path raises the FrameError, so both entry points agree."""
    lay = CODEC._layout[name]
    msg = lay.msg
    values = {}
    for sig in msg.signals:
        if sig.name in ("Crc", "AliveCounter"):
            continue
        lo, hi = float(sig.minimum), float(sig.maximum)
        span = hi - lo
        values[sig.name] = data.draw(st.one_of(
            st.floats(lo - 0.01 * span, hi + 0.01 * span),
            st.integers(int(lo) - 2, int(hi) + 2),
            st.sampled_from([lo, hi, float("inf"), "x", None])), label=sig.name)
    if data.draw(st.booleans(), label="drop one") and values:
        values.pop(sorted(values)[0])
    general = _outcome(CODEC._encode_checked, lay, name, values, counter)
    fast = lay.enc(values, counter)
    if fast is not None:
        assert general == ("ok", fast)
    assert _outcome(CODEC.encode_frame, name, values, counter) == general

    raw = data.draw(st.binary(min_size=8, max_size=8), label="raw")
    if data.draw(st.booleans(), label="good crc"):
        raw = bytes([C.crc8_j1850(bytes([msg.frame_id & 0xFF]) + raw[1:])]) + raw[1:]
    got = lay.dec(raw)
    saved, lay.dec = lay.dec, None  # the general path alone
    try:
        want = _outcome(CODEC.decode_frame, msg.frame_id, raw)
    finally:
        lay.dec = saved
    if got is not None:
        assert want == ("ok", (name, got)) and all(type(got[k]) is type(want[1][1][k]) for k in got)
    else:
        assert want[0] == "error"
    assert _outcome(CODEC.decode_frame, msg.frame_id, raw) == want


@settings(max_examples=200, deadline=None)
@given(steps=st.lists(st.tuples(st.sampled_from(sorted(m.name for m in CODEC.db.messages)), st.integers(0, 15),
                                st.integers(0, 3), st.booleans()), min_size=1, max_size=40))
def test_receiver_inline_path_equals_the_general_path(steps):
    """FrameReceiver's inline path (known frame, good CRC, the next counter) leaves the same
    results, rejections, counter states and lost counts as decode_frame + CounterCheck alone,
    over any sequence of frames: counters repeated, skipped, behind; corrupted bytes; extended."""
    general = C.Codec()
    for lay in general._layout.values():
        lay.dec = None  # the general path only
    fast_rx, slow_rx = C.FrameReceiver(CODEC), C.FrameReceiver(general)
    for name, counter, corrupt, ext in steps:
        msg = CODEC.message(name)
        values = {s.name: (s.minimum if s.minimum is not None else 0) for s in msg.signals
                  if s.name not in C.E2E_SIGNALS}
        data = bytearray(CODEC.encode_frame(name, values, counter))
        if corrupt == 1:
            data[3] ^= 0x10
        outs = []
        for rx in (fast_rx, slow_rx):
            try:
                outs.append(rx.receive(msg.frame_id, bytes(data), is_extended=ext and corrupt == 2))
            except C.FrameError as exc:
                outs.append(exc.reason)
        assert outs[0] == outs[1]
        assert fast_rx.errors == slow_rx.errors
        a, b = fast_rx.counters[name], slow_rx.counters[name]
        assert (a.last, a._sync_left, a.lost) == (b.last, b._sync_left, b.lost)


# ----------------------------------------------------------------------------- the layouts' cache
@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_written_out_rounding_is_cantools_numeric_scaled_to_raw(data):
    """`_Signal.to_raw` (identity, linear, linear-integer, and a choice signal's inner conversion)
    against cantools' own conversion object, for every fast signal of the DBC."""
    pairs = [(sig, CODEC.db.get_message_by_name(lay.name).get_signal_by_name(sig.name))
             for lay in CODEC._layout.values() for sig in lay.signals]
    assert {s.kind for s, _ in pairs} == {"identity", "linear", "linear_int"}  # the DBC has all three
    sig, ref = data.draw(st.sampled_from(pairs))
    lo = -1e6 if ref.minimum is None else ref.minimum - 3 * abs(ref.scale)
    hi = 1e6 if ref.maximum is None else ref.maximum + 3 * abs(ref.scale)
    v = data.draw(st.one_of(st.floats(lo, hi, allow_nan=False), st.integers(int(lo), int(hi))))
    assert sig.to_raw(v) == ref.conversion.numeric_scaled_to_raw(v)


def test_layouts_are_cached_and_a_start_up_needs_no_cantools(tmp_path):
    import os
    import subprocess
    import sys

    env = dict(os.environ, DRIFTGATE_CACHE_DIR=str(tmp_path), DRIFTGATE_NO_CACHE="0")
    probe = ("import sys; from driftgate.gateway.codec import Codec; c = Codec(); "
             "print(int('cantools' in sys.modules), int('can' in sys.modules), len(c.names))")
    first = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True)
    assert first.stdout.split()[::2] == ["1", "9"]  # parsed by cantools, stored
    assert len(list((tmp_path / "codec").glob("*.json"))) == 1
    second = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True)
    assert second.stdout.split() == ["0", "0", "9"]  # from the cache: neither cantools nor python-can


def test_another_dbc_gets_its_own_layouts(tmp_path, monkeypatch):
    monkeypatch.setenv("DRIFTGATE_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("DRIFTGATE_NO_CACHE", "0")
    text = C.DEFAULT_DBC.read_text()
    assert " SG_ SteerAngleCmd : 16|16@1- (0.0001,0) [-3.2768|3.2767]" in text
    other = tmp_path / "other.dbc"
    other.write_text(text.replace(" SG_ SteerAngleCmd : 16|16@1- (0.0001,0) [-3.2768|3.2767]",
                                  " SG_ SteerAngleCmd : 16|16@1- (0.0001,0) [-0.5|0.5]"))
    a, b = C.Codec(), C.Codec(other)
    assert len(list((tmp_path / "codec").glob("*.json"))) == 2
    assert a._layout["DRIFT_STEER_CMD"].payload_sigs[0].hi > 3.2
    assert b._layout["DRIFT_STEER_CMD"].payload_sigs[0].hi < 0.51
    with pytest.raises(C.FrameError):
        b.encode_frame("DRIFT_STEER_CMD", {"SteerAngleCmd": 0.55, "CmdSeq": 1}, 0)
    corrupt = next((tmp_path / "codec").glob("*.json"))
    corrupt.write_text("{not json")  # a damaged cache file: parsed again
    assert C.Codec(other).names == a.names


def _signal_value(data, sig, label):
    lo, hi = float(sig.minimum), float(sig.maximum)
    span = hi - lo
    return data.draw(st.one_of(st.floats(lo - 0.01 * span, hi + 0.01 * span), st.integers(int(lo) - 2, int(hi) + 2),
                               st.sampled_from([lo, hi, float("nan"), -float("inf"), True, "x", None])), label=label)


@settings(max_examples=400, deadline=None)
@given(data=st.data(), start=st.lists(st.integers(0, 15), min_size=4, max_size=4), rounds=st.integers(1, 4))
def test_encode_group_is_frame_by_frame_encoding(data, start, rounds):
    """FrameSender.encode_group (the gateway's four command frames in one straight line) gives the
    frames and the counters of `encode` frame by frame, for any values (in and out of range, NaN,
    infinities, wrong types) and any counters; where any frame cannot be encoded it returns None and
    counts nothing, and frame by frame some frame raises."""
    from driftgate.gateway.node import COMMAND_FRAMES, COMMAND_SIGNALS

    group, single = C.FrameSender(CODEC), C.FrameSender(CODEC)
    for (name, _), c in zip(COMMAND_FRAMES, start):
        group.counters[name] = single.counters[name] = c
    sigs = {s.name: s for name, _ in COMMAND_FRAMES for s in CODEC.db.get_message_by_name(name).signals}
    for r in range(rounds):
        values = tuple(_signal_value(data, sigs[s], f"{s}#{r}") for s in COMMAND_SIGNALS)
        before = dict(group.counters)
        got = group.encode_group(COMMAND_FRAMES, values)
        by_name = dict(zip(COMMAND_SIGNALS, values))
        outcomes = [_outcome(single.encode, name, {s: by_name[s] for s in frame_sigs})
                    for name, frame_sigs in COMMAND_FRAMES]
        if got is None:
            assert group.counters == before
            assert any(o[0] == "error" for o in outcomes)
            for name, _ in COMMAND_FRAMES:  # frame by frame from here, as the gateway does
                group.counters[name] = single.counters[name]
        else:
            assert [("ok", f) for f in got] == outcomes
            assert group.counters == single.counters


def test_encode_group_falls_back_for_a_group_it_does_not_cover():
    s = C.FrameSender(CODEC)
    assert s.encode_group((("DRIFT_STEER_CMD", ("SteerAngleCmd",)),), (0.1,)) is None  # CmdSeq missing
    assert s.encode_group((("NO_SUCH_FRAME", ("X",)),), (0.1,)) is None
    assert s.counters["DRIFT_STEER_CMD"] == 0
