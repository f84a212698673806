"""The gateway without its transport: everything `driftgate gateway` does between its inputs
(control/command, operator/arm, CAN feedback frames, its 100 Hz timer) and its outputs (CAN
command frames, vehicle/feedback, gateway/status). Pure and clock-free: every entry point gets
the time from the caller (the service's injected clock; the lockstep simulator's time).

    control/command --> GatewayCore.on_command --> command_values --> FrameSender.encode_group --> CAN
    operator/arm    --> GatewayCore.on_operator
    CAN feedback    --> FrameReceiver (CRC, alive counter) --> FeedbackAssembler
                        --> vehicle/feedback on VEHICLE_STATUS (the ECU's cycle ends with it)
                    --> the driver's signals --> GatewayCore.driver_input --> CAN, at once
    timer (100 Hz)  --> operator dead-man, GatewayCore.tick (watchdog, safe-stop frames),
                        stale feedback republished invalid, gateway/status at 10 Hz

The service (gateway/service.py) is this node plus a python-can bus and Zenoh; the lockstep
simulator (simulator/runner.py) calls the same node directly, so both run one chain.
"""

from __future__ import annotations

from dataclasses import dataclass

import msgspec

from driftgate.bus import messages as m

from .codec import Codec, FrameError, FrameReceiver, FrameSender
from .core import GatewayConfig, GatewayCore, ShapedCommand

FEEDBACK_FRAMES = ("STEER_FB", "ENGINE_FB", "WHEEL_SPEEDS", "BRAKE_FB", "VEHICLE_STATUS")
_FEEDBACK_SET = frozenset(FEEDBACK_FRAMES)
TIMER_PERIOD_NS = 10_000_000  # the gateway's timer: watchdog, safe stop, feedback timeouts
STATUS_PERIOD_NS = 100_000_000  # gateway/status at 10 Hz

Frame = tuple[int, bytes]  # (arbitration id, data) of a classic CAN frame


@dataclass(frozen=True)
class GatewayNodeConfig:
    core: GatewayConfig = GatewayConfig()
    feedback_timeout_ns: int = 50_000_000
    operator_deadman: bool = True
    operator_stale_ns: int = 500_000_000


_NO_VALUES: dict[str, float] = {}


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
        last_ns = self.last_ns
        if len(last_ns) == len(FEEDBACK_FRAMES) and t_ns - min(last_ns.values()) <= self.timeout_ns:
            return True  # the usual cycle: all five in time (none can be marked timed out then)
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
        none = _NO_VALUES  # a frame not received yet reads 0
        ws = v.get("WHEEL_SPEEDS", none)
        self.seq += 1
        return m.VehicleFeedback(
            t_ns=t_ns,
            steer_angle_rad=float(v.get("STEER_FB", none).get("SteerAngle", 0.0)),
            engine_torque_nm=float(v.get("ENGINE_FB", none).get("EngineTorque", 0.0)),
            brake_torque_nm=float(v.get("BRAKE_FB", none).get("BrakeTorque", 0.0)),
            wheel_speed_rear_radps=0.5 * float(ws.get("WheelSpeedRL", 0.0) + ws.get("WheelSpeedRR", 0.0)),
            wheel_speed_fl_radps=float(ws.get("WheelSpeedFL", 0.0)),
            wheel_speed_fr_radps=float(ws.get("WheelSpeedFR", 0.0)),
            drift_mode=int(v.get("VEHICLE_STATUS", none).get("DriftMode", 0)),
            valid=fresh,
            seq=self.seq,
        )


# The four command frames and the signals each carries (the DBC's payload signals), and every
# signal once, in the order of its first appearance there: the order of `command_values`
COMMAND_FRAMES = (
    ("DRIFT_STEER_CMD", ("SteerAngleCmd", "CmdSeq")),
    ("DRIFT_TORQUE_CMD", ("EngineTorqueCmd", "CmdSeq")),
    ("DRIFT_BRAKE_CMD", ("BrakeTorqueCmd", "CmdSeq")),
    ("DRIFT_MODE_CMD", ("Mode", "CtrlMode", "CmdSeq")),
)
COMMAND_SIGNALS = tuple(dict.fromkeys(sig for _, sigs in COMMAND_FRAMES for sig in sigs))


