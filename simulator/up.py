"""`driftgate up --sim`: the whole system as real processes on this machine, over Zenoh.

The supervisor (this process) starts the Zenoh router with its relay as its own process
(bus/router.py: the router for clients on the printed endpoint, Zenoh's default transport; a
low-latency peer in the services' mesh), writes one config per service into OUT/ (the services
are Zenoh peers linked to each other and to the relay, `mesh_sections`; unless --no-realtime the
estimator -> controller -> gateway path runs SCHED_FIFO on a CPU of its own, `realtime_sections`)
and the controller's mission (OUT/mission.toml: the scenario's mission, no plant), and starts

    gateway, estimator, controller, simulator      (`python -m driftgate <svc> --config OUT/<svc>.toml`)

each its own OS process (stdout/stderr in OUT/<svc>.log).

Clocks (`--clock`):

- `sim` (default): the plant's simulated time. The simulator is the time master and the
  supervisor one more participant of the lockstep protocol (bus/clock.py), as the operator: it
  runs the same arming script as `driftgate sim` (simulator/operator.py) on the simulated clock
  and records `sim/truth`. Same scenario and seed: the same log.parquet as `driftgate sim`.
- `wall`: real time (live demos, `bench latency`). The supervisor is a client of the router; it
  arms once the control loop runs steadily, as an operator waits for green lights.

It records `sim/truth` into the log (simulator/truthlog.py: the same rows as `driftgate sim`) and
stops when the run ends (completed, spun out, the time budget or `--duration` of simulated time),
on Ctrl-C / SIGTERM, or when the simulator (the time master) dies. When any other service dies,
the plant, the ECU emulation and the remaining services keep running until the car has been at
rest for a second (or the duration ends), so what the car does after the safe stop is on record.
It then writes OUT/metrics.json, OUT/log.parquet and OUT/run.json (the end's reason, every
service's exit status), terminates the children (SIGTERM, wait, SIGKILL stragglers; they also die
with the supervisor, PR_SET_PDEATHSIG) and exits non-zero naming any service that died.

External Zenoh clients (a trackside laptop, a test) join the printed endpoint with Zenoh's default
configuration and subscribe `drift/amg/**`.
"""

from __future__ import annotations

import json
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from driftgate.bus import keys
from driftgate.bus import log as _log
from driftgate.bus import messages as m
from driftgate.bus import session as zs
from driftgate.bus.service import ENV_PARENT_PID, ClockSection, RealtimeSection, ZenohSection, write_config

SERVICES = ("gateway", "estimator", "controller", "simulator")
OPERATOR = "operator"  # the supervisor's name on the bus (the arming key's owner)
SETTLE_S = 1.5  # wall clock: commands without a gap over SETTLE_MAX_GAP_S for this long before arming
SETTLE_MAX_GAP_S = 0.02
REST_AFTER_FAULT_S = 1.0  # a service died: stop once the car has been at rest this long
EXIT_USAGE = 2


def free_udp_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def mesh_sections(relay: str, peer_endpoints: dict[str, str], secrets: str = "") -> dict[str, ZenohSection]:
    """The mesh members' Zenoh sections: low-latency peers in a full mesh, each also linked to the
    router's relay.

    Every member listens on its own endpoint and connects to the relay and to each member before
    it in `peer_endpoints` (one link per pair; a peer not up yet is retried). So the latency path
    (estimator -> controller -> gateway -> the emulated ECU) is one direct hop per stage; the relay
    re-publishes everything for the router's clients (the monitor, a trackside laptop, any stock
    Zenoh tool), whose default transport cannot share a link with the mesh's (bus/router.py).
    `secrets`: a credentials directory (bus/acl.py): each member then proves its own identity
    and applies the mesh's access control."""
    names = list(peer_endpoints)
    return {name: ZenohSection(mode="peer", listen=[peer_endpoints[name]],
                               connect=[relay] + [peer_endpoints[n] for n in names[:i]], lowlatency=True,
                               identity=name if secrets else "", secrets=secrets)
            for i, name in enumerate(names)}


