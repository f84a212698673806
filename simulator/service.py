"""`driftgate simulator --config FILE`: the car in real time.

- Plant: the lockstep simulator's Plant (same scenario, same world via build_world), paced to the
  wall clock in 1 ms ticks (`substep_ticks` per wake-up); this loop is the only place that reads
  the clock. Falling behind by more than `max_lag_s` re-bases the clock (counted as an overrun).
- ECU emulation (`EcuEmulation`, clock-free): command frames from the CAN bus (python-can,
  `can.Bus(interface="zenoh", channel="vehicle")` in simulation), decoded with gateway/codec's
  FrameReceiver (bad CRC / alive counter rejected). The set-points apply while the gateway's
  DRIFT_MODE_CMD says ACTIVE or SAFE_STOP and every command frame is fresher than
  `command_timeout_s` (50 ms); otherwise the "driver" takes over: engine torque 0, brake
  `driver_brake_nm`, steering held where it is.
- Every 10 ms, at the INS sample of the lockstep runner (same Sensors model: noise,
  quantisation): an NCOM packet over UDP to `ncom_host:ncom_port` (127.0.0.1 unless
  allow_non_loopback). `feedback_offset_ms` (5) later: feedback frames STEER_FB, ENGINE_FB,
  WHEEL_SPEEDS, BRAKE_FB, VEHICLE_STATUS on the CAN bus (VEHICLE_STATUS last: it closes the cycle;
  delayed rear wheel speed as in Sensors) and `sim/truth`. With offset 0 both are sampled with
  the INS and the frames go out just before the packet (the lockstep runner's timing).
"""

from __future__ import annotations

import math
import os
import socket
import sys
import threading

import can
import msgspec
import numpy as np

from driftgate.bus import messages as m
from driftgate.bus.service import (
    DEFAULT_ORIGIN_ALT_M,
    DEFAULT_ORIGIN_LAT_DEG,
    DEFAULT_ORIGIN_LON_DEG,
    ConfigFileError,
    ServiceConfig,
    Shell,
    check_config,
    now_ns,
    service_main,
    sleep_until_ns,
)
from driftgate.bus import session as zs
from driftgate.gateway.codec import Codec, FrameError, FrameReceiver, FrameSender
from driftgate.vehicle import two_track as tt

SERVICE = "simulator"
COMMAND_FRAMES = ("DRIFT_MODE_CMD", "DRIFT_STEER_CMD", "DRIFT_TORQUE_CMD", "DRIFT_BRAKE_CMD")
FEEDBACK_ORDER = ("STEER_FB", "ENGINE_FB", "WHEEL_SPEEDS", "BRAKE_FB", "VEHICLE_STATUS")


class SimulatorConfig(ServiceConfig, forbid_unknown_fields=True, frozen=True, kw_only=True):
    scenario: str = "figure8"  # built-in name or a .toml scenario file
    overrides: list[str] = msgspec.field(default_factory=list)  # "key=value", as `--set`
    ncom_host: str = "127.0.0.1"
    ncom_port: int = 3000
    can_interface: str = "zenoh"
    can_channel: str = "vehicle"
    command_timeout_s: float = 0.05
    driver_brake_nm: float = 1500.0
    substep_ticks: int = 2  # plant ticks (1 ms) per wake-up (2: 500 wake-ups/s, half the CPU of 1)
    # the ECU's 100 Hz feedback cycle (the five frames) and sim/truth run this many 1 ms ticks
    # after the INS sample. On the car the two are not synchronised; 5 (half the period) keeps the
    # feedback burst (five frames through the gateway) off the NCOM -> command path, which it
    # otherwise shares two cores with (measured: end-to-end p50 2.6 -> 1.8 ms in the same hour).
    # 0: sampled with the INS and sent just before it, the lockstep runner's timing.
    feedback_offset_ms: int = 5
    max_lag_s: float = 0.2
    # niceness added to this process (0..19, no privileges needed). 0 by default: measured, a
    # niced simulator is starved instead of the gateway (it is the NCOM source: a 60 ms simulator
    # stall stops the whole chain and trips the watchdog just the same)
    nice: int = 0
    origin_lat_deg: float = DEFAULT_ORIGIN_LAT_DEG
    origin_lon_deg: float = DEFAULT_ORIGIN_LON_DEG
    origin_alt_m: float = DEFAULT_ORIGIN_ALT_M


