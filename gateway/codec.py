"""DBC codec of the vehicle CAN, compiled once from cantools' database; this module adds the
end-to-end protection the DBC documents and strict checks.

The signal layouts (start bit, length, sign, scaling, range, conversion) are read from cantools'
parsed database, and each frame is packed / unpacked with integer shifts over those layouts, with
cantools' own scaled -> raw rounding written out per conversion (identity, linear, linear-integer):
byte-identical to cantools' `Message.encode` / `decode` (a hypothesis test compares both over
random signal values), at a fraction of the cost (~1.5 us against ~25 us per frame; the gateway
sends four per command and the lockstep simulator runs 18 per control period). The layouts are
plain data, kept on disk after the first parse (`_load_specs`), so a start-up imports neither
cantools nor python-can. A message with a layout the fast path does not cover (big-endian, float
or multiplexed signals) is encoded and decoded by cantools itself (imported then).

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

import json
import math
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Sequence

# dbc/vehicle.dbc: beside the package in the repository (driftgate/dbc links to it), package data
# in an installed wheel
DEFAULT_DBC = Path(__file__).parent.parent / "dbc" / "vehicle.dbc"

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
class _Signal:
    """One signal's layout (little-endian integer signals), from its plain-data spec (`_signal_spec`:
    what cantools parsed from the DBC)."""

    __slots__ = ("name", "shift", "length", "mask", "signed", "kind", "scale", "offset", "lo", "hi",
                 "raw_lo", "raw_hi", "choices", "dec_lo", "dec_hi", "sign_bit", "span")

    def __init__(self, spec: dict[str, Any]) -> None:
        inf = math.inf
        self.name = spec["name"]
        self.shift = spec["start"]
        self.length = spec["length"]
        self.mask = (1 << self.length) - 1
        self.signed = bool(spec["signed"])
        self.kind = spec["kind"]  # cantools' scaled -> raw conversion: identity, linear or linear_int
        self.scale, self.offset = spec["scale"], spec["offset"]
        tol = abs(self.scale) * 1e-6  # cantools' strict range check tolerance
        mn, mx = spec["minimum"], spec["maximum"]
        self.lo = -inf if mn is None else mn - tol
        self.hi = inf if mx is None else mx + tol
        half = 0.5 * abs(self.scale)  # decoding: the range plus half an LSB
        self.dec_lo = -inf if mn is None else mn - half
        self.dec_hi = inf if mx is None else mx + half
        self.raw_lo = -(1 << (self.length - 1)) if self.signed else 0
        self.raw_hi = (1 << (self.length - 1)) - 1 if self.signed else self.mask
        self.sign_bit = (1 << (self.length - 1)) if self.signed else 0
        self.span = 1 << self.length
        self.choices = frozenset(spec["choices"])

    def to_raw(self, v: float) -> int:
        """cantools' `numeric_scaled_to_raw` of this signal's conversion (the same expressions)."""
        if self.kind == "identity":
            return round(v)
        if self.kind == "linear":
            return round((v - self.offset) / self.scale)
        raw = v - self.offset  # LinearIntegerConversion: exact when the scale divides
        quotient, remainder = divmod(raw, self.scale)
        return round(quotient if remainder == 0 else raw / self.scale)


_CONVERSION_KINDS = {"IdentityConversion": "identity", "LinearConversion": "linear",
                     "LinearIntegerConversion": "linear_int"}


def _signal_spec(sig) -> dict[str, Any]:
    """The plain data of a cantools signal the codec uses (cached with the layouts)."""
    conv = sig.conversion
    numeric = getattr(conv, "_conversion", conv)  # NamedSignalConversion rounds with its inner one
    kind = None if conv.is_float else _CONVERSION_KINDS.get(type(numeric).__name__)
    return {"name": sig.name, "start": sig.start, "length": sig.length, "signed": bool(sig.is_signed),
            "little_endian": sig.byte_order == "little_endian", "kind": kind, "scale": conv.scale,
            "offset": conv.offset, "minimum": sig.minimum, "maximum": sig.maximum,
            "choices": sorted(int(k) for k in conv.choices) if conv.choices else []}


def _message_spec(msg, dbc_path: str | Path) -> dict[str, Any]:
    """The plain data of a cantools message (its E2E signals checked)."""
    names = {s.name for s in msg.signals}
    if not set(E2E_SIGNALS) <= names:
        raise ValueError(f"{dbc_path}: {msg.name} lacks {E2E_SIGNALS}")
    crc = msg.get_signal_by_name(CRC_SIGNAL)
    if crc.length != 8 or crc.start % 8 or crc.byte_order != "little_endian" or crc.is_signed:
        raise ValueError(f"{dbc_path}: {msg.name}.Crc must be one unsigned byte")
    if msg.get_signal_by_name(COUNTER_SIGNAL).length != 4:
        raise ValueError(f"{dbc_path}: {msg.name}.AliveCounter must be 4 bits")
    return {"name": msg.name, "frame_id": msg.frame_id, "length": msg.length,
            "extended": bool(msg.is_extended_frame), "multiplexed": bool(msg.is_multiplexed()),
            "senders": list(msg.senders), "signals": [_signal_spec(s) for s in msg.signals]}


class _Layout:
    __slots__ = ("codec", "name", "frame_id", "length", "senders", "signal_names", "signals", "payload",
                 "payload_names", "payload_sigs", "crc_byte", "id_byte", "fast", "counter_shift", "crc_start", "enc",
                 "dec", "extended")

    def __init__(self, spec: dict[str, Any], codec: "Codec") -> None:
        self.codec = codec
        self.name = spec["name"]
        self.frame_id = spec["frame_id"]
        self.length = spec["length"]
        self.extended = spec["extended"]
        self.senders = tuple(spec["senders"])
        sigs = spec["signals"]
        self.signal_names = tuple(s["name"] for s in sigs)
        self.fast = not spec["multiplexed"] and all(s["little_endian"] and s["kind"] is not None for s in sigs)
        self.signals = tuple(_Signal(s) for s in sigs) if self.fast else ()
        self.payload_names = tuple(n for n in self.signal_names if n not in E2E_SIGNALS)
        self.payload = frozenset(self.payload_names)
        self.payload_sigs = tuple(s for s in self.signals if s.name not in E2E_SIGNALS)
        by_name = {s["name"]: s for s in sigs}
        self.counter_shift = by_name[COUNTER_SIGNAL]["start"]
        self.crc_byte = by_name[CRC_SIGNAL]["start"] // 8
        self.id_byte = bytes([self.frame_id & 0xFF])
        self.crc_start = _J1850[0xFF ^ (self.frame_id & 0xFF)]  # the CRC state after the id byte
        self.enc = self.dec = None
        if self.fast:
            self.enc, self.dec = _compile_layout(self)

    @property
    def msg(self):
        """cantools' Message (the general path of a layout the fast path does not cover; loads cantools)."""
        return self.codec.db.get_message_by_name(self.name)