# SCHED_FIFO priorities of the latency path: each stage above the one that feeds it, so a stage
# runs the moment its input is written (preempting the sender, which finishes its put after),
# the gateway (safety: watchdog, safe stop) highest; the plant below them, everything else
# (router, supervisor, monitor, tests) on the normal scheduler.
SCHED_PRIORITY = {"gateway": 30, "controller": 29, "estimator": 28, "simulator": 20}
# the router's relay: above the plant on the plant's CPU(s), so the services' writes to it are taken
# at once (a relay starved by the plant filled its socket buffers and stalled the mesh's writers:
# measured, a 50-200 ms stop of the plant's NCOM at the drift entry in 5 runs of 5)
ROUTER_PRIORITY = 24


def realtime_sections(cpus: list[int] | None = None) -> dict[str, RealtimeSection]:
    """The services' [realtime] sections for this machine (`cpus`: the CPUs we may use).

    With two CPUs or more, the latency path (estimator, controller, gateway: a pipeline, one
    stage at a time, so one CPU serves it) gets the last CPU to itself and the simulator the
    others: the plant, the supervisor and the router then neither queue in front of the path
    nor evict its caches (measured on the 2-core machine, 20 s runs: end-to-end p50 1.55 ms with
    the normal scheduler, 1.02-1.24 with SCHED_FIFO, 0.90 with SCHED_FIFO and this split)."""
    cpus = sorted(os.sched_getaffinity(0) if cpus is None else cpus)
    path = [cpus[-1]] if len(cpus) >= 2 else []
    rest = cpus[:-1] if len(cpus) >= 2 else []
    return {name: RealtimeSection(sched_priority=prio, cpus=rest if name == "simulator" else path)
            for name, prio in SCHED_PRIORITY.items()}


def service_configs(relay: str, ncom_port: int, scenario: str, overrides: list[str], mission_file: str,
                    vehicle: str = keys.DEFAULT_VEHICLE, peer_endpoints: dict[str, str] | None = None,
                    realtime: dict[str, RealtimeSection] | None = None, clock: str = "sim",
                    participants: list[str] | None = None, ins_lever_arm_m: tuple[float, float] = (0.0, 0.0),
                    secrets: str = "", ncom_source_port: int = 0):
    """One config per service: mesh peers (`mesh_sections`; `peer_endpoints`: service -> its
    listen endpoint, the supervisor's too in sim-clock mode), `realtime`: service -> [realtime]
    section (default: normal scheduling); `clock`: every service's clock mode; `ins_lever_arm_m`:
    the INS's mount from the CG, the estimator's calibration (the emulated INS sits there);
    `ncom_source_port`: the port the emulated INS sends from, the only sender the estimator takes
    NCOM from (0: any sender)."""
    from driftgate.controller.service import ControllerServiceConfig
    from driftgate.estimator.service import EstimatorServiceConfig
    from driftgate.gateway.service import GatewayServiceConfig
    from driftgate.simulator.service import DEFAULT_PARTICIPANTS, SimulatorConfig

    peers = peer_endpoints or {n: zs.loopback_endpoint(zs.free_tcp_port()) for n in SERVICES}
    z = mesh_sections(relay, peers, secrets)
    rt = realtime or dict.fromkeys(SERVICES, RealtimeSection())
    ck = ClockSection(mode=clock)
    return {
        "gateway": GatewayServiceConfig(vehicle=vehicle, zenoh=z["gateway"], realtime=rt["gateway"], clock=ck,
                                        can_interface="zenoh", can_channel="vehicle"),
        "estimator": EstimatorServiceConfig(vehicle=vehicle, zenoh=z["estimator"], realtime=rt["estimator"], clock=ck,
                                            ncom_port=ncom_port, lever_arm_x_m=ins_lever_arm_m[0],
                                            lever_arm_y_m=ins_lever_arm_m[1],
                                            ncom_source=f"127.0.0.1:{ncom_source_port}" if ncom_source_port else ""),
        "controller": ControllerServiceConfig(vehicle=vehicle, zenoh=z["controller"], realtime=rt["controller"],
                                              clock=ck, mission=mission_file),
        "simulator": SimulatorConfig(vehicle=vehicle, zenoh=z["simulator"], realtime=rt["simulator"], clock=ck,
                                     scenario=scenario, overrides=list(overrides), ncom_port=ncom_port,
                                     ncom_source_port=ncom_source_port,
                                     can_interface="zenoh", can_channel="vehicle",
                                     participants=list(participants or DEFAULT_PARTICIPANTS)),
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
        for k in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):  # systemd's, if any, is not theirs
            env.pop(k, None)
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

    def dead(self, among: tuple[str, ...] | None = None) -> list[tuple[str, int]]:
        return [(n, p.returncode) for n, p in self.procs.items()
                if (among is None or n in among) and p.poll() is not None]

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


