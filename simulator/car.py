"""The car in simulation, as the in-car software sees it from its wires (pure, clock-free).

`SimCar` is the plant (simulator/plant.py) with what surrounds it on the real car:

- the INS: the sensor model (simulator/sensors.py: noise, quantisation) sampled at the INS rate
  and encoded by the OxTS emulation into real 72-byte NCOM packets (simulator/ncom_emulator.py);
- the drift-mode ECU on the CAN bus (`EcuEmulation`): it decodes the gateway's command frames
  with the DBC (CRC and alive counter checked, a bad frame rejected) and applies the set-points
  while DRIFT_MODE_CMD says ACTIVE or SAFE_STOP and every command frame is fresher than its
  timeout; otherwise the driver takes over (engine torque 0, brake `driver_brake_nm`, steering
  held where it is);
- the safety driver, when the scenario injects one (`sim.driver_event` at `sim.driver_event_at_s`,
  held from then on): "override" (the ECU leaves drift mode itself and reports DriverOverride),
  "brake" (the pedal: DriverBraking, and at least `driver_brake_nm` on the brakes whatever the
  command) or "steer" (a hand on the wheel: SteerTorqueDriver = `sim.driver_steer_torque_nm`;
  the rack still follows the command, as an EPS in position control does);
- the ECU's feedback cycle: STEER_FB, ENGINE_FB, WHEEL_SPEEDS, BRAKE_FB and VEHICLE_STATUS
  (last: it closes the cycle), with the rear wheel speed delayed as on the vehicle CAN;
- the ground truth of one control period (`truth`): the state at the INS sample and the
  set-points the ECU applies from then on.

The lockstep simulator (simulator/runner.py) and the simulator service (simulator/service.py)
drive the same object; only how time passes and how the bytes travel differ.
"""

from __future__ import annotations

import math

import numpy as np

from driftgate.bus import messages as m
from driftgate.estimator.frames import GeodeticOrigin
from driftgate.gateway.codec import Codec, FrameError, FrameReceiver
from driftgate.vehicle import two_track as tt

from .ecu_frames import FeedbackEncoder
from .ncom_emulator import NcomEmulator, NcomEmulatorConfig
from .plant import Plant
from .sensors import Sensors

COMMAND_FRAMES = ("DRIFT_MODE_CMD", "DRIFT_STEER_CMD", "DRIFT_TORQUE_CMD", "DRIFT_BRAKE_CMD")
# Track-frame origin shared by the OxTS emulation and the estimator (any fixed point will do for
# the simulation; on the car the estimator's config gives the real one).
DEFAULT_ORIGIN = GeodeticOrigin(48.1351, 11.5820, 520.0)


DRIVER_EVENTS = ("none", "override", "brake", "steer")


class EcuEmulation:
    """The car's drift-mode ECU as seen from the CAN bus (clock-free: times are passed in)."""

    def __init__(self, codec: Codec, command_timeout_ns: int = 50_000_000, driver_brake_nm: float = 1500.0,
                 driver_event: str = "none", driver_event_at_ns: int = 0, driver_steer_torque_nm: float = 5.0):
        if driver_event not in DRIVER_EVENTS:
            raise ValueError(f"driver event {driver_event!r}: expected one of {DRIVER_EVENTS}")
        self.driver_event = driver_event
        self.driver_event_at_ns = int(driver_event_at_ns)
        self.driver_steer_torque_nm = float(driver_steer_torque_nm)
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
        last = self.last_ns
        if len(last) < len(COMMAND_FRAMES):
            return False
        for n in COMMAND_FRAMES:
            age = t_ns - last[n]
            if age < 0 or age > self.timeout_ns:
                return False
        return True

    @property
    def requested_mode(self) -> int:
        return int(self.values["DRIFT_MODE_CMD"]["Mode"]) if "DRIFT_MODE_CMD" in self.values else m.MODE_OFF

    @property
    def controller_mode(self) -> int:
        return int(self.values["DRIFT_MODE_CMD"]["CtrlMode"]) if "DRIFT_MODE_CMD" in self.values else 0

    def driver(self, t_ns: int) -> str:
        """The safety driver's input at t_ns (the scenario's time): one of DRIVER_EVENTS, "none"
        before the event."""
        return self.driver_event if self.driver_event != "none" and t_ns >= self.driver_event_at_ns else "none"

    def apply(self, t_ns: int, steer_now_rad: float, driver: str = "none") -> tuple[float, float, float, int]:
        """(steer, engine torque, brake, applied mode) for the plant at t_ns (the ECU's clock;
        `driver`: what the safety driver does now, `driver(t)` on the scenario's time)."""
        mode = self.requested_mode
        if self.fresh(t_ns) and mode in (m.MODE_ACTIVE, m.MODE_SAFE_STOP) and driver != "override":
            self.mode = mode
            self._held_steer = None
            self.cmd_seq = int(self.values["DRIFT_MODE_CMD"]["CmdSeq"])
            brake = self.values["DRIFT_BRAKE_CMD"]["BrakeTorqueCmd"]
            if driver == "brake":  # the pedal adds to the command: at least the driver's brake
                brake = max(brake, self.driver_brake_nm)
            return (self.values["DRIFT_STEER_CMD"]["SteerAngleCmd"],
                    self.values["DRIFT_TORQUE_CMD"]["EngineTorqueCmd"], brake, mode)
        if self._held_steer is None:
            self._held_steer = float(steer_now_rad)
            if self.mode != m.MODE_OFF:
                self.fallbacks += 1
        self.mode = m.MODE_OFF
        return self._held_steer, 0.0, self.driver_brake_nm, m.MODE_OFF


