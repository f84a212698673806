"""`driftgate bench plant`: the plant's real-time factor and its ratio against solve_ivp.

Process replay of the work the plant really does: the figure-eight runs in lockstep
(closed loop, default worst-case plant, mixed surface) and only the plant's
`advance()` calls are timed — delay lines, friction lookup under the four wheels and
the integrator, 1 kHz, on one core after the JIT warm-up (numba cache). Real-time
factor = simulated seconds / wall seconds spent in the plant; it is measured for the
fixed-step RK4 (the default) and for adaptive Dormand–Prince (max step 1 ms).

The baseline integrates the same model with `scipy.integrate.solve_ivp` (RK45,
max_step 1 ms, rtol = atol = 1e-6) and a pure-Python right-hand side: the very same
`two_track_rhs` source run in a subprocess with NUMBA_DISABLE_JIT=1. It starts from
states recorded in the RK4 run (every 10 ms controller period, inputs and friction
held over the period) so that it integrates the same manoeuvre. Both are measured in
this run and their ratio printed: numbers, not assertions — machines here are shared
and noisy.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

PERIOD_S = 0.01


def _timed_run(seconds: float, integrator: str, record: bool = False) -> dict:
    """Closed-loop figure-eight for `seconds` simulated seconds; wall time of the plant only."""
    from driftgate.simulator import plant as plant_mod
    from driftgate.simulator.runner import run
    from driftgate.simulator.scenario import apply_overrides, load_scenario

    sc = apply_overrides(load_scenario("figure8"), [f"sim.max_time_s={seconds}", f"plant.integrator={integrator}"])
    wall = [0]
    ticks = [0]
    samples: list[np.ndarray] = []
    orig = plant_mod.Plant.advance

    def advance(self, steer, torque, brake, n_ticks, outputs=True):
        if record:  # the state, what the plant is told, for how long (the periods are split at events)
            samples.append(np.concatenate((self.x, [steer, torque, brake], self.u, self.mu, [n_ticks])))
        t0 = time.perf_counter_ns()
        orig(self, steer, torque, brake, n_ticks, outputs)
        wall[0] += time.perf_counter_ns() - t0
        ticks[0] += n_ticks

    plant_mod.Plant.advance = advance
    try:
        t0 = time.perf_counter()
        res = run(sc)
        total = time.perf_counter() - t0
    finally:
        plant_mod.Plant.advance = orig
    sim_s = ticks[0] * plant_mod.TICK_S
    plant_s = wall[0] / 1e9
    out = {
        "integrator": integrator,
        "sim_s": sim_s,
        "plant_wall_s": plant_s,
        "rtf": sim_s / plant_s if plant_s > 0 else float("nan"),
        "closed_loop_wall_s": total,
        "closed_loop_rtf": sim_s / total if total > 0 else float("nan"),
        "nfev": int(getattr(res, "plant_nfev", 0) or 0),
    }
    if record:
        out["samples"] = np.asarray(samples)
    return out


def run_pure_python(module: str, call: str, what: str) -> dict:
    """`module.call` in a subprocess with NUMBA_DISABLE_JIT=1 (the same code as pure Python);
    the call returns a JSON-able dict, printed as the subprocess's last line."""
    code = f"import json; from {module} import *; print(json.dumps({call}))"
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=False,
                          timeout=3600)
    if proc.returncode != 0:
        raise RuntimeError(f"{what} failed:\n{proc.stderr.strip()[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def solve_ivp_baseline(path: str, start: int, count: int) -> dict:
    """Integrate `count` recorded 10 ms periods from `start` with solve_ivp (run with JIT disabled)."""
    from scipy.integrate import solve_ivp

    from driftgate.simulator.plant import pack_plant
    from driftgate.simulator.scenario import load_scenario
    from driftgate.simulator.world import build_world
    from driftgate.vehicle import two_track as tt

    sc = load_scenario("figure8")
    world = build_world(sc)
    a = pack_plant(world.vp_plant, sc.plant)
    rhs = tt.two_track_rhs
    samples = np.load(path)[start : start + count]
    n = tt.N_STATE
    aux = np.zeros(tt.N_AUX)
    nfev = 0
    wall = 0.0
    max_dev = 0.0
    sim_s = 0.0
    for k, row in enumerate(samples):
        x0 = row[:n].copy()
        u = row[n + 3 : n + 6].copy()
        mu = row[n + 6 : n + 10].copy()
        dt = float(row[n + 10]) * 1e-3

        def f(_t, x, u=u, mu=mu):
            dx = np.zeros(n)
            rhs(x, u, mu, a.cp, a.tp, a.sp, a.ep, a.bp, dx, aux)
            return dx

        t0 = time.perf_counter()
        sol = solve_ivp(f, (0.0, dt), x0, method="RK45", max_step=1e-3, rtol=1e-6, atol=1e-6)
        sim_s += dt
        wall += time.perf_counter() - t0
        nfev += int(sol.nfev)
        if k + 1 < len(samples):  # sanity: lands near the next recorded state (longitudinal speed)
            max_dev = max(max_dev, abs(float(sol.y[tt.S_VX, -1] - samples[k + 1][tt.S_VX])))
    return {"sim_s": sim_s, "wall_s": wall, "rtf": sim_s / wall if wall > 0 else float("nan"), "nfev": nfev,
            "max_speed_dev_mps": max_dev}


def bench_plant(seconds: float = 20.0, baseline_seconds: float = 0.5, quiet: bool = False) -> dict:
    if not (seconds > 0 and baseline_seconds > 0):
        raise ValueError("bench plant: --seconds and --baseline-seconds must be positive")
    _timed_run(min(seconds, 2.0), "rk4")  # JIT warm-up (or numba cache load)
    _timed_run(min(seconds, 1.0), "dopri")
    rk4 = _timed_run(seconds, "rk4", record=True)
    dopri = _timed_run(seconds, "dopri")
    samples = rk4.pop("samples")
    per_sample_s = float(np.mean(samples[:, -1])) * 1e-3
    count = max(1, min(int(round(baseline_seconds / per_sample_s)), len(samples)))
    start = max(0, min(len(samples) - count, len(samples) // 2))  # mid-run: in the drift when it is long enough
    with tempfile.TemporaryDirectory(prefix="driftgate-bench-") as tmp:
        path = os.path.join(tmp, "samples.npy")
        np.save(path, samples)
        base = run_pure_python("driftgate.simulator.bench", f"solve_ivp_baseline({path!r}, {start}, {count})",
                               "bench plant: solve_ivp baseline")
    result = {
        "rk4": rk4,
        "dopri": dopri,
        "solve_ivp_pure_python": base,
        "rk4_over_solve_ivp": rk4["rtf"] / base["rtf"],
        "dopri_over_solve_ivp": dopri["rtf"] / base["rtf"],
        "rk4_over_dopri": rk4["rtf"] / dopri["rtf"],
    }
    if not quiet:
        print("driftgate bench plant: figure-eight, closed loop, default worst-case plant, one core, after JIT warm-up")
        print(f"  RK4 1 ms            {rk4['rtf']:9.1f} x real time  ({rk4['sim_s']:.1f} s simulated in "
              f"{rk4['plant_wall_s']:.3f} s of plant time; whole closed loop {rk4['closed_loop_rtf']:.1f} x)")
        print(f"  Dormand-Prince      {dopri['rtf']:9.1f} x real time  ({dopri['nfev'] / max(dopri['sim_s'], 1e-9) / 1e3:.1f} "
              f"RHS evaluations per ms; RK4 {rk4['nfev'] / max(rk4['sim_s'], 1e-9) / 1e3:.1f})")
        print(f"  solve_ivp RK45, pure-Python RHS  {base['rtf']:7.3f} x real time  ({base['sim_s']:.2f} s simulated "
              f"in {base['wall_s']:.1f} s, {base['nfev']} RHS evaluations)")
        print(f"  ratio RK4 / solve_ivp     {result['rk4_over_solve_ivp']:9.0f}")
        print(f"  ratio Dopri / solve_ivp   {result['dopri_over_solve_ivp']:9.0f}")
    return result
