"""A python-can bus carried over Zenoh: `can.Bus(interface="zenoh", channel="vehicle")`.

Registered through the `can.interface` entry point (pyproject.toml), shaped like python-can's
`can/interfaces/virtual.py`: `send`, `_recv_internal`, `shutdown`, `_detect_available_configs`.
Channel = CAN bus name; its frames travel on `drift/<vehicle>/can/<channel>` as msgpack
`CanFrame`s (bus/messages.py). Every python-can tool (can.logger, can.player, cantools' tester)
works on it unchanged; the simulator's ECU emulation sits on the other end.

Semantics:
- A bus does not receive its own frames (SocketCAN's default), `receive_own_messages=True` to
  get them; each bus tags its frames with a random sender id.
- Frames are published to other sessions only (`Locality.REMOTE`); buses sharing one session get
  each other's frames handed over in `send` directly. So a send never runs this process's own
  subscriber callback inside the Zenoh put (measured ~30 us per frame on the 2-core machine:
  the gateway sends four per command). A plain Zenoh subscriber declared on a bus's own session
  does not see that bus's frames; one in any other session does.
- Timestamps are the sender's: `time.time()` at `send` (seconds, float), or the Message's own
  timestamp with `preserve_timestamps=True` (e.g. simulation time).
- Filters are python-can's software filters (`_recv_internal` returns `(msg, False)`).
- A malformed payload on the key is counted in `rx_errors` and dropped; it never raises into
  the caller. With a bounded `rx_queue_size`, the oldest frame is dropped (`rx_overruns`).

Keyword arguments (all optional; strings from python-can config files are accepted):
`vehicle` ("amg"), `connect` / `endpoint` / `endpoints` (endpoint or comma-separated endpoints to connect to),
`listen` (endpoints to listen on), `mode` ("peer"), `allow_non_loopback` (False),
`session` (an open zenoh.Session to reuse — then not closed on shutdown),
`receive_own_messages`, `preserve_timestamps`, `rx_queue_size` (0 = unbounded), `fd`.
"""

from __future__ import annotations

import queue
import secrets
import threading
import time
from typing import Any

import can
import zenoh
from can import BusABC, CanOperationError, Message

from driftgate.bus import keys
from driftgate.bus import messages as m
from driftgate.bus import session as zs

_SHUTDOWN = object()  # wakes a blocked _recv_internal on shutdown

# Open buses per (session, key) in this process: the frames one of them sends are handed to the
# others here, since the publisher reaches remote sessions only.
_LOCAL_BUSES: dict[tuple[int, str], tuple["ZenohBus", ...]] = {}  # tuples: iterated without the lock
_LOCAL_LOCK = threading.Lock()


def _matching(publisher: Any) -> bool:
    """Publisher.matching_status is a MatchingStatus object (always truthy), despite the stub."""
    status = publisher.matching_status
    return bool(getattr(status, "matching", status))


def _flag(v: Any) -> bool:
    if isinstance(v, str):
        return v.strip().lower() in ("1", "true", "yes", "on")
    return bool(v)


