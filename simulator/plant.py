"""The plant: the simulator's car.

Two-track model (vehicle/two_track.py) + actuator dead times (delay lines at the
1 kHz tick) + friction map over the track + parameter uncertainty between plant
and controller model, integrated tick by tick with fixed-step RK4 (default) or
adaptive Dormand–Prince (max step 1 ms). The inner loop `advance_ticks` is one
numba call per controller period; it allocates nothing.
"""

from __future__ import annotations

import math

import msgspec
import numpy as np
from numba import njit

from driftgate.vehicle import actuators as act
from driftgate.vehicle import two_track as tt
from driftgate.vehicle.params import C_A, C_B, C_GEAR, C_TF, C_TR, VehicleParams, pack_chassis
from driftgate.vehicle.tire import load_tire, rolling_resistance

from .friction import F_BASE, FrictionMap, friction_at, uniform_map
from .integrators import dopri_advance, make_aux, make_work, rk4_step
from .scenario import PlantConfig, UncertaintyConfig

TICK_S = 1e-3
METHOD_RK4 = 0
METHOD_DOPRI = 1
DOPRI_RTOL = 1e-6
DOPRI_ATOL = 1e-6
MAX_DELAY_S = 1.0


def perturbed_params(vp: VehicleParams, unc: UncertaintyConfig, rng: np.random.Generator | None,
                     mass_kg: float = 0.0) -> VehicleParams:
    """The plant's parameters: nominal (controller's model) times the worst-case scales; mass_kg > 0
    sets the plant's mass instead of the mass scale (the random jitter applies to it too)."""

    def jitter() -> float:
        if rng is None or unc.random_frac <= 0.0:
            return 1.0
        return float(1.0 + rng.uniform(-unc.random_frac, unc.random_frac))

    c = vp.chassis
    a = min(max(c.cg_to_front_axle_m + unc.cg_shift_rear_m * jitter(), 0.3 * c.wheelbase_m), 0.7 * c.wheelbase_m)
    chassis = msgspec.structs.replace(
        c,
        mass_kg=(mass_kg if mass_kg > 0.0 else c.mass_kg * unc.mass_scale) * jitter(),
        yaw_inertia_kgm2=c.yaw_inertia_kgm2 * unc.yaw_inertia_scale * jitter(),
        cg_to_front_axle_m=a,
        cg_height_m=c.cg_height_m * unc.cg_height_scale * jitter(),
    )
    tire = msgspec.structs.replace(vp.tire, lky=vp.tire.lky * unc.cornering_stiffness_scale * jitter())
    return vp.replace(chassis=chassis, tire=tire)


class PlantArrays(msgspec.Struct):
    """Everything the numba loop needs, packed."""

    cp: np.ndarray
    tp: np.ndarray
    sp: np.ndarray
    ep: np.ndarray
    bp: np.ndarray
    delay_n: np.ndarray  # int64[3] dead time in ticks per actuator
    ideal: bool


def pack_plant(vp: VehicleParams, cfg: PlantConfig) -> PlantArrays:
    tp = load_tire(vp=vp)
    cp = pack_chassis(vp, rolling_resistance=rolling_resistance(tp))
    sp = act.pack_steering(vp, TICK_S)
    ep = act.pack_engine(vp)
    bp = act.pack_brake(vp, TICK_S)
    ep[act.E_UP : act.E_UP + act.E_MAX_BP] *= cfg.engine_rate_scale
    ep[act.E_DN : act.E_DN + act.E_MAX_BP] *= cfg.engine_rate_scale
    extra = act.delay_steps_py(cfg.extra_latency_s, TICK_S)
    if cfg.ideal_actuators:
        base = np.zeros(3, dtype=np.int64)
    else:
        base = np.array(
            [act.delay_steps_py(sp[act.S_DEAD] + cfg.steer_dead_time_offset_s, TICK_S),
             act.delay_steps_py(ep[act.E_DEAD], TICK_S),
             act.delay_steps_py(bp[act.B_DEAD], TICK_S)],
            dtype=np.int64,
        )
    return PlantArrays(cp=cp, tp=tp, sp=sp, ep=ep, bp=bp, delay_n=base + extra, ideal=cfg.ideal_actuators)


@njit(cache=True)
def wheel_friction(x, cp, fh, fg, mu_out):
    """Friction scale under each wheel from the map at the wheel's track position."""
    psi = x[tt.S_PSI]
    c = math.cos(psi)
    s = math.sin(psi)
    for i in range(4):
        px = cp[C_A] if i < 2 else -cp[C_B]
        half = 0.5 * (cp[C_TF] if i < 2 else cp[C_TR])
        py = half if (i % 2) == 0 else -half
        wx = x[tt.S_X] + c * px - s * py
        wy = x[tt.S_Y] + s * px + c * py
        mu_out[i] = friction_at(fh, fg, wx, wy)


@njit(cache=True)
def refresh_outputs(x, u, fh, fg, cp, tp, sp, ep, bp, mu, dx, aux):
    """The friction under the wheels and the auxiliary outputs (loads, forces) at state x with the
    inputs u, without integrating (a reset)."""
    wheel_friction(x, cp, fh, fg, mu)
    tt.two_track_rhs(x, u, mu, cp, tp, sp, ep, bp, dx, aux)


