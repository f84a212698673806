"""Parameter sweeps: full-factorial grids and seeded Monte Carlo, run in parallel.

    run_sweep(base, grid=["plant.extra_latency_s=0,0.05,0.1", "controller.predictor=false,true"],
              mc=["plant.mu=0.8:1.0"], n_mc=16, seeds=3, jobs=0, out_dir=Path("out/sweep"),
              progress=True, plot_x=None, plot_y="max_lateral_error_m")

* ``grid`` items ``key=v1,v2,...``: one axis each, full factorial over all axes.
* ``mc`` items ``key=lo:hi``: uniform samples of a numeric key (int keys: integers in
  [lo, hi]); ``n_mc`` draws of all MC keys together from ``numpy.random.default_rng(mc_seed)``,
  so a sweep is reproducible. With a grid as well, every grid point gets the same MC samples
  (common random numbers make the grid points comparable).
* ``seeds`` runs per point with ``sim.seed = base.sim.seed + 0 .. seeds-1`` (0..seeds-1 for the
  built-ins), unless ``sim.seed`` is itself an axis (then each point runs once).
  Neither grid nor MC: the base scenario ``seeds`` times.

Every point is built and validated (``scenario.apply_overrides``) before anything runs: an
unknown key, a bad value or an invalid combination raises SweepError with one line naming it.
Runs go to ``jobs`` worker processes (0: ``os.cpu_count()``; 1: in this process) started with
the 'spawn' context; a run that raises is recorded in the ``error`` column, not fatal.

Outputs in ``out_dir``: ``runs.parquet`` (one row per run: ``run``, one column per axis key in
its native type, ``seed``, every metric of metrics.json, ``error``), ``summary.csv`` (grouped by
the axis values, over seeds), ``summary.png`` (``plot_y`` vs ``plot_x``, one series per value of
the second grid axis, spin-outs marked), ``sweep.json`` (what was swept), and with
``keep_logs=True`` each run's outputs under ``runs/NNNN/``.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any, Callable, Sequence

import msgspec
import numpy as np

from .metrics import METRIC_KEYS
from .scenario import Scenario, ScenarioError, apply_overrides, override_keys

SUMMARY_METRICS = ("max_lateral_error_m", "max_sideslip_rad", "max_heading_error_rad")
FLAG_METRICS = ("spun_out", "completed")
MP_CONTEXT = "spawn"


class SweepError(ValueError):
    """Bad sweep specification (the CLI prints it and exits 2)."""


class Axis(msgspec.Struct, frozen=True):
    key: str
    kind: str  # "grid" | "mc"
    values: tuple  # grid: the parsed values; mc: (lo, hi)
    texts: tuple[str, ...] = ()  # grid: the values as given


class Point(msgspec.Struct, frozen=True):
    """One run of the sweep."""

    index: int
    values: dict[str, Any]  # axis key -> native value
    seed: int
    scenario: Scenario


class Plan(msgspec.Struct, frozen=True):
    axes: list[Axis]
    points: list[Point]

    @property
    def axis_keys(self) -> list[str]:
        return [a.key for a in self.axes]

    @property
    def grid_keys(self) -> list[str]:
        return [a.key for a in self.axes if a.kind == "grid"]


# ---------------------------------------------------------------------------
# planning (pure, no runs)
# ---------------------------------------------------------------------------
def _leaf(sc: Any, key: str) -> Any:
    for part in key.split("."):
        sc = getattr(sc, part)
    return sc


def _check(base: Scenario, flag: str, key: str, text: str) -> Any:
    """Parse `key=text` through apply_overrides; return the native value or raise SweepError."""
    try:
        sc = apply_overrides(base, [f"{key}={text}"])
    except ScenarioError as exc:
        msg = str(exc)
        if msg.startswith("--set "):  # "--set key=text: why" -> "--grid key=text: why"
            raise SweepError(f"{flag} {msg[len('--set '):]}") from None
        raise SweepError(f"{flag} {key}={text.strip()}: {msg}") from None
    return _leaf(sc, key)


def _fmt_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def parse_grid(base: Scenario, item: str) -> Axis:
    keys = override_keys(base)
    if "=" not in item:
        raise SweepError(f"--grid {item!r}: expected key=v1,v2,...")
    key, text = (p.strip() for p in item.split("=", 1))
    if key not in keys:
        raise SweepError(f"--grid {key}: unknown key (see `driftgate scenarios --keys`)")
    texts = tuple(v.strip() for v in text.split(","))
    if not text.strip() or any(not v for v in texts):
        raise SweepError(f"--grid {key}={text}: expected a comma-separated list of values")
    values = tuple(_check(base, "--grid", key, v) for v in texts)
    return Axis(key=key, kind="grid", values=values, texts=texts)


def parse_mc(base: Scenario, item: str) -> Axis:
    keys = override_keys(base)
    if "=" not in item:
        raise SweepError(f"--mc {item!r}: expected key=lo:hi")
    key, text = (p.strip() for p in item.split("=", 1))
    if key not in keys:
        raise SweepError(f"--mc {key}: unknown key (see `driftgate scenarios --keys`)")
    typ = keys[key]
    if typ not in (int, float):
        name = getattr(typ, "__name__", str(typ))
        raise SweepError(f"--mc {key}: Monte Carlo needs a numeric (int or float) key, not {name}; use --grid")
    parts = text.split(":")
    if len(parts) != 2 or not all(p.strip() for p in parts):
        raise SweepError(f"--mc {key}={text}: expected lo:hi")
    lo = _check(base, "--mc", key, parts[0])
    hi = _check(base, "--mc", key, parts[1])
    if not lo <= hi:
        raise SweepError(f"--mc {key}={text}: lo must not exceed hi")
    return Axis(key=key, kind="mc", values=(lo, hi))


def mc_samples(axes: Sequence[Axis], n: int, seed: int, types: dict[str, Any]) -> list[dict[str, Any]]:
    """`n` joint draws of the MC axes, reproducible for a seed (one column per axis, in order)."""
    rng = np.random.default_rng(seed)
    cols: dict[str, list] = {}
    for ax in axes:
        lo, hi = ax.values
        if types[ax.key] is int:
            cols[ax.key] = [int(v) for v in rng.integers(lo, hi, size=n, endpoint=True)]
        else:
            cols[ax.key] = [float(v) for v in rng.uniform(lo, hi, size=n)]
    return [{k: cols[k][i] for k in cols} for i in range(n)]


def plan_sweep(
    base: Scenario,
    grid: Sequence[str] = (),
    mc: Sequence[str] = (),
    n_mc: int = 16,
    seeds: int = 1,
    mc_seed: int = 0,
) -> Plan:
    """Every run of the sweep, each scenario built and validated; raises SweepError."""
    if seeds < 1:
        raise SweepError(f"--seeds {seeds}: must be at least 1")
    if mc and n_mc < 1:
        raise SweepError(f"--samples {n_mc}: must be at least 1 with --mc")
    axes = [parse_grid(base, g) for g in grid] + [parse_mc(base, m) for m in mc]
    seen: set[str] = set()
    for ax in axes:
        if ax.key in seen:
            raise SweepError(f"{ax.key}: given as a sweep axis more than once")
        seen.add(ax.key)
    types = override_keys(base)
    grid_axes = [a for a in axes if a.kind == "grid"]
    mc_axes = [a for a in axes if a.kind == "mc"]
    grid_pts = [dict(zip([a.key for a in grid_axes], combo))
                for combo in itertools.product(*[a.values for a in grid_axes])]
    mc_pts = mc_samples(mc_axes, n_mc, mc_seed, types) if mc_axes else [{}]
    seed_is_axis = "sim.seed" in seen
    seed_list = [None] if seed_is_axis else [base.sim.seed + i for i in range(seeds)]

    points: list[Point] = []
    for gp in grid_pts:
        for mp in mc_pts:
            values = {**gp, **mp}
            assigns = [f"{k}={_fmt_value(v)}" for k, v in values.items()]
            try:
                sc_point = apply_overrides(base, assigns)
            except ScenarioError as exc:
                raise SweepError(f"sweep point {' '.join(assigns)}: {exc}") from None
            for s in seed_list:
                sc = sc_point if s is None else apply_overrides(sc_point, [f"sim.seed={s}"])
                points.append(Point(index=len(points), values=values, seed=sc.sim.seed, scenario=sc))
    return Plan(axes=axes, points=points)


# ---------------------------------------------------------------------------
# running
# ---------------------------------------------------------------------------
def _run_one(point: Point, logs_dir: str | None) -> dict[str, Any]:
    """Worker: one simulation -> one row (metrics + error). Never raises."""
    row: dict[str, Any] = {"error": None}
    try:
        from .runner import run, write_outputs

        res = run(point.scenario, trace=logs_dir is not None)
        row.update(res.metrics)
        if logs_dir is not None:
            write_outputs(res, Path(logs_dir) / f"{point.index:04d}")
    except Exception as exc:  # recorded, not fatal
        row["error"] = f"{type(exc).__name__}: {exc}".splitlines()[0][:500] or type(exc).__name__
    return row


def _warm_outputs() -> None:
    """What the sweep's tables and plots load (pyarrow, matplotlib: ~0.5 s)."""
    import pyarrow.parquet  # noqa: F401

    from .report import _mpl

    _mpl()