def check_simulator_config(cfg: SimulatorConfig, where: str = "config") -> None:
    from driftgate.simulator.scenario import ScenarioError, apply_overrides, load_scenario

    check_config(cfg, where)
    try:
        zs.check_endpoint(f"udp/{cfg.ncom_host}:{cfg.ncom_port}", allow_non_loopback=cfg.zenoh.allow_non_loopback)
    except zs.ConfigError as exc:
        raise ConfigFileError(f"{where}: ncom_host: {exc}") from None
    if not 1 <= cfg.ncom_port <= 65535:
        raise ConfigFileError(f"{where}: ncom_port={cfg.ncom_port}: expected 1..65535")
    if not 0 < cfg.command_timeout_s <= 1.0:
        raise ConfigFileError(f"{where}: command_timeout_s={cfg.command_timeout_s}: expected (0, 1]")
    if not 0 <= cfg.nice <= 19:
        raise ConfigFileError(f"{where}: nice={cfg.nice}: expected 0..19")
    if not 1 <= cfg.substep_ticks <= 10:
        raise ConfigFileError(f"{where}: substep_ticks={cfg.substep_ticks}: expected 1..10")
    if not 0 <= cfg.feedback_offset_ms <= 9:
        raise ConfigFileError(f"{where}: feedback_offset_ms={cfg.feedback_offset_ms}: expected 0..9 (within the 10 ms cycle)")
    try:
        apply_overrides(load_scenario(cfg.scenario), list(cfg.overrides))
    except ScenarioError as exc:
        raise ConfigFileError(f"{where}: {exc}") from None


def _clip(v: float, lo: float, hi: float) -> float:
    return min(max(float(v), lo), hi)


class EcuEmulation:
    """The car's drift-mode ECU as seen from the CAN bus (clock-free: times are passed in)."""

    def __init__(self, codec: Codec, command_timeout_ns: int = 50_000_000, driver_brake_nm: float = 1500.0):
        self.rx = FrameReceiver(codec)
        self.timeout_ns = int(command_timeout_ns)
        self.driver_brake_nm = float(driver_brake_nm)
        self.values: dict[str, dict[str, float]] = {}
        self.last_ns: dict[str, int] = {}
        self.frames_ok = 0
        self.frames_rejected = 0
        self.mode = m.MODE_OFF  # applied: OFF = the driver / ESC
        self.cmd_seq = 0
        self._held_steer: float | None = None
        self.fallbacks = 0

    def on_frame(self, arbitration_id: int, data: bytes, is_extended: bool, t_ns: int) -> bool:
        try:
            name, values = self.rx.receive(arbitration_id, data, is_extended=is_extended)
        except FrameError:
            self.frames_rejected += 1
            return False
        if name not in COMMAND_FRAMES:
            return False  # another node's feedback frame (or our own echoed)
        self.values[name] = values
        self.last_ns[name] = t_ns
        self.frames_ok += 1
        return True

    def fresh(self, t_ns: int) -> bool:
        return all(n in self.last_ns and 0 <= t_ns - self.last_ns[n] <= self.timeout_ns for n in COMMAND_FRAMES)

    def apply(self, t_ns: int, steer_now_rad: float) -> tuple[float, float, float, int]:
        """(steer, engine torque, brake, applied mode) for the plant at t_ns."""
        mode = int(self.values["DRIFT_MODE_CMD"]["Mode"]) if "DRIFT_MODE_CMD" in self.values else m.MODE_OFF
        if self.fresh(t_ns) and mode in (m.MODE_ACTIVE, m.MODE_SAFE_STOP):
            self.mode = mode
            self._held_steer = None
            self.cmd_seq = int(self.values["DRIFT_MODE_CMD"]["CmdSeq"])
            return (self.values["DRIFT_STEER_CMD"]["SteerAngleCmd"],
                    self.values["DRIFT_TORQUE_CMD"]["EngineTorqueCmd"],
                    self.values["DRIFT_BRAKE_CMD"]["BrakeTorqueCmd"], mode)
        if self._held_steer is None:
            self._held_steer = float(steer_now_rad)
            if self.mode != m.MODE_OFF:
                self.fallbacks += 1
        self.mode = m.MODE_OFF
        return self._held_steer, 0.0, self.driver_brake_nm, m.MODE_OFF


