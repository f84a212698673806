"""Rerun bridge, trackside blueprint and `driftgate sim --rrd` (no viewer is ever started here).

Recordings are read back with the `rerun rrd print|stats|verify` CLI (rerun 0.41 has no
rerun.dataframe module).
"""

from __future__ import annotations

import math
import re
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

rr = pytest.importorskip("rerun")

from driftgate.bus.messages import ControlCommand, ControlDebug  # noqa: E402
from driftgate.bus.messages import ControllerMode as Mode  # noqa: E402
from driftgate.monitor import blueprint as bp  # noqa: E402
from driftgate.monitor.rerun_bridge import (  # noqa: E402
    RerunBridge,
    _car_drawing,
    _car_outline,
    _health_latency,
    _nan_split,
    _Segments,
    car_frame_transform,
    parse_grpc_addr,
)

RERUN = str(Path(sys.executable).with_name("rerun"))


def rerun_binary() -> str:
    """The Rerun executable itself, for a process the test must be able to stop by its id: the
    `rerun` on PATH is rerun_cli's Python wrapper, which runs the binary as its child, so a signal
    to the wrapper left the server running (found: nine `--serve-grpc` servers of earlier runs)."""
    import rerun_cli

    exe = Path(rerun_cli.__file__).with_name("rerun")
    return str(exe) if exe.exists() else RERUN


