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
