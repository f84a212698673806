"""`driftgate controller --config FILE`: `ins/state` (+ `vehicle/feedback`) -> `control/command`.

The service is the controller node (controller/node.py: the core from `make_controller`, the very
object the lockstep runner steps, with the hand-over reset and the debug decimation) plus Zenoh.
It is configured with a mission (mission/config.py: a built-in name or a mission TOML, plus
overrides of its keys) and nothing about any plant.

Triggered by each `ins/state` (100 Hz): the command is published at once, from the Zenoh callback
that delivered the state (no hand-off to another thread; one lock around the node; a core that
raises stops the service with status 1, and the gateway safe-stops on the silence). Then,
decimated (`debug_every`), `control/debug`. Deadline: ins/state receive -> command published
> `deadline_s` (10 ms, wall clock) counts as a miss (heartbeat `deadline_misses`).
"""

from __future__ import annotations

import math
import time

import msgspec

from driftgate.bus import log as _log
from driftgate.bus import messages as m
from driftgate.bus.service import (ConfigFileError, InputGapLog, LatencyWindow, ServiceConfig, Shell, check_config,
                                   service_main)

SERVICE = "controller"
log = _log.get(SERVICE)


class ControllerServiceConfig(ServiceConfig, forbid_unknown_fields=True, frozen=True, kw_only=True):
    mission: str = "figure8"  # built-in mission name or a mission .toml (track, vehicle, controller)
    overrides: list[str] = msgspec.field(default_factory=list)  # "key=value" of mission keys
    deadline_s: float = 0.01
    debug_every: int = 5  # control/debug every n-th step (100 Hz / 5 = 20 Hz); 0 = off
    debug_tangent_space: bool = True
    reset_on_activate: bool = True
    warm_up: bool = True  # run a few drift steps on a scratch core before going live (JIT caches)


def check_controller_config(cfg: ControllerServiceConfig, where: str = "config") -> None:
    from driftgate.mission.config import SettingsError, mission_with_overrides

    check_config(cfg, where)
    if not 0 < cfg.deadline_s <= 1.0:
        raise ConfigFileError(f"{where}: deadline_s={cfg.deadline_s}: expected (0, 1]")
    if cfg.debug_every < 0:
        raise ConfigFileError(f"{where}: debug_every={cfg.debug_every}: expected >= 0")
    try:
        mission_with_overrides(cfg.mission, list(cfg.overrides))
    except SettingsError as exc:
        raise ConfigFileError(f"{where}: {exc}") from None


def warm_up(mission) -> None:
    """Step a scratch core through launch and drift states so every numba function is loaded."""
    from driftgate.controller.base import make_controller
    from driftgate.controller.node import debug_message

    ctrl = make_controller(mission)
    fb = m.VehicleFeedback()
    ins0 = m.InsState()
    ctrl.reset(ins0, fb)
    for k in range(3):
        ctrl.step(msgspec.structs.replace(ins0, t_ns=k * 10_000_000, seq=k + 1), fb)
    eq = mission.equilibrium
    if eq is None:
        return
    traj = mission.traj
    idx = int(next(i for i, d in enumerate(traj.in_drift) if d))
    beta = eq.beta_rad if traj.kappa[idx] >= 0 else -eq.beta_rad
    psi = float(traj.psi_path[idx]) - beta
    V = eq.speed_mps
    ctrl = make_controller(mission)
    fbd = m.VehicleFeedback(steer_angle_rad=eq.steer_rad, engine_torque_nm=eq.engine_torque_nm,
                            wheel_speed_rear_radps=eq.wheel_speed_radps)
    ins = m.InsState(x_m=float(traj.x[idx]), y_m=float(traj.y[idx]), psi_rad=psi, vx_mps=V * math.cos(beta),
                     vy_mps=V * math.sin(beta), yaw_rate_radps=eq.yaw_rate_radps, speed_mps=V, beta_rad=beta)
    ctrl.reset(ins, fbd)
    for k in range(5):
        ctrl.step(msgspec.structs.replace(ins, t_ns=k * 10_000_000, seq=k + 1), fbd)
        debug_message(ctrl, k * 10_000_000)