class ZenohBus(BusABC):
    """python-can bus over Zenoh key `drift/<vehicle>/can/<channel>`."""

    def __init__(
        self,
        channel: Any = "vehicle",
        can_filters: can.typechecking.CanFilters | None = None,
        *,
        vehicle: str = keys.DEFAULT_VEHICLE,
        connect: Any = None,
        endpoint: Any = None,
        endpoints: Any = None,
        listen: Any = None,
        mode: str = "peer",
        allow_non_loopback: Any = False,
        session: Any = None,
        receive_own_messages: Any = False,
        preserve_timestamps: Any = False,
        rx_queue_size: Any = 0,
        fd: Any = False,
        **kwargs: Any,
    ) -> None:
        channel = "vehicle" if channel is None else str(channel)
        self.channel = channel
        self.key = keys.can_key(str(vehicle), channel)
        self.receive_own_messages = _flag(receive_own_messages)
        self.preserve_timestamps = _flag(preserve_timestamps)
        self._fd = _flag(fd)
        self._can_protocol = can.CanProtocol.CAN_FD if self._fd else can.CanProtocol.CAN_20
        self.sender_id = secrets.randbits(63) or 1
        self.rx_errors = 0
        self.rx_overruns = 0
        self.tx_count = 0
        self.rx_count = 0
        self._queue: queue.Queue[Any] = queue.Queue(int(rx_queue_size))
        self._lock = threading.Lock()
        self._open = False
        self._pub = self._sub = None
        con = zs.endpoint_list(connect) + zs.endpoint_list(endpoint) + zs.endpoint_list(endpoints)
        try:
            if session is None:
                self._session = zs.open_session(
                    mode, listen=listen, connect=con or None, allow_non_loopback=_flag(allow_non_loopback)
                )
                self._own_session = True
            else:
                self._session, self._own_session = session, False
            # express: no batching (one frame, one message: latency); default congestion control (drop
            # under congestion rather than block the sender — the receivers' counter checks see a loss)
            self._pub = self._session.declare_publisher(self.key, express=True,
                                                        allowed_destination=zenoh.Locality.REMOTE)
            self._sub = self._session.declare_subscriber(self.key, self._on_sample)
        except zs.ConfigError as exc:
            self._close_zenoh()
            raise can.CanInitializationError(str(exc)) from exc
        except Exception as exc:  # zenoh.ZError and friends
            self._close_zenoh()
            raise can.CanInitializationError(f"zenoh: {exc}") from exc
        self._open = True
        self._local_key = (id(self._session), self.key)
        with _LOCAL_LOCK:
            _LOCAL_BUSES[self._local_key] = _LOCAL_BUSES.get(self._local_key, ()) + (self,)
        self.channel_info = f"Zenoh CAN bus {self.key}"
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    # ------------------------------------------------------------------ receive side
    def _on_sample(self, sample: Any) -> None:
        """Zenoh callback thread: decode, drop own/malformed frames, enqueue. Never raises."""
        try:
            frame = m.decode(sample.payload.to_bytes(), m.CanFrame)
        except m.MessageError:
            self.rx_errors += 1
            return
        except Exception:  # never let anything escape into zenoh's thread
            self.rx_errors += 1
            return
        self._on_frame(frame)

    def _on_frame(self, frame: m.CanFrame) -> None:
        """A decoded frame from the bus (another session, a bus on this session, or our own)."""
        if frame.sender == self.sender_id and not self.receive_own_messages:
            return
        if frame.is_fd and not self._fd:
            self.rx_errors += 1  # an FD frame on a classic bus
            return
        msg = Message(
            timestamp=frame.t_ns / 1e9,  # division: 124_000_000_000 ns -> exactly 124.0
            arbitration_id=frame.arbitration_id,
            is_extended_id=frame.is_extended,
            is_remote_frame=frame.is_remote,
            is_fd=frame.is_fd,
            dlc=frame.dlc,
            data=frame.data,
            channel=self.channel,
            is_rx=frame.sender != self.sender_id,
            check=False,
        )
        self._put(msg)

    def _put(self, item: Any) -> None:
        with self._lock:
            while True:
                try:
                    self._queue.put_nowait(item)
                    self.rx_count += item is not _SHUTDOWN
                    return
                except queue.Full:
                    try:
                        self._queue.get_nowait()
                        self.rx_overruns += 1
                    except queue.Empty:
                        pass

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        self._check_if_open()
        try:
            if timeout is not None and timeout <= 0:
                item = self._queue.get_nowait()
            else:
                item = self._queue.get(block=True, timeout=timeout)
        except queue.Empty:
            return None, False
        if item is _SHUTDOWN:
            self._queue.put_nowait(_SHUTDOWN)  # keep waking other readers
            raise CanOperationError("bus was shut down")
        return item, False

    def pending(self) -> bool:
        """Whether a received frame is already waiting (not part of python-can's API)."""
        return not self._queue.empty()

    # ------------------------------------------------------------------ send side
    def send(self, msg: Message, timeout: float | None = None) -> None:
        """Publish one frame (zenoh put does not block on receivers; `timeout` is accepted for
        the python-can API and unused)."""
        self._check_if_open()
        t_ns = int(round(msg.timestamp * 1e9)) if self.preserve_timestamps else time.time_ns()
        data = bytes(msg.data or b"")
        try:
            frame = m.CanFrame(
                t_ns=t_ns,
                arbitration_id=int(msg.arbitration_id),
                data=b"" if msg.is_remote_frame else data,
                is_extended=bool(msg.is_extended_id),
                dlc=int(msg.dlc) if msg.is_remote_frame else len(data),
                is_remote=bool(msg.is_remote_frame),
                is_fd=bool(msg.is_fd),
                sender=self.sender_id,
            )
        except (ValueError, TypeError) as exc:
            raise CanOperationError(f"cannot send {msg!r}: {exc}") from exc
        if frame.is_fd and not self._fd:
            raise CanOperationError("CAN FD frame on a classic bus (open it with fd=True)")
        try:
            self._pub.put(m.encode(frame))
        except Exception as exc:
            raise CanOperationError(f"zenoh put failed: {exc}") from exc
        self.tx_count += 1
        for bus in _LOCAL_BUSES.get(self._local_key, ()):  # this session's buses, incl. ourselves
            bus._on_frame(frame)  # (our own is dropped there unless receive_own_messages)

    def send_classic(self, arbitration_id: int, data: bytes, t_ns: int) -> None:
        """`send` of a classic data frame without python-can's Message (the gateway's per-command
        path, four frames each): the same CanFrame on the wire, `t_ns` its timestamp (when the bus
        preserves timestamps)."""
        self._check_if_open()
        try:
            frame = m.CanFrame(t_ns=int(t_ns) if self.preserve_timestamps else time.time_ns(),
                               arbitration_id=int(arbitration_id), data=bytes(data), is_extended=False,
                               dlc=len(data), is_remote=False, is_fd=False, sender=self.sender_id)
        except (ValueError, TypeError) as exc:
            raise CanOperationError(f"cannot send frame 0x{arbitration_id:X}: {exc}") from exc
        try:
            self._pub.put(m.encode(frame))
        except Exception as exc:
            raise CanOperationError(f"zenoh put failed: {exc}") from exc
        self.tx_count += 1
        for bus in _LOCAL_BUSES.get(self._local_key, ()):
            bus._on_frame(frame)

    # ------------------------------------------------------------------ lifecycle
    def wait_for_peers(self, timeout: float = 5.0, poll_s: float = 0.01) -> bool:
        """Block until a subscriber in another session matches this bus's key (so a frame sent
        now is routed to it), or `timeout`; returns whether one matched. For start-up and tests.
        (The bus's own subscriber is local and would always match, hence a remote-only probe.)"""
        self._check_if_open()
        probe = self._session.declare_publisher(self.key, allowed_destination=zenoh.Locality.REMOTE)
        try:
            deadline = time.monotonic() + timeout
            while not _matching(probe):
                if time.monotonic() >= deadline:
                    return False
                time.sleep(poll_s)
            return True
        finally:
            probe.undeclare()

    def _check_if_open(self) -> None:
        if not self._open:
            raise CanOperationError("Cannot operate on a closed bus")

    def _close_zenoh(self) -> None:
        for ent in (self._sub, self._pub):
            if ent is not None:
                try:
                    ent.undeclare()
                except Exception:
                    pass
        self._sub = self._pub = None
        if getattr(self, "_own_session", False) and getattr(self, "_session", None) is not None:
            try:
                self._session.close()
            except Exception:
                pass
        self._session = None

    def shutdown(self) -> None:
        super().shutdown()
        if self._open:
            self._open = False
            with _LOCAL_LOCK:
                rest = tuple(b for b in _LOCAL_BUSES.get(self._local_key, ()) if b is not self)
                if rest:
                    _LOCAL_BUSES[self._local_key] = rest
                else:
                    _LOCAL_BUSES.pop(self._local_key, None)
            self._close_zenoh()
            self._put(_SHUTDOWN)

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        return []