def _crc_lines(lay: "_Layout", data: str, c: str = "c", pad: str = "    ") -> list[str]:
    """Unrolled CRC over the bytes `data` of a frame except the Crc byte into the variable `c` (the
    same result as `_crc_layout`; c ^ 0xFF is the CRC)."""
    return [f"{pad}{c} = {lay.crc_start}"] + [f"{pad}{c} = T[{c} ^ {data}[{i}]]" for i in range(lay.length)
                                              if i != lay.crc_byte]


def _enc_lines(lay: "_Layout", ns: dict[str, Any], vals: Sequence[str], counter: str, p: str, fail: str,
               pad: str) -> tuple[list[str], str]:
    """The straight-line encoding of one frame from the value expressions `vals` (the payload's
    signals in order) and `counter`: lines that check and convert them (`fail` on any check), and the
    expression of the frame's bytes. `p` prefixes the local names and the constants put into `ns`
    (several frames in one function)."""
    lines = [f"{pad}if type({counter}) is not int or not 0 <= {counter} < 16:", f"{pad}    {fail}"]
    if vals:
        lines.append(f"{pad}if not ({' and '.join(f'isfinite({v})' for v in vals)}):")
        lines.append(f"{pad}    {fail}")
    for i, (sig, v) in enumerate(zip(lay.payload_sigs, vals)):
        S, O, C, L, H = (f"{p}{k}{i}" for k in "SOCLH")
        r = f"{p}r{i}"
        ns[S], ns[O], ns[C], ns[L], ns[H] = sig.scale, sig.offset, sig.choices, sig.lo, sig.hi
        if sig.kind == "identity":
            lines.append(f"{pad}{r} = round({v})")
        elif sig.kind == "linear":
            lines.append(f"{pad}{r} = round(({v} - {O}) / {S})")
        else:  # linear_int: exact when the scale divides
            lines.append(f"{pad}{p}d{i} = {v} - {O}")
            lines.append(f"{pad}{p}q{i}, {p}m{i} = divmod({p}d{i}, {S})")
            lines.append(f"{pad}{r} = round({p}q{i} if {p}m{i} == 0 else {p}d{i} / {S})")
        cond = f"({v} < {L} or {v} > {H})"
        if sig.choices:
            cond = f"({cond} and {r} not in {C})"
        lines.append(f"{pad}if {cond} or {r} < {sig.raw_lo} or {r} > {sig.raw_hi}:")
        lines.append(f"{pad}    {fail}")
    word = [f"({counter} << {lay.counter_shift})"] + [f"(({p}r{i} & {sig.mask}) << {sig.shift})"
                                                       for i, sig in enumerate(lay.payload_sigs)]
    lines.append(f"{pad}{p}w = {' | '.join(word)}")
    lines.append(f"{pad}{p}b = {p}w.to_bytes({lay.length}, 'little')")
    lines += _crc_lines(lay, f"{p}b", f"{p}c", pad)
    return lines, f"({p}w | (({p}c ^ 0xFF) << {8 * lay.crc_byte})).to_bytes({lay.length}, 'little')"