def run(cfg: ControllerServiceConfig, shell: Shell | None = None) -> int:
    from driftgate.controller.base import make_controller
    from driftgate.controller.node import TIMER_PERIOD_NS, ControllerNode
    from driftgate.mission.build import build_mission
    from driftgate.mission.config import mission_with_overrides

    mission = build_mission(mission_with_overrides(cfg.mission, list(cfg.overrides)))
    if cfg.warm_up:
        t0 = time.perf_counter()
        warm_up(mission)
        log.info("warm-up %.2f s", time.perf_counter() - t0)
    node = ControllerNode(make_controller(mission), reset_on_activate=cfg.reset_on_activate,
                          debug_every=cfg.debug_every, debug_tangent_space=cfg.debug_tangent_space)

    own = shell is None
    shell = shell or Shell(SERVICE, cfg)
    try:
        cmd_pub = shell.publisher("control/command")
        dbg_pub = shell.publisher("control/debug", express=False)
        lat = LatencyWindow()  # ins/state receive -> command published (wall clock)
        step_lat = LatencyWindow()  # of which the step (node.on_ins), the rest is the command's put
        loop = {"worst_ms": 0.0, "last_ins_t": None}
        gaps = InputGapLog(SERVICE, "ins/state", not shell.simulated)

        def note() -> str:
            return (f"steps={node.steps} mode={node.mode} worst_ms={loop['worst_ms']:.2f} {lat.text()} "
                    f"{step_lat.text('step_ms')}")

        def on_ins(ins: m.InsState, t: int) -> None:
            """One control step, in the Zenoh callback that delivered `ins` (the command is published
            before the callback returns, the decimated control/debug after it)."""
            w0 = time.monotonic_ns()
            gaps.arrived(w0)
            try:
                cmd = node.step(ins)
            except Exception as exc:  # a broken core is fatal: stop loudly, the gateway safe-stops
                shell.fail(exc)
                return
            step_lat.add(time.monotonic_ns() - w0)
            cmd_pub.put(m.encode(cmd))
            w1 = time.monotonic_ns()
            lat.add(w1 - w0)
            loop["last_ins_t"] = t
            lat_ms = (w1 - w0) * 1e-6
            loop["worst_ms"] = max(loop["worst_ms"], lat_ms)
            if w1 - w0 > cfg.deadline_s * 1e9:
                shell.deadline_misses += 1
                log.warning("deadline miss: step %d (mode %s) %.1f ms from ins/state receive to publish",
                            node.steps, cmd.mode, lat_ms)
            try:  # after the command: the trackside view is not on the latency path
                debug = node.debug(cmd)
            except Exception as exc:
                shell.fail(exc)
                return
            if debug is not None:
                try:
                    dbg_pub.put(m.encode(debug))
                except (ValueError, msgspec.ValidationError):
                    shell.errors.count("debug")

        def heartbeat(t: int) -> None:
            last = loop["last_ins_t"]
            if last is None or t - last > 50_000_000:
                shell.beat(t, m.HEALTH_DEGRADED, note="no ins/state")
            else:
                shell.beat(t, note=note)

        def ins_watch(t: int) -> None:
            """No ins/state for 50 ms while in control (the estimator dead): ABORT (node.on_timer)."""
            cmd = node.on_timer(t)
            if cmd is not None:
                if node.ins_lost_at_ns == t:  # the first tick of this outage
                    age = (t - node.last_ins_ns) * 1e-6 if node.last_ins_ns is not None else float("nan")
                    log.warning("ABORT at t=%.3f s: no ins/state for %.1f ms (the INS watch)", t * 1e-9, age)
                cmd_pub.put(m.encode(cmd))

        shell.subscribe("ins/state", on_ins)
        shell.subscribe("vehicle/feedback", lambda fb, _t: node.on_feedback(fb))
        shell.every(100_000_000, heartbeat, counted=False)
        # publishes only when the INS is gone (then the lockstep's counts carry the commands)
        shell.every(TIMER_PERIOD_NS, ins_watch, counted=False)
        said = f"mission {mission.config.name}, core {type(node.core).__name__}, {cfg.clock.mode} clock"
        log.info("%s", said)
        shell.ready(f"controller: {said}")  # warmed up, subscriptions declared
        shell.run_timers()
        return 1 if shell.failed else 0
    finally:
        shell.stop.set()
        if own:
            with shell.lock:  # no step may run on a closed session
                shell.close()


def main(config_path: str) -> int:
    return service_main(config_path, ControllerServiceConfig, check_controller_config, run)
