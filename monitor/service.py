"""`driftgate monitor --config FILE`: the live trackside view — Zenoh (read-only) -> Rerun.

Subscribes `ins/state`, `control/command`, `control/debug`, `vehicle/feedback` and
`gateway/status` of one vehicle and streams them through the RerunBridge to the configured
sinks: a gRPC server on a loopback address that a viewer connects to (`rerun --connect
rerun+http://127.0.0.1:9876/proxy`), an existing viewer's URL, a spawned native viewer and/or
an .rrd file. The reference path of the configured mission is drawn as `world/track`.

Never in the control path: it publishes nothing but its heartbeat. Zenoh callbacks only decode
(malformed payloads counted and dropped, bus/service.py) and append to a bounded queue; when the
viewer cannot keep up the oldest messages are dropped and counted (`dropped`), the services
never wait for the monitor. The main thread owns the bridge (`MonitorCore`, clock-free).
"""

from __future__ import annotations

import collections
import ipaddress
import threading
import urllib.parse
from typing import Any

from driftgate.bus import keys
from driftgate.bus import log as _log
from driftgate.bus import messages as m
from driftgate.bus.messages import MODE_NAMES, MODE_SAFE_STOP, controller_mode_name
from driftgate.bus.messages import ControllerMode as Mode
from driftgate.bus.service import ConfigFileError, ServiceConfig, Shell, check_config, now_ns, service_main

SERVICE = "monitor"
log = _log.get(SERVICE)
# what the monitor reads: the key table's entries it is a reader of
TOPICS = tuple(s.name for s in keys.subscribed_by("monitor") if not s.is_family)
# health/<service> of every service but the monitor itself, and of the off-mesh publishers (operator)
HEALTH_OF = tuple(s for s in keys.SERVICES if s != "monitor") + keys.INBOUND_PUBLISHERS


class MonitorServiceConfig(ServiceConfig, forbid_unknown_fields=True, frozen=True, kw_only=True):
    mission: str = "figure8"  # its reference path is drawn as world/track ("" = none)
    overrides: list[str] = []  # mission overrides, as the controller's
    grpc_addr: str = "127.0.0.1:9876"  # host a gRPC server here, or "rerun+http://HOST:PORT/proxy"; "" = none
    rrd_path: str = ""  # also write an .rrd recording ("" = none)
    spawn_viewer: bool = False  # start a native viewer on this machine (needs a screen)
    viewer_port: int = 9877
    decimation: int = 5  # car, trail and tangent space on every n-th message
    queue_size: int = 2000  # messages buffered between Zenoh and Rerun (~4 s at the live rates)
    flush_period_s: float = 0.2


def check_monitor_config(cfg: MonitorServiceConfig, where: str = "config") -> None:
    from driftgate.mission.config import SettingsError, mission_with_overrides
    from driftgate.monitor.rerun_bridge import parse_grpc_addr

    check_config(cfg, where)
    if cfg.grpc_addr:
        try:
            kind, val = parse_grpc_addr(cfg.grpc_addr)
        except ValueError as exc:
            raise ConfigFileError(f"{where}: grpc_addr: {exc}") from None
        if kind == "client" and not cfg.zenoh.allow_non_loopback:
            host = urllib.parse.urlsplit(val).hostname or ""
            if not _is_loopback(host):
                raise ConfigFileError(f"{where}: grpc_addr: {val!r} is not a loopback address "
                                      "(set zenoh.allow_non_loopback = true on the car network)")
    if not (cfg.grpc_addr or cfg.rrd_path or cfg.spawn_viewer):
        raise ConfigFileError(f"{where}: no sink: set grpc_addr, rrd_path or spawn_viewer")
    if not 0 < cfg.viewer_port < 65536:
        raise ConfigFileError(f"{where}: viewer_port={cfg.viewer_port}: expected 1..65535")
    if cfg.decimation < 1:
        raise ConfigFileError(f"{where}: decimation={cfg.decimation}: expected >= 1")
    if not 10 <= cfg.queue_size <= 1_000_000:
        raise ConfigFileError(f"{where}: queue_size={cfg.queue_size}: expected 10..1000000")
    if not 0.01 <= cfg.flush_period_s <= 10.0:
        raise ConfigFileError(f"{where}: flush_period_s={cfg.flush_period_s}: expected 0.01..10")
    if cfg.mission:
        try:
            mission_with_overrides(cfg.mission, list(cfg.overrides))
        except SettingsError as exc:
            raise ConfigFileError(f"{where}: {exc}") from None


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class MonitorCore:
    """Messages -> bridge calls (no Zenoh, no clock): what the live view shows, testable in-process.

    The gateway's state and counters go to `status/gateway` as markdown when the state or a
    counter changes; the actuator feedback to the steering and torque panels (`delta`, `tau`,
    `brake`: the measured values beside the commands)."""

    def __init__(self, bridge: Any):
        self.bridge = bridge
        self.counts = collections.Counter()
        self._gw_key: tuple | None = None
        self._mode: int | None = None
        self._t_s = 0.0

    def on_message(self, name: str, msg: Any) -> None:
        b = self.bridge
        self.counts[name] += 1
        if name == "ins/state":
            b.log_ins_state(msg)
        elif name == "control/command":
            b.log_command(msg)
            if msg.mode != self._mode:  # the mode timeline
                was = "" if self._mode is None else f"{controller_mode_name(self._mode)} -> "
                self._mode = msg.mode
                b.log_event(msg.t_ns * 1e-9, f"controller {was}{controller_mode_name(msg.mode)}",
                            "WARN" if msg.mode in (int(Mode.ABORT), int(Mode.RECOVERY)) else "INFO")
        elif name == "control/debug":
            b.log_control_debug(msg)
        elif name == "vehicle/feedback":
            b.log_feedback(msg)
        elif name == "gateway/status":
            b.log_gateway_status(msg)  # live: the bridge redraws at every change of state, else at 2 Hz
            key = (msg.state, msg.safe_stop_reason)
            if key != self._gw_key:
                was = "" if self._gw_key is None else f"{MODE_NAMES.get(self._gw_key[0], self._gw_key[0])} -> "
                self._gw_key = key
                why = f" ({msg.safe_stop_reason})" if msg.safe_stop_reason else ""
                b.log_event(msg.t_ns * 1e-9, f"gateway {was}{MODE_NAMES.get(msg.state, msg.state)}{why}",
                            "WARN" if msg.state == MODE_SAFE_STOP else "INFO")
        elif name.startswith("health/"):
            b.log_health(msg)
        elif name == "sim/truth":
            b.log_truth(msg)
        else:
            self.counts["unknown"] += 1