def feedback_signals(x: np.ndarray, fb: m.VehicleFeedback, gear_ratio: float, ecu: EcuEmulation) -> dict[str, dict[str, float]]:
    """Signal values of the five feedback frames from the plant state and the Sensors' feedback."""
    ws = 204.75
    driver = ecu.mode == m.MODE_OFF
    return {
        "STEER_FB": {"SteerAngle": _clip(fb.steer_angle_rad, -3.2768, 3.2767),
                     "SteerRate": _clip(x[tt.S_DELTA_DOT], -32.768, 32.767), "SteerTorqueDriver": 0.0},
        "ENGINE_FB": {"EngineTorque": _clip(fb.engine_torque_nm, -3276.8, 3276.7),
                      "EngineSpeed": _clip(gear_ratio * x[tt.S_W_R], 0.0, 1310.7), "Gear": 2},
        "WHEEL_SPEEDS": {"WheelSpeedFL": _clip(fb.wheel_speed_fl_radps, -ws, ws),
                         "WheelSpeedFR": _clip(fb.wheel_speed_fr_radps, -ws, ws),
                         "WheelSpeedRL": _clip(fb.wheel_speed_rear_radps, -ws, ws),
                         "WheelSpeedRR": _clip(fb.wheel_speed_rear_radps, -ws, ws)},
        "BRAKE_FB": {"BrakeTorque": _clip(fb.brake_torque_nm, 0.0, 6553.5),
                     "BrakePressure": _clip(fb.brake_torque_nm * 2000.0, 0.0, 6553500.0),  # assumed 2 kPa/Nm
                     "DriverBraking": int(driver)},
        "VEHICLE_STATUS": {"DriftMode": ecu.mode, "DriverOverride": 0, "EscState": int(driver),
                           "CommandsAccepted": int(not driver), "CmdSeqEcho": ecu.cmd_seq % 65536},
    }