def _execute(plan: Plan, jobs: int, logs_dir: str | None, progress: bool,
             on_tail: Callable[[], None] | None = None) -> tuple[list[dict[str, Any]], bool]:
    """Run every point; returns (rows in plan order, interrupted). Ctrl-C stops submitting,
    lets the runs in flight finish, and marks the rest ``error="interrupted"``. `on_tail` runs in a
    thread of its own once every point is submitted and a worker has nothing left to do (a core is
    free: the sweep's last runs), e.g. `_warm_outputs`; it is joined before this returns."""
    from tqdm import tqdm

    n = len(plan.points)
    rows: list[dict[str, Any] | None] = [None] * n
    bar = tqdm(total=n, desc="sweep", unit="run", file=sys.stderr, disable=not progress, dynamic_ncols=True)
    n_spun = n_err = 0
    interrupted = False
    tail: threading.Thread | None = None

    def done(i: int, row: dict[str, Any]) -> None:
        nonlocal n_spun, n_err
        rows[i] = row
        n_err += row.get("error") is not None
        n_spun += bool(row.get("spun_out"))
        bar.set_postfix(spun=n_spun, errors=n_err, refresh=False)
        bar.update(1)

    try:
        if jobs == 1:
            try:
                for p in plan.points:
                    done(p.index, _run_one(p, logs_dir))
            except KeyboardInterrupt:
                interrupted = True
        else:
            import multiprocessing as mp

            ctx = mp.get_context(MP_CONTEXT)
            window = 4 * jobs  # bounded in-flight work: memory stays flat for any sweep size
            todo = iter(plan.points)
            pending: dict[Future, int] = {}
            submitted_all = False
            with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as ex:
                try:
                    while True:
                        while len(pending) < window:
                            p = next(todo, None)
                            if p is None:
                                submitted_all = True
                                break
                            pending[ex.submit(_run_one, p, logs_dir)] = p.index
                        if not pending:
                            break
                        if submitted_all and tail is None and on_tail is not None and len(pending) < jobs:
                            tail = threading.Thread(target=on_tail, name="sweep-tail", daemon=True)
                            tail.start()
                        finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                        for fut in finished:
                            i = pending.pop(fut)
                            try:
                                row = fut.result()
                            except Exception as exc:  # worker died (e.g. BrokenProcessPool)
                                row = {"error": f"{type(exc).__name__}: {exc}".splitlines()[0][:500]}
                            done(i, row)
                except KeyboardInterrupt:
                    interrupted = True
                    ex.shutdown(wait=False, cancel_futures=True)
                except BaseException:
                    ex.shutdown(wait=False, cancel_futures=True)
                    raise
    finally:
        bar.close()
        if tail is not None:
            tail.join()
    return [r if r is not None else {"error": "interrupted" if interrupted else "not run"} for r in rows], interrupted


