"""Scenarios: a mission (what the car is asked to do, mission/config.py) driven on a plant.

A scenario is a tree of msgspec structs: the mission's sections track, vehicle and controller,
and the simulation's own sections plant and sim. Built-ins live in BUILTINS; a TOML file with the
same sections can be given instead. `--set key=value` overrides any leaf by its dotted path;
unknown keys and values of the wrong type or out of range raise ScenarioError with one line
naming the key (the CLI turns it into exit status 2).

`Scenario.mission()` is all the controller is given: the plant sections never reach it. An
experiment may match the controller to the plant openly (`sim.controller_knows_latency`: the
controller's horizon and latency model follow `plant.extra_latency_s`, as the latency sweep does);
that link is resolved here, in the open, not inside the controller.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import msgspec

from driftgate.mission import config as mcfg
from driftgate.mission.config import ControllerConfig, MissionConfig, SettingsError, TrackConfig, VehicleConfig

from .friction import SurfaceConfig

ScenarioError = SettingsError  # the CLI catches one error type for missions and scenarios


class UncertaintyConfig(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """Plant-vs-model parameter mismatch: the plant's value = nominal * scale.

    The `*_scale` values are the worst case within a plausible range (paper §IV-A:
    "several parameters set to worst-case values within their plausible range");
    `random` adds a seeded uniform perturbation of +-random_frac on top.
    """

    mass_scale: float = 1.05  # extra fuel/driver/instrumentation
    yaw_inertia_scale: float = 1.10
    cg_shift_rear_m: float = 0.04  # CG further back: less rear load margin
    cg_height_scale: float = 1.10
    cornering_stiffness_scale: float = 0.90  # worn/hot tyres
    random_frac: float = 0.0


class SensorConfig(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    ins_rate_hz: float = 100.0
    pos_noise_m: float = 0.02  # RT3000 with RTK: 1 cm CEP class
    vel_noise_mps: float = 0.014  # 0.05 km/h RMS
    yaw_noise_rad: float = 0.0017  # 0.1 deg
    rate_noise_radps: float = 0.0005
    acc_noise_mps2: float = 0.05
    # where the INS sits relative to the CG (ISO body axes): the emulated RT3000 measures there, and
    # the estimator is configured with the same calibration (a car's is measured, not estimated)
    ins_lever_arm_x_m: float = 0.0
    ins_lever_arm_y_m: float = 0.0
    wheel_speed_delay_s: float = 0.03  # rear wheel speed over the vehicle CAN
    wheel_speed_lsb_radps: float = 0.01
    # scales every INS noise above (position, velocity, heading, rate, acceleration): robustness
    # sweeps over a worse INS (issue 9: x1-2)
    noise_scale: float = 1.0

    def scaled(self) -> "SensorConfig":
        """The configuration with noise_scale applied to each noise (noise_scale 1 after)."""
        k = self.noise_scale
        if k == 1.0:
            return self
        return msgspec.structs.replace(self, pos_noise_m=self.pos_noise_m * k, vel_noise_mps=self.vel_noise_mps * k,
                                       yaw_noise_rad=self.yaw_noise_rad * k, rate_noise_radps=self.rate_noise_radps * k,
                                       acc_noise_mps2=self.acc_noise_mps2 * k, noise_scale=1.0)


class PlantConfig(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    mu: float = 1.0  # scales the whole friction map
    surface: Literal["mixed", "uniform"] = "mixed"
    engine_rate_scale: float = 1.0  # scales the engine torque-rate limits
    extra_latency_s: float = 0.0  # synthetic dead time added to steering, engine and brake
    # the steering's dead time against the identified 140 ms (robustness sweeps: +-0.02 s); the
    # controller's model keeps its own
    steer_dead_time_offset_s: float = 0.0
    # the plant's mass [kg] (0: the mission's vehicle times uncertainty.mass_scale); the
    # controller's model keeps the mission's vehicle.mass_kg
    mass_kg: float = 0.0
    ideal_actuators: bool = False  # no dead time, no PT2, no rate limits (latency sweeps)
    integrator: Literal["rk4", "dopri"] = "rk4"
    worst_case: bool = True  # apply `uncertainty`; false: plant == controller model
    uncertainty: UncertaintyConfig = UncertaintyConfig()
    sensors: SensorConfig = SensorConfig()
    surface_patches: SurfaceConfig = SurfaceConfig()
    # a step in friction: from this simulated time on (0: never) the whole surface is scaled by
    # mu_step_to / mu (a uniform surface becomes mu_step_to)
    mu_step_at_s: float = 0.0
    mu_step_to: float = 0.75


class SimConfig(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    seed: int = 0
    start: Literal["standstill", "drift"] = "standstill"
    max_time_s: float = 0.0  # 0: long enough for the whole manoeuvre
    plant_rate_hz: float = 1000.0
    control_rate_hz: float = 100.0
    # the experiment matches the controller to the plant's synthetic latency (latency sweep):
    # controller.horizon_s := plant.extra_latency_s (to 10 ms) and controller.extra_latency_s :=
    # plant.extra_latency_s, set in Scenario.mission()
    controller_knows_latency: bool = False
    # the operator (the supervisor of `up --sim`, a script in `driftgate sim`): ARM at this
    # simulated time, then ACTIVATE every 0.1 s until the gateway is ACTIVE
    arm_at_s: float = 0.2
    # the ECU's feedback cycle (five frames) runs this long after each INS sample
    feedback_offset_ms: int = 5
    # the safety driver takes over at driver_event_at_s and keeps at it (simulator/car.py): "override"
    # (the ECU's own switch), "brake" (the pedal), "steer" (driver_steer_torque_nm on the wheel)
    driver_event: Literal["none", "override", "brake", "steer"] = "none"
    driver_event_at_s: float = 0.0
    driver_steer_torque_nm: float = 5.0
    # fault injection: the ECU's feedback cycle stops from this simulated time on (0: never)
    feedback_dropout_at_s: float = 0.0
    # fault injection: the INS solution degrades to SPS with 4 satellites from then on (0: never)
    ins_degrade_at_s: float = 0.0
    # fault injection: the INS stops sending (its NCOM stream, UDP) from then on (0: never)
    ins_dropout_at_s: float = 0.0
    # a start in the drift (start = "drift") perturbed away from the steady state (recovery tests):
    # the sideslip and yaw rate this much beyond the equilibrium's magnitude (in its direction),
    # the speed this much above it; the wheel speed keeps the equilibrium's slip
    start_beta_offset_rad: float = 0.0
    start_yaw_rate_offset_radps: float = 0.0
    start_speed_offset_mps: float = 0.0


class Scenario(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    name: str = "figure8"
    description: str = ""
    track: TrackConfig = TrackConfig()
    vehicle: VehicleConfig = VehicleConfig()
    plant: PlantConfig = PlantConfig()
    controller: ControllerConfig = ControllerConfig()
    sim: SimConfig = SimConfig()

    def mission(self) -> MissionConfig:
        """What the controller is given: the mission sections, with the experiment's open links
        to the plant resolved (`sim.controller_knows_latency`)."""
        c = self.controller
        if self.sim.controller_knows_latency:
            lat = self.plant.extra_latency_s
            c = msgspec.structs.replace(c, horizon_s=round(lat, 2), extra_latency_s=lat)
        return MissionConfig(name=self.name, description=self.description, track=self.track,
                             vehicle=self.vehicle, controller=c)


def _from_mission(m: MissionConfig, **kw: Any) -> Scenario:
    return Scenario(name=kw.pop("name", m.name), description=kw.pop("description", m.description),
                    track=m.track, vehicle=m.vehicle, controller=kw.pop("controller", m.controller), **kw)


# The paper's experiments (goh-baseline, circle10-nopred, figure8-nobrake, latency) run without
# driftgate's recovery (controller/recovery.py), as the paper's controller: their spin-outs are
# the result they reproduce.
_FIG8 = mcfg.BUILTINS["figure8"]
_C10 = mcfg.BUILTINS["circle10"]


BUILTINS: dict[str, Scenario] = {
    "figure8": _from_mission(
        _FIG8, description="Paper figure-eight: R 22 m, centres 45 m, beta_ref 0.6 rad, 2 laps, worst-case plant"),
    "circle10": _from_mission(_C10, description="10 m circle drift (paper Fig. 6), 3 laps, worst-case plant"),
    "goh-baseline": _from_mission(
        _FIG8, name="goh-baseline",
        description="figure8 with the paper's adapted Goh baseline: predictor and brake control off",
        controller=ControllerConfig(predictor=False, brake=False, recovery=False)),
    "circle10-nopred": _from_mission(
        _C10, name="circle10-nopred",
        description="circle10 without the predictor: the sideslip oscillation grows until spin-out (paper Fig. 6)",
        controller=ControllerConfig(predictor=False, recovery=False)),
    "figure8-nobrake": _from_mission(
        _FIG8, name="figure8-nobrake", description="figure8 without brake velocity control (paper Figs. 7-8)",
        controller=ControllerConfig(brake=False, recovery=False)),
    "latency": _from_mission(
        _C10, name="latency",
        description="circle10 with ideal actuators + a synthetic dead time (plant.extra_latency_s); the controller "
        "models ideal actuators and its horizon = latency (paper Fig. 6; sweep plant.extra_latency_s x "
        "controller.predictor)",
        plant=PlantConfig(ideal_actuators=True),
        controller=ControllerConfig(actuator_model="ideal", recovery=False),
        sim=SimConfig(controller_knows_latency=True)),
    "grip60": _from_mission(
        _FIG8, name="grip60",
        description="60 s of grip driving on the figure-eight (3 laps) with the Stanley controller only",
        controller=ControllerConfig(kind="stanley"), sim=SimConfig(max_time_s=60.0)),
}
BUILTINS["circle10-mustep"] = _from_mission(
    _C10, name="circle10-mustep",
    description="circle10 on a uniform mu 1.0 that steps to 0.75 halfway round the first drift lap (t = 11 s): "
    "the friction-adaptive reference follows the estimate",
    plant=PlantConfig(surface="uniform", mu=1.0, mu_step_at_s=11.0, mu_step_to=0.75))
BUILTINS["grip60"] = msgspec.structs.replace(BUILTINS["grip60"], track=msgspec.structs.replace(_FIG8.track, laps=3))


# ---------------------------------------------------------------------------
# loading and overrides
# ---------------------------------------------------------------------------
def load_scenario(name_or_file: str) -> Scenario:
    if name_or_file in BUILTINS:
        return BUILTINS[name_or_file]
    p = Path(name_or_file)
    if not p.suffix == ".toml" or not p.exists():
        known = ", ".join(sorted(BUILTINS))
        raise ScenarioError(f"scenario {name_or_file!r}: not a built-in ({known}) nor an existing .toml file")
    sc = mcfg.load_toml_struct(p, Scenario, "scenario")
    validate(sc)
    return sc


def override_keys(sc: Scenario | None = None) -> dict[str, Any]:
    """Every overridable dotted key and its type."""
    return mcfg.leaf_types(sc or Scenario())


def apply_overrides(sc: Scenario, assignments: list[str]) -> Scenario:
    return mcfg.apply_overrides(sc, assignments, validate)


_RANGES: dict[str, tuple[float, float]] = {
    "plant.mu": (0.2, 1.5),
    "plant.engine_rate_scale": (0.1, 10.0),
    "plant.extra_latency_s": (0.0, 0.5),
    "plant.steer_dead_time_offset_s": (-0.1, 0.3),
    "plant.mass_kg": (0.0, 4000.0),
    "plant.sensors.noise_scale": (0.0, 10.0),
    "plant.mu_step_at_s": (0.0, 3600.0),
    "plant.mu_step_to": (0.2, 1.5),
    "sim.max_time_s": (0.0, 3600.0),
    "sim.seed": (0, 2**31 - 1),
    "sim.plant_rate_hz": (1000.0, 1000.0),
    "sim.control_rate_hz": (100.0, 100.0),
    "sim.arm_at_s": (0.0, 60.0),
    "sim.feedback_offset_ms": (0, 9),
    "sim.driver_event_at_s": (0.0, 3600.0),
    "sim.driver_steer_torque_nm": (-327.68, 327.67),
    "sim.feedback_dropout_at_s": (0.0, 3600.0),
    "sim.ins_degrade_at_s": (0.0, 3600.0),
    "sim.ins_dropout_at_s": (0.0, 3600.0),
    "sim.start_beta_offset_rad": (-1.0, 1.0),
    "sim.start_yaw_rate_offset_radps": (-2.0, 2.0),
    "sim.start_speed_offset_mps": (-5.0, 5.0),
    "plant.sensors.ins_lever_arm_x_m": (-5.0, 5.0),
    "plant.sensors.ins_lever_arm_y_m": (-5.0, 5.0),
    "plant.uncertainty.random_frac": (0.0, 0.3),
}


def validate(sc: Scenario) -> None:
    mcfg.validate_mission_parts(sc.track, sc.vehicle, sc.controller)
    mcfg.check_ranges(mcfg.leaf_values(sc), _RANGES)
