"""The controller without its transport: `ins/state` (+ the latest `vehicle/feedback`) ->
`control/command` (+ decimated `control/debug`). Pure and clock-free: the time is the state's.

- The core (controller/base.py `make_controller`: the drift controller with its mode machine, or
  the grip controller) is reset when the car hands over: the first state after a feedback that
  reports the ECU applying ACTIVE (VEHICLE_STATUS DriftMode), so the manoeuvre starts when the car
  is handed over, not when the process started. Before that the core still runs, keeping the
  command stream fresh (the gateway only activates on a fresh stream; it sends no torque before).
- In that shadow run an ABORT (a start-up gap in the INS stream, no lock yet) is cleared at the
  next state: the gateway takes a commanded ABORT for a safe stop, so an ABORT must mean that the
  car, in the controller's hands, has to stop. In control (the feedback last reported ACTIVE or
  SAFE_STOP; invalid feedback changes nothing), ABORT stays latched.
- The published `seq` is the node's own and never goes back across resets (the gateway's
  watchdog would trip); `source_seq` is the ins/state seq it was computed from.
- `control/debug` every `debug_every` steps (0: never): tangent space, prediction, references
  (`debug_message`, also what `driftgate sim --rrd` draws).
- The INS watch (`on_timer`, every 10 ms of the service's clock): in control, with no `ins/state`
  at all for longer than `ins_timeout_ns` (40 ms: on the 10 ms ticks, the ABORT goes out at most
  50 ms after the last state; the estimator dead, its process or its link: nothing else makes
  the controller step), it commands ABORT (the last command's steering angle, zero torque, no
  brake: the gateway's safe stop brakes) every tick until states arrive again; the core then sees the gap in time and
  latches its own ABORT. A silent INS with a live estimator is caught earlier: the estimator
  publishes its last state as invalid and the core aborts on it.

The service (controller/service.py) is this node plus Zenoh; the lockstep simulator calls it
directly.
"""

from __future__ import annotations

from typing import Any

import msgspec
import numpy as np

from driftgate.bus import messages as m

TIMER_PERIOD_NS = 10_000_000  # the INS watch (`ControllerNode.on_timer`)
DRIFT_MODES = frozenset(int(x) for x in (m.ControllerMode.DRIFT_ENTRY, m.ControllerMode.DRIFT, m.ControllerMode.EXIT))


class ControllerNode:
    def __init__(self, core: Any, *, reset_on_activate: bool = True, debug_every: int = 0,
                 debug_tangent_space: bool = True, ins_timeout_ns: int = 40_000_000):
        self.core = core
        self.reset_on_activate = reset_on_activate
        self.debug_every = int(debug_every)
        self.debug_tangent_space = debug_tangent_space
        self.fb: m.VehicleFeedback | None = None
        self.seq = 0
        self.steps = 0
        self.resets = 0
        self.mode = 0
        self._initialised = False
        self._handed_over = False  # the car applies ACTIVE (last feedback)
        self._was_handed_over = False
        self._in_control = False  # the last valid feedback: ACTIVE or SAFE_STOP applied
        self.shadow_aborts = 0
        self.ins_timeout_ns = int(ins_timeout_ns)
        self.last_ins_ns: int | None = None
        self.last_ins_seq = 0
        self.ins_lost_aborts = 0  # ABORT commands sent by the INS watch
        self.ins_lost_at_ns: int | None = None  # when the watch first found the INS gone (this outage)
        self.last_steer = 0.0  # the last command's steering angle

    def on_timer(self, t_ns: int) -> m.ControlCommand | None:
        """The INS watch (see the module docstring): an ABORT command, or None."""
        last = self.last_ins_ns
        if not self._in_control or last is None or t_ns - last <= self.ins_timeout_ns:
            return None
        if self.ins_lost_at_ns is None:
            self.ins_lost_at_ns = t_ns
        self.seq += 1
        self.ins_lost_aborts += 1
        self.mode = int(m.ControllerMode.ABORT)
        # hold the wheel where the last command put it (not the measured angle: which feedback a timer
        # saw first depends on the links' order, and the gateway's safe stop steers from here on)
        steer = self.last_steer
        return m.ControlCommand(t_ns=int(t_ns), seq=self.seq, steer_angle_rad=steer, engine_torque_nm=0.0,
                                brake_torque_nm=0.0, mode=int(m.ControllerMode.ABORT), source_seq=self.last_ins_seq)

    def on_feedback(self, fb: m.VehicleFeedback) -> None:
        self.fb = fb
        self._handed_over = fb.valid and fb.drift_mode == m.MODE_ACTIVE
        if fb.valid:
            self._in_control = fb.drift_mode in (m.MODE_ACTIVE, m.MODE_SAFE_STOP)

    def on_ins(self, ins: m.InsState) -> tuple[m.ControlCommand, m.ControlDebug | None]:
        """One step: the command, and the control/debug message when one is due (`step` then `debug`)."""
        cmd = self.step(ins)
        return cmd, self.debug(cmd)

    def step(self, ins: m.InsState) -> m.ControlCommand:
        """The command for this INS state (what the service publishes first: `debug` after it)."""
        fb = self.fb or m.VehicleFeedback(t_ns=ins.t_ns, valid=False)
        self.last_ins_ns, self.last_ins_seq = int(ins.t_ns), int(ins.seq)
        self.ins_lost_at_ns = None
        core = self.core
        if not self._initialised or (self.reset_on_activate and self._handed_over and not self._was_handed_over):
            core.reset(ins, fb)
            self._initialised = True
            self.resets += 1
        elif not self._in_control and getattr(core, "mode", None) == m.ControllerMode.ABORT:
            core.reset(ins, fb)  # an abort in the shadow run: nothing to stop
            self.shadow_aborts += 1
        self._was_handed_over = self._handed_over
        cmd = core.step(ins, fb)
        self.seq += 1
        self.steps += 1
        cmd = msgspec.structs.replace(cmd, seq=self.seq, source_seq=ins.seq)
        self.mode = cmd.mode
        self.last_steer = cmd.steer_angle_rad
        return cmd

    def debug(self, cmd: m.ControlCommand) -> m.ControlDebug | None:
        """control/debug of the step that made `cmd`, every `debug_every`-th step (None otherwise)."""
        if self.debug_every and self.steps % self.debug_every == 0:
            return debug_message(self.core, cmd.t_ns, tangent_space=self.debug_tangent_space, seq=self.seq,
                                 source_seq=cmd.source_seq, mode=cmd.mode)
        return None