def run(cfg: SimulatorConfig, shell: Shell | None = None) -> int:
    from driftgate.estimator.frames import GeodeticOrigin
    from driftgate.simulator.ncom_emulator import NcomEmulator
    from driftgate.simulator.plant import Plant
    from driftgate.simulator.runner import initial_plant_state
    from driftgate.simulator.scenario import apply_overrides, load_scenario
    from driftgate.simulator.sensors import Sensors
    from driftgate.simulator.world import build_world

    if cfg.nice:
        try:
            os.nice(cfg.nice)
        except OSError:
            pass
    sc = apply_overrides(load_scenario(cfg.scenario), list(cfg.overrides))
    world = build_world(sc)
    plant = Plant(world.vp_plant, sc.plant, world.fmap)
    sensors = Sensors(sc.plant.sensors, np.random.default_rng([sc.sim.seed, 0x5E75]))
    x0, cmd0 = initial_plant_state(world)
    plant.reset(x0, cmd0)
    sensors.reset(float(plant.x[tt.S_W_R]))
    plant.advance(float(x0[tt.S_DELTA]), 0.0, 0.0, 0)  # compile / load the numba cache before going live
    emu = NcomEmulator(GeodeticOrigin(cfg.origin_lat_deg, cfg.origin_lon_deg, cfg.origin_alt_m))
    gear = world.vp_plant.drivetrain.drift_gear_ratio
    codec = Codec()
    sender = FrameSender(codec)
    ecu = EcuEmulation(codec, int(cfg.command_timeout_s * 1e9), cfg.driver_brake_nm)
    lock = threading.Lock()

    own = shell is None
    shell = shell or Shell(SERVICE, cfg)
    bus = None
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        if cfg.can_interface == "zenoh":
            bus = can.Bus(interface="zenoh", channel=cfg.can_channel, vehicle=cfg.vehicle, session=shell.session)
        else:
            bus = can.Bus(interface=cfg.can_interface, channel=cfg.can_channel)
        truth_pub = shell.publisher("sim/truth")

        def can_rx() -> None:
            while not shell.stop.is_set():
                try:
                    msg = bus.recv(timeout=0.1)
                except can.CanOperationError:
                    return
                if msg is None:
                    continue
                with lock:
                    ecu.on_frame(msg.arbitration_id, bytes(msg.data), msg.is_extended_id, now_ns())

        rx_thread = threading.Thread(target=can_rx, name="ecu-can-rx", daemon=True)
        rx_thread.start()

        tick_ns = 1_000_000
        per_sample = int(round(sc.sim.plant_rate_hz / sc.sim.control_rate_hz))  # 10 ticks
        k = 0
        seq = 0
        overruns = 0
        late_logged = 0
        send_errors = 0
        shell.ready()
        t0 = now_ns()
        print(f"simulator: scenario {sc.name}, NCOM -> udp {cfg.ncom_host}:{cfg.ncom_port}, "
              f"CAN {cfg.can_interface}/{cfg.can_channel}", flush=True)
        fb_phase = cfg.feedback_offset_ms % per_sample

        def send_feedback(t_s: float, x: np.ndarray) -> int:
            """The ECU's five feedback frames from the plant now; returns how many failed."""
            frames = feedback_signals(x, sensors.feedback(t_s, x), gear, ecu).items()
            return sender.send(bus, frames)[1]

        def publish_truth(t_ns: int, x: np.ndarray, seq: int) -> None:
            vx, vy = float(x[tt.S_VX]), float(x[tt.S_VY])
            V = math.hypot(vx, vy)
            truth_pub.put(m.encode(m.SimTruth(
                t_ns=t_ns, seq=seq, x_m=float(x[tt.S_X]), y_m=float(x[tt.S_Y]), psi_rad=float(x[tt.S_PSI]),
                vx_mps=vx, vy_mps=vy, yaw_rate_radps=float(x[tt.S_R]), speed_mps=V,
                beta_rad=math.atan2(vy, vx) if V > 0.5 else 0.0, omega_rear_radps=float(x[tt.S_W_R]),
                steer_angle_rad=float(x[tt.S_DELTA]), engine_torque_nm=float(x[tt.S_TAU]),
                brake_torque_nm=float(x[tt.S_TB]), mu=float(0.5 * (plant.mu[2] + plant.mu[3])),
                ecu_mode=ecu.mode)))

        woke_ns = now_ns()  # diagnosis of a late loop: was it our work or the wake-up?
        overshoot_ns = 0
        while not shell.stop.is_set():
            x = plant.x
            phase = k % per_sample
            if phase == 0:
                t_s = k * 1e-3
                ins = sensors.ins(t_s, x, plant.aux)
                if fb_phase == 0:
                    send_errors += send_feedback(t_s, x)  # the cycle before the NCOM packet
                pkt = emu.packet(k * tick_ns, ins.x_m, ins.y_m, ins.psi_rad, ins.vx_mps, ins.vy_mps,
                                 ins.yaw_rate_radps, ins.ax_mps2, ins.ay_mps2)
                try:
                    udp.sendto(pkt, (cfg.ncom_host, cfg.ncom_port))
                except OSError:
                    send_errors += 1
            if phase == fb_phase:
                if fb_phase != 0:
                    send_errors += send_feedback(k * 1e-3, x)
                seq += 1
                publish_truth(k * tick_ns, x, seq)
                shell.beat(now_ns(), note=f"t={k * 1e-3:.2f}s overruns={overruns} ecu={m.MODE_NAMES[ecu.mode]} "
                                          f"rejected={ecu.frames_rejected}")
            n = min(cfg.substep_ticks - (k % cfg.substep_ticks), per_sample - phase)  # wake at each event
            if phase < fb_phase:
                n = min(n, fb_phase - phase)
            with lock:
                steer, tau, brake, _mode = ecu.apply(now_ns(), float(x[tt.S_DELTA]))
            plant.advance(steer, tau, brake, n)
            if not np.all(np.isfinite(plant.x)):
                print("simulator: plant state became non-finite; stopping", file=sys.stderr, flush=True)
                return 1
            k += n
            target = t0 + k * tick_ns
            lag = now_ns() - target
            if lag > 20_000_000 and late_logged < 50:
                late_logged += 1
                print(f"simulator: {lag * 1e-6:.1f} ms behind real time at t={k * 1e-3:.3f} s (monotonic "
                      f"{now_ns() * 1e-9:.3f} s; this step's work {(now_ns() - woke_ns) * 1e-6:.1f} ms, the last "
                      f"wake-up {overshoot_ns * 1e-6:.1f} ms late)", flush=True)
            if lag > cfg.max_lag_s * 1e9:
                overruns += 1
                shell.deadline_misses = overruns
                t0 += lag  # re-base: the plant cannot catch up, keep real time from here
                continue
            sleep_until_ns(target, shell.stop)
            woke_ns = now_ns()
            overshoot_ns = woke_ns - target
        return 0
    finally:
        shell.stop.set()
        if bus is not None:
            bus.shutdown()
        udp.close()
        if own:
            shell.close()


def main(config_path: str) -> int:
    return service_main(config_path, SimulatorConfig, check_simulator_config, run)
