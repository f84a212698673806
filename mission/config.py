"""What the car is asked to do: the mission's configuration (track, vehicle model, controller).

A mission is everything the in-car controller, the monitor and the simulator share about the
task, and nothing about the simulated car's truth: the track to drift (`TrackConfig`), the
vehicle parameter file and mass the controller's model uses (`VehicleConfig`), and the
controller's settings (`ControllerConfig`). A simulation scenario is a mission plus a plant
(simulator/scenario.py); the controller service is configured with a mission only, so no plant
value can reach it.

Missions are msgspec structs loaded strictly from TOML (`load_mission`) or taken from
`BUILTINS`; `apply_overrides(obj, ["key=value", ...])` sets any leaf of any such struct tree by
its dotted path (the CLI's `--set`); an unknown key or a bad value raises `SettingsError` with
one line naming the key.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any, Callable, Literal, TypeVar

import msgspec


class SettingsError(ValueError):
    """A mission / scenario setting that cannot be used (one line naming the key)."""


class TrackConfig(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    kind: Literal["figure8", "circle"] = "figure8"
    radius_m: float = 22.0
    center_distance_m: float = 45.0
    beta_ref_rad: float = 0.6
    laps: int = 2
    approach_length_m: float = 90.0
    drift_speed_mps: float = 0.0  # 0: from the drift-equilibrium solver
    grip_mu: float = 0.7  # speed limit on non-drift segments: V <= sqrt(grip_mu*g/|kappa|)


class VehicleConfig(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    params_file: str = ""  # empty: the built-in AMG file
    mass_kg: float = 0.0  # 0: as in the parameter file (nominal, controller's model)


class ControllerConfig(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    kind: Literal["auto", "stanley"] = "auto"  # auto: the drift controller when available
    predictor: bool = True
    brake: bool = True
    dw_constraint: bool = True
    # the predictor's horizon (controller/predictor.py): the paper's empirical 170 ms on its car; on
    # this plant (the worst-case model offsets) the re-run ablation over seeds 0-15 of figure8 is best
    # at 200 ms, near the mean of the steering's 140 and the engine's 280 ms latency (the paper's rule:
    # the horizon approximates the mean actuator latency); README "What moved" has the grid
    horizon_s: float = 0.20
    # the predictor's integration (controller/predictor.py "Adaptive step"): "adaptive" spans two
    # 10 ms samples per Heun step where the rear axle's speed is not stiff (the drift: 20 model
    # evaluations a step and two of its rear axle instead of 40; a model with the latency sweep's
    # ideal actuators keeps the fixed step), "fixed" one sample per step everywhere
    predictor_step: Literal["adaptive", "fixed"] = "adaptive"
    mu_model: float = 1.0  # friction the controller assumes (a prior: the estimate takes over)
    # the friction-adaptive reference (controller/reference_adapt.py): V_ref re-planned from the
    # controller's own friction estimate
    adapt_reference: bool = True
    # "known": the surface is the prior mu_model (launch and entry planned on it); "unknown": the
    # launch and entry are planned on the conservative mu_launch and the plan rises as the
    # estimator learns the surface during the entry
    surface: Literal["known", "unknown"] = "known"
    mu_launch: float = 0.75
    # the controller's actuator model: the identified AMG actuators, or ideal ones (experiments
    # with ideal simulated actuators set this openly, e.g. the latency sweep)
    actuator_model: Literal["identified", "ideal"] = "identified"
    extra_latency_s: float = 0.0  # dead time the controller's model adds to every actuator
    # a drift being lost is given up for grip and a stop (controller/recovery.py); false: ABORT
    # (the gateway's safe stop) at the recoverable bounds, as before the recovery existed
    recovery: bool = True


class MissionConfig(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    name: str = "figure8"
    description: str = ""
    track: TrackConfig = TrackConfig()
    vehicle: VehicleConfig = VehicleConfig()
    controller: ControllerConfig = ControllerConfig()


CIRCLE10_TRACK = TrackConfig(kind="circle", radius_m=10.0, laps=3, approach_length_m=45.0)

BUILTINS: dict[str, MissionConfig] = {
    "figure8": MissionConfig(
        name="figure8", description="Paper figure-eight: R 22 m, centres 45 m, beta_ref 0.6 rad, 2 laps"),
    "circle10": MissionConfig(
        name="circle10", description="10 m circle drift (paper Fig. 6), 3 laps", track=CIRCLE10_TRACK),
}


# ---------------------------------------------------------------------------------------------
# Generic settings machinery (missions here, scenarios in simulator/scenario.py)
# ---------------------------------------------------------------------------------------------
S = TypeVar("S", bound=msgspec.Struct)


def leaf_types(obj: msgspec.Struct, prefix: str = "") -> dict[str, Any]:
    """Every dotted leaf key of a struct tree and its type."""
    out: dict[str, Any] = {}
    for f in msgspec.structs.fields(type(obj)):
        val = getattr(obj, f.name)
        key = f"{prefix}{f.name}"
        if isinstance(val, msgspec.Struct):
            out.update(leaf_types(val, key + "."))
        else:
            out[key] = f.type
    return out


def leaf_values(obj: msgspec.Struct, prefix: str = "") -> dict[str, Any]:
    """Every dotted leaf key of a struct tree and its value."""
    out: dict[str, Any] = {}
    for f in msgspec.structs.fields(type(obj)):
        val = getattr(obj, f.name)
        if isinstance(val, msgspec.Struct):
            out.update(leaf_values(val, f"{prefix}{f.name}."))
        else:
            out[f"{prefix}{f.name}"] = val
    return out


def type_name(typ: Any) -> str:
    args = getattr(typ, "__args__", None)
    if args:
        return "one of " + "|".join(str(a) for a in args)
    return getattr(typ, "__name__", str(typ))


def parse_value(key: str, typ: Any, text: str) -> Any:
    t = text.strip()
    try:
        if typ is bool:
            low = t.lower()
            if low in ("1", "true", "on", "yes"):
                return True
            if low in ("0", "false", "off", "no"):
                return False
            raise ValueError
        if typ is int:
            return int(t)
        if typ is float:
            v = float(t)
            if not math.isfinite(v):
                raise ValueError
            return v
        if typ is str:
            return t
        return msgspec.convert(t, typ)  # Literal[...] enums
    except (ValueError, msgspec.ValidationError):
        raise SettingsError(f"--set {key}={text}: not a valid {type_name(typ)}") from None


def replace_path(obj: Any, path: list[str], value: Any) -> Any:
    if len(path) == 1:
        return msgspec.structs.replace(obj, **{path[0]: value})
    child = getattr(obj, path[0])
    return msgspec.structs.replace(obj, **{path[0]: replace_path(child, path[1:], value)})


def apply_overrides(obj: S, assignments: list[str], validate: Callable[[S], None] | None = None,
                    keys_hint: str = "`driftgate scenarios --keys`") -> S:
    """`obj` with each "key=value" applied (dotted leaf keys), then `validate`d."""
    keys = leaf_types(obj)
    for item in assignments:
        if "=" not in item:
            raise SettingsError(f"--set {item!r}: expected key=value")
        key, text = item.split("=", 1)
        key = key.strip()
        if key not in keys:
            raise SettingsError(f"--set {key}: unknown key (see {keys_hint})")
        obj = replace_path(obj, key.split("."), parse_value(key, keys[key], text))
    if validate is not None:
        validate(obj)
    return obj


def check_ranges(values: dict[str, Any], ranges: dict[str, tuple[float, float]]) -> None:
    for key, (lo, hi) in ranges.items():
        if key in values and not (lo <= values[key] <= hi):
            raise SettingsError(f"{key}={values[key]}: out of range [{lo}, {hi}]")


def load_toml_struct(path: Path, typ: type[S], what: str) -> S:
    try:
        raw = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise SettingsError(f"{what} file {path}: {exc}") from exc
    raw.setdefault("name", path.stem)
    try:
        return msgspec.convert(raw, typ)
    except msgspec.ValidationError as exc:
        raise SettingsError(f"{what} file {path}: {exc}") from exc


# ---------------------------------------------------------------------------------------------
# Missions
# ---------------------------------------------------------------------------------------------
MISSION_RANGES: dict[str, tuple[float, float]] = {
    "track.radius_m": (3.0, 500.0),
    "track.center_distance_m": (0.0, 2000.0),
    "track.beta_ref_rad": (0.0, 1.0),
    "track.laps": (1, 50),
    "track.approach_length_m": (20.0, 1000.0),
    "track.drift_speed_mps": (0.0, 40.0),
    "track.grip_mu": (0.1, 1.5),
    "vehicle.mass_kg": (0.0, 5000.0),
    "controller.horizon_s": (0.0, 0.5),
    "controller.mu_model": (0.2, 1.5),
    "controller.mu_launch": (0.2, 1.5),
    "controller.extra_latency_s": (0.0, 0.5),
}


def validate_mission_parts(track: TrackConfig, vehicle: VehicleConfig, controller: ControllerConfig) -> None:
    """The checks of a mission's sections (shared with scenarios, which embed them)."""
    values = {**leaf_values(track, "track."), **leaf_values(vehicle, "vehicle."),
              **leaf_values(controller, "controller.")}
    check_ranges(values, MISSION_RANGES)
    if track.kind == "figure8" and track.center_distance_m <= 2.0 * track.radius_m:
        raise SettingsError(
            f"track.center_distance_m={track.center_distance_m}: must exceed 2*track.radius_m "
            f"({2 * track.radius_m}) for clothoid transitions")
    if track.kind == "figure8" and track.approach_length_m <= track.center_distance_m + 0.5:
        raise SettingsError(
            f"track.approach_length_m={track.approach_length_m}: the figure-eight's return runs back along "
            f"the approach, which must be longer than track.center_distance_m + 0.5 ({track.center_distance_m + 0.5})")
    if vehicle.mass_kg != 0.0 and vehicle.mass_kg < 500.0:
        raise SettingsError(f"vehicle.mass_kg={vehicle.mass_kg}: out of range [500, 5000] (0 = nominal)")
    if vehicle.params_file and not Path(vehicle.params_file).exists():
        raise SettingsError(f"vehicle.params_file={vehicle.params_file}: no such file")


def validate_mission(mc: MissionConfig) -> None:
    validate_mission_parts(mc.track, mc.vehicle, mc.controller)


def load_mission(name_or_file: str) -> MissionConfig:
    """A built-in mission by name, or a mission TOML file (sections track, vehicle, controller)."""
    if name_or_file in BUILTINS:
        return BUILTINS[name_or_file]
    p = Path(name_or_file)
    if p.suffix != ".toml" or not p.exists():
        known = ", ".join(sorted(BUILTINS))
        raise SettingsError(f"mission {name_or_file!r}: not a built-in ({known}) nor an existing .toml file")
    mc = load_toml_struct(p, MissionConfig, "mission")
    validate_mission(mc)
    return mc


def mission_with_overrides(name_or_file: str, overrides: list[str]) -> MissionConfig:
    return apply_overrides(load_mission(name_or_file), list(overrides), validate_mission,
                           keys_hint="the mission's sections track, vehicle, controller")