def run(cfg: MonitorServiceConfig, shell: Shell | None = None) -> int:
    from driftgate.monitor.rerun_bridge import RerunBridge

    own = shell is None
    shell = shell or Shell(SERVICE, cfg)
    queue: collections.deque = collections.deque(maxlen=cfg.queue_size)
    wake = threading.Event()
    dropped = [0]

    def make_cb(name: str):
        def cb(msg: Any, _t: int) -> None:
            if len(queue) == queue.maxlen:
                dropped[0] += 1
            queue.append((name, msg))
            wake.set()

        return cb

    bridge = None
    try:
        bridge = RerunBridge(f"{cfg.vehicle}-live", spawn=cfg.spawn_viewer, save_path=cfg.rrd_path or None,
                             rebase_time=True,
                             grpc_addr=cfg.grpc_addr or None, decimation=cfg.decimation,
                             viewer_port=cfg.viewer_port)
        if cfg.mission:
            from driftgate.mission.build import build_mission
            from driftgate.mission.config import mission_with_overrides

            mission = build_mission(mission_with_overrides(cfg.mission, list(cfg.overrides)))
            bridge.log_track(mission.traj.to_table())
        core = MonitorCore(bridge)
        for name in TOPICS:
            shell.subscribe(name, make_cb(name))
        for svc in HEALTH_OF:  # the health panel: every service's heartbeat (and its own)
            shell.subscribe(f"health/{svc}", make_cb(f"health/{svc}"))
        where = bridge.grpc_uri or cfg.rrd_path
        log.info("streaming %s of %s to %s", ", ".join(TOPICS), cfg.vehicle, where)
        # ready: the sinks open (gRPC server listening / .rrd file created), the track drawn, the
        # subscriptions declared; the keep-alives come from the loop below
        shell.ready(f"monitor: streaming to {where}")
        period_ns = int(cfg.flush_period_s * 1e9)
        next_flush = now_ns() + period_ns
        while not shell.stop.is_set():
            wake.wait(cfg.flush_period_s)
            wake.clear()
            # drain for one flush period at most: a monitor that falls behind (the queue drops the
            # oldest) still flushes, beats and keeps systemd's watchdog fed
            t_drain = now_ns() + period_ns
            while queue and now_ns() < t_drain:
                name, msg = queue.popleft()
                try:
                    core.on_message(name, msg)
                except Exception:  # a message the bridge cannot draw: count it, keep streaming
                    shell.errors.count(f"log/{name}")
            t = now_ns()
            if t >= next_flush:
                bridge.flush_scalars()
                next_flush = t + period_ns
            received = sum(core.counts.values())
            bridge.set_monitor_counts(received, dropped[0])  # the health panel's own line
            shell.beat(t, m.HEALTH_OK, note=f"received={received} dropped={dropped[0]}")
            shell.keepalive_tick()
        return 0
    finally:
        shell.stop.set()
        if bridge is not None:
            bridge.close(timeout_s=5.0)
        if own:
            shell.close()


def _run_reporting_sink_errors(cfg: MonitorServiceConfig) -> int:
    try:
        return run(cfg)
    except (ValueError, RuntimeError, OSError) as exc:  # a sink that cannot be opened
        _log.error_line(f"monitor: {exc}")
        return 1


def main(config_path: str) -> int:
    return service_main(config_path, MonitorServiceConfig, check_monitor_config, _run_reporting_sink_errors)
