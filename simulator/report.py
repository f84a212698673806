"""Run report: one PNG for the trackside / dev engineer.

    plot_run(result, path)                              from a SimResult (``driftgate sim --plot``)
    plot_log(log, reference, metrics, title, path)      from plain column dicts (e.g. parquet files)
    python -m driftgate.simulator.report OUT_DIR [--out FILE]
                                                        re-plot from OUT_DIR/log.parquet,
                                                        reference.parquet, metrics.json
                                                        (+ scenario.json for the name, if present)

Layout (16 x 10 in, 110 dpi): left, the track (reference path thin grey, the driven path
coloured by |beta|, start / end / spin-out markers, equal aspect); right, stacked time series
sharing t: beta, e_lat, dphi, V, the rear axle's friction (the truth under the rear wheels beside the
controller's estimate and the friction its reference is planned on, from controller.parquet when
the run wrote one), delta (deg), engine torque, brake torque, with the drift phase
(``in_drift_phase``) shaded. Spin thresholds are drawn only where they fall inside the data's
own limits (they never stretch an axis). Missing columns are skipped, so older logs still plot.

I/O and matplotlib live here only; nothing in the simulation core imports this module.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .metrics import SPIN_BETA_RAD, SPIN_LATERAL_M, spin_out_mask

FIGSIZE_IN = (16.0, 10.0)
DPI = 110
DRIFT_SHADE = dict(color="tab:orange", alpha=0.12, lw=0)


def _mpl():
    import matplotlib

    if matplotlib.get_backend().lower() != "agg":
        matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _col(d: Mapping[str, Any], key: str, dtype=float) -> np.ndarray | None:
    if key not in d or d[key] is None:
        return None
    return np.asarray(d[key], dtype=dtype)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) index pairs of the True runs of a boolean mask."""
    m = np.asarray(mask, dtype=bool)
    if m.size == 0:
        return []
    edges = np.diff(np.concatenate(([0], m.astype(np.int8), [0])))
    starts = np.flatnonzero(edges == 1)
    stops = np.flatnonzero(edges == -1)
    return list(zip(starts.tolist(), stops.tolist()))


def _fmt(v: Any, spec: str) -> str:
    if isinstance(v, bool) or v is None:
        return str(v)
    try:
        return format(float(v), spec)
    except (TypeError, ValueError):
        return str(v)


def metrics_title(name: str, metrics: Mapping[str, Any]) -> str:
    m = metrics
    return (
        f"{name}   |   max |β| {_fmt(m.get('max_sideslip_rad'), '.3f')} rad   "
        f"max |e| {_fmt(m.get('max_lateral_error_m'), '.2f')} m   "
        f"max |Δφ| {_fmt(m.get('max_heading_error_rad'), '.3f')} rad   "
        f"spun_out {m.get('spun_out')}   completed {m.get('completed')}   "
        f"(sim {_fmt(m.get('sim_time_s'), '.1f')} s)"
    )


def _threshold(ax, level: float, label: str) -> None:
    """Dashed ±level lines, only where they fall inside the current y-limits."""
    lo, hi = ax.get_ylim()
    drawn = False
    for y in (level, -level):
        if lo <= y <= hi:
            ax.axhline(y, color="tab:red", ls="--", lw=0.9, label=None if drawn else label)
            drawn = True
    ax.set_ylim(lo, hi)


