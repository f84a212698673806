"""`driftgate bench controller`: latency of one full drift-controller step.

Process replay (openpilot style): the figure-eight runs once in lockstep while the
controller's inputs (INS state + vehicle feedback) are recorded; a fresh controller
then replays them and every `step()` of the drift modes (predictor + IED + NMI with
tangent space + TSM + wheel-speed loop + brake) is timed with perf_counter_ns.
The same replay runs in a subprocess with NUMBA_DISABLE_JIT=1 — the same code as
pure Python — and the ratio is printed. Numbers, not assertions: machines here are
shared and noisy. What the machine adds is measured beside: every step's minimum over five
replays (its own cost), the steps of each replay that the machine slowed and by how much, its
interruptions of a busy loop, a constant-work loop of the step's length, and what a cold cache
costs the step.
"""

from __future__ import annotations

import functools
import time

import numpy as np
from numba import njit

from .bench import run_pure_python

DRIFT_MODES = (2, 3, 4)
REPEATS = 5  # replays of the same inputs (the per-step minimum over them)
GAP_NS = 10_000  # a busy loop's clock reading this much later than the last one: the machine took the core


@functools.lru_cache(maxsize=2)
def _record(max_steps: int):
    """The figure-eight in lockstep, its controller's inputs recorded (once per process and length:
    every replay and measurement of a bench run replays the same inputs)."""
    from driftgate.controller.base import make_controller
    from driftgate.simulator.runner import run
    from driftgate.simulator.scenario import load_scenario
    from driftgate.simulator.world import build_world

    sc = load_scenario("figure8")
    world = build_world(sc)
    ctrl = make_controller(world.mission)
    inputs = []
    orig = ctrl.step

    def step(ins, fb):
        inputs.append((ins, fb))
        return orig(ins, fb)

    ctrl.step = step
    run(sc, controller=ctrl, world=world)
    return sc, world, inputs[: max_steps if max_steps > 0 else None]


def _replay(world, inputs, boundary: bool, evict: np.ndarray | None = None, every: int = 0):
    """One replay of the recorded inputs through a fresh controller: each drift step's time [us].
    With `evict` (a buffer) and `every` > 0, the buffer is read and written, untimed, before every
    `every`-th input, and the mask of the drift steps that followed an eviction is returned too."""
    from driftgate.controller.base import make_controller

    ctrl = make_controller(world.mission)
    ctrl.reset(*inputs[0])
    times = []
    cold = []
    for k, (ins, fb) in enumerate(inputs):
        evicted = evict is not None and every > 0 and k % every == 0
        if evicted:
            _touch(evict)
        t0 = time.perf_counter_ns()
        cmd = ctrl.step(ins, fb)
        if boundary and cmd.mode in DRIFT_MODES:
            ctrl.tangent_space()
        dt = time.perf_counter_ns() - t0
        if cmd.mode in DRIFT_MODES:
            times.append(dt)
            cold.append(evicted)
    t = np.asarray(times, dtype=float) / 1e3
    return t if evict is None else (t, np.asarray(cold, dtype=bool))


@njit(cache=True)
def _touch(buf):
    """Read and write one value per 64-byte line of buf: the caches (and the TLB) then hold buf,
    not what the step had left there (`cold_cache_timings`)."""
    s = 0.0
    for i in range(0, buf.size, 8):
        s += buf[i]
        buf[i] = s * 1e-300
    return s


def _stats(a: np.ndarray) -> dict:
    return {
        "steps": int(a.size),
        "p50_us": float(np.percentile(a, 50)) if a.size else float("nan"),
        "p99_us": float(np.percentile(a, 99)) if a.size else float("nan"),
        "max_us": float(a.max()) if a.size else float("nan"),
    }


def replay_timings(max_steps: int = 0, boundary: bool = False, repeats: int = 1) -> dict:
    """Percentiles of one replay; with `repeats` > 1 also of every step's minimum over the replays
    (`per_step_min`: the same inputs give the same work, so the minimum is the step's own cost,
    without what the machine added in a given replay) and each replay's own (`replays`)."""
    sc, world, inputs = _record(max_steps)
    runs = [_replay(world, inputs, boundary) for _ in range(max(int(repeats), 1))]
    out = _stats(runs[0])
    if len(runs) > 1:
        own = np.min(np.vstack(runs), axis=0)
        out["replays"] = [{**_stats(a), **hit_stats(a, own)} for a in runs]
        out["per_step_min"] = _stats(own)
    return out