# ---------------------------------------------------------------------------
# tables
# ---------------------------------------------------------------------------
def _arrow_type(typ: Any):
    import pyarrow as pa

    if typ is bool:
        return pa.bool_()
    if typ is int:
        return pa.int64()
    if typ is float:
        return pa.float64()
    return pa.string()


def runs_table(plan: Plan, rows: Sequence[dict[str, Any]]):
    import pyarrow as pa

    types = override_keys()
    metric_keys = list(METRIC_KEYS)
    for r in rows:
        for k in r:
            if k != "error" and k not in metric_keys:
                metric_keys.append(k)
    fields = [pa.field("run", pa.int64())]
    fields += [pa.field(k, _arrow_type(types[k])) for k in plan.axis_keys]
    fields.append(pa.field("seed", pa.int64()))
    for k in metric_keys:
        sample = next((r[k] for r in rows if r.get(k) is not None), 0.0)
        is_flag = k in FLAG_METRICS or isinstance(sample, (bool, np.bool_))
        fields.append(pa.field(k, pa.bool_() if is_flag else pa.float64()))
    fields.append(pa.field("error", pa.string()))
    schema = pa.schema(fields)
    cols: dict[str, list] = {f.name: [] for f in fields}
    for p, r in zip(plan.points, rows):
        cols["run"].append(p.index)
        for k in plan.axis_keys:
            cols[k].append(p.values[k])
        cols["seed"].append(p.seed)
        for k in metric_keys:
            v = r.get(k)
            cols[k].append(None if v is None else (bool(v) if schema.field(k).type == pa.bool_() else float(v)))
        cols["error"].append(r.get("error"))
    return pa.table(cols, schema=schema)


