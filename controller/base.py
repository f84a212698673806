"""The one interface every controller core implements, and the factory the runner uses.

A controller core is pure and clock-free: `step(ins, feedback)` maps the latest
INS state and vehicle feedback (msgspec messages carrying their own timestamps)
to a `ControlCommand`. The lockstep simulator calls it directly; the controller
service calls the very same object from its Zenoh callback.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

from driftgate.bus.messages import ControlCommand, InsState, VehicleFeedback

from driftgate.mission.trajectory import Trajectory

from .modes import Mode
from .path_matching import PathMatcher
from .stanley import StanleyController

if TYPE_CHECKING:
    from driftgate.mission.build import Mission
    from driftgate.vehicle.params import VehicleParams


class ControllerCore(Protocol):
    def reset(self, ins: InsState, fb: VehicleFeedback) -> None: ...

    def step(self, ins: InsState, fb: VehicleFeedback) -> ControlCommand: ...


class GripController:
    """Transitional (Stanley) controller over the whole manoeuvre, at grip speeds.

    Drives the reference path without drifting: V_ref is capped at the grip limit
    sqrt(grip_mu * g / |kappa|) everywhere (also on the drift segments). This is
    the paper's "transitionary controller" on its own — the launch and
    return-to-start behaviour of the full controller, and a baseline.
    """

    def __init__(self, vp: "VehicleParams", traj: Trajectory, grip_mu: float = 0.7):
        self.traj = traj
        self.grip_mu = grip_mu
        self.matcher = PathMatcher(traj)
        self.stanley = StanleyController(vp)
        self.seq = 0
        self.last_match = None

    def reset(self, ins: InsState, fb: VehicleFeedback) -> None:
        self.matcher.reset()
        self.stanley.reset(fb.steer_angle_rad)
        self.seq = 0

    def step(self, ins: InsState, fb: VehicleFeedback) -> ControlCommand:
        course = ins.psi_rad + ins.beta_rad if ins.speed_mps > 0.5 else ins.psi_rad
        m = self.matcher.update(ins.x_m, ins.y_m, course)
        self.last_match = m
        delta, tau, brake = self.stanley.step_grip(ins, m, self.grip_mu)
        self.seq += 1
        if m.progress_done and ins.speed_mps < 0.3:
            mode = Mode.STOP
        elif m.progress_done or m.segment_id >= 6:
            mode = Mode.RETURN
        else:
            mode = Mode.LAUNCH
        return ControlCommand(
            t_ns=ins.t_ns, seq=self.seq, steer_angle_rad=delta, engine_torque_nm=tau,
            brake_torque_nm=brake, mode=int(mode), source_seq=ins.seq,
        )


def ideal_actuator_model(vp: "VehicleParams") -> "VehicleParams":
    """The controller's model of ideal actuators (the latency sweep): no dead time, and
    steering and engine dynamics fast against the 10 ms controller period (the
    synthetic dead time is added through `extra_latency_s`)."""
    import msgspec

    steering = msgspec.structs.replace(vp.steering, dead_time_s=0.0, natural_frequency_radps=60.0,
                                       damping_ratio=0.8, rate_limit_radps=100.0)
    n = len(vp.engine.rate_limit_up_nmps)
    engine = msgspec.structs.replace(vp.engine, dead_time_s=0.0, time_constant_s=0.01,
                                     rate_limit_up_nmps=[1e6] * n, rate_limit_down_nmps=[1e6] * n)
    return vp.replace(steering=steering, engine=engine)


def make_controller(mission: "Mission") -> ControllerCore:
    """The controller a mission asks for: `stanley` drives the whole path in grip, `auto` is the
    full drift controller with its mode machine. Everything comes from the mission (its
    controller settings, vehicle model, trajectory and planned equilibrium): no plant value."""
    mc = mission.config
    c = mc.controller
    if c.kind == "stanley":
        return GripController(mission.vp_model, mission.traj, grip_mu=mc.track.grip_mu)
    if c.kind == "auto":
        from .drift import DriftController

        vp = mission.vp_model
        if c.actuator_model == "ideal":
            vp = ideal_actuator_model(vp)
        return DriftController(
            vp, mission.traj, predictor=c.predictor, brake=c.brake, dw_constraint=c.dw_constraint,
            horizon_s=c.horizon_s, predictor_step=c.predictor_step, extra_latency_s=c.extra_latency_s,
            mu_model=c.mu_model,
            mu_r=mission.rear_friction, grip_mu=mc.track.grip_mu, recovery=c.recovery,
            adapt_reference=c.adapt_reference, mu_start=c.mu_launch if c.surface == "unknown" else None,
            mu_speed=mission.mu_speed,
        )
    raise ValueError(f"controller.kind={c.kind!r}: unknown")