def _compile_layout(lay: "_Layout"):
    """Straight-line Python for one frame layout (the same expressions as `Codec.encode_frame` /
    `decode_frame`'s loops, unrolled with the layout's constants): `enc(values, counter)` returns
    the frame's bytes, `dec(data)` the signal values, or None whenever any check fails, and the
    caller then runs the general path, which raises the exact FrameError (or falls to cantools).
    The scaled -> raw rounding is cantools' `numeric_scaled_to_raw` of the signal's conversion,
    written out (`_Signal.to_raw`)."""
    ns: dict[str, Any] = {"T": _J1850, "isfinite": math.isfinite}
    # exactly the payload's signals: as many as it has and each of them there (a missing one raises
    # KeyError below; an unknown one then leaves one missing); a value of another type than a
    # number raises in the checks
    vals = [f"v{i}" for i in range(len(lay.payload_sigs))]
    body, data = _enc_lines(lay, ns, vals, "counter", "", "return None", "        ")
    enc = ["def enc(values, counter):",
           f"    if len(values) != {len(lay.payload_sigs)}:",
           "        return None",
           "    try:"]
    enc += [f"        v{i} = values[{sig.name!r}]" for i, sig in enumerate(lay.payload_sigs)]
    enc += body
    enc.append("    except Exception:")
    enc.append("        return None")
    enc.append(f"    return {data}")

    dec = ["def dec(data):", "    w = int.from_bytes(data, 'little')"]
    dec += _crc_lines(lay, "data")
    dec.append(f"    if data[{lay.crc_byte}] != c ^ 0xFF:")
    dec.append("        return None")
    items = []
    for i, sig in enumerate(lay.signals):
        ns[f"DS{i}"], ns[f"DO{i}"], ns[f"DL{i}"], ns[f"DH{i}"] = sig.scale, sig.offset, sig.dec_lo, sig.dec_hi
        dec.append(f"    r = (w >> {sig.shift}) & {sig.mask}" if sig.shift else f"    r = w & {sig.mask}")
        if sig.sign_bit:
            dec.append(f"    if r & {sig.sign_bit}:")
            dec.append(f"        r -= {sig.span}")
        dec.append(f"    d{i} = r * DS{i} + DO{i}")
        # the range check, unless every raw value passes it: r * scale + offset is monotonic in r, so
        # the two ends of the raw range, in the same operations, bound every decoded value
        ends = (sig.raw_lo * sig.scale + sig.offset, sig.raw_hi * sig.scale + sig.offset)
        if not (min(ends) >= sig.dec_lo and max(ends) <= sig.dec_hi):
            dec.append(f"    if d{i} < DL{i} or d{i} > DH{i}:")
            dec.append("        return None")
        items.append(f"{sig.name!r}: d{i}")
    dec.append(f"    return {{{', '.join(items)}}}")
    src = "\n".join(enc + [""] + dec) + "\n"
    exec(compile(src, f"<codec {lay.name}>", "exec"), ns)
    return ns["enc"], ns["dec"]


