"""The estimator process takes NCOM only from its configured INS (`ncom_source`): datagrams from
any other sender are dropped and counted, and never become a state."""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import time

import pytest

from _procs import terminate
from driftgate.bus import keys
from driftgate.bus import messages as m
from driftgate.bus import session as zs
from driftgate.bus.service import ClockSection, ConfigFileError, ZenohSection, write_config
from driftgate.estimator.frames import GeodeticOrigin
from driftgate.estimator.service import EstimatorServiceConfig, check_estimator_config
from driftgate.simulator.ncom_emulator import NcomEmulator


def _udp(port: int = 0) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", port))
    return s


def test_ncom_from_another_sender_than_the_ins_is_dropped_and_counted(tmp_path):
    ins, intruder = _udp(), _udp()
    ins_port = ins.getsockname()[1]
    ncom_port, zport = zs.free_tcp_port(), zs.free_tcp_port()  # (UDP and TCP ports: free enough here)
    cfg = EstimatorServiceConfig(ncom_port=ncom_port, ncom_source=f"127.0.0.1:{ins_port}",
                                 origin_lat_deg=48.1351, origin_lon_deg=11.582, origin_alt_m=520.0,
                                 zenoh=ZenohSection(mode="peer", listen=[f"tcp/127.0.0.1:{zport}"], connect=[],
                                                    lowlatency=True),
                                 clock=ClockSection(mode="wall"))
    write_config(cfg, tmp_path / "estimator.toml")
    log = open(tmp_path / "estimator.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "driftgate", "estimator", "--config", str(tmp_path / "estimator.toml")],
                            stdout=log, stderr=subprocess.STDOUT)
    states: list[m.InsState] = []
    lock = threading.Lock()
    session = None
    try:
        deadline = time.monotonic() + 120
        while "NCOM on udp" not in (tmp_path / "estimator.log").read_text(errors="replace"):
            assert time.monotonic() < deadline and proc.poll() is None, (tmp_path / "estimator.log").read_text()
            time.sleep(0.1)
        session = zs.open_session("peer", connect=f"tcp/127.0.0.1:{zport}", lowlatency=True)

        def on_state(sample) -> None:
            with lock:
                states.append(m.decode(sample.payload.to_bytes(), m.InsState))

        session.declare_subscriber(keys.key(keys.DEFAULT_VEHICLE, "ins/state"), on_state)
        # linked, with the subscription above declared (in order, on the same link): a heartbeat
        # came back (a fixed sleep could lose them on a loaded machine)
        beat = threading.Event()
        session.declare_subscriber(keys.health_key(keys.DEFAULT_VEHICLE, "estimator"), lambda _s: beat.set())
        assert beat.wait(60.0), (tmp_path / "estimator.log").read_text()
        em = NcomEmulator(GeodeticOrigin(48.1351, 11.582, 520.0))
        for k in range(30):  # the intruder first: valid packets, at the right port
            intruder.sendto(em.packet(k * 10_000_000, 1000.0, 1000.0, 0.0, 5.0, 0.0, 0.0), ("127.0.0.1", ncom_port))
            time.sleep(0.005)
        time.sleep(0.5)
        with lock:
            assert [s for s in states if s.valid] == []  # none of it became a state
        for k in range(30):
            ins.sendto(em.packet((30 + k) * 10_000_000, 1.0, 2.0, 0.0, 5.0, 0.0, 0.0), ("127.0.0.1", ncom_port))
            time.sleep(0.01)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            with lock:
                good = [s for s in states if s.valid]
            if len(good) >= 25:
                break
            time.sleep(0.1)
        assert len(good) >= 25 and all(abs(s.x_m - 1.0) < 0.01 for s in good), good[:3]
        text = (tmp_path / "estimator.log").read_text(errors="replace")
        assert f"from 127.0.0.1:{intruder.getsockname()[1]}, not the INS" in text, text
    finally:
        if session is not None:
            session.close()
        terminate(proc)
        log.close()
        ins.close()
        intruder.close()


@pytest.mark.parametrize("bad", ["ins.local", "127.0.0.1:0", "127.0.0.1:99999", "1.2.3:4", "127.0.0.1:x"])
def test_a_bad_ncom_source_is_a_config_error(bad):
    with pytest.raises(ConfigFileError, match="ncom_source"):
        check_estimator_config(EstimatorServiceConfig(ncom_source=bad))
