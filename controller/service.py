"""`driftgate controller --config FILE`: `ins/state` (+ `vehicle/feedback`) -> `control/command`.

Triggered by each `ins/state` (100 Hz): the controller core from `make_controller` (the very object
the lockstep runner steps) computes a ControlCommand from the latest INS state and the latest
vehicle feedback; it is published at once, from the Zenoh callback that delivered the state (no
hand-off to another thread; one lock around the core; a core that raises stops the service with
status 1, and the gateway safe-stops on the silence). Then, decimated (`debug_every`),
`control/debug` (tangent space, prediction, references). Deadline: ins/state receive -> command
published > `deadline_s` (10 ms) counts as a miss (heartbeat `deadline_misses`). States that
arrive in a burst after a stall are each stepped, in order (their own t_ns).

Arming: the core is reset on the gateway's transition to ACTIVE (gateway/status), so the
manoeuvre starts when the car is handed over, not when the process started; the published
`seq` is the service's own and never goes back across resets (the gateway's watchdog would trip).
Before the first reset the core still runs, keeping the command stream fresh (the gateway only
activates on a fresh stream).
"""

from __future__ import annotations

import math
import threading
import time

import msgspec
import numpy as np

from driftgate.bus import messages as m
from driftgate.bus.service import ConfigFileError, LatencyWindow, ServiceConfig, Shell, check_config, now_ns, service_main

SERVICE = "controller"


class ControllerServiceConfig(ServiceConfig, forbid_unknown_fields=True, frozen=True, kw_only=True):
    scenario: str = "figure8"
    overrides: list[str] = msgspec.field(default_factory=list)
    deadline_s: float = 0.01
    debug_every: int = 5  # control/debug every n-th step (100 Hz / 5 = 20 Hz); 0 = off
    debug_tangent_space: bool = True
    reset_on_activate: bool = True
    warm_up: bool = True  # run a few drift steps on a scratch core before going live (JIT caches)


def check_controller_config(cfg: ControllerServiceConfig, where: str = "config") -> None:
    from driftgate.simulator.scenario import ScenarioError, apply_overrides, load_scenario

    check_config(cfg, where)
    if not 0 < cfg.deadline_s <= 1.0:
        raise ConfigFileError(f"{where}: deadline_s={cfg.deadline_s}: expected (0, 1]")
    if cfg.debug_every < 0:
        raise ConfigFileError(f"{where}: debug_every={cfg.debug_every}: expected >= 0")
    try:
        apply_overrides(load_scenario(cfg.scenario), list(cfg.overrides))
    except ScenarioError as exc:
        raise ConfigFileError(f"{where}: {exc}") from None


def warm_up(sc, world) -> None:
    """Step a scratch core through launch and drift states so every numba function is loaded."""
    from driftgate.controller.base import make_controller
    from driftgate.simulator.runner import initial_plant_state
    from driftgate.vehicle import two_track as tt

    ctrl = make_controller(sc, world)
    fb = m.VehicleFeedback()
    ins0 = m.InsState()
    ctrl.reset(ins0, fb)
    for k in range(3):
        ctrl.step(msgspec.structs.replace(ins0, t_ns=k * 10_000_000, seq=k + 1), fb)
    if world.equilibrium is None:
        return
    wd = msgspec.structs.replace(world, scenario=msgspec.structs.replace(
        sc, sim=msgspec.structs.replace(sc.sim, start="drift")))
    try:
        xs, (d0, tau0, _b) = initial_plant_state(wd)
    except Exception:
        return
    vx, vy = float(xs[tt.S_VX]), float(xs[tt.S_VY])
    V = math.hypot(vx, vy)
    ctrl = make_controller(sc, world)
    fbd = m.VehicleFeedback(steer_angle_rad=d0, engine_torque_nm=tau0, wheel_speed_rear_radps=float(xs[tt.S_W_R]))
    ins = m.InsState(x_m=float(xs[tt.S_X]), y_m=float(xs[tt.S_Y]), psi_rad=float(xs[tt.S_PSI]), vx_mps=vx, vy_mps=vy,
                     yaw_rate_radps=float(xs[tt.S_R]), speed_mps=V, beta_rad=math.atan2(vy, vx))
    ctrl.reset(ins, fbd)
    for k in range(5):
        ctrl.step(msgspec.structs.replace(ins, t_ns=k * 10_000_000, seq=k + 1), fbd)
        if hasattr(ctrl, "tangent_space"):
            ctrl.tangent_space()


