"""DBC codec of the vehicle CAN: cantools encodes and decodes every signal (no hand bit shifts);
this module adds the end-to-end protection the DBC documents and strict checks.

E2E protection (AUTOSAR E2E profile 1-like, see the DBC's file comment): byte 0 is `Crc`, the low
nibble of byte 1 `AliveCounter`. Crc = CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, not reflected,
xorout 0xFF) over the frame id's low byte followed by every data byte except the Crc byte. The
frame is encoded with Crc = 0 and the CRC, computed over those encoded bytes, written into the Crc
byte (the same bytes as setting the `Crc` signal and encoding again, at half the cost; tested).

Decoding rejects (FrameError with a `reason`): unknown id, wrong length, extended-flag mismatch,
bad CRC, a signal outside its DBC range. Alive-counter sequencing is stateful and lives in
`CounterCheck` (`FrameReceiver` combines both per frame id). Encoding rejects NaN/inf, values
outside the DBC range (saturation is the gateway's job, before the codec), missing and unknown
signals.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import can
import cantools

DEFAULT_DBC = Path(__file__).resolve().parents[1] / "dbc" / "vehicle.dbc"

CRC_SIGNAL = "Crc"
COUNTER_SIGNAL = "AliveCounter"
COUNTER_MODULUS = 16
E2E_SIGNALS = (CRC_SIGNAL, COUNTER_SIGNAL)

# Reasons a frame is rejected (FrameError.reason)
UNKNOWN_ID = "unknown_id"
WRONG_LENGTH = "wrong_length"
EXTENDED_MISMATCH = "extended_mismatch"
BAD_CRC = "bad_crc"
OUT_OF_RANGE = "out_of_range"
COUNTER = "counter"
NON_FINITE = "non_finite"
BAD_SIGNALS = "bad_signals"
NOT_A_COMMAND = "not_a_command"


class FrameError(ValueError):
    """A frame that cannot be encoded or is rejected on decoding; `reason` is one of the
    module's reason constants (the gateway counts by reason)."""

    def __init__(self, reason: str, detail: str, frame: str | None = None):
        super().__init__(f"{frame or '?'}: {reason}: {detail}")
        self.reason = reason
        self.frame = frame


# ----------------------------------------------------------------------------- CRC
def _crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_J1850 = _crc8_table(0x1D)


def crc8_j1850(data: bytes | bytearray) -> int:
    """CRC-8/SAE-J1850: poly 0x1D, init 0xFF, refin/refout false, xorout 0xFF (check 0x4B)."""
    crc = 0xFF
    for b in data:
        crc = _J1850[crc ^ b]
    return crc ^ 0xFF


# ----------------------------------------------------------------------------- counters
class CounterCheck:
    """Alive-counter sequencing of one frame (4 bit, wraps 15 -> 0), AUTOSAR E2E P1-like.

    `check(counter)` returns a status; `accept(counter)` whether the frame may be used.
    - "initial": the first counter seen (after construction or `reset`) — accepted;
    - "ok": 1..max_delta ahead of the last one (delta > 1: frames were lost, counted in `lost`);
    - "repeated": the same counter again — rejected, state unchanged;
    - "wrong_sequence": further ahead than max_delta, or behind (stale) — rejected; the checker
      re-synchronises on this counter and then needs `sync_frames` in-sequence frames,
      reported "sync" and rejected, before frames are "ok" again.
    """

    def __init__(self, max_delta: int = 2, sync_frames: int = 1, modulus: int = COUNTER_MODULUS):
        if not 1 <= max_delta < modulus // 2:
            raise ValueError(f"max_delta={max_delta}: expected 1..{modulus // 2 - 1}")
        self.max_delta, self.sync_frames, self.modulus = max_delta, sync_frames, modulus
        self.reset()

    def reset(self) -> None:
        self.last: int | None = None
        self._sync_left = 0
        self.lost = 0

    def check(self, counter: int) -> str:
        counter = int(counter)
        if not 0 <= counter < self.modulus:
            raise ValueError(f"counter {counter} outside 0..{self.modulus - 1}")
        if self.last is None:
            self.last = counter
            return "initial"
        delta = (counter - self.last) % self.modulus
        if delta == 0:
            return "repeated"
        self.last = counter
        if delta > self.max_delta:
            self._sync_left = self.sync_frames
            return "wrong_sequence"
        if self._sync_left > 0:
            self._sync_left -= 1
            return "sync"
        self.lost += delta - 1
        return "ok"

    def accept(self, counter: int) -> bool:
        return self.check(counter) in ("initial", "ok")


