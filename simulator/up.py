"""`driftgate up --sim`: the whole system as real processes on this machine, over Zenoh.

The supervisor (this process) starts the Zenoh router as its own process (bus/router.py: mode
"router", listening on the one 127.0.0.1 endpoint, no Python callbacks, so routing never waits for
a GIL; the supervisor and any outside tool connect to it as clients), writes one config per
service into OUT/ — the services are Zenoh peers linked to each other directly and to the router
(`mesh_sections`), and, unless --no-realtime, the estimator -> controller -> gateway path runs
SCHED_FIFO on a CPU of its own (`realtime_sections`) — and starts

    gateway, estimator, controller, simulator      (`python -m driftgate <svc> --config OUT/<svc>.toml`)

each its own OS process (stdout/stderr in OUT/<svc>.log). Once every service's heartbeat is seen
it arms the gateway (operator/arm ARM, then ACTIVATE once ARMED, then holds ACTIVATE at 10 Hz —
the operator key is a held key), records `sim/truth` from the first sample the emulated ECU
applies ACTIVE, matches it against the reference with its own PathMatcher (as the lockstep runner
does), and stops after `--duration` seconds of activation, when the scenario completes (path done
and at rest for 1 s) or on a spin-out. It writes OUT/metrics.json (same keys as `driftgate sim`,
from simulator/metrics.compute_metrics) and OUT/log.parquet (the truth log), then terminates the
children (SIGTERM, wait, SIGKILL stragglers) — also on Ctrl-C and SIGTERM; children additionally
die with the supervisor (PR_SET_PDEATHSIG), so no orphan is left even if it is killed.

External Zenoh clients (a trackside laptop, a test) join through the printed endpoint, e.g.
`zenoh.open(make_config("client", connect="tcp/127.0.0.1:PORT"))`, and subscribe `drift/amg/**`.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np

from driftgate.bus import keys
from driftgate.bus import messages as m
from driftgate.bus import session as zs
from driftgate.bus.service import ENV_PARENT_PID, RealtimeSection, ZenohSection, write_config

SERVICES = ("gateway", "estimator", "controller", "simulator")
SETTLE_S = 1.5  # commands without a gap over SETTLE_MAX_GAP_S for this long before arming
SETTLE_MAX_GAP_S = 0.02
EXIT_USAGE = 2


def free_udp_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def mesh_sections(router: str, peer_endpoints: dict[str, str]) -> dict[str, ZenohSection]:
    """The services' Zenoh sections: peers in a full mesh, each also connected to the router.

    Every service listens on its own endpoint and connects to the router and to each service
    before it in `peer_endpoints` (one link per pair; a peer not up yet is retried). So the
    latency path (estimator -> controller -> gateway -> the emulated ECU) is one direct hop per
    stage, not two through the router process; the router serves clients (the supervisor, the
    monitor, a trackside laptop) and is the only endpoint they need. Zenoh's routers do not
    forward between peers here (no gossip), hence every pair of services has its link."""
    names = list(peer_endpoints)
    return {name: ZenohSection(mode="peer", listen=[peer_endpoints[name]],
                               connect=[router] + [peer_endpoints[n] for n in names[:i]])
            for i, name in enumerate(names)}


# SCHED_FIFO priorities of the latency path: each stage above the one that feeds it, so a stage
# runs the moment its input is written (preempting the sender, which finishes its put after),
# the gateway (safety: watchdog, safe stop) highest; the plant below them, everything else
# (router, supervisor, monitor, tests) on the normal scheduler.
SCHED_PRIORITY = {"gateway": 30, "controller": 29, "estimator": 28, "simulator": 20}


def realtime_sections(cpus: list[int] | None = None) -> dict[str, RealtimeSection]:
    """The services' [realtime] sections for this machine (`cpus`: the CPUs we may use).

    With two CPUs or more, the latency path (estimator, controller, gateway: a pipeline, one
    stage at a time, so one CPU serves it) gets the last CPU to itself and the simulator the
    others: the plant, the supervisor and the router then neither queue in front of the path
    nor evict its caches (measured on the 2-core machine, 20 s runs: end-to-end p50 1.55 ms with
    the normal scheduler, 1.02-1.24 with SCHED_FIFO, 0.90 with SCHED_FIFO and this split; 60 s,
    `bench latency --baseline`: 0.83 against 1.29 ms)."""
    cpus = sorted(os.sched_getaffinity(0) if cpus is None else cpus)
    path = [cpus[-1]] if len(cpus) >= 2 else []
    rest = cpus[:-1] if len(cpus) >= 2 else []
    return {name: RealtimeSection(sched_priority=prio, cpus=rest if name == "simulator" else path)
            for name, prio in SCHED_PRIORITY.items()}


def service_configs(endpoint: str, ncom_port: int, scenario: str, overrides: list[str], vehicle: str = keys.DEFAULT_VEHICLE,
                    peer_endpoints: dict[str, str] | None = None, realtime: dict[str, RealtimeSection] | None = None):
    """One config per service. With `peer_endpoints` (service -> its listen endpoint) the
    services form the peer mesh of `mesh_sections`; without, each is a client of the router.
    `realtime`: service -> [realtime] section (default: normal scheduling)."""
    from driftgate.controller.service import ControllerServiceConfig
    from driftgate.estimator.service import EstimatorServiceConfig
    from driftgate.gateway.service import GatewayServiceConfig
    from driftgate.simulator.service import SimulatorConfig

    if peer_endpoints:
        z = mesh_sections(endpoint, peer_endpoints)
    else:
        z = dict.fromkeys(SERVICES, ZenohSection(mode="client", connect=[endpoint]))
    rt = realtime or dict.fromkeys(SERVICES, RealtimeSection())
    return {
        "gateway": GatewayServiceConfig(vehicle=vehicle, zenoh=z["gateway"], realtime=rt["gateway"],
                                        can_interface="zenoh", can_channel="vehicle"),
        "estimator": EstimatorServiceConfig(vehicle=vehicle, zenoh=z["estimator"], realtime=rt["estimator"],
                                            ncom_port=ncom_port),
        "controller": ControllerServiceConfig(vehicle=vehicle, zenoh=z["controller"], realtime=rt["controller"],
                                              scenario=scenario, overrides=list(overrides)),
        "simulator": SimulatorConfig(vehicle=vehicle, zenoh=z["simulator"], realtime=rt["simulator"], scenario=scenario,
                                     overrides=list(overrides), ncom_port=ncom_port, can_interface="zenoh",
                                     can_channel="vehicle"),
    }


class Children:
    """The service processes, stopped by pid: SIGTERM, wait, SIGKILL what is left."""

    def __init__(self) -> None:
        self.procs: dict[str, subprocess.Popen] = {}
        self._logs: list = []

    def start(self, name: str, config: Path, log: Path) -> subprocess.Popen:
        return self.start_cmd(name, [sys.executable, "-m", "driftgate", name, "--config", str(config)], log)

    def start_cmd(self, name: str, argv: list[str], log: Path) -> subprocess.Popen:
        env = dict(os.environ, PYTHONUNBUFFERED="1", **{ENV_PARENT_PID: str(os.getpid())})
        fh = open(log, "wb")
        self._logs.append(fh)
        # Each service in its own session, as systemd gives each unit its own cgroup: with the
        # kernel's autogroup scheduling (on here) processes of one session share one scheduling
        # entity, so the four services and the router competed as ONE task against every other
        # session's — the light, deadline-bound gateway/controller/estimator then waited behind
        # the simulator for 35-60 ms on a loaded machine (measured) and the 30 ms watchdog tripped.
        # Stopping is unaffected: by pid (below) and PR_SET_PDEATHSIG; Ctrl-C reaches the
        # supervisor, which stops them.
        p = subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                             start_new_session=True)
        self.procs[name] = p
        return p

    def dead(self) -> list[tuple[str, int]]:
        return [(n, p.returncode) for n, p in self.procs.items() if p.poll() is not None]

    def stop(self, grace_s: float = 10.0, skip: tuple[str, ...] = ()) -> dict[str, int | None]:
        """Stop every child not in `skip` (all at once: SIGTERM, wait, SIGKILL what is left)."""
        procs = {n: p for n, p in self.procs.items() if n not in skip}
        for p in procs.values():
            if p.poll() is None:
                try:
                    p.send_signal(signal.SIGTERM)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + grace_s
        for p in procs.values():
            try:
                p.wait(timeout=max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                pass
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait(timeout=10)
        if not skip:
            for fh in self._logs:
                fh.close()
        return {n: p.returncode for n, p in procs.items()}


def _wait_listening(endpoint: str, proc: subprocess.Popen, timeout_s: float) -> bool:
    """True once `endpoint` (tcp/HOST:PORT) accepts connections; False if `proc` died or timed out."""
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.05)
    return False


class TruthRecorder:
    """sim/truth -> the lockstep runner's log columns (truth matched against the reference)."""

    COLS = ("t", "x", "y", "psi", "beta", "r", "V", "omega", "delta", "tau", "brake", "s", "e_lat",
            "dphi", "beta_ref", "r_ref", "V_ref", "mu_rear")

    def __init__(self, traj):
        from driftgate.controller.path_matching import PathMatcher

        self.matcher = PathMatcher(traj)
        self.matcher.reset()
        self.rows: dict[str, list] = {k: [] for k in self.COLS + ("ecu_mode", "in_drift_phase", "path_done")}
        self.t0_ns: int | None = None
        self.entered = False
        self.spun_out = False
        self.rest_steps = 0
        self.last_t_ns = -1
        self.dropped = 0

    def add(self, tr: m.SimTruth) -> None:
        from driftgate.simulator.metrics import SPIN_BETA_RAD, SPIN_LATERAL_M

        if self.t0_ns is None:
            if tr.ecu_mode != m.MODE_ACTIVE:
                return
            self.t0_ns = tr.t_ns
        if tr.t_ns <= self.last_t_ns:
            self.dropped += 1
            return
        self.last_t_ns = tr.t_ns
        mt = self.matcher.update(tr.x_m, tr.y_m, tr.psi_rad + tr.beta_rad)
        in_drift = bool(mt.in_drift)
        self.entered = self.entered or in_drift
        r = self.rows
        vals = (
            (tr.t_ns - self.t0_ns) * 1e-9, tr.x_m, tr.y_m, tr.psi_rad, tr.beta_rad, tr.yaw_rate_radps, tr.speed_mps,
            tr.omega_rear_radps, tr.steer_angle_rad, tr.engine_torque_nm, tr.brake_torque_nm, mt.s, mt.e, mt.dphi,
            mt.beta_ref, mt.r_ref, mt.V_ref, tr.mu,
        )
        for k, v in zip(self.COLS, vals):
            r[k].append(float(v))
        r["ecu_mode"].append(int(tr.ecu_mode))
        r["in_drift_phase"].append(in_drift)
        r["path_done"].append(bool(mt.progress_done))
        if self.entered and (abs(tr.beta_rad) > SPIN_BETA_RAD or abs(mt.e) > SPIN_LATERAL_M):
            self.spun_out = True
        if mt.progress_done and tr.speed_mps < 0.1:
            self.rest_steps += 1
        else:
            self.rest_steps = 0

    @property
    def completed(self) -> bool:
        return self.rest_steps >= 100

    @property
    def n(self) -> int:
        return len(self.rows["t"])

    def log(self) -> dict[str, np.ndarray]:
        out = {k: np.asarray(v, dtype=float) for k, v in self.rows.items() if k not in ("ecu_mode", "in_drift_phase", "path_done")}
        out["ecu_mode"] = np.asarray(self.rows["ecu_mode"], dtype=np.int16)
        out["in_drift_phase"] = np.asarray(self.rows["in_drift_phase"], dtype=bool)
        out["path_done"] = np.asarray(self.rows["path_done"], dtype=bool)
        return out


