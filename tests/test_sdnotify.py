"""systemd's notification protocol (bus/sdnotify.py) and its wiring into the services: READY=1 once
a service is ready, WATCHDOG=1 from the service loop at half of $WATCHDOG_USEC (and none while the
loop cannot run), STOPPING=1 on SIGTERM. A datagram socket of the test stands in for systemd."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid

import pytest

from _procs import terminate
from driftgate.bus import keys
from driftgate.bus import messages as m
from driftgate.bus import sdnotify
from driftgate.bus import session as zs
from driftgate.bus.service import ClockSection, ServiceConfig, Shell, ZenohSection, write_config


class FakeSystemd:
    """An AF_UNIX datagram socket playing systemd's notify socket: a path, or an abstract name."""

    def __init__(self, path: str | None = None):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        if path is None:
            self.name = f"driftgate-test-{os.getpid()}-{uuid.uuid4().hex[:8]}"
            self.sock.bind(b"\0" + self.name.encode())
            self.env = "@" + self.name
        else:
            self.sock.bind(path)
            self.env = path
        self.messages: list[dict[str, str]] = []

    def recv(self, timeout_s: float) -> dict[str, str] | None:
        self.sock.settimeout(timeout_s)
        try:
            data = self.sock.recv(65536)
        except (socket.timeout, BlockingIOError):
            return None
        msg = dict(line.split("=", 1) for line in data.decode().split("\n") if line)
        self.messages.append(msg)
        return msg

    def wait_for(self, key: str, timeout_s: float, proc: subprocess.Popen | None = None) -> dict[str, str]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.recv(0.2)
            if msg is not None and key in msg:
                return msg
            if msg is None and proc is not None and proc.poll() is not None:
                break
        raise AssertionError(f"no {key} within {timeout_s} s; got {self.messages}")

    def drain(self) -> list[dict[str, str]]:
        got = []
        while (msg := self.recv(0.0)) is not None:
            got.append(msg)
        return got

    def close(self) -> None:
        self.sock.close()


# --------------------------------------------------------------------------- the module
def test_socket_addresses():
    assert sdnotify.socket_address("/run/systemd/notify") == "/run/systemd/notify"
    assert sdnotify.socket_address("@abstract/name") == b"\0abstract/name"
    assert sdnotify.socket_address("") is None
    assert sdnotify.socket_address("vsock:2:1234") is None  # not used on the car: counted, not sent


def test_without_notify_socket_every_call_is_a_no_op():
    n = sdnotify.Notifier({})
    assert not n.enabled and n.watchdog_period_ns == 0
    assert n.ready("x") is False and n.watchdog() is False and n.status("x") is False and n.stopping() is False
    assert n.errors == 0 and n.sent == 0
    ka = sdnotify.Keepalive(n)
    assert not ka.enabled
    ka.tick(10**12)  # nothing to do, nothing raised


def test_abstract_socket_receives_the_protocol():
    sd = FakeSystemd()
    try:
        n = sdnotify.Notifier({"NOTIFY_SOCKET": sd.env, "WATCHDOG_USEC": "200000"})
        assert n.enabled and n.watchdog_usec == 200000 and n.watchdog_period_ns == 100_000_000
        assert n.ready("gateway: CAN socketcan/can0")
        assert sd.recv(5.0) == {"READY": "1", "STATUS": "gateway: CAN socketcan/can0"}
        n.status("two\nlines")  # one STATUS line, never a second key smuggled in
        assert sd.recv(5.0) == {"STATUS": "two lines"}
        n.watchdog()
        assert sd.recv(5.0) == {"WATCHDOG": "1"}
        assert n.stopping("bye") and not n.stopping("again")  # once per process
        assert sd.recv(5.0) == {"STOPPING": "1", "STATUS": "bye"}
        assert sd.recv(0.0) is None and n.errors == 0 and n.sent == 4
        n.close()
    finally:
        sd.close()


