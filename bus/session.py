"""Zenoh session configuration: only the endpoints given, no multicast scouting, loopback only.

In simulation every process talks over 127.0.0.1; on the car the in-car router and the services
may use the vehicle network, which must be asked for explicitly (`allow_non_loopback=True`).
An empty `listen` really means "do not listen" (zenoh's peer default of `tcp/[::]:0` on every
interface is overridden), so a session opens exactly the sockets its configuration names.
"""

from __future__ import annotations

import ipaddress
import json
import re
import socket
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 7447
DEFAULT_ENDPOINT = f"tcp/{DEFAULT_HOST}:{DEFAULT_PORT}"
MODES = ("peer", "client", "router")

_IP_PROTOCOLS = ("tcp", "udp", "quic", "tls", "ws")
_LOCAL_PROTOCOLS = ("unixsock-stream",)
_ENDPOINT = re.compile(r"^(?P<proto>[a-z\-]+)/(?P<addr>[^#?]+)(?P<meta>[#?].*)?$")


TX_QUEUE_BATCHES = 16
_QUEUE_PRIORITIES = ("control", "real_time", "interactive_high", "interactive_low", "data_high", "data",
                     "data_low", "background")


class ConfigError(ValueError):
    """A Zenoh configuration this project refuses (bad endpoint, non-loopback, bad mode)."""


def _host_port(addr: str) -> tuple[str, int]:
    if addr.startswith("["):  # [v6]:port
        host, sep, port = addr[1:].partition("]:")
    else:
        host, sep, port = addr.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"endpoint address {addr!r}: expected host:port")
    return host, int(port)


def check_endpoint(endpoint: str, *, allow_non_loopback: bool = False) -> str:
    """Validate one Zenoh endpoint ("tcp/127.0.0.1:7447"); returns it unchanged.

    Loopback only (127.0.0.0/8, ::1, localhost, unix sockets) unless `allow_non_loopback`;
    wildcard addresses (0.0.0.0, [::]) count as non-loopback: they listen on every interface.
    """
    mt = _ENDPOINT.match(str(endpoint))
    if mt is None:
        raise ConfigError(f"endpoint {endpoint!r}: expected <protocol>/<address>, e.g. {DEFAULT_ENDPOINT}")
    proto, addr = mt["proto"], mt["addr"]
    if proto in _LOCAL_PROTOCOLS:
        return endpoint
    if proto not in _IP_PROTOCOLS:
        raise ConfigError(f"endpoint {endpoint!r}: protocol {proto!r} not one of {_IP_PROTOCOLS + _LOCAL_PROTOCOLS}")
    host, _ = _host_port(addr)
    if allow_non_loopback:
        return endpoint
    if host == "localhost":
        return endpoint
    try:
        loopback = ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = False  # a host name other than localhost: may resolve anywhere
    if not loopback:
        raise ConfigError(
            f"endpoint {endpoint!r} is not on the loopback interface; pass allow_non_loopback=True "
            "(in-car configuration) to use it"
        )
    return endpoint


def endpoint_list(endpoints: str | Iterable[str] | None) -> list[str]:
    """Endpoints from a list or a comma-separated string (python-can config files give strings)."""
    if endpoints is None:
        return []
    if isinstance(endpoints, str):
        return [e.strip() for e in endpoints.split(",") if e.strip()]
    return [str(e) for e in endpoints]