@njit(cache=True)
def advance_ticks(
    x, cmd, n_ticks, bank, delay_n, fh, fg, cp, tp, sp, ep, bp, ideal, method, work, aux, h_state, u, mu, outputs
):
    """Advance the plant by n_ticks ticks of 1 ms with the controller command `cmd` held.

    Each tick pushes the command into the actuator delay lines, reads the delayed
    command, looks up the friction under the wheels and integrates; with `outputs` the auxiliary
    outputs (loads, forces: aux) are then evaluated at the final state (without, aux holds the
    integrator's last stage: an advance whose end nobody reads them at). Returns the
    number of right-hand-side evaluations, or -1 when the state is no longer finite (a NaN or inf
    anywhere in the state reaches the velocities and the pose within one tick: every state feeds
    the body's equations, so their sum tells).
    """
    nfev = 0
    for _ in range(n_ticks):
        for k in range(3):
            u[k] = act.delay_push_pop(bank[k], cmd[k], delay_n[k])
        u[tt.U_DELTA] = min(max(u[tt.U_DELTA], -sp[act.S_LOCK]), sp[act.S_LOCK])
        if ideal:
            x[tt.S_DELTA] = u[tt.U_DELTA]
            x[tt.S_DELTA_DOT] = 0.0
            x[tt.S_TAU] = act.engine_target(ep, u[tt.U_TAU], cp[C_GEAR] * x[tt.S_W_R])
            x[tt.S_TB] = min(max(u[tt.U_BRAKE], 0.0), bp[act.B_MAX])
            x[tt.S_TB_DOT] = 0.0
        wheel_friction(x, cp, fh, fg, mu)
        if method == METHOD_RK4:
            rk4_step(x, u, mu, cp, tp, sp, ep, bp, TICK_S, work, aux)
            nfev += 4
        else:
            nfev += dopri_advance(x, u, mu, cp, tp, sp, ep, bp, TICK_S, TICK_S, DOPRI_RTOL, DOPRI_ATOL, work, aux, h_state)
        if ideal:
            x[tt.S_DELTA] = u[tt.U_DELTA]
            x[tt.S_TAU] = act.engine_target(ep, u[tt.U_TAU], cp[C_GEAR] * x[tt.S_W_R])
            x[tt.S_TB] = min(max(u[tt.U_BRAKE], 0.0), bp[act.B_MAX])
    if outputs:  # the auxiliary outputs (loads, forces) at the final state
        tt.two_track_rhs(x, u, mu, cp, tp, sp, ep, bp, work[11], aux)
    if not math.isfinite(x[tt.S_VX] + x[tt.S_VY] + x[tt.S_R] + x[tt.S_X] + x[tt.S_Y] + x[tt.S_W_R]
                         + x[tt.S_DELTA] + x[tt.S_TAU]):
        return -1
    return nfev


class Plant:
    """Stateful shell around `advance_ticks` (one instance per simulation)."""

    def __init__(self, vp: VehicleParams, cfg: PlantConfig, fmap: FrictionMap | None = None):
        self.vp = vp
        self.cfg = cfg
        self.arrays = pack_plant(vp, cfg)
        self.fmap = fmap if fmap is not None else uniform_map(cfg.mu)
        self.method = METHOD_RK4 if cfg.integrator == "rk4" else METHOD_DOPRI
        n_max = int(max(int(self.arrays.delay_n.max()) + 1, 2))
        self.bank = act.delay_bank_init_py(3, n_max, 0.0)
        self.x = tt.initial_state()
        self.work = make_work()
        self.aux = make_aux()
        self.h_state = np.zeros(3)
        self.u = np.zeros(tt.N_INPUT)
        self.mu = np.ones(4)
        self.cmd = np.zeros(3)
        self.t = 0.0
        self.nfev = 0
        self.finite = True  # False once the state became non-finite (advance_ticks)
        self._mu_stepped = False

    def reset(self, x0: np.ndarray, cmd0: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        self.x = np.array(x0, dtype=np.float64)
        self.finite = True
        for k in range(3):
            act.delay_fill_py(self.bank[k], float(cmd0[k]))
        self.cmd[:] = cmd0
        self.u[:] = cmd0
        self.h_state[:] = 0.0
        self.t = 0.0
        a = self.arrays
        refresh_outputs(self.x, self.u, self.fmap.header, self.fmap.grid, a.cp, a.tp, a.sp, a.ep, a.bp, self.mu,
                        self.work[11], self.aux)

    def advance(self, steer_cmd: float, torque_cmd: float, brake_cmd: float, n_ticks: int,
                outputs: bool = True) -> None:
        """n_ticks of 1 ms with the commands held; `outputs`: evaluate `aux` (loads, forces) at the
        end (the INS and the truth read them; the ECU's feedback cycle reads only the state)."""
        step_at = self.cfg.mu_step_at_s
        if step_at > 0.0 and not self._mu_stepped and self.t >= step_at - 1e-9:
            self._mu_stepped = True  # the step in friction (scenario plant.mu_step_at_s)
            f = self.cfg.mu_step_to / self.cfg.mu if self.cfg.mu > 0.0 else 1.0
            h = self.fmap.header.copy()
            h[F_BASE] *= f
            self.fmap = FrictionMap(header=h, grid=np.ascontiguousarray(self.fmap.grid * f))
        self.cmd[0] = steer_cmd
        self.cmd[1] = torque_cmd
        self.cmd[2] = brake_cmd
        a = self.arrays
        nfev = advance_ticks(
            self.x, self.cmd, n_ticks, self.bank, a.delay_n, self.fmap.header, self.fmap.grid,
            a.cp, a.tp, a.sp, a.ep, a.bp, a.ideal, self.method, self.work, self.aux, self.h_state,
            self.u, self.mu, outputs,
        )
        if nfev < 0:
            self.finite = False
        else:
            self.nfev += nfev
        self.t += n_ticks * TICK_S

    @property
    def delayed_inputs(self) -> np.ndarray:
        return self.u
