"""`driftgate record --out DIR`: record a drive, read-only, never in the control path.

A client of the car's router (like the monitor: it subscribes and publishes nothing) writes

- `DIR/drive.mcap`: every `drift/<vehicle>/**` message, one MCAP channel per key (its topic the
  full key), each with its schema (JSON Schema from msgspec, schema encoding `jsonschema`) and
  the payload as it travelled (message encoding `msgpack`); `log_time` is the recorder's
  arrival time (CLOCK_REALTIME), `publish_time` the message's own `t_ns` (its sender's clock),
  `sequence` its `seq`;
- `DIR/can.asc`: the CAN bus (`can/<bus>` frames) in Vector's ASC format, through python-can's
  own writer (timestamps: the frames' `t_ns`);
- `DIR/ncom.bin`: the INS's raw NCOM datagrams as the estimator took them (`ins/ncom`), each
  record `<u64 arrival t_ns><u16 length><bytes>` (little-endian), readable with `read_ncom`;
- `DIR/recording.json` at the end: what was recorded, dropped and refused, per key.

Bounded and crash-safe: Zenoh's callbacks only append to a bounded queue (full: the sample is
dropped and counted, the car never waits for the recorder); one thread writes, and every second
flushes and fsyncs the three files. The MCAP is written unchunked, so its records are on disk as
they come: a drive cut off by a power loss keeps everything up to the last second (the summary
at the end of the MCAP is then missing; `mcap`'s readers read the records without it, as
`read_mcap` does). Payloads that do not decode as their key's type are counted and not written
(a recording holds what the car's services would have taken).
"""

from __future__ import annotations

import collections
import json
import os
import signal
import struct
import threading
import time
from pathlib import Path
from typing import Any, Iterator

import msgspec

from driftgate.bus import keys
from driftgate.bus import messages as m

MCAP_FILE = "drive.mcap"
CAN_FILE = "can.asc"
NCOM_FILE = "ncom.bin"
SUMMARY_FILE = "recording.json"
QUEUE_SIZE = 200_000  # ~1 min of the car's traffic
FLUSH_PERIOD_S = 1.0
RX_CHANNEL = 50_000  # samples Zenoh's receive thread may hold for the reader (~25 s of the car's traffic)
_NCOM_HEADER = struct.Struct("<QH")


def read_ncom(path: str | Path) -> list[tuple[int, bytes]]:
    """The (arrival t_ns, datagram) records of an ncom.bin, in order; a record cut off at the end
    (a power loss mid-write) is left out."""
    data = Path(path).read_bytes()
    out, i, n = [], 0, len(data)
    while i + _NCOM_HEADER.size <= n:
        t, length = _NCOM_HEADER.unpack_from(data, i)
        j = i + _NCOM_HEADER.size
        if j + length > n:
            break
        out.append((t, data[j:j + length]))
        i = j + length
    return out


def read_mcap(path: str | Path) -> Iterator[tuple[str, str, int, int, bytes]]:
    """(topic, schema name, log_time, publish_time, payload) of every message, in file order,
    read record by record with `mcap`'s stream reader, so a file cut off (a power loss: no
    summary, a last record half written) gives everything before the cut."""
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader

    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, int]] = {}
    with open(path, "rb") as fh:
        records = StreamReader(fh, skip_magic=False, emit_chunks=False).records
        while True:
            try:
                rec = next(records)
            except StopIteration:
                return
            except Exception:  # the half-written record at the cut
                return
            if isinstance(rec, Schema):
                schemas[rec.id] = rec.name
            elif isinstance(rec, Channel):
                channels[rec.id] = (rec.topic, rec.schema_id)
            elif isinstance(rec, Message):
                topic, sid = channels.get(rec.channel_id, ("", 0))
                yield topic, schemas.get(sid, ""), rec.log_time, rec.publish_time, rec.data