# ----------------------------------------------------------------------------- codec
class Codec:
    """Encode/decode the frames of a DBC with E2E protection (see module docstring)."""

    def __init__(self, dbc_path: str | Path = DEFAULT_DBC, *, command_sender: str = "GATEWAY"):
        self.db = cantools.database.load_file(str(dbc_path), strict=True)
        self.command_sender = command_sender
        self._by_id = {msg.frame_id: msg for msg in self.db.messages}
        self._by_name = {msg.name: msg for msg in self.db.messages}
        self._crc_byte: dict[str, int] = {}
        for msg in self.db.messages:
            names = {s.name for s in msg.signals}
            if not set(E2E_SIGNALS) <= names:
                raise ValueError(f"{dbc_path}: {msg.name} lacks {E2E_SIGNALS}")
            crc = msg.get_signal_by_name(CRC_SIGNAL)
            if crc.length != 8 or crc.start % 8 or crc.byte_order != "little_endian" or crc.is_signed:
                raise ValueError(f"{dbc_path}: {msg.name}.Crc must be one unsigned byte")
            if msg.get_signal_by_name(COUNTER_SIGNAL).length != 4:
                raise ValueError(f"{dbc_path}: {msg.name}.AliveCounter must be 4 bits")
            self._crc_byte[msg.name] = crc.start // 8

    # -- lookups
    def message(self, name_or_id: str | int):
        try:
            return self._by_name[name_or_id] if isinstance(name_or_id, str) else self._by_id[name_or_id]
        except KeyError:
            raise FrameError(UNKNOWN_ID, f"no frame {name_or_id!r} in the DBC") from None

    def frame_id(self, name: str) -> int:
        return self.message(name).frame_id

    def is_command(self, name: str) -> bool:
        return self.command_sender in self.message(name).senders

    def command_names(self) -> list[str]:
        return [msg.name for msg in self.db.messages if self.command_sender in msg.senders]

    def feedback_names(self) -> list[str]:
        return [msg.name for msg in self.db.messages if self.command_sender not in msg.senders]

    def payload_signals(self, name: str) -> list[str]:
        """Signals of a frame other than Crc/AliveCounter (what callers provide)."""
        return [s.name for s in self.message(name).signals if s.name not in E2E_SIGNALS]

    def frame_crc(self, name: str, data: bytes | bytearray) -> int:
        """CRC of an encoded frame: over the frame id's low byte + every byte but the Crc byte."""
        msg = self.message(name)
        i = self._crc_byte[msg.name]
        return crc8_j1850(bytes([msg.frame_id & 0xFF]) + bytes(data[:i]) + bytes(data[i + 1 :]))

    # -- encode
    def encode_frame(self, name: str, values: Mapping[str, float], counter: int) -> bytes:
        """Encode any frame (commands, and feedback for the ECU emulation)."""
        msg = self.message(name)
        want = set(self.payload_signals(msg.name))
        got = set(values)
        if got != want:
            raise FrameError(BAD_SIGNALS, f"missing {sorted(want - got)}, unknown {sorted(got - want)}", msg.name)
        for k, v in values.items():
            try:
                ok = math.isfinite(v)
            except TypeError:
                raise FrameError(BAD_SIGNALS, f"{k}={v!r} is not a number", msg.name) from None
            if not ok:
                raise FrameError(NON_FINITE, f"{k}={v!r}", msg.name)
        if not 0 <= int(counter) < COUNTER_MODULUS or int(counter) != counter:
            raise FrameError(COUNTER, f"alive counter {counter!r} outside 0..15", msg.name)
        data: dict[str, Any] = dict(values)
        data[COUNTER_SIGNAL] = int(counter)
        data[CRC_SIGNAL] = 0
        try:
            raw = bytearray(msg.encode(data, scaling=True, padding=False, strict=True))
        except cantools.database.EncodeError as exc:
            raise FrameError(OUT_OF_RANGE, str(exc), msg.name) from exc
        # Crc is one whole unsigned byte (checked in __init__): setting it through the signal and
        # encoding again gives exactly these bytes with that one byte replaced
        raw[self._crc_byte[msg.name]] = self.frame_crc(msg.name, raw)
        return bytes(raw)

    def encode_command(self, name: str, values: Mapping[str, float], counter: int) -> bytes:
        """Encode a command frame (sent by the gateway); FrameError for a feedback frame."""
        if not self.is_command(name):
            raise FrameError(NOT_A_COMMAND, "not sent by the gateway", name)
        return self.encode_frame(name, values, counter)

    # -- decode
    def decode_frame(
        self, arbitration_id: int, data: bytes | bytearray, *, is_extended: bool = False
    ) -> tuple[str, dict[str, float]]:
        """(frame name, signal values incl. Crc and AliveCounter) or FrameError."""
        msg = self._by_id.get(arbitration_id)
        if msg is None:
            raise FrameError(UNKNOWN_ID, f"id 0x{arbitration_id:X}")
        if bool(is_extended) != bool(msg.is_extended_frame):
            raise FrameError(EXTENDED_MISMATCH, f"is_extended={is_extended}", msg.name)
        data = bytes(data)
        if len(data) != msg.length:
            raise FrameError(WRONG_LENGTH, f"{len(data)} bytes, expected {msg.length}", msg.name)
        crc = data[self._crc_byte[msg.name]]
        want = self.frame_crc(msg.name, data)
        if crc != want:
            raise FrameError(BAD_CRC, f"crc 0x{crc:02X}, expected 0x{want:02X}", msg.name)
        try:
            values = msg.decode(data, decode_choices=False, scaling=True, allow_truncated=False)
        except cantools.database.DecodeError as exc:  # pragma: no cover - length checked above
            raise FrameError(WRONG_LENGTH, str(exc), msg.name) from exc
        for sig in msg.signals:
            v = values[sig.name]
            tol = 0.5 * abs(sig.scale)
            if (sig.minimum is not None and v < sig.minimum - tol) or (
                sig.maximum is not None and v > sig.maximum + tol
            ):
                raise FrameError(OUT_OF_RANGE, f"{sig.name}={v} outside [{sig.minimum}, {sig.maximum}]", msg.name)
        return msg.name, dict(values)


