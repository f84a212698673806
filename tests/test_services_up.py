"""`driftgate up --sim`: real processes over Zenoh on 127.0.0.1 (integration).

Every run is on the simulated clock (the default) except the one wall-clock smoke test: the
watchdogs trip on simulated time there, so a loaded machine cannot trip them and no test repeats a
run. Free ports; every process a test starts is stopped by pid in a finally block (the supervisor,
any service pid it printed that is still alive, the observers)."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from _procs import alive, pids_in, stop_all, terminate  # tests/_procs.py
from driftgate.bus import session as zs
from driftgate.simulator.metrics import METRIC_KEYS

pytestmark = pytest.mark.integration
HERE = Path(__file__).resolve().parent


def _port_free(port: int) -> bool:
    """Nothing listens on `port` any more (TIME_WAIT entries of closed connections are the kernel's,
    not a process's: a plain bind() can fail on them for a minute although nothing holds the port)."""
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = open(table).read().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, _remote, state = line.split()[1:4]
            if state == "0A" and int(local.rsplit(":", 1)[1], 16) == port:  # 0A = LISTEN
                return False
    return True


def _start(tmp_path, *extra: str, port: int | None = None) -> tuple[subprocess.Popen, int, Path]:
    port = port or zs.free_tcp_port()
    out = tmp_path / "up"
    cmd = [sys.executable, "-m", "driftgate", "up", "--sim", "--out", str(out),
           "--endpoint", f"tcp/127.0.0.1:{port}", *extra]
    log = open(tmp_path / "up.txt", "wb")
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    log.close()
    return proc, port, out


def _text(tmp_path) -> str:
    return (tmp_path / "up.txt").read_text(errors="replace")


def _pids(tmp_path) -> list[int]:
    return pids_in(_text(tmp_path))


def _stock_client(port: int, timeout_s: float = 60.0):
    """A Zenoh session with Zenoh's default configuration (a client of up's router on `port`, no
    scouting), opened as soon as the router listens."""
    import zenoh

    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            return zenoh.open(cfg)
        except Exception:
            time.sleep(0.1)
    raise AssertionError(f"no Zenoh router on port {port} within {timeout_s:.0f} s")


def _wait_for(tmp_path, proc, pattern: str, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        if pattern in _text(tmp_path):
            return True
        time.sleep(0.2)
    return False


def _observer(endpoint: str, out: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(HERE / "observer_client.py"), endpoint, str(out)],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _assert_saw_everything(res: dict, from_start: bool, what: str) -> None:
    """At least 99.9 % of the sequence numbers of ins/state, control/command and vehicle/feedback
    (from the first one it saw; from 1 when it joined before the services) and of the CAN frames."""
    for key, r in res["seq"].items():
        assert r["received"] > 100, (what, key, r)
        if from_start:
            assert r["first"] == 1, (what, key, r)
        span = r["last"] - r["first"] + 1
        assert r["received"] >= 0.999 * span, (what, key, r)
    assert len(res["can"]) == 9, (what, res["can"])  # four command frames, five feedback frames
    for fid, r in res["can"].items():
        assert r["received"] >= 0.999 * (r["received"] + r["missed"]), (what, fid, r)


def assert_same_log(ref: Path, out: Path, min_rows: int = 4000, stopped_tail_s: float = 0.0) -> None:
    """`out/log.parquet` is `ref/log.parquet`: the same columns and rows, every value within 1e-9.
    stopped_tail_s > 0: `out` is a drive stopped before its end (SIGTERM), whose last rows are the
    stop's own (the gateway is stopped first, and the plant goes on without its commands): its rows
    before its last `stopped_tail_s` of simulated time are `ref`'s first ones."""
    a = pq.read_table(ref / "log.parquet").to_pydict()
    b = pq.read_table(out / "log.parquet").to_pydict()
    assert set(a) == set(b), sorted(set(a) ^ set(b))
    n = len(b["t"])
    if stopped_tail_s > 0.0:
        assert len(a["t"]) >= n, (len(a["t"]), n)
        n = int(np.searchsorted(np.asarray(b["t"], float), b["t"][-1] - stopped_tail_s, side="right"))
    else:
        assert len(a["t"]) == n, (len(a["t"]), n)
    assert n > min_rows, (n, min_rows)
    for col in a:
        np.testing.assert_allclose(np.asarray(b[col], float)[:n], np.asarray(a[col], float)[:n], rtol=0, atol=1e-9,
                                   err_msg=col)


def _observer_result(path: Path) -> dict:
    return json.loads(path.read_text())


def _run_with_observers(tmp_path, join_after: str, extra: tuple[str, ...] = (), delay_s: float = 0.0):
    """`up --sim` with two stock observers: one started before the router listens, one after
    `join_after` appears in up's output. Returns (exit status, pids, out folder, port)."""
    port = zs.free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    early = _observer(endpoint, tmp_path / "early.json")  # before the router even listens
    late = None
    proc, port, out = _start(tmp_path, *extra, port=port)
    pids: list[int] = []
    try:
        assert _wait_for(tmp_path, proc, join_after, 600), _text(tmp_path)
        time.sleep(delay_s)
        late = _observer(endpoint, tmp_path / "late.json")
        rc = proc.wait(timeout=900)
        pids = _pids(tmp_path)
    finally:
        stop_all(proc, pids or _pids(tmp_path))
        terminate(early)
        if late is not None:
            terminate(late)
    return rc, pids, out, port


@pytest.mark.slow
def test_up_sim_writes_the_same_log_as_driftgate_sim_and_observers_see_everything(tmp_path, lockstep_ref):
    """The process replay (issue 8): on the simulated clock `up --sim` and `driftgate sim` produce the
    same log.parquet, every column within 1e-9, and the same metrics, for the whole figure-eight.
    Meanwhile a client of the router with Zenoh's default configuration, joined before the services
    started, and another joined mid-drift, receive every message. The run ends without a safe stop
    and everything it started is gone afterwards."""
    ref = lockstep_ref
    rc, pids, out, port = _run_with_observers(tmp_path, "controller mode DRIFT")
    text = _text(tmp_path)
    assert rc == 0, text
    assert "SAFE_STOP" not in text and "grace" not in (out / "simulator.log").read_text(), text
    assert len(pids) == 5, text  # router + 4 services
    assert_same_log(ref, out)
    ma, mb = json.loads((ref / "metrics.json").read_text()), json.loads((out / "metrics.json").read_text())
    assert set(METRIC_KEYS) <= set(mb)
    for k in METRIC_KEYS:
        if k != "wall_time_s":
            assert ma[k] == pytest.approx(mb[k], abs=1e-9), k
    assert mb["completed"] and not mb["spun_out"]
    _assert_saw_everything(_observer_result(tmp_path / "early.json"), True, "joined before the services")
    _assert_saw_everything(_observer_result(tmp_path / "late.json"), False, "joined mid-drift")
    # nothing left behind: every process gone, the router's port no longer listening
    deadline = time.monotonic() + 20
    while any(alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not [p for p in pids if alive(p)]
    assert _port_free(port)


def test_up_sim_sigterm_stops_everything(tmp_path):
    proc, port, _ = _start(tmp_path, "--duration", "120")
    pids: list[int] = []
    try:
        assert _wait_for(tmp_path, proc, "driving the scenario", 300), _text(tmp_path)
        pids = _pids(tmp_path)
        assert len(pids) == 5  # router + 4 services
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=60)
        assert rc == 143
        deadline = time.monotonic() + 20
        while any(alive(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not [p for p in pids if alive(p)]
        assert _port_free(port)
    finally:
        stop_all(proc, pids or _pids(tmp_path))


@pytest.mark.slow
def test_kill_9_of_the_controller_mid_drift_ends_in_a_safe_stop_on_simulated_time(tmp_path):
    """`kill -9` of the controller mid-drift: the gateway's watchdog sends SAFE_STOP frames within
    30 ms of simulated time after the last command, never an ACTIVE frame again; the plant and the
    other services keep running until the car is at rest; `up` exits non-zero naming the
    controller and writes the metrics and the reason."""
    from driftgate.bus import messages as m
    from driftgate.gateway.codec import Codec

    codec = Codec()
    mode_id = codec.frame_id("DRIFT_MODE_CMD")
    port = zs.free_tcp_port()
    frames: list[tuple[int, int]] = []  # (t_ns, Mode) of every DRIFT_MODE_CMD
    cmds: list[int] = []  # t_ns of every control/command

    def on_frame(sample) -> None:
        f = m.decode(sample.payload.to_bytes(), m.CanFrame)
        if f.arbitration_id == mode_id:
            frames.append((f.t_ns, int(codec.decode_frame(f.arbitration_id, f.data)[1]["Mode"])))

    def on_cmd(sample) -> None:
        cmds.append(m.decode(sample.payload.to_bytes(), m.ControlCommand).t_ns)

    proc, port, out = _start(tmp_path, port=port)
    pids: list[int] = []
    session = None
    try:
        session = _stock_client(port)
        session.declare_subscriber("drift/amg/can/vehicle", on_frame)
        session.declare_subscriber("drift/amg/control/command", on_cmd)
        assert _wait_for(tmp_path, proc, "controller mode DRIFT\n", 600), _text(tmp_path)
        time.sleep(1.0)  # well into the drift
        pid = int(re.search(r"started controller pid (\d+)", _text(tmp_path)).group(1))
        import os

        os.kill(pid, signal.SIGKILL)
        rc = proc.wait(timeout=600)
        pids = _pids(tmp_path)
        time.sleep(0.5)
    finally:
        stop_all(proc, pids or _pids(tmp_path))
        if session is not None:
            session.close()
    text = _text(tmp_path)
    assert rc != 0 and "controller" in text.split("service died:")[-1], text
    run = json.loads((out / "run.json").read_text())
    assert "controller" in run["dead_services"] and "at rest" in run["reason"], run
    log = pq.read_table(out / "log.parquet").to_pydict()
    assert abs(log["V"][-1]) < 0.1 and max(log["V"]) > 10.0  # it was drifting, it is at rest
    assert log["ecu_mode"][-1] == m.MODE_SAFE_STOP
    # the controller's last command: the last one this observer saw, or a later one that reached
    # the gateway only (the kill can fall between the controller's writes to its links): in ACTIVE
    # the gateway sends frames only on a command, stamped with its receive time
    active = [t for t, mode in frames if mode == m.MODE_ACTIVE]
    last_cmd = max(max(cmds), max(active))
    stops = [t for t, mode in frames if mode == m.MODE_SAFE_STOP]
    assert stops, frames[-5:]
    assert 0 < min(stops) - last_cmd <= 30_000_000, (min(stops) - last_cmd) * 1e-6
    assert not [t for t in active if t > min(stops)]
    trip = re.search(r"SAFE_STOP \(watchdog_timeout\) on \w+ at t=([0-9.]+) s: last good command received "
                     r"([0-9.]+) ms before", (out / "gateway.log").read_text())
    assert trip is not None
    # the log line states the true age, on the simulated clock
    assert float(trip.group(2)) == pytest.approx((min(stops) - last_cmd) * 1e-6, abs=0.05)


def test_an_operator_estop_from_outside_mid_drift_is_a_latched_safe_stop(tmp_path):
    """`driftgate operator estop`, a separate process joining the router with Zenoh's default
    configuration, mid-drift: the gateway goes to SAFE_STOP (operator_estop) and stays there
    although the supervisor keeps holding its key on ACTIVE; the car is braked to rest; the tool
    saw the state it asked for. On the simulated clock: the outside key never stalls its time."""
    from driftgate.bus import messages as m
    from driftgate.gateway.codec import Codec

    codec = Codec()
    mode_id = codec.frame_id("DRIFT_MODE_CMD")
    modes: list[tuple[int, int]] = []

    def on_frame(sample) -> None:
        f = m.decode(sample.payload.to_bytes(), m.CanFrame)
        if f.arbitration_id == mode_id:
            modes.append((f.t_ns, int(codec.decode_frame(f.arbitration_id, f.data)[1]["Mode"])))

    proc, port, out = _start(tmp_path)
    session = tool = None
    try:
        session = _stock_client(port)
        session.declare_subscriber("drift/amg/can/vehicle", on_frame)
        assert _wait_for(tmp_path, proc, "controller mode DRIFT\n", 600), _text(tmp_path)
        tool = subprocess.run([sys.executable, "-m", "driftgate", "operator", "estop", "--endpoint",
                               f"tcp/127.0.0.1:{port}", "--name", "trackside"],
                              capture_output=True, text=True, timeout=120)
        rc = proc.wait(timeout=600)
    finally:
        stop_all(proc, _pids(tmp_path))
        if session is not None:
            session.close()
    assert tool.returncode == 0, tool.stdout + tool.stderr
    assert "gateway SAFE_STOP (operator_estop)" in tool.stdout, tool.stdout
    assert rc == 0, _text(tmp_path)
    run = json.loads((out / "run.json").read_text())
    assert "operator_estop" in run["reason"] and "at rest" in run["reason"], run
    stops = [t for t, mode in modes if mode == m.MODE_SAFE_STOP]
    assert stops and any(mode == m.MODE_ACTIVE for t, mode in modes if t < min(stops))
    assert all(mode == m.MODE_SAFE_STOP for t, mode in modes if t >= min(stops))  # latched to the end
    log = pq.read_table(out / "log.parquet").to_pydict()
    assert abs(log["V"][-1]) < 0.1 and max(log["V"]) > 10.0


def test_the_safety_driver_braking_mid_drift_takes_the_car_back_over_the_real_processes(tmp_path):
    """The ECU emulation (in the simulator process) reports the brake pedal mid-drift: the gateway
    process sends drift mode OFF with zero torque and brake in the same ECU cycle, never ACTIVE
    again although the operator's key stays held, and the car comes to rest under the driver."""
    from driftgate.bus import messages as m
    from driftgate.gateway.codec import Codec

    codec = Codec()
    ids = {codec.frame_id(n): n for n in ("DRIFT_MODE_CMD", "DRIFT_TORQUE_CMD", "DRIFT_BRAKE_CMD", "BRAKE_FB")}
    frames: list[tuple[int, str, dict]] = []  # (t_ns, frame, values), every frame of interest on the bus

    def on_frame(sample) -> None:
        f = m.decode(sample.payload.to_bytes(), m.CanFrame)
        if f.arbitration_id in ids:
            frames.append((f.t_ns, ids[f.arbitration_id], codec.decode_frame(f.arbitration_id, f.data)[1]))

    at_s = 20.0
    proc, port, out = _start(tmp_path, "--set", "sim.driver_event=brake", "--set", f"sim.driver_event_at_s={at_s}")
    session = None
    try:
        session = _stock_client(port)
        session.declare_subscriber("drift/amg/can/vehicle", on_frame)
        rc = proc.wait(timeout=600)
    finally:
        stop_all(proc, _pids(tmp_path))
        if session is not None:
            session.close()
    text = _text(tmp_path)
    assert rc == 0, text
    run = json.loads((out / "run.json").read_text())
    assert "driver_braking" in run["reason"] and "at rest" in run["reason"], run
    assert "released to the driver (driver_braking)" in (out / "gateway.log").read_text()
    at_ns = int(at_s * 1e9)
    pedal = min(t for t, n, v in frames if n == "BRAKE_FB" and v["DriverBraking"] == 1)
    assert at_ns <= pedal <= at_ns + 10_000_000  # the first feedback cycle after the driver's foot
    modes = [(t, v["Mode"]) for t, n, v in frames if n == "DRIFT_MODE_CMD"]
    assert any(mode == m.MODE_ACTIVE and t < pedal for t, mode in modes)
    released = min(t for t, mode in modes if t >= pedal)
    assert released == pedal  # handed back in the cycle that reported it, on the simulated clock
    assert all(mode == m.MODE_OFF for t, mode in modes if t >= pedal)
    assert all(v["EngineTorqueCmd"] == 0.0 for t, n, v in frames if n == "DRIFT_TORQUE_CMD" and t >= pedal)
    assert all(v["BrakeTorqueCmd"] == 0.0 for t, n, v in frames if n == "DRIFT_BRAKE_CMD" and t >= pedal)
    log = pq.read_table(out / "log.parquet").to_pydict()
    assert abs(log["V"][-1]) < 0.1 and max(log["V"]) > 10.0


@pytest.mark.slow
def test_observers_see_everything_on_the_wall_clock(tmp_path):
    """The same observers in real time: joined before the services, and mid-run (once every service
    publishes, before the arming: a watchdog trip on this machine's wall clock, which ends the run
    once the car is at rest, then still leaves the late observer seconds of traffic)."""
    rc, _pids_, _out, _port = _run_with_observers(tmp_path, "all services up",
                                                  ("--clock", "wall", "--duration", "16"), delay_s=1.0)
    assert rc == 0, _text(tmp_path)
    _assert_saw_everything(_observer_result(tmp_path / "early.json"), True, "joined before the services")
    _assert_saw_everything(_observer_result(tmp_path / "late.json"), False, "joined mid-run")


def test_wall_clock_smoke_run_completes_or_its_safe_stop_is_handled(tmp_path):
    """The one wall-clock run of the suite, beside a machine-stall probe, right either way: it runs
    to its end without a safe stop, or every watchdog trip is a true one (the gateway's log states
    that the last good command was at least 30 ms old) and the system handled it: SAFE_STOP to the
    end, never ACTIVE again, the car braked to rest. Whether a measured machine stall explains a
    trip is printed (`bench latency` reports it over runs): on this 2-vCPU VM most do not (README,
    Real time), so it is a measurement, not a pass condition."""
    from driftgate.bus import messages as m
    from driftgate.simulator.stallprobe import StallProbes, coincides

    probes = StallProbes(tmp_path / "probe").start()
    # 30 s of the plant's time from its start: the start-up and the arming come out of it (12 s
    # ran out before ACTIVE once in CI, on a host that ran the suite in 21 min instead of 13)
    proc, port, out = _start(tmp_path, "--clock", "wall", "--duration", "30")
    pids: list[int] = []
    try:
        rc = proc.wait(timeout=400)
        pids = _pids(tmp_path)
    finally:
        stop_all(proc, pids or _pids(tmp_path))
        probes.stop()
    text = _text(tmp_path)
    assert rc == 0, text
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(METRIC_KEYS) <= set(metrics)
    assert "gateway ACTIVE" in text and not metrics["spun_out"], text
    trips = re.findall(r"SAFE_STOP \(watchdog_(\w+)\) on \w+ at t=([0-9.]+) s: last good command received "
                       r"([0-9.]+) ms before", (out / "gateway.log").read_text())
    if not trips:
        return
    assert len(trips) == 1, trips  # latched: one trip, then SAFE_STOP to the end
    reason, t, age = trips[0]
    assert reason != "timeout" or float(age) >= 30.0, trips  # never a spurious trip
    log = pq.read_table(out / "log.parquet").to_pydict()
    gm = np.asarray(log["gateway_mode"])
    first = int(np.argmax(gm == m.MODE_SAFE_STOP))
    assert gm[first] == m.MODE_SAFE_STOP and np.all(gm[first:] == m.MODE_SAFE_STOP)
    run = json.loads((out / "run.json").read_text())
    if "at rest" in run["reason"]:  # else the 30 s ended first, the car still braking
        assert "SAFE_STOP" in run["reason"] and abs(log["V"][-1]) < 0.1, (run, log["V"][-5:])
    elif log["t"][-1] - log["t"][first] > 0.5:  # braking (its dead time and ramp) for a while
        assert log["V"][-1] < log["V"][first], (run, log["V"][first], log["V"][-1])
    print(f"watchdog trip at t={t} s (last command {age} ms old): on a measured machine stall: "
          f"{coincides(int(float(t) * 1e9), probes.stalls())}")


@pytest.mark.slow
def test_up_sim_secure_refuses_the_trackside_and_strangers_and_drives_as_lockstep(tmp_path, lockstep_ref):
    """`up --sim --secure` (issue 10, access control): for the whole figure-eight an outside
    session with the trackside's valid credentials publishes, at 100 Hz each, the controller's key
    (0.5 rad, 900 Nm, sequence numbers ahead of the controller's), an e-stop on the operator's key
    and a forged INS state, and sessions without credentials (or with a guessed password) try to
    join. The router refuses them all: the run writes the same log.parquet and metrics as `driftgate
    sim` (so neither the gateway nor the controller ever saw one of those messages: one e-stop
    latches SAFE_STOP, one command moves the steering), while a read-only trackside observer
    still receives every message."""
    import threading

    import zenoh

    from driftgate.bus import acl
    from driftgate.bus import messages as m

    ref = lockstep_ref
    proc, port, out = _start(tmp_path, "--secure")
    endpoint = f"tcp/127.0.0.1:{port}"
    pids: list[int] = []
    observer = None
    stop = threading.Event()
    counts = {"puts": 0, "refused": 0, "joined": 0, "tries": 0}

    def attack() -> None:
        sec = acl.Secrets(out / "secrets")
        s = zs.join_router([endpoint], auth=acl.auth_section(sec, "trackside", None))
        try:
            seq = 10_000
            while not stop.is_set():
                seq += 1
                s.put("drift/amg/control/command", m.encode(m.ControlCommand(
                    t_ns=0, seq=seq, steer_angle_rad=0.5, engine_torque_nm=900.0, mode=2)))
                s.put("drift/amg/operator/arm", m.encode(m.OperatorArm(t_ns=0, request=3, operator="x", seq=seq)))
                s.put("drift/amg/ins/state", m.encode(m.InsState(t_ns=0, seq=seq, x_m=5000.0)))
                counts["puts"] += 3
                if seq % 100 == 0:  # strangers: no credentials, a guessed password
                    for kw in ({}, {"auth": {"usrpwd": {"user": "operator", "password": "letmein"}}}):
                        counts["tries"] += 1
                        try:
                            zs.open_session("client", connect=[endpoint], connect_timeout_ms=300, **kw).close()
                            counts["joined"] += 1
                        except zenoh.ZError:
                            counts["refused"] += 1
                time.sleep(0.01)
        finally:
            s.close()

    attacker = threading.Thread(target=attack, daemon=True)
    try:
        assert _wait_for(tmp_path, proc, "authentication and access control on", 300), _text(tmp_path)
        observer = subprocess.Popen([sys.executable, str(HERE / "observer_client.py"), endpoint,
                                     str(tmp_path / "trackside.json"), str(out / "secrets" / "trackside.key")],
                                    stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        attacker.start()
        rc = proc.wait(timeout=900)
        pids = _pids(tmp_path)
    finally:
        stop.set()
        attacker.join(timeout=30)
        stop_all(proc, pids or _pids(tmp_path))
        if observer is not None:
            terminate(observer)
    text = _text(tmp_path)
    assert rc == 0, text
    assert "SAFE_STOP" not in text, text
    # the attack went on through the drive (~100 Hz of each forged key; how many depends on how long
    # the drive took on the wall clock), and every stranger was refused
    assert counts["puts"] > 1000 and counts["tries"] >= 4, counts
    assert counts["refused"] == counts["tries"] and counts["joined"] == 0, counts
    assert_same_log(ref, out)
    _assert_saw_everything(_observer_result(tmp_path / "trackside.json"), False, "trackside (authenticated)")


@pytest.mark.slow
def test_the_ins_going_silent_mid_drift_aborts_the_controller_within_50_ms_over_the_processes(tmp_path):
    """The INS stops sending mid-drift (`sim.ins_dropout_at_s`: no more NCOM datagrams): over the
    real processes on the simulated clock, the controller commands ABORT at most 50 ms after the
    last valid ins/state, the gateway is in SAFE_STOP, never ACTIVE again, the car comes to rest, and
    the log is `driftgate sim`'s with the same fault."""
    from driftgate.bus import messages as m
    from driftgate.gateway.codec import Codec

    codec = Codec()
    mode_id = codec.frame_id("DRIFT_MODE_CMD")
    frames: list[tuple[int, int]] = []
    states: dict[int, tuple[int, bool]] = {}  # seq -> (t_ns, valid)
    aborts: list[tuple[int, int]] = []  # (t_ns, source_seq) of the ABORT commands

    def on_frame(sample) -> None:
        f = m.decode(sample.payload.to_bytes(), m.CanFrame)
        if f.arbitration_id == mode_id:
            frames.append((f.t_ns, int(codec.decode_frame(f.arbitration_id, f.data)[1]["Mode"])))

    def on_ins(sample) -> None:
        s = m.decode(sample.payload.to_bytes(), m.InsState)
        states[s.seq] = (s.t_ns, s.valid)

    def on_cmd(sample) -> None:
        c = m.decode(sample.payload.to_bytes(), m.ControlCommand)
        if c.mode == m.ControllerMode.ABORT:
            aborts.append((c.t_ns, c.source_seq))

    proc, port, out = _start(tmp_path, "--set", "sim.ins_dropout_at_s=20")
    session = None
    try:
        session = _stock_client(port)
        session.declare_subscriber("drift/amg/can/vehicle", on_frame)
        session.declare_subscriber("drift/amg/ins/state", on_ins)
        session.declare_subscriber("drift/amg/control/command", on_cmd)
        rc = proc.wait(timeout=900)
        time.sleep(0.5)
    finally:
        stop_all(proc, _pids(tmp_path))
        if session is not None:
            session.close()
    assert rc == 0, _text(tmp_path)
    last_valid = max(t for t, ok in states.values() if ok)
    assert 19.9e9 < last_valid < 20.0e9
    assert aborts, _text(tmp_path)
    first_abort = min(t for t, _ in aborts)
    assert 0 < first_abort - last_valid <= 50_000_000, (first_abort - last_valid) * 1e-6
    stops = [t for t, mode in frames if mode == m.MODE_SAFE_STOP]
    assert stops and min(stops) - last_valid <= 50_000_000
    assert not [t for t, mode in frames if mode == m.MODE_ACTIVE and t > min(stops)]
    log = pq.read_table(out / "log.parquet").to_pydict()
    assert abs(log["V"][-1]) < 0.1 and log["ecu_mode"][-1] == m.MODE_SAFE_STOP
    # and the processes did what the lockstep runner does, through the fault to the stop: at the
    # instants without an NCOM packet the time master still lets the chain settle
    ref = tmp_path / "lockstep"
    r = subprocess.run([sys.executable, "-m", "driftgate", "sim", "--out", str(ref), "--set", "sim.ins_dropout_at_s=20"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert_same_log(ref, out, min_rows=2000)