def _compile_group(lays: Sequence["_Layout"], fields: Sequence[Sequence[int]], n_args: int):
    """`enc_group(counters, a0, a1, ...)`: the frames of `lays` in one straight line, frame k's
    payload signals from the arguments `fields[k]` (indices into a0, a1, ...) and its alive counter
    counters[name] (FrameSender.counters, each advanced by one when every frame was encoded); a
    list of (frame id, bytes), or None when any check of any frame fails (nothing advanced: the
    caller then encodes frame by frame, which raises the exact FrameError). The same lines as each
    layout's `enc` (`_enc_lines`)."""
    ns: dict[str, Any] = {"T": _J1850, "isfinite": math.isfinite}
    args = [f"a{i}" for i in range(n_args)]
    src = [f"def enc_group(counters, {', '.join(args)}):", "    try:"]
    src += [f"        n{k} = counters[{lay.name!r}]" for k, lay in enumerate(lays)]
    out = []
    for k, (lay, idx) in enumerate(zip(lays, fields)):
        body, data = _enc_lines(lay, ns, [args[i] for i in idx], f"n{k}", f"f{k}_", "return None", "        ")
        src += body
        src.append(f"        f{k}_data = {data}")
        out.append(f"({lay.frame_id}, f{k}_data)")
    src.append("    except Exception:")
    src.append("        return None")
    src += [f"    counters[{lay.name!r}] = (n{k} + 1) % {COUNTER_MODULUS}" for k, lay in enumerate(lays)]
    src.append(f"    return [{', '.join(out)}]")
    exec(compile("\n".join(src) + "\n", f"<codec group {'+'.join(lay.name for lay in lays)}>", "exec"), ns)
    return ns["enc_group"]


def _crc_layout(lay: "_Layout", data: bytes | bytearray) -> int:
    t = _J1850
    crc = lay.crc_start
    i = lay.crc_byte
    for b in (data[1:] if i == 0 else data[:i] + data[i + 1:]):
        crc = t[crc ^ b]
    return crc ^ 0xFF


CODEC_CACHE_FORMAT = 1


def _cache_file(dbc_bytes: bytes) -> Path | None:
    """Where the layouts parsed from a DBC are kept: `~/.cache/driftgate/codec/` (`DRIFTGATE_CACHE_DIR`
    overrides the root, `DRIFTGATE_NO_CACHE=1` skips it), keyed by the DBC's bytes, this module's
    source and the installed cantools (parsing is cantools'; the compiled layouts are data)."""
    if os.environ.get("DRIFTGATE_NO_CACHE", "0") not in ("", "0"):
        return None
    import hashlib
    from importlib.util import find_spec

    h = hashlib.sha256(f"{CODEC_CACHE_FORMAT}".encode())
    h.update(dbc_bytes)
    h.update(Path(__file__).read_bytes())
    spec = find_spec("cantools")
    if spec is None or spec.origin is None:
        return None
    st = os.stat(spec.origin)
    h.update(f"{spec.origin} {st.st_size} {st.st_mtime_ns}".encode())
    base = os.environ.get("DRIFTGATE_CACHE_DIR")
    root = Path(base) if base else Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "driftgate"
    return root / "codec" / f"{h.hexdigest()[:32]}.json"


def _load_specs(dbc_path: Path) -> list[dict[str, Any]]:
    """The plain data of every message of the DBC: from the cache, or parsed by cantools (strict) and
    stored. A start-up then needs neither cantools' import nor its parse (~80 ms)."""
    raw = dbc_path.read_bytes()
    path = _cache_file(raw)
    if path is not None:
        try:
            cached = json.loads(path.read_text())
            if cached.get("format") == CODEC_CACHE_FORMAT:
                return cached["messages"]
        except (OSError, ValueError, AttributeError):
            pass
    import cantools

    db = cantools.database.load_file(str(dbc_path), strict=True)
    specs = [_message_spec(msg, dbc_path) for msg in db.messages]
    if path is not None:
        tmp = path.with_name(f".{path.name}.{os.getpid()}")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps({"format": CODEC_CACHE_FORMAT, "dbc": str(dbc_path), "messages": specs}))
            os.replace(tmp, path)
        except OSError:
            tmp.unlink(missing_ok=True)
    return specs