def debug_message(ctrl: Any, t_ns: int, *, tangent_space: bool = True, seq: int = 0, source_seq: int = 0,
                  mode: int | None = None) -> m.ControlDebug:
    """A ControlDebug from a controller core after its `step()`.

    Prediction: `ctrl.predictor.horizon` rows (x, y, psi, beta), `pred_t_s` absolute times.
    Tangent space (the drift controller in a drift mode only): demand, projected, status and, if
    `tangent_space`, the boundary and fold (`ctrl.tangent_space()`, ~70 us: call it decimated).
    Controllers without these attributes (the grip controller) give what they have.
    """
    from .predictor import P_BETA, P_PSI, P_X, P_Y

    mode = int(getattr(ctrl, "mode", 0) if mode is None else mode)
    kw: dict[str, Any] = {"t_ns": int(t_ns), "seq": seq, "source_seq": source_seq, "mode": mode}
    pred = getattr(ctrl, "predictor", None)
    if pred is not None:
        h = pred.horizon
        t0 = t_ns * 1e-9
        kw.update(
            pred_t_s=(t0 + pred.dt * np.arange(h.shape[0])).tolist(),
            pred_x_m=h[:, P_X].tolist(), pred_y_m=h[:, P_Y].tolist(),
            pred_psi_rad=h[:, P_PSI].tolist(), pred_beta_rad=h[:, P_BETA].tolist(),
        )
    fe = getattr(ctrl, "mu_est", None)
    if fe is not None and hasattr(fe, "surface_scale"):  # the filtered estimate the controller uses
        kw["mu_est"] = float(fe.surface_scale * getattr(ctrl, "mu_model", 1.0))
    mt = getattr(ctrl, "last_match", None)
    if mt is not None:
        # the reference as the controller drives it: speed and yaw rate scaled by the friction-adaptive
        # reference (controller/reference_adapt.py), k <= 1 outside the drift
        ra = getattr(ctrl, "ref_adapt", None)
        k = 1.0 if ra is None else (ra.k if mode in DRIFT_MODES else ra.k_grip)
        kw.update(r_ref_radps=float(k * mt.r_ref), beta_ref_rad=float(mt.beta_ref), v_ref_mps=float(k * mt.V_ref),
                  e_lat_m=float(mt.e), dphi_rad=float(mt.dphi), s_m=float(mt.s))
    d = getattr(ctrl, "debug", None)
    if d is not None and mode in DRIFT_MODES:
        kw.update(
            ts_status=int(d.status), ts_demand=[float(d.demand[0]), float(d.demand[1])],
            ts_projected=[float(d.projected[0]), float(d.projected[1])],
            gamma_des_rad=float(d.gamma_des), omega_des_radps=float(d.omega_des), fxr_des_n=float(d.fxr_des),
            r_syn_radps=float(d.r_syn), v_eq_mps=float(d.V_eq),
        )
        if tangent_space and hasattr(ctrl, "tangent_space"):
            boundary, fold = ctrl.tangent_space()  # NaN rows split the polylines (the viewer draws runs)
            kw.update(
                ts_boundary_rdot_radps2=boundary[:, 0].tolist(), ts_boundary_phidot_radps=boundary[:, 1].tolist(),
                ts_fold_rdot_radps2=fold[:, 0].tolist(), ts_fold_phidot_radps=fold[:, 1].tolist(),
            )
    return m.ControlDebug(**kw)
