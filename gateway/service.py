"""`driftgate gateway --config FILE`: the only process that owns the vehicle CAN bus.

- python-can bus from the config: `can_interface = "zenoh"` in simulation (the bus rides on the
  service's own Zenoh session), `socketcan` / `vector` on the car (`can_channel`, `can_bitrate`).
- `control/command` -> GatewayCore.on_command -> the shaped command is encoded with the DBC
  (alive counter + CRC) and sent at once: DRIFT_STEER_CMD, DRIFT_TORQUE_CMD, DRIFT_BRAKE_CMD,
  DRIFT_MODE_CMD (mode last), right in the Zenoh callback that delivered the command (no hand-off
  to another thread). A command's time is its receive time in this process. The callback, the
  CAN receive thread and the timer share one lock around the core.
- 100 Hz timer: GatewayCore.tick (watchdog, safe-stop frames), per-frame feedback timeouts.
- Feedback frames (FrameReceiver: CRC, alive counter) -> `vehicle/feedback`, published when a
  cycle completes (VEHICLE_STATUS, the ECU's last frame of each 10 ms cycle), i.e. at 100 Hz;
  if frames stop, the timer publishes it flagged invalid.
- `gateway/status` at 10 Hz; `operator/arm` -> GatewayCore.on_operator. The operator key is a held
  key (key table: stale = released): with `operator_deadman`, no operator message for
  `operator_stale_s` while ARMED/ACTIVE counts as a disarm request.
"""

from __future__ import annotations

import threading

import can
import msgspec

from driftgate.bus import messages as m
from driftgate.bus.service import (ConfigFileError, LatencyWindow, ServiceConfig, Shell, check_config, now_ns,
                                   service_main, sleep_until_ns)

SERVICE = "gateway"
FEEDBACK_FRAMES = ("STEER_FB", "ENGINE_FB", "WHEEL_SPEEDS", "BRAKE_FB", "VEHICLE_STATUS")


class GatewayServiceConfig(ServiceConfig, forbid_unknown_fields=True, frozen=True, kw_only=True):
    can_interface: str = "zenoh"  # zenoh | socketcan | vector | ...
    can_channel: str = "vehicle"
    can_bitrate: int = 0  # 0: leave to the interface
    dbc: str = ""  # empty: dbc/vehicle.dbc
    feedback_timeout_s: float = 0.05
    operator_deadman: bool = True
    operator_stale_s: float = 0.5
    steer_rate_radps: float = 1.2
    brake_max_nm: float = 2000.0
    safe_stop_brake_nm: float = -1.0  # < 0: GatewayConfig's default


def check_gateway_config(cfg: GatewayServiceConfig, where: str = "config") -> None:
    check_config(cfg, where)
    if not 0 < cfg.feedback_timeout_s <= 1.0:
        raise ConfigFileError(f"{where}: feedback_timeout_s={cfg.feedback_timeout_s}: expected (0, 1]")
    if not 0 < cfg.operator_stale_s <= 10.0:
        raise ConfigFileError(f"{where}: operator_stale_s={cfg.operator_stale_s}: expected (0, 10]")
    try:
        core_config(cfg)
    except ValueError as exc:
        raise ConfigFileError(f"{where}: {exc}") from None


def core_config(cfg: GatewayServiceConfig):
    from driftgate.gateway.core import GatewayConfig
    from driftgate.gateway.filters import SafeStopConfig

    base = GatewayConfig()
    ss = base.safe_stop
    if cfg.safe_stop_brake_nm >= 0:
        ss = SafeStopConfig(**{**ss.__dict__, "brake_target_nm": cfg.safe_stop_brake_nm})
    return GatewayConfig(steer_rate_radps=cfg.steer_rate_radps, brake_max_nm=cfg.brake_max_nm, safe_stop=ss)


