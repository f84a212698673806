"""`python -m driftgate.bus.router`: the car's Zenoh router, and the relay between the services'
mesh and everyone else.

Two Zenoh sessions in one process:

- the router (`--listen`, e.g. tcp/127.0.0.1:7447): Zenoh's default transport, so any client
  with Zenoh's default configuration (a trackside laptop, `z_sub`, a python-can tool on the
  Zenoh bus, the monitor, `up --sim --clock wall`'s supervisor) joins it and receives every
  message. Its transmit queues are deepened (`session.config_dict`'s `tx_queue`) so a burst of
  CAN frames never overflows them;
- a peer in the services' mesh (`--mesh`, e.g. tcp/127.0.0.1:7449): Zenoh's low-latency
  transport, like the services, which link to it and to each other directly (bus/session.py).

A Zenoh link only carries data when both ends use the same transport (measured: a default client
of a low-latency router receives 0.5-20 % of the messages, and vice versa), hence the relay:
every `drift/**` sample from the mesh is re-published on the router, untouched (the payload's
bytes, one put per sample, in the Zenoh callback), except the simulated clock's acknowledgements
(`sim/ack/*`: the lockstep protocol's chatter, for the time master only); from the router into the mesh only the keys
whose owner in the key table sits off the mesh (`keys.INBOUND_PUBLISHERS`: the operator's arming
key and its heartbeat), so the trackside is read-only by construction: nothing else an outside
session publishes reaches the car.

The car never waits for an observer: the services write to the relay's mesh link from Zenoh's
own threads (a stopped relay process was measured not to stall the mesh), and the router drops,
rather than blocks, on a client that does not keep up (Zenoh's default congestion control for
puts); each message carries a `seq`, so such a client sees and counts its own gaps.

Stops on SIGTERM/SIGINT and with its parent under `driftgate up` (PR_SET_PDEATHSIG). On the car
this is the systemd unit `driftgate-router.service` (Type=notify): READY=1 once both sessions are
open — listening on every `--listen` and `--mesh` endpoint — and the relay's subscriptions are
declared; WATCHDOG=1 from the main loop while the relay's sender thread is alive; STOPPING=1 on
SIGTERM/SIGINT.
"""

from __future__ import annotations

import argparse
import collections
import gc
import os
import signal
import sys
import threading
import time

import zenoh

from driftgate.bus import acl, keys
from driftgate.bus import log as _log
from driftgate.bus import sdnotify
from driftgate.bus import session as zs
from driftgate.bus.service import die_with_parent

log = _log.get("router")


RELAY_QUEUE = 20_000  # samples between the mesh and the router (~10 s of the car's traffic)
RELAY_QUEUE_BYTES = 4 << 20  # and at most this much of them (payloads plus ~100 B of bookkeeping each)
_ENTRY_OVERHEAD = 100  # a queued entry's tuple, bytes header and key reference, roughly


