"""Reference trajectories: a general curvature-profile path builder and the paper's manoeuvres.

A path is a list of `Element`s (straight, arc, clothoid with curvature linear in arc length),
chained from a start pose (x0, y0, psi0) in the local track frame (ENU metres, ISO: psi
counter-clockwise from +x). Positions are integrated exactly: the heading is a quadratic
polynomial of arc length inside each element, and x, y are integrated with 8-point
Gauss-Legendre quadrature over sub-intervals of at most 0.25 m (error ~1e-13 m; the tests check
it against scipy.special.fresnel). The result is sampled at a uniform spacing
ds = L_total / ceil(L_total / ds_target), so the first sample is the start pose and the last
sample the end point exactly.

Reference profiles on each sample (all float64, C-contiguous):
  s, x, y, psi_path (tangent heading, *continuous/unwrapped*), kappa, beta_ref, dbeta_ref_ds,
  r_ref, V_ref, a_ref (= V dV/ds, the reference acceleration along the path), phi_dot_ref,
  segment_id / segment (label), in_drift, lap, element.
Relations: the reference course angle is the path tangent, phi_dot_ref = kappa * V_ref,
r_ref = kappa * V_ref - dbeta_ref/ds * V_ref (from phi = psi + beta).

Sideslip convention (docs/CONVENTIONS.md): a counter-clockwise drift (kappa > 0) has
beta_ref = -beta_ref_rad < 0, a clockwise drift +beta_ref_rad. beta_ref is a C1 profile:
between consecutive knots it is a cosine blend b0 + (b1 - b0) (1 - cos(pi u)) / 2 (zero slope at
both knots), so it changes sign through a transition as -b cos(pi u) and ramps in/out at
entry/exit.

Speed: drift elements take V from `v_drift(|kappa|, |beta|)` (the drift equilibrium; a float
means a constant), elements flagged `hold_speed` (entry, transitions, exit) interpolate the
neighbouring drift speeds (constant through a figure-eight transition); other elements are
capped by min(v_cruise, sqrt(mu_grip g / |kappa|)); a forward pass limits acceleration from rest
at the start and a backward pass limits deceleration to rest at the end. The final braking zone
outside the drift is relabelled "stop".

No I/O here: `Trajectory.to_table()` returns a dict of arrays for pyarrow.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Sequence

import msgspec
import numpy as np

# ---------------------------------------------------------------------------
# Segment labels (fixed ids for the standard ones; custom labels get ids >= len(SEGMENT_LABELS)).
# ---------------------------------------------------------------------------
SEGMENT_LABELS: tuple[str, ...] = (
    "approach", "entry", "circle_ccw", "transition", "circle_cw", "exit", "return", "stop",
)
SEG_APPROACH = 0
SEG_ENTRY = 1
SEG_CIRCLE_CCW = 2
SEG_TRANSITION = 3
SEG_CIRCLE_CW = 4
SEG_EXIT = 5
SEG_RETURN = 6
SEG_STOP = 7

# ---------------------------------------------------------------------------
# Packed reference columns for the numba path matcher (rows of `Trajectory.ref_columns()`).
# ---------------------------------------------------------------------------
REF_KAPPA = 0
REF_BETA = 1
REF_R = 2
REF_V = 3
REF_PSI = 4  # continuous (unwrapped) path tangent heading
REF_DBETA = 5  # d beta_ref / ds
REF_A = 6  # V_ref * dV_ref/ds
REF_SEG = 7  # segment id as float
REF_DRIFT = 8  # 1.0 inside the drift phase
REF_LAP = 9
N_REF = 10

G_STANDARD = 9.81
_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)
_MAX_QUAD_STEP = 0.25  # m, longest Gauss-Legendre sub-interval

# Default drift speed: the paper's figure-eight runs ~13.5 m/s on R = 22 m; other radii keep
# the same lateral acceleration V^2/R (a saturated drift is friction limited).
PAPER_DRIFT_SPEED_MPS = 13.5
PAPER_DRIFT_RADIUS_M = 22.0


def default_drift_speed(radius_m: float) -> float:
    """13.5 m/s at R = 22 m, scaled as sqrt(R) (constant lateral acceleration 8.28 m/s^2)."""
    return PAPER_DRIFT_SPEED_MPS * math.sqrt(radius_m / PAPER_DRIFT_RADIUS_M)


# ---------------------------------------------------------------------------
# Elements
# ---------------------------------------------------------------------------
class Element(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """One piece of a curvature profile: kappa varies linearly from kappa0 to kappa1 over length_m.

    kind: "straight" (kappa0 = kappa1 = 0), "arc" (kappa0 = kappa1), "clothoid".
    drift: the element belongs to the drift phase (in_drift).
    beta: (beta at start, beta at end) knots for beta_ref, or None to blend across the element
          between the surrounding knots.
    hold_speed: in the drift phase, V_ref is interpolated between the neighbouring drift
          elements' speeds instead of evaluating v_drift(|kappa|, |beta|) here.
    lap: lap counter written to the samples of this element.
    """

    kind: str
    length_m: float
    kappa0: float = 0.0
    kappa1: float = 0.0
    label: str = "path"
    drift: bool = False
    beta: tuple[float, float] | None = None
    hold_speed: bool = False
    lap: int = 0

    def __post_init__(self) -> None:
        if self.kind not in ("straight", "arc", "clothoid"):
            raise ValueError(f"element kind must be straight/arc/clothoid, got {self.kind!r}")
        if not (math.isfinite(self.length_m) and self.length_m > 0.0):
            raise ValueError(f"{self.label}: element length must be > 0, got {self.length_m!r}")
        if not (math.isfinite(self.kappa0) and math.isfinite(self.kappa1)):
            raise ValueError(f"{self.label}: curvature must be finite")
        if self.kind == "straight" and (self.kappa0 != 0.0 or self.kappa1 != 0.0):
            raise ValueError(f"{self.label}: a straight has zero curvature")
        if self.kind == "arc" and self.kappa0 != self.kappa1:
            raise ValueError(f"{self.label}: an arc has constant curvature")

    @property
    def heading_change(self) -> float:
        return 0.5 * (self.kappa0 + self.kappa1) * self.length_m


def straight(length_m: float, label: str = "approach", **kw: Any) -> Element:
    return Element("straight", float(length_m), 0.0, 0.0, label, **kw)


def arc(kappa: float, length_m: float, label: str = "circle_ccw", **kw: Any) -> Element:
    return Element("arc", float(length_m), float(kappa), float(kappa), label, **kw)


def clothoid(kappa0: float, kappa1: float, length_m: float, label: str = "transition",
             **kw: Any) -> Element:
    return Element("clothoid", float(length_m), float(kappa0), float(kappa1), label, **kw)


def _heading(el: Element, psi0: float, u: np.ndarray) -> np.ndarray:
    return psi0 + el.kappa0 * u + 0.5 * (el.kappa1 - el.kappa0) / el.length_m * u * u


def _integrate_element(el: Element, pose0: tuple[float, float, float],
                       u_eval: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple[float, float, float]]:
    """Positions at the local arc lengths u_eval (sorted, within [0, L]) and the end pose."""
    x0, y0, psi0 = pose0
    L = el.length_m
    n_fine = max(1, math.ceil(L / _MAX_QUAD_STEP))
    pts = np.unique(np.concatenate([np.linspace(0.0, L, n_fine + 1), u_eval]))
    a, b = pts[:-1], pts[1:]
    mid, half = 0.5 * (a + b), 0.5 * (b - a)
    nodes = mid[:, None] + half[:, None] * _GL_X[None, :]
    th = _heading(el, psi0, nodes)
    px = np.concatenate([[x0], x0 + np.cumsum(half * (np.cos(th) @ _GL_W))])
    py = np.concatenate([[y0], y0 + np.cumsum(half * (np.sin(th) @ _GL_W))])
    k = np.searchsorted(pts, u_eval)
    psi_end = float(_heading(el, psi0, np.array([L]))[0])
    return px[k], py[k], (float(px[-1]), float(py[-1]), psi_end)


def element_poses(elements: Sequence[Element],
                  start: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """Poses (x, y, psi) at the start of every element and at the end: shape (n + 1, 3)."""
    poses = np.empty((len(elements) + 1, 3))
    poses[0] = start
    pose = tuple(float(v) for v in start)
    empty = np.empty(0)
    for j, el in enumerate(elements):
        _, _, pose = _integrate_element(el, pose, empty)
        poses[j + 1] = pose
    return poses


# ---------------------------------------------------------------------------
# beta_ref knots
# ---------------------------------------------------------------------------
def _beta_knots_from_elements(elements: Sequence[Element], s_start: np.ndarray) -> np.ndarray:
    knots: list[tuple[float, float]] = []
    for j, el in enumerate(elements):
        if el.beta is None:
            continue
        for s_k, b_k in ((s_start[j], el.beta[0]), (s_start[j + 1], el.beta[1])):
            if knots and abs(knots[-1][0] - s_k) < 1e-9:
                if abs(knots[-1][1] - b_k) > 1e-12:
                    raise ValueError(
                        f"beta_ref jumps at s = {s_k:.3f} m ({knots[-1][1]} -> {b_k}); "
                        "insert an element with beta=None between them to blend"
                    )
                continue
            knots.append((float(s_k), float(b_k)))
    return np.array(knots, dtype=np.float64).reshape(-1, 2)


def _beta_profile(s: np.ndarray, knots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """C1 cosine blend between knots (s_k, b_k); held constant outside the first/last knot."""
    beta = np.zeros_like(s)
    dbeta = np.zeros_like(s)
    if knots.shape[0] == 0:
        return beta, dbeta
    sk, bk = knots[:, 0], knots[:, 1]
    if np.any(np.diff(sk) <= 0.0):
        raise ValueError("beta knots must have strictly increasing s")
    beta[:] = bk[0]
    beta[s >= sk[-1]] = bk[-1]
    for k in range(len(sk) - 1):
        m = (s >= sk[k]) & (s < sk[k + 1])
        if not np.any(m):
            continue
        span = sk[k + 1] - sk[k]
        u = (s[m] - sk[k]) / span
        db = bk[k + 1] - bk[k]
        beta[m] = bk[k] + db * 0.5 * (1.0 - np.cos(np.pi * u))
        dbeta[m] = db * 0.5 * np.pi * np.sin(np.pi * u) / span
    return beta, dbeta


# ---------------------------------------------------------------------------
# Trajectory
# ---------------------------------------------------------------------------
class Trajectory:
    """A sampled reference trajectory (numpy arrays + metadata). Build with `build_trajectory`,
    `figure_eight` or `circle`."""

    def __init__(self, *, name: str, params: dict[str, Any], elements: list[Element],
                 element_s: np.ndarray, arrays: dict[str, np.ndarray],
                 segment_labels: tuple[str, ...]) -> None:
        self.name = name
        self.params = params
        self.elements = elements
        self.element_s = np.ascontiguousarray(element_s, dtype=np.float64)
        self.segment_labels = segment_labels
        self.s: np.ndarray = arrays["s"]
        self.x: np.ndarray = arrays["x"]
        self.y: np.ndarray = arrays["y"]
        self.psi_path: np.ndarray = arrays["psi_path"]
        self.kappa: np.ndarray = arrays["kappa"]
        self.beta_ref: np.ndarray = arrays["beta_ref"]
        self.dbeta_ref_ds: np.ndarray = arrays["dbeta_ref_ds"]
        self.r_ref: np.ndarray = arrays["r_ref"]
        self.V_ref: np.ndarray = arrays["V_ref"]
        self.a_ref: np.ndarray = arrays["a_ref"]
        self.phi_dot_ref: np.ndarray = arrays["phi_dot_ref"]
        self.segment_id: np.ndarray = arrays["segment_id"]
        self.in_drift: np.ndarray = arrays["in_drift"]
        self.lap: np.ndarray = arrays["lap"]
        self.element: np.ndarray = arrays["element"]

    # -- convenience -------------------------------------------------------
    @property
    def n(self) -> int:
        return int(self.s.shape[0])

    @property
    def length_m(self) -> float:
        return float(self.s[-1])

    @property
    def ds(self) -> float:
        return float(self.s[1] - self.s[0])

    @property
    def segment(self) -> np.ndarray:
        return np.asarray(self.segment_labels, dtype=str)[self.segment_id]

    @property
    def start_pose(self) -> tuple[float, float, float]:
        return float(self.x[0]), float(self.y[0]), float(self.psi_path[0])

    def segment_mask(self, label: str) -> np.ndarray:
        return self.segment_id == self.segment_labels.index(label)

    def runs(self, label: str) -> list[slice]:
        """Contiguous sample runs carrying `label`, in path order."""
        m = self.segment_mask(label).astype(np.int8)
        d = np.diff(np.concatenate([[0], m, [0]]))
        return [slice(int(a), int(b)) for a, b in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1))]

    def ref_columns(self) -> np.ndarray:
        """(N_REF, n) float64 C-contiguous table for `path_matching.interp_ref`."""
        cols = np.empty((N_REF, self.n))
        cols[REF_KAPPA] = self.kappa
        cols[REF_BETA] = self.beta_ref
        cols[REF_R] = self.r_ref
        cols[REF_V] = self.V_ref
        cols[REF_PSI] = self.psi_path
        cols[REF_DBETA] = self.dbeta_ref_ds
        cols[REF_A] = self.a_ref
        cols[REF_SEG] = self.segment_id
        cols[REF_DRIFT] = self.in_drift
        cols[REF_LAP] = self.lap
        return np.ascontiguousarray(cols)

    def to_table(self) -> dict[str, np.ndarray]:
        """Columns for reference.parquet (pyarrow.table(traj.to_table()))."""
        return {
            "s": self.s, "x": self.x, "y": self.y, "kappa": self.kappa,
            "beta_ref": self.beta_ref, "r_ref": self.r_ref, "V_ref": self.V_ref,
            "segment": self.segment, "psi_path": self.psi_path, "in_drift": self.in_drift,
        }

    def __repr__(self) -> str:
        return f"Trajectory({self.name!r}, length={self.length_m:.2f} m, n={self.n}, ds={self.ds:.4f} m)"


def build_trajectory(
    elements: Sequence[Element],
    *,
    start: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ds: float = 0.25,
    beta_knots: np.ndarray | Sequence[tuple[float, float]] | None = None,
    v_drift: float | Callable[[float, float], float] = PAPER_DRIFT_SPEED_MPS,
    v_cruise_mps: float | None = None,
    a_accel_mps2: float = 3.0,
    a_decel_mps2: float = 3.0,
    mu_grip: float = 0.7,
    g: float = G_STANDARD,
    v_start_mps: float = 0.0,
    v_end_mps: float = 0.0,
    name: str = "custom",
    params: dict[str, Any] | None = None,
) -> Trajectory:
    """Integrate `elements` from `start`, sample at uniform ~ds and attach the reference profiles.

    beta_knots: explicit (s, beta) knots; by default taken from the elements' `beta` fields.
    v_drift: constant drift speed or callable (kappa_abs, beta_abs) -> speed.
    v_cruise_mps: speed cap outside the drift (default: the first drift speed, else 10 m/s).
    """
    elements = list(elements)
    if not elements:
        raise ValueError("a path needs at least one element")
    if not (ds > 0.0 and math.isfinite(ds)):
        raise ValueError(f"ds must be > 0, got {ds!r}")
    for nm, val in (("a_accel_mps2", a_accel_mps2), ("a_decel_mps2", a_decel_mps2),
                    ("mu_grip", mu_grip), ("g", g)):
        if not (val > 0.0 and math.isfinite(val)):
            raise ValueError(f"{nm} must be > 0, got {val!r}")
    lengths = np.array([el.length_m for el in elements])
    s_el = np.concatenate([[0.0], np.cumsum(lengths)])
    total = float(s_el[-1])
    n_int = max(1, math.ceil(total / ds - 1e-9))
    s = np.linspace(0.0, total, n_int + 1)
    n = s.shape[0]
    el_idx = np.clip(np.searchsorted(s_el, s, side="right") - 1, 0, len(elements) - 1)

    # -- geometry ------------------------------------------------------------
    x = np.empty(n)
    y = np.empty(n)
    psi = np.empty(n)
    kappa = np.empty(n)
    pose = tuple(float(v) for v in start)
    for j, el in enumerate(elements):
        m = el_idx == j
        u = np.clip(s[m] - s_el[j], 0.0, el.length_m)
        psi0 = pose[2]
        xs, ys, pose = _integrate_element(el, pose, u)
        x[m], y[m] = xs, ys
        psi[m] = _heading(el, psi0, u)
        kappa[m] = el.kappa0 + (el.kappa1 - el.kappa0) * (u / el.length_m)
    drift = np.array([el.drift for el in elements])[el_idx]
    lap = np.array([el.lap for el in elements], dtype=np.int64)[el_idx]

    # -- labels ---------------------------------------------------------------
    labels = list(SEGMENT_LABELS)
    for el in elements:
        if el.label not in labels:
            labels.append(el.label)
    seg = np.array([labels.index(el.label) for el in elements], dtype=np.int64)[el_idx]

    # -- beta_ref ---------------------------------------------------------------
    if beta_knots is None:
        knots = _beta_knots_from_elements(elements, s_el)
    else:
        knots = np.asarray(beta_knots, dtype=np.float64).reshape(-1, 2)
    beta, dbeta = _beta_profile(s, knots)

    # -- V_ref ------------------------------------------------------------------
    hold = np.array([el.hold_speed for el in elements])[el_idx] & drift
    anchor = drift & ~hold
    cap = np.full(n, np.nan)
    if np.any(anchor):
        if callable(v_drift):
            key = np.round(np.stack([np.abs(kappa[anchor]), np.abs(beta[anchor])], axis=1), 9)
            uniq, inv = np.unique(key, axis=0, return_inverse=True)
            vals = np.array([float(v_drift(float(k), float(b))) for k, b in uniq])
            cap[anchor] = vals[inv.ravel()]
        else:
            cap[anchor] = float(v_drift)
        if not np.all(np.isfinite(cap[anchor]) & (cap[anchor] > 0.0)):
            raise ValueError("v_drift must return positive finite speeds")
        ia = np.flatnonzero(anchor)
        ih = np.flatnonzero(hold)
        if ih.size:
            cap[ih] = np.interp(s[ih], s[ia], cap[ia])
    elif np.any(drift):
        v0 = float(v_drift(0.0, 0.0)) if callable(v_drift) else float(v_drift)
        cap[drift] = v0
    if v_cruise_mps is None:
        v_cruise_mps = float(cap[np.flatnonzero(drift)[0]]) if np.any(drift) else 10.0
    grip = np.sqrt(mu_grip * g / np.maximum(np.abs(kappa), 1e-12))
    nd = ~drift
    cap[nd] = np.minimum(v_cruise_mps, grip[nd])
    v = cap.copy()
    h = np.diff(s)
    v[0] = min(v[0], v_start_mps)
    for i in range(1, n):  # acceleration limit from the start
        v[i] = min(v[i], math.sqrt(v[i - 1] ** 2 + 2.0 * a_accel_mps2 * h[i - 1]))
    v_fwd = v.copy()
    v[-1] = min(v[-1], v_end_mps)
    for i in range(n - 2, -1, -1):  # deceleration limit to the end
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2.0 * a_decel_mps2 * h[i]))
    # final braking zone (outside the drift) -> "stop"
    if v_end_mps == 0.0:
        free = np.flatnonzero(v[:-1] >= v_fwd[:-1] - 1e-9)
        k0 = int(free[-1]) + 1 if free.size else 0
        zone = np.zeros(n, dtype=bool)
        zone[k0:] = True
        seg[zone & ~drift] = SEG_STOP
    a_ref = 0.5 * np.gradient(v * v, s)
    r_ref = kappa * v - dbeta * v

    arrays = {
        "s": s, "x": x, "y": y, "psi_path": psi, "kappa": kappa, "beta_ref": beta,
        "dbeta_ref_ds": dbeta, "r_ref": r_ref, "V_ref": v, "a_ref": a_ref,
        "phi_dot_ref": kappa * v, "segment_id": seg, "in_drift": drift, "lap": lap,
        "element": el_idx.astype(np.int64),
    }
    arrays = {k: np.ascontiguousarray(a) for k, a in arrays.items()}
    for k in ("s", "x", "y", "psi_path", "kappa", "beta_ref", "dbeta_ref_ds", "r_ref", "V_ref",
              "a_ref", "phi_dot_ref"):
        arrays[k] = np.ascontiguousarray(arrays[k], dtype=np.float64)
    meta = dict(params or {})
    meta.setdefault("total_length_m", total)
    meta.setdefault("ds_m", float(s[1] - s[0]))
    meta.setdefault("start", [float(v_) for v_ in start])
    meta.setdefault("v_cruise_mps", float(v_cruise_mps))
    return Trajectory(name=name, params=meta, elements=elements, element_s=s_el, arrays=arrays,
                      segment_labels=tuple(labels))


# ---------------------------------------------------------------------------
# Geometry solvers
# ---------------------------------------------------------------------------
def _half_s_offset(radius_m: float, half_length_m: float) -> tuple[float, float]:
    """Half S transition: clothoid from kappa = 1/R to 0 over half_length_m, starting at the
    origin with heading 0 (circle centre at (0, R)). Returns (|M - C|, sigma) with M the end
    point (the S's centre of symmetry) and sigma = angle(C - M) - pi/2."""
    el = clothoid(1.0 / radius_m, 0.0, half_length_m)
    _, _, (mx, my, _) = _integrate_element(el, (0.0, 0.0, 0.0), np.empty(0))
    wx, wy = -mx, radius_m - my
    return math.hypot(wx, wy), math.atan2(wy, wx) - 0.5 * math.pi


def solve_s_transition(radius_m: float, center_distance_m: float) -> tuple[float, float]:
    """Length of the point-symmetric S transition (kappa linear +1/R -> -1/R) joining two
    opposite circles of radius R whose centres are center_distance_m apart.

    Returns (transition_length_m, sigma): the departure heading from circle 1 is
    sigma short of perpendicular to the centre line (heading = alpha_c + pi/2 - sigma, where
    alpha_c is the direction circle 1 -> circle 2)."""
    R, D = float(radius_m), float(center_distance_m)
    if not (R > 0.0 and math.isfinite(R)):
        raise ValueError(f"radius_m must be > 0, got {radius_m!r}")
    if not D > 2.0 * R:
        raise ValueError(
            f"center_distance_m ({D}) must exceed 2 * radius_m ({2 * R}) for a clothoid S transition"
        )
    f = lambda lh: _half_s_offset(R, lh)[0] - 0.5 * D  # noqa: E731
    hi = math.pi * R  # half heading change Lh / (2R) <= pi/2
    if f(hi) < 0.0:
        raise ValueError(f"center_distance_m ({D}) too large for a pure clothoid S with R = {R}")
    from scipy.optimize import brentq  # imported when a path is built (a cached mission needs none)

    lh = brentq(f, 1e-9, hi, xtol=1e-13, rtol=1e-15, maxiter=200)
    return 2.0 * lh, _half_s_offset(R, lh)[1]


def _uturn_offset(radius_m: float, clothoid_m: float) -> float:
    """Lateral displacement of a left U-turn clothoid(0->1/R) + arc + clothoid(1/R->0)."""
    k = 1.0 / radius_m
    arc_len = (math.pi - clothoid_m * k) * radius_m
    els = [clothoid(0.0, k, clothoid_m)] + ([arc(k, arc_len)] if arc_len > 1e-12 else []) + [
        clothoid(k, 0.0, clothoid_m)]
    return float(element_poses(els)[-1, 1])


def solve_uturn_radius(width_m: float, clothoid_m: float) -> float:
    """Arc radius of a symmetric clothoid-arc-clothoid U-turn whose lateral offset is width_m."""
    lo = clothoid_m / math.pi * (1.0 + 1e-9) if clothoid_m > 0 else 1e-6
    f = lambda r: _uturn_offset(r, clothoid_m) - width_m  # noqa: E731
    if f(lo) > 0.0:
        raise ValueError(f"U-turn of width {width_m:.2f} m impossible with {clothoid_m} m clothoids")
    hi = max(width_m, 1.0)
    while f(hi) < 0.0:
        hi *= 2.0
    from scipy.optimize import brentq

    return brentq(f, lo, hi, xtol=1e-12, rtol=1e-15, maxiter=200)


def _along_lateral(pose_xy: np.ndarray, start: tuple[float, float, float]) -> tuple[float, float]:
    c, s_ = math.cos(start[2]), math.sin(start[2])
    dx, dy = float(pose_xy[0]) - start[0], float(pose_xy[1]) - start[1]
    return dx * c + dy * s_, -dx * s_ + dy * c


def _check_positive(**kw: float) -> None:
    for k, v in kw.items():
        if not (math.isfinite(v) and v > 0.0):
            raise ValueError(f"{k} must be a positive finite number, got {v!r}")


def _check_laps(laps: int) -> int:
    if isinstance(laps, bool) or int(laps) != laps or laps < 1:
        raise ValueError(f"laps must be a positive integer, got {laps!r}")
    return int(laps)


# ---------------------------------------------------------------------------
# Built-in manoeuvres
# ---------------------------------------------------------------------------
def figure_eight(
    radius_m: float = 22.0,
    center_distance_m: float = 45.0,
    laps: int = 2,
    beta_ref_rad: float = 0.6,
    *,
    v_drift: float | Callable[[float, float], float] | None = None,
    approach_length_m: float = 70.0,
    clothoid_length_m: float = 10.0,
    entry_arc_m: float = 15.0,
    exit_arc_m: float = 8.0,
    a_accel_mps2: float = 3.0,
    a_decel_mps2: float = 3.0,
    mu_grip: float = 0.7,
    v_cruise_mps: float | None = None,
    start: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ds: float = 0.25,
    g: float = G_STANDARD,
) -> Trajectory:
    """The paper's figure-eight: two R circles, centres center_distance_m apart, clothoid S
    transitions, from standstill and back to rest at the start.

    Layout (start heading psi0 = "east"): approach straight from the start, entry clothoid
    0 -> 1/R into circle 1 (CCW, beta -b) at its bottom; circle 2 (CW, beta +b) lies
    center_distance_m *behind* circle 1 (west), so the approach passes just below circle 2.
    lap k = circle-1 pass, S transition, circle-2 pass, S transition back (the last lap ends
    instead with the exit: arc + clothoid -1/R -> 0 leaving circle 2 at its bottom heading west
    onto the approach line, which is followed back to the start point). The return straight is
    approach_length_m - center_distance_m long. The path crosses itself at the midpoint M of
    the centres; every S transition passes through M.
    """
    laps = _check_laps(laps)
    _check_positive(radius_m=radius_m, center_distance_m=center_distance_m,
                    approach_length_m=approach_length_m, clothoid_length_m=clothoid_length_m,
                    entry_arc_m=entry_arc_m, exit_arc_m=exit_arc_m)
    if not (math.isfinite(beta_ref_rad) and 0.0 <= beta_ref_rad < 0.5 * math.pi):
        raise ValueError(f"beta_ref_rad must be in [0, pi/2), got {beta_ref_rad!r}")
    R, D, b = float(radius_m), float(center_distance_m), float(beta_ref_rad)
    k = 1.0 / R
    lt, sigma = solve_s_transition(R, D)
    hc = clothoid_length_m / (2.0 * R)
    first_c1 = 1.5 * math.pi - sigma - hc - entry_arc_m / R  # circle_ccw angle after the entry
    full = 2.0 * math.pi - 2.0 * sigma
    last_c2 = 0.5 * math.pi - sigma - hc - exit_arc_m / R  # circle_cw angle before the exit
    if first_c1 <= 0.0:
        raise ValueError("entry_arc_m / clothoid_length_m too long: the entry overruns the first transition")
    if last_c2 <= 0.0:
        raise ValueError("exit_arc_m / clothoid_length_m too long for the last circle-2 pass "
                         f"(at most {(0.5 * math.pi - sigma - hc) * R:.2f} m of exit arc)")
    if v_drift is None:
        v_drift = default_drift_speed(R)

    els: list[Element] = [
        straight(approach_length_m, "approach", beta=(0.0, 0.0), lap=0),
        clothoid(0.0, k, clothoid_length_m, "entry", drift=True, hold_speed=True, lap=1),
        arc(k, entry_arc_m, "entry", drift=True, hold_speed=True, lap=1),
    ]
    for lap_i in range(1, laps + 1):
        c1 = first_c1 if lap_i == 1 else full
        els.append(arc(k, c1 * R, "circle_ccw", drift=True, beta=(-b, -b), lap=lap_i))
        els.append(clothoid(k, -k, lt, "transition", drift=True, hold_speed=True, lap=lap_i))
        if lap_i < laps:
            els.append(arc(-k, full * R, "circle_cw", drift=True, beta=(b, b), lap=lap_i))
            els.append(clothoid(-k, k, lt, "transition", drift=True, hold_speed=True, lap=lap_i))
        else:
            els.append(arc(-k, last_c2 * R, "circle_cw", drift=True, beta=(b, b), lap=lap_i))
            els.append(arc(-k, exit_arc_m, "exit", drift=True, hold_speed=True, lap=lap_i))
            els.append(clothoid(-k, 0.0, clothoid_length_m, "exit", drift=True, hold_speed=True,
                                lap=lap_i))
    poses = element_poses(els, start)
    along, lateral = _along_lateral(poses[-1], start)
    if abs(lateral) > 1e-6 or abs(math.remainder(poses[-1, 2] - start[2] - math.pi, 2 * math.pi)) > 1e-9:
        raise RuntimeError(f"figure-eight exit does not land on the approach line (lateral {lateral:.3g} m)")
    if along <= 0.5:
        raise ValueError(
            f"approach_length_m ({approach_length_m}) must exceed center_distance_m ({D}) + 0.5 m: "
            "the exit straight back to the start would be too short"
        )
    els.append(straight(along, "return", beta=(0.0, 0.0), lap=laps))

    # circle centres from the geometry (independent of the sampled path)
    pa = [float(v) for v in poses[2]]  # end of the entry clothoid: on circle 1
    c1 = (pa[0] - R * math.sin(pa[2]), pa[1] + R * math.cos(pa[2]))
    ac = start[2] + math.pi  # direction circle 1 -> circle 2
    c2 = (c1[0] + D * math.cos(ac), c1[1] + D * math.sin(ac))
    params = {
        "radius_m": R, "center_distance_m": D, "laps": laps, "beta_ref_rad": b,
        "approach_length_m": float(approach_length_m), "clothoid_length_m": float(clothoid_length_m),
        "entry_arc_m": float(entry_arc_m), "exit_arc_m": float(exit_arc_m),
        "a_accel_mps2": a_accel_mps2, "a_decel_mps2": a_decel_mps2, "mu_grip": mu_grip,
        "transition_length_m": lt, "transition_sigma_rad": sigma,
        "crossing_angle_rad": 2.0 * (sigma - lt / (4.0 * R)),
        "return_length_m": along,
        "center1": [c1[0], c1[1]], "center2": [c2[0], c2[1]],
        "midpoint": [0.5 * (c1[0] + c2[0]), 0.5 * (c1[1] + c2[1])],
        "v_drift_mps": float(v_drift(k, b)) if callable(v_drift) else float(v_drift),
    }
    return build_trajectory(els, start=start, ds=ds, v_drift=v_drift, v_cruise_mps=v_cruise_mps,
                            a_accel_mps2=a_accel_mps2, a_decel_mps2=a_decel_mps2, mu_grip=mu_grip,
                            g=g, name="figure8", params=params)


def circle(
    radius_m: float = 10.0,
    laps: int = 3,
    beta_ref_rad: float = 0.6,
    *,
    v_drift: float | Callable[[float, float], float] | None = None,
    approach_length_m: float = 40.0,
    clothoid_length_m: float = 8.0,
    entry_arc_m: float = 12.0,
    exit_arc_m: float = 8.0,
    uturn_clothoid_m: float = 6.0,
    final_straight_m: float = 20.0,
    a_accel_mps2: float = 3.0,
    a_decel_mps2: float = 3.0,
    mu_grip: float = 0.7,
    v_cruise_mps: float | None = None,
    start: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ds: float = 0.25,
    g: float = G_STANDARD,
) -> Trajectory:
    """Counter-clockwise drift circle: approach straight, entry (clothoid 0 -> 1/R + arc, beta
    ramps 0 -> -b), `laps` full revolutions plus half a turn, exit at the top heading back
    ("west") with an arc + clothoid 1/R -> 0 (beta -> 0), a straight back past the start, one
    grip U-turn (clothoid-arc-clothoid, radius solved to land on the approach line) and a final
    straight onto the start point. Drift heading change = 2 pi laps + pi."""
    laps = _check_laps(laps)
    _check_positive(radius_m=radius_m, approach_length_m=approach_length_m,
                    clothoid_length_m=clothoid_length_m, entry_arc_m=entry_arc_m,
                    exit_arc_m=exit_arc_m, uturn_clothoid_m=uturn_clothoid_m,
                    final_straight_m=final_straight_m)
    if not (math.isfinite(beta_ref_rad) and 0.0 <= beta_ref_rad < 0.5 * math.pi):
        raise ValueError(f"beta_ref_rad must be in [0, pi/2), got {beta_ref_rad!r}")
    R, b = float(radius_m), float(beta_ref_rad)
    k = 1.0 / R
    hc = clothoid_length_m / (2.0 * R)
    circ = 2.0 * math.pi * laps + math.pi - 2.0 * hc - (entry_arc_m + exit_arc_m) / R
    if circ <= 0.0:
        raise ValueError("entry/exit too long for the circle")
    if v_drift is None:
        v_drift = default_drift_speed(R)
    els: list[Element] = [
        straight(approach_length_m, "approach", beta=(0.0, 0.0), lap=0),
        clothoid(0.0, k, clothoid_length_m, "entry", drift=True, hold_speed=True, lap=1),
        arc(k, entry_arc_m, "entry", drift=True, hold_speed=True, lap=1),
    ]
    # split the circle into revolutions for the lap counter (lap i ends where lap i+1 starts:
    # one revolution after the entry-clothoid end point)
    ang_done = entry_arc_m / R
    lap_i = 1
    remaining = circ
    while remaining > 1e-12:
        seg_ang = min(remaining, 2.0 * math.pi * lap_i - ang_done)
        if seg_ang <= 1e-12:
            lap_i += 1
            continue
        els.append(arc(k, seg_ang * R, "circle_ccw", drift=True, beta=(-b, -b), lap=min(lap_i, laps)))
        ang_done += seg_ang
        remaining -= seg_ang
        lap_i += 1
    els.append(arc(k, exit_arc_m, "exit", drift=True, hold_speed=True, lap=laps))
    els.append(clothoid(k, 0.0, clothoid_length_m, "exit", drift=True, hold_speed=True, lap=laps))
    poses = element_poses(els, start)
    along_e, lat_e = _along_lateral(poses[-1], start)
    if abs(math.remainder(poses[-1, 2] - start[2] - math.pi, 2 * math.pi)) > 1e-9:
        raise RuntimeError("circle exit heading is not reversed")
    ru = solve_uturn_radius(lat_e, uturn_clothoid_m)
    ku = 1.0 / ru
    u_arc = (math.pi - uturn_clothoid_m * ku) * ru
    ret_len = along_e + final_straight_m
    els.append(straight(ret_len, "return", beta=(0.0, 0.0), lap=laps))
    els.append(clothoid(0.0, ku, uturn_clothoid_m, "return", lap=laps))
    if u_arc > 1e-9:
        els.append(arc(ku, u_arc, "return", lap=laps))
    els.append(clothoid(ku, 0.0, uturn_clothoid_m, "return", lap=laps))
    poses = element_poses(els, start)
    along_u, lat_u = _along_lateral(poses[-1], start)
    if abs(lat_u) > 1e-6 or abs(along_u + final_straight_m) > 1e-6:
        raise RuntimeError(f"circle return U-turn misses the approach line ({along_u:.3g}, {lat_u:.3g})")
    els.append(straight(final_straight_m, "return", beta=(0.0, 0.0), lap=laps))
    pa = [float(v) for v in poses[2]]
    c = (pa[0] - R * math.sin(pa[2]), pa[1] + R * math.cos(pa[2]))
    params = {
        "radius_m": R, "laps": laps, "beta_ref_rad": b,
        "approach_length_m": float(approach_length_m), "clothoid_length_m": float(clothoid_length_m),
        "entry_arc_m": float(entry_arc_m), "exit_arc_m": float(exit_arc_m),
        "uturn_clothoid_m": float(uturn_clothoid_m), "uturn_radius_m": ru,
        "final_straight_m": float(final_straight_m), "return_length_m": ret_len,
        "a_accel_mps2": a_accel_mps2, "a_decel_mps2": a_decel_mps2, "mu_grip": mu_grip,
        "center": [c[0], c[1]],
        "v_drift_mps": float(v_drift(k, b)) if callable(v_drift) else float(v_drift),
    }
    return build_trajectory(els, start=start, ds=ds, v_drift=v_drift, v_cruise_mps=v_cruise_mps,
                            a_accel_mps2=a_accel_mps2, a_decel_mps2=a_decel_mps2, mu_grip=mu_grip,
                            g=g, name="circle", params=params)