class FrameReceiver:
    """Decode + alive-counter check per frame id (what the gateway and the ECU emulation use).

    `receive` returns (name, values) or raises FrameError; rejections are counted by reason in
    `errors`."""

    def __init__(self, codec: Codec, *, max_delta: int = 2, sync_frames: int = 1):
        self.codec = codec
        self.counters = {n: CounterCheck(max_delta, sync_frames) for n in (m.name for m in codec.db.messages)}
        self.errors: dict[str, int] = {}

    def receive(self, arbitration_id: int, data: bytes, *, is_extended: bool = False) -> tuple[str, dict[str, float]]:
        try:
            name, values = self.codec.decode_frame(arbitration_id, data, is_extended=is_extended)
            status = self.counters[name].check(int(values[COUNTER_SIGNAL]))
            if status not in ("initial", "ok"):
                raise FrameError(COUNTER, f"alive counter {values[COUNTER_SIGNAL]}: {status}", name)
        except FrameError as exc:
            self.errors[exc.reason] = self.errors.get(exc.reason, 0) + 1
            raise
        return name, values


class FrameSender:
    """Encode with a per-frame alive counter that advances by one per frame sent."""

    def __init__(self, codec: Codec):
        self.codec = codec
        self.counters = {m.name: 0 for m in codec.db.messages}

    def encode(self, name: str, values: Mapping[str, float]) -> tuple[int, bytes]:
        """(arbitration id, data); the counter advances only when encoding succeeded."""
        data = self.codec.encode_frame(name, values, self.counters[name])
        self.counters[name] = (self.counters[name] + 1) % COUNTER_MODULUS
        return self.codec.frame_id(name), data

    def send(self, bus, frames: Iterable[tuple[str, Mapping[str, float]]]) -> tuple[int, int]:
        """Encode each (name, values) and send it on the python-can `bus`, in order; a frame that
        cannot be encoded or sent is skipped. Returns (sent, failed)."""
        sent = failed = 0
        for name, values in frames:
            try:
                fid, data = self.encode(name, values)
                bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
                sent += 1
            except (FrameError, can.CanError):
                failed += 1
        return sent, failed


_default: Codec | None = None


def default_codec() -> Codec:
    global _default
    if _default is None:
        _default = Codec()
    return _default


def encode_command(name: str, values: Mapping[str, float], counter: int) -> bytes:
    """`Codec().encode_command` on the project DBC."""
    return default_codec().encode_command(name, values, counter)


def decode_frame(arbitration_id: int, data: bytes | bytearray, *, is_extended: bool = False) -> tuple[str, dict[str, float]]:
    """`Codec().decode_frame` on the project DBC."""
    return default_codec().decode_frame(arbitration_id, data, is_extended=is_extended)
