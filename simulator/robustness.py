"""The robustness map of a Monte Carlo sweep (`driftgate sweep ... --map X,Y`).

Two numeric sweep axes (issue 9: `plant.mu` x `plant.mass_kg`) span the map; each run is a dot
coloured by its maximum lateral error, a spin-out a red cross, a run that raised a black square.
Beside it, `map.md`: the runs binned along X (the issue's table: runs, spin-outs, worst max |β|,
worst and median lateral error of the runs that did not spin, worst β overshoot over β_ref).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

LAT_CAP_M = 3.0  # the colour scale's top: beyond it a run reads as "bad", whatever the value


def _col(d: dict[str, list], key: str) -> np.ndarray:
    return np.array([np.nan if v is None else float(v) for v in d[key]], dtype=float)


def bins(lo: float, hi: float, n: int = 7) -> np.ndarray:
    """Bin edges over [lo, hi] at a round step (1, 2 or 5 times a power of ten) giving about n
    bins: plant.mu 0.7-1.05 -> 0.70, 0.75, ..., 1.05."""
    span = hi - lo
    if not span > 0.0:
        return np.array([lo, hi if hi > lo else lo + 1.0])
    raw = span / max(n, 1)
    mag = 10.0 ** math.floor(math.log10(raw))
    step = next(k * mag for k in (1.0, 2.0, 5.0, 10.0) if k * mag >= raw * 0.999)
    a = math.floor(lo / step + 1e-9) * step
    b = math.ceil(hi / step - 1e-9) * step
    return np.round(np.arange(a, b + 0.5 * step, step), 9)


def binned_rows(table, key: str, edges: Sequence[float], beta_ref_rad: float) -> list[dict[str, Any]]:
    d = table.to_pydict()
    x = _col(d, key)
    err = np.array([e is not None for e in d["error"]])
    spun = np.array([bool(v) for v in d["spun_out"]])
    lat = _col(d, "max_lateral_error_m")
    beta = _col(d, "max_sideslip_rad")
    rows = []
    for i, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
        sel = (x >= a) & ((x < b) if i < len(edges) - 2 else (x <= b))
        ok = sel & ~err
        grip = ok & ~spun
        rows.append({
            "range": f"{a:.3g}–{b:.3g}", "runs": int(sel.sum()), "errors": int((sel & err).sum()),
            "spun_out": int((ok & spun).sum()),
            "worst_beta_rad": float(np.nanmax(beta[ok])) if ok.any() else math.nan,
            "worst_overshoot_rad": float(np.nanmax(beta[ok]) - beta_ref_rad) if ok.any() else math.nan,
            "worst_lat_m": float(np.nanmax(lat[grip])) if grip.any() else math.nan,
            "median_lat_m": float(np.nanmedian(lat[grip])) if grip.any() else math.nan,
        })
    return rows


def markdown(rows: Sequence[dict[str, Any]], key: str) -> str:
    def f(v: float, spec: str = ".2f") -> str:
        return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)

    out = [f"| {key} | runs | spin-outs | errors | worst max β [rad] | worst β − β_ref [rad] | "
           "worst lateral error (no spin) [m] | median lateral error [m] |",
           "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['range']} | {r['runs']} | {r['spun_out']} | {r['errors']} | {f(r['worst_beta_rad'])} | "
                   f"{f(r['worst_overshoot_rad'], '+.2f')} | {f(r['worst_lat_m'])} | {f(r['median_lat_m'])} |")
    return "\n".join(out)


def plot_map(table, x_key: str, y_key: str, path: Path, title: str) -> Path:
    import matplotlib

    if matplotlib.get_backend().lower() != "agg":
        matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    d = table.to_pydict()
    x, y = _col(d, x_key), _col(d, y_key)
    err = np.array([e is not None for e in d["error"]])
    spun = np.array([bool(v) for v in d["spun_out"]]) & ~err
    lat = _col(d, "max_lateral_error_m")
    ok = ~err & ~spun
    fig, ax = plt.subplots(figsize=(9.0, 6.0), dpi=110)
    sc = ax.scatter(x[ok], y[ok], c=np.minimum(lat[ok], LAT_CAP_M), cmap="viridis", vmin=0.0, vmax=LAT_CAP_M,
                    s=36, edgecolors="k", linewidths=0.3, label="completed or stopped (colour: max lateral error)")
    if spun.any():
        ax.scatter(x[spun], y[spun], marker="x", c="tab:red", s=70, linewidths=2.0, label="spun out", zorder=5)
    if err.any():
        ax.scatter(x[err], y[err], marker="s", c="k", s=40, label="error", zorder=5)
    cb = fig.colorbar(sc, ax=ax)
    cb.set_label(f"max lateral error [m] (capped at {LAT_CAP_M:g})")
    ax.set_xlabel(x_key)
    ax.set_ylabel(y_key)
    import textwrap

    ax.set_title("\n".join(textwrap.wrap(title, 90)), fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=3, fontsize=8, frameon=False)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


def write_map(table, x_key: str, y_key: str, out: Path, title: str, beta_ref_rad: float,
              n_bins: int = 7) -> tuple[Path, Path, str]:
    """map.png and map.md (the table binned along x_key) in out; returns them and the table's text."""
    x = _col(table.to_pydict(), x_key)
    finite = x[np.isfinite(x)]
    lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    rows = binned_rows(table, x_key, bins(lo, hi, n_bins), beta_ref_rad)
    text = markdown(rows, x_key)
    png = plot_map(table, x_key, y_key, out / "map.png", title)
    md = out / "map.md"
    md.write_text(f"{title}\n\n{text}\n")
    return png, md, text
