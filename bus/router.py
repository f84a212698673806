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
this is the systemd unit `driftgate-router.service`.
"""

from __future__ import annotations

import argparse
import gc
import signal
import sys
import threading

import zenoh

from driftgate.bus import keys
from driftgate.bus import session as zs
from driftgate.bus.service import die_with_parent


class Relay:
    """Forwards samples between the mesh session and the router session (see the module docstring)."""

    def __init__(self, mesh: zenoh.Session, router: zenoh.Session):
        self.mesh, self.router = mesh, router
        self.out = 0
        self.inbound = 0
        self._out_pubs: dict[str, object] = {}
        self._in_pubs: dict[str, object] = {}
        self._lock = threading.Lock()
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
        try:
            with self._lock:
                # batched (not express) towards the clients: a transmit queue of 16 batches then
                # holds hundreds of messages, not 16, and rides out a client's scheduling hiccup
                self._pub(self.router, self._out_pubs, str(sample.key_expr), False).put(sample.payload)
                self.out += 1
        except Exception:  # never raise into zenoh's thread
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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m driftgate.bus.router", description=__doc__.splitlines()[0])
    p.add_argument("--listen", action="append", required=True, metavar="ENDPOINT",
                   help="router endpoint for clients (Zenoh's default transport), e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--mesh", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint the services' low-latency mesh links to, e.g. tcp/127.0.0.1:7449 (repeatable; "
                        "none: a plain router)")
    p.add_argument("--allow-non-loopback", action="store_true", help="permit endpoints off 127.0.0.1 (the car)")
    args = p.parse_args(argv)
    for ep in args.listen + args.mesh:
        try:
            zs.check_endpoint(ep, allow_non_loopback=args.allow_non_loopback)
        except zs.ConfigError as exc:
            print(f"driftgate: error: {exc}", file=sys.stderr)
            return 2
    stop = threading.Event()
    die_with_parent()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    mesh = relay = None
    try:
        router = zs.open_session("router", listen=args.listen, allow_non_loopback=args.allow_non_loopback,
                                 lowlatency=False)
        if args.mesh:
            mesh = zs.open_session("peer", listen=args.mesh, allow_non_loopback=args.allow_non_loopback,
                                   lowlatency=True)
    except Exception as exc:  # e.g. the port is taken
        print(f"driftgate: error: router: {exc}", file=sys.stderr)
        return 1
    if mesh is not None:
        relay = Relay(mesh, router)
    gc.collect()
    gc.freeze()
    print(f"router: listening on {', '.join(args.listen)}"
          + (f"; relaying the mesh on {', '.join(args.mesh)}" if args.mesh else ""), flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        if relay is not None:
            relay.close()
            print(f"router: relayed {relay.out} messages out, {relay.inbound} in", flush=True)
            mesh.close()
        router.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
