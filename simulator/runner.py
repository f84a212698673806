"""Lockstep simulation of the whole chain in one process, deterministic for a seed.

`driftgate sim` runs every core the services run, in their order (DESIGN.md "one chain"):

    plant -> OxTS emulation (72 NCOM bytes) -> estimator core -> controller node -> gateway node
    (filters, arming, watchdog) -> DBC frames -> ECU emulation (CRC/counter checks, driver
    fallback) -> plant actuators;   ECU feedback frames -> gateway -> vehicle/feedback ->
    estimator and controller;   gateway timer, estimator staleness, the operator's arming key.

The car's side is `simulator/drive.py` (the same loop the simulator service runs); `Chain` is its
port here: each delivery calls the in-car nodes directly, in the order the messages take between
the processes, and returns when the cascade has run, which is what the simulated clock's lockstep
protocol waits for in `up --sim`. So `up --sim --clock sim` and this runner produce the same log.

The plant runs at 1 kHz, the controller at 100 Hz (one INS packet per period); the run aborts
on spin-out (DESIGN.md definition) and ends when the car has come to rest at the end of the
manoeuvre or the time budget is spent (simulator/truthlog.py).
"""

from __future__ import annotations

import math
import time
from typing import Callable

import msgspec
import numpy as np

from driftgate.bus import messages as m
from driftgate.bus.clock import PeriodicTimer
from driftgate.controller.base import ControllerCore, make_controller
from driftgate.controller.node import ControllerNode
from driftgate.estimator.core import EstimatorConfig, EstimatorCore
from driftgate.gateway.codec import default_codec
from driftgate.controller.node import TIMER_PERIOD_NS as CONTROLLER_TIMER_NS
from driftgate.gateway.node import TIMER_PERIOD_NS, GatewayNode, GatewayNodeConfig
from driftgate.vehicle import two_track as tt

from . import operator as op
from .car import DEFAULT_ORIGIN, SimCar
from .drive import drive
from .metrics import compute_metrics
from .outputs import write_outputs  # noqa: F401  (runner.write_outputs: where callers find it)
from .scenario import Scenario
from .truthlog import LOG_BOOL_COLUMNS, LOG_FLOAT_COLUMNS, LOG_INT_COLUMNS, TruthLog, max_rows  # noqa: F401
from .world import World, build_world, expected_duration_s

ESTIMATOR_TICK_NS = 10_000_000  # the estimator service's staleness check
CONTROLLER_TICK_NS = CONTROLLER_TIMER_NS  # the controller service's INS watch
PRE_ROLL_NS = 500_000_000  # a drift start: the hand-over runs this long before time 0


class SimResult(msgspec.Struct):
    scenario: Scenario
    log: dict[str, np.ndarray]
    reference: dict[str, np.ndarray]
    metrics: dict[str, float | bool]
    start_xy: tuple[float, float]
    equilibrium: dict | None
    plant_nfev: int
    chain: dict[str, int] = {}
    # the controller's own view, one row per controller step (ControllerTrace): its friction
    # estimate and the adapted reference; empty for a controller without them
    controller_log: dict[str, np.ndarray] = {}


TRACE_COLUMNS = ("t", "mu_est", "mu_meas", "mu_plan", "k_ref", "V_ref_ctrl", "mu_active")


class ControllerTrace:
    """What the drift controller believes, per step (written as controller.parquet beside the truth's
    log): mu_est its filtered friction estimate (the surface's mu, the plant's units), mu_meas the
    unfiltered measurement, mu_plan the friction its reference is planned on, k_ref the reference's
    speed scale, V_ref_ctrl the speed reference it drives to, mu_active 1 when the estimator measured."""

    def __init__(self, n_max: int):
        self.n_max = int(n_max)
        self.rows: list[tuple[float, ...]] = []  # one tuple per step, the columns made by `log`

    def add(self, t_ns: int, core) -> None:
        fe = getattr(core, "mu_est", None)
        ra = getattr(core, "ref_adapt", None)
        if fe is None or ra is None or len(self.rows) >= self.n_max or t_ns < 0:
            return
        mu0 = float(getattr(core, "mu_model", 1.0))
        mt = getattr(core, "last_match", None)
        drifting = int(getattr(core, "mode", 0)) in (2, 3, 4)  # DRIFT_ENTRY, DRIFT, EXIT
        v_ref = float("nan") if mt is None else (ra.k if drifting else ra.k_grip) * float(mt.V_ref)
        self.rows.append((t_ns * 1e-9, fe.surface_scale * mu0, fe.scale * mu0, ra.mu_plan, ra.k, v_ref,
                          1.0 if fe.active else 0.0))

    @property
    def n(self) -> int:
        return len(self.rows)

    def log(self) -> dict[str, np.ndarray]:
        if not self.rows:
            return {}
        return {k: np.array(col, dtype=np.float64) for k, col in zip(TRACE_COLUMNS, zip(*self.rows))}


