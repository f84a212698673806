"""Authentication and access control (bus/acl.py) on real Zenoh sessions on 127.0.0.1: the
router process with `--secrets`, clients with each router identity, a mesh member behind the
relay. What an identity may not publish never reaches anyone; a session without credentials
gets no link at all."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from _procs import terminate
from driftgate.bus import acl, keys
from driftgate.bus import messages as m
from driftgate.bus import session as zs
from driftgate.bus.service import (ConfigFileError, ServiceConfig, ZenohSection, check_config, write_config,
                                   zenoh_security)

V = keys.DEFAULT_VEHICLE


# ---- the rules, from the key table ----

def test_zids_are_fixed_distinct_and_valid():
    z = {i: acl.zid(i) for i in acl.IDENTITIES}
    assert len(set(z.values())) == len(z)
    for v in z.values():
        assert len(v) == 32 and v[0] != "0" and int(v, 16) > 0
    assert acl.zid("gateway") == acl.zid("gateway")
    with pytest.raises(ValueError):
        acl.zid("mallory")


def test_published_keys_follow_the_key_table():
    assert acl.published_keys("controller", V) == [
        f"drift/{V}/control/command", f"drift/{V}/control/debug", f"drift/{V}/health/controller",
        f"drift/{V}/sim/ack/controller"]
    gw = acl.published_keys("gateway", V)
    assert f"drift/{V}/can/*" in gw and f"drift/{V}/control/command" not in gw
    assert f"drift/{V}/can/*" in acl.published_keys("simulator", V)
    assert f"drift/{V}/can/*" not in acl.published_keys("controller", V)
    # the relay carries in exactly the operator's keys
    relay = acl.published_keys(acl.RELAY, V)
    assert f"drift/{V}/operator/arm" in relay and f"drift/{V}/health/operator" in relay
    assert not [k for k in relay if "control" in k or "can/" in k or "ins/" in k]


def test_mesh_acl_gives_each_member_only_its_own_keys():
    a = acl.mesh_access_control("gateway", V)
    assert a["default_permission"] == "deny"
    rules = {r["id"]: r for r in a["rules"]}
    assert "own-gateway" not in rules  # a member does not police itself
    assert rules["own-controller"]["key_exprs"] == acl.published_keys("controller", V)
    assert rules["own-controller"]["flows"] == ["ingress"] and rules["own-controller"]["messages"] == ["put"]
    subj = {s["id"]: s for s in a["subjects"]}
    assert subj["controller"] == {"id": "controller", "zids": [acl.zid("controller")]}
    assert acl.zid("gateway") not in subj["mesh"]["zids"]
    # nobody but the controller may put control/command
    cmd = f"drift/{V}/control/command"
    owners = [r["id"] for r in a["rules"] if "put" in r["messages"] and r["flows"] == ["ingress"]
              and cmd in r["key_exprs"]]
    assert owners == ["own-controller"]
    with pytest.raises(ValueError):
        acl.mesh_access_control("trackside", V)


def test_router_acl_trackside_only_subscribes():
    a = acl.router_access_control(V)
    ingress_puts = {r["id"]: r["key_exprs"] for r in a["rules"] if "put" in r["messages"] and "ingress" in r["flows"]}
    assert ingress_puts == {"own-operator": [f"drift/{V}/operator/arm", f"drift/{V}/health/operator"],
                            "own-monitor": [f"drift/{V}/health/monitor"]}
    pol = {p["id"]: p for p in a["policies"]}
    assert "trackside" not in pol and pol["clients"]["rules"] == ["send", "observe"]


# ---- credentials ----

def test_secrets_created_private_and_checked(tmp_path):
    d = tmp_path / "sec"
    s = acl.Secrets.create(d)
    assert (d.stat().st_mode & 0o777) == 0o700
    for i in acl.IDENTITIES:
        assert (os.stat(d / f"{i}.key").st_mode & 0o777) == 0o600
        assert len(s.password(i)) >= 24
    mesh = (d / acl.MESH_USERS).read_text().splitlines()
    assert [ln.split(":")[0] for ln in mesh] == list(acl.MESH)
    router = (d / acl.ROUTER_USERS).read_text().splitlines()
    assert [ln.split(":")[0] for ln in router] == list(acl.ROUTER)
    assert "trackside" not in (d / acl.MESH_USERS).read_text()  # the trackside can never join the mesh
    with pytest.raises(acl.SecretsError, match="exist already"):
        acl.Secrets.create(d)
    os.chmod(d / "gateway.key", 0o644)
    with pytest.raises(acl.SecretsError, match="readable by others"):
        s.password("gateway")
    with pytest.raises(acl.SecretsError, match="No such file"):
        acl.Secrets(tmp_path / "none").password("gateway")


def test_service_config_security_errors_name_the_key(tmp_path):
    sec = acl.Secrets.create(tmp_path / "sec")
    ok = ZenohSection(mode="peer", listen=["tcp/127.0.0.1:7450"], identity="gateway", secrets=str(sec.dir))
    check_config(ServiceConfig(zenoh=ok))
    kw = zenoh_security(ok, V)
    assert kw["zid"] == acl.zid("gateway") and kw["auth"]["usrpwd"]["user"] == "gateway"
    for bad, msg in ((ZenohSection(identity="gateway"), "set both"),
                     (ZenohSection(mode="client", identity="gateway", secrets=str(sec.dir)), "client's identity"),
                     (ZenohSection(mode="peer", identity="trackside", secrets=str(sec.dir)), "peer's identity")):
        with pytest.raises(ConfigFileError, match=msg) as ei:
            check_config(ServiceConfig(zenoh=bad), "config gw.toml")
        assert "config gw.toml: zenoh.identity/secrets" in str(ei.value)


def test_a_service_with_missing_credentials_exits_2_naming_the_file(tmp_path):
    from driftgate.gateway.service import GatewayServiceConfig

    cfg = GatewayServiceConfig(zenoh=ZenohSection(mode="peer", listen=["tcp/127.0.0.1:7450"], identity="gateway",
                                                  secrets=str(tmp_path / "nowhere")))
    write_config(cfg, tmp_path / "gw.toml")
    r = subprocess.run([sys.executable, "-m", "driftgate", "gateway", "--config", str(tmp_path / "gw.toml")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stdout + r.stderr
    assert f"config {tmp_path / 'gw.toml'}: zenoh.secrets: secrets {tmp_path / 'nowhere' / 'gateway.key'}" in r.stderr


# ---- real sessions through the router process ----

@pytest.fixture
def secure_router(tmp_path):
    sec = acl.Secrets.create(tmp_path / "sec")
    ep, mesh_ep = (zs.loopback_endpoint(zs.free_tcp_port()) for _ in range(2))
    proc = subprocess.Popen([sys.executable, "-m", "driftgate.bus.router", "--listen", ep, "--mesh", mesh_ep,
                             "--secrets", str(sec.dir)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines = []
        while proc.poll() is None and len(lines) < 20:
            lines.append(proc.stdout.readline())
            if "authentication and access control on" in lines[-1]:
                break
        assert "authentication and access control on" in lines[-1], lines
        yield sec, ep, mesh_ep
    finally:
        terminate(proc)
        proc.stdout.close()


def _client(sec, ep, identity):
    return zs.join_router([ep], auth=acl.auth_section(sec, identity, None))


def _mesh_member(sec, mesh_ep, identity):
    return zs.open_session("peer", connect=[mesh_ep], lowlatency=True, zid=acl.zid(identity),
                           auth=acl.auth_section(sec, identity, "mesh"),
                           access_control=acl.mesh_access_control(identity, V))


class _Inbox:
    def __init__(self, session, expr):
        self.got: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()
        self.sub = session.declare_subscriber(expr, self._on)

    def _on(self, s):
        with self._lock:
            self.got.append((str(s.key_expr), bytes(s.payload.to_bytes())))

    def keys(self):
        with self._lock:
            return [k for k, _ in self.got]


def _until(cond, timeout_s=30.0):  # generous: it only waits that long when the test fails
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and not cond():
        time.sleep(0.02)
    return cond()


def test_unauthenticated_and_wrong_password_sessions_are_refused(secure_router, tmp_path):
    sec, ep, mesh_ep = secure_router
    # Zenoh refuses the link: a client without credentials, or with a wrong password, cannot open
    for auth in (None, {"usrpwd": {"user": "operator", "password": "guess"}}):
        kw = {} if auth is None else {"auth": auth}
        with pytest.raises(zenoh.ZError):
            zs.open_session("client", connect=[ep], connect_timeout_ms=1500, **kw)
    # the trackside's (valid) router password does not open the mesh
    with pytest.raises(zenoh.ZError):
        zs.open_session("client", connect=[mesh_ep], connect_timeout_ms=1500,
                        auth=acl.auth_section(sec, "trackside", None))
    # a peer without credentials gets no link to the mesh (peers retry; it simply never links)
    stranger = zs.open_session("peer", connect=[mesh_ep], lowlatency=True)
    try:
        time.sleep(1.0)
        assert list(stranger.info.peers_zid()) == []
    finally:
        stranger.close()


def test_trackside_is_refused_and_the_operator_arms_through_the_relay(secure_router):
    sec, ep, mesh_ep = secure_router
    gateway = _mesh_member(sec, mesh_ep, "gateway")
    trackside = _client(sec, ep, "trackside")
    operator = _client(sec, ep, "operator")
    monitor = _client(sec, ep, "monitor")
    try:
        in_mesh = _Inbox(gateway, f"drift/{V}/**")
        at_monitor = _Inbox(monitor, f"drift/{V}/**")
        at_trackside = _Inbox(trackside, f"drift/{V}/**")
        time.sleep(0.5)
        arm = m.encode(m.OperatorArm(t_ns=0, request=m.MODE_ACTIVE, operator="op", seq=1))
        cmd = m.encode(m.ControlCommand(t_ns=1, seq=1, steer_angle_rad=0.5, engine_torque_nm=900.0, mode=2))
        # the trackside tries the two keys that move the car, and a mesh key; the operator arms
        assert _until(lambda: (trackside.put(f"drift/{V}/control/command", cmd),
                               trackside.put(f"drift/{V}/operator/arm", arm),
                               trackside.put(f"drift/{V}/ins/state", b"x"),
                               operator.put(f"drift/{V}/operator/arm", arm),
                               len(in_mesh.keys()) >= 5)[-1])
        # the gateway (in the mesh) received the operator's key, carried in by the relay, and nothing else
        assert set(in_mesh.keys()) == {f"drift/{V}/operator/arm"}
        assert all(p == arm for _, p in in_mesh.got)
        # the router dropped the trackside's puts at its ingress: no other client sees them either
        assert f"drift/{V}/control/command" not in at_monitor.keys()
        assert f"drift/{V}/ins/state" not in at_monitor.keys()
        assert f"drift/{V}/operator/arm" in at_monitor.keys()
        # and the trackside still observes: it receives the operator's key like any subscriber
        assert _until(lambda: f"drift/{V}/operator/arm" in at_trackside.keys())
        # the monitor may publish its heartbeat, not the operator's key
        forged = m.encode(m.OperatorArm(t_ns=0, request=m.MODE_ACTIVE, operator="monitor", seq=2))
        for _ in range(20):
            monitor.put(f"drift/{V}/operator/arm", forged)
            operator.put(f"drift/{V}/operator/arm", arm)
            time.sleep(0.01)
        time.sleep(0.3)
        assert forged not in [p for _, p in in_mesh.got] and arm in [p for _, p in in_mesh.got]
    finally:
        for s in (trackside, operator, monitor, gateway):
            s.close()


def test_mesh_members_accept_only_each_others_own_keys(tmp_path):
    """Two members on one link (the controller opens it, the gateway accepts): each receives the
    other's own keys in both directions of the link, and a key the table gives to a third member
    is dropped by the receiver whichever side of the link sent it."""
    sec = acl.Secrets.create(tmp_path / "sec")
    ep = zs.loopback_endpoint(zs.free_tcp_port())
    gw = zs.open_session("peer", listen=[ep], lowlatency=True, zid=acl.zid("gateway"),
                         auth=acl.auth_section(sec, "gateway", "mesh"),
                         access_control=acl.mesh_access_control("gateway", V))
    ct = zs.open_session("peer", connect=[ep], lowlatency=True, zid=acl.zid("controller"),
                         auth=acl.auth_section(sec, "controller", "mesh"),
                         access_control=acl.mesh_access_control("controller", V))
    try:
        at_gw, at_ct = _Inbox(gw, f"drift/{V}/**"), _Inbox(ct, f"drift/{V}/**")
        assert _until(lambda: list(gw.info.peers_zid()) != [])
        time.sleep(0.3)

        def both() -> bool:
            ct.put(f"drift/{V}/control/command", b"c")   # the controller's: allowed
            ct.put(f"drift/{V}/ins/state", b"forged")    # the estimator's: refused
            gw.put(f"drift/{V}/vehicle/feedback", b"f")  # the gateway's: allowed
            gw.put(f"drift/{V}/control/command", b"forged")
            return (f"drift/{V}/control/command" in at_gw.keys()
                    and f"drift/{V}/vehicle/feedback" in at_ct.keys())

        assert _until(both)
        time.sleep(0.3)
        assert f"drift/{V}/ins/state" not in at_gw.keys()  # the gateway never puts it itself
        assert (f"drift/{V}/control/command", b"forged") not in at_ct.got
        assert (f"drift/{V}/control/command", b"c") in at_gw.got
    finally:
        ct.close()
        gw.close()


def test_the_deploy_configurations_are_secure():
    """Every in-car service config proves its own identity with the car's credentials, and the
    trackside's Zenoh config authenticates as the read-only identity (a stock Zenoh parser reads it)."""
    from pathlib import Path

    from driftgate.bus.service import load_config
    from driftgate.controller.service import ControllerServiceConfig
    from driftgate.estimator.service import EstimatorServiceConfig
    from driftgate.gateway.service import GatewayServiceConfig
    from driftgate.monitor.service import MonitorServiceConfig
    from driftgate.simulator.service import SimulatorConfig

    root = Path(__file__).resolve().parents[1] / "deploy"
    for name, typ in (("gateway", GatewayServiceConfig), ("estimator", EstimatorServiceConfig),
                      ("controller", ControllerServiceConfig), ("simulator", SimulatorConfig),
                      ("monitor", MonitorServiceConfig)):
        z = load_config(root / f"{name}.toml", typ).zenoh
        assert (z.identity, z.secrets) == (name, "/etc/driftgate/secrets"), name
    cfg = zenoh.Config.from_file(str(root / "zenoh-trackside.json5"))
    assert json.loads(cfg.get_json("transport/auth/usrpwd/user")) == "trackside"