def config_dict(
    mode: str = "peer",
    listen: str | Iterable[str] | None = None,
    connect: str | Iterable[str] | None = None,
    *,
    multicast_scouting: bool = False,
    gossip_scouting: bool = False,
    allow_non_loopback: bool = False,
    connect_timeout_ms: int | None = None,
    lowlatency: bool = False,
    drop_wait_us: int | None = None,
    zid: str | None = None,
    auth: dict[str, Any] | None = None,
    access_control: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The configuration as a plain dict (what `make_config` feeds to zenoh as JSON5).

    Defaults: a router listens on DEFAULT_ENDPOINT, a client connects to it; a peer with neither
    listens and connects nowhere. Multicast scouting is off unless asked for, and even then only
    with `allow_non_loopback` (multicast leaves the loopback interface).

    `lowlatency`: Zenoh's low-latency unicast transport, which writes each message to the link
    from the publishing thread instead of through the priority queues and their tx task (no QoS
    priorities then; we use none). The services' mesh uses it (measured on the 2-core machine,
    a chain of three hops with Python callbacks: p50 1.2 ms against 1.6 ms). Both ends of a link
    must agree: a link between a low-latency session and a default one carries 0.5-50 % of the
    messages (measured, zenoh 1.10), so everything that joins the router, whose clients may be
    any stock Zenoh tool, uses the default transport (off, the default here), and the router's
    relay bridges the two (bus/router.py).

    Without it, the transmit queues are `TX_QUEUE_BATCHES` deep instead of Zenoh's 2: a burst of
    nine CAN frames and five messages then never meets a full queue (measured: 0.1-0.4 % of such
    bursts dropped with the default depth, none with 16).

    Secure sessions (bus/acl.py): `zid` fixes the session's Zenoh id, `auth` is Zenoh's
    `transport/auth` (user/password, and the dictionary that links accepted must match), and
    `access_control` Zenoh's ACL.
    """
    if mode not in MODES:
        raise ConfigError(f"mode {mode!r}: expected one of {MODES}")
    lst, con = endpoint_list(listen), endpoint_list(connect)
    if mode == "router" and not lst and listen is None:
        lst = [DEFAULT_ENDPOINT]
    if mode == "client":
        if lst:
            raise ConfigError("a client does not listen; use mode='peer' or 'router'")
        if not con and connect is None:
            con = [DEFAULT_ENDPOINT]
        if not con:
            raise ConfigError("a client needs at least one endpoint to connect to")
    for e in lst + con:
        check_endpoint(e, allow_non_loopback=allow_non_loopback)
    if multicast_scouting and not allow_non_loopback:
        raise ConfigError("multicast scouting leaves the loopback interface; needs allow_non_loopback=True")
    connect_cfg: dict[str, Any] = {"endpoints": con}
    if mode == "peer" and con:
        # a peer whose other end is not up yet keeps retrying in the background (zenoh's default
        # for peers), here from 0.1 s up to every 1 s instead of 1..4 s: a service mesh started
        # in any order links up within about a second
        connect_cfg["retry"] = {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2.0}
    if connect_timeout_ms is not None:
        connect_cfg["timeout_ms"] = int(connect_timeout_ms)
    cfg: dict[str, Any] = {
        "mode": mode,
        "listen": {"endpoints": lst},
        "connect": connect_cfg,
        "scouting": {
            "multicast": {"enabled": bool(multicast_scouting)},
            "gossip": {"enabled": bool(gossip_scouting)},
        },
    }
    if lowlatency:
        cfg["transport"] = {"unicast": {"lowlatency": True, "qos": {"enabled": False}}}
    else:
        queue: dict[str, Any] = {"size": dict.fromkeys(_QUEUE_PRIORITIES, TX_QUEUE_BATCHES)}
        if drop_wait_us is not None:  # how long a put waits for a full queue before it drops
            queue["congestion_control"] = {"drop": {"wait_before_drop": int(drop_wait_us)}}
        cfg["transport"] = {"link": {"tx": {"queue": queue}}}
    if zid is not None:
        cfg["id"] = zid
    if auth is not None:
        cfg["transport"]["auth"] = auth
    if access_control is not None:
        cfg["access_control"] = access_control
    return cfg


def make_config(
    mode: str = "peer",
    listen: str | Iterable[str] | None = None,
    connect: str | Iterable[str] | None = None,
    **kwargs: Any,
) -> zenoh.Config:
    """A zenoh.Config that uses only the given endpoints (see `config_dict` for the keywords)."""
    return zenoh.Config.from_json5(json.dumps(config_dict(mode, listen, connect, **kwargs)))


def open_session(
    mode: str = "peer",
    listen: str | Iterable[str] | None = None,
    connect: str | Iterable[str] | None = None,
    **kwargs: Any,
) -> zenoh.Session:
    """zenoh.open(make_config(...)). The caller closes it (`session.close()`)."""
    return zenoh.open(make_config(mode, listen, connect, **kwargs))


JOIN_WAIT_S = 30.0  # how long a client keeps trying to join the router before it gives up
JOIN_RETRY_S = 0.2


class JoinError(Exception):
    """A client never joined the router: every attempt failed until the deadline, or it was
    stopped (`stopped`) while it waited."""

    def __init__(self, text: str, stopped: bool = False):
        super().__init__(text)
        self.stopped = stopped


def zenoh_reason(exc: BaseException) -> str:
    """A Zenoh error without its Rust source location (`... at /root/.cargo/...rs:447.`)."""
    return str(exc).split(" at /")[0].rstrip("!. ")


def join_router(
    connect: str | Iterable[str] | None = None,
    *,
    wait_s: float = JOIN_WAIT_S,
    stop: threading.Event | None = None,
    on_retry: Callable[[int, BaseException], None] | None = None,
    **kwargs: Any,
) -> zenoh.Session:
    """A client session of the router at `connect`, tried again every JOIN_RETRY_S until it opens,
    `wait_s` have passed or `stop` is set (then JoinError, with Zenoh's reason).

    Zenoh's client tries once (its `connect/timeout_ms` is 0 for clients) and fails if that one
    attempt fails: a router not up yet, or a handshake that failed once. The second happened in
    CI: a monitor started beside `up --sim` failed to join a router that was listening (its cause
    not found; 214 single tries during an `up --sim` drive here all joined, the slowest in 34 ms).
    `on_retry(attempt, exc)` hears every failed attempt but the last. A ConfigError is raised at
    once (trying again cannot mend it)."""
    deadline = time.monotonic() + float(wait_s)
    attempt = 0
    while True:
        attempt += 1
        try:
            return open_session("client", connect=connect, **kwargs)
        except zenoh.ZError as exc:
            stopped = stop is not None and stop.is_set()
            if stopped or time.monotonic() + JOIN_RETRY_S > deadline:
                where = ", ".join(endpoint_list(connect)) or DEFAULT_ENDPOINT
                what = f"stopped before it joined the Zenoh router at {where}" if stopped else \
                    f"could not join the Zenoh router at {where} within {wait_s:g} s"
                raise JoinError(f"{what} ({attempt} attempt{'s' * (attempt > 1)}; the last: {zenoh_reason(exc)})",
                                stopped=stopped) from None
            if on_retry is not None:
                on_retry(attempt, exc)
            if stop is not None:
                stop.wait(JOIN_RETRY_S)
            else:
                time.sleep(JOIN_RETRY_S)


def free_tcp_port(host: str = DEFAULT_HOST) -> int:
    """A TCP port the OS just reported free on `host` (bind to port 0, read it back, release).

    Tests and `driftgate up --sim` use it so two runs never collide; the tiny window until zenoh
    binds the port is accepted.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def loopback_endpoint(port: int, host: str = DEFAULT_HOST) -> str:
    return f"tcp/{host}:{int(port)}"