def feedback_signals(x: np.ndarray, fb: tuple[float, ...], gear_ratio: float,
                     ecu: EcuEmulation, act: str = "none") -> dict[str, dict[str, float]]:
    """Signal values of the five feedback frames from the plant state and the sensors' feedback
    sample (Sensors.feedback_sample), clipped to the DBC ranges. The driver's signals report only
    what the safety driver does (`EcuEmulation.driver`); the brake the car gets when nothing
    commands it is the ESC's hold (EscState). The car runs the same in one numba call
    (simulator/ecu_frames.py); this is its reference (a test compares both)."""
    steer, tau, brake, w_rear, w_fl, w_fr = fb
    ws = 204.75
    w_rear = min(max(w_rear, -ws), ws)
    driver = ecu.mode == m.MODE_OFF
    brake = min(max(brake, 0.0), 6553.5)
    torque = min(max(ecu.driver_steer_torque_nm, -327.68), 327.67) if act == "steer" else 0.0
    return {
        "STEER_FB": {"SteerAngle": min(max(steer, -3.2768), 3.2767),
                     "SteerRate": min(max(float(x[tt.S_DELTA_DOT]), -32.768), 32.767), "SteerTorqueDriver": torque},
        "ENGINE_FB": {"EngineTorque": min(max(tau, -3276.8), 3276.7),
                      "EngineSpeed": min(max(gear_ratio * float(x[tt.S_W_R]), 0.0), 1310.7), "Gear": 2},
        "WHEEL_SPEEDS": {"WheelSpeedFL": min(max(w_fl, -ws), ws), "WheelSpeedFR": min(max(w_fr, -ws), ws),
                         "WheelSpeedRL": w_rear, "WheelSpeedRR": w_rear},
        "BRAKE_FB": {"BrakeTorque": brake, "BrakePressure": min(brake * 2000.0, 6553500.0),  # assumed 2 kPa/Nm
                     "DriverBraking": int(act == "brake")},
        "VEHICLE_STATUS": {"DriftMode": ecu.mode, "DriverOverride": int(act == "override"), "EscState": int(driver),
                           "CommandsAccepted": int(not driver), "CmdSeqEcho": ecu.cmd_seq % 65536},
    }


