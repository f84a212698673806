"""Gateway safety core: every ControlCommand passes one visible chain (pure, clock-free).

    ControlCommand, t_ns
      |
      1. watchdog       sequence must increase; a good command within 30 ms   (watchdog.py)
         abort          the controller's own ABORT (mode 7: spin-out, stale or invalid input)
                        -> SAFE_STOP: the gateway's profile, latched, is the safe state
      2. finite         any NaN/inf field -> command dropped, last valid held (filters.all_finite)
         plausible      a field beyond 1.5x its limit (|delta| > 0.89 rad, torque outside
                        [-150, 1350] Nm, brake outside [-1, 3000] Nm): a broken controller, not a
                        demand to saturate -> dropped like NaN (the controller itself never
                        commands beyond the limits: measured on figure8 seeds 0-7)
      3. steer lock     |delta| <= 34 deg = 0.5934 rad                        (filters.saturate)
      4. steer rate     |d delta/dt| <= 3 rad/s on the gateway's t_ns        (filters.RateLimiter)
      5. engine torque  [-100, 900] Nm                                        (filters.saturate)
      6. brake          [0, 2000] Nm                                          (filters.saturate)
      7. state gate     ACTIVE: forward;  OFF / ARMED: torque 0, brake 0;
                        SAFE_STOP: the safe-stop profile                      (arming.py, filters.SafeStopProfile)
      |
    ShapedCommand  -> DBC encoder -> CAN (event-driven, at once)

    the driver (feedback frames: DriverOverride, DriverBraking, |SteerTorqueDriver| above
    `driver_steer_torque_nm`) -> `driver_input`: ACTIVE / SAFE_STOP -> OFF at once, latched
    until a disarm; its frame (drift mode OFF, torque 0, brake 0) goes out in the same call

The steering rate limit runs on the `t_ns` the shell passes in (the gateway's
receive time), not on the command's own stamp: a corrupt or jumping stamp from
the controller cannot open the limit. Lock is applied before rate so the limiter
state never leaves the lock. `tick(t_ns)` is the 100 Hz timer: watchdog check and
safe-stop frames. Counters feed `gateway/status` (`status()`).

ShapedCommand is a local struct (not on the bus: it goes to CAN, not Zenoh).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import msgspec

from driftgate.bus.messages import (
    MODE_ACTIVE,
    MODE_ARMED,
    MODE_SAFE_STOP,
    ControlCommand,
    ControllerMode,
    GatewayStatus,
    OperatorArm,
    VehicleFeedback,
)

from .arming import ArmingMachine
from .filters import RateLimiter, SafeStopConfig, SafeStopProfile, all_finite, saturate
from .watchdog import CommandWatchdog

STEER_LOCK_RAD = 0.5934  # 34 deg road-wheel lock (paper)
BRAKE_MAX_NM = 2000.0  # brake saturation (paper / DESIGN)

LIMITS = ("steer_lock", "steer_rate", "engine_torque", "brake")


@dataclass(frozen=True)
class GatewayConfig:
    steer_lock_rad: float = STEER_LOCK_RAD
    # 2.5x the rack's own 1.2 rad/s (vehicle/data): a bound on a runaway command, not a second
    # actuator limit. A command-rate limit at the rack's output rate shapes every fast
    # counter-steer before the rack's dead time and lag, and the predictor, which models the rack
    # from the commands, mispredicts: measured on figure8 seeds 0-7 with the whole chain, 1.2 rad/s
    # gave a worst lateral error of 6.9 m and sideslip of 0.90 rad (seed 6), 3 rad/s 1.97 m and
    # 0.667 rad. The controller's commands: p99 2.3 rad/s, >3 rad/s in 0.4-0.6 % of the steps
    # (mode hand-overs).
    steer_rate_radps: float = 3.0
    engine_torque_min_nm: float = -100.0
    engine_torque_max_nm: float = 900.0
    brake_max_nm: float = BRAKE_MAX_NM
    watchdog_timeout_ns: int = 30_000_000
    # a driver's hand on the wheel: above this steering torque (STEER_FB.SteerTorqueDriver) the car
    # is handed back. Assumed: 3 Nm, the order of production EPS hands-on detection, above the
    # torque of hands resting on the rim
    driver_steer_torque_nm: float = 3.0
    safe_stop: SafeStopConfig = field(default_factory=SafeStopConfig)

    def __post_init__(self) -> None:
        nums = (self.steer_lock_rad, self.steer_rate_radps, self.engine_torque_min_nm,
                self.engine_torque_max_nm, self.brake_max_nm, self.driver_steer_torque_nm,
                self.safe_stop.brake_target_nm,
                self.safe_stop.brake_rate_nmps, self.safe_stop.steer_hold_s,
                self.safe_stop.steer_rate_radps)
        if not all_finite(*nums):
            raise ValueError("gateway limits must be finite")
        if not 0.0 < self.steer_lock_rad <= STEER_LOCK_RAD:
            raise ValueError(f"steer_lock_rad must be in (0, {STEER_LOCK_RAD}]")
        if not 0.0 < self.brake_max_nm <= BRAKE_MAX_NM:
            raise ValueError(f"brake_max_nm must be in (0, {BRAKE_MAX_NM}]")
        if not 0.0 <= self.safe_stop.brake_target_nm <= self.brake_max_nm:
            raise ValueError("safe_stop.brake_target_nm must be within [0, brake_max_nm]")
        if not 0.0 < self.driver_steer_torque_nm <= 50.0:
            raise ValueError("driver_steer_torque_nm must be in (0, 50] Nm")
        if self.engine_torque_min_nm > 0.0 or self.engine_torque_max_nm < 0.0:
            raise ValueError("engine torque range must contain 0 (safe stop commands 0 Nm)")
        if min(self.safe_stop.brake_rate_nmps, self.safe_stop.steer_rate_radps) <= 0.0 or \
                self.safe_stop.steer_hold_s < 0.0:
            raise ValueError("safe-stop rates must be positive and the hold non-negative")


# a command field beyond this multiple of its limit is implausible: dropped, not saturated
PLAUSIBLE_FACTOR = 1.5


class ShapedCommand(msgspec.Struct, frozen=True, kw_only=True):
    """What the gateway sends to the car: limited set-points and the drift-mode state."""

    t_ns: int
    seq: int  # gateway output counter
    source_seq: int  # ControlCommand.seq it was shaped from (0: none yet)
    mode: int  # MODE_* (the DBC `Mode` signal); only ACTIVE lets the car apply the set-points
    steer_angle_rad: float
    engine_torque_nm: float
    brake_torque_nm: float
    controller_mode: int = 0


class GatewayCounters:
    def __init__(self) -> None:
        self.commands_rx = 0
        self.rejected_nonfinite = 0
        self.rejected_range = 0  # beyond the plausibility envelope (PLAUSIBLE_FACTOR x the limits)
        self.rejected_sequence = 0
        self.ignored_not_active = 0
        self.clipped = dict.fromkeys(LIMITS, 0)
        self.watchdog_trips = 0
        self.controller_aborts = 0
        self.trip_reasons: dict[str, int] = {}

    @property
    def saturations(self) -> int:
        return sum(self.clipped.values())

    @property
    def commands_rejected(self) -> int:
        return self.rejected_nonfinite + self.rejected_range + self.rejected_sequence


class GatewayCore:
    def __init__(self, config: GatewayConfig | None = None):
        self.cfg = c = config or GatewayConfig()
        self.arming = ArmingMachine()
        self.watchdog = CommandWatchdog(c.watchdog_timeout_ns)
        self.steer_rate = RateLimiter(c.steer_rate_radps)
        self.safe_stop = SafeStopProfile(c.safe_stop)
        self.counters = GatewayCounters()
        self._out_seq = 0
        self._source_seq = 0
        self._controller_mode = 0
        # last valid shaped set-points (held when a command is rejected)
        self._steer = 0.0
        self._engine = 0.0
        self._brake = 0.0
        self._measured_steer: float | None = None
        self._armed_by = ""

    @property
    def state(self) -> int:
        return self.arming.state

    # --- operator and feedback ---------------------------------------------------------------

    def on_operator(self, msg: OperatorArm, t_ns: int) -> bool:
        before = self.arming.state
        ok = self.arming.request(msg.request, self.watchdog.fresh(t_ns))
        after = self.arming.state
        if after == MODE_SAFE_STOP and before != MODE_SAFE_STOP:
            self._enter_safe_stop(t_ns)
        if ok and after == MODE_ACTIVE and before != MODE_ACTIVE:
            # start the steering ramp from where the wheels are, not from the last command
            start = self._steer if self._measured_steer is None else self._measured_steer
            start, _ = saturate(start, -self.cfg.steer_lock_rad, self.cfg.steer_lock_rad)
            self.steer_rate.reset(start, t_ns)
            self._steer, self._engine, self._brake = start, 0.0, 0.0
        if before == MODE_SAFE_STOP and after != MODE_SAFE_STOP:
            # leave the safe stop where its profile ended, so the steering output stays continuous
            start = self.safe_stop.output(t_ns)[0]
            self.steer_rate.reset(start, t_ns)
            self._steer, self._engine, self._brake = start, 0.0, 0.0
        if ok and msg.request == MODE_ARMED:
            self._armed_by = msg.operator
        return ok

    def driver_input(self, reason: str, t_ns: int) -> ShapedCommand | None:
        """The driver braked, steered or overrode (arming.DRIVER_REASONS): while the software
        commands the car, release it at once; returns the frame to send now (drift mode OFF,
        torque 0, brake 0), None if nothing was commanded."""
        if not self.arming.driver(reason):
            return None
        if self._measured_steer is not None:
            self._steer, _ = saturate(self._measured_steer, -self.cfg.steer_lock_rad, self.cfg.steer_lock_rad)
        self._engine = self._brake = 0.0
        return self._frame(t_ns)

    def on_feedback(self, fb: VehicleFeedback) -> None:
        if fb.valid and all_finite(fb.steer_angle_rad):
            self._measured_steer = fb.steer_angle_rad

    # --- the chain ----------------------------------------------------------------------------

    def _plausible(self, cmd: ControlCommand) -> bool:
        c, k = self.cfg, PLAUSIBLE_FACTOR
        return (abs(cmd.steer_angle_rad) <= k * c.steer_lock_rad
                and k * c.engine_torque_min_nm <= cmd.engine_torque_nm <= k * c.engine_torque_max_nm
                and -1.0 <= cmd.brake_torque_nm <= k * c.brake_max_nm)

    def on_command(self, cmd: ControlCommand, t_ns: int) -> ShapedCommand:
        n = self.counters
        n.commands_rx += 1
        c = self.cfg
        finite = all_finite(cmd.steer_angle_rad, cmd.engine_torque_nm, cmd.brake_torque_nm)
        plausible = finite and self._plausible(cmd)

        # 1. watchdog: sequence and freshness (a dropped command is no sign of life)
        trip = self.watchdog.on_command(cmd.seq, t_ns, payload_ok=plausible)
        if trip is not None:
            if trip != "timeout":
                n.rejected_sequence += 1
            self._trip(trip, t_ns)
            if trip != "timeout":
                return self._frame(t_ns)

        # the controller asks for a stop: the gateway's safe stop, not the controller's own commands
        if cmd.mode == ControllerMode.ABORT and finite and self.arming.fault("controller_abort"):
            n.controller_aborts += 1
            self._enter_safe_stop(t_ns)

        # 2. NaN / inf, or beyond the plausibility envelope: drop, hold the last valid set-points
        if not finite:
            n.rejected_nonfinite += 1
            return self._frame(t_ns)
        if not plausible:
            n.rejected_range += 1
            return self._frame(t_ns)

        # 3.-6. limits, in order
        steer, clip = saturate(cmd.steer_angle_rad, -c.steer_lock_rad, c.steer_lock_rad)
        n.clipped["steer_lock"] += clip
        steer, clip = self.steer_rate.step(steer, t_ns)
        n.clipped["steer_rate"] += clip
        engine, clip = saturate(cmd.engine_torque_nm, c.engine_torque_min_nm, c.engine_torque_max_nm)
        n.clipped["engine_torque"] += clip
        brake, clip = saturate(cmd.brake_torque_nm, 0.0, c.brake_max_nm)
        n.clipped["brake"] += clip

        self._controller_mode = cmd.mode  # CtrlMode: what the controller does now (the car's logger)
        if self.arming.state != MODE_SAFE_STOP:
            self._steer, self._engine, self._brake = steer, engine, brake
            self._source_seq = cmd.seq
        if self.arming.state != MODE_ACTIVE:
            n.ignored_not_active += 1
        # 7. state gate
        return self._frame(t_ns)

    def tick(self, t_ns: int) -> ShapedCommand | None:
        """100 Hz timer: watchdog check; safe-stop frames. None when nothing needs sending."""
        if self.arming.state == MODE_ACTIVE:
            trip = self.watchdog.check(t_ns)
            if trip is not None:
                self._trip(trip, t_ns)
        if self.arming.state == MODE_SAFE_STOP:
            return self._frame(t_ns)
        return None

    # --- outputs -------------------------------------------------------------------------------

    def status(self, t_ns: int, seq: int = 0) -> GatewayStatus:
        n = self.counters
        return GatewayStatus(
            t_ns=t_ns, state=self.arming.state, safe_stop_reason=self.arming.safe_stop_reason,
            armed_by=self._armed_by, last_command_seq=self.watchdog.last_seq or 0,
            commands_rx=n.commands_rx, commands_rejected=n.commands_rejected, commands_ignored=n.ignored_not_active,
            watchdog_trips=n.watchdog_trips, saturations=n.saturations, seq=seq)

    # --- internals -----------------------------------------------------------------------------

    def _trip(self, reason: str, t_ns: int) -> None:
        if self.arming.fault(f"watchdog_{reason}"):
            n = self.counters
            n.watchdog_trips += 1
            n.trip_reasons[reason] = n.trip_reasons.get(reason, 0) + 1
            self._enter_safe_stop(t_ns)

    def _enter_safe_stop(self, t_ns: int) -> None:
        self.safe_stop.enter(t_ns, self._steer, self._brake)

    def _frame(self, t_ns: int) -> ShapedCommand:
        state = self.arming.state
        if state == MODE_SAFE_STOP:
            steer, engine, brake = self.safe_stop.output(t_ns)
        elif state == MODE_ACTIVE:
            steer, engine, brake = self._steer, self._engine, self._brake
        else:  # OFF / ARMED: the car ignores set-points outside ACTIVE; send neutral ones anyway
            steer, engine, brake = self._steer, 0.0, 0.0
        if state != MODE_SAFE_STOP:
            self.steer_rate.hold(t_ns)  # a held frame is a sent frame: limit the next from here
        self._out_seq += 1
        return ShapedCommand(t_ns=t_ns, seq=self._out_seq, source_seq=self._source_seq, mode=state,
                            steer_angle_rad=steer, engine_torque_nm=engine, brake_torque_nm=brake,
                            controller_mode=self._controller_mode)
