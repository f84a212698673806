"""`driftgate gateway --config FILE`: the only process that owns the vehicle CAN bus.

The service is the gateway node (gateway/node.py: safety core, DBC codec, feedback assembly) plus
its transport:

- python-can bus from the config: `can_interface = "zenoh"` in simulation (the bus rides on the
  service's own Zenoh session), `socketcan` / `vector` on the car (`can_channel`, `can_bitrate`).
- `control/command` -> the node -> its four frames sent at once, in the Zenoh callback that
  delivered the command (no hand-off to another thread). `operator/arm` -> the node.
- A receive thread: feedback frames -> the node -> `vehicle/feedback` when a cycle completes.
- The 100 Hz timer on the injected clock (watchdog, safe-stop frames, stale feedback, the
  operator dead-man, `gateway/status` at 10 Hz) and the heartbeat.

The command callback, the receive thread and the timer share the shell's lock: the node sees one
event at a time, stamped with the shell's clock (CLOCK_MONOTONIC on the car, the simulated time
in `up --sim`), never with a stamp the sender chose.
"""

from __future__ import annotations

import threading
import time

import can

from driftgate.bus import log as _log
from driftgate.bus import messages as m
from driftgate.bus.service import (ConfigFileError, InputGapLog, LatencyWindow, ServiceConfig, Shell, check_config,
                                   service_main)

SERVICE = "gateway"
log = _log.get(SERVICE)


class GatewayServiceConfig(ServiceConfig, forbid_unknown_fields=True, frozen=True, kw_only=True):
    can_interface: str = "zenoh"  # zenoh | socketcan | vector | ...
    can_channel: str = "vehicle"
    can_bitrate: int = 0  # 0: leave to the interface
    dbc: str = ""  # empty: the DBC shipped with driftgate (dbc/vehicle.dbc)
    feedback_timeout_s: float = 0.05
    operator_deadman: bool = True
    operator_stale_s: float = 0.5
    steer_rate_radps: float = 3.0  # see gateway/core.py GatewayConfig
    brake_max_nm: float = 2000.0
    safe_stop_brake_nm: float = -1.0  # < 0: GatewayConfig's default
    driver_steer_torque_nm: float = 3.0  # a driver's torque on the wheel above this hands the car back


def check_gateway_config(cfg: GatewayServiceConfig, where: str = "config") -> None:
    check_config(cfg, where)
    if not 0 < cfg.feedback_timeout_s <= 1.0:
        raise ConfigFileError(f"{where}: feedback_timeout_s={cfg.feedback_timeout_s}: expected (0, 1]")
    if not 0 < cfg.operator_stale_s <= 10.0:
        raise ConfigFileError(f"{where}: operator_stale_s={cfg.operator_stale_s}: expected (0, 10]")
    try:
        node_config(cfg)
    except ValueError as exc:
        raise ConfigFileError(f"{where}: {exc}") from None


def core_config(cfg: GatewayServiceConfig):
    from driftgate.gateway.core import GatewayConfig
    from driftgate.gateway.filters import SafeStopConfig

    base = GatewayConfig()
    ss = base.safe_stop
    if cfg.safe_stop_brake_nm >= 0:
        ss = SafeStopConfig(**{**ss.__dict__, "brake_target_nm": cfg.safe_stop_brake_nm})
    return GatewayConfig(steer_rate_radps=cfg.steer_rate_radps, brake_max_nm=cfg.brake_max_nm,
                         driver_steer_torque_nm=cfg.driver_steer_torque_nm, safe_stop=ss)


def node_config(cfg: GatewayServiceConfig):
    from driftgate.gateway.node import GatewayNodeConfig

    return GatewayNodeConfig(core=core_config(cfg), feedback_timeout_ns=int(cfg.feedback_timeout_s * 1e9),
                             operator_deadman=cfg.operator_deadman, operator_stale_ns=int(cfg.operator_stale_s * 1e9))


def open_bus(cfg: GatewayServiceConfig, shell: Shell):
    if cfg.can_interface == "zenoh":
        # frames carry the sender's injected clock (DESIGN: can/<bus> frames keep their t_ns)
        return can.Bus(interface="zenoh", channel=cfg.can_channel, vehicle=cfg.vehicle, session=shell.session,
                       preserve_timestamps=True)
    kw = {"bitrate": cfg.can_bitrate} if cfg.can_bitrate else {}
    return can.Bus(interface=cfg.can_interface, channel=cfg.can_channel, **kw)