def test_path_socket(tmp_path):
    sd = FakeSystemd(str(tmp_path / "notify"))
    try:
        sdnotify.Notifier({"NOTIFY_SOCKET": sd.env}).ready()
        assert sd.recv(5.0) == {"READY": "1"}
    finally:
        sd.close()


def test_watchdog_interval_is_for_the_named_pid_only():
    env = {"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": "3000000"}
    assert sdnotify.watchdog_usec(env) == 3_000_000
    assert sdnotify.watchdog_usec({**env, "WATCHDOG_PID": str(os.getpid())}) == 3_000_000
    assert sdnotify.watchdog_usec({**env, "WATCHDOG_PID": str(os.getpid() + 1)}) is None  # another process's
    assert sdnotify.watchdog_usec({**env, "WATCHDOG_USEC": "0"}) is None
    assert sdnotify.watchdog_usec({**env, "WATCHDOG_USEC": "soon"}) is None
    assert sdnotify.Notifier({"WATCHDOG_USEC": "3000000"}).watchdog_period_ns == 0  # no socket, no watchdog


def test_send_errors_are_counted_never_raised(tmp_path):
    n = sdnotify.Notifier({"NOTIFY_SOCKET": str(tmp_path / "nobody-listens")})
    assert n.ready() is False and n.watchdog() is False
    assert n.errors == 2 and "FileNotFoundError" in n.last_error
    bad = sdnotify.Notifier({"NOTIFY_SOCKET": "vsock:2:1"})
    assert not bad.enabled and bad.errors == 1 and bad.ready() is False


def test_the_environment_is_read_once_and_removed(monkeypatch):
    sd = FakeSystemd()
    try:
        monkeypatch.setenv("NOTIFY_SOCKET", sd.env)
        monkeypatch.setenv("WATCHDOG_USEC", "1000000")
        monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
        n = sdnotify.Notifier()
        assert n.enabled and n.watchdog_usec == 1_000_000
        assert not {"NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"} & set(os.environ)  # children do not inherit
    finally:
        sd.close()


def test_keepalive_stops_when_a_check_fails():
    sd = FakeSystemd()
    try:
        n = sdnotify.Notifier({"NOTIFY_SOCKET": sd.env, "WATCHDOG_USEC": "2000000"})
        ka = sdnotify.Keepalive(n)
        alive = [True]
        ka.checks.append(lambda: alive[0])
        ka.tick(0)
        assert sd.recv(5.0) == {"WATCHDOG": "1"}
        ka.tick(500_000_000)  # not due yet (half of 2 s)
        ka.tick(1_000_000_000)
        assert sd.recv(5.0) == {"WATCHDOG": "1"} and sd.recv(0.0) is None
        alive[0] = False  # e.g. the receive thread died
        ka.tick(2_000_000_000)
        ka.tick(3_000_000_000)
        assert sd.recv(0.0) is None and ka.withheld == 2
    finally:
        sd.close()