_LOG = _log.get("up")


def _say(msg: str, level: int = logging.INFO) -> None:
    """One line `up: MSG` of the supervisor's output (standard output below ERROR)."""
    _LOG.log(level, "%s", msg)


class _Supervision:
    """What the supervisor's callbacks collect (under its shell's lock)."""

    def __init__(self, truth_log) -> None:
        self.log = truth_log
        self.status: m.GatewayStatus | None = None
        self.heartbeats: dict[str, m.Heartbeat] = {}
        self.seen_hb: dict[str, float] = {}
        self.first_truth: float | None = None
        self.cmd_last = -math.inf
        self.cmd_steady_since = math.inf
        self.truth_seen = 0
        self.truth_gaps = 0
        self._truth_seq = 0
        self.rest_since_t: float | None = None  # simulated time since the car is at rest

    def on_truth(self, tr: m.SimTruth, _t: int) -> None:
        if self.first_truth is None:
            self.first_truth = time.monotonic()
        if self._truth_seq and tr.seq != self._truth_seq + 1:
            self.truth_gaps += 1
        self._truth_seq = tr.seq
        self.truth_seen += 1
        self.log.add(tr)
        t = tr.t_ns * 1e-9
        if tr.speed_mps < 0.1:
            self.rest_since_t = t if self.rest_since_t is None else self.rest_since_t
        else:
            self.rest_since_t = None
        self.last_truth = tr

    def on_status(self, st: m.GatewayStatus, _t: int) -> None:
        self.status = st

    def on_health(self, hb: m.Heartbeat, _t: int) -> None:
        self.heartbeats[hb.service] = hb
        self.seen_hb[hb.service] = time.monotonic()

    def on_command(self, _cmd: m.ControlCommand, _t: int) -> None:
        t = time.monotonic()
        if t - self.cmd_last > SETTLE_MAX_GAP_S:
            self.cmd_steady_since = t
        self.cmd_last = t


