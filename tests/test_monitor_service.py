"""`driftgate monitor`: config checks, the clock-free MonitorCore, and the real process streaming
Zenoh messages (and surviving garbage) into an .rrd (no viewer is started)."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("rerun")

from driftgate.bus import keys  # noqa: E402
from driftgate.bus import messages as m  # noqa: E402
from driftgate.bus import session as zs  # noqa: E402
from driftgate.bus.service import ConfigFileError, ZenohSection, load_config, write_config  # noqa: E402
from driftgate.bus.messages import ControllerMode as Mode  # noqa: E402
from driftgate.monitor.service import MonitorCore, MonitorServiceConfig, check_monitor_config  # noqa: E402
from _shared_drives import note_count as _note_count  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DRIFTGATE = str(Path(sys.executable).with_name("driftgate"))
RERUN = str(Path(sys.executable).with_name("rerun"))


def test_deploy_example_loads_and_round_trips(tmp_path):
    cfg = load_config(ROOT / "deploy" / "monitor.toml", MonitorServiceConfig)
    check_monitor_config(cfg)
    assert cfg.grpc_addr == "127.0.0.1:9876" and not cfg.spawn_viewer
    p = write_config(cfg, tmp_path / "monitor.toml")
    assert load_config(p, MonitorServiceConfig) == cfg


@pytest.mark.parametrize("field, value, match", [
    ("grpc_addr", "0.0.0.0:9876", "loopback"),
    ("grpc_addr", "rerun+http://192.168.1.20:9876/proxy", "not a loopback"),
    ("decimation", 0, "decimation=0"),
    ("queue_size", 1, "queue_size=1"),
    ("mission", "nosuch", "nosuch"),
    ("overrides", ["plant.mu=wet"], "plant.mu"),
])
def test_bad_values_are_one_line_errors(field, value, match):
    cfg = MonitorServiceConfig(**{field: value})
    with pytest.raises(ConfigFileError, match=match) as e:
        check_monitor_config(cfg)
    assert "\n" not in str(e.value)


def test_no_sink_is_an_error_and_remote_viewer_needs_the_car_network_flag():
    with pytest.raises(ConfigFileError, match="no sink"):
        check_monitor_config(MonitorServiceConfig(grpc_addr=""))
    remote = "rerun+http://192.168.1.20:9876/proxy"
    check_monitor_config(MonitorServiceConfig(grpc_addr=remote, zenoh=ZenohSection(allow_non_loopback=True)))
    check_monitor_config(MonitorServiceConfig(grpc_addr="rerun+http://localhost:9876/proxy"))


def test_cli_config_error_exits_2(tmp_path):
    p = tmp_path / "monitor.toml"
    p.write_text('grpc_addr = "10.0.0.1:9876"\n')
    res = subprocess.run([DRIFTGATE, "monitor", "--config", str(p)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2
    assert res.stderr.strip().count("\n") == 0 and "grpc_addr" in res.stderr


class _FakeBridge:
    def __init__(self):
        self.calls: list[tuple[str, object]] = []

    def __getattr__(self, name):
        if not name.startswith("log_"):
            raise AttributeError(name)
        return lambda *a: self.calls.append((name, a[0] if len(a) == 1 else a))


def test_core_routes_each_topic():
    b = _FakeBridge()
    core = MonitorCore(b)
    core.on_message("ins/state", m.InsState(t_ns=1, beta_rad=-0.5))
    core.on_message("control/command", m.ControlCommand(t_ns=2, mode=int(Mode.DRIFT)))
    core.on_message("vehicle/feedback", m.VehicleFeedback(t_ns=3, engine_torque_nm=250.0))
    st = m.GatewayStatus(t_ns=4, state=m.MODE_ACTIVE, commands_rx=10)
    core.on_message("gateway/status", st)
    core.on_message("gateway/status", m.GatewayStatus(t_ns=5, state=m.MODE_ACTIVE, commands_rx=11))  # rx only
    core.on_message("gateway/status", m.GatewayStatus(t_ns=6, state=m.MODE_SAFE_STOP, safe_stop_reason="watchdog_timeout",
                                                      watchdog_trips=1))
    names = [c[0] for c in b.calls if c[0] != "log_event"]
    # every status reaches the bridge (it redraws at each change of state, else at 2 Hz: live counters)
    assert names == ["log_ins_state", "log_command", "log_feedback"] + ["log_gateway_status"] * 3
    # the mode timeline: each change of the controller's mode and of the gateway's state, once
    events = [c[1] for c in b.calls if c[0] == "log_event"]
    assert [(round(t * 1e9), text, level) for t, text, level in events] == [
        (2, "controller DRIFT", "INFO"), (4, "gateway ACTIVE", "INFO"),
        (6, "gateway ACTIVE -> SAFE_STOP (watchdog_timeout)", "WARN")]
    b.calls[-1] = [c for c in b.calls if c[0] == "log_gateway_status"][-1]
    assert b.calls[-1][1].safe_stop_reason == "watchdog_timeout"
    assert core.counts["gateway/status"] == 3 and core.counts["ins/state"] == 1


def test_bridge_draws_gateway_status_and_feedback(tmp_path):
    from driftgate.monitor.rerun_bridge import RerunBridge

    path = tmp_path / "gw.rrd"
    with RerunBridge("test-gw", save_path=path) as bridge:
        bridge.log_feedback(m.VehicleFeedback(t_ns=10_000_000, steer_angle_rad=-0.2, engine_torque_nm=321.0,
                                              brake_torque_nm=12.0))
        bridge.log_gateway_status(m.GatewayStatus(t_ns=20_000_000, state=m.MODE_SAFE_STOP,
                                                  safe_stop_reason="watchdog_timeout", watchdog_trips=1))
    out = subprocess.run([RERUN, "rrd", "print", "-vvv", str(path)], capture_output=True, text=True, timeout=60).stdout
    assert "/status/gateway" in out and "SAFE_STOP" in out and "watchdog_timeout" in out
    assert "/plots/torque/tau" in out and "[321.0]" in out


@pytest.mark.integration
class _SlowBridge:
    """A RerunBridge that takes 2 ms a message (a monitor on a loaded machine)."""

    grpc_uri = "slow"

    def __init__(self, *a, **kw):  # noqa: ARG002
        self.drawn = 0

    def __getattr__(self, name):
        if not name.startswith("log_"):
            raise AttributeError(name)

        def draw(*a):  # noqa: ARG001
            time.sleep(0.002)
            self.drawn += 1
        return draw

    def flush_scalars(self):
        pass

    def set_monitor_counts(self, received, dropped):
        pass

    def close(self, timeout_s=0.0):  # noqa: ARG002
        pass


class _FakeShell:
    def __init__(self):
        self.stop = threading.Event()
        self.errors = type("E", (), {"count": lambda self, what: None})()
        self.cbs: dict = {}
        self.beats: list[tuple[float, str]] = []

    def subscribe(self, name, cb):
        self.cbs[name] = cb

    def ready(self, text=""):
        pass

    def beat(self, t_ns, status=0, note=""):  # noqa: ARG002
        self.beats.append((time.monotonic(), note))

    def keepalive_tick(self):
        pass


def test_a_monitor_that_falls_behind_keeps_beating_and_drops_the_oldest(monkeypatch):
    """Messages arrive faster than the bridge draws them: the queue drops the oldest, and the loop
    still beats (and feeds systemd's watchdog) every flush period instead of draining forever."""
    from driftgate.monitor import rerun_bridge, service

    monkeypatch.setattr(rerun_bridge, "RerunBridge", _SlowBridge)
    shell = _FakeShell()
    cfg = MonitorServiceConfig(grpc_addr="", rrd_path="", mission="", queue_size=200, flush_period_s=0.1)
    rc: list[int] = []
    loop = threading.Thread(target=lambda: rc.append(service.run(cfg, shell)))
    loop.start()
    try:
        deadline = time.monotonic() + 30.0
        while "ins/state" not in shell.cbs:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        cb = shell.cbs["ins/state"]
        t0 = time.monotonic()
        k = 0
        while time.monotonic() - t0 < 3.0:  # ~10x what a 2 ms bridge can draw
            for _ in range(50):
                cb(m.InsState(t_ns=k, seq=k), 0)
                k += 1
            time.sleep(0.01)
        flood = [(t, note) for t, note in shell.beats if t0 + 0.5 <= t <= t0 + 3.0]
    finally:
        shell.stop.set()
        loop.join(30.0)
    assert rc == [0]
    # a beat every ~0.1 s through the flood; without the bound none until the flood ends (the
    # margins are for a loaded machine: this thread and the loop share one interpreter)
    assert len(flood) >= 4, shell.beats
    gaps = [b[0] - a[0] for a, b in zip(flood, flood[1:])]
    assert max(gaps) < 1.5, gaps
    last = flood[-1][1]
    received, dropped = _note_count(last, "received"), _note_count(last, "dropped")
    assert received > 0 and dropped > 0 and received + dropped <= k, last


def test_monitor_process_streams_to_rrd_and_survives_garbage(tmp_path):
    """A peer session stands in for the system: it publishes a second of live traffic plus malformed
    payloads; the monitor process (a Zenoh client of it) records them and stops on SIGTERM."""
    ep = zs.loopback_endpoint(zs.free_tcp_port())
    sess = zs.open_session("peer", listen=[ep])
    rrd = tmp_path / "live.rrd"
    cfg = MonitorServiceConfig(zenoh=ZenohSection(mode="client", connect=[ep]), grpc_addr="", rrd_path=str(rrd),
                               decimation=2, flush_period_s=0.05)
    cfg_path = write_config(cfg, tmp_path / "monitor.toml")
    beats: list[m.Heartbeat] = []
    got_beat = threading.Event()

    def on_beat(sample):
        beats.append(m.decode(sample.payload.to_bytes(), m.Heartbeat))
        got_beat.set()

    hb_sub = sess.declare_subscriber(keys.health_key("amg", "monitor"), on_beat)
    proc = subprocess.Popen([DRIFTGATE, "monitor", "--config", str(cfg_path)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert got_beat.wait(60.0), "no heartbeat from the monitor"
        time.sleep(0.5)  # its subscribers are declared before the first beat; let them propagate
        put = {name: sess.declare_publisher(keys.key("amg", name)) for name in
               ("ins/state", "control/command", "vehicle/feedback", "gateway/status")}
        put["ins/state"].put(b"\x00garbage")
        put["gateway/status"].put(b"{not msgpack")
        for k in range(100):
            t = 1_000_000_000 + k * 10_000_000
            put["ins/state"].put(m.encode(m.InsState(t_ns=t, x_m=0.1 * k, beta_rad=-0.45, speed_mps=12.5, seq=k)))
            put["control/command"].put(m.encode(m.ControlCommand(t_ns=t, seq=k, engine_torque_nm=400.0,
                                                                 mode=int(Mode.DRIFT))))
            put["vehicle/feedback"].put(m.encode(m.VehicleFeedback(t_ns=t, engine_torque_nm=390.0, seq=k)))
            if k % 10 == 0:
                put["gateway/status"].put(m.encode(m.GatewayStatus(t_ns=t, state=m.MODE_ACTIVE, commands_rx=k)))
            time.sleep(0.01)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and not (beats and beats[-1].decode_errors >= 2
                                                   and (_note_count(beats[-1].note, "received") or 0) >= 300):
            time.sleep(0.1)
        assert beats[-1].decode_errors >= 2, beats[-1]
        assert proc.poll() is None, "the monitor died on garbage"
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
        for p in put.values():
            p.undeclare()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        hb_sub.undeclare()
        sess.close()
    assert "monitor: streaming" in out
    printed = subprocess.run([RERUN, "rrd", "print", "-vvv", str(rrd)], capture_output=True, text=True,
                             timeout=60).stdout
    for entity in ("/world/track", "/world/car", "/plots/sideslip/beta", "/plots/torque/tau_cmd", "/plots/torque/tau",
                   "/status/gateway", "/status/mode"):
        assert entity in printed, entity
    assert "[-0.45]" in printed and "[390.0]" in printed


def test_a_monitor_started_before_its_router_waits_for_it_and_stops_cleanly_while_waiting(tmp_path):
    """Zenoh's client tries once; the monitor (any client-mode service) tries again until the router
    is there, saying so, and a SIGTERM while it waits ends it with status 0 and no traceback."""
    ep = zs.loopback_endpoint(zs.free_tcp_port())
    cfg = MonitorServiceConfig(zenoh=ZenohSection(mode="client", connect=[ep]), grpc_addr="",
                               rrd_path=str(tmp_path / "live.rrd"))
    cfg_path = write_config(cfg, tmp_path / "monitor.toml")
    log_path = tmp_path / "monitor.log"
    text = lambda: log_path.read_text(errors="replace")  # noqa: E731

    def start():
        with open(log_path, "wb") as log:
            return subprocess.Popen([DRIFTGATE, "monitor", "--config", str(cfg_path)], stdout=log,
                                    stderr=subprocess.STDOUT)

    def wait_for(proc, pattern):
        deadline = time.monotonic() + 120.0
        while pattern not in text():
            assert proc.poll() is None and time.monotonic() < deadline, text()
            time.sleep(0.05)

    proc = start()
    sess = None
    try:
        wait_for(proc, "no session with the Zenoh router yet")
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0, text()
        assert "Traceback" not in text() and "streaming" not in text(), text()
        proc = start()
        wait_for(proc, "no session with the Zenoh router yet")
        time.sleep(1.0)  # a few more failed attempts
        sess = zs.open_session("peer", listen=[ep])  # the router comes up
        got_beat = threading.Event()
        hb_sub = sess.declare_subscriber(keys.health_key("amg", "monitor"), lambda _s: got_beat.set())
        assert got_beat.wait(60.0), text()
        hb_sub.undeclare()
        assert proc.poll() is None
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0, text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        if sess is not None:
            sess.close()
    assert "monitor: streaming" in text() and "Traceback" not in text(), text()


@pytest.mark.slow
def test_up_sim_streams_live_to_a_rerun_server_and_a_killed_monitor_changes_nothing(killed_clients_drive,
                                                                                       lockstep_ref):
    """A real Rerun gRPC server process on 127.0.0.1 (`rerun --serve-grpc`, saving what it receives);
    the monitor service, a client of `up --sim`'s router, streams to it mid-drift and is then killed
    (kill -9) once its heartbeat reports 2000 messages drawn in the drift. What reached the server
    is read back with Rerun's own CLI: the world, the tangent space, the plots and the text panels;
    and the drive is `driftgate sim`'s to the last bit. (The suite's shared drive,
    tests/_shared_drives.py: its recorder is killed too.)"""
    import re

    from test_services_up import assert_same_log
    from test_monitor import _rrd

    d = killed_clients_drive
    assert d.rc == 0, d.text
    log = d.monitor_log.read_text(errors="replace")
    assert d.notes["monitor_rc"] == -signal.SIGKILL, (d.notes, log)  # alive until killed mid-drift
    assert "Traceback" not in log, log
    assert_same_log(lockstep_ref, d.out)
    # the server's stream file has no footer (it was stopped, not finished): read its chunks with
    # `rerun rrd stats` (entity path: chunks), not `verify`
    chunks = {p: int(n) for p, n in re.findall(r"^(/[^\s:]+): (\d+)$", _rrd("stats", str(d.rerun_saved)), flags=re.M)}
    for p in ("/world/track", "/world/car", "/world/prediction", "/tangent_space/boundary", "/tangent_space/demand",
              "/plots/sideslip/beta", "/plots/wheel_speed/omega_des", "/status/gateway", "/status/events",
              "/status/health"):
        assert p in chunks, (p, sorted(chunks))
    # seconds of drift streamed: scalars in batches, the tangent space at the debug rate
    assert chunks["/plots/sideslip/beta"] > 100 and chunks["/tangent_space/boundary"] > 5, chunks