def summarize(table, group_keys: Sequence[str]) -> list[dict[str, Any]]:
    """Group rows by the axis values (first-appearance order), statistics over seeds.

    Errored runs count in n_errors and are left out of the statistics and rates.
    """
    d = table.to_pydict()
    n = table.num_rows
    groups: dict[tuple, list[int]] = {}
    for i in range(n):
        groups.setdefault(tuple(d[k][i] for k in group_keys), []).append(i)
    out = []
    for gkey, idx in groups.items():
        ok = [i for i in idx if d["error"][i] is None]
        row: dict[str, Any] = dict(zip(group_keys, gkey))
        row["n_runs"] = len(idx)
        row["n_errors"] = len(idx) - len(ok)
        for m in SUMMARY_METRICS:
            v = np.array([d[m][i] for i in ok if m in d and d[m][i] is not None], dtype=float)
            row[f"mean_{m}"] = float(np.mean(v)) if v.size else math.nan
            row[f"max_{m}"] = float(np.max(v)) if v.size else math.nan
        for m, name in (("spun_out", "spin_out_rate"), ("completed", "completion_rate")):
            v = [bool(d[m][i]) for i in ok if m in d and d[m][i] is not None]
            row[name] = float(np.mean(v)) if v else math.nan
        out.append(row)
    return out


def write_summary_csv(summary: Sequence[dict[str, Any]], path: Path) -> Path:
    import csv

    with open(path, "w", newline="") as f:
        if not summary:
            return path
        w = csv.DictWriter(f, fieldnames=list(summary[0]))
        w.writeheader()
        for row in summary:
            w.writerow({k: (_fmt_value(v) if isinstance(v, bool) else v) for k, v in row.items()})
    return path


_SHORT = {
    "n_runs": "n", "n_errors": "err",
    "mean_max_lateral_error_m": "e_mean[m]", "max_max_lateral_error_m": "e_max[m]",
    "mean_max_sideslip_rad": "beta_mean", "max_max_sideslip_rad": "beta_max",
    "mean_max_heading_error_rad": "dphi_mean", "max_max_heading_error_rad": "dphi_max",
    "spin_out_rate": "spin", "completion_rate": "done",
}