def main(args, probe=None) -> int:
    """`probe` (optional, e.g. simulator/bench_latency.LatencyProbe; wall clock): `attach(session,
    vehicle)` once the supervisor's session is open, `on_active()` when the gateway is ACTIVE,
    `detach()` before the services stop, `finish(heartbeats, gateway_status)` after.
    `args.stop_on_complete` (default True) = False keeps driving (the controller's stop mode) for
    the whole --duration."""
    from driftgate.simulator.scenario import ScenarioError, apply_overrides, load_scenario

    if not args.sim:
        _log.error_line("up: only simulation is supported here; pass --sim "
                        "(on the car systemd starts each service, see deploy/)")
        return EXIT_USAGE
    overrides = list(args.set or [])
    try:
        sc = apply_overrides(load_scenario(args.scenario), overrides)
    except ScenarioError as exc:
        _log.error_line(str(exc))
        return EXIT_USAGE
    if sc.sim.start != "standstill":
        _log.error_line("up --sim: sim.start must be 'standstill' (the emulated ECU hands over from rest)")
        return EXIT_USAGE
    clock = getattr(args, "clock", "sim") or "sim"
    if clock not in ("sim", "wall"):
        _log.error_line(f"up: --clock {clock}: expected sim or wall")
        return EXIT_USAGE
    if probe is not None and clock != "wall":
        _log.error_line("up: latency probes need --clock wall")
        return EXIT_USAGE
    err = link_args_error(args.endpoint, args.ncom_port)
    if err is None and not (math.isfinite(args.duration) and args.duration >= 0):
        err = f"--duration {args.duration}: expected seconds >= 0"
    if err is not None:
        _log.error_line(f"up: {err}")
        return EXIT_USAGE
    simulated = clock == "sim"
    endpoint = args.endpoint or zs.loopback_endpoint(zs.free_tcp_port())
    relay_ep = zs.loopback_endpoint(zs.free_tcp_port())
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
    shell = None
    rc = 0
    wall0 = time.perf_counter()
    sup = None
    dead_services: list[tuple[str, int]] = []
    from driftgate.bus.service import Shell, ServiceConfig, freeze_heap
    from driftgate.simulator.operator import PERIOD_NS, PHASE_NS, OperatorScript
    from driftgate.simulator.truthlog import TruthLog, max_rows
    from driftgate.simulator.world import build_world, expected_duration_s

    try:
        # the car's layout in both clock modes: on the simulated clock the lockstep protocol's round
        # trips are shorter with it too (measured: the figure-eight in 38 s of wall time against 50 s),
        # and the services wait most of the time, so the router, its relay and the observers keep
        # their CPU (tested: every message reaches a stock client in both modes)
        rt = realtime_sections() if getattr(args, "realtime", True) else None
        router_rt = []
        if rt is not None:  # the relay drains the mesh's links at once: above the plant, beside it
            router_rt = ["--sched-priority", str(ROUTER_PRIORITY), "--cpus", ",".join(map(str, rt["simulator"].cpus))]
        secrets = ""
        if getattr(args, "secure", False):
            from driftgate.bus import acl

            secrets = str(acl.Secrets.create(out / "secrets", overwrite=True).dir)
            router_rt += ["--secrets", secrets]
        rp = children.start_cmd("router", [sys.executable, "-m", "driftgate.bus.router", "--listen", endpoint,
                                           "--mesh", relay_ep, *router_rt], out / "router.log")
        _say(f"started router pid {rp.pid}")
        if not _wait_listening(endpoint, rp, args.startup_timeout) or not _wait_listening(relay_ep, rp, 10.0):
            reason["why"] = f"the Zenoh router did not come up on {endpoint} (see {out / 'router.log'})"
            raise _StartupFailed(reason["why"])
        if secrets:
            _say(f"Zenoh router on {endpoint}, authentication and access control on (credentials in {secrets}): "
                 f"clients prove a router identity (mode client, connect={endpoint}, transport/auth/usrpwd user "
                 f"trackside, password in {secrets}/trackside.key: subscribe only), keys "
                 f"{keys.wildcard(keys.DEFAULT_VEHICLE)}")
        else:
            _say(f"Zenoh router on {endpoint} — outside clients join it with Zenoh's default configuration "
                 f"(mode client, connect={endpoint}), keys {keys.wildcard(keys.DEFAULT_VEHICLE)}")
        record = getattr(args, "record", "") or ""
        if record:  # before the services: the recording holds the drive from its first message
            rec_cmd = [sys.executable, "-m", "driftgate", "record", "--out", record, "--endpoint", endpoint]
            if secrets:
                rec_cmd += ["--secrets", secrets]
            rp2 = children.start_cmd("recorder", rec_cmd, out / "recorder.log")
            _say(f"started recorder pid {rp2.pid}: recording into {record}")
            deadline = time.monotonic() + 60.0
            while "recording " not in (out / "recorder.log").read_text(errors="replace"):
                if rp2.poll() is not None or time.monotonic() > deadline:
                    reason["why"] = f"the recorder did not start (see {out / 'recorder.log'})"
                    raise _StartupFailed(reason["why"])
                time.sleep(0.05)
        names = list(SERVICES) + ([OPERATOR] if simulated else [])
        peers = {name: zs.loopback_endpoint(zs.free_tcp_port()) for name in names}
        mission_file = out / "mission.toml"
        write_config(sc.mission(), mission_file)
        participants = ["gateway", "estimator", "controller", OPERATOR]
        cfgs = service_configs(relay_ep, ncom_port, args.scenario, overrides, str(mission_file), peer_endpoints=peers,
                               realtime=rt, clock=clock, participants=participants,
                               ins_lever_arm_m=(sc.plant.sensors.ins_lever_arm_x_m, sc.plant.sensors.ins_lever_arm_y_m),
                               secrets=secrets, ncom_source_port=free_udp_port())
        if rt is not None:
            _say("scheduling: " + ", ".join(f"{n} FIFO {r.sched_priority} CPUs {r.cpus or 'any'}"
                                            for n, r in rt.items())
                 + f", router FIFO {ROUTER_PRIORITY} (--no-realtime: the normal scheduler)")
        for name in SERVICES:
            write_config(cfgs[name], out / f"{name}.toml")
        if record:  # what `driftgate replay` needs to build the cores as the services did
            import shutil

            Path(record).mkdir(parents=True, exist_ok=True)
            for name in ("gateway", "estimator", "controller"):
                shutil.copy(out / f"{name}.toml", Path(record) / f"{name}.toml")
            shutil.copy(mission_file, Path(record) / "mission.toml")

        world = build_world(sc)  # the reference for matching the truth
        t_max = sc.sim.max_time_s if sc.sim.max_time_s > 0 else expected_duration_s(world.traj)
        if args.duration > 0:
            t_max = min(t_max, args.duration) if sc.sim.max_time_s > 0 else args.duration
        period_s = 1.0 / sc.sim.control_rate_hz
        sup = _Supervision(TruthLog(world.traj, max_rows(t_max, period_s)))
        # load the matcher's compiled code now: its first call (numba's cache) takes longer than the
        # simulated clock's grace, and the supervisor is a participant
        TruthLog(world.traj, 2).add(m.SimTruth(x_m=float(world.traj.x[0]), y_m=float(world.traj.y[0])))
        start_xy = (float(world.traj.x[0]), float(world.traj.y[0]))

        if simulated:
            zsec = mesh_sections(relay_ep, peers, secrets)[OPERATOR]
        else:
            zsec = ZenohSection(mode="client", connect=[endpoint], lowlatency=False,
                                identity=OPERATOR if secrets else "", secrets=secrets)
        shell = Shell(OPERATOR, ServiceConfig(zenoh=zsec, clock=ClockSection(mode=clock)), install_signals=False)
        shell.subscribe("sim/truth", sup.on_truth)
        shell.subscribe("gateway/status", sup.on_status)
        for name in SERVICES:
            shell.subscribe(f"health/{name}", sup.on_health)
        arm_pub = shell.publisher("operator/arm")
        script = OperatorScript(int(round(sc.sim.arm_at_s * 1e9)), name="up")
        if simulated:
            def operator_tick(t: int) -> None:
                msg = script.on_timer(t)
                if msg is not None:
                    arm_pub.put(m.encode(msg))

            shell.every(PERIOD_NS, operator_tick, PHASE_NS, ordered=True)  # the gateway takes it before the event
        else:
            cmd_sub = shell.session.declare_subscriber(  # noqa: F841 (held: dropped, it could be undeclared)
                keys.key(keys.DEFAULT_VEHICLE, "control/command"),
                lambda s: sup.on_command(None, 0))
        if probe is not None:
            probe.attach(shell.session, keys.DEFAULT_VEHICLE)

        for name in SERVICES:
            p = children.start(name, out / f"{name}.toml", out / f"{name}.log")
            _say(f"started {name} pid {p.pid}")
        freeze_heap()  # as the services do: no full collection over the start-up heap while driving
        shell.ready()

        if simulated:
            rc = _drive_simulated(args, stop, reason, children, shell, sup, dead_services)
        else:
            rc = _drive_wall(args, stop, reason, children, shell, sup, arm_pub, probe, dead_services, t_max)
        if reason["why"] in ("SIGINT", "SIGTERM"):
            rc = 130 if reason["why"] == "SIGINT" else 143
        _say(f"stopping: {reason['why']}")
        with shell.lock:
            hbs = dict(sup.heartbeats)
            st = sup.status
        for name in SERVICES:
            hb = hbs.get(name)
            if hb is not None:
                _say(f"  {name:10s} deadline misses {hb.deadline_misses}, decode errors {hb.decode_errors}: {hb.note}")
        if probe is not None:
            probe.detach()
            probe.finish(hbs, st)
    except _StartupFailed as exc:
        _log.error_line(f"up: {exc}")
        rc = 1
    finally:
        # the gateway first, then the other services: it times their commands out, and stopped with
        # them it outlived a controller that exited 39 ms sooner and latched a SAFE_STOP that was the
        # shutdown's, after the drive (a wall-clock run, tests/test_services_up.py)
        codes = children.stop(skip=tuple(n for n in children.procs if n != "gateway"))
        codes.update(children.stop(skip=("router", "recorder")))
        if codes:
            _say(f"services stopped: {codes}")
        if shell is not None:
            shell.stop.set()
            with shell.lock:
                shell.close()
        children.stop(skip=("router",))  # the recorder: it drains what is in flight through the router
        children.stop()  # the router, last
        for s, h in old.items():
            signal.signal(s, h)
    if sup is None or sup.log.n == 0:
        _log.get().error("up: no truth recorded; no metrics written")
        return rc or 1
    from driftgate.simulator.metrics import compute_metrics

    log = sup.log.log()
    metrics = compute_metrics(log, sc.track.beta_ref_rad, start_xy, wall_time_s=time.perf_counter() - wall0)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    run_info = {"reason": reason["why"], "clock": clock, "exit_status": rc,
                "dead_services": {n: c for n, c in dead_services}, "services_exit": codes,
                "truth_rows": sup.log.n, "truth_received": sup.truth_seen, "truth_seq_gaps": sup.truth_gaps}
    (out / "run.json").write_text(json.dumps(run_info, indent=2) + "\n")
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq

        pq.write_table(pa.table(log), out / "log.parquet")
    except Exception as exc:  # the metrics are what the contract asks for
        _say(f"log.parquet not written: {exc}", logging.ERROR)
    _say(f"recorded {sup.log.n} truth rows ({log['t'][-1]:.1f} s simulated); wrote {out / 'metrics.json'}")
    for key in ("max_lateral_error_m", "max_sideslip_rad", "max_heading_error_rad", "spun_out", "completed"):
        val = metrics[key]
        _say(f"  {key:24s} {val:.3f}" if isinstance(val, float) and not math.isnan(val) else f"  {key:24s} {val}")
    if dead_services:
        names = ", ".join(f"{n} (exit status {c})" for n, c in dead_services)
        _log.get().error("up: service died: %s", names)
    return rc


