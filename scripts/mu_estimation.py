"""Friction estimation against the truth (issue 9, item 2): one `driftgate sim` run per case, the
controller's estimate (controller.parquet: mu_est) against the true friction under the rear
wheels (log.parquet: mu_rear), over the drift phase after the first 2 s of it.

    PYTHONPATH=src python scripts/mu_estimation.py [--set key=value ...] [--scenario S] [--mus 0.6,0.7,...]
        [--out out/mu_estimation]

Per case: bias (mean of mu_est - mu_true), RMS error, the lag (the shift of mu_est that best
matches the truth, cross-correlation of the de-meaned signals, 0-2 s), and for a step scenario the
detection time (the first time after the step that the estimate is within 0.05 of the new value).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from driftgate.simulator.runner import run, write_outputs
from driftgate.simulator.scenario import apply_overrides, load_scenario


def evaluate(log: dict, ctrl: dict, settle_s: float = 2.0) -> dict:
    t = log["t"]
    drift = np.asarray(log["in_drift_phase"], bool)
    if not drift.any() or not ctrl:
        return {}
    t0, t1 = t[drift][0] + settle_s, t[drift][-1]
    mu_true = np.interp(ctrl["t"], t, log["mu_rear"])
    sel = (ctrl["t"] >= t0) & (ctrl["t"] <= t1)
    if sel.sum() < 50:
        return {}
    est, tru = ctrl["mu_est"][sel], mu_true[sel]
    err = est - tru
    out = {"bias": float(err.mean()), "rms": float(np.sqrt(np.mean(err ** 2))),
           "max_abs": float(np.abs(err).max()), "mu_true_mean": float(tru.mean()),
           "mu_est_mean": float(est.mean()), "mu_plan_end": float(ctrl["mu_plan"][sel][-1])}
    a, b = est - est.mean(), tru - tru.mean()
    if b.std() > 1e-4:
        lags = np.arange(0, 201)
        cc = [np.dot(a[k:], b[: len(b) - k]) / max(len(b) - k, 1) for k in lags]
        out["lag_s"] = float(lags[int(np.argmax(cc))] * 0.01)
    return out


def step_detection(log: dict, ctrl: dict, t_step: float, mu_to: float, tol: float = 0.05) -> dict:
    tc = ctrl["t"]
    after = tc >= t_step
    hit = np.flatnonzero(after & (np.abs(ctrl["mu_est"] - mu_to) <= tol))
    plan = np.flatnonzero(after & (np.abs(ctrl["mu_plan"] - mu_to) <= tol))
    return {"detect_s": float(tc[hit[0]] - t_step) if hit.size else None,
            "plan_s": float(tc[plan[0]] - t_step) if plan.size else None}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="circle10")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--mus", default="")
    ap.add_argument("--out", default="out/mu_estimation")
    args = ap.parse_args(argv)
    base = apply_overrides(load_scenario(args.scenario), args.set)
    cases = [[f"plant.mu={m}"] for m in args.mus.split(",") if m] or [[]]
    rows = []
    for extra in cases:
        sc = apply_overrides(base, extra)
        res = run(sc)
        name = "_".join(e.replace("=", "") for e in extra) or "base"
        write_outputs(res, Path(args.out) / name)
        ev = evaluate(res.log, res.controller_log)
        if sc.plant.mu_step_at_s > 0:
            ev.update(step_detection(res.log, res.controller_log, sc.plant.mu_step_at_s,
                                     sc.plant.mu_step_to * 1.0))
        m = res.metrics
        ev.update(case=" ".join(extra) or "base", spun_out=m["spun_out"], lat=m["max_lateral_error_m"],
                  head=m["max_heading_error_rad"], beta=m["max_sideslip_rad"])
        rows.append(ev)
        print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in ev.items()}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