class FeedbackAssembler:
    """Feedback frames -> VehicleFeedback (clock-free): latest values per frame, per-frame timeouts."""

    def __init__(self, timeout_ns: int):
        self.timeout_ns = timeout_ns
        self.values: dict[str, dict[str, float]] = {}
        self.last_ns: dict[str, int] = {}
        self.timed_out: set[str] = set()
        self.timeouts = 0
        self.seq = 0

    def on_frame(self, name: str, values: dict[str, float], t_ns: int) -> None:
        self.values[name] = values
        self.last_ns[name] = t_ns
        self.timed_out.discard(name)

    def check(self, t_ns: int) -> bool:
        """True when every feedback frame is fresh; counts each frame's transition to timed out."""
        ok = True
        for n in FEEDBACK_FRAMES:
            last = self.last_ns.get(n)
            if last is None or t_ns - last > self.timeout_ns:
                ok = False
                if last is not None and n not in self.timed_out:
                    self.timed_out.add(n)
                    self.timeouts += 1
        return ok

    def feedback(self, t_ns: int) -> m.VehicleFeedback | None:
        if not self.values:
            return None
        v = self.values
        fresh = self.check(t_ns)
        ws = v.get("WHEEL_SPEEDS", {})
        self.seq += 1
        return m.VehicleFeedback(
            t_ns=t_ns,
            steer_angle_rad=float(v.get("STEER_FB", {}).get("SteerAngle", 0.0)),
            engine_torque_nm=float(v.get("ENGINE_FB", {}).get("EngineTorque", 0.0)),
            brake_torque_nm=float(v.get("BRAKE_FB", {}).get("BrakeTorque", 0.0)),
            wheel_speed_rear_radps=0.5 * float(ws.get("WheelSpeedRL", 0.0) + ws.get("WheelSpeedRR", 0.0)),
            wheel_speed_fl_radps=float(ws.get("WheelSpeedFL", 0.0)),
            wheel_speed_fr_radps=float(ws.get("WheelSpeedFR", 0.0)),
            drift_mode=int(v.get("VEHICLE_STATUS", {}).get("DriftMode", 0)),
            valid=fresh,
            seq=self.seq,
        )


def command_frames(shaped) -> list[tuple[str, dict[str, float]]]:
    """The four command frames of one shaped command. `CmdSeq` is the low 16 bits of the
    ControlCommand.seq the set-points were shaped from (the DBC's definition, used to match a frame
    to its command, e.g. by `driftgate bench latency`); frames the gateway sends on its own timer
    (SAFE_STOP profile) repeat the last one, so a frame is "computed from" command N only when it
    is the first to carry N."""
    seq = shaped.source_seq % 65536
    return [
        ("DRIFT_STEER_CMD", {"SteerAngleCmd": shaped.steer_angle_rad, "CmdSeq": seq}),
        ("DRIFT_TORQUE_CMD", {"EngineTorqueCmd": shaped.engine_torque_nm, "CmdSeq": seq}),
        ("DRIFT_BRAKE_CMD", {"BrakeTorqueCmd": shaped.brake_torque_nm, "CmdSeq": seq}),
        ("DRIFT_MODE_CMD", {"Mode": shaped.mode, "CmdSeq": seq}),
    ]


def open_bus(cfg: GatewayServiceConfig, shell: Shell):
    if cfg.can_interface == "zenoh":
        return can.Bus(interface="zenoh", channel=cfg.can_channel, vehicle=cfg.vehicle, session=shell.session)
    kw = {"bitrate": cfg.can_bitrate} if cfg.can_bitrate else {}
    return can.Bus(interface=cfg.can_interface, channel=cfg.can_channel, **kw)