def _progress(sup: _Supervision, shell) -> str:
    with shell.lock:
        r = sup.log.last
        st = sup.status
    if not r:
        return "no truth yet"
    return (f"t={r['t']:5.1f} s  V={r['V']:5.2f} m/s  beta={r['beta']:+.2f} rad  e={r['e_lat']:+.2f} m  "
            f"gateway={m.MODE_NAMES.get(st.state, '?') if st else '?'}")


def _watch_state(sup: _Supervision, shell, seen: dict) -> None:
    """Print the gateway's and the controller's state changes."""
    with shell.lock:
        st = sup.status
        tr = getattr(sup, "last_truth", None)
    if st is not None and st.state != seen.get("gw"):
        seen["gw"] = st.state
        _say(f"gateway {m.MODE_NAMES[st.state]}"
             + (f" ({st.safe_stop_reason}; watchdog trips {st.watchdog_trips}, rejected {st.commands_rejected}, "
                f"frame timeouts {st.frame_timeouts}, crc {st.crc_errors}, counter {st.counter_errors})"
                if st.state == m.MODE_SAFE_STOP else ""), logging.WARNING if st.state == m.MODE_SAFE_STOP else logging.INFO)
        if st.state == m.MODE_ACTIVE:
            _say("gateway ACTIVE: driving the scenario")
    if tr is not None and tr.controller_mode != seen.get("mode"):
        seen["mode"] = tr.controller_mode
        _say(f"controller mode {m.controller_mode_name(tr.controller_mode)}")