# --------------------------------------------------------------------------- the service shell
def test_the_shell_feeds_the_watchdog_from_its_loop_and_not_while_the_loop_is_held():
    """WATCHDOG=1 comes from run_timers under the service's lock: while a handler holds the lock
    (a hung callback) none is sent; once it is released they resume. A watched thread that ends
    stops them too."""
    sd = FakeSystemd()
    ep = zs.loopback_endpoint(zs.free_tcp_port())
    cfg = ServiceConfig(zenoh=ZenohSection(mode="peer", listen=[ep], connect=[]), clock=ClockSection(mode="wall"))
    notifier = sdnotify.Notifier({"NOTIFY_SOCKET": sd.env, "WATCHDOG_USEC": "100000"})  # beats every 50 ms
    shell = Shell("estimator", cfg, install_signals=False, notifier=notifier)
    worker_stop = threading.Event()
    worker = threading.Thread(target=worker_stop.wait, daemon=True)
    worker.start()
    shell.watch_thread(worker)
    loop = threading.Thread(target=shell.run_timers, daemon=True)
    try:
        assert sd.recv(0.0) is None  # nothing before ready
        shell.ready("estimator: test")
        assert sd.recv(5.0) == {"READY": "1", "STATUS": "estimator: test"}
        loop.start()
        for _ in range(3):
            assert sd.wait_for("WATCHDOG", 10.0) == {"WATCHDOG": "1"}
        with shell.lock:  # the loop cannot fire its timers now
            sd.drain()  # what was sent before the lock was taken
            time.sleep(0.3)  # six keep-alive periods
            assert sd.drain() == []
        assert sd.wait_for("WATCHDOG", 10.0) == {"WATCHDOG": "1"}  # the loop runs again
        worker_stop.set()
        worker.join(5.0)
        time.sleep(0.05)
        with shell.lock:
            sd.drain()
        time.sleep(0.3)
        assert [msg for msg in sd.drain() if "WATCHDOG" in msg] == []
        assert shell.keepalive.withheld > 0
    finally:
        shell.stop.set()
        loop.join(5.0) if loop.is_alive() else None
        shell.close()
        assert sd.wait_for("STOPPING", 5.0)["STOPPING"] == "1"
        sd.close()


# --------------------------------------------------------------------------- real processes
def _start(argv: list[str], sd: FakeSystemd, log, watchdog_usec: int | None = 400_000) -> subprocess.Popen:
    env = dict(os.environ, NOTIFY_SOCKET=sd.env, PYTHONUNBUFFERED="1")
    if watchdog_usec:
        env["WATCHDOG_USEC"] = str(watchdog_usec)
    env.pop("WATCHDOG_PID", None)
    env.pop("JOURNAL_STREAM", None)
    return subprocess.Popen([sys.executable, "-m", "driftgate", *argv], env=env, stdout=log, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL)


def _stop_within(proc: subprocess.Popen, sd: FakeSystemd, limit_s: float) -> tuple[int, float, dict]:
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    stopping = sd.wait_for("STOPPING", 10.0)
    rc = proc.wait(timeout=30)
    return rc, time.monotonic() - t0, stopping