class Relay:
    """Forwards samples between the mesh session and the router session (see the module docstring).

    Outward, the mesh's Zenoh callback only appends the sample to a bounded queue; a thread of its
    own puts them on the router. So nothing the router side does (a client that does not keep up,
    this process's GIL) can hold up the callback that drains the mesh's links: the services'
    low-latency writes to this process never wait. When the queue is full — `queue_size` samples or
    `queue_bytes` of them — the oldest samples are dropped and counted (`dropped`); the router's own
    queues drop rather than wait, too. The queue holds copies of the payloads' bytes, not Zenoh's
    buffers (a zero-copy payload can pin the whole receive batch it arrived in), so its memory is
    bounded by `queue_bytes` whatever arrives: measured, a starved sender thread under a flood of
    garbage from a mesh peer grew the process by 60 MB when the queue held the samples' payloads."""

    def __init__(self, mesh: zenoh.Session, router: zenoh.Session, queue_size: int = RELAY_QUEUE,
                 queue_bytes: int = RELAY_QUEUE_BYTES):
        self.mesh, self.router = mesh, router
        self.out = 0
        self.inbound = 0
        self.dropped = 0
        self._out_pubs: dict[str, object] = {}
        self._in_pubs: dict[str, object] = {}
        self._lock = threading.Lock()
        self._queue: collections.deque = collections.deque()
        self._queue_size, self._queue_bytes = queue_size, queue_bytes
        self._bytes = 0  # what the queue holds, by the entry cost below (under _qlock)
        self._qlock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._sender = threading.Thread(target=self._send_loop, name="relay-out", daemon=True)
        self._sender.start()
        # every key of the table but the lockstep protocol's acks (one subscription per entry, so the
        # acks never even reach this process)
        self._subs = [mesh.declare_subscriber(f"{keys.PREFIX}/*/{spec.name}", self._outward,
                                              allowed_origin=zenoh.Locality.REMOTE)
                      for spec in keys.KEYS.values() if spec.name != "sim/ack/*"]
        for owner in keys.INBOUND_PUBLISHERS:
            for spec in keys.published_by(owner):
                name = spec.name.replace("/*", f"/{owner}") if spec.is_family else spec.name
                self._subs.append(router.declare_subscriber(f"{keys.PREFIX}/*/{name}", self._inward,
                                                            allowed_origin=zenoh.Locality.REMOTE))

    @staticmethod
    def _pub(session, table: dict, key: str, express: bool):
        p = table.get(key)
        if p is None:
            p = table[key] = session.declare_publisher(key, express=express)
        return p

    def _outward(self, sample) -> None:
        payload = sample.payload.to_bytes()
        cost = len(payload) + _ENTRY_OVERHEAD
        q = self._queue
        with self._qlock:
            while q and (len(q) >= self._queue_size or self._bytes + cost > self._queue_bytes):
                self._bytes -= q.popleft()[2]
                self.dropped += 1
            q.append((str(sample.key_expr), payload, cost))
            self._bytes += cost
        self._wake.set()

    def _send_loop(self) -> None:
        # the process may run SCHED_FIFO (so the mesh's links are drained at once, in Zenoh's
        # threads); this thread's work towards the clients never outranks the plant: it runs on the
        # normal scheduler whatever the process does (measured: a relay sending at FIFO 24 beside
        # the plant's FIFO 20 delayed the plant's wake-ups by 11-19 ms)
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except (OSError, AttributeError):
            pass
        q = self._queue
        while not self._stop.is_set():
            self._wake.wait(0.5)
            self._wake.clear()
            while q:
                try:
                    with self._qlock:
                        key, payload, cost = q.popleft()
                        self._bytes -= cost
                    # batched (not express) towards the clients: a transmit queue of 16 batches
                    # then holds hundreds of messages, and rides out a client's hiccup
                    self._pub(self.router, self._out_pubs, key, False).put(payload)
                    self.out += 1
                except IndexError:
                    break
                except Exception:  # a closed session at shutdown, a refused put: never the car's problem
                    pass

    def _inward(self, sample) -> None:
        try:
            with self._lock:
                self._pub(self.mesh, self._in_pubs, str(sample.key_expr), True).put(sample.payload)
                self.inbound += 1
        except Exception:
            pass

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass
        self._stop.set()
        self._wake.set()
        self._sender.join(timeout=5.0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m driftgate.bus.router", description=__doc__.splitlines()[0])
    p.add_argument("--listen", action="append", required=True, metavar="ENDPOINT",
                   help="router endpoint for clients (Zenoh's default transport), e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--mesh", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint the services' low-latency mesh links to, e.g. tcp/127.0.0.1:7449 (repeatable; "
                        "none: a plain router)")
    p.add_argument("--allow-non-loopback", action="store_true", help="permit endpoints off 127.0.0.1 (the car)")
    p.add_argument("--secrets", default="", metavar="DIR",
                   help="credentials directory (bus/acl.py, `driftgate secrets`): clients must authenticate "
                        "against router.users, the mesh against mesh.users, and both sessions apply the ACL "
                        "derived from the key table (the car; without it the router is open)")
    p.add_argument("--vehicle", default=keys.DEFAULT_VEHICLE, help="vehicle key chunk the ACL is written for")
    p.add_argument("--sched-priority", type=int, default=0,
                   help="SCHED_FIFO priority (0: normal), so the mesh's links are drained at once")
    p.add_argument("--cpus", default="", help="CPU affinity, e.g. 0 or 0,1")
    args = p.parse_args(argv)
    for ep in args.listen + args.mesh:
        try:
            zs.check_endpoint(ep, allow_non_loopback=args.allow_non_loopback)
        except zs.ConfigError as exc:
            _log.error_line(str(exc))
            return 2
    router_sec: dict = {}
    mesh_sec: dict = {}
    if args.secrets:
        try:
            keys.key(args.vehicle, "ins/state")
            from driftgate.bus.service import ZenohSection, zenoh_security

            router_sec = {"auth": acl.auth_section(acl.Secrets(args.secrets), acl.RELAY, "router"),
                          "access_control": acl.router_access_control(args.vehicle)}
            # the relay's mesh session is a mesh member like the services
            mesh_sec = zenoh_security(ZenohSection(mode="peer", identity=acl.RELAY, secrets=args.secrets),
                                      args.vehicle)
        except (acl.SecretsError, ValueError) as exc:
            _log.error_line(f"router: --secrets: {exc}")
            return 2
    stop = threading.Event()
    status_next = [0.0]
    die_with_parent()
    if args.sched_priority or args.cpus:
        from driftgate.bus.service import RealtimeSection, apply_realtime

        try:
            cpus = [int(c) for c in args.cpus.split(",") if c.strip()]
        except ValueError:
            _log.error_line(f"--cpus {args.cpus!r}: expected CPU numbers, e.g. 0,1")
            return 2
        said = apply_realtime(RealtimeSection(sched_priority=args.sched_priority, cpus=cpus))
        (log.warning if "refused" in said else log.info)("%s", said)
    notifier = sdnotify.process_notifier()
    keepalive = sdnotify.Keepalive(notifier)

    def on_signal(signum, _frame) -> None:
        stop.set()
        notifier.stopping(f"router: stopping ({signal.Signals(signum).name})")

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, on_signal)
    mesh = relay = None
    try:
        # a client that does not keep up: drop at once rather than hold the relay's sender
        router = zs.open_session("router", listen=args.listen, allow_non_loopback=args.allow_non_loopback,
                                 lowlatency=False, drop_wait_us=0, **router_sec)
        if args.mesh:
            mesh = zs.open_session("peer", listen=args.mesh, allow_non_loopback=args.allow_non_loopback,
                                   lowlatency=True, **mesh_sec)
    except Exception as exc:  # e.g. the port is taken
        _log.error_line(f"router: {exc}")
        return 1
    if mesh is not None:
        relay = Relay(mesh, router)
        keepalive.checks.append(relay._sender.is_alive)
    gc.collect()
    gc.freeze()
    said = f"listening on {', '.join(args.listen)}" + (f"; relaying the mesh on {', '.join(args.mesh)}"
                                                        if args.mesh else "") \
        + ("; authentication and access control on" if args.secrets else "")
    notifier.ready(f"router: {said}")  # both sessions listen, the relay's subscriptions are declared
    log.info("%s", said)
    try:
        while not stop.wait(0.5 if not keepalive.enabled else min(0.5, keepalive.period_ns * 1e-9 / 2)):
            keepalive.tick(time.monotonic_ns())
            if relay is not None and notifier.enabled and time.monotonic() >= status_next[0]:
                status_next[0] = time.monotonic() + 5.0
                notifier.status(f"router: relayed {relay.out} out ({relay.dropped} dropped), {relay.inbound} in")
    finally:
        notifier.stopping("router: stopping")
        if relay is not None:
            relay.close()
            log.info("relayed %d messages out (%d dropped), %d in", relay.out, relay.dropped, relay.inbound)
            mesh.close()
        router.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