def hit_stats(times_us: np.ndarray, own_us: np.ndarray, threshold_us: float = GAP_NS / 1e3) -> dict:
    """Which steps of one replay the machine slowed: those longer than their own cost (the per-step
    minimum over the replays) by more than `threshold_us`; their fraction and the median and 90th
    percentile of their excess [us]. Once the fraction is above 1 %, the replay's p99 is a hit step."""
    ex = np.asarray(times_us, dtype=float) - np.asarray(own_us, dtype=float)
    hit = ex[ex > threshold_us]
    return {
        "hit_fraction": float(hit.size / ex.size) if ex.size else 0.0,
        "hit_excess_p50_us": float(np.percentile(hit, 50)) if hit.size else 0.0,
        "hit_excess_p90_us": float(np.percentile(hit, 90)) if hit.size else 0.0,
    }


def cold_cache_timings(evict_mib: float = 8.0, every: int = 10, max_steps: int = 0, repeats: int = REPEATS) -> dict:
    """What a cold cache costs the step: `repeats` warm replays alternated with as many in which
    `evict_mib` MiB were read and written, untimed, before every `every`-th input; each evicted
    step's minimum over the cold replays against its minimum over the warm ones (both its own cost,
    the machine's interruptions removed): the excess's p50 and p99 [us]. An interruption of the
    machine that leaves the caches and the TLB to someone else costs a step this refill beyond the
    interruption's own time."""
    sc, world, inputs = _record(max_steps)
    buf = np.ones(max(int(evict_mib * (1 << 20)) // 8, 8))
    _touch(buf)
    warm = []
    cold = []
    mask = None
    for _ in range(max(int(repeats), 1)):
        warm.append(_replay(world, inputs, False))
        t, mask = _replay(world, inputs, False, evict=buf, every=every)
        cold.append(t)
    own = np.min(np.vstack(warm), axis=0)[mask]
    ex = np.min(np.vstack(cold), axis=0)[mask] - own
    return {
        "evict_mib": float(evict_mib),
        "every": int(every),
        "steps": int(ex.size),
        "excess_p50_us": float(np.percentile(ex, 50)) if ex.size else float("nan"),
        "excess_p99_us": float(np.percentile(ex, 99)) if ex.size else float("nan"),
        "own_p50_us": float(np.percentile(own, 50)) if ex.size else float("nan"),
    }


def gap_stats(gaps_ns, duration_ns: int) -> dict:
    """The machine's interruptions of a busy loop from the gaps it saw [ns] over `duration_ns`: their
    rate [1/s], mean and max [us], and the fraction of the loop's time they took."""
    g = np.asarray(gaps_ns, dtype=np.int64)
    return {
        "per_s": float(g.size * 1e9 / duration_ns),
        "mean_us": float(g.mean() / 1e3) if g.size else 0.0,
        "max_us": float(g.max() / 1e3) if g.size else 0.0,
        "busy_fraction": float(g.sum() / duration_ns),
    }


def machine_interruptions(duration_s: float = 1.0, threshold_ns: int = GAP_NS, clock=time.perf_counter_ns) -> dict:
    """How often the machine takes the core from a busy loop (timer ticks, the hypervisor, other
    processes), measured beside the replays: every pair of consecutive clock readings more than
    `threshold_ns` apart is a gap. A step of T us is hit in about rate x T of the steps; once that
    is above 1 %, a replay's p99 reads a step plus an interruption."""
    gaps = []
    t0 = last = clock()
    end = t0 + int(duration_s * 1e9)
    while last < end:
        now = clock()
        if now - last > threshold_ns:
            gaps.append(now - last)
        last = now
    return gap_stats(gaps, max(last - t0, 1))


@njit(cache=True)
def _spin(n, x):
    """n dependent multiply-adds: constant work, no memory, no branches (`constant_work_timings`)."""
    for _ in range(n):
        x = x * 0.999999 + 1e-7
    return x


def constant_work_timings(target_us: float, steps: int, clock=time.perf_counter_ns) -> dict:
    """What the machine does to a step of a given length: a constant-work numba loop calibrated to
    `target_us`, called `steps` times from Python and timed as a replay times the controller's
    step. Its p99 over its p50 is the machine's share of a replay's tail; a step's p99 above the
    loop's is the step's own spread and what an interruption costs it beyond the loop's refill."""
    _spin(10, 1.0)  # compiled (or loaded) outside the timing
    n_cal = 2_000_000
    t0 = clock()
    _spin(n_cal, 1.0)
    per_iter_ns = max((clock() - t0) / n_cal, 1e-3)
    n = max(int(round(target_us * 1e3 / per_iter_ns)), 1)
    out = np.empty(max(int(steps), 1))
    for k in range(out.size):
        t0 = clock()
        _spin(n, 1.0)
        out[k] = clock() - t0
    res = _stats(out / 1e3)
    res["target_us"] = float(target_us)
    res["iterations"] = n
    return res


def bench_controller(baseline_steps: int = 300) -> dict:
    # warm-up: compile (or load the numba cache) outside the timed replay
    replay_timings(max_steps=1200, boundary=True)
    jit = replay_timings(repeats=REPEATS)
    irq = machine_interruptions()
    loop = constant_work_timings(jit["per_step_min"]["p50_us"], jit["steps"])
    cold = cold_cache_timings()
    jit_b = replay_timings(boundary=True)
    # the baseline records the approach too (Stanley) and times only the drift steps
    base = run_pure_python("driftgate.simulator.bench_controller", f"replay_timings(max_steps={int(baseline_steps) + 1000})",
                           "bench controller: numba-disabled baseline")
    out = {
        "jit": jit,
        "jit_with_tangent_space_boundary": jit_b,
        "pure_python": base,
        "speedup_p50": base["p50_us"] / jit["p50_us"],
        "speedup_p99": base["p99_us"] / jit["p99_us"],
        "interruptions": irq,
        "constant_work": loop,
        "cold_cache": cold,
    }
    print("driftgate bench controller: one drift-controller step (figure8 replay, drift modes only)")
    print(f"  {'variant':34s} {'steps':>6s} {'p50 [us]':>10s} {'p99 [us]':>10s} {'max [us]':>10s}")
    for name, r in (("numba", jit), ("numba + tangent-space boundary", jit_b), ("numba disabled (pure Python)", base)):
        print(f"  {name:34s} {r['steps']:6d} {r['p50_us']:10.1f} {r['p99_us']:10.1f} {r['max_us']:10.1f}")
    print(f"  speed-up of numba over pure Python: p50 x{out['speedup_p50']:.1f}, p99 x{out['speedup_p99']:.1f}")
    runs = jit["replays"]
    print(f"  numba, {len(runs)} replays of the same inputs: p50 " + " / ".join(f"{r['p50_us']:.1f}" for r in runs)
          + ", p99 " + " / ".join(f"{r['p99_us']:.1f}" for r in runs) + " us")
    mn = jit["per_step_min"]
    print(f"  numba, every step's minimum over the {len(runs)} replays (its own cost, the machine's interruptions "
          f"removed): p50 {mn['p50_us']:.1f}, p99 {mn['p99_us']:.1f}, max {mn['max_us']:.1f} us")
    print(f"  each replay's steps slower than their own cost by over {GAP_NS / 1e3:.0f} us: "
          + " / ".join(f"{100 * r['hit_fraction']:.1f}" for r in runs) + " %, by a median "
          + " / ".join(f"{r['hit_excess_p50_us']:.1f}" for r in runs) + " us (p90 "
          + " / ".join(f"{r['hit_excess_p90_us']:.1f}" for r in runs) + " us): past 1 % of the steps, a replay's p99 "
          "is one of them")
    print(f"  the step after {cold['evict_mib']:.0f} MiB of memory was read and written (untimed, before every "
          f"{cold['every']}th input; {cold['steps']} steps, each one's minimum over {REPEATS} such replays against its own cost): "
          f"{cold['excess_p50_us']:+.1f} us p50, {cold['excess_p99_us']:+.1f} us p99: what a cold cache and TLB cost it "
          "beyond an interruption's own time")
    hit = irq["per_s"] * mn["p50_us"] * 1e-6
    print(f"  this machine's interruptions of a 1 s busy loop, measured after the replays: {irq['per_s']:.0f}/s longer than "
          f"{GAP_NS / 1e3:.0f} us, mean {irq['mean_us']:.1f} us, max {irq['max_us']:.1f} us ({100 * irq['busy_fraction']:.1f} % of "
          f"the core): a {mn['p50_us']:.0f} us step is hit in ~{100 * hit:.1f} % of the steps"
          + (", so a replay's p99 is a step plus an interruption" if hit > 0.01 else ""))
    p99s = sorted(r["p99_us"] for r in runs)
    print(f"  a constant-work numba loop of the step's own p50 ({loop['target_us']:.0f} us), timed the same way after the "
          f"replays: p50 {loop['p50_us']:.1f}, p99 {loop['p99_us']:.1f}, max {loop['max_us']:.1f} us (the machine's share); "
          f"the replays' median p99 is {p99s[len(p99s) // 2] - loop['p99_us']:+.1f} us from the loop's (the step's own "
          f"spread, p99 - p50 = {mn['p99_us'] - mn['p50_us']:.1f} us, and what an interruption costs it beyond the loop)")
    return out
