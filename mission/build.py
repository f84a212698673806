"""A mission's world as the controller sees it: its vehicle model, the reference trajectory and
the drift equilibrium they are planned on (pure construction, no stepping, no plant).

`build_mission(MissionConfig)` is what the controller service, the monitor and the simulator
all call; the simulator adds the plant (simulator/world.py) and never feeds its truth back here.
"""

from __future__ import annotations

import functools
import math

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


def build_mission(mc: MissionConfig) -> Mission:
    vp_model = nominal_params(mc.vehicle.params_file, mc.vehicle.mass_kg)
    traj = build_trajectory(mc)
    try:
        eq = _equilibrium_cached(
            mc.vehicle.params_file, mc.vehicle.mass_kg, mc.track.radius_m, -mc.track.beta_ref_rad,
            mc.controller.mu_model,
        ) if mc.track.beta_ref_rad > 0 else None
    except NoEquilibrium:
        eq = None
    return Mission(config=mc, vp_model=vp_model, traj=traj, equilibrium=eq)


def expected_duration_s(traj: trj.Trajectory) -> float:
    """Time to drive the reference at V_ref, plus margin for the stop."""
    v = np.maximum(traj.V_ref, 1.0)
    return float(np.sum(np.diff(traj.s) / (0.5 * (v[1:] + v[:-1])))) + 20.0


def heading_at_start(traj: trj.Trajectory) -> float:
    return float(math.remainder(traj.psi_path[0], 2 * math.pi))