class Codec:
    """Encode/decode the frames of a DBC with E2E protection (see module docstring)."""

    def __init__(self, dbc_path: str | Path = DEFAULT_DBC, *, command_sender: str = "GATEWAY"):
        self.dbc_path = Path(dbc_path)
        self._db = None
        self.command_sender = command_sender
        specs = _load_specs(self.dbc_path)
        self._layout = {spec["name"]: _Layout(spec, self) for spec in specs}
        self._layout_by_id = {lay.frame_id: lay for lay in self._layout.values()}

    @property
    def db(self):
        """cantools' database of the DBC (loaded on first use: the fast paths never need it)."""
        if self._db is None:
            import cantools

            self._db = cantools.database.load_file(str(self.dbc_path), strict=True)
        return self._db

    @property
    def names(self) -> list[str]:
        """Every frame of the DBC, in its order."""
        return list(self._layout)

    # -- lookups
    def _lay(self, name_or_id: str | int) -> _Layout:
        lay = self._layout.get(name_or_id) if isinstance(name_or_id, str) else self._layout_by_id.get(name_or_id)
        if lay is None:
            raise FrameError(UNKNOWN_ID, f"no frame {name_or_id!r} in the DBC") from None
        return lay

    def message(self, name_or_id: str | int):
        """cantools' Message (loads cantools)."""
        return self._lay(name_or_id).msg

    def frame_id(self, name: str) -> int:
        return self._lay(name).frame_id

    def is_command(self, name: str) -> bool:
        return self.command_sender in self._lay(name).senders

    def command_names(self) -> list[str]:
        return [n for n, lay in self._layout.items() if self.command_sender in lay.senders]

    def feedback_names(self) -> list[str]:
        return [n for n, lay in self._layout.items() if self.command_sender not in lay.senders]

    def payload_signals(self, name: str) -> list[str]:
        """Signals of a frame other than Crc/AliveCounter (what callers provide)."""
        return list(self._lay(name).payload_names)

    def frame_crc(self, name: str, data: bytes | bytearray) -> int:
        """CRC of an encoded frame: over the frame id's low byte + every byte but the Crc byte."""
        lay = self._layout.get(name) if isinstance(name, str) else None
        if lay is None:
            lay = self._layout[self.message(name).name]
        return _crc_layout(lay, data)

    # -- encode
    def encode_frame(self, name: str, values: Mapping[str, float], counter: int) -> bytes:
        """Encode any frame (commands, and feedback for the ECU emulation)."""
        lay = self._layout.get(name)
        if lay is not None and lay.enc is not None:
            data = lay.enc(values, counter)
            if data is not None:
                return data
        return self._encode_checked(lay, name, values, counter)

    def _encode_checked(self, lay: "_Layout | None", name: str, values: Mapping[str, float], counter: int) -> bytes:
        """The general path: every check with its FrameError (and cantools for other layouts)."""
        if lay is None:
            raise FrameError(UNKNOWN_ID, f"no frame {name!r} in the DBC") from None
        if lay.payload != values.keys():
            got = set(values)
            raise FrameError(BAD_SIGNALS, f"missing {sorted(lay.payload - got)}, unknown {sorted(got - lay.payload)}",
                             lay.name)
        for k, v in values.items():
            try:
                ok = math.isfinite(v)
            except TypeError:
                raise FrameError(BAD_SIGNALS, f"{k}={v!r} is not a number", lay.name) from None
            if not ok:
                raise FrameError(NON_FINITE, f"{k}={v!r}", lay.name)
        if not 0 <= int(counter) < COUNTER_MODULUS or int(counter) != counter:
            raise FrameError(COUNTER, f"alive counter {counter!r} outside 0..15", lay.name)
        if not lay.fast:
            return self._encode_cantools(lay, values, int(counter))
        word = int(counter) << lay.counter_shift  # Crc = 0 while the CRC is computed
        for sig in lay.payload_sigs:
            v = values[sig.name]
            raw = sig.to_raw(v)
            if (v < sig.lo or v > sig.hi) and raw not in sig.choices:
                raise FrameError(OUT_OF_RANGE, f"{sig.name}={v} outside [{sig.lo}, {sig.hi}]", lay.name)
            if raw < sig.raw_lo or raw > sig.raw_hi:
                raise FrameError(OUT_OF_RANGE, f"{sig.name}={v}: raw {raw} does not fit {sig.length} bits", lay.name)
            word |= (raw & sig.mask) << sig.shift
        raw_bytes = bytearray(word.to_bytes(lay.length, "little"))
        raw_bytes[lay.crc_byte] = _crc_layout(lay, raw_bytes)
        return bytes(raw_bytes)

    def _encode_cantools(self, lay: _Layout, values: Mapping[str, float], counter: int) -> bytes:
        data: dict[str, Any] = dict(values)
        data[COUNTER_SIGNAL] = counter
        data[CRC_SIGNAL] = 0
        import cantools

        try:
            raw = bytearray(lay.msg.encode(data, scaling=True, padding=False, strict=True))
        except cantools.database.EncodeError as exc:
            raise FrameError(OUT_OF_RANGE, str(exc), lay.name) from exc
        # Crc is one whole unsigned byte (checked in __init__): setting it through the signal and
        # encoding again gives exactly these bytes with that one byte replaced
        raw[lay.crc_byte] = _crc_layout(lay, raw)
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
        lay = self._layout_by_id.get(arbitration_id)
        if lay is None:
            raise FrameError(UNKNOWN_ID, f"id 0x{arbitration_id:X}")
        if bool(is_extended) != lay.extended:
            raise FrameError(EXTENDED_MISMATCH, f"is_extended={is_extended}", lay.name)
        if type(data) is not bytes:
            data = bytes(data)
        if len(data) != lay.length:
            raise FrameError(WRONG_LENGTH, f"{len(data)} bytes, expected {lay.length}", lay.name)
        if lay.dec is not None:
            values = lay.dec(data)
            if values is not None:
                return lay.name, values
        crc = data[lay.crc_byte]
        want = _crc_layout(lay, data)
        if crc != want:
            raise FrameError(BAD_CRC, f"crc 0x{crc:02X}, expected 0x{want:02X}", lay.name)
        if not lay.fast:
            return lay.name, self._decode_cantools(lay, data)
        word = int.from_bytes(data, "little")
        values: dict[str, Any] = {}
        for sig in lay.signals:
            raw = (word >> sig.shift) & sig.mask
            if raw & sig.sign_bit:
                raw -= sig.span
            v = raw * sig.scale + sig.offset  # cantools' raw_to_scaled, the same expression
            if v < sig.dec_lo or v > sig.dec_hi:
                raise FrameError(OUT_OF_RANGE, f"{sig.name}={v} outside [{sig.lo}, {sig.hi}]", lay.name)
            values[sig.name] = v
        return lay.name, values

    def _decode_cantools(self, lay: _Layout, data: bytes) -> dict[str, Any]:
        import cantools

        msg = lay.msg
        try:
            values = msg.decode(data, decode_choices=False, scaling=True, allow_truncated=False)
        except cantools.database.DecodeError as exc:  # pragma: no cover - length checked above
            raise FrameError(WRONG_LENGTH, str(exc), lay.name) from exc
        for sig in msg.signals:
            v = values[sig.name]
            tol = 0.5 * abs(sig.scale)
            if (sig.minimum is not None and v < sig.minimum - tol) or (
                sig.maximum is not None and v > sig.maximum + tol
            ):
                raise FrameError(OUT_OF_RANGE, f"{sig.name}={v} outside [{sig.minimum}, {sig.maximum}]", lay.name)
        return dict(values)