def command_values(shaped: ShapedCommand) -> tuple:
    """The command frames' signal values of one shaped command, in COMMAND_SIGNALS' order. `CmdSeq`
    is the low 16 bits of the ControlCommand.seq the set-points were shaped from (the DBC's
    definition, used to match a frame to its command, e.g. by `driftgate bench latency`); frames the
    gateway sends on its own timer (SAFE_STOP profile) repeat the last one, so a frame is "computed
    from" command N only when it is the first to carry N. `CtrlMode` is that command's controller
    mode (for the car's logger)."""
    return (shaped.steer_angle_rad, shaped.source_seq % 65536, shaped.engine_torque_nm, shaped.brake_torque_nm,
            shaped.mode, max(0, min(int(shaped.controller_mode), 15)))


def command_frames(shaped: ShapedCommand) -> list[tuple[str, dict[str, float]]]:
    """The four command frames of one shaped command: (name, signal values) each (`command_values`)."""
    v = dict(zip(COMMAND_SIGNALS, command_values(shaped)))
    return [(name, {sig: v[sig] for sig in sigs}) for name, sigs in COMMAND_FRAMES]


class TimerOutput(msgspec.Struct):
    frames: list[Frame]
    feedback: m.VehicleFeedback | None = None
    status: m.GatewayStatus | None = None


class FrameOutput(msgspec.Struct):
    """What one received frame caused: the vehicle/feedback to publish (the ECU's cycle closed)
    and command frames to send at once (the driver took over)."""

    feedback: m.VehicleFeedback | None = None
    frames: list[Frame] = []


NO_OUTPUT = FrameOutput()


def driver_input(name: str, values: dict[str, float], steer_torque_limit_nm: float) -> str | None:
    """The driver's input a feedback frame reports (arming.DRIVER_REASONS), or None."""
    if name == "VEHICLE_STATUS" and values.get("DriverOverride", 0):
        return "driver_override"
    if name == "BRAKE_FB" and values.get("DriverBraking", 0):
        return "driver_braking"
    if name == "STEER_FB" and abs(values.get("SteerTorqueDriver", 0.0)) > steer_torque_limit_nm:
        return "driver_steering"
    return None


