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
    assert peer["transport"] == {"unicast": {"lowlatency": True, "qos": {"enabled": False}}}
    assert "transport" not in zs.config_dict("peer", lowlatency=False)


def test_lowlatency_and_default_transport_sessions_talk():
    """A router with the low-latency transport serves a client without it, and the reverse (an
    outside tool need not know our transport settings)."""
    for router_ll, client_ll in ((True, False), (False, True)):
        ep = zs.loopback_endpoint(zs.free_tcp_port())
        r = zs.open_session("router", listen=[ep], lowlatency=router_ll)
        a = zs.open_session("client", connect=[ep], lowlatency=client_ll)
        b = zs.open_session("client", connect=[ep], lowlatency=router_ll)
        got: list[bytes] = []
        try:
            b.declare_subscriber("t/ll", lambda smp: got.append(smp.payload.to_bytes()))
            deadline = time.monotonic() + 5.0
            while not got and time.monotonic() < deadline:
                a.put("t/ll", b"x")
                time.sleep(0.05)
            assert got and got[0] == b"x", (router_ll, client_ll)
        finally:
            for s in (a, b, r):
                s.close()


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
