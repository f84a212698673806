"""`driftgate operator arm|disarm|estop` as a process, against a real router and gateway process
(the wall clock; nothing here races a deadline tighter than the key's 0.5 s): arm, release,
e-stop latched against a new arm, disarm clears it."""

from __future__ import annotations

import contextlib
import subprocess
import sys
import time

import pytest

from _procs import terminate
from driftgate.bus import session as zs
from driftgate.bus.service import ClockSection, ZenohSection, write_config
from driftgate.gateway.service import GatewayServiceConfig


def _tool(port: int, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "driftgate", "operator", *args, "--endpoint",
                           f"tcp/127.0.0.1:{port}", "--name", "test"], capture_output=True, text=True, timeout=120)


@contextlib.contextmanager
def _car(tmp_path, secrets: str = ""):
    """A router with its relay and a gateway (no controller, no ECU: it stays OFF or ARMED);
    `secrets`: both with authentication and access control (bus/acl.py)."""
    port, mesh = zs.free_tcp_port(), zs.free_tcp_port()
    logs = [open(tmp_path / n, "wb") for n in ("router.log", "gateway.log")]
    procs = [subprocess.Popen([sys.executable, "-m", "driftgate", "router", "--listen", f"tcp/127.0.0.1:{port}",
                               "--mesh", f"tcp/127.0.0.1:{mesh}", *(["--secrets", secrets] if secrets else [])],
                              stdout=logs[0], stderr=subprocess.STDOUT)]
    cfg = GatewayServiceConfig(zenoh=ZenohSection(mode="peer", connect=[f"tcp/127.0.0.1:{mesh}"],
                                                  listen=[zs.loopback_endpoint(zs.free_tcp_port())], lowlatency=True,
                                                  identity="gateway" if secrets else "", secrets=secrets),
                               clock=ClockSection(mode="wall"), can_interface="zenoh", can_channel="vehicle")
    write_config(cfg, tmp_path / "gateway.toml")
    time.sleep(1.0)
    procs.append(subprocess.Popen([sys.executable, "-m", "driftgate", "gateway", "--config",
                                   str(tmp_path / "gateway.toml")], stdout=logs[1], stderr=subprocess.STDOUT))
    try:
        deadline = time.monotonic() + 120
        while "wall clock" not in (tmp_path / "gateway.log").read_text(errors="replace"):
            assert time.monotonic() < deadline and procs[1].poll() is None, (tmp_path / "gateway.log").read_text()
            time.sleep(0.1)
        yield port, procs
    finally:
        for p in reversed(procs):
            terminate(p)
        for f in logs:
            f.close()


@pytest.fixture()
def car(tmp_path):
    with _car(tmp_path) as c:
        yield c


def test_on_the_secure_router_only_the_operator_identity_arms(tmp_path):
    """The car's configuration (router and gateway with credentials and access control): the
    operator tool without credentials cannot even join, nor with another identity's password
    under the operator's name; with the operator's credentials it arms the gateway."""
    import shutil

    from driftgate.bus import acl

    sec = acl.Secrets.create(tmp_path / "sec")
    forged = tmp_path / "forged"
    forged.mkdir(mode=0o700)
    shutil.copy(sec.dir / "trackside.key", forged / "operator.key")  # the trackside's password, the operator's name
    with _car(tmp_path, str(sec.dir)) as (port, procs):
        r = _tool(port, "arm", "--hold", "1")
        assert r.returncode == 1 and "could not join the Zenoh router" in r.stdout, r.stdout + r.stderr
        r = _tool(port, "arm", "--hold", "1", "--secrets", str(forged))
        assert r.returncode == 1 and "refused the operator's credentials" in r.stdout, r.stdout + r.stderr
        r = _tool(port, "arm", "--hold", "1.5", "--secrets", str(sec.dir))
        assert r.returncode == 0 and "gateway ARMED" in r.stdout, r.stdout + r.stderr + (tmp_path / "gateway.log").read_text()
        assert all(p.poll() is None for p in procs)