class FrameReceiver:
    """Decode + alive-counter check per frame id (what the gateway and the ECU emulation use).

    `receive` returns (name, values) or raises FrameError; rejections are counted by reason in
    `errors`."""

    def __init__(self, codec: Codec, *, max_delta: int = 2, sync_frames: int = 1):
        self.codec = codec
        self.counters = {n: CounterCheck(max_delta, sync_frames) for n in codec.names}
        self.errors: dict[str, int] = {}

    def receive(self, arbitration_id: int, data: bytes, *, is_extended: bool = False) -> tuple[str, dict[str, float]]:
        # the usual frame, inline: a known id, its length, a good CRC, values in range, the next
        # counter (CounterCheck.check's "ok" case, the same state change); anything else below
        lay = self.codec._layout_by_id.get(arbitration_id)
        if (lay is not None and lay.dec is not None and type(data) is bytes and len(data) == lay.length
                and not is_extended and not lay.extended):
            values = lay.dec(data)
            if values is not None:
                chk = self.counters[lay.name]
                last = chk.last
                if last is not None and chk._sync_left == 0:
                    counter = values[COUNTER_SIGNAL]
                    delta = (counter - last) % chk.modulus
                    if 0 < delta <= chk.max_delta and 0 <= counter < chk.modulus:
                        chk.last = counter
                        chk.lost += delta - 1
                        return lay.name, values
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
        self.counters = {n: 0 for n in codec.names}
        self._groups: dict[tuple, Any] = {}  # encode_group's compiled groups (False: not covered)

    def encode_group(self, frames: tuple[tuple[str, tuple[str, ...]], ...],
                     values: Sequence[float]) -> list[tuple[int, bytes]] | None:
        """The frames `frames` = ((name, (signal, ...)), ...) in one straight line, each signal's
        value from `values` by the position of the signal's first appearance in `frames` (a signal
        several frames carry is one value): the same bytes and counters as `encode` frame by frame.
        None when any check of any frame fails: nothing is counted then, and the caller encodes frame
        by frame (`encode`, which raises each frame's FrameError)."""
        fn = self._groups.get(frames)
        if fn is None:
            fn = self._groups[frames] = self._compile(frames)
        return fn(self.counters, *values) if fn else None

    def _compile(self, frames: tuple):
        order: dict[str, int] = {}
        for _, sigs in frames:
            for sig in sigs:
                order.setdefault(sig, len(order))
        lays = [self.codec._layout.get(name) for name, _ in frames]
        if not all(lay is not None and lay.enc is not None and len(sigs) == len(lay.payload_sigs)
                   and set(sigs) == lay.payload for lay, (_, sigs) in zip(lays, frames)):
            return False  # a layout the straight line does not cover: always frame by frame
        return _compile_group(lays, [[order[sig.name] for sig in lay.payload_sigs] for lay in lays], len(order))

    def encode(self, name: str, values: Mapping[str, float]) -> tuple[int, bytes]:
        """(arbitration id, data); the counter advances only when encoding succeeded."""
        counter = self.counters[name]
        lay = self.codec._layout[name]
        if lay.enc is not None:  # Codec.encode_frame's straight line, inline
            data = lay.enc(values, counter)
            if data is not None:
                self.counters[name] = (counter + 1) % COUNTER_MODULUS
                return lay.frame_id, data
        data = self.codec.encode_frame(name, values, counter)
        self.counters[name] = (counter + 1) % COUNTER_MODULUS
        return self.codec._layout[name].frame_id, data



def send_frames(bus, frames: Iterable[tuple[int, bytes]], t_ns: int | None = None) -> tuple[int, int]:
    """Send encoded (arbitration id, data) classic frames on the python-can `bus`, in order; a frame
    the bus refuses is skipped. `t_ns`: the sender's clock, as the frames' timestamp (a bus that
    preserves timestamps, like the Zenoh bus of the services, carries it). Returns (sent, failed)."""
    import can  # python-can: only where frames meet a bus (the lockstep simulator has none)

    sent = failed = 0
    classic = getattr(bus, "send_classic", None)  # the services' Zenoh bus: no can.Message per frame
    if classic is not None:
        for fid, data in frames:
            try:
                classic(fid, data, 0 if t_ns is None else t_ns)
                sent += 1
            except can.CanError:
                failed += 1
        return sent, failed
    ts = 0.0 if t_ns is None else t_ns * 1e-9
    for fid, data in frames:
        try:
            bus.send(can.Message(timestamp=ts, arbitration_id=fid, data=data, is_extended_id=False))
            sent += 1
        except can.CanError:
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
