"""Assemble a scenario's world: the mission (what the controller is given, mission/build.py)
plus the plant's own parameters and friction map. Pure construction, no stepping."""

from __future__ import annotations

import msgspec
import numpy as np

from driftgate.mission.build import Mission, build_mission, expected_duration_s, heading_at_start  # noqa: F401
from driftgate.vehicle.params import VehicleParams

from .friction import FrictionMap, build_map, uniform_map
from .plant import perturbed_params
from .scenario import Scenario, UncertaintyConfig


class World(msgspec.Struct):
    scenario: Scenario
    mission: Mission  # the controller's side: built from scenario.mission() only
    vp_plant: VehicleParams  # what the simulated car is
    fmap: FrictionMap

    @property
    def vp_model(self) -> VehicleParams:
        return self.mission.vp_model

    @property
    def traj(self):
        return self.mission.traj

    @property
    def equilibrium(self):
        return self.mission.equilibrium


def build_world(sc: Scenario) -> World:
    mission = build_mission(sc.mission())
    vp_model = mission.vp_model
    rng = np.random.default_rng([sc.sim.seed, 0x5EED])
    if sc.plant.worst_case:
        vp_plant = perturbed_params(vp_model, sc.plant.uncertainty, rng, sc.plant.mass_kg)
    elif sc.plant.mass_kg > 0.0:  # the model's car, but of this mass
        vp_plant = perturbed_params(vp_model, UncertaintyConfig(mass_scale=1.0, yaw_inertia_scale=1.0, cg_shift_rear_m=0.0,
                                                                cg_height_scale=1.0, cornering_stiffness_scale=1.0), None, sc.plant.mass_kg)
    else:
        vp_plant = vp_model
    traj = mission.traj
    if sc.plant.surface == "uniform":
        fmap = uniform_map(sc.plant.mu)
    else:
        pad = 5.0
        fmap = build_map(
            sc.plant.surface_patches,
            float(traj.x.min()) - pad, float(traj.x.max()) + pad,
            float(traj.y.min()) - pad, float(traj.y.max()) + pad,
            sc.plant.mu,
            np.random.default_rng([sc.sim.seed, 0xF1C7]),
            patch_region=(traj.x[traj.in_drift.astype(bool)], traj.y[traj.in_drift.astype(bool)]),
        )
    return World(scenario=sc, mission=mission, vp_plant=vp_plant, fmap=fmap)