class Recorder:
    """The files of one recording (see the module docstring). `on_sample` from any thread;
    `close()` once."""

    def __init__(self, out_dir: str | Path, vehicle: str = keys.DEFAULT_VEHICLE, queue_size: int = QUEUE_SIZE):
        import can
        from mcap.well_known import MessageEncoding, SchemaEncoding
        from mcap.writer import CompressionType, Writer

        self.dir = Path(out_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.vehicle = vehicle
        self._prefix = f"{keys.PREFIX}/{vehicle}/"
        self._mcap_fh = open(self.dir / MCAP_FILE, "wb")
        self._mcap = Writer(self._mcap_fh, use_chunking=False, compression=CompressionType.NONE)
        self._mcap.start(profile="", library="driftgate recorder")
        self._enc = (MessageEncoding.MessagePack, SchemaEncoding.JSONSchema)
        self._schemas: dict[type, int] = {}
        self._channels: dict[str, int] = {}
        self._can = can.ASCWriter(str(self.dir / CAN_FILE))
        self._ncom_fh = open(self.dir / NCOM_FILE, "wb")
        self._queue: collections.deque = collections.deque()
        self._max = int(queue_size)
        self._wake = threading.Event()
        self._stop = threading.Event()
        self.counts: dict[str, int] = {}
        self.received = 0  # samples delivered (queued or dropped)
        self.refused: dict[str, int] = {}  # payloads that do not decode as their key's type
        self.dropped = 0
        self.missed: dict[str, int] = {}  # sequence numbers never received, per key
        self._last_seq: dict[str, int] = {}
        self.first_ns: int | None = None
        self.last_ns: int | None = None
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self._thread.start()

    # --- any thread
    def on_sample(self, key: str, payload: bytes, t_rx_ns: int | None = None) -> None:
        self.received += 1
        if len(self._queue) >= self._max:
            self.dropped += 1
            return
        self._queue.append((key, payload, time.time_ns() if t_rx_ns is None else t_rx_ns))
        self._wake.set()

    # --- the writer thread
    def _run(self) -> None:
        next_flush = time.monotonic() + FLUSH_PERIOD_S
        while True:
            self._wake.wait(0.1)
            self._wake.clear()
            n = 0
            while self._queue:
                self._write(*self._queue.popleft())
                n += 1
                if n % 256 == 0:
                    time.sleep(0)  # let Zenoh's receive thread in
            if time.monotonic() >= next_flush:
                self._flush()
                next_flush = time.monotonic() + FLUSH_PERIOD_S
            if self._stop.is_set() and not self._queue:
                return

    def _channel(self, name: str, topic: str, typ: type) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            sid = self._schemas.get(typ)
            if sid is None:
                schema = msgspec.json.schema(typ)
                sid = self._schemas[typ] = self._mcap.register_schema(
                    name=typ.__name__, encoding=self._enc[1], data=json.dumps(schema).encode())
            spec = keys.spec(name)
            ch = self._channels[topic] = self._mcap.register_channel(
                topic=topic, message_encoding=self._enc[0], schema_id=sid,
                metadata={"publisher": spec.publisher, "rate_hz": str(spec.rate_hz)})
        return ch

    def _write(self, key: str, payload: bytes, t_rx_ns: int) -> None:
        if not key.startswith(self._prefix):
            self.refused[key] = self.refused.get(key, 0) + 1
            return
        name = key[len(self._prefix):]
        try:
            spec = keys.spec(name)
            msg = m.decode(payload, spec.type)
        except (KeyError, m.MessageError):
            self.refused[name] = self.refused.get(name, 0) + 1
            return
        seq = getattr(msg, "seq", None)
        # holes: messages the car sent that never reached the recorder (control/debug carries the
        # seq of the command it was made with: every n-th, by design)
        if seq is not None and seq > 0 and name != "control/debug":
            last = self._last_seq.get(name)
            if last is not None and seq > last + 1:
                self.missed[name] = self.missed.get(name, 0) + seq - last - 1
            self._last_seq[name] = seq
        t_msg = int(getattr(msg, "t_ns", 0) or 0)
        self._mcap.add_message(channel_id=self._channel(name, key, spec.type), log_time=t_rx_ns,
                               publish_time=max(t_msg, 0), sequence=int(getattr(msg, "seq", 0) or 0) & 0xFFFFFFFF,
                               data=payload)
        self.counts[name] = self.counts.get(name, 0) + 1
        self.first_ns = t_rx_ns if self.first_ns is None else self.first_ns
        self.last_ns = t_rx_ns
        if spec.name == "can/*":
            import can

            self._can.on_message_received(can.Message(
                timestamp=msg.t_ns * 1e-9, arbitration_id=msg.arbitration_id, data=msg.data,
                is_extended_id=msg.is_extended, dlc=msg.dlc, is_remote_frame=msg.is_remote, is_fd=msg.is_fd,
                channel=name.split("/", 1)[1]))
        elif name == "ins/ncom":
            self._ncom_fh.write(_NCOM_HEADER.pack(msg.t_ns, len(msg.data)) + msg.data)

    def _flush(self) -> None:
        for fh in (self._mcap_fh, self._ncom_fh, getattr(self._can, "file", None)):
            if fh is None:
                continue
            try:
                fh.flush()
                os.fsync(fh.fileno())
            except (OSError, ValueError):
                pass

    def close(self) -> dict[str, Any]:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=30)
        self._mcap.finish()
        self._mcap_fh.close()
        self._can.stop()
        self._ncom_fh.close()
        summary = {"vehicle": self.vehicle, "messages": dict(sorted(self.counts.items())),
                   "refused": dict(sorted(self.refused.items())), "dropped": self.dropped,
                   "missed": dict(sorted(self.missed.items())),
                   "first_rx_ns": self.first_ns, "last_rx_ns": self.last_ns,
                   "files": [MCAP_FILE, CAN_FILE, NCOM_FILE]}
        (self.dir / SUMMARY_FILE).write_text(json.dumps(summary, indent=2) + "\n")
        return summary