def _end_check(args, sup: _Supervision, shell, children: Children, dead_services, reason) -> bool:
    """Common end conditions; True to stop."""
    dead = children.dead(SERVICES)
    for n, c in dead:
        if n not in [d[0] for d in dead_services]:
            dead_services.append((n, c))
            _say(f"service {n} exited with status {c}: the others keep running until the car is at rest",
                 logging.WARNING)
    with shell.lock:
        done, why = sup.log.done, sup.log.reason
        rest = sup.rest_since_t
        last_t = sup.log.last.get("t", 0.0) if sup.log.n else 0.0
        st = sup.status
    if done and sup.log.stopped and st is not None:  # say why the gateway left ACTIVE
        why = f"gateway {m.MODE_NAMES.get(st.state, st.state)} ({st.safe_stop_reason or 'operator'}), car at rest"
    if any(n == "simulator" for n, _ in dead_services):
        reason["why"] = "the simulator (the car and its clock) exited"
        return True
    if done and (why != "scenario completed" or getattr(args, "stop_on_complete", True)):
        reason["why"] = why if not dead_services else f"{why} after {', '.join(n for n, _ in dead_services)} died"
        return True
    if dead_services and rest is not None and last_t - rest >= REST_AFTER_FAULT_S and last_t > 1.0:
        reason["why"] = f"{', '.join(n for n, _ in dead_services)} died; the car is at rest"
        return True
    return False