class GatewayNode:
    def __init__(self, config: GatewayNodeConfig | None = None, codec: Codec | None = None):
        self.cfg = c = config or GatewayNodeConfig()
        self.core = GatewayCore(c.core)
        self.codec = codec or Codec()
        self.sender = FrameSender(self.codec)
        self.receiver = FrameReceiver(self.codec)
        self.fbs = FeedbackAssembler(c.feedback_timeout_ns)
        self._steer_torque_limit_nm = c.core.driver_steer_torque_nm
        self.frames_tx = 0  # encoded for sending (the shell counts what the bus refused)
        self.frames_rx = 0
        self.encode_errors = 0
        self.send_errors = 0  # set by the shell
        self.decode_errors = 0  # malformed Zenoh payloads (set by the shell)
        self.events: list[str] = []  # log lines (SAFE_STOP with its cause); the shell prints and clears
        self._last_operator_ns: int | None = None
        self._held_at_start: bool | None = None  # the operator's key was held when this gateway started
        self.refused_held_key = 0
        self._last_core_t = -(1 << 62)
        self._prev_state = self.core.state
        self._next_status: int | None = None
        self._status_seq = 0

    @property
    def state(self) -> int:
        return self.core.state

    # --- inputs ----------------------------------------------------------------------------------
    def on_command(self, cmd: m.ControlCommand, t_ns: int) -> list[Frame]:
        """A command received at t_ns (this process's clock: a corrupt or jumping stamp from the
        controller cannot open a limit): its four frames, to be sent at once."""
        last_good = self.core.watchdog.last_fresh_ns
        t = self._core_time(t_ns)
        frames = self._encode(self.core.on_command(cmd, t))
        self._note_state(t, "command", last_good)
        return frames

    def on_operator(self, msg: m.OperatorArm, t_ns: int) -> None:
        prev = self._last_operator_ns
        self._last_operator_ns = t_ns
        t = self._core_time(t_ns)
        # a restart never re-arms: a key held since before this gateway started (its first message
        # is not the first of a press, seq > 1) arms nothing until the gateway has seen it
        # released (an OFF request, or no message for operator_stale_ns); an e-stop or a disarm
        # always passes
        arm = msg.request in (m.MODE_ARMED, m.MODE_ACTIVE)
        if self._held_at_start is None:
            self._held_at_start = arm and msg.seq > 1
        elif self._held_at_start and (msg.request == m.MODE_OFF or (
                prev is not None and t_ns - prev > self.cfg.operator_stale_ns)):
            self._held_at_start = False
        if self._held_at_start and arm:
            if self.refused_held_key == 0:
                self.events.append(f"refused the operator's key at t={t * 1e-9:.3f} s: held since before this "
                                   f"gateway started (seq {msg.seq}); release it and arm again")
            self.refused_held_key += 1
            return
        self.core.on_operator(msg, t)
        self._note_state(t, "operator", self.core.watchdog.last_fresh_ns)

    def on_frame(self, arbitration_id: int, data: bytes, is_extended: bool, t_ns: int) -> FrameOutput:
        """A frame from the bus: the VehicleFeedback to publish when an ECU cycle closed, and the
        frames that hand the car back when it reports the driver's input (sent at once)."""
        try:
            name, values = self.receiver.receive(arbitration_id, data, is_extended=is_extended)
        except FrameError:
            return NO_OUTPUT
        if name not in _FEEDBACK_SET:
            return NO_OUTPUT  # a command frame (another gateway? our own echoed): not ours to use
        self.frames_rx += 1
        self.fbs.on_frame(name, values, t_ns)
        frames: list[Frame] = []
        driver = driver_input(name, values, self._steer_torque_limit_nm)
        if driver is not None:
            t = self._core_time(t_ns)
            shaped = self.core.driver_input(driver, t)
            if shaped is not None:
                frames = self._encode(shaped)
                self.events.append(f"released to the driver ({driver}) on {name} at t={t * 1e-9:.3f} s: drift mode "
                                   "OFF, torque 0, brake 0; latched until the operator disarms")
                self._prev_state = self.core.state
        if name != "VEHICLE_STATUS":
            return FrameOutput(frames=frames) if frames else NO_OUTPUT
        fb = self.fbs.feedback(t_ns)
        if fb is not None:
            self.core.on_feedback(fb)
        return FrameOutput(feedback=fb, frames=frames)

    def on_timer(self, t_ns: int) -> TimerOutput:
        """The 100 Hz timer (TIMER_PERIOD_NS): operator dead-man, watchdog and safe-stop frames,
        feedback timeouts, and gateway/status every STATUS_PERIOD_NS."""
        c, core = self.cfg, self.core
        last_good = core.watchdog.last_fresh_ns
        last_op = self._last_operator_ns
        t = self._core_time(t_ns)
        if c.operator_deadman and core.state in (m.MODE_ARMED, m.MODE_ACTIVE) and (
                last_op is None or t - last_op > c.operator_stale_ns):
            core.on_operator(m.OperatorArm(request=m.MODE_OFF, operator="deadman"), t)
        shaped = core.tick(t)
        self._note_state(t, "timer", last_good)
        out = TimerOutput(frames=self._encode(shaped) if shaped is not None else [])
        if self.fbs.values and not self.fbs.check(t):
            out.feedback = self.fbs.feedback(t)  # stale: tell the controller
        if self._next_status is None or t >= self._next_status:
            self._next_status = (t // STATUS_PERIOD_NS + 1) * STATUS_PERIOD_NS
            out.status = self.status(t)
        return out

    def status(self, t_ns: int) -> m.GatewayStatus:
        self._status_seq += 1
        e = self.receiver.errors
        return msgspec.structs.replace(
            self.core.status(t_ns, self._status_seq), frames_tx=self.frames_tx, frames_rx=self.frames_rx,
            crc_errors=e.get("bad_crc", 0), counter_errors=e.get("counter", 0), frame_timeouts=self.fbs.timeouts,
            decode_errors=self.decode_errors)

    # --- internals -------------------------------------------------------------------------------
    def _core_time(self, t_ns: int) -> int:
        """Never before a time the core has already seen (a service's sources race for its lock)."""
        self._last_core_t = max(int(t_ns), self._last_core_t)
        return self._last_core_t

    def _encode(self, shaped: ShapedCommand) -> list[Frame]:
        frames = self.sender.encode_group(COMMAND_FRAMES, command_values(shaped))
        if frames is None:  # a check failed: frame by frame, each frame that cannot be encoded counted
            frames = []
            for name, values in command_frames(shaped):
                try:
                    frames.append(self.sender.encode(name, values))
                except FrameError:
                    self.encode_errors += 1
        self.frames_tx += len(frames)
        return frames

    def _note_state(self, t_ns: int, where: str, last_good_ns: int | None) -> None:
        """Log the moment of a SAFE_STOP with what the gateway knew (the diagnosis of a trip): the
        age of the last good command at the moment of the trip."""
        state = self.core.state
        if state != self._prev_state and state == m.MODE_SAFE_STOP:
            age = f"{(t_ns - last_good_ns) * 1e-6:.1f} ms before" if last_good_ns is not None else "never"
            self.events.append(f"SAFE_STOP ({self.core.arming.safe_stop_reason}) on {where} at t={t_ns * 1e-9:.3f} s: "
                               f"last good command received {age}")
        self._prev_state = state