def test_the_operator_key_arms_estops_latched_and_disarms_over_the_router(car, tmp_path):
    port, procs = car
    r = _tool(port, "arm", "--hold", "1.5")
    assert r.returncode == 0 and "gateway ARMED" in r.stdout and "key released: disarm sent" in r.stdout, \
        r.stdout + r.stderr + (tmp_path / "gateway.log").read_text()
    r = _tool(port, "estop")
    assert r.returncode == 0 and "gateway OFF (operator_estop)" in r.stdout, r.stdout + r.stderr
    # latched: a new arm is refused, and letting go of it does not clear the latch
    r = _tool(port, "arm", "--hold", "1")
    assert r.returncode == 1 and "NOT reached" in r.stdout and "disarm sent" not in r.stdout, r.stdout
    r = _tool(port, "arm", "--hold", "1")
    assert r.returncode == 1 and "gateway OFF (operator_estop)" in r.stdout, r.stdout
    r = _tool(port, "disarm")
    assert r.returncode == 0 and "done (disarm)" in r.stdout, r.stdout
    r = _tool(port, "arm", "--hold", "1")
    assert r.returncode == 0 and "gateway ARMED" in r.stdout, r.stdout
    assert all(p.poll() is None for p in procs)  # nobody crashed on the way


def test_the_operator_tool_without_a_router_says_so_and_fails():
    port = zs.free_tcp_port()
    r = subprocess.run([sys.executable, "-m", "driftgate", "operator", "estop", "--endpoint",
                        f"tcp/127.0.0.1:{port}"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and f"could not join the Zenoh router at tcp/127.0.0.1:{port}" in r.stdout, r.stdout + r.stderr


def test_a_restarted_gateway_is_never_re_armed_by_a_held_key(tmp_path):
    """systemd restarts a gateway that crashed (here: kill -9 and start it again) while the operator
    holds the key: the new gateway comes up OFF and stays OFF; the tool does not arm it again (one
    press arms once), says so and exits 1."""
    import os
    import signal

    with _car(tmp_path) as (port, procs):
        tool = subprocess.Popen([sys.executable, "-m", "driftgate", "operator", "arm", "--hold", "60", "--endpoint",
                                 f"tcp/127.0.0.1:{port}", "--name", "test"], stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
        try:
            lines: list[str] = []
            while tool.poll() is None and not any("gateway ARMED" in ln for ln in lines):
                lines.append(tool.stdout.readline())
            assert any("gateway ARMED" in ln for ln in lines), lines
            os.kill(procs[1].pid, signal.SIGKILL)
            procs[1].wait(timeout=30)
            log = open(tmp_path / "gateway2.log", "wb")
            procs[1] = subprocess.Popen([sys.executable, "-m", "driftgate", "gateway", "--config",
                                         str(tmp_path / "gateway.toml")], stdout=log, stderr=subprocess.STDOUT)
            log.close()
            rest, _ = tool.communicate(timeout=120)
            lines.append(rest)
        finally:
            terminate(tool)
        text = "".join(lines)
        assert tool.returncode == 1 and "not re-arming" in text, text
        assert "gateway ARMED" not in text.split("gateway OFF")[-1], text  # never ARMED again after the restart
        r = _tool(port, "disarm")  # the new gateway is up, and OFF
        assert r.returncode == 0 and "gateway OFF" in r.stdout, r.stdout + r.stderr


def test_a_restarted_controller_never_re_arms_and_a_deliberate_re_arm_does(tmp_path):
    """Router, gateway and controller processes (the car's wall clock; the test plays the INS,
    100 Hz of ins/state into the mesh). The operator arms and activates; the controller is killed
    (kill -9) and started again, as systemd's Restart=on-failure does: the gateway goes to
    SAFE_STOP and stays there although the new controller's commands flow and the operator still
    holds the key; a new arm is refused until a disarm; after the disarm a deliberate arm and
    activate take the car again."""
    import os
    import signal
    import threading

    from driftgate.bus import messages as m
    from driftgate.controller.service import ControllerServiceConfig

    with _car(tmp_path) as (port, procs):
        gw_cfg = tomllib_load(tmp_path / "gateway.toml")
        mesh = gw_cfg["zenoh"]["connect"][0]
        ctl_ep = zs.loopback_endpoint(zs.free_tcp_port())
        cfg = ControllerServiceConfig(zenoh=ZenohSection(mode="peer", connect=[mesh] + gw_cfg["zenoh"]["listen"],
                                                         listen=[ctl_ep], lowlatency=True),
                                      clock=ClockSection(mode="wall"), debug_every=0)
        write_config(cfg, tmp_path / "controller.toml")

        def start_controller(n: int) -> subprocess.Popen:
            log = open(tmp_path / f"controller{n}.log", "wb")
            p = subprocess.Popen([sys.executable, "-m", "driftgate", "controller", "--config",
                                  str(tmp_path / "controller.toml")], stdout=log, stderr=subprocess.STDOUT)
            log.close()
            return p

        ins = zs.open_session("peer", connect=[ctl_ep], lowlatency=True)
        watch = zs.join_router([f"tcp/127.0.0.1:{port}"])
        states: list[tuple[float, int]] = []
        cmds: list[int] = []
        watch.declare_subscriber("drift/amg/gateway/status",
                                 lambda s: states.append((time.monotonic(), m.decode(s.payload.to_bytes(),
                                                                                     m.GatewayStatus).state)))
        cmd_t: list[float] = []

        def on_cmd(s) -> None:
            cmd_t.append(time.monotonic())
            cmds.append(m.decode(s.payload.to_bytes(), m.ControlCommand).seq)

        watch.declare_subscriber("drift/amg/control/command", on_cmd)

        def wait_steady(proc, log_name) -> None:
            """Until the command stream has run settle_s without a gap over gap_s, as `up` arms
            (an operator's green lights): right after a start the services still load code."""
            from driftgate.simulator.up import SETTLE_MAX_GAP_S as gap_s
            from driftgate.simulator.up import SETTLE_S as settle_s

            deadline = time.monotonic() + 180
            while True:
                ts, now = cmd_t[-400:], time.monotonic()
                gaps = [i for i in range(1, len(ts)) if ts[i] - ts[i - 1] > gap_s]
                since = ts[gaps[-1]] if gaps else (ts[0] if ts else now)
                if ts and now - ts[-1] < gap_s and now - since >= settle_s and len(ts) > 100:
                    return
                assert time.monotonic() < deadline and proc.poll() is None, (tmp_path / log_name).read_text()
                time.sleep(0.02)

        stop = threading.Event()

        def feed() -> None:
            pub = ins.declare_publisher("drift/amg/ins/state", express=True)
            seq = 0
            while not stop.wait(0.01):
                seq += 1
                pub.put(m.encode(m.InsState(t_ns=time.monotonic_ns(), seq=seq, valid=True, nav_status=4)))

        feeder = threading.Thread(target=feed, daemon=True)
        feeder.start()
        ctl = start_controller(1)
        try:
            wait_steady(ctl, "controller1.log")
            tool = subprocess.Popen([sys.executable, "-m", "driftgate", "operator", "arm", "--activate", "--hold", "60",
                                     "--endpoint", f"tcp/127.0.0.1:{port}", "--name", "test"],
                                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            lines: list[str] = []
            while tool.poll() is None and not any("gateway ACTIVE" in ln for ln in lines):
                lines.append(tool.stdout.readline())
            # on this shared machine's wall clock a true watchdog trip can come between ARMED and
            # ACTIVE (seen once in CI: commands 33 ms apart on a loaded host): the gateway is then in
            # a latched SAFE_STOP already and the key lets go (handled), and the restart below must
            # not re-arm it all the same
            active = any("gateway ACTIVE" in ln for ln in lines)
            assert active or any("SAFE_STOP (watchdog" in ln for ln in lines), lines
            os.kill(ctl.pid, signal.SIGKILL)
            ctl.wait(timeout=30)
            rest, _ = tool.communicate(timeout=60)  # the key's holder sees the safe stop and lets go
            assert tool.returncode == 1 and "not re-arming" in "".join(lines) + rest, lines + [rest]
            n_before = len(cmds)
            t_restart = time.monotonic()
            ctl = start_controller(2)  # systemd: Restart=on-failure
            deadline = time.monotonic() + 180
            while not (len(cmds) > n_before and cmds[-1] < 1000):  # the new controller's stream (seq from 1)
                assert time.monotonic() < deadline and ctl.poll() is None, (tmp_path / "controller2.log").read_text()
                time.sleep(0.1)
            r = _tool(port, "arm", "--activate", "--hold", "1.5")
            assert r.returncode == 1 and "NOT reached" in r.stdout, r.stdout  # latched: arm refused
            after = [st for t, st in states if t > t_restart]
            assert after and m.MODE_ACTIVE not in after and after[-1] == m.MODE_SAFE_STOP, after[-20:]
            r = _tool(port, "disarm")
            assert r.returncode == 0, r.stdout
            wait_steady(ctl, "controller2.log")
            r = _tool(port, "arm", "--activate", "--hold", "1.5")  # the deliberate re-arm
            assert "gateway ACTIVE" in r.stdout, r.stdout + (tmp_path / "gateway.log").read_text()
            # on this shared machine's wall clock a true watchdog trip can end the hold early: then
            # the gateway says so and the key lets go (handled), otherwise the key is released at the end
            assert r.returncode == 0 or ("SAFE_STOP (watchdog" in r.stdout and "not re-arming" in r.stdout), r.stdout
        finally:
            stop.set()
            feeder.join(timeout=5)
            terminate(ctl)
            ins.close()
            watch.close()


def tomllib_load(path):
    import tomllib

    return tomllib.loads(path.read_text())


def _estop_against(status_after_s: float | None, monkeypatch, confirm_s: float = 5.0):
    """`operator estop` (in this process) against a router whose fake gateway says nothing for
    `status_after_s` after the first request, then SAFE_STOP (None: never): (exit status, what it
    said, [(time, request)] received)."""
    import threading

    from driftgate.bus import messages as m
    from driftgate.bus import operator_key

    monkeypatch.setattr(operator_key, "CONFIRM_S", confirm_s)
    ep = zs.loopback_endpoint(zs.free_tcp_port())
    router = zs.open_session("router", listen=[ep])
    requests: list[tuple[float, int]] = []
    done = threading.Event()
    pub = router.declare_publisher("drift/amg/gateway/status")
    router.declare_subscriber("drift/amg/operator/arm", lambda s: requests.append(
        (time.monotonic(), m.decode(s.payload.to_bytes(), m.OperatorArm).request)))

    def gateway():  # a status route that comes up late (a busy router), then the e-stop's state
        while not done.wait(0.1):
            if status_after_s is not None and requests and time.monotonic() - requests[0][0] >= status_after_s:
                pub.put(m.encode(m.GatewayStatus(t_ns=0, state=m.MODE_SAFE_STOP, safe_stop_reason="operator_estop")))

    t = threading.Thread(target=gateway)
    t.start()
    said: list[str] = []
    try:
        rc = operator_key.run("estop", ep, say=said.append)
    finally:
        done.set()
        t.join()
        router.close()
    return rc, said, requests


def test_an_estop_is_repeated_until_the_gateway_reports_it(monkeypatch):
    """The status came 2 s after the first request (a 0.5 s press): the e-stop was sent on until
    then, and the tool reports it done; without a status at all it gives up after CONFIRM_S."""
    from driftgate.bus import messages as m

    rc, said, reqs = _estop_against(2.0, monkeypatch)
    assert rc == 0 and any("done (estop)" in line for line in said), said
    assert {r for _, r in reqs} == {m.MODE_SAFE_STOP}
    assert 1.8 <= reqs[-1][0] - reqs[0][0] < 5.0, reqs[-1][0] - reqs[0][0]  # on until the status, not 0.5 s
    t0 = time.monotonic()
    rc, said, reqs = _estop_against(None, monkeypatch, confirm_s=1.0)
    took = time.monotonic() - t0
    assert rc == 1 and any("no gateway/status heard" in line for line in said), said
    # sent on past the 0.5 s press (every 0.1 s until 1.5 s: the last at ~1.4 s), and ended
    assert 0.9 <= reqs[-1][0] - reqs[0][0] < 1.5 + 3.0 and took < 30.0