def format_summary(summary: Sequence[dict[str, Any]], max_rows: int = 200) -> str:
    if not summary:
        return "(no runs)"
    cols = list(summary[0])
    heads = [_SHORT.get(c, c) for c in cols]

    def cell(v: Any) -> str:
        if isinstance(v, bool):
            return _fmt_value(v)
        if isinstance(v, float):
            return "nan" if math.isnan(v) else f"{v:.4g}"
        return str(v)

    body = [[cell(r[c]) for c in cols] for r in summary[:max_rows]]
    widths = [max(len(h), *(len(b[j]) for b in body)) for j, h in enumerate(heads)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(heads, widths))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(b, widths)) for b in body]
    if len(summary) > max_rows:
        lines.append(f"... {len(summary) - max_rows} more rows in summary.csv")
    lines.append("(per group over seeds: mean/max of max_lateral_error_m (e), max_sideslip_rad (beta), "
                 "max_heading_error_rad (dphi) [rad]; spin-out and completion rates; errored runs excluded)")
    return "\n".join(lines)


# ---------------------------------------------------------------------------
# plot
# ---------------------------------------------------------------------------
def plot_summary(table, plan: Plan, plot_x: str, plot_y: str, path: Path, title: str) -> Path:
    import matplotlib

    if matplotlib.get_backend().lower() != "agg":
        matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    d = table.to_pydict()
    n = table.num_rows
    xs_raw = d[plot_x]
    ys = np.array([np.nan if v is None else float(v) for v in d[plot_y]], dtype=float)
    spun = np.array([bool(v) for v in d.get("spun_out", [False] * n)], dtype=bool)

    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in xs_raw if v is not None)
    if numeric:
        xs = np.array([np.nan if v is None else float(v) for v in xs_raw], dtype=float)
        ticks = None
    else:  # bool / enum axis: categorical positions in first-appearance order
        cats = list(dict.fromkeys(xs_raw))
        xs = np.array([cats.index(v) for v in xs_raw], dtype=float)
        ticks = (list(range(len(cats))), [_fmt_value(c) for c in cats])

    series_key = next((k for k in plan.grid_keys if k != plot_x), None)
    series_vals = list(dict.fromkeys(d[series_key])) if series_key else [None]
    x_is_grid = plot_x in plan.grid_keys or not numeric or plot_x == "seed"

    fig, ax = plt.subplots(figsize=(9.0, 5.5), dpi=110)
    for j, sv in enumerate(series_vals):
        sel = np.ones(n, dtype=bool) if series_key is None else np.array([v == sv for v in d[series_key]])
        color = f"C{j % 10}"
        marker, ls = "osD^vP*"[j % 7], ("-", "--", "-.", ":")[j % 4]
        label = None if series_key is None else f"{series_key}={_fmt_value(sv)}"
        if x_is_grid:
            ux = np.unique(xs[sel & np.isfinite(xs)])
            means = [np.nanmean(ys[sel & (xs == u)]) if np.any(np.isfinite(ys[sel & (xs == u)])) else np.nan
                     for u in ux]
            ax.plot(ux, means, ls=ls, marker=marker, color=color, lw=1.6, ms=6, mfc="none",
                    label=f"{label} (mean)" if label else "mean")
            ax.plot(xs[sel], ys[sel], marker=marker, ls="none", color=color, alpha=0.35, ms=4)
        else:
            order = np.argsort(xs[sel])
            ax.plot(xs[sel][order], ys[sel][order], marker=marker, ls="none", color=color, alpha=0.75, ms=5,
                    label=label or "run")
    if spun.any():
        ax.plot(xs[spun], ys[spun], "x", color="tab:red", ms=9, mew=2.0, ls="none", label="spun out", zorder=5)
    if ticks is not None:
        ax.set_xticks(*ticks)
        ax.set_xlim(-0.5, len(ticks[0]) - 0.5)
    ax.set_xlabel(plot_x)
    ax.set_ylabel(plot_y)
    ax.set_title(title, fontsize=10)
    ax.grid(True, lw=0.4, alpha=0.5)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------