def _rrd(*args: str) -> str:
    res = subprocess.run([RERUN, "rrd", *args], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    return res.stdout


def _entities(path: Path) -> set[str]:
    """Entity paths of the recording (blueprint store excluded), from `rerun rrd stats`."""
    out = _rrd("stats", str(path))
    ents = set(re.findall(r"^(/[^\s:]+): \d+$", out, flags=re.M))
    return {e for e in ents if not e.startswith(("/view/", "/container/", "/viewport", "/__"))}


@pytest.fixture(scope="module")
def sim_rrd(tmp_path_factory) -> Path:
    """One short figure-eight run through the CLI (reaches the drift phase at ~9 s)."""
    cwd = tmp_path_factory.mktemp("sim")
    res = subprocess.run(
        [sys.executable, "-m", "driftgate", "sim", "--scenario", "figure8", "--set", "sim.max_time_s=12",
         "--out", "tmp/out", "--rrd", "tmp/run.rrd"],
        cwd=cwd, capture_output=True, text=True, timeout=120,
    )
    assert res.returncode == 0, res.stderr
    assert "wrote rrd" in res.stdout
    return cwd / "tmp" / "run.rrd"


def test_sim_rrd_written_and_valid(sim_rrd):
    assert sim_rrd.exists() and sim_rrd.stat().st_size > 10_000
    _rrd("verify", str(sim_rrd))
    assert (sim_rrd.parent / "out" / "metrics.json").exists()  # the usual outputs still written


def test_sim_rrd_entity_tree(sim_rrd):
    ents = _entities(sim_rrd)
    for path in ("world/track", "world/car", "world/car/frame", "world/trail", "world/prediction",
                 "world/prediction/car", "status/events", "tangent_space/boundary", "tangent_space/fold", "tangent_space/demand",
                 "tangent_space/projected", "status/mode"):
        assert f"/{path}" in ents, path
    for panel, (_title, series) in bp.PLOTS.items():
        if panel == "plots/speed":
            series = ("V", "V_ref")  # V_eq only in the drift modes
        for name in series:
            assert f"/{panel}/{name}" in ents, f"{panel}/{name}"
    # the required panels by name (DESIGN.md)
    for p in ("plots/sideslip", "plots/yaw_rate", "plots/speed", "plots/lateral_error", "plots/steering",
              "plots/torque"):
        assert any(e.startswith(f"/{p}/") for e in ents), p


def test_sim_rrd_time_and_blueprint(sim_rrd):
    out = _rrd("print", "-vv", str(sim_rrd))
    blocks = re.split(r"^Chunk\(", out, flags=re.M)[1:]
    data = [b for b in blocks if re.search(r" - /(world|tangent_space|plots|status)/", b.splitlines()[0])]
    assert len(data) > 20
    for b in data:  # the recording's own chunks (the blueprint store keeps its own log_time)
        assert "log_time" not in b and "log_tick" not in b, b.splitlines()[0]  # never the wall clock
    timelines = {name for b in data for name in re.findall(r"index_name: (\w+)", b)}
    assert timelines == {"sim_time"}
    assert "Blueprint" in _rrd("print", str(sim_rrd))  # the default blueprint travels in the file
    stats = _rrd("stats", str(sim_rrd))
    assert "/view/" in stats and "/container/" in stats


def _square_debug(mode: int = int(Mode.DRIFT), t_ns: int = 2_500_000_000) -> ControlDebug:
    return ControlDebug(
        t_ns=t_ns, seq=7, source_seq=6, mode=mode, ts_status=1,
        ts_boundary_rdot_radps2=[-1.0, 1.0, 1.0, -1.0],
        ts_boundary_phidot_radps=[-2.0, -2.0, 2.0, 2.0],
        ts_fold_rdot_radps2=[-0.5, 0.0, math.nan, 0.5, 0.75],
        ts_fold_phidot_radps=[0.0, 0.5, math.nan, 1.0, 1.5],
        ts_demand=[0.25, 1.5], ts_projected=[0.125, 1.25],
        pred_t_s=[2.5, 2.51, 2.52], pred_x_m=[0.0, 0.3, 0.6], pred_y_m=[1.0, 1.1, 1.3],
        pred_psi_rad=[0.1, 0.12, 0.14], pred_beta_rad=[-0.5, -0.51, -0.52],
        beta_ref_rad=-0.6, r_ref_radps=0.8, v_ref_mps=12.0, v_eq_mps=11.5, e_lat_m=0.3,
    )


def test_log_control_debug_hand_built(tmp_path):
    path = tmp_path / "debug.rrd"
    with RerunBridge("test-debug", save_path=path) as bridge:
        bridge.log_control_debug(_square_debug())
        # leaving the drift modes: no tangent space -> cleared, status changes
        bridge.log_control_debug(ControlDebug(t_ns=3_000_000_000, mode=int(Mode.RETURN)))
    ents = _entities(path)
    for p in ("/world/prediction", "/tangent_space/boundary", "/tangent_space/fold", "/tangent_space/demand",
              "/tangent_space/projected", "/status/mode", "/plots/sideslip/beta_ref", "/plots/yaw_rate/r_ref",
              "/plots/speed/V_ref", "/plots/speed/V_eq", "/plots/lateral_error/e_lat"):
        assert p in ents, p
    out = _rrd("print", "-vvv", str(path))
    assert "Clear" in out  # the tangent space was cleared on leaving the drift modes
    # the values travel unchanged (exact in float32): demand, projected, prediction, status lines
    # the tangent space drawn scaled (blueprint.TS_SCALE: 6 rad/s^2, 0.8 rad/s): phi_dot 1.5 -> 1.875,
    # 1.25 -> 1.5625 (exact in float32)
    assert bp.TS_SCALE == (6.0, 0.8)
    for token in ("1.875", "1.5625", "[0.6, 1.3]", "DRIFT", "YSPP", "RETURN"):
        assert token in out, token
    assert "PT2.5S" in out and "PT3S" in out  # t_ns -> sim_time (ISO 8601 durations)


def test_log_step_decimation(tmp_path):
    with RerunBridge("test-steps", decimation=5) as bridge:
        dues = []
        for k in range(12):
            dues.append(bridge.due)
            bridge.log_step(0.01 * k, {"x": k * 0.1, "y": 0.0, "psi": 0.0, "beta": 0.0, "V": 10.0, "beta_ref": 0.0},
                            ControlCommand(t_ns=k * 10_000_000, mode=int(Mode.LAUNCH)),
                            _square_debug(t_ns=k * 10_000_000) if bridge.due else None)
        assert dues == [k % 5 == 0 for k in range(12)]
        assert len(bridge._trail) == 3  # car and trail on steps 0, 5, 10 only
        assert bridge.memory is not None  # no sink: in-memory recording


def test_grpc_addr_loopback_only():
    assert parse_grpc_addr("127.0.0.1:9877") == ("server", ("127.0.0.1", 9877))
    assert parse_grpc_addr("localhost:9000") == ("server", ("127.0.0.1", 9000))
    assert parse_grpc_addr("9001") == ("server", ("127.0.0.1", 9001))
    assert parse_grpc_addr("[::1]:9002") == ("server", ("::1", 9002))
    assert parse_grpc_addr("rerun+http://127.0.0.1:9876/proxy")[0] == "client"
    for bad in ("0.0.0.0:9876", "192.168.1.5:9876", "example.com:9876", ":99999", "host"):
        with pytest.raises(ValueError):
            parse_grpc_addr(bad)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_grpc_server_listens_on_loopback_only():
    port = _free_port()
    bridge = RerunBridge("test-grpc", grpc_addr=f"127.0.0.1:{port}")
    try:
        bridge.log_control_debug(_square_debug())
        listening = set()
        for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
            local, _remote, state = line.split()[1:4]
            ip_hex, port_hex = local.split(":")
            if state == "0A" and int(port_hex, 16) == port:  # LISTEN
                listening.add(ip_hex)
        assert listening == {"0100007F"}, listening  # 127.0.0.1, not 0.0.0.0
        assert "127.0.0.1" in (bridge.grpc_uri or "")
    finally:
        bridge.close()


def test_car_outline_and_nan_split():
    o = _car_outline(10.0, 5.0, math.pi / 2, 5.0, 2.0)  # heading north: the nose is the max-y point
    nose = o[np.argmax(o[:, 1])]
    assert nose == pytest.approx([10.0, 7.5])
    assert np.allclose(o[0], o[-1])  # closed
    pts = np.array([[0, 0], [1, 1], [np.nan, np.nan], [2, 2], [np.nan, 0], [3, 3], [4, 4], [5, 5]], float)
    strips = _nan_split(pts)
    assert [len(s) for s in strips] == [2, 3]


def test_runner_observer_is_optional_and_sees_every_wire_message():
    """`driftgate sim`'s observer sees the chain's wire messages as a monitor on the bus would:
    one ins/state, control/command and sim/truth per period, a vehicle/feedback per ECU cycle,
    the gateway's status at 10 Hz; observing changes nothing."""
    from collections import Counter

    from driftgate.simulator.runner import run
    from driftgate.simulator.scenario import apply_overrides, load_scenario

    sc = apply_overrides(load_scenario("figure8"), ["sim.max_time_s=2"])
    seen: list[tuple[str, object]] = []
    res_obs = run(sc, observer=lambda name, msg: seen.append((name, msg)))
    res = run(sc)
    n = len(res.log["t"])
    counts = Counter(name for name, _ in seen)
    assert counts["sim/truth"] == n and counts["ins/state"] == n and counts["control/command"] == n
    # the run ends on the truth of its last period, before that period's feedback cycle
    assert counts["vehicle/feedback"] == n - 1 and counts["gateway/status"] == len(range(0, n, 10))
    truth = [msg for name, msg in seen if name == "sim/truth"]
    assert np.allclose([tr.t_ns * 1e-9 for tr in truth], res.log["t"])
    assert np.array_equal([tr.controller_mode for tr in truth], res.log["mode"])
    cmds = [msg for name, msg in seen if name == "control/command"]
    assert [c.seq for c in cmds] == list(range(1, n + 1))
    for key in res.log:
        assert np.array_equal(res.log[key], res_obs.log[key]), key


def test_live_path_ins_state_and_command(tmp_path):
    from driftgate.bus.messages import InsState

    path = tmp_path / "live.rrd"
    with RerunBridge("test-live", save_path=path, decimation=2) as bridge:
        for k in range(4):
            t_ns = 1_000_000_000 + k * 10_000_000
            bridge.log_ins_state(InsState(t_ns=t_ns, x_m=k * 0.1, y_m=2.0, psi_rad=0.3, beta_rad=-0.4,
                                          yaw_rate_radps=0.9, speed_mps=11.0, seq=k))
            bridge.log_command(ControlCommand(t_ns=t_ns, seq=k, steer_angle_rad=-0.1, engine_torque_nm=300.0,
                                              brake_torque_nm=50.0, mode=int(Mode.DRIFT)))
        bridge.log_control_debug(_square_debug(t_ns=1_030_000_000))
    ents = _entities(path)
    for p in ("/world/car", "/world/car/velocity", "/world/trail", "/plots/sideslip/beta", "/plots/yaw_rate/r",
              "/plots/speed/V", "/plots/steering/delta_cmd", "/plots/torque/tau_cmd", "/plots/brake/brake_cmd",
              "/status/mode", "/tangent_space/boundary"):
        assert p in ents, p
    out = _rrd("print", "-vvv", str(path))
    assert "[300.0]" in out and "[-0.4]" in out


def test_text_panels_are_live_but_throttled(tmp_path):
    """The gateway and health panels: redrawn at every change of state at once, otherwise at most
    every 0.5 s of message time (10 Hz statuses whose counters move: 2 redraws a second), time since
    the first message with rebase_time (the live monitor: messages carry the machine's clock)."""
    from driftgate.bus import messages as m
    from driftgate.monitor.rerun_bridge import RerunBridge

    calls = []
    with RerunBridge("test-throttle", rebase_time=True) as bridge:
        orig = bridge._log
        bridge._log = lambda path, ent: (calls.append((path, bridge._t_s)), orig(path, ent))
        t0 = 900 * 1_000_000_000  # 15 min of uptime
        for k in range(20):  # 2 s of ACTIVE at 10 Hz, counters moving
            bridge.log_gateway_status(m.GatewayStatus(t_ns=t0 + k * 100_000_000, state=m.MODE_ACTIVE, commands_rx=k))
        bridge.log_gateway_status(m.GatewayStatus(t_ns=t0 + 2_010_000_000, state=m.MODE_SAFE_STOP))
        for svc in ("gateway", "controller"):
            bridge.log_health(m.Heartbeat(t_ns=t0 + 2_020_000_000, service=svc, seq=1))
    gw = [t for p, t in calls if p == bp.STATUS_GATEWAY]
    assert gw == pytest.approx([0.0, 0.5, 1.0, 1.5, 2.01])  # 2 Hz, and the safe stop at once
    assert [p for p, _t in calls].count(bp.STATUS_HEALTH) == 1  # the second heartbeat within 0.5 s


def test_sim_rrd_segment_timeline(sim_rrd):
    """The events panel names each path segment as the controller enters it (from control/debug's
    s), in order, once each: the 12 s run drives the approach and enters the drift."""
    out = _rrd("print", "-vvv", str(sim_rrd))
    seen = re.findall(r"segment (\d+)/(\d+) (\w+)(?: \(drift\))? at s = ", out)  # the events, not the panel
    assert seen[:2] == [("1", "12", "approach"), ("2", "12", "entry")], seen
    assert len(seen) == len(set(seen))  # no segment logged twice (the boundary hysteresis)


def test_car_drawing_wheels_follow_the_steering():
    """Body + 4 wheels; the front wheels turn by delta (left positive, ISO), the rear ones do not."""
    from driftgate.monitor.rerun_bridge import WHEEL_SIZE_M, WHEEL_X_M

    strips = _car_drawing(0.0, 0.0, 0.0, 0.3)
    assert len(strips) == 5 and all(np.allclose(s[0], s[-1]) for s in strips)
    front, rear = strips[1], strips[3]
    assert front[:-1].mean(axis=0)[0] == pytest.approx(WHEEL_X_M[0])
    assert rear[:-1].mean(axis=0)[0] == pytest.approx(WHEEL_X_M[1])  # (the closing corner counted once)
    # a wheel's long edge (corners 0 -> 1) points along the car for the rear, turned by +0.3 for the front
    d = front[1] - front[0]
    assert math.atan2(d[1], d[0]) == pytest.approx(0.3)
    d = rear[1] - rear[0]
    assert math.atan2(d[1], d[0]) == pytest.approx(0.0) and np.hypot(*d) == pytest.approx(WHEEL_SIZE_M[0])
    # the whole drawing turns with the heading: at psi = pi/2 a front wheel's long edge points at pi/2 + delta
    f2 = _car_drawing(5.0, -2.0, math.pi / 2, 0.3)[1]
    d = f2[1] - f2[0]
    assert math.atan2(d[1], d[0]) == pytest.approx(math.pi / 2 + 0.3)
    assert f2[:-1].mean(axis=0) == pytest.approx([5.0 - 0.83, -2.0 + WHEEL_X_M[0]])  # right front: -y of the car


def test_car_frame_puts_the_heading_up_without_mirroring():
    """The car view's frame: its origin is the CG; screen up (frame -v) is the heading, screen left
    (frame -u) the car's left; the map from the frame to the (y-up) track frame is a rotation after a
    reflection (det -1), which with Rerun's y-down screen shows the world unmirrored."""
    psi = 0.7
    tf = car_frame_transform(3.0, 4.0, psi)
    m = np.asarray(tf.mat3x3.as_arrow_array().to_pylist()[0], float).reshape(3, 3).T  # column-major
    t = np.asarray(tf.translation.as_arrow_array().to_pylist()[0], float)
    assert t == pytest.approx([3.0, 4.0, 0.0])
    heading = np.array([math.cos(psi), math.sin(psi), 0.0])
    left = np.array([-math.sin(psi), math.cos(psi), 0.0])
    assert m @ np.array([0.0, -1.0, 0.0]) == pytest.approx(heading)  # screen up
    assert m @ np.array([-1.0, 0.0, 0.0]) == pytest.approx(left)  # screen left
    assert np.linalg.det(m[:2, :2]) == pytest.approx(-1.0)


def test_segments_lookup_and_hysteresis():
    s = np.arange(0.0, 30.0, 1.0)
    names = np.array(["approach"] * 10 + ["entry"] * 10 + ["circle_ccw"] * 10)
    seg = _Segments(s, names, np.array([False] * 10 + [True] * 20))
    assert len(seg) == 3 and list(seg.start) == [0.0, 10.0, 20.0]
    assert seg.update(0.0) == 0 and seg.update(5.0) is None
    assert seg.update(10.2) is None  # 0.2 m past the boundary: within the hysteresis, still approach
    assert seg.update(10.6) == 1 and seg.label(1) == "segment 2/3 entry (drift)"
    assert seg.update(9.8) is None  # jitter back across the boundary: no new event
    assert seg.update(9.4) == 0  # really back
    assert seg.update(35.0) == 2  # beyond the end: the last segment
    assert seg.label(0) == "segment 1/3 approach"


def test_health_table_latency_from_the_note():
    assert _health_latency("steps=5 lat_ms p50/p99/max=0.421/0.670/0.733 (n=1000)") == "0.42 / 0.67"
    assert _health_latency("t=1.0s ecu=ACTIVE") == "-" and _health_latency("") == "-"


def test_health_panel_rows_and_monitor_counts():
    from driftgate.bus import messages as m

    docs = []
    with RerunBridge("test-health") as bridge:
        orig = bridge._log
        bridge._log = lambda path, ent: (docs.append((path, ent)), orig(path, ent))
        bridge.set_monitor_counts(1234, 5)
        bridge.log_health(m.Heartbeat(t_ns=1_000_000_000, service="controller", seq=1, deadline_misses=3,
                                      note="lat_ms p50/p99/max=0.400/0.900/1.000 (n=10)"))
        bridge.log_health(m.Heartbeat(t_ns=1_600_000_000, service="gateway", seq=1, status=m.HEALTH_DEGRADED))
        bridge.log_health(m.Heartbeat(t_ns=2_200_000_000, service="estimator", seq=1))
    texts = [ent.text.as_arrow_array().to_pylist()[0] for path, ent in docs if path == bp.STATUS_HEALTH]
    assert len(texts) == 3
    assert "| controller | OK | 0.40 / 0.90 | 3 | 0 |" in texts[0]
    assert "| gateway | **DEGRADED** | - | 0 | 0 |" in texts[1]
    assert "monitor: drawn 1234, dropped 5" in texts[0]
    assert "- controller: `lat_ms p50/p99/max=0.400/0.900/1.000 (n=10)`" in texts[0]
    assert "| controller | **STALE** (1.2 s) |" in texts[2]  # silent 1.2 s against the newest heartbeat


def test_the_tangent_space_note_covers_no_tick_label():
    """Outside the drift modes the tangent space shows a one-line note centred on its phi_dot axis:
    it lies between the r_dot axis's tick labels (just below the axis) and the first phi_dot tick
    label (0.4 rad/s), a label's height (~0.1 scaled) clear of both."""
    from driftgate.monitor.rerun_bridge import NOTE_Y, TICK_LABEL_Y

    first_phi_tick_y = 0.4 / bp.TS_SCALE[1]
    assert NOTE_Y - TICK_LABEL_Y >= 0.2 and first_phi_tick_y - NOTE_Y >= 0.2


def test_blueprint_status_tab():
    assert isinstance(bp.default_blueprint(status_tab="health"), rr.blueprint.Blueprint)
    with pytest.raises(ValueError):
        bp.default_blueprint(status_tab="plots")