DRAIN_QUIET_S = 0.3  # after the stop request: keep receiving until the bus was this long silent
DRAIN_MAX_S = 3.0  # (at most this long: a live bus never falls silent)


def drain(received, quiet_s: float = DRAIN_QUIET_S, max_s: float = DRAIN_MAX_S) -> int:
    """Wait for the samples still in flight (in the router, in the sockets) when a stop is asked
    for: until `received()` has not changed for `quiet_s`, or `max_s`. `driftgate up` stops the
    services first, so the last truth rows and frames of a drive reach the recording (they were
    lost when the session closed at once). Returns the samples that came in meanwhile."""
    t0 = time.monotonic()
    n0 = last = received()
    quiet_from = t0
    while True:
        time.sleep(0.02)
        now = time.monotonic()
        n = received()
        if n != last:
            last, quiet_from = n, now
        if now - quiet_from >= quiet_s or now - t0 >= max_s:
            return n - n0


def pump_samples(rx, rec: Recorder) -> int:
    """Move the samples Zenoh's receive thread put into its channel `rx` (a FifoChannel's handler)
    to the recorder, in order, until the channel is closed and empty. Returns how many."""
    n = 0
    while True:
        try:
            s = rx.recv()  # waits without the GIL
        except Exception:  # the channel closed (the subscriber undeclared, the session closed) and empty
            return n
        rec.on_sample(str(s.key_expr), s.payload.to_bytes())
        n += 1


def run(out: str, endpoint: str, *, vehicle: str = keys.DEFAULT_VEHICLE, secrets: str = "",
        allow_non_loopback: bool = False, duration_s: float = 0.0, say=None) -> int:
    """What `driftgate record` runs: until SIGTERM / Ctrl-C (or `duration_s`); exit status."""
    from driftgate.bus import session as zs

    say = say or (lambda line: print(f"record: {line}", flush=True))
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    from driftgate.bus import acl

    try:
        security = acl.client_security(secrets, "recorder")
    except acl.SecretsError as exc:
        say(f"error: --secrets: {exc}")
        return 2
    try:
        session = zs.join_router(endpoint, stop=stop, allow_non_loopback=allow_non_loopback, **security)
    except zs.JoinError as exc:
        say(str(exc))
        return 1
    # Zenoh's receive thread never waits for the GIL: it puts each sample into a channel of Zenoh's
    # own (RX_CHANNEL samples) and a Python thread moves them to the writer's queue. With a Python
    # callback, the receive thread waited for the GIL held by the writer thread (Python's default
    # switch interval, 5 ms, was long enough for the router to drop samples to this client; at
    # 0.5 ms the receive thread once still read nothing for ~1.4 s in a full-suite run, the likeliest
    # reason a GIL holder the scheduler had preempted, and the router dropped 177 periods of every
    # key). The shorter switch interval stays: the channel's reader gets the GIL sooner.
    import sys

    import zenoh

    sys.setswitchinterval(0.0005)
    rec = Recorder(out, vehicle)
    pump = None
    try:
        sub = session.declare_subscriber(keys.wildcard(vehicle), zenoh.handlers.FifoChannel(RX_CHANNEL))
        pump = threading.Thread(target=pump_samples, args=(sub.handler, rec), name="recorder-rx", daemon=True)
        pump.start()
        say(f"recording {keys.wildcard(vehicle)} from {endpoint} into {rec.dir}")
        t_end = time.monotonic() + duration_s if duration_s > 0 else None
        while not stop.wait(0.2):
            if t_end is not None and time.monotonic() >= t_end:
                break
        drain(lambda: rec.received)
    finally:
        session.close()  # closes the channel: the reader takes what is still in it, then ends
        if pump is not None:
            pump.join(timeout=10.0)
        summary = rec.close()
    total = sum(summary["messages"].values())
    say(f"wrote {total} messages on {len(summary['messages'])} keys ({summary['dropped']} dropped, "
        f"{sum(summary['refused'].values())} refused, {sum(summary['missed'].values())} never received) to {rec.dir}")
    return 0