# entry point
# ---------------------------------------------------------------------------
def run_sweep(
    base: Scenario,
    grid: Sequence[str],
    mc: Sequence[str],
    n_mc: int,
    seeds: int,
    jobs: int,
    out_dir: Path,
    progress: bool,
    plot_x: str | None,
    plot_y: str,
    keep_logs: bool = False,
    mc_seed: int = 0,
    map_xy: tuple[str, str] | None = None,
):
    """Run the sweep; write runs.parquet, summary.csv, summary.png, sweep.json (and with map_xy,
    two numeric axes, the robustness map: map.png, map.md); return the runs table."""
    plan = plan_sweep(base, grid, mc, n_mc, seeds, mc_seed)
    if jobs < 0:
        raise SweepError(f"--jobs {jobs}: must be >= 0 (0 = one per core)")
    metric_cols = list(METRIC_KEYS)
    if plot_y not in metric_cols:
        raise SweepError(f"--plot-y {plot_y}: not a metric (one of {', '.join(metric_cols)})")
    x_choices = plan.axis_keys + ["seed"]
    if plot_x is None:
        plot_x = plan.axis_keys[0] if plan.axis_keys else "seed"
    elif plot_x not in x_choices:
        raise SweepError(f"--plot-x {plot_x}: not a sweep axis (one of {', '.join(x_choices)})")
    types = override_keys()
    for k in map_xy or ():
        if k not in plan.axis_keys or types.get(k) not in (int, float):
            raise SweepError(f"--map {k}: not a numeric sweep axis (one of "
                             f"{', '.join(a for a in plan.axis_keys if types.get(a) in (int, float))})")

    jobs = jobs or os.cpu_count() or 1
    jobs = max(1, min(jobs, len(plan.points)))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    logs_dir = str(out / "runs") if keep_logs else None

    wall0 = time.perf_counter()
    # pyarrow and matplotlib load while the last runs finish, on the core they leave free
    rows, interrupted = _execute(plan, jobs, logs_dir, progress, on_tail=_warm_outputs)
    wall = time.perf_counter() - wall0
    import pyarrow.parquet as pq

    table = runs_table(plan, rows)
    pq.write_table(table, out / "runs.parquet")
    summary = summarize(table, plan.axis_keys)
    write_summary_csv(summary, out / "summary.csv")
    n_spun = sum(bool(v) for v in table.column("spun_out").to_pylist())
    n_err = sum(v is not None for v in table.column("error").to_pylist())
    title = (f"{base.name}: {plot_y} vs {plot_x} — {table.num_rows} runs, "
             f"{n_spun} spun out, {n_err} errors")
    plot_summary(table, plan, plot_x, plot_y, out / "summary.png", title)
    map_text = None
    if map_xy:
        from .robustness import write_map

        map_title = (f"{base.name}: {table.num_rows} runs, {n_spun} spun out, {n_err} errors — "
                     f"{', '.join(a.key for a in plan.axes)}")
        map_text = write_map(table, map_xy[0], map_xy[1], out, map_title, base.track.beta_ref_rad)[2]
    meta = {
        "base": msgspec.to_builtins(base),
        "grid": list(grid), "mc": list(mc), "n_mc": n_mc, "mc_seed": mc_seed, "seeds": seeds,
        "jobs": jobs, "runs": table.num_rows, "errors": n_err, "spun_out": n_spun,
        "wall_time_s": wall,
    }
    meta["interrupted"] = interrupted
    (out / "sweep.json").write_text(json.dumps(meta, indent=2) + "\n")

    print(f"sweep {base.name}: {table.num_rows} runs on {jobs} worker(s) in {wall:.1f} s "
          f"({n_spun} spun out, {n_err} errors)")
    print(format_summary(summary))
    if n_err:
        first = next(r for r in table.to_pylist() if r["error"] is not None)
        print(f"first error (run {first['run']}): {first['error']}")
    if map_text is not None:
        print(map_text)
    for name in ("runs.parquet", "summary.csv", "summary.png", "sweep.json") + (("map.png", "map.md") if map_xy else ()):
        print(f"  wrote {out / name}")
    if keep_logs:
        print(f"  wrote {out / 'runs'}/NNNN/")
    if interrupted:  # partial results are on disk; let the caller see the interrupt
        print("sweep interrupted: runs not done are marked error='interrupted'", file=sys.stderr)
        raise KeyboardInterrupt
    return table