def run(cfg: GatewayServiceConfig, shell: Shell | None = None) -> int:
    from driftgate.gateway.codec import Codec, FrameError, FrameReceiver, FrameSender
    from driftgate.gateway.core import GatewayCore

    core = GatewayCore(core_config(cfg))
    codec = Codec(cfg.dbc) if cfg.dbc else Codec()
    sender = FrameSender(codec)
    receiver = FrameReceiver(codec)
    fbs = FeedbackAssembler(int(cfg.feedback_timeout_s * 1e9))
    counts = {"frames_tx": 0, "frames_rx": 0, "tx_errors": 0}
    # One lock around the core, the bus writes and the counters. Three sources take it: the Zenoh
    # callback of control/command (shapes and sends at once, in that thread), the CAN receive
    # thread (feedback frames) and the 100 Hz timer in the main thread (watchdog, safe stop,
    # status); so the core sees one event at a time, in the order they got the lock.
    lock = threading.Lock()
    own = shell is None
    shell = shell or Shell(SERVICE, cfg)
    bus = None
    try:
        bus = open_bus(cfg, shell)
        fb_pub = shell.publisher("vehicle/feedback")
        st_pub = shell.publisher("gateway/status", express=False)
        ev = {"last_operator": None, "last_cmd_rx": 0, "last_core_t": 0, "prev_state": core.state}
        lat = LatencyWindow()

        def send_shaped(shaped) -> None:
            sent, failed = sender.send(bus, command_frames(shaped))
            counts["frames_tx"] += sent
            counts["tx_errors"] += failed

        def note_state(t: int, where: str) -> None:
            """Log the moment of a SAFE_STOP with what the gateway knew (the diagnosis of a trip)."""
            if core.state != ev["prev_state"] and core.state == m.MODE_SAFE_STOP:
                last = ev["last_cmd_rx"]
                print(f"gateway: SAFE_STOP ({core.arming.safe_stop_reason}) on {where}: last command received "
                      f"{(t - last) * 1e-6 if last else float('nan'):.1f} ms ago", flush=True)
            ev["prev_state"] = core.state

        def core_time(t: int) -> int:
            """Never before a time the core has already seen (the three sources race for the lock)."""
            ev["last_core_t"] = max(t, ev["last_core_t"])
            return ev["last_core_t"]

        def on_command(msg: m.ControlCommand, t: int) -> None:
            # the command's time is when it reached this process (the Zenoh callback's stamp)
            with lock:
                if shell.stop.is_set():
                    return
                ev["last_cmd_rx"] = t
                send_shaped(core.on_command(msg, core_time(t)))
                lat.add(now_ns() - t)  # command receive -> its four frames on the bus
                note_state(t, "command")

        def on_arm(msg: m.OperatorArm, t: int) -> None:
            with lock:
                ev["last_operator"] = t
                core.on_operator(msg, core_time(t))
                note_state(t, "operator")

        def on_frame(name: str, values: dict, t: int) -> None:
            fbs.on_frame(name, values, t)
            if name == "VEHICLE_STATUS":
                fb = fbs.feedback(t)
                if fb is not None:
                    core.on_feedback(fb)
                    fb_pub.put(m.encode(fb))

        def can_rx() -> None:
            while not shell.stop.is_set():
                try:
                    msg = bus.recv(timeout=0.1)
                except can.CanOperationError:
                    return
                if msg is None:
                    continue
                t = now_ns()
                with lock:
                    try:
                        name, values = receiver.receive(msg.arbitration_id, bytes(msg.data), is_extended=msg.is_extended_id)
                    except FrameError:
                        continue
                    if name in FEEDBACK_FRAMES:
                        counts["frames_rx"] += 1
                        on_frame(name, values, t)

        shell.subscribe("control/command", on_command)
        shell.subscribe("operator/arm", on_arm)
        threading.Thread(target=can_rx, name="gateway-can-rx", daemon=True).start()
        print(f"gateway: CAN {cfg.can_interface}/{cfg.can_channel}", flush=True)
        period = 10_000_000
        next_tick = now_ns() + period
        next_status = now_ns()
        status_seq = 0

        def timer(t: int, late_ms: float) -> None:
            nonlocal next_status, status_seq
            last_op = ev["last_operator"]
            if cfg.operator_deadman and core.state in (m.MODE_ARMED, m.MODE_ACTIVE) and (
                    last_op is None or t - last_op > cfg.operator_stale_s * 1e9):
                core.on_operator(m.OperatorArm(request=m.MODE_OFF, operator="deadman"), t)
            shaped = core.tick(core_time(t))
            note_state(t, f"timer, {late_ms:.1f} ms late")
            if shaped is not None:
                send_shaped(shaped)
            if fbs.values and not fbs.check(t):
                fb = fbs.feedback(t)  # stale: tell the controller
                if fb is not None:
                    fb_pub.put(m.encode(fb))
            if t >= next_status:
                next_status = t + 100_000_000
                status_seq += 1
                e = receiver.errors
                st = msgspec.structs.replace(
                    core.status(t, status_seq), frames_tx=counts["frames_tx"], frames_rx=counts["frames_rx"],
                    crc_errors=e.get("bad_crc", 0), counter_errors=e.get("counter", 0),
                    frame_timeouts=fbs.timeouts, decode_errors=shell.errors.total)
                st_pub.put(m.encode(st))
                health = m.HEALTH_OK if core.state != m.MODE_SAFE_STOP else m.HEALTH_DEGRADED
                shell.beat(t, health, note=f"{m.MODE_NAMES[core.state]} {core.arming.safe_stop_reason} {lat.text()}")

        shell.ready()
        while not shell.stop.is_set():
            sleep_until_ns(next_tick, shell.stop)
            t = now_ns()
            if t < next_tick:
                continue  # stopped early
            late_ms = (t - next_tick) * 1e-6
            next_tick += period
            if t - next_tick > 10 * period:
                next_tick = t + period  # fell far behind: re-base the timer
            with lock:
                timer(now_ns(), late_ms)
        return 0
    finally:
        shell.stop.set()
        with lock:  # no callback may write to a bus that is shutting down
            if bus is not None:
                bus.shutdown()
        if own:
            shell.close()


def main(config_path: str) -> int:
    return service_main(config_path, GatewayServiceConfig, check_gateway_config, run)