@pytest.mark.integration
def test_router_gateway_and_estimator_processes_speak_sd_notify(tmp_path):
    """A router, a gateway (Zenoh-backed CAN bus) and an estimator, each with its own notify socket
    and WATCHDOG_USEC: READY=1 is the first notification and comes once the service is ready (the
    estimator takes a datagram sent right after it: its socket was bound), WATCHDOG=1 keeps
    arriving from each service loop, and SIGTERM brings STOPPING=1 and an exit (status 0) before
    systemd's TimeoutStopSec (5 s in the units) would SIGKILL it."""
    from driftgate.estimator.frames import GeodeticOrigin
    from driftgate.estimator.service import EstimatorServiceConfig
    from driftgate.gateway.service import GatewayServiceConfig
    from driftgate.simulator.ncom_emulator import NcomEmulator

    port, mesh = zs.free_tcp_port(), zs.free_tcp_port()
    gw_ep, est_ep = zs.loopback_endpoint(zs.free_tcp_port()), zs.loopback_endpoint(zs.free_tcp_port())
    ncom_port = zs.free_tcp_port()
    relay = f"tcp/127.0.0.1:{mesh}"
    write_config(GatewayServiceConfig(zenoh=ZenohSection(mode="peer", connect=[relay], listen=[gw_ep], lowlatency=True),
                                      clock=ClockSection(mode="wall"), can_interface="zenoh", can_channel="vehicle"),
                 tmp_path / "gateway.toml")
    write_config(EstimatorServiceConfig(zenoh=ZenohSection(mode="peer", connect=[relay, gw_ep], listen=[est_ep],
                                                           lowlatency=True),
                                        clock=ClockSection(mode="wall"), ncom_port=ncom_port),
                 tmp_path / "estimator.toml")
    sds = {n: FakeSystemd() for n in ("router", "gateway", "estimator")}
    logs = {n: open(tmp_path / f"{n}.log", "wb") for n in sds}
    procs: dict[str, subprocess.Popen] = {}
    session = None
    notes: list[str] = []
    try:
        procs["router"] = _start(["router", "--listen", f"tcp/127.0.0.1:{port}", "--mesh", relay], sds["router"],
                                 logs["router"], watchdog_usec=1_000_000)
        first = sds["router"].wait_for("READY", 120.0, procs["router"])
        assert sds["router"].messages == [first] and "listening on" in first["STATUS"]
        with socket.create_connection(("127.0.0.1", port), timeout=5.0):  # it listens once it said READY
            pass
        for name in ("gateway", "estimator"):
            procs[name] = _start([name, "--config", str(tmp_path / f"{name}.toml")], sds[name], logs[name])
        ready = {n: sds[n].wait_for("READY", 180.0, procs[n]) for n in ("gateway", "estimator")}
        for n, msg in ready.items():
            assert sds[n].messages == [msg], (n, sds[n].messages)  # nothing (no WATCHDOG=1) before READY=1
        assert ready["gateway"]["STATUS"] == "gateway: CAN zenoh/vehicle, wall clock"
        assert ready["estimator"]["STATUS"].startswith(f"estimator: NCOM on udp 127.0.0.1:{ncom_port}")
        # the estimator's NCOM socket is bound by READY=1: a packet sent right now is received
        em = NcomEmulator(GeodeticOrigin(48.1351, 11.582, 520.0))
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as ins:
            ins.sendto(em.packet(0, 1.0, 2.0, 0.0, 5.0, 0.0, 0.0), ("127.0.0.1", ncom_port))
        session = zs.open_session("peer", connect=[est_ep], lowlatency=True)
        got = threading.Event()

        def on_beat(sample) -> None:
            hb = m.decode(sample.payload.to_bytes(), m.Heartbeat)
            notes.append(hb.note)
            if "received=1" in hb.note:
                got.set()

        session.declare_subscriber(keys.health_key("amg", "estimator"), on_beat)
        assert got.wait(60.0), notes[-3:]
        for n in ("router", "gateway", "estimator"):  # the loops keep feeding the watchdog
            for _ in range(4):
                assert sds[n].wait_for("WATCHDOG", 30.0, procs[n]) == {"WATCHDOG": "1"}, n
        for n in ("estimator", "gateway", "router"):
            rc, took, stopping = _stop_within(procs[n], sds[n], 1.0)
            assert rc == 0 and stopping["STOPPING"] == "1" and "stopping (SIGTERM)" in stopping["STATUS"], (n, rc)
            assert took < 5.0, (n, took)  # TimeoutStopSec=5 (deploy/systemd)
    finally:
        if session is not None:
            session.close()
        for p in procs.values():
            terminate(p)
        for f in logs.values():
            f.close()
        for sd in sds.values():
            sd.close()


@pytest.mark.integration
def test_a_service_outside_systemd_runs_without_notify_socket(tmp_path):
    """No NOTIFY_SOCKET (a terminal, `driftgate up`): the service runs and stops as before."""
    from driftgate.estimator.service import EstimatorServiceConfig

    write_config(EstimatorServiceConfig(zenoh=ZenohSection(mode="peer", listen=[zs.loopback_endpoint(zs.free_tcp_port())],
                                                           connect=[], lowlatency=True),
                                        ncom_port=zs.free_tcp_port()), tmp_path / "e.toml")
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")}
    with open(tmp_path / "e.log", "wb") as log:
        proc = subprocess.Popen([sys.executable, "-m", "driftgate", "estimator", "--config", str(tmp_path / "e.toml")],
                                env=env, stdout=log, stderr=subprocess.STDOUT)
        try:
            deadline = time.monotonic() + 120
            while "NCOM on udp" not in (tmp_path / "e.log").read_text(errors="replace"):
                assert time.monotonic() < deadline and proc.poll() is None, (tmp_path / "e.log").read_text()
                time.sleep(0.1)
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=30) == 0
        finally:
            terminate(proc)
