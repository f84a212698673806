"""bus/session.py: Zenoh configuration only on the given loopback endpoints."""

from __future__ import annotations

import json

import time

import pytest

from driftgate.bus import session as zs


@pytest.mark.parametrize("ep", ["tcp/127.0.0.1:7447", "tcp/127.0.0.5:1", "udp/127.0.0.1:9", "tcp/[::1]:7447",
                                "tcp/localhost:7447", "unixsock-stream//tmp/z.sock", "tcp/127.0.0.1:7447#iface=lo"])
def test_loopback_endpoints_accepted(ep):
    assert zs.check_endpoint(ep) == ep


@pytest.mark.parametrize("ep", ["tcp/0.0.0.0:7447", "tcp/[::]:7447", "tcp/192.168.1.10:7447", "tcp/car.local:7447"])
def test_non_loopback_rejected_unless_allowed(ep):
    with pytest.raises(zs.ConfigError, match="loopback"):
        zs.check_endpoint(ep)
    assert zs.check_endpoint(ep, allow_non_loopback=True) == ep


@pytest.mark.parametrize("ep", ["127.0.0.1:7447", "tcp/127.0.0.1", "tcp/127.0.0.1:99999", "serial//dev/tty", ""])
def test_malformed_endpoints_rejected(ep):
    with pytest.raises(zs.ConfigError):
        zs.check_endpoint(ep, allow_non_loopback=True)


def test_config_dict_defaults_and_scouting_off():
    peer = zs.config_dict("peer")
    assert peer["listen"]["endpoints"] == [] and peer["connect"]["endpoints"] == []
    assert peer["scouting"] == {"multicast": {"enabled": False}, "gossip": {"enabled": False}}
    assert zs.config_dict("router")["listen"]["endpoints"] == [zs.DEFAULT_ENDPOINT]
    assert zs.config_dict("client")["connect"]["endpoints"] == [zs.DEFAULT_ENDPOINT]
    both = zs.config_dict("peer", listen="tcp/127.0.0.1:1, tcp/127.0.0.1:2", connect=["tcp/127.0.0.1:3"],
                          connect_timeout_ms=500)
    assert both["listen"]["endpoints"] == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]
    assert both["connect"]["endpoints"] == ["tcp/127.0.0.1:3"] and both["connect"]["timeout_ms"] == 500
    assert both["connect"]["retry"]["period_init_ms"] == 100  # a peer keeps retrying a peer not up yet
    assert "retry" not in zs.config_dict("client")["connect"]
    # Zenoh's default transport (what the router and its clients speak), with deeper tx queues;
    # the low-latency one for the services' mesh
    assert peer["transport"]["link"]["tx"]["queue"]["size"]["data"] == zs.TX_QUEUE_BATCHES
    assert zs.config_dict("peer", lowlatency=True)["transport"] == {"unicast": {"lowlatency": True, "qos": {"enabled": False}}}


def test_a_default_client_of_the_router_gets_everything_the_mesh_publishes_through_the_relay():
    """The services' mesh uses the low-latency transport, the router Zenoh's default one; a client
    with Zenoh's stock configuration gets every message a mesh peer publishes (a burst of nine
    frames per 10 ms, as the CAN bus has), through the router's relay, and what it publishes reaches
    the mesh only for the operator's keys."""
    import json

    import zenoh

    from driftgate.bus.router import Relay

    rep, mep, pep = (zs.loopback_endpoint(zs.free_tcp_port()) for _ in range(3))
    router = zs.open_session("router", listen=[rep])
    mesh = zs.open_session("peer", listen=[mep], lowlatency=True)
    relay = Relay(mesh, router)
    pub_s = zs.open_session("peer", listen=[pep], connect=[mep], lowlatency=True)
    cfg = zenoh.Config()  # Zenoh's defaults, as a stock tool has them
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps([rep]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    client = zenoh.open(cfg)
    got: list[int] = []
    inside: list[str] = []
    try:
        client.declare_subscriber("drift/amg/can/vehicle", lambda smp: got.append(int(smp.payload.to_bytes())))
        pub_s.declare_subscriber("drift/amg/**", lambda smp: inside.append(str(smp.key_expr)))
        pub = pub_s.declare_publisher("drift/amg/can/vehicle", express=True)
        deadline = time.monotonic() + 10.0
        while not got and time.monotonic() < deadline:  # wait until the route exists end to end
            pub.put(b"-1")
            time.sleep(0.02)
        got.clear()
        for i in range(900):
            pub.put(str(i).encode())
            if i % 9 == 8:
                time.sleep(0.01)
        deadline = time.monotonic() + 10.0
        while len(got) < 900 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert [g for g in got if g >= 0] == list(range(900))
        for key in ("drift/amg/control/command", "drift/amg/operator/arm"):
            client.put(key, b"x")
        deadline = time.monotonic() + 5.0
        while "drift/amg/operator/arm" not in inside and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.2)
        assert "drift/amg/operator/arm" in inside and "drift/amg/control/command" not in inside
    finally:
        for sess in (client, pub_s):
            sess.close()
        relay.close()
        mesh.close()
        router.close()


