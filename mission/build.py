"""A mission's world as the controller sees it: its vehicle model, the reference trajectory and
the drift equilibrium they are planned on (pure construction, no stepping, no plant).

`build_mission(MissionConfig)` is what the controller service, the monitor and the simulator
all call; the simulator adds the plant (simulator/world.py) and never feeds its truth back here.

Building solves the drift equilibria (scipy) and integrates the path: ~0.3 s, plus ~0.4 s to
import scipy. The result is kept on disk (`~/.cache/driftgate/missions/`, `DRIFTGATE_CACHE_DIR`
overrides, `DRIFTGATE_NO_CACHE=1` skips it), keyed by the mission's configuration and a hash of
every source and data file it depends on (mission/, vehicle/ and the parameter and tyre files),
like numba's cache: an edit to any of them builds afresh. The cache holds data only (arrays in
.npz, everything else as JSON: no pickle), and a cached mission equals a fresh one bit for bit
(tested).
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
from pathlib import Path

import msgspec
import numpy as np

from driftgate.vehicle.equilibrium import DriftEquilibrium, NoEquilibrium, drift_equilibrium, two_track_steady_state
from driftgate.vehicle.params import VehicleParams, load_params

from . import trajectory as trj
from .config import MissionConfig


class Mission(msgspec.Struct):
    config: MissionConfig
    vp_model: VehicleParams  # what the controller believes
    traj: trj.Trajectory
    equilibrium: DriftEquilibrium | None  # at the track's radius and sideslip, controller.mu_model
    # the drift equilibrium speed of the track's circle over surface friction: [[mu...], [V_eq...]]
    # (the friction-adaptive reference, controller/reference_adapt.py); None without a drift
    mu_speed: list[list[float]] | None = None

    @property
    def rear_friction(self) -> float | None:
        """The rear axle's saturated friction |F_r| / F_zr at the planned drift equilibrium."""
        eq = self.equilibrium
        if eq is None or eq.fz_rear_n <= 0:
            return None
        return math.hypot(eq.fx_rear_n, eq.fy_rear_n) / eq.fz_rear_n


@functools.lru_cache(maxsize=64)
def _equilibrium_cached(params_file: str, mass_kg: float, radius: float, beta: float, mu: float):
    """Drift equilibrium of the nominal car: the single-track solution refined on the
    two-track model (load transfer, locked axle) — the better estimate of what the car
    can hold, so the reference speed and the controller's rear friction come from it."""
    vp = nominal_params(params_file, mass_kg)
    eq = drift_equilibrium(radius, beta, mu, vp=vp)
    try:
        return two_track_steady_state(eq, vp=vp)[0]
    except NoEquilibrium:
        return eq


@functools.lru_cache(maxsize=16)
def nominal_params(params_file: str = "", mass_kg: float = 0.0) -> VehicleParams:
    vp = load_params(params_file or None)
    if mass_kg > 0.0:
        vp = vp.replace(chassis=msgspec.structs.replace(vp.chassis, mass_kg=mass_kg))
    return vp


def drift_speed_fn(mc: MissionConfig):
    """V_ref(|kappa|, |beta|) for drift segments: the drift-equilibrium speed of the
    controller's model at the controller's assumed friction (or a fixed override)."""
    if mc.track.drift_speed_mps > 0.0:
        return mc.track.drift_speed_mps

    def v(kappa_abs: float, beta_abs: float) -> float:
        if kappa_abs <= 1e-6 or beta_abs <= 1e-6:
            return trj.default_drift_speed(mc.track.radius_m)
        try:
            eq = _equilibrium_cached(
                mc.vehicle.params_file, mc.vehicle.mass_kg, 1.0 / kappa_abs, -beta_abs, mc.controller.mu_model
            )
        except NoEquilibrium:
            return trj.default_drift_speed(1.0 / kappa_abs)
        return eq.speed_mps

    return v


def build_trajectory(mc: MissionConfig) -> trj.Trajectory:
    t = mc.track
    common = dict(
        v_drift=drift_speed_fn(mc),
        approach_length_m=t.approach_length_m,
        mu_grip=t.grip_mu,
        # the gateway saturates brake commands at 2000 Nm (front axle): ~2.3 m/s^2 with engine drag
        a_decel_mps2=2.0,
    )
    if t.kind == "figure8":
        return trj.figure_eight(t.radius_m, t.center_distance_m, t.laps, t.beta_ref_rad, **common)
    return trj.circle(t.radius_m, t.laps, t.beta_ref_rad, **common)


def build_mission(mc: MissionConfig, *, cache: bool = True) -> Mission:
    vp_model = nominal_params(mc.vehicle.params_file, mc.vehicle.mass_kg)
    folder = _cache_folder() if cache else None
    key = _cache_key(mc) if folder is not None else ""
    if folder is not None:
        hit = _load(folder, key, mc, vp_model)
        if hit is not None:
            return hit
    mission = _build(mc, vp_model)
    if folder is not None:
        _store(folder, key, mission)
    return mission


def _build(mc: MissionConfig, vp_model: VehicleParams) -> Mission:
    traj = build_trajectory(mc)
    try:
        eq = _equilibrium_cached(
            mc.vehicle.params_file, mc.vehicle.mass_kg, mc.track.radius_m, -mc.track.beta_ref_rad,
            mc.controller.mu_model,
        ) if mc.track.beta_ref_rad > 0 else None
    except NoEquilibrium:
        eq = None
    return Mission(config=mc, vp_model=vp_model, traj=traj, equilibrium=eq, mu_speed=mu_speed_table(mc))