def plot_log(
    log: Mapping[str, Any],
    reference: Mapping[str, Any],
    metrics: Mapping[str, Any],
    title: str,
    path: str | Path,
    controller_log: Mapping[str, Any] | None = None,
) -> Path:
    """Write the report PNG for one run from column dicts (log.parquet / reference.parquet, and
    the controller's own trace controller.parquet if given)."""
    plt = _mpl()
    from matplotlib.collections import LineCollection
    from matplotlib.gridspec import GridSpec

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)

    t = _col(log, "t")
    n = 0 if t is None else len(t)
    if t is None:
        t = np.zeros(0)
    x = _col(log, "x")
    y = _col(log, "y")
    beta = _col(log, "beta")
    e_lat = _col(log, "e_lat")
    drift = _col(log, "in_drift_phase", bool)
    if drift is None:
        drift = np.zeros(n, dtype=bool)

    # spin-out point: the first row past drift entry breaking the DESIGN.md rule
    spin_idx = None
    if beta is not None and e_lat is not None and n:
        after_entry = np.cumsum(drift) > 0
        hits = np.flatnonzero(spin_out_mask(beta, e_lat, after_entry))
        if hits.size:
            spin_idx = int(hits[0])

    fig = plt.figure(figsize=FIGSIZE_IN, dpi=DPI)
    panels = [
        "beta", "e_lat", "dphi", "V", "mu", "delta", "tau", "brake",
    ]
    gs = GridSpec(
        len(panels), 2, figure=fig, width_ratios=[1.0, 1.05],
        left=0.05, right=0.985, top=0.93, bottom=0.06, wspace=0.16, hspace=0.12,
    )
    fig.suptitle(title, fontsize=12, fontweight="bold")

    # ---------------------------------------------------------------- track panel
    axp = fig.add_subplot(gs[:, 0])
    rx, ry = _col(reference, "x"), _col(reference, "y")
    if rx is not None and ry is not None and len(rx):
        axp.plot(rx, ry, color="0.55", lw=0.8, label="reference", zorder=1)
    if x is not None and y is not None and n >= 2:
        pts = np.column_stack([x, y]).reshape(-1, 1, 2)
        segs = np.concatenate([pts[:-1], pts[1:]], axis=1)
        cval = np.abs(beta[:-1]) if beta is not None else np.zeros(n - 1)
        vmax = float(np.clip(np.nanmax(cval) if cval.size else 0.0, 0.2, 1.5))
        lc = LineCollection(segs, cmap="viridis", norm=plt.Normalize(0.0, vmax), lw=2.2, zorder=2)
        lc.set_array(cval)
        axp.add_collection(lc)
        cb = fig.colorbar(lc, ax=axp, orientation="horizontal", fraction=0.04, pad=0.06, aspect=40)
        cb.set_label("|β| sideslip [rad]")
        axp.plot(x[0], y[0], marker="o", ms=9, color="tab:green", ls="none", label="start", zorder=4)
        axp.plot(x[-1], y[-1], marker="s", ms=7, mfc="none", mec="k", ls="none", label="end", zorder=4)
        if spin_idx is not None:
            axp.plot(x[spin_idx], y[spin_idx], marker="X", ms=13, color="tab:red", mec="k", ls="none",
                     label=f"spin-out (t={t[spin_idx]:.2f} s)", zorder=5)
        axp.autoscale_view()
    axp.set_aspect("equal", adjustable="datalim")
    axp.set_xlabel("x [m]")
    axp.set_ylabel("y [m]")
    axp.grid(True, lw=0.4, alpha=0.5)
    axp.legend(loc="upper left", fontsize=8, framealpha=0.85)
    axp.set_title("path (colour: |β|)", fontsize=10)

    # ---------------------------------------------------------------- time series
    axes = []
    for i, _ in enumerate(panels):
        ax = fig.add_subplot(gs[i, 1], sharex=axes[0] if axes else None)
        axes.append(ax)

    def line(ax, key, label, scale=1.0, **kw):
        v = _col(log, key)
        if v is None or len(v) != n:
            return False
        ax.plot(t, v * scale, label=label, **kw)
        return True

    deg = 180.0 / math.pi
    a = dict(zip(panels, axes))
    line(a["beta"], "beta", "β", color="tab:blue", lw=1.1)
    line(a["beta"], "beta_ref", "β_ref", color="k", lw=0.9, ls="--")
    a["beta"].set_ylabel("β [rad]")
    line(a["e_lat"], "e_lat", "e_lat", color="tab:purple", lw=1.1)
    a["e_lat"].set_ylabel("e_lat [m]")
    line(a["dphi"], "dphi", "Δφ", color="tab:brown", lw=1.1)
    a["dphi"].set_ylabel("Δφ [rad]")
    line(a["V"], "V", "V", color="tab:blue", lw=1.1)
    line(a["V"], "V_ref", "V_ref", color="k", lw=0.9, ls="--")
    cl = controller_log or {}
    tc = _col(cl, "t")

    def cline(ax, key, label, **kw):
        v = _col(cl, key)
        if tc is None or v is None or len(v) != len(tc) or not len(tc):
            return False
        ax.plot(tc, v, label=label, **kw)
        return True

    cline(a["V"], "V_ref_ctrl", "V_ref (adapted)", color="tab:green", lw=0.9)
    a["V"].set_ylabel("V [m/s]")
    line(a["mu"], "mu_rear", "μ true (rear)", color="k", lw=1.1)
    cline(a["mu"], "mu_est", "μ̂ estimate", color="tab:red", lw=1.0)
    cline(a["mu"], "mu_plan", "μ_plan (reference)", color="tab:green", lw=1.0, ls="--")
    a["mu"].set_ylabel("μ rear")
    line(a["delta"], "delta", "δ", scale=deg, color="tab:blue", lw=1.1)
    line(a["delta"], "delta_cmd", "δ_cmd", scale=deg, color="tab:red", lw=0.8, alpha=0.8)
    a["delta"].set_ylabel("δ road wheel [deg]")
    line(a["tau"], "tau", "τ", color="tab:blue", lw=1.1)
    line(a["tau"], "tau_cmd", "τ_cmd", color="tab:red", lw=0.8, alpha=0.8)
    a["tau"].set_ylabel("τ engine [Nm]")
    line(a["brake"], "brake_cmd", "brake_cmd", color="tab:red", lw=0.8, alpha=0.8)
    line(a["brake"], "brake", "brake", color="tab:blue", lw=1.1)
    a["brake"].set_ylabel("brake [Nm]")

    for ax in axes:
        ax.margins(x=0.0)
        lo, hi = ax.get_ylim()
        if hi - lo < 1e-9:  # flat signals (e.g. brake unused): give the axis some height
            c = 0.5 * (lo + hi)
            ax.set_ylim(c - 1.0, c + 1.0)
    _threshold(a["beta"], SPIN_BETA_RAD, f"spin ±{SPIN_BETA_RAD:g} rad")
    _threshold(a["e_lat"], SPIN_LATERAL_M, f"spin ±{SPIN_LATERAL_M:g} m")

    shade_runs = _runs(drift)
    dt = float(np.median(np.diff(t))) if n >= 2 else 0.0
    for i, ax in enumerate(axes):
        for k, (i0, i1) in enumerate(shade_runs):
            ax.axvspan(t[i0], t[i1 - 1] + dt, label="drift phase" if (k == 0 and i == 0) else None,
                       **DRIFT_SHADE)
        if spin_idx is not None:
            ax.axvline(t[spin_idx], color="tab:red", lw=0.9, alpha=0.8)
        ax.grid(True, lw=0.4, alpha=0.5)
        ax.tick_params(labelsize=8)
        ax.yaxis.label.set_size(9)
        if i < len(axes) - 1:
            ax.tick_params(labelbottom=False)
        handles, labels = ax.get_legend_handles_labels()
        if handles:
            ax.legend(handles, labels, loc="best", fontsize=7, ncol=len(handles), framealpha=0.8,
                      borderpad=0.3, handlelength=1.6, columnspacing=1.0)
    axes[-1].set_xlabel("t [s]")
    if n:
        axes[-1].set_xlim(float(t[0]), float(t[-1]) + dt)
    fig.align_ylabels(axes)

    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def plot_run(result, path: str | Path) -> Path:
    """Report PNG for a `runner.SimResult` (used by ``driftgate sim --plot``)."""
    name = getattr(result.scenario, "name", "run")
    return plot_log(result.log, result.reference, result.metrics, metrics_title(name, result.metrics), path,
                    controller_log=getattr(result, "controller_log", None))