def test_config_dict_rejections():
    with pytest.raises(zs.ConfigError):
        zs.config_dict("bridge")
    with pytest.raises(zs.ConfigError):
        zs.config_dict("client", listen="tcp/127.0.0.1:1")
    with pytest.raises(zs.ConfigError):
        zs.config_dict("client", connect=[])
    with pytest.raises(zs.ConfigError):
        zs.config_dict("peer", connect="tcp/10.0.0.2:7447")
    with pytest.raises(zs.ConfigError, match="multicast"):
        zs.config_dict("peer", multicast_scouting=True)
    car = zs.config_dict("router", listen="tcp/10.0.0.2:7447", allow_non_loopback=True, multicast_scouting=True)
    assert car["scouting"]["multicast"]["enabled"] is True


def test_make_config_is_a_zenoh_config():
    port = zs.free_tcp_port()
    cfg = zs.make_config("peer", listen=zs.loopback_endpoint(port))
    assert json.loads(cfg.get_json("listen/endpoints")) == [f"tcp/127.0.0.1:{port}"]
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False
    s = zs.open_session("peer", listen=zs.loopback_endpoint(port))
    try:
        assert not s.is_closed()
    finally:
        s.close()


class _FakeSession:
    """Sessions for the relay without Zenoh: subscriptions are recorded, and every put blocks on
    `gate` (a sender thread starved of the CPU, or a router that does not take the samples)."""

    def __init__(self):
        import threading

        self.gate = threading.Event()
        self.puts: list[tuple[str, bytes]] = []

    def declare_subscriber(self, key, cb, **kw):  # noqa: ARG002
        return type("Sub", (), {"undeclare": lambda self: None})()

    def declare_publisher(self, key, express=True):  # noqa: ARG002
        outer = self

        class Pub:
            def put(self, payload):
                outer.gate.wait()
                outer.puts.append((key, payload))
        return Pub()


class _FakeSample:
    def __init__(self, key: str, payload: bytes):
        self.key_expr = key
        self.payload = type("P", (), {"to_bytes": lambda self: payload})()


def test_the_relay_queue_is_bounded_in_bytes_and_drops_the_oldest_when_its_sender_is_starved():
    """A mesh peer floods the relay while its sender is stuck: the queue never holds more than its
    byte budget (payload copies plus their bookkeeping), drops the oldest, counts every drop, and
    once the sender runs again delivers exactly the newest samples, in order."""
    from driftgate.bus.router import _ENTRY_OVERHEAD, Relay

    mesh, router = _FakeSession(), _FakeSession()
    relay = Relay(mesh, router, queue_size=1000, queue_bytes=50 * (200 + _ENTRY_OVERHEAD))
    try:
        relay._outward(_FakeSample("drift/amg/ins/state", b"first"))  # the sender takes it and blocks in put
        deadline = time.monotonic() + 5.0
        while relay._queue and time.monotonic() < deadline:
            time.sleep(0.01)
        worst = 0
        for i in range(500):
            relay._outward(_FakeSample("drift/amg/ins/state", i.to_bytes(2, "big") * 100))  # 200 B
            worst = max(worst, relay._bytes)
        assert worst <= 50 * (200 + _ENTRY_OVERHEAD) and len(relay._queue) == 50
        assert relay.dropped == 450
        router.gate.set()
        deadline = time.monotonic() + 5.0
        while len(router.puts) < 51 and time.monotonic() < deadline:
            time.sleep(0.01)
        got = [p for _, p in router.puts]
        assert got[0] == b"first"
        assert got[1:] == [i.to_bytes(2, "big") * 100 for i in range(450, 500)]
        assert relay._bytes == 0 and relay.out == 51
    finally:
        router.gate.set()
        relay.close()


