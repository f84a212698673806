"""Fuzzing: 10^5 inputs each into every decoder that takes bytes from outside: the NCOM decoder
and the estimator core, every DBC frame (through the receiver with its CRC and counter checks)
and every wire message. Inputs are random bytes and, to get past the first checks, mutations of
valid encodings (bit flips, truncations, overwritten bytes). A seeded generator: a failure
reproduces. Zero uncaught exceptions, every rejection counted, nothing non-finite published."""

from __future__ import annotations

import numpy as np

from driftgate.bus import keys
from driftgate.bus import messages as m
from driftgate.bus.health import ErrorCounters, decode_counted
from driftgate.estimator.core import EstimatorCore
from driftgate.estimator.frames import GeodeticOrigin
from driftgate.estimator.ncom import NcomDecoder
from driftgate.gateway.codec import Codec, FrameError, FrameReceiver, FrameSender
from driftgate.simulator.ncom_emulator import NcomEmulator

N = 100_000
ORIGIN = GeodeticOrigin(48.1351, 11.582, 520.0)


def _mutations(rng: np.random.Generator, valid: list[bytes], n: int):
    """n inputs: a third random bytes of random length, two thirds mutated valid encodings."""
    for k in range(n):
        r = k % 3
        if r == 0:
            yield rng.integers(0, 256, int(rng.integers(0, 100)), dtype=np.uint8).tobytes()
            continue
        b = bytearray(valid[int(rng.integers(len(valid)))])
        if r == 1:  # 1-3 bit flips
            for _ in range(int(rng.integers(1, 4))):
                i = int(rng.integers(len(b)))
                b[i] ^= 1 << int(rng.integers(8))
        else:  # truncate, extend, or overwrite a byte
            op = int(rng.integers(3))
            if op == 0:
                b = b[: int(rng.integers(len(b)))]
            elif op == 1:
                b += rng.integers(0, 256, int(rng.integers(1, 8)), dtype=np.uint8).tobytes()
            else:
                b[int(rng.integers(len(b)))] = int(rng.integers(256))
        yield bytes(b)


def test_ncom_decoder_and_estimator_core_survive_1e5_garbage_packets():
    rng = np.random.default_rng(8)
    em = NcomEmulator(ORIGIN)
    valid = [em.packet(k * 10_000_000, 3.0 * k, -2.0, 0.3, 12.0, -4.0, 0.6, 0.2, 8.0) for k in range(50)]
    dec, core = NcomDecoder(), EstimatorCore(ORIGIN)
    for i, buf in enumerate(_mutations(rng, valid, N)):
        dec.decode(buf)
        core.on_ncom(buf, i * 10_000_000)  # never raises; the state is checked below
        core.tick(i * 10_000_000 + 5_000_000)
    st = dec.stats
    assert st.received == N and st.rejected > 0.3 * N  # random bytes: rejected, counted
    # nothing published is non-finite
    last = core.last
    assert last is None or all(np.isfinite([last.x_m, last.y_m, last.vx_mps, last.vy_mps, last.beta_rad]))


def test_every_dbc_frame_through_the_receiver_survives_1e5_garbage_frames():
    rng = np.random.default_rng(9)
    codec = Codec()
    tx, rx = FrameSender(codec), FrameReceiver(codec)
    names = [msg.name for msg in codec.db.messages]
    ids = [codec.frame_id(n) for n in names]
    valid = []
    for name in names:
        values = {s: 0.0 for s in codec.payload_signals(name)}
        for _ in range(4):
            valid.append(tx.encode(name, values)[1])
    accepted = 0
    for k, data in enumerate(_mutations(rng, valid, N)):
        fid = ids[k % len(ids)] if k % 7 else int(rng.integers(0, 0x800))
        try:
            rx.receive(fid, data, is_extended=bool(k % 11 == 0))
            accepted += 1
        except FrameError:
            pass
    assert sum(rx.errors.values()) + accepted == N
    # an 8-bit CRC and a 4-bit counter let few mutations through; random bytes almost never
    assert accepted < 0.02 * N, accepted


def test_every_wire_message_decoder_survives_1e5_garbage_payloads():
    rng = np.random.default_rng(10)
    names = [spec.name.replace("/*", "/gateway") for spec in keys.KEYS.values()]
    valid = []
    for name in names:
        typ = keys.spec(name).type
        valid.append(m.encode(typ()))
    errors = ErrorCounters()
    ok = 0
    for k, payload in enumerate(_mutations(rng, valid, N)):
        msg = decode_counted(names[k % len(names)], payload, errors)
        ok += msg is not None
    assert errors.total + ok == N and errors.total > 0.5 * N