def _read_parquet(p: Path) -> dict[str, np.ndarray]:
    import pyarrow.parquet as pq

    tab = pq.read_table(p)
    return {name: tab.column(name).to_numpy(zero_copy_only=False) for name in tab.column_names}


def plot_dir(out_dir: str | Path, path: str | Path | None = None) -> Path:
    """Re-plot a `driftgate sim` output folder (log/reference parquet + metrics.json)."""
    d = Path(out_dir)
    for f in ("log.parquet", "reference.parquet", "metrics.json"):
        if not (d / f).exists():
            raise FileNotFoundError(f"{d / f}: missing (expected the output folder of `driftgate sim`)")
    log = _read_parquet(d / "log.parquet")
    ref = _read_parquet(d / "reference.parquet")
    metrics = json.loads((d / "metrics.json").read_text())
    name = d.name
    scen = d / "scenario.json"
    if scen.exists():
        try:
            name = json.loads(scen.read_text())["scenario"]["name"]
        except (KeyError, TypeError, ValueError):
            pass
    ctrl = _read_parquet(d / "controller.parquet") if (d / "controller.parquet").exists() else None
    return plot_log(log, ref, metrics, metrics_title(name, metrics), path or d / "report.png", controller_log=ctrl)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m driftgate.simulator.report",
                                 description="re-plot report.png from a `driftgate sim` output folder")
    ap.add_argument("out_dir", help="folder with log.parquet, reference.parquet, metrics.json")
    ap.add_argument("--out", default=None, help="PNG path (default OUT_DIR/report.png)")
    args = ap.parse_args(argv)
    try:
        p = plot_dir(args.out_dir, args.out)
    except (FileNotFoundError, ValueError) as exc:
        print(f"report: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
