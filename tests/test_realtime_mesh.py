"""The latency path's set-up: the [realtime] section (validation, applying it in a process, the
refusal without privileges), `up`'s CPU/priority layout and its peer mesh."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

from driftgate.bus.service import ConfigFileError, RealtimeSection, ServiceConfig, check_config
from driftgate.simulator.up import SCHED_PRIORITY, SERVICES, mesh_sections, realtime_sections


def test_realtime_section_validation():
    ok = ServiceConfig(realtime=RealtimeSection(sched_priority=30, cpus=[0]))
    check_config(ok)
    for bad in (RealtimeSection(sched_priority=-1), RealtimeSection(sched_priority=50),
                RealtimeSection(cpus=[os.cpu_count() or 1]), RealtimeSection(cpus=[0, 0]), RealtimeSection(cpus=[-1])):
        with pytest.raises(ConfigFileError, match="realtime"):
            check_config(ServiceConfig(realtime=bad))


def test_layout_gives_the_path_its_own_cpu():
    rt = realtime_sections([0, 1])
    assert set(rt) == set(SERVICES)
    for name in ("estimator", "controller", "gateway"):
        assert rt[name].cpus == [1]
    assert rt["simulator"].cpus == [0]
    # each stage above the one feeding it, the gateway on top, the plant below the path
    p = {n: r.sched_priority for n, r in rt.items()}
    assert p["gateway"] > p["controller"] > p["estimator"] > p["simulator"] > 0
    assert p == SCHED_PRIORITY
    four = realtime_sections([0, 1, 2, 3])
    assert four["gateway"].cpus == [3] and four["simulator"].cpus == [0, 1, 2]
    one = realtime_sections([0])  # one CPU: priorities only, nothing pinned
    assert all(r.cpus == [] for r in one.values()) and one["gateway"].sched_priority == 30


def test_mesh_links_every_pair_and_the_relay():
    relay = "tcp/127.0.0.1:7000"
    peers = {n: f"tcp/127.0.0.1:{7001 + i}" for i, n in enumerate(SERVICES)}
    z = mesh_sections(relay, peers)
    for n in SERVICES:  # low-latency peers, each linked to the router's relay
        assert z[n].mode == "peer" and z[n].listen == [peers[n]] and z[n].connect[0] == relay and z[n].lowlatency
    for a in SERVICES:
        for b in SERVICES:
            if a != b:  # exactly one of the two connects to the other
                assert (peers[b] in z[a].connect) != (peers[a] in z[b].connect), (a, b)


APPLY = textwrap.dedent(
    """
    import os, sys
    from driftgate.bus.service import RealtimeSection, apply_realtime
    if sys.argv[1] == "nobody":
        os.setgid(65534); os.setuid(65534)  # no CAP_SYS_NICE any more
    print(apply_realtime(RealtimeSection(sched_priority=5, cpus=[0])))
    print(os.sched_getscheduler(0) == os.SCHED_FIFO, sorted(os.sched_getaffinity(0)))
    """
)


def _apply(who: str) -> list[str]:
    r = subprocess.run([sys.executable, "-c", APPLY, who], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return r.stdout.strip().splitlines()


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to set SCHED_FIFO and to drop to nobody")
def test_apply_realtime_sets_fifo_and_affinity_and_says_when_refused():
    said, state = _apply("root")
    assert said == "CPUs [0], SCHED_FIFO 5" and state == "True [0]"
    said, state = _apply("nobody")  # an unprivileged service runs on, normally scheduled, and says why
    assert "SCHED_FIFO 5 refused" in said and "normal scheduling" in said and state.startswith("False")


def test_controller_service_stops_with_status_1_when_its_core_raises(monkeypatch, capsys):
    """The step runs in the Zenoh callback: an exception there must not vanish into a counter —
    the service stops and returns 1 (its process exits 1; the gateway's watchdog safe-stops)."""
    import threading
    import time

    from driftgate.bus import keys, messages as m
    from driftgate.bus import session as zs
    from driftgate.bus.service import Shell, ZenohSection
    from driftgate.controller import service as cs

    class Broken:
        def reset(self, ins, fb):
            pass

        def step(self, ins, fb):
            raise RuntimeError("core bug")

    monkeypatch.setattr("driftgate.controller.base.make_controller", lambda mission: Broken())
    ep = zs.loopback_endpoint(zs.free_tcp_port())
    cfg = cs.ControllerServiceConfig(zenoh=ZenohSection(mode="peer", listen=[ep], connect=[]), warm_up=False)
    shell = Shell("controller", cfg, install_signals=False)
    rc: list[int] = []
    th = threading.Thread(target=lambda: rc.append(cs.run(cfg, shell)), daemon=True)
    th.start()
    pub = zs.open_session("peer", connect=[ep])
    try:
        deadline = time.monotonic() + 30.0
        k = 0
        while th.is_alive() and time.monotonic() < deadline:
            k += 1
            pub.put(keys.key("amg", "ins/state"), m.encode(m.InsState(t_ns=k, seq=k)))
            time.sleep(0.02)
        th.join(5.0)
    finally:
        pub.close()
        shell.close()
    assert rc == [1]
    assert isinstance(shell.failed, RuntimeError)
    assert "core bug" in capsys.readouterr().err