class SimCar:
    """Plant + INS + ECU of one scenario's world (simulator/world.py)."""

    def __init__(self, world, *, codec: Codec | None = None, origin: GeodeticOrigin = DEFAULT_ORIGIN,
                 command_timeout_ns: int = 50_000_000, driver_brake_nm: float = 1500.0):
        from .runner import initial_plant_state

        sc = world.scenario
        self.plant = Plant(world.vp_plant, sc.plant, world.fmap)
        self.sensors = Sensors(sc.plant.sensors.scaled(), np.random.default_rng([sc.sim.seed, 0x5E75]))
        x0, cmd0 = initial_plant_state(world)
        self.plant.reset(x0, cmd0)
        self.sensors.reset(float(self.plant.x[tt.S_W_R]))
        degrade = int(round(sc.sim.ins_degrade_at_s * 1e9)) if sc.sim.ins_degrade_at_s > 0 else -1
        self.ncom = NcomEmulator(origin, NcomEmulatorConfig(degrade_at_ns=degrade))
        self.codec = codec or Codec()
        self.feedback_encoder = FeedbackEncoder(self.codec)
        self.ecu = EcuEmulation(self.codec, command_timeout_ns, driver_brake_nm, driver_event=sc.sim.driver_event,
                                driver_event_at_ns=int(round(sc.sim.driver_event_at_s * 1e9)),
                                driver_steer_torque_nm=sc.sim.driver_steer_torque_nm)
        self.gear = world.vp_plant.drivetrain.drift_gear_ratio
        self.feedback_dropout_ns = int(round(sc.sim.feedback_dropout_at_s * 1e9))
        self.ins_dropout_ns = int(round(sc.sim.ins_dropout_at_s * 1e9))
        self.set_points = (float(x0[tt.S_DELTA]), 0.0, float(driver_brake_nm))
        self.wheel_meas = 0.0  # rear wheel speed of the last feedback cycle
        self.truth_seq = 0
        self.nfev_ticks = 0

    @property
    def x(self) -> np.ndarray:
        return self.plant.x

    # --- the INS --------------------------------------------------------------------------------
    def ncom_packet(self, t_ns: int) -> bytes:
        """The INS sample at t_ns as the 72 NCOM bytes the RT3000 would send; b"" (nothing sent)
        once the scenario's INS dropout began (`sim.ins_dropout_at_s`)."""
        p = self.plant
        pkt = self.ncom.ins_packet(t_ns, self.sensors, p.x, p.aux)  # = packet_enu(t_ns, *sensors.ins_sample(...))
        return b"" if self.ins_dropout_ns and t_ns >= self.ins_dropout_ns else pkt

    # --- the ECU --------------------------------------------------------------------------------
    def feedback_frames(self, t_ns: int) -> list[tuple[int, bytes]]:
        """The ECU's feedback cycle at t_ns: five encoded frames, VEHICLE_STATUS last (none once
        the scenario's feedback dropout began: `sim.feedback_dropout_at_s`)."""
        if self.feedback_dropout_ns and t_ns >= self.feedback_dropout_ns:
            return []
        x = self.plant.x
        ecu, enc = self.ecu, self.feedback_encoder
        frames = enc.encode(x, self.sensors.feedback_sample(x), self.gear, ecu.mode, ecu.cmd_seq,
                            ecu.driver(t_ns), ecu.driver_steer_torque_nm)
        self.wheel_meas = float(enc.vals[2, 2])  # WHEEL_SPEEDS.WheelSpeedRL
        return frames

    @property
    def encode_errors(self) -> int:
        """Feedback frames the ECU could not encode (counted by its encoder)."""
        return self.feedback_encoder.errors

    def on_frame(self, arbitration_id: int, data: bytes, is_extended: bool, t_ns: int) -> bool:
        return self.ecu.on_frame(arbitration_id, data, is_extended, t_ns)

    def apply(self, t_ns: int, t_sim_ns: int | None = None) -> tuple[float, float, float]:
        """The ECU decides what the actuators get from t_ns (its clock) on, held until the next
        call; `t_sim_ns`: the scenario's time (the safety driver's), t_ns when None."""
        ecu = self.ecu
        driver = ecu.driver(t_ns if t_sim_ns is None else t_sim_ns)
        steer, tau, brake, _mode = ecu.apply(t_ns, float(self.plant.x[tt.S_DELTA]), driver)
        self.set_points = (float(steer), float(tau), float(brake))
        return self.set_points

    # --- the plant ------------------------------------------------------------------------------
    def advance(self, n_ticks: int, outputs: bool = True) -> None:
        """The plant n_ticks on with the set-points; `outputs`: its loads and forces evaluated at the
        end (what the INS packet and the truth read; Plant.advance)."""
        steer, tau, brake = self.set_points
        self.plant.advance(steer, tau, brake, n_ticks, outputs)

    def finite(self) -> bool:
        """The plant's state is finite (checked by the plant's integration, plant.advance_ticks)."""
        return self.plant.finite

    def truth(self, t_ns: int) -> m.SimTruth:
        """Ground truth of the control period starting at t_ns (call after `apply`)."""
        p = self.plant
        x, aux = p.x.tolist(), p.aux.tolist()  # Python floats: the same values, cheaper to read
        vx, vy = x[tt.S_VX], x[tt.S_VY]
        V = math.hypot(vx, vy)
        steer, tau, brake = self.set_points
        ecu = self.ecu
        self.truth_seq += 1
        mu = p.mu
        return m.SimTruth(
            t_ns=int(t_ns), seq=self.truth_seq, x_m=x[tt.S_X], y_m=x[tt.S_Y],
            psi_rad=x[tt.S_PSI], vx_mps=vx, vy_mps=vy, yaw_rate_radps=x[tt.S_R], speed_mps=V,
            beta_rad=math.atan2(vy, vx) if V > 0.5 else 0.0, omega_rear_radps=x[tt.S_W_R],
            omega_rear_meas_radps=float(self.wheel_meas), steer_angle_rad=x[tt.S_DELTA],
            engine_torque_nm=x[tt.S_TAU], brake_torque_nm=x[tt.S_TB], steer_cmd_rad=steer,
            engine_torque_cmd_nm=tau, brake_cmd_nm=brake, ax_mps2=aux[tt.A_AX], ay_mps2=aux[tt.A_AY],
            fz_rl_n=aux[tt.A_FZ0 + 2], fz_rr_n=aux[tt.A_FZ0 + 3],
            mu=float(0.5 * (mu[2] + mu[3])), ecu_mode=int(ecu.mode), gateway_mode=int(ecu.requested_mode),
            controller_mode=int(ecu.controller_mode))