def initial_plant_state(world: World) -> tuple[np.ndarray, tuple[float, float, float]]:
    sc = world.scenario
    traj = world.traj
    if sc.sim.start == "standstill" or world.equilibrium is None:
        x0, y0, psi0 = traj.start_pose
        return tt.initial_state(x0, y0, psi0), (0.0, 0.0, 0.0)
    # start in the steady drift at the first drift sample on circle 1
    from driftgate.vehicle.equilibrium import two_track_steady_state

    eq2, xs = two_track_steady_state(world.equilibrium, vp=world.vp_plant, mu=sc.plant.mu)
    idx = int(np.flatnonzero(traj.segment_mask("circle_ccw"))[0])
    beta = eq2.beta_rad
    psi = float(traj.psi_path[idx]) - beta
    xs = xs.copy()
    st = sc.sim
    if st.start_beta_offset_rad or st.start_yaw_rate_offset_radps or st.start_speed_offset_mps:
        # perturbed: the course (psi + beta) stays the path's, the heading turns with the sideslip
        v0 = math.hypot(float(xs[tt.S_VX]), float(xs[tt.S_VY]))
        v = max(v0 + st.start_speed_offset_mps, 1.0)
        beta = math.copysign(abs(beta) + st.start_beta_offset_rad, beta)
        r0 = float(xs[tt.S_R])
        xs[tt.S_R] = math.copysign(abs(r0) + st.start_yaw_rate_offset_radps, r0)
        xs[tt.S_VX], xs[tt.S_VY] = v * math.cos(beta), v * math.sin(beta)
        for w in (tt.S_W_FL, tt.S_W_FR, tt.S_W_R):
            xs[w] *= v / v0
        psi = float(traj.psi_path[idx]) - beta
    xs[tt.S_X] = traj.x[idx]
    xs[tt.S_Y] = traj.y[idx]
    xs[tt.S_PSI] = psi
    return xs, (eq2.steer_rad, eq2.engine_torque_nm, 0.0)


class Chain:
    """The in-car nodes wired by direct calls: the lockstep `Port` of simulator/drive.py.

    `observer(name, msg)` (optional) sees every wire message as the chain produces it (key suffix
    and message: what a monitor on the bus would see), e.g. monitor.service.MonitorCore."""

    def __init__(self, car: SimCar, estimator: EstimatorCore, controller: ControllerNode, gateway: GatewayNode,
                 operator: op.OperatorScript, truth_log: TruthLog,
                 observer: Callable[[str, msgspec.Struct], None] | None = None,
                 progress: Callable[[float], None] | None = None):
        self.car, self.est, self.ctrl, self.gw, self.op = car, estimator, controller, gateway, operator
        self.log = truth_log
        self.observer = observer
        self.progress = progress
        self.gw_timer = PeriodicTimer(TIMER_PERIOD_NS)
        self.est_timer = PeriodicTimer(ESTIMATOR_TICK_NS)
        self.op_timer = PeriodicTimer(op.PERIOD_NS, op.PHASE_NS)
        self.ctrl_timer = PeriodicTimer(CONTROLLER_TICK_NS)
        self.events: list[str] = []
        self.trace: ControllerTrace | None = None  # set by `run`

    def _see(self, name: str, msg) -> None:
        if self.observer is not None:
            self.observer(name, msg)

    # --- Port ----------------------------------------------------------------------------------
    def instant(self, t: int) -> None:
        """The clock's phase 1 at t: every timer due, in the services' order."""
        if self.gw_timer.due(t):
            out = self.gw.on_timer(t)
            self._frames_to_car(out.frames, t)
            if out.feedback is not None:
                self._vehicle_feedback(out.feedback)
            if out.status is not None:
                self._see("gateway/status", out.status)
            self._gateway_events()
        if self.est_timer.due(t):
            ins = self.est.tick(t)
            if ins is not None:
                self._ins_state(ins, t)
        if self.ctrl_timer.due(t):
            cmd = self.ctrl.on_timer(t)
            if cmd is not None:
                self._command(cmd, t)
        if self.op_timer.due(t):
            arm = self.op.on_timer(t)
            if arm is not None:
                self.gw.on_operator(arm, t)
                self._gateway_events()

    def ncom(self, packet: bytes, t: int) -> None:
        ins = self.est.on_ncom(packet, t)
        if ins is not None:
            self._ins_state(ins, t)

    def idle(self, t: int) -> None:
        pass  # in one process the instant's timers have run to the end already

    def feedback(self, frames: list[tuple[int, bytes]], t: int) -> None:
        for fid, data in frames:
            out = self.gw.on_frame(fid, data, False, t)
            if out.frames:  # the driver took over: handed back at once
                self._frames_to_car(out.frames, t)
                self._gateway_events()
            if out.feedback is not None:
                self._vehicle_feedback(out.feedback)

    def truth(self, msg: m.SimTruth) -> None:
        if self.log.add(msg) and self.progress is not None and self.log.n % 100 == 0:
            self.progress(msg.t_ns * 1e-9)
        self._see("sim/truth", msg)

    def ecu_time(self, t: int) -> int:
        return t

    def advance(self, car: SimCar, n_ticks: int, t: int, outputs: bool = True) -> None:
        car.advance(n_ticks, outputs)

    def done(self) -> bool:
        return self.log.done

    # --- the cascades ---------------------------------------------------------------------------
    def _ins_state(self, ins: m.InsState, t: int) -> None:
        self._see("ins/state", ins)
        cmd, debug = self.ctrl.on_ins(ins)
        if self.trace is not None:
            self.trace.add(ins.t_ns, self.ctrl.core)
        self._command(cmd, t, debug)

    def _command(self, cmd: m.ControlCommand, t: int, debug: m.ControlDebug | None = None) -> None:
        self._see("control/command", cmd)
        if debug is not None:
            self._see("control/debug", debug)
        self._frames_to_car(self.gw.on_command(cmd, t), t)
        self._gateway_events()

    def _vehicle_feedback(self, fb: m.VehicleFeedback) -> None:
        self._see("vehicle/feedback", fb)
        self.est.on_feedback(fb)
        self.ctrl.on_feedback(fb)

    def _frames_to_car(self, frames: list[tuple[int, bytes]], t: int) -> None:
        for fid, data in frames:
            self.car.on_frame(fid, data, False, t)

    def _gateway_events(self) -> None:
        if self.gw.events:
            self.events.extend(self.gw.events)
            self.gw.events.clear()