def _mode_name(mode: int) -> str:
    from driftgate.controller.modes import Mode

    try:
        return Mode(mode).name
    except ValueError:
        return str(mode)


def link_args_error(endpoint: str | None, ncom_port: int | None) -> str | None:
    """What is wrong with --endpoint / --ncom-port (None: nothing; unset values are fine)."""
    if endpoint is not None:
        try:
            zs.check_endpoint(endpoint)
        except zs.ConfigError as exc:
            return f"--endpoint: {exc}"
    if ncom_port and not 1 <= ncom_port <= 65535:
        return f"--ncom-port {ncom_port}: expected 1..65535"
    return None


class _StartupFailed(RuntimeError):
    pass


def _say(msg: str) -> None:
    print(f"up: {msg}", flush=True)


def main(args, probe=None) -> int:
    """`probe` (optional, e.g. simulator/bench_latency.LatencyProbe): `attach(session,
    vehicle)` once the supervisor's session to the router is open, `on_active()` when the gateway is ACTIVE, `detach()` before
    the services stop, `finish(heartbeats, gateway_status)` after. `args.stop_on_complete`
    (default True) = False keeps driving (the controller's stop mode) for the whole --duration."""
    from driftgate.simulator.scenario import ScenarioError, apply_overrides, load_scenario

    if not args.sim:
        print("driftgate: error: up: only simulation is supported here; pass --sim "
              "(on the car systemd starts each service, see deploy/)", file=sys.stderr)
        return EXIT_USAGE
    overrides = list(args.set or [])
    try:
        sc = apply_overrides(load_scenario(args.scenario), overrides)
    except ScenarioError as exc:
        print(f"driftgate: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if sc.sim.start != "standstill":
        print("driftgate: error: up --sim: sim.start must be 'standstill' (the emulated ECU hands over from rest)",
              file=sys.stderr)
        return EXIT_USAGE
    err = link_args_error(args.endpoint, args.ncom_port)
    if err is None and args.duration < 0:
        err = f"--duration {args.duration}: expected seconds >= 0"
    if err is not None:
        print(f"driftgate: error: up: {err}", file=sys.stderr)
        return EXIT_USAGE
    endpoint = args.endpoint or zs.loopback_endpoint(zs.free_tcp_port())
    ncom_port = args.ncom_port or free_udp_port()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    stop = threading.Event()
    reason = {"why": ""}

    def on_signal(signum, _frame) -> None:
        reason["why"] = reason["why"] or signal.Signals(signum).name
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    children = Children()
    sess = None  # the supervisor's client session
    rc = 0
    wall0 = time.perf_counter()
    rec = None
    try:
        rp = children.start_cmd("router", [sys.executable, "-m", "driftgate.bus.router", "--listen", endpoint],
                                out / "router.log")
        _say(f"started router pid {rp.pid}")
        if not _wait_listening(endpoint, rp, args.startup_timeout):
            reason["why"] = f"the Zenoh router did not come up on {endpoint} (see {out / 'router.log'})"
            raise _StartupFailed(reason["why"])
        sess = zs.open_session("client", connect=[endpoint])
        _say(f"Zenoh router on {endpoint} — external clients join with mode client/peer, connect={endpoint}, "
             f"keys {keys.wildcard(keys.DEFAULT_VEHICLE)}")
        peers = {name: zs.loopback_endpoint(zs.free_tcp_port()) for name in SERVICES}
        rt = realtime_sections() if getattr(args, "realtime", True) else None
        cfgs = service_configs(endpoint, ncom_port, args.scenario, overrides, peer_endpoints=peers, realtime=rt)
        if rt is not None:
            _say("scheduling: " + ", ".join(f"{n} FIFO {r.sched_priority} CPUs {r.cpus or 'any'}" for n, r in rt.items())
                 + " (--no-realtime: the normal scheduler)")
        for name in SERVICES:
            write_config(cfgs[name], out / f"{name}.toml")

        truth_q: deque = deque()
        seen: dict[str, float] = {}
        gw: dict[str, m.GatewayStatus | None] = {"st": None}

        def on_truth(sample) -> None:
            try:
                truth_q.append(m.decode(sample.payload.to_bytes(), m.SimTruth))
            except m.MessageError:
                pass

        notes: dict[str, m.Heartbeat] = {}
        ctrl_mode = {"mode": None, "changes": []}

        def on_health(sample) -> None:
            try:
                hb = m.decode(sample.payload.to_bytes(), m.Heartbeat)
                seen[hb.service] = time.monotonic()
                notes[hb.service] = hb
            except m.MessageError:
                pass

        cadence = {"last": -math.inf, "steady_since": math.inf}

        def on_command(sample) -> None:
            try:
                cmd = m.decode(sample.payload.to_bytes(), m.ControlCommand)
            except m.MessageError:
                return
            t = time.monotonic()
            if t - cadence["last"] > SETTLE_MAX_GAP_S:
                cadence["steady_since"] = t
            cadence["last"] = t
            if cmd.mode != ctrl_mode["mode"]:
                ctrl_mode["mode"] = cmd.mode
                ctrl_mode["changes"].append((t, cmd.mode))

        def on_status(sample) -> None:
            try:
                gw["st"] = m.decode(sample.payload.to_bytes(), m.GatewayStatus)
            except m.MessageError:
                pass

        v = keys.DEFAULT_VEHICLE
        subs = [sess.declare_subscriber(keys.key(v, "sim/truth"), on_truth),
                sess.declare_subscriber(keys.wildcard(v, "health/*"), on_health),
                sess.declare_subscriber(keys.key(v, "gateway/status"), on_status),
                sess.declare_subscriber(keys.key(v, "control/command"), on_command)]
        arm_pub = sess.declare_publisher(keys.key(v, "operator/arm"))
        if probe is not None:
            probe.attach(sess, v)

        for name in SERVICES:
            p = children.start(name, out / f"{name}.toml", out / f"{name}.log")
            _say(f"started {name} pid {p.pid}")

        # the world for matching the truth (built while the services start)
        from driftgate.simulator.world import build_world, expected_duration_s

        world = build_world(sc)
        rec = TruthRecorder(world.traj)
        from driftgate.bus.service import freeze_heap

        freeze_heap()  # as the services do: no full collection over the start-up heap while driving
        start_xy = (float(world.traj.x[0]), float(world.traj.y[0]))
        max_s = args.duration if args.duration > 0 else expected_duration_s(world.traj)

        deadline = time.monotonic() + args.startup_timeout
        while not stop.is_set() and not all(s in seen for s in SERVICES):
            if children.dead():
                reason["why"] = f"service exited during start-up: {children.dead()}"
                rc = 1
                stop.set()
                break
            if time.monotonic() > deadline:
                reason["why"] = f"start-up timeout; heartbeats seen from {sorted(seen)}"
                rc = 1
                stop.set()
                break
            stop.wait(0.1)
        if not stop.is_set():
            _say(f"all services up after {time.perf_counter() - wall0:.1f} s")
        # Arm only once the loop runs steadily — as an operator waits for green lights: the
        # controller's commands (one per ins/state, i.e. per simulated NCOM packet) for
        # SETTLE_S without a gap over SETTLE_MAX_GAP_S. Right after start-up the services still
        # load code and the 2 cores are oversubscribed; arming into that tripped the 30 ms watchdog
        # within the first second (measured: a 70 ms simulator stall 0.4 s after its start).
        settle_deadline = time.monotonic() + args.startup_timeout
        while not stop.is_set() and time.monotonic() - cadence["steady_since"] < SETTLE_S:
            if time.monotonic() > settle_deadline:
                reason["why"] = (f"the control loop did not run steadily for {SETTLE_S:.1f} s within "
                                 f"{args.startup_timeout:.0f} s (commands with gaps over {SETTLE_MAX_GAP_S * 1e3:.0f} ms)")
                rc = 1
                stop.set()
                break
            stop.wait(0.05)
        if not stop.is_set():
            _say(f"control loop steady for {SETTLE_S:.1f} s after {time.perf_counter() - wall0:.1f} s; arming")

        # arm: ARM until ARMED, then hold ACTIVATE (10 Hz)
        arm_seq = 0
        request = m.MODE_ARMED
        t_active: float | None = None
        next_arm = 0.0
        arm_deadline = time.monotonic() + 30.0
        last_report = time.monotonic()
        last_state = None
        n_mode_changes = 0
        while not stop.is_set():
            now = time.monotonic()
            st = gw["st"]
            if st is not None and st.state != last_state:
                last_state = st.state
                _say(f"gateway {m.MODE_NAMES[st.state]}"
                     + (f" ({st.safe_stop_reason}; watchdog trips {st.watchdog_trips}, rejected {st.commands_rejected}, "
                        f"frame timeouts {st.frame_timeouts}, crc {st.crc_errors}, counter {st.counter_errors})"
                        if st.state == m.MODE_SAFE_STOP else ""))
            changes = ctrl_mode["changes"]
            while n_mode_changes < len(changes):
                _say(f"controller mode {_mode_name(changes[n_mode_changes][1])}")
                n_mode_changes += 1
            if request == m.MODE_ARMED and st is not None and st.state == m.MODE_ARMED:
                request = m.MODE_ACTIVE
            if now >= next_arm:
                arm_seq += 1
                arm_pub.put(m.encode(m.OperatorArm(t_ns=time.monotonic_ns(), request=request, operator="up", seq=arm_seq)))
                next_arm = now + 0.1
            if t_active is None and st is not None and st.state == m.MODE_ACTIVE:
                t_active = now
                _say("gateway ACTIVE: driving the scenario")
                if probe is not None:
                    probe.on_active()
            if t_active is None and now > arm_deadline:
                reason["why"] = f"the gateway did not become ACTIVE (status {st})"
                rc = 1
                break
            if (t_active is not None and st is not None and st.state == m.MODE_SAFE_STOP
                    and rec.n and rec.rows["V"][-1] < 0.1 and rec.rows["t"][-1] > 1.0):
                reason["why"] = f"gateway SAFE_STOP ({st.safe_stop_reason}), car at rest"
                break
            while truth_q:
                rec.add(truth_q.popleft())
            if rec.spun_out:
                reason["why"] = "spun out"
                break
            if rec.completed and getattr(args, "stop_on_complete", True):
                reason["why"] = "scenario completed"
                break
            if t_active is not None and rec.n and rec.rows["t"][-1] >= max_s:
                reason["why"] = f"duration {max_s:.1f} s reached"
                break
            if t_active is not None and now - t_active > max_s + 30.0:
                reason["why"] = "no truth progress"
                rc = 1
                break
            dead = children.dead()
            if dead:
                reason["why"] = f"service exited: {dead}"
                rc = 1
                break
            if now - last_report > 5.0 and rec.n:
                last_report = now
                r = rec.rows
                _say(f"t={r['t'][-1]:5.1f} s  V={r['V'][-1]:5.2f} m/s  beta={r['beta'][-1]:+.2f} rad  "
                     f"e={r['e_lat'][-1]:+.2f} m  gateway={m.MODE_NAMES.get(st.state, '?') if st else '?'}")
            stop.wait(0.02)
        if reason["why"] in ("SIGINT", "SIGTERM"):
            rc = 130 if reason["why"] == "SIGINT" else 143
        _say(f"stopping: {reason['why']}")
        for name in SERVICES:
            hb = notes.get(name)
            if hb is not None:
                _say(f"  {name:10s} deadline misses {hb.deadline_misses}, decode errors {hb.decode_errors}: {hb.note}")
        if probe is not None:
            probe.detach()
            probe.finish(dict(notes), gw["st"])
        for s in subs:
            s.undeclare()
        arm_pub.undeclare()
        while truth_q:
            rec.add(truth_q.popleft())
    except _StartupFailed as exc:
        print(f"driftgate: error: up: {exc}", file=sys.stderr)
        rc = 1
    finally:
        codes = children.stop(skip=("router",))
        if codes:
            _say(f"services stopped: {codes}")
        if sess is not None:
            sess.close()
        children.stop()  # the router, last
        for s, h in old.items():
            signal.signal(s, h)
    if rec is None or rec.n == 0:
        print("driftgate: up: no truth recorded after activation; no metrics written", file=sys.stderr)
        return rc or 1
    from driftgate.simulator.metrics import compute_metrics

    log = rec.log()
    metrics = compute_metrics(log, sc.track.beta_ref_rad, start_xy, wall_time_s=time.perf_counter() - wall0)
    metrics["spun_out"] = bool(metrics["spun_out"] or rec.spun_out)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq

        pq.write_table(pa.table(log), out / "log.parquet")
    except Exception as exc:  # the metrics are what the contract asks for
        print(f"up: log.parquet not written: {exc}", file=sys.stderr)
    _say(f"recorded {rec.n} truth samples ({log['t'][-1]:.1f} s); wrote {out / 'metrics.json'}")
    for key in ("max_lateral_error_m", "max_sideslip_rad", "max_heading_error_rad", "spun_out", "completed"):
        val = metrics[key]
        _say(f"  {key:24s} {val:.3f}" if isinstance(val, float) and not math.isnan(val) else f"  {key:24s} {val}")
    return rc
