"""Magic Formula PAC2002 / MF 5.2 tyre: steady-state Fx and Fy, pure and combined slip.

Equations: Pacejka, "Tire and Vehicle Dynamics", 2nd ed., sec. 4.3.2 (eqs. 4.E1-4.E67) in the
PAC2002 form of the Adams/Tire documentation (the same form Project Chrono's ChPac02Tire
evaluates these .tir files with). Turn slip, inflation pressure, slip-speed friction decay,
relaxation (the plant does that) and Mz/Mx/My are not modelled here.

Sign conventions -- the one place they are mapped
--------------------------------------------------
driftgate (docs/CONVENTIONS.md): alpha > 0 gives Fy > 0 (+y = left), alpha = atan(-vy/|vx|);
kappa > 0 is driving and gives Fx > 0.
The .tir files are in the TYDEX/ISO W-axis system: y is also left, but the slip angle is
alpha_file = atan(+vy/|vx|) = -alpha, which is why PKY1 < 0 there (Fy opposes alpha_file).
kappa and gamma have the same definition in both. So, for a tyre evaluated as measured:

    alpha_file = -alpha,   kappa_file = kappa,   gamma_file = gamma,   Fy = +Fy_file,  Fx = Fx_file

(the lateral force itself is NOT negated: both frames have y to the left). A mirrored tyre
(USE_MODE < 0, or `tire_array(mirror=True)` for the side opposite TYRESIDE) is the
reflection y -> -y of it: alpha_file = +alpha, gamma_file = -gamma, Fy = -Fy_file. The packed
array carries the three signs (T_ALPHA_SIGN, T_GAMMA_SIGN, T_FY_SIGN) and every function
applies them at entry/exit, nowhere else. The slip angle enters the formulas as the angle
itself (as in Adams PAC2002 / Chrono), not as tan(alpha) (the MF-Tyre alpha*).

Symmetry (`symmetric=True`, the driftgate default)
--------------------------------------------------
A symmetric car must give Fy(kappa, -alpha) = -Fy(kappa, alpha) and
Fx(kappa, -alpha) = Fx(kappa, alpha) (at gamma = 0; with camber: under alpha, gamma -> -alpha,
-gamma). The measured tyre breaks that through these terms, which are zeroed:

* LHY = LVY = 0: the pure-slip Fy shifts SHy = (PHY1 + PHY2 dfz) LHY and
  SVy = Fz (PVY1 + PVY2 dfz) LVY LMUY (conicity / ply steer: Fy != 0 at alpha = 0).
* LHX = LVX = 0: the Fx shifts SHx, SVx. They do not break left/right symmetry, but they make a
  free-rolling tyre push/drag (here SHx ~ -0.0018 -> ~190 N at 5.4 kN); driftgate models
  rolling resistance separately (QSY1, `rolling_resistance()`), so F(0, 0) = (0, 0).
* PEY3 = 0: Ey = (PEY1 + PEY2 dfz)(1 - (PEY3 + PEY4 gamma_y) sgn(alpha_y)) LEY gives the two
  sides different curvature (mf_185_80R14: Ey = -0.162 vs +0.170). Zeroing PEY3 is the mean of
  the two sides. PEY4 is kept: its term is even under (alpha, gamma) -> (-alpha, -gamma).
* RBY3 = 0: the alpha shift in Byk = RBY1 cos(atan(RBY2 (alpha - RBY3))) LYKA makes Gyk
  uneven in alpha.
* RHX1 = 0: the alpha shift SHxa in Gxa makes Gxa (hence Fx) uneven in alpha.
* RVY1 = RVY2 = 0: the gamma-independent part of DVyk; SVyk = DVyk sin(RVY5 atan(RVY6 kappa))
  is even in alpha, a kappa-induced side force that does not flip with the slip angle.
  (mf_185_80R14 has RVY6 = 0, so SVyk is zero there anyway.) LVYKA and RVY3..RVY6 are kept.

Kept because they do not break the mirror symmetry: PEX4 (drive/brake curvature asymmetry),
RHY1/RHY2 (kappa shift in Gyk, a drive/brake asymmetry), and the camber terms PHY3, PVY3,
PVY4, PEY4, PKY3, PDY3, RVY3 (they flip with gamma; driftgate passes gamma = 0).

Ranges and degenerate inputs
----------------------------
kappa is clamped to [KPUMIN, KPUMAX], alpha_file to [ALPMIN, ALPMAX] and gamma_file to
[CAMMIN, CAMMAX] (the file's valid ranges; +-inf where the file gives none). Fz is not clamped
to FZMIN/FZMAX: above the fitted range the load polynomials extrapolate (mu_x, mu_y are floored
at 0 should they turn negative, far beyond any car load); fz <= 0 gives (0, 0). A friction
scale mu <= 0 gives zero force (mu multiplies LMUX and LMUY, so it scales the peaks and the
vertical shifts, not the slip stiffnesses).

Coefficient defaults (strictness)
---------------------------------
Scale factors L* absent from the file default to 1. Camber-only coefficients (PDX3, PDY3,
PEY4, PKY3, PHY3, PVY3, PVY4, RVY3) default to 0 -- that is exactly the file's behaviour at
gamma = 0. VXLOW defaults to 1 m/s, QSY1 to 0, the slip ranges to unbounded. Every other
coefficient is required: a missing one raises TirError naming the file and the key; the
combined-slip R* set only when combined slip is evaluated (USE_MODE 4 and not pure_only).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from numba import njit

from .params import DATA_DIR, ParamError, load_params
from .tir import TirError, TirFile, parse_tir_bytes, read_tir_bytes

__all__ = [
    "tire_array",
    "load_tire",
    "default_tire_path",
    "mf_fx_fy",
    "mf_fx_pure",
    "mf_fy_pure",
    "fy_pure_coeffs",
    "fy_pure_at",
    "N_FYC",
    "fx_fy_coeffs",
    "fx_fy_at",
    "fx_at",
    "N_FKC",
    "mf_peak_fx",
    "mf_peak_fy",
    "mf_cornering_stiffness",
    "mf_slip_stiffness",
    "mf_fx_fy_array",
    "rolling_resistance",
    "unloaded_radius",
    "tire_coefficients",
    "T_INDEX",
    "SYMMETRIC_ZEROED",
    "T_SIZE",
]

# ---------------------------------------------------------------------------
# Packed tyre array layout (numba reads module-level ints as compile-time constants).
# ---------------------------------------------------------------------------
# pure longitudinal
T_PCX1 = 0
T_PDX1 = 1
T_PDX2 = 2
T_PDX3 = 3
T_PEX1 = 4
T_PEX2 = 5
T_PEX3 = 6
T_PEX4 = 7
T_PKX1 = 8
T_PKX2 = 9
T_PKX3 = 10
T_PHX1 = 11
T_PHX2 = 12
T_PVX1 = 13
T_PVX2 = 14
# pure lateral
T_PCY1 = 15
T_PDY1 = 16
T_PDY2 = 17
T_PDY3 = 18
T_PEY1 = 19
T_PEY2 = 20
T_PEY3 = 21
T_PEY4 = 22
T_PKY1 = 23
T_PKY2 = 24
T_PKY3 = 25
T_PHY1 = 26
T_PHY2 = 27
T_PHY3 = 28
T_PVY1 = 29
T_PVY2 = 30
T_PVY3 = 31
T_PVY4 = 32
# combined longitudinal
T_RBX1 = 33
T_RBX2 = 34
T_RCX1 = 35
T_REX1 = 36
T_REX2 = 37
T_RHX1 = 38
# combined lateral
T_RBY1 = 39
T_RBY2 = 40
T_RBY3 = 41
T_RCY1 = 42
T_REY1 = 43
T_REY2 = 44
T_RHY1 = 45
T_RHY2 = 46
T_RVY1 = 47
T_RVY2 = 48
T_RVY3 = 49
T_RVY4 = 50
T_RVY5 = 51
T_RVY6 = 52
# scale factors
T_LFZO = 53
T_LCX = 54
T_LMUX = 55
T_LEX = 56
T_LKX = 57
T_LHX = 58
T_LVX = 59
T_LGAX = 60
T_LCY = 61
T_LMUY = 62
T_LEY = 63
T_LKY = 64
T_LHY = 65
T_LVY = 66
T_LGAY = 67
T_LXAL = 68
T_LYKA = 69
T_LVYKA = 70
# general / ranges
T_FNOMIN = 71
T_FZ0P = 72  # Fz0' = FNOMIN * LFZO
T_INV_FZ0P = 73  # 1 / Fz0'
T_KPUMIN = 74
T_KPUMAX = 75
T_ALPMIN = 76  # file sign
T_ALPMAX = 77
T_CAMMIN = 78
T_CAMMAX = 79
T_R0 = 80  # UNLOADED_RADIUS [m]
T_QSY1 = 81  # rolling resistance coefficient My = -QSY1 * R0 * Fz
T_VXLOW = 82  # low-speed threshold [m/s] (used by the plant's slip definitions)
T_USE_FX = 83  # 1.0 if USE_MODE evaluates Fx
T_USE_FY = 84  # 1.0 if USE_MODE evaluates Fy
T_COMBINED = 85  # 1.0: combined slip (Gxa, Gyk, SVyk); 0.0: uncombined
T_ALPHA_SIGN = 86  # alpha_file = T_ALPHA_SIGN * alpha
T_GAMMA_SIGN = 87  # gamma_file = T_GAMMA_SIGN * gamma
T_FY_SIGN = 88  # Fy = T_FY_SIGN * Fy_file
T_SIZE = 89

_PURE_X = ("PCX1", "PDX1", "PDX2", "PDX3", "PEX1", "PEX2", "PEX3", "PEX4",
           "PKX1", "PKX2", "PKX3", "PHX1", "PHX2", "PVX1", "PVX2")
_PURE_Y = ("PCY1", "PDY1", "PDY2", "PDY3", "PEY1", "PEY2", "PEY3", "PEY4", "PKY1", "PKY2",
           "PKY3", "PHY1", "PHY2", "PHY3", "PVY1", "PVY2", "PVY3", "PVY4")
_COMB = ("RBX1", "RBX2", "RCX1", "REX1", "REX2", "RHX1", "RBY1", "RBY2", "RBY3", "RCY1",
         "REY1", "REY2", "RHY1", "RHY2", "RVY1", "RVY2", "RVY3", "RVY4", "RVY5", "RVY6")
_SCALE = ("LFZO", "LCX", "LMUX", "LEX", "LKX", "LHX", "LVX", "LGAX", "LCY", "LMUY", "LEY",
          "LKY", "LHY", "LVY", "LGAY", "LXAL", "LYKA", "LVYKA")
_CAMBER_ONLY = ("PDX3", "PDY3", "PEY4", "PKY3", "PHY3", "PVY3", "PVY4", "RVY3")
_OPTIONAL = {"VXLOW": 1.0, "QSY1": 0.0,
             "KPUMIN": -math.inf, "KPUMAX": math.inf, "ALPMIN": -math.inf, "ALPMAX": math.inf,
             "CAMMIN": -math.inf, "CAMMAX": math.inf}
_REQUIRED_GENERAL = ("FNOMIN", "UNLOADED_RADIUS", "USE_MODE")

#: name -> index for every coefficient taken from the file (for introspection / tests)
T_INDEX: dict[str, int] = {name: globals()[f"T_{name}"] for name in _PURE_X + _PURE_Y + _COMB + _SCALE}
T_INDEX.update({"FNOMIN": T_FNOMIN, "KPUMIN": T_KPUMIN, "KPUMAX": T_KPUMAX,
                "ALPMIN": T_ALPMIN, "ALPMAX": T_ALPMAX, "CAMMIN": T_CAMMIN, "CAMMAX": T_CAMMAX,
                "UNLOADED_RADIUS": T_R0, "QSY1": T_QSY1, "VXLOW": T_VXLOW})
_OVERRIDABLE = frozenset(T_INDEX) | {"USE_MODE"}

_D_MIN = 1e-9  # [N] peak force below which the MF is not evaluated (B would overflow)

#: what `symmetric=True` sets to zero (see the module docstring for why)
SYMMETRIC_ZEROED = ("LHX", "LVX", "LHY", "LVY", "PEY3", "RBY3", "RHX1", "RVY1", "RVY2")

_UNITS = {"LENGTH": {"meter", "metre", "m"}, "FORCE": {"newton", "n"},
          "ANGLE": {"radian", "radians", "rad"}, "MASS": {"kg", "kilogram"},
          "TIME": {"second", "s", "sec"}}


def _where(tir: TirFile, key: str) -> str:
    line = tir.line_of(key)
    return f"{tir.path}:{line}: {key}" if line else f"{tir.path}: {key}"


def tire_array(
    tir: TirFile,
    *,
    nominal_load_n: float | None = None,
    lmux: float = 1.0,
    lmuy: float = 1.0,
    lkx: float = 1.0,
    lky: float = 1.0,
    symmetric: bool = True,
    pure_only: bool = False,
    mirror: bool = False,
    overrides: dict[str, float] | None = None,
) -> np.ndarray:
    """Pack the coefficients of `tir` into a float64 array indexed by the T_* constants.

    Order of application: file values, then `overrides` (names as in the .tir; they replace
    or add file values, unknown names are an error), then `lmux/lmuy/lkx/lky` multiply the
    file's LMUX/LMUY/LKX/LKY, then `nominal_load_n` sets LFZO = nominal_load_n / FNOMIN (so
    Fz0' = nominal_load_n), then `symmetric` zeroes SYMMETRIC_ZEROED.
    `pure_only=True` evaluates uncombined slip (combined weights 1, no R* needed).
    `mirror=True` mirrors the tyre (the side opposite the file's TYRESIDE); USE_MODE < 0
    mirrors too (the two cancel).
    """
    values: dict[str, float] = {}
    for sec in tir.sections.values():
        for key, val in sec.items():
            if isinstance(val, float):
                values[key] = val
    if overrides:
        for key, val in overrides.items():
            if key not in _OVERRIDABLE:
                raise TirError(f"{tir.path}: override {key}: not a coefficient of the PAC2002 model")
            val = float(val)
            if not math.isfinite(val):
                raise TirError(f"{tir.path}: override {key}: must be finite, got {val!r}")
            values[key] = val

    def need(key: str) -> float:
        if key in values:
            return values[key]
        if key in tir:  # present but a string
            raise TirError(f"{_where(tir, key)}: expected a number, got '{tir.get(key)}'")
        raise TirError(f"{tir.path}: {key}: missing from the tyre file")

    _check_format(tir)

    use_mode = need("USE_MODE")
    if use_mode != int(use_mode):
        raise TirError(f"{_where(tir, 'USE_MODE')}: must be an integer, got {use_mode!r}")
    mode = abs(int(use_mode)) % 10
    if mode not in (0, 1, 2, 3, 4):
        raise TirError(f"{_where(tir, 'USE_MODE')}: unsupported mode {int(use_mode)} (0-4, +10, *-1)")
    combined = mode == 4 and not pure_only

    tp = np.zeros(T_SIZE)
    for key in _SCALE:
        tp[T_INDEX[key]] = values.get(key, 1.0)
    for key in _PURE_X + _PURE_Y:
        if key in _CAMBER_ONLY and key not in values:
            tp[T_INDEX[key]] = 0.0
        else:
            tp[T_INDEX[key]] = need(key)
    if combined:
        for key in _COMB:
            if key in _CAMBER_ONLY and key not in values:
                tp[T_INDEX[key]] = 0.0
            else:
                tp[T_INDEX[key]] = need(key)
    for key, default in _OPTIONAL.items():
        tp[T_INDEX[key]] = values.get(key, default)
    tp[T_FNOMIN] = need("FNOMIN")
    tp[T_R0] = need("UNLOADED_RADIUS")

    tp[T_LMUX] *= lmux
    tp[T_LMUY] *= lmuy
    tp[T_LKX] *= lkx
    tp[T_LKY] *= lky
    if nominal_load_n is not None:
        if not (math.isfinite(nominal_load_n) and nominal_load_n > 0.0):
            raise TirError(f"{tir.path}: nominal_load_n must be positive and finite, got {nominal_load_n!r}")
        tp[T_LFZO] = nominal_load_n / tp[T_FNOMIN]
    if symmetric:
        for key in SYMMETRIC_ZEROED:
            tp[T_INDEX[key]] = 0.0

    tp[T_FZ0P] = tp[T_FNOMIN] * tp[T_LFZO]
    tp[T_USE_FX] = 1.0 if mode in (1, 3, 4) else 0.0
    tp[T_USE_FY] = 1.0 if mode in (2, 3, 4) else 0.0
    tp[T_COMBINED] = 1.0 if combined else 0.0
    mirrored = (use_mode < 0) != bool(mirror)
    tp[T_ALPHA_SIGN] = 1.0 if mirrored else -1.0
    tp[T_GAMMA_SIGN] = -1.0 if mirrored else 1.0
    tp[T_FY_SIGN] = -1.0 if mirrored else 1.0

    _check_values(tir, tp)
    tp[T_INV_FZ0P] = 1.0 / tp[T_FZ0P]
    return tp


def _check_format(tir: TirFile) -> None:
    if "PROPERTY_FILE_FORMAT" in tir:
        fmt = tir.get("PROPERTY_FILE_FORMAT")
        if not isinstance(fmt, str) or fmt.strip().upper() != "PAC2002":
            raise TirError(f"{_where(tir, 'PROPERTY_FILE_FORMAT')}: expected 'PAC2002', got {fmt!r}")
    units = tir.sections.get("UNITS", {})
    for key, allowed in _UNITS.items():
        if key in units:
            val = units[key]
            if not isinstance(val, str) or val.strip().lower() not in allowed:
                raise TirError(
                    f"{tir.path}:{tir.lines[('UNITS', key)]}: {key}: only SI units are supported, got {val!r}"
                )


def _check_values(tir: TirFile, tp: np.ndarray) -> None:
    def bad(key: str, what: str) -> TirError:
        return TirError(f"{_where(tir, key)}: {what}, got {tp[T_INDEX[key]]!r}")

    if not np.all(np.isfinite(tp[:T_FNOMIN])):
        key = next(k for k, i in T_INDEX.items() if i < T_FNOMIN and not math.isfinite(tp[i]))
        raise bad(key, "must be finite")
    if not tp[T_FNOMIN] > 0.0:
        raise bad("FNOMIN", "must be positive")
    if not tp[T_LFZO] > 0.0:
        raise bad("LFZO", "must be positive")
    if not tp[T_R0] > 0.0:
        raise bad("UNLOADED_RADIUS", "must be positive")
    if not tp[T_PCX1] * tp[T_LCX] > 0.0:
        raise bad("PCX1", "shape factor PCX1*LCX must be positive")
    if not tp[T_PCY1] * tp[T_LCY] > 0.0:
        raise bad("PCY1", "shape factor PCY1*LCY must be positive")
    if not tp[T_PKY2] > 0.0:
        raise bad("PKY2", "must be positive")
    if not tp[T_PKY1] < 0.0:
        raise bad("PKY1", "must be negative (TYDEX/ISO sign: Fy opposes the file's alpha)")
    if not tp[T_PKX1] > 0.0:
        raise bad("PKX1", "must be positive (driving slip gives driving force)")
    for lo, hi in (("KPUMIN", "KPUMAX"), ("ALPMIN", "ALPMAX"), ("CAMMIN", "CAMMAX")):
        if not tp[T_INDEX[lo]] < tp[T_INDEX[hi]]:
            raise bad(lo, f"must be below {hi}")


def default_tire_path(vp=None) -> Path:
    """The .tir file named by the vehicle parameters (relative to vehicle/data/)."""
    vp = vp if vp is not None else load_params()
    return DATA_DIR / vp.tire.file


def load_tire(path: str | Path | None = None, vp=None) -> np.ndarray:
    """Packed tyre of the vehicle parameters `vp` (default: `load_params()`).

    `path` replaces the .tir file named by `vp.tire.file` (relative to vehicle/data/);
    the scaling (nominal_load_n, lmux, lmuy, lkx, lky, symmetric) always comes from `vp.tire`.
    """
    vp = vp if vp is not None else load_params()
    t = vp.tire
    if t.symmetric not in (0.0, 1.0):
        raise ParamError(f"{vp.source_file}: tire.symmetric must be 0 or 1, got {t.symmetric!r}")
    p = Path(path) if path is not None else default_tire_path(vp)
    data = read_tir_bytes(p)
    # the same file's bytes and the same scaling: the array packed before (a copy)
    key = (data, t.nominal_load_n, t.lmux, t.lmuy, t.lkx, t.lky, t.symmetric, t.lcx, t.lcy)
    if key in _PACKED:
        return _PACKED[key].copy()
    tp = _pack_tire(parse_tir_bytes(data, p), t)
    if len(_PACKED) >= 16:
        _PACKED.clear()
    _PACKED[key] = tp.copy()
    return tp


# load_tire's packed arrays by (file bytes, scaling): a simulation reads its tyre three times (plant,
# controller, predictor), a sweep worker three times a run; parsing the file took ~2 ms each
_PACKED: dict[tuple, np.ndarray] = {}


def _pack_tire(tir: TirFile, t) -> np.ndarray:
    return tire_array(
        tir,
        nominal_load_n=t.nominal_load_n,
        lmux=t.lmux,
        lmuy=t.lmuy,
        lkx=t.lkx,
        lky=t.lky,
        symmetric=bool(t.symmetric),
        overrides={"LCX": tir.number("LCX") * t.lcx if _has(tir, "LCX") else t.lcx,
                   "LCY": tir.number("LCY") * t.lcy if _has(tir, "LCY") else t.lcy},
    )


def _has(tir: TirFile, key: str) -> bool:
    try:
        tir.get(key)
    except TirError:
        return False
    return True


def rolling_resistance(tp: np.ndarray) -> float:
    """Rolling-resistance coefficient QSY1 (My = -QSY1 * R0 * Fz); 0 if the file has none."""
    return float(tp[T_QSY1])


def unloaded_radius(tp: np.ndarray) -> float:
    """UNLOADED_RADIUS R0 of the tyre [m]."""
    return float(tp[T_R0])


def tire_coefficients(tp: np.ndarray) -> dict[str, float]:
    """The packed file coefficients by name (as packed: scaled, symmetrised)."""
    return {name: float(tp[i]) for name, i in T_INDEX.items()}


# ---------------------------------------------------------------------------
# numba kernels: scalar in, scalar out, no allocation.
# ---------------------------------------------------------------------------
@njit(cache=True, fastmath=False)
def _sgn(x):
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return 0.0


@njit(cache=True, fastmath=False)
def _clamp(x, lo, hi):
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


@njit(cache=True, fastmath=False)
def _mf(b, c, d, e, x):
    """D sin(C atan(Bx - E(Bx - atan(Bx))))."""
    bx = b * x
    return d * math.sin(c * math.atan(bx - e * (bx - math.atan(bx))))


@njit(cache=True, fastmath=False)
def _mux(tp, dfz, gamma_f, mu):
    gx = gamma_f * tp[T_LGAX]
    m = (tp[T_PDX1] + tp[T_PDX2] * dfz) * (1.0 - tp[T_PDX3] * gx * gx) * tp[T_LMUX] * mu
    return m if m > 0.0 else 0.0


@njit(cache=True, fastmath=False)
def _muy(tp, dfz, gamma_f, mu):
    gy = gamma_f * tp[T_LGAY]
    m = (tp[T_PDY1] + tp[T_PDY2] * dfz) * (1.0 - tp[T_PDY3] * gy * gy) * tp[T_LMUY] * mu
    return m if m > 0.0 else 0.0


@njit(cache=True, fastmath=False)
def _kxk(tp, fz, dfz):
    return fz * (tp[T_PKX1] + tp[T_PKX2] * dfz) * math.exp(tp[T_PKX3] * dfz) * tp[T_LKX]


@njit(cache=True, fastmath=False)
def _kya_file(tp, fz, gamma_f):
    """Ky in the file's sign (negative): PKY1 Fz0' sin(2 atan(Fz/(PKY2 Fz0'))) (1-PKY3|gy|) LKY."""
    fz0p = tp[T_FZ0P]
    x = fz / (tp[T_PKY2] * fz0p)
    return (tp[T_PKY1] * fz0p * (2.0 * x / (1.0 + x * x))  # sin(2 atan x) = 2x/(1+x^2)
            * (1.0 - tp[T_PKY3] * abs(gamma_f * tp[T_LGAY])) * tp[T_LKY])


# The combined-slip formula's parts below are split in what the slip ratio does not change and what
# it does (`fx_fy_coeffs` / `fx_fy_at`); inline="always" puts them back together at numba's level,
# so `mf_fx_fy` compiles to the single function it was: without it the predictor's f_dyn, which
# calls it four times, ran ~50 % slower (1.60 against 1.04 us an evaluation, one micro-benchmark).
@njit(cache=True, fastmath=False, inline="always")
def _fx0_coeffs(tp, fz, dfz, gamma_f, mu):
    """The slip-ratio-independent part of `_fx0` at one load: (S_Hx, S_Vx, D_x, C_x, B_x, E_x's
    load polynomial); C_x and B_x are 0 where D_x < _D_MIN (no grip: Fx0 = S_Vx)."""
    shx = (tp[T_PHX1] + tp[T_PHX2] * dfz) * tp[T_LHX]
    svx = fz * (tp[T_PVX1] + tp[T_PVX2] * dfz) * tp[T_LVX] * tp[T_LMUX] * mu
    dx = _mux(tp, dfz, gamma_f, mu) * fz
    if dx < _D_MIN:  # no grip (mu ~ 0): avoid B = K / (C D) overflowing
        return shx, svx, dx, 0.0, 0.0, 0.0
    cx = tp[T_PCX1] * tp[T_LCX]
    ex_load = tp[T_PEX1] + (tp[T_PEX2] + tp[T_PEX3] * dfz) * dfz
    bx = _kxk(tp, fz, dfz) / (cx * dx)
    return shx, svx, dx, cx, bx, ex_load


@njit(cache=True, fastmath=False, inline="always")
def _fx0_at(tp, shx, svx, dx, cx, bx, ex_load, kappa):
    """`_fx0` at slip ratio kappa (already clamped) from its `_fx0_coeffs`."""
    kx = kappa + shx
    if dx < _D_MIN:
        return svx
    ex = ex_load * (1.0 - tp[T_PEX4] * _sgn(kx)) * tp[T_LEX]
    if ex > 1.0:
        ex = 1.0
    return _mf(bx, cx, dx, ex, kx) + svx


@njit(cache=True, fastmath=False, inline="always")
def _fx0(tp, fz, dfz, kappa, gamma_f, mu):
    """Pure longitudinal force Fx0 (file sign = driftgate sign). kappa already clamped."""
    shx, svx, dx, cx, bx, ex_load = _fx0_coeffs(tp, fz, dfz, gamma_f, mu)
    return _fx0_at(tp, shx, svx, dx, cx, bx, ex_load, kappa)


@njit(cache=True, fastmath=False)
def _ey_at(tp, dfz, gy, sgn):
    """E_y of the pure lateral force at sgn = sign of the shifted slip angle (at most 1)."""
    ey = (tp[T_PEY1] + tp[T_PEY2] * dfz) * (1.0 - (tp[T_PEY3] + tp[T_PEY4] * gy) * sgn) * tp[T_LEY]
    return 1.0 if ey > 1.0 else ey


@njit(cache=True, fastmath=False)
def _fy0(tp, fz, dfz, alpha_f, gamma_f, mu):
    """Pure lateral force Fy0 in the FILE sign, and mu_y. alpha_f already mapped + clamped."""
    gy = gamma_f * tp[T_LGAY]
    ay = alpha_f + (tp[T_PHY1] + tp[T_PHY2] * dfz) * tp[T_LHY] + tp[T_PHY3] * gy
    svy = fz * ((tp[T_PVY1] + tp[T_PVY2] * dfz) * tp[T_LVY]
                + (tp[T_PVY3] + tp[T_PVY4] * dfz) * gy) * tp[T_LMUY] * mu
    muy = _muy(tp, dfz, gamma_f, mu)
    dy = muy * fz
    if dy < _D_MIN:
        return svy, muy
    cy = tp[T_PCY1] * tp[T_LCY]
    ey = _ey_at(tp, dfz, gy, _sgn(ay))
    by = _kya_file(tp, fz, gamma_f) / (cy * dy)
    return _mf(by, cy, dy, ey, ay) + svy, muy


@njit(cache=True, fastmath=False, inline="always")
def _exa(tp, dfz):
    """E_xa of the combined-slip weight of Fx (at most 1)."""
    exa = tp[T_REX1] + tp[T_REX2] * dfz
    return 1.0 if exa > 1.0 else exa


@njit(cache=True, fastmath=False, inline="always")
def _gxa(tp, dfz, kappa, alpha_f):
    """Combined-slip weight of Fx: Gxa(alpha, kappa)."""
    return _gxa_at(tp, _exa(tp, dfz), alpha_f + tp[T_RHX1], kappa)


@njit(cache=True, fastmath=False, inline="always")
def _gxa_at(tp, exa, alpha_s, kappa):
    """`_gxa` from E_xa and the shifted slip angle alpha_s = alpha + S_Hxa."""
    rbx2k = tp[T_RBX2] * kappa
    bxa = tp[T_RBX1] / math.sqrt(1.0 + rbx2k * rbx2k) * tp[T_LXAL]  # cos(atan x) = 1/sqrt(1+x^2)
    cxa = tp[T_RCX1]
    shxa = tp[T_RHX1]
    x = bxa * alpha_s
    g = math.cos(cxa * math.atan(x - exa * (x - math.atan(x))))
    if shxa != 0.0:
        x0 = bxa * shxa
        g /= math.cos(cxa * math.atan(x0 - exa * (x0 - math.atan(x0))))
    return g


@njit(cache=True, fastmath=False, inline="always")
def _gyk_coeffs(tp, dfz, alpha_f):
    """The slip-ratio-independent part of `_gyk`: (B_yk, E_yk, S_Hyk, the weight's normaliser
    cos(C_yk atan(...)) at kappa = 0, 1 where S_Hyk = 0)."""
    t = tp[T_RBY2] * (alpha_f - tp[T_RBY3])
    byk = tp[T_RBY1] / math.sqrt(1.0 + t * t) * tp[T_LYKA]
    cyk = tp[T_RCY1]
    eyk = tp[T_REY1] + tp[T_REY2] * dfz
    if eyk > 1.0:
        eyk = 1.0
    shyk = tp[T_RHY1] + tp[T_RHY2] * dfz
    g0 = 1.0
    if shyk != 0.0:
        x0 = byk * shyk
        g0 = math.cos(cyk * math.atan(x0 - eyk * (x0 - math.atan(x0))))
    return byk, eyk, shyk, g0


@njit(cache=True, fastmath=False, inline="always")
def _gyk_at(tp, byk, eyk, shyk, g0, kappa):
    """`_gyk` at slip ratio kappa from its `_gyk_coeffs`."""
    x = byk * (kappa + shyk)
    g = math.cos(tp[T_RCY1] * math.atan(x - eyk * (x - math.atan(x))))
    if shyk != 0.0:
        g /= g0
    return g


@njit(cache=True, fastmath=False, inline="always")
def _gyk(tp, dfz, kappa, alpha_f):
    """Combined-slip weight of Fy: Gyk(kappa, alpha)."""
    byk, eyk, shyk, g0 = _gyk_coeffs(tp, dfz, alpha_f)
    return _gyk_at(tp, byk, eyk, shyk, g0, kappa)


@njit(cache=True, fastmath=False, inline="always")
def _dvyk(tp, fz, dfz, alpha_f, gamma_f, muy):
    """D_Vyk of the kappa-induced side force (0 where the file has none: `_svyk_at`)."""
    if tp[T_RVY6] == 0.0 or tp[T_LVYKA] == 0.0:
        return 0.0
    t = tp[T_RVY4] * alpha_f
    return muy * fz * (tp[T_RVY1] + tp[T_RVY2] * dfz + tp[T_RVY3] * gamma_f) / math.sqrt(1.0 + t * t)


@njit(cache=True, fastmath=False, inline="always")
def _svyk_at(tp, dvyk, kappa):
    """SVyk at slip ratio kappa from its `_dvyk`."""
    if tp[T_RVY6] == 0.0 or tp[T_LVYKA] == 0.0:
        return 0.0
    return dvyk * math.sin(tp[T_RVY5] * math.atan(tp[T_RVY6] * kappa)) * tp[T_LVYKA]


@njit(cache=True, fastmath=False, inline="always")
def _svyk(tp, fz, dfz, kappa, alpha_f, gamma_f, muy):
    """kappa-induced side force SVyk (file sign)."""
    return _svyk_at(tp, _dvyk(tp, fz, dfz, alpha_f, gamma_f, muy), kappa)


@njit(cache=True, fastmath=False)
def mf_fx_fy(tp, fz, kappa, alpha, gamma, mu):
    """Combined-slip (Fx, Fy) [N] in driftgate signs at load fz [N], slip ratio kappa,
    slip angle alpha [rad], camber gamma [rad] and friction scale mu (x LMUX, LMUY).

    Honours the file's USE_MODE (Fx only / Fy only / uncombined / combined)."""
    if fz <= 0.0:
        return 0.0, 0.0
    if mu < 0.0:
        mu = 0.0
    dfz = (fz - tp[T_FZ0P]) * tp[T_INV_FZ0P]
    k = _clamp(kappa, tp[T_KPUMIN], tp[T_KPUMAX])
    a = _clamp(tp[T_ALPHA_SIGN] * alpha, tp[T_ALPMIN], tp[T_ALPMAX])
    g = _clamp(tp[T_GAMMA_SIGN] * gamma, tp[T_CAMMIN], tp[T_CAMMAX])
    fx = 0.0
    fy = 0.0
    combined = tp[T_COMBINED] != 0.0
    if tp[T_USE_FX] != 0.0:
        fx = _fx0(tp, fz, dfz, k, g, mu)
        if combined:
            fx *= _gxa(tp, dfz, k, a)
    if tp[T_USE_FY] != 0.0:
        fy0, muy = _fy0(tp, fz, dfz, a, g, mu)
        if combined:
            fy = fy0 * _gyk(tp, dfz, k, a) + _svyk(tp, fz, dfz, k, a, g, muy)
        else:
            fy = fy0
        fy *= tp[T_FY_SIGN]
    return fx, fy


@njit(cache=True, fastmath=False)
def mf_fy(tp, fz, kappa, alpha, gamma, mu):
    """`mf_fx_fy`'s Fy alone (the same operations; Fx, which Fy does not depend on, not
    computed): for a wheel whose longitudinal force the caller takes from elsewhere."""
    if fz <= 0.0:
        return 0.0
    if mu < 0.0:
        mu = 0.0
    dfz = (fz - tp[T_FZ0P]) * tp[T_INV_FZ0P]
    k = _clamp(kappa, tp[T_KPUMIN], tp[T_KPUMAX])
    a = _clamp(tp[T_ALPHA_SIGN] * alpha, tp[T_ALPMIN], tp[T_ALPMAX])
    g = _clamp(tp[T_GAMMA_SIGN] * gamma, tp[T_CAMMIN], tp[T_CAMMAX])
    fy = 0.0
    if tp[T_USE_FY] != 0.0:
        fy0, muy = _fy0(tp, fz, dfz, a, g, mu)
        if tp[T_COMBINED] != 0.0:
            fy = fy0 * _gyk(tp, dfz, k, a) + _svyk(tp, fz, dfz, k, a, g, muy)
        else:
            fy = fy0
        fy *= tp[T_FY_SIGN]
    return fy


@njit(cache=True, fastmath=False)
def mf_fy_free_rolling(tp, fz, alpha, gamma, mu):
    """`mf_fx_fy(tp, fz, 0.0, alpha, gamma, mu)`'s Fy, bit for bit, for a free-rolling wheel
    (kappa = 0), with the combined-slip terms that kappa = 0 makes exact constants taken as
    such: Gyk(kappa = 0) = 1 (its argument and its normaliser are the same number), and
    SVyk(kappa = 0) = Dvyk sin(RVY5 atan(RVY6 * 0)) is a zero whose sign is that of
    Dvyk * RVY5 * RVY6 * 0 (atan and sin keep a signed zero; Dvyk's sqrt only scales a finite
    number). Falls back to `mf_fy` if the file's kappa range excludes 0."""
    if fz <= 0.0:
        return 0.0
    if mu < 0.0:
        mu = 0.0
    k = _clamp(0.0, tp[T_KPUMIN], tp[T_KPUMAX])
    if k != 0.0:
        return mf_fy(tp, fz, 0.0, alpha, gamma, mu)
    dfz = (fz - tp[T_FZ0P]) * tp[T_INV_FZ0P]
    a = _clamp(tp[T_ALPHA_SIGN] * alpha, tp[T_ALPMIN], tp[T_ALPMAX])
    g = _clamp(tp[T_GAMMA_SIGN] * gamma, tp[T_CAMMIN], tp[T_CAMMAX])
    fy = 0.0
    if tp[T_USE_FY] != 0.0:
        fy0, muy = _fy0(tp, fz, dfz, a, g, mu)
        if tp[T_COMBINED] != 0.0:
            if tp[T_RVY6] == 0.0 or tp[T_LVYKA] == 0.0:
                svyk = 0.0
            else:
                svyk = muy * fz * (tp[T_RVY1] + tp[T_RVY2] * dfz + tp[T_RVY3] * g) * (
                    tp[T_RVY5] * (tp[T_RVY6] * k)) * tp[T_LVYKA]
            fy = fy0 + svyk
        else:
            fy = fy0
        fy *= tp[T_FY_SIGN]
    return fy


@njit(cache=True, fastmath=False)
def mf_fx_pure(tp, fz, kappa, gamma, mu):
    """Pure longitudinal slip force Fx0 [N] (alpha = 0, no combined weighting)."""
    if fz <= 0.0:
        return 0.0
    if mu < 0.0:
        mu = 0.0
    dfz = (fz - tp[T_FZ0P]) * tp[T_INV_FZ0P]
    k = _clamp(kappa, tp[T_KPUMIN], tp[T_KPUMAX])
    g = _clamp(tp[T_GAMMA_SIGN] * gamma, tp[T_CAMMIN], tp[T_CAMMAX])
    return _fx0(tp, fz, dfz, k, g, mu)


@njit(cache=True, fastmath=False)
def mf_fy_pure(tp, fz, alpha, gamma, mu):
    """Pure side slip force Fy0 [N] in driftgate sign (kappa = 0, no combined weighting)."""
    if fz <= 0.0:
        return 0.0
    if mu < 0.0:
        mu = 0.0
    dfz = (fz - tp[T_FZ0P]) * tp[T_INV_FZ0P]
    a = _clamp(tp[T_ALPHA_SIGN] * alpha, tp[T_ALPMIN], tp[T_ALPMAX])
    g = _clamp(tp[T_GAMMA_SIGN] * gamma, tp[T_CAMMIN], tp[T_CAMMAX])
    fy0, _ = _fy0(tp, fz, dfz, a, g, mu)
    return tp[T_FY_SIGN] * fy0


# `mf_fy_pure` at one load for many slip angles (the NMI's steering grid): the load's coefficients
# once (`fy_pure_coeffs`), then each slip angle (`fy_pure_at`), the same operations in the same
# order: bit for bit `mf_fy_pure`
FYC_MODE = 0  # 0: no load (force 0), 1: no grip (force SVy), 2: the Magic Formula
FYC_SH1 = 1  # the slip-angle shifts (PHY1 + PHY2 dfz) LHY and PHY3 gamma_y, added in this order
FYC_SH2 = 2
FYC_SVY = 3
FYC_DY = 4
FYC_CY = 5
FYC_BY = 6
FYC_EY_POS = 7  # E_y for a shifted slip angle > 0, < 0 and = 0
FYC_EY_NEG = 8
FYC_EY_ZERO = 9
N_FYC = 10


@njit(cache=True, fastmath=False)
def fy_pure_coeffs(tp, fz, gamma, mu, c, o):
    """The load-dependent part of `mf_fy_pure(tp, fz, ., gamma, mu)` into c[o:o + N_FYC]."""
    c[o + FYC_MODE] = 0.0
    if fz <= 0.0:
        return
    if mu < 0.0:
        mu = 0.0
    dfz = (fz - tp[T_FZ0P]) * tp[T_INV_FZ0P]
    g = _clamp(tp[T_GAMMA_SIGN] * gamma, tp[T_CAMMIN], tp[T_CAMMAX])
    gy = g * tp[T_LGAY]
    c[o + FYC_SH1] = (tp[T_PHY1] + tp[T_PHY2] * dfz) * tp[T_LHY]
    c[o + FYC_SH2] = tp[T_PHY3] * gy
    c[o + FYC_SVY] = fz * ((tp[T_PVY1] + tp[T_PVY2] * dfz) * tp[T_LVY]
                           + (tp[T_PVY3] + tp[T_PVY4] * dfz) * gy) * tp[T_LMUY] * mu
    dy = _muy(tp, dfz, g, mu) * fz
    if dy < _D_MIN:
        c[o + FYC_MODE] = 1.0
        return
    cy = tp[T_PCY1] * tp[T_LCY]
    c[o + FYC_MODE] = 2.0
    c[o + FYC_DY] = dy
    c[o + FYC_CY] = cy
    c[o + FYC_BY] = _kya_file(tp, fz, g) / (cy * dy)
    c[o + FYC_EY_POS] = _ey_at(tp, dfz, gy, 1.0)
    c[o + FYC_EY_NEG] = _ey_at(tp, dfz, gy, -1.0)
    c[o + FYC_EY_ZERO] = _ey_at(tp, dfz, gy, 0.0)


@njit(cache=True, fastmath=False)
def fy_pure_at(tp, c, o, alpha):
    """`mf_fy_pure` at slip angle alpha from the coefficients `fy_pure_coeffs` wrote at c[o:]."""
    mode = c[o + FYC_MODE]
    if mode == 0.0:
        return 0.0
    if mode == 1.0:
        return tp[T_FY_SIGN] * c[o + FYC_SVY]
    a = _clamp(tp[T_ALPHA_SIGN] * alpha, tp[T_ALPMIN], tp[T_ALPMAX])
    ay = a + c[o + FYC_SH1] + c[o + FYC_SH2]
    ey = c[o + FYC_EY_POS] if ay > 0.0 else (c[o + FYC_EY_NEG] if ay < 0.0 else c[o + FYC_EY_ZERO])
    return tp[T_FY_SIGN] * (_mf(c[o + FYC_BY], c[o + FYC_CY], c[o + FYC_DY], ey, ay) + c[o + FYC_SVY])


# `mf_fx_fy` at one load and slip angle for many slip ratios (a sweep of the rear axle's speed at one
# state: the slip mapping's root, the Delta-omega range): what the slip ratio does not change once
# (`fx_fy_coeffs`: the load's and the slip angle's terms, 8 of the 18 transcendental functions the
# combined-slip formula evaluates on the car's tyre as packed), then each slip ratio (`fx_fy_at`), the
# same operations in the same order: bit for bit `mf_fx_fy`
FKC_MODE = 0  # 0: no load (forces 0), 1: the Magic Formula
FKC_SHX = 1  # _fx0_coeffs: S_Hx, S_Vx, D_x, C_x, B_x, E_x's load polynomial
FKC_SVX = 2
FKC_DX = 3
FKC_CX = 4
FKC_BX = 5
FKC_EX_LOAD = 6
FKC_EXA = 7  # _gxa: E_xa, the shifted slip angle alpha + S_Hxa
FKC_ALPHA_S = 8
FKC_FY0 = 9  # the pure lateral force (file sign)
FKC_BYK = 10  # _gyk_coeffs: B_yk, E_yk, S_Hyk, the normaliser
FKC_EYK = 11
FKC_SHYK = 12
FKC_GYK0 = 13
FKC_DVYK = 14  # _dvyk
N_FKC = 15


@njit(cache=True, fastmath=False)
def fx_fy_coeffs(tp, fz, alpha, gamma, mu, c, o):
    """The slip-ratio-independent part of `mf_fx_fy(tp, fz, ., alpha, gamma, mu)` into c[o:o + N_FKC]."""
    c[o + FKC_MODE] = 0.0
    if fz <= 0.0:
        return
    if mu < 0.0:
        mu = 0.0
    c[o + FKC_MODE] = 1.0
    dfz = (fz - tp[T_FZ0P]) * tp[T_INV_FZ0P]
    a = _clamp(tp[T_ALPHA_SIGN] * alpha, tp[T_ALPMIN], tp[T_ALPMAX])
    g = _clamp(tp[T_GAMMA_SIGN] * gamma, tp[T_CAMMIN], tp[T_CAMMAX])
    if tp[T_USE_FX] != 0.0:
        shx, svx, dx, cx, bx, ex_load = _fx0_coeffs(tp, fz, dfz, g, mu)
        c[o + FKC_SHX] = shx
        c[o + FKC_SVX] = svx
        c[o + FKC_DX] = dx
        c[o + FKC_CX] = cx
        c[o + FKC_BX] = bx
        c[o + FKC_EX_LOAD] = ex_load
        c[o + FKC_EXA] = _exa(tp, dfz)
        c[o + FKC_ALPHA_S] = a + tp[T_RHX1]
    if tp[T_USE_FY] != 0.0:
        fy0, muy = _fy0(tp, fz, dfz, a, g, mu)
        byk, eyk, shyk, g0 = _gyk_coeffs(tp, dfz, a)
        c[o + FKC_FY0] = fy0
        c[o + FKC_BYK] = byk
        c[o + FKC_EYK] = eyk
        c[o + FKC_SHYK] = shyk
        c[o + FKC_GYK0] = g0
        c[o + FKC_DVYK] = _dvyk(tp, fz, dfz, a, g, muy)


@njit(cache=True, fastmath=False, inline="always")
def _fx_at(tp, c, o, k):
    fx = 0.0
    if tp[T_USE_FX] != 0.0:
        fx = _fx0_at(tp, c[o + FKC_SHX], c[o + FKC_SVX], c[o + FKC_DX], c[o + FKC_CX], c[o + FKC_BX],
                     c[o + FKC_EX_LOAD], k)
        if tp[T_COMBINED] != 0.0:
            fx *= _gxa_at(tp, c[o + FKC_EXA], c[o + FKC_ALPHA_S], k)
    return fx


@njit(cache=True, fastmath=False)
def fx_at(tp, c, o, kappa):
    """`fx_fy_at`'s F_x alone (F_x does not depend on F_y): for the wheel's own ODE."""
    if c[o + FKC_MODE] == 0.0:
        return 0.0
    return _fx_at(tp, c, o, _clamp(kappa, tp[T_KPUMIN], tp[T_KPUMAX]))


@njit(cache=True, fastmath=False)
def fx_fy_at(tp, c, o, kappa):
    """`mf_fx_fy` at slip ratio kappa from the coefficients `fx_fy_coeffs` wrote at c[o:]."""
    if c[o + FKC_MODE] == 0.0:
        return 0.0, 0.0
    k = _clamp(kappa, tp[T_KPUMIN], tp[T_KPUMAX])
    fy = 0.0
    combined = tp[T_COMBINED] != 0.0
    fx = _fx_at(tp, c, o, k)
    if tp[T_USE_FY] != 0.0:
        fy0 = c[o + FKC_FY0]
        if combined:
            fy = fy0 * _gyk_at(tp, c[o + FKC_BYK], c[o + FKC_EYK], c[o + FKC_SHYK], c[o + FKC_GYK0], k) \
                + _svyk_at(tp, c[o + FKC_DVYK], k)
        else:
            fy = fy0
        fy *= tp[T_FY_SIGN]
    return fx, fy


@njit(cache=True, fastmath=False)
def mf_peak_fx(tp, fz, mu):
    """Dx = mu_x Fz [N] at gamma = 0 (the pure-slip Fx peak)."""
    if fz <= 0.0:
        return 0.0
    if mu < 0.0:
        mu = 0.0
    dfz = (fz - tp[T_FZ0P]) * tp[T_INV_FZ0P]
    return _mux(tp, dfz, 0.0, mu) * fz


@njit(cache=True, fastmath=False)
def mf_peak_fy(tp, fz, mu):
    """Dy = mu_y Fz [N] at gamma = 0 (the pure-slip Fy peak)."""
    if fz <= 0.0:
        return 0.0
    if mu < 0.0:
        mu = 0.0
    dfz = (fz - tp[T_FZ0P]) * tp[T_INV_FZ0P]
    return _muy(tp, dfz, 0.0, mu) * fz


@njit(cache=True, fastmath=False)
def mf_cornering_stiffness(tp, fz):
    """Kya = dFy/dalpha at alpha = 0, gamma = 0 [N/rad], driftgate sign (positive)."""
    if fz <= 0.0:
        return 0.0
    return -_kya_file(tp, fz, 0.0)


@njit(cache=True, fastmath=False)
def mf_slip_stiffness(tp, fz):
    """Kxk = dFx/dkappa at kappa = -SHx [N]: Fz (PKX1 + PKX2 dfz) exp(PKX3 dfz) LKX."""
    if fz <= 0.0:
        return 0.0
    dfz = (fz - tp[T_FZ0P]) * tp[T_INV_FZ0P]
    return _kxk(tp, fz, dfz)


@njit(cache=True, fastmath=False)
def _fx_fy_many(tp, fz, kappa, alpha, gamma, mu, fx, fy):
    for i in range(fz.size):
        fx[i], fy[i] = mf_fx_fy(tp, fz[i], kappa[i], alpha[i], gamma[i], mu[i])


def mf_fx_fy_array(tp, fz, kappa, alpha, gamma=0.0, mu=1.0):
    """Vectorised `mf_fx_fy` over broadcast numpy inputs (for plotting / analysis)."""
    b = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (fz, kappa, alpha, gamma, mu)))
    shape = b[0].shape
    flat = [np.ascontiguousarray(v).ravel() for v in b]
    fx = np.empty(flat[0].size)
    fy = np.empty(flat[0].size)
    _fx_fy_many(np.asarray(tp, dtype=np.float64), *flat, fx, fy)
    return fx.reshape(shape), fy.reshape(shape)