def _drive_simulated(args, stop, reason, children, shell, sup, dead_services) -> int:
    deadline = time.monotonic() + args.startup_timeout
    seen: dict = {}
    last_report = time.monotonic()
    while not stop.is_set():
        if _end_check(args, sup, shell, children, dead_services, reason):
            break
        if sup.first_truth is None:
            if dead_services:
                reason["why"] = f"service exited during start-up: {dead_services}"
                return 1
            if time.monotonic() > deadline:
                reason["why"] = f"start-up timeout: no simulated time after {args.startup_timeout:.0f} s"
                return 1
        _watch_state(sup, shell, seen)
        if time.monotonic() - last_report > 5.0 and sup.log.n:
            last_report = time.monotonic()
            _say(_progress(sup, shell))
        stop.wait(0.02)
    _watch_state(sup, shell, seen)
    return 1 if dead_services else 0


def _drive_wall(args, stop, reason, children, shell, sup, arm_pub, probe, dead_services, t_max) -> int:
    deadline = time.monotonic() + args.startup_timeout
    seen: dict = {}
    while not stop.is_set() and not all(s in sup.seen_hb for s in SERVICES):
        if children.dead(SERVICES):
            reason["why"] = f"service exited during start-up: {children.dead(SERVICES)}"
            dead_services.extend(children.dead(SERVICES))
            return 1
        if time.monotonic() > deadline:
            reason["why"] = f"start-up timeout; heartbeats seen from {sorted(sup.seen_hb)}"
            return 1
        stop.wait(0.1)
    if stop.is_set():
        return 0
    _say("all services up")
    # Arm only once the loop runs steadily — as an operator waits for green lights: commands for
    # SETTLE_S without a gap over SETTLE_MAX_GAP_S. Right after start-up the services still load
    # code and the 2 cores are oversubscribed.
    settle_deadline = time.monotonic() + args.startup_timeout
    while not stop.is_set() and time.monotonic() - sup.cmd_steady_since < SETTLE_S:
        if time.monotonic() > settle_deadline:
            reason["why"] = (f"the control loop did not run steadily for {SETTLE_S:.1f} s within "
                             f"{args.startup_timeout:.0f} s (commands with gaps over {SETTLE_MAX_GAP_S * 1e3:.0f} ms)")
            return 1
        stop.wait(0.05)
    if stop.is_set():
        return 0
    _say(f"control loop steady for {SETTLE_S:.1f} s; arming")
    arm_seq = 0
    request = m.MODE_ARMED
    t_active = None
    next_arm = 0.0
    arm_deadline = time.monotonic() + 30.0
    last_report = time.monotonic()
    while not stop.is_set():
        now = time.monotonic()
        with shell.lock:
            st = sup.status
        if request == m.MODE_ARMED and st is not None and st.state == m.MODE_ARMED:
            request = m.MODE_ACTIVE
        if now >= next_arm:
            arm_seq += 1
            with shell.lock:
                arm_pub.put(m.encode(m.OperatorArm(t_ns=shell.now(), request=request, operator="up", seq=arm_seq)))
            next_arm = now + 0.1
        if t_active is None and st is not None and st.state == m.MODE_ACTIVE:
            t_active = now
            if probe is not None:
                probe.on_active()
        _watch_state(sup, shell, seen)
        if t_active is None and now > arm_deadline:
            reason["why"] = f"the gateway did not become ACTIVE (status {st})"
            return 1
        if _end_check(args, sup, shell, children, dead_services, reason):
            break
        active_s = getattr(args, "active_duration_s", 0.0)
        if t_active is not None and active_s > 0 and now - t_active >= active_s:
            reason["why"] = f"{active_s:.0f} s after the gateway went ACTIVE"
            break
        if t_active is not None and now - t_active > t_max + 30.0:
            reason["why"] = "no truth progress"
            return 1
        if now - last_report > 5.0 and sup.log.n:
            last_report = now
            _say(_progress(sup, shell))
        stop.wait(0.02)
    return 1 if dead_services else 0