def test_the_relay_queue_count_bound_holds_for_small_samples():
    from driftgate.bus.router import Relay

    mesh, router = _FakeSession(), _FakeSession()
    relay = Relay(mesh, router, queue_size=10)
    try:
        relay._outward(_FakeSample("drift/amg/ins/state", b"first"))
        deadline = time.monotonic() + 5.0
        while relay._queue and time.monotonic() < deadline:
            time.sleep(0.01)
        for i in range(100):
            relay._outward(_FakeSample("drift/amg/ins/state", bytes([i])))
        assert len(relay._queue) == 10 and relay.dropped == 90
    finally:
        router.gate.set()
        relay.close()


def test_join_router_tries_again_until_a_late_router_is_up():
    """Zenoh's client tries once: a router that comes up 1.5 s later (or one whose handshake ran
    out of time once, as in CI beside `up --sim`) would have ended it. join_router keeps trying."""
    import threading

    port = zs.free_tcp_port()
    ep = zs.loopback_endpoint(port)
    retries: list[int] = []
    router: list = []

    def late():
        time.sleep(1.5)
        router.append(zs.open_session("router", listen=ep))

    t = threading.Thread(target=late)
    t0 = time.monotonic()
    t.start()
    try:
        s = zs.join_router(ep, wait_s=60.0, on_retry=lambda n, exc: retries.append(n))
        took = time.monotonic() - t0
        try:
            assert not s.is_closed() and took >= 1.5
        finally:
            s.close()
    finally:
        t.join()
        for r in router:
            r.close()
    assert retries and retries == list(range(1, len(retries) + 1))  # every failed attempt heard, in order


def test_join_router_gives_up_with_zenohs_reason_and_stops_when_told():
    import threading

    port = zs.free_tcp_port()
    heard: list[int] = []
    t0 = time.monotonic()
    with pytest.raises(zs.JoinError) as e:
        zs.join_router(zs.loopback_endpoint(port), wait_s=3.0, on_retry=lambda n, exc: heard.append(n))
    took = time.monotonic() - t0
    text = str(e.value)
    assert not e.value.stopped and 2.8 <= took < 60.0
    assert text.startswith(f"could not join the Zenoh router at tcp/127.0.0.1:{port} within 3 s (")
    assert f"({len(heard) + 1} attempts; the last: " in text and len(heard) >= 2
    assert ".rs:" not in text and "/root/" not in text  # no Rust source location in what a user reads
    stop = threading.Event()
    stop.set()
    with pytest.raises(zs.JoinError) as e:
        zs.join_router(zs.loopback_endpoint(port), wait_s=600.0, stop=stop)
    assert e.value.stopped and str(e.value).startswith("stopped before it joined the Zenoh router")
    with pytest.raises(zs.ConfigError):  # a refused endpoint is not tried again
        zs.join_router("tcp/192.168.1.10:7447", wait_s=600.0)


def test_zenoh_reason_drops_the_rust_location():
    exc = Exception("Unable to connect to any of [Single(tcp/127.0.0.1:42131)]!  at /root/.cargo/git/checkouts/"
                    "zenoh-9c599d5ef3e0480e/cc83980/zenoh/src/net/runtime/orchestrator.rs:447.")
    assert zs.zenoh_reason(exc) == "Unable to connect to any of [Single(tcp/127.0.0.1:42131)]"