def run(
    sc: Scenario,
    controller: ControllerCore | None = None,
    world: World | None = None,
    progress: Callable[[float, float], None] | None = None,
    observer: Callable[[str, msgspec.Struct], None] | None = None,
    debug_every: int = 0,
    chain_cls: Callable[..., Chain] | None = None,
    trace: bool = True,
) -> SimResult:
    """Run one scenario through the whole chain. `observer(name, msg)` sees every wire message
    (see `Chain`); `debug_every` > 0 makes the controller produce control/debug as its service
    does (for a Rerun recording). `controller` replaces the mission's controller core; `chain_cls`
    the Chain (with Chain's arguments: the fault injections of simulator/faults.py). `trace`: record
    the controller's own view (SimResult.controller_log, controller.parquet); a sweep that keeps
    only the metrics skips it."""
    wall0 = time.perf_counter()
    world = world or build_world(sc)
    traj = world.traj
    codec = default_codec()  # stateless (the counters live in the senders and receivers): one per process
    car = SimCar(world, codec=codec)
    core = controller or make_controller(world.mission)
    node = ControllerNode(core, debug_every=debug_every)
    sens = sc.plant.sensors  # the INS's mount: the car's calibration, given to its estimator
    est = EstimatorCore(DEFAULT_ORIGIN, EstimatorConfig(lever_arm_x_m=sens.ins_lever_arm_x_m,
                                                        lever_arm_y_m=sens.ins_lever_arm_y_m))
    gw = GatewayNode(GatewayNodeConfig(), codec)
    period_ns = int(round(1e9 / sc.sim.control_rate_hz))
    t_max = sc.sim.max_time_s if sc.sim.max_time_s > 0 else expected_duration_s(traj)
    truth_log = TruthLog(traj, max_rows(t_max, period_ns * 1e-9))
    drift_start = sc.sim.start == "drift"
    t0 = -PRE_ROLL_NS if drift_start else 0
    arm_at = t0 + int(round(sc.sim.arm_at_s * 1e9)) if not drift_start else t0
    chain = (chain_cls or Chain)(car, est, node, gw, op.OperatorScript(arm_at, name="sim"), truth_log, observer,
                  progress=None if progress is None else (lambda t: progress(t, t_max)))
    chain.trace = ControllerTrace(max_rows(t_max, period_ns * 1e-9) + 10) if trace else None
    drive(car, chain, period_ns=period_ns, feedback_offset_ns=sc.sim.feedback_offset_ms * 1_000_000, t0_ns=t0,
          hold_until_ns=0)
    log = truth_log.log()
    start_xy = (float(traj.x[0]), float(traj.y[0]))
    wall = time.perf_counter() - wall0
    metrics = compute_metrics(log, sc.track.beta_ref_rad, start_xy, wall_time_s=wall)
    stats = {"gateway_watchdog_trips": gw.core.counters.watchdog_trips, "ecu_fallbacks": car.ecu.fallbacks,
             "ecu_frames_rejected": car.ecu.frames_rejected, "estimator_published": est.stats.published,
             "controller_resets": node.resets}
    return SimResult(
        scenario=sc,
        log=log,
        reference=traj.to_table(),
        metrics=metrics,
        start_xy=start_xy,
        equilibrium=msgspec.to_builtins(world.equilibrium) if world.equilibrium is not None else None,
        plant_nfev=car.plant.nfev,
        chain=stats,
        controller_log=chain.trace.log() if chain.trace is not None else {},
    )