def run(cfg: GatewayServiceConfig, shell: Shell | None = None) -> int:
    from driftgate.bus import keys
    from driftgate.gateway.codec import Codec, send_frames
    from driftgate.gateway.node import TIMER_PERIOD_NS, GatewayNode

    node = GatewayNode(node_config(cfg), Codec(cfg.dbc) if cfg.dbc else Codec())
    own = shell is None
    shell = shell or Shell(SERVICE, cfg)
    can_key = f"can/{cfg.can_channel}"
    keys.can_key(cfg.vehicle, cfg.can_channel)  # a valid key chunk (checked at config load too)
    bus = None
    try:
        try:
            bus = open_bus(cfg, shell)
        except (can.CanError, OSError, ValueError) as exc:  # no such interface, link down, a bad channel
            log.error("cannot open the CAN bus %s/%s: %s", cfg.can_interface, cfg.can_channel, exc)
            return 1
        fb_pub = shell.publisher("vehicle/feedback")
        st_pub = shell.publisher("gateway/status", express=False)
        lat = LatencyWindow()
        counts = {"tx_errors": 0}
        gaps = InputGapLog(SERVICE, "control/command", not shell.simulated)

        def send(frames) -> None:
            if frames:
                sent, failed = send_frames(bus, frames, shell.now())
                shell.counts.publish(can_key, sent)  # what went on the bus (the lockstep protocol's count)
                if failed:
                    counts["tx_errors"] += failed
                    node.send_errors += failed

        def say_events() -> None:
            for line in node.events:  # a safe stop is a warning; arming, a hand-back to the driver: info
                (log.warning if line.startswith("SAFE_STOP") else log.info)("%s", line)
            node.events.clear()

        def on_command(msg: m.ControlCommand, t: int) -> None:
            w0 = time.monotonic_ns()
            gaps.arrived(w0)
            send(node.on_command(msg, t))
            lat.add(time.monotonic_ns() - w0)  # command receive -> its four frames on the bus
            say_events()

        def on_arm(msg: m.OperatorArm, t: int) -> None:
            node.on_operator(msg, t)
            say_events()

        # declared before ready(): the count exists from the start; a burst is acknowledged once
        can_in = shell.input(can_key, more=getattr(bus, "pending", None))

        def can_rx() -> None:
            while not shell.stop.is_set():
                try:
                    msg = bus.recv(timeout=0.1)
                except can.CanOperationError as exc:
                    if not shell.stop.is_set():  # the bus failed under us: systemd's watchdog restarts us
                        log.error("CAN receive failed on %s/%s: %s; no more feedback", cfg.can_interface,
                                  cfg.can_channel, exc)
                    return
                if msg is None:
                    continue
                with can_in.at(_stamp(msg)) as t:
                    out = node.on_frame(msg.arbitration_id, bytes(msg.data), msg.is_extended_id, t)
                    if out.frames:  # the driver took over: the car is handed back in this frame
                        send(out.frames)
                        say_events()
                    if out.feedback is not None:
                        fb_pub.put(m.encode(out.feedback))

        def timer(t: int) -> None:
            node.decode_errors = shell.errors.total
            out = node.on_timer(t)
            send(out.frames)
            say_events()
            if out.feedback is not None:
                fb_pub.put(m.encode(out.feedback))  # stale: tell the controller and the estimator
            if out.status is not None:
                st_pub.put(m.encode(out.status))

        def heartbeat(t: int) -> None:
            health = m.HEALTH_OK if node.state != m.MODE_SAFE_STOP else m.HEALTH_DEGRADED
            shell.beat(t, health, note=f"{m.MODE_NAMES[node.state]} {node.core.arming.safe_stop_reason} "
                                       f"tx_errors={counts['tx_errors']} {lat.text()}")

        shell.subscribe("control/command", on_command)
        shell.subscribe("operator/arm", on_arm)
        shell.every(TIMER_PERIOD_NS, timer)
        shell.every(100_000_000, heartbeat, counted=False)
        rx = threading.Thread(target=can_rx, name="gateway-can-rx", daemon=True)
        rx.start()
        shell.watch_thread(rx)
        said = f"CAN {cfg.can_interface}/{cfg.can_channel}, {cfg.clock.mode} clock"
        log.info("%s", said)
        # ready: the CAN bus open, the receive thread running, the subscriptions declared
        shell.ready(f"gateway: {said}")
        shell.run_timers()
        return 1 if shell.failed else 0
    finally:
        shell.stop.set()
        with shell.lock:  # no callback may write to a bus that is shutting down
            if bus is not None:
                bus.shutdown()
        if own:
            shell.close()


def _stamp(msg) -> int | None:
    """A frame's sender clock (the Zenoh bus preserves it; other interfaces stamp arrival)."""
    return int(round(msg.timestamp * 1e9)) if msg.timestamp else None


def main(config_path: str) -> int:
    return service_main(config_path, GatewayServiceConfig, check_gateway_config, run)