MU_SPEED_GRID = tuple(round(0.40 + 0.05 * i, 2) for i in range(19))  # 0.40 ... 1.30


def mu_speed_table(mc: MissionConfig) -> list[list[float]] | None:
    """[[mu...], [V_eq...]]: the drift equilibrium speed at the track's radius and sideslip over
    surface friction (the points the solver finds), or None (no drift, or fewer than two points)."""
    if mc.track.beta_ref_rad <= 0.0:
        return None
    mus, vs = [], []
    for mu in MU_SPEED_GRID:
        try:
            eq = _equilibrium_cached(mc.vehicle.params_file, mc.vehicle.mass_kg, mc.track.radius_m,
                                     -mc.track.beta_ref_rad, mu)
        except NoEquilibrium:
            continue
        if vs and eq.speed_mps <= vs[-1]:
            continue  # keep the table increasing (the speed grows with the friction)
        mus.append(float(mu))
        vs.append(float(eq.speed_mps))
    return [mus, vs] if len(mus) >= 2 else None


# --- the disk cache --------------------------------------------------------------------------------
CACHE_FORMAT = 2


def _cache_folder() -> Path | None:
    if os.environ.get("DRIFTGATE_NO_CACHE", "0") not in ("", "0"):
        return None
    base = os.environ.get("DRIFTGATE_CACHE_DIR")
    root = Path(base) if base else Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "driftgate"
    folder = root / "missions"
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    return folder


@functools.lru_cache(maxsize=1)
def _source_hash() -> str:
    """Every file a built mission depends on: this package, the vehicle model and its data."""
    here = Path(__file__).resolve().parent
    vehicle = here.parent / "vehicle"
    files = sorted(here.glob("*.py")) + sorted(vehicle.glob("*.py")) + sorted((vehicle / "data").glob("*"))
    h = hashlib.sha256(f"{CACHE_FORMAT}".encode())
    for f in files:
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def _cache_key(mc: MissionConfig) -> str:
    h = hashlib.sha256(_source_hash().encode())
    # name and description do not change what is built
    h.update(msgspec.json.encode(msgspec.structs.replace(mc, name="", description="")))
    if mc.vehicle.params_file:
        h.update(Path(mc.vehicle.params_file).read_bytes())
    return h.hexdigest()[:32]


def _store(folder: Path, key: str, mission: Mission) -> None:
    t = mission.traj
    meta = {"format": CACHE_FORMAT, "name": t.name, "params": t.params, "segment_labels": list(t.segment_labels),
            "elements": msgspec.to_builtins(t.elements),
            "equilibrium": msgspec.to_builtins(mission.equilibrium) if mission.equilibrium is not None else None,
            "mu_speed": mission.mu_speed}
    arrays = {f"a_{k}": getattr(t, k) for k in _ARRAYS}
    arrays["element_s"] = t.element_s
    tmp = folder / f".{key}.{os.getpid()}"
    try:
        np.savez(f"{tmp}.npz", **arrays)
        Path(f"{tmp}.json").write_text(json.dumps(meta))
        os.replace(f"{tmp}.npz", folder / f"{key}.npz")  # the arrays first: a .json means both are there
        os.replace(f"{tmp}.json", folder / f"{key}.json")
    except (OSError, TypeError, ValueError):
        for suffix in (".npz", ".json"):
            Path(f"{tmp}{suffix}").unlink(missing_ok=True)


def _load(folder: Path, key: str, mc: MissionConfig, vp_model: VehicleParams) -> Mission | None:
    from driftgate.vehicle.equilibrium import DriftEquilibrium

    jpath, npath = folder / f"{key}.json", folder / f"{key}.npz"
    try:
        meta = json.loads(jpath.read_text())
        if meta.get("format") != CACHE_FORMAT:
            return None
        with np.load(npath) as z:
            arrays = {k: np.ascontiguousarray(z[f"a_{k}"]) for k in _ARRAYS}
            element_s = np.ascontiguousarray(z["element_s"])
        elements = msgspec.convert(meta["elements"], list[trj.Element])
        eq = msgspec.convert(meta["equilibrium"], DriftEquilibrium) if meta["equilibrium"] is not None else None
    except (OSError, ValueError, KeyError, msgspec.ValidationError):
        return None  # absent or unreadable: build afresh
    traj = trj.Trajectory(name=meta["name"], params=meta["params"], elements=elements, element_s=element_s,
                          arrays=arrays, segment_labels=tuple(meta["segment_labels"]))
    mu_speed = meta.get("mu_speed")
    if mu_speed is not None:
        mu_speed = [[float(v) for v in row] for row in mu_speed]
    return Mission(config=mc, vp_model=vp_model, traj=traj, equilibrium=eq, mu_speed=mu_speed)


_ARRAYS = ("s", "x", "y", "psi_path", "kappa", "beta_ref", "dbeta_ref_ds", "r_ref", "V_ref", "a_ref", "phi_dot_ref",
           "segment_id", "in_drift", "lap", "element")


def expected_duration_s(traj: trj.Trajectory) -> float:
    """Time to drive the reference at V_ref, plus margin for the stop."""
    v = np.maximum(traj.V_ref, 1.0)
    return float(np.sum(np.diff(traj.s) / (0.5 * (v[1:] + v[:-1])))) + 20.0


def heading_at_start(traj: trj.Trajectory) -> float:
    return float(math.remainder(traj.psi_path[0], 2 * math.pi))