def _debug_msg(ctrl, cmd: m.ControlCommand, seq: int, with_ts: bool) -> m.ControlDebug | None:
    d = getattr(ctrl, "debug", None)
    if d is None:
        return None
    bnd_r: list[float] = []
    bnd_p: list[float] = []
    fold_r: list[float] = []
    fold_p: list[float] = []
    drifting = cmd.mode in (2, 3, 4)
    if with_ts and drifting and hasattr(ctrl, "tangent_space"):
        b, f = ctrl.tangent_space()
        ok = np.isfinite(b).all(axis=1)
        bnd_r, bnd_p = b[ok, 0].tolist(), b[ok, 1].tolist()
        okf = np.isfinite(f).all(axis=1)
        fold_r, fold_p = f[okf, 0].tolist(), f[okf, 1].tolist()
    pred = getattr(getattr(ctrl, "predictor", None), "horizon", None)
    px = py = ppsi = pbeta = []
    if pred is not None:
        from driftgate.controller.predictor import P_BETA, P_PSI, P_X, P_Y

        px, py = pred[:, P_X].tolist(), pred[:, P_Y].tolist()
        ppsi, pbeta = pred[:, P_PSI].tolist(), pred[:, P_BETA].tolist()
    match = getattr(ctrl, "last_match", None)
    return m.ControlDebug(
        t_ns=cmd.t_ns, seq=seq, source_seq=cmd.source_seq, mode=cmd.mode, ts_status=int(d.status),
        ts_boundary_rdot_radps2=bnd_r, ts_boundary_phidot_radps=bnd_p,
        ts_fold_rdot_radps2=fold_r, ts_fold_phidot_radps=fold_p,
        ts_demand=[float(d.demand[0]), float(d.demand[1])] if drifting else [],
        ts_projected=[float(d.projected[0]), float(d.projected[1])] if drifting else [],
        pred_x_m=px, pred_y_m=py, pred_psi_rad=ppsi, pred_beta_rad=pbeta,
        gamma_des_rad=float(d.gamma_des), omega_des_radps=float(d.omega_des), fxr_des_n=float(d.fxr_des),
        r_syn_radps=float(d.r_syn), r_ref_radps=float(getattr(match, "r_ref", 0.0)) if match else 0.0,
        beta_ref_rad=float(d.beta_ref), v_ref_mps=float(getattr(match, "V_ref", 0.0)) if match else 0.0,
        v_eq_mps=float(d.V_eq), e_lat_m=float(getattr(match, "e", 0.0)) if match else 0.0,
        dphi_rad=float(getattr(match, "dphi", 0.0)) if match else 0.0,
        s_m=float(getattr(match, "s", 0.0)) if match else 0.0,
    )


def run(cfg: ControllerServiceConfig, shell: Shell | None = None) -> int:
    from driftgate.controller.base import make_controller
    from driftgate.simulator.scenario import apply_overrides, load_scenario
    from driftgate.simulator.world import build_world

    sc = apply_overrides(load_scenario(cfg.scenario), list(cfg.overrides))
    world = build_world(sc)
    if cfg.warm_up:
        t0 = time.perf_counter()
        warm_up(sc, world)
        print(f"controller: warm-up {time.perf_counter() - t0:.2f} s", flush=True)
    ctrl = make_controller(sc, world)

    own = shell is None
    shell = shell or Shell(SERVICE, cfg)
    state = {"fb": None, "gw": None}
    lock = threading.Lock()  # the core, the counters and the heartbeat: one step at a time
    try:
        cmd_pub = shell.publisher("control/command")
        dbg_pub = shell.publisher("control/debug", express=False)
        loop = {"seq": 0, "steps": 0, "initialised": False, "last_gw": None, "worst_ms": 0.0, "last_rx": 0, "mode": 0}
        lat = LatencyWindow()  # ins/state receive -> command published

        def note() -> str:
            return (f"steps={loop['steps']} mode={loop['mode']} worst_ms={loop['worst_ms']:.2f} {lat.text()}")

        def step(ins: m.InsState, t_rx: int) -> None:
            """One control step, run in the Zenoh callback that delivered `ins` (no hand-off to
            another thread: the command is published before the callback returns)."""
            fb = state["fb"] or m.VehicleFeedback(t_ns=ins.t_ns, valid=False)
            gw = state["gw"]
            if not loop["initialised"] or (cfg.reset_on_activate and gw == m.MODE_ACTIVE and loop["last_gw"] != m.MODE_ACTIVE):
                ctrl.reset(ins, fb)
                loop["initialised"] = True
            loop["last_gw"] = gw
            t_step = now_ns()
            cmd = ctrl.step(ins, fb)
            loop["seq"] += 1
            cmd = msgspec.structs.replace(cmd, seq=loop["seq"], source_seq=ins.seq)
            cmd_pub.put(m.encode(cmd))
            t_done = now_ns()
            lat.add(t_done - t_rx)
            loop["last_rx"], loop["mode"] = t_rx, cmd.mode
            lat_ms = (t_done - t_rx) * 1e-6
            loop["worst_ms"] = max(loop["worst_ms"], lat_ms)
            steps = loop["steps"] = loop["steps"] + 1
            if t_done - t_rx > cfg.deadline_s * 1e9:
                shell.deadline_misses += 1
                print(f"controller: deadline miss: step {steps} (mode {cmd.mode}) {lat_ms:.1f} ms from "
                      f"ins/state receive to publish (step {(t_done - t_step) * 1e-6:.1f} ms)", flush=True)
            if cfg.debug_every and steps % cfg.debug_every == 0:
                try:
                    dbg = _debug_msg(ctrl, cmd, loop["seq"], cfg.debug_tangent_space)
                    if dbg is not None:
                        dbg_pub.put(m.encode(dbg))
                except (ValueError, msgspec.ValidationError):
                    shell.errors.count("debug")
            shell.beat(t_done, note=note)

        def on_ins(ins: m.InsState, t_rx: int) -> None:
            with lock:
                if shell.stop.is_set():
                    return
                try:
                    step(ins, t_rx)
                except Exception as exc:  # a broken core is fatal: stop loudly, the gateway safe-stops
                    shell.fail(exc)

        shell.subscribe("ins/state", on_ins)
        shell.subscribe("vehicle/feedback", lambda msg, t: state.__setitem__("fb", msg))

        def on_status(st: m.GatewayStatus, _t: int) -> None:
            state["gw"] = st.state

        shell.subscribe("gateway/status", on_status)
        print(f"controller: scenario {sc.name}, core {type(ctrl).__name__}", flush=True)
        shell.ready()
        while not shell.stop.wait(0.05):
            with lock:
                t = now_ns()
                if t - loop["last_rx"] > 50_000_000:
                    shell.beat(t, m.HEALTH_DEGRADED, note="no ins/state")
        return 1 if shell.failed else 0
    finally:
        shell.stop.set()
        if own:
            with lock:  # no step may run on a closed session
                shell.close()


def main(config_path: str) -> int:
    return service_main(config_path, ControllerServiceConfig, check_controller_config, run)
