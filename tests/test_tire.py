"""PAC2002 tyre: expectations computed by hand from the .tir coefficients (literals below are
copied from vehicle/data/mf_185_80R14.tir and Sedan_Pac02Tire.tir, and the AMG scaling from
vehicle/data/amg_gt63s.toml)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from driftgate.vehicle import tire as T
from driftgate.vehicle.params import DATA_DIR, load_params
from driftgate.vehicle.tir import TirError, read_tir

MF = DATA_DIR / "mf_185_80R14.tir"
SEDAN = DATA_DIR / "Sedan_Pac02Tire.tir"

# mf_185_80R14.tir
FNOMIN = 3800.0
PCX1, PDX1, PDX2, PEX1, PEX2, PEX3, PEX4 = 1.5587, 1.09, -0.079328, 0.27403, 0.10232, 0.074903, -0.00026944
PKX1, PKX2, PKX3, PHX1, PHX2, PVX1, PVX2 = 19.733, 0.093405, 0.12433, -0.001779, 0.00021808, -9.9052e-006, -2.8568e-005
PCY1, PDY1, PDY2, PEY1, PEY2, PEY3 = 1.4675, 0.94002, -0.17669, 0.0040023, 0.00085719, 41.465
PKY1, PKY2, PHY1, PHY2, PVY1, PVY2 = -12.536, 1.3856, 0.0024749, 0.0037538, 0.031255, -0.0017359
RBX1, RBX2, RCX1, REX1, REX2, RHX1 = 14.927, -10.534, 1.1288, 0.62334, -0.0039079, 0.001683
RBY1, RBY2, RBY3, RCY1, REY1, REY2, RHY1, RHY2 = 5.5228, 2.7966, 0.08688, 1.0783, 0.055543, -0.0022958, -0.0027141, -0.00098972
# amg_gt63s.toml [tire]
FZ0 = 5400.0
LMUY = 1.20
LMUX = 1.10
LCX = 0.93
LCY = 0.95


@pytest.fixture(scope="module")
def amg():
    return T.load_tire()


@pytest.fixture(scope="module")
def mf_tir():
    return read_tir(MF)


@pytest.fixture(scope="module")
def amg_asym(mf_tir):
    return T.tire_array(mf_tir, nominal_load_n=FZ0, lmuy=LMUY, symmetric=False)


def _scan_max(f, lo, hi, n=200_001):
    xs = np.linspace(lo, hi, n)
    vals = np.array([f(x) for x in xs])
    i = int(np.argmax(vals))
    return vals[i], xs[i]


def test_load_tire_is_the_amg_scaling_of_mf_185(amg, mf_tir):
    vp = load_params()
    assert vp.tire.file == "mf_185_80R14.tir"
    ref = T.tire_array(mf_tir, nominal_load_n=5400.0, lmux=1.10, lmuy=1.20, lkx=1.0, lky=1.0, symmetric=True,
                       overrides={"LCX": LCX, "LCY": LCY})
    np.testing.assert_array_equal(amg, ref)
    assert amg.shape == (T.T_SIZE,) and amg.dtype == np.float64
    assert amg[T.T_LFZO] == pytest.approx(5400.0 / 3800.0, rel=1e-15)
    assert amg[T.T_FZ0P] == pytest.approx(5400.0, rel=1e-15)
    assert amg[T.T_LMUY] == 1.20 and amg[T.T_LCX] == LCX and amg[T.T_LCY] == LCY and amg[T.T_COMBINED] == 1.0
    assert T.rolling_resistance(amg) == 0.01
    assert T.unloaded_radius(amg) == 0.376
    assert amg[T.T_VXLOW] == 1.0
    for key in T.SYMMETRIC_ZEROED:
        assert amg[T.T_INDEX[key]] == 0.0, key
    # kept: LVYKA, PEX4, RHY1
    assert amg[T.T_LVYKA] == 1.0 and amg[T.T_PEX4] == PEX4 and amg[T.T_RHY1] == RHY1


def test_signs_follow_driftgate_convention(amg):
    fx, fy = T.mf_fx_fy(amg, FZ0, 0.0, 0.05, 0.0, 1.0)
    assert fy > 0.0 and fx == 0.0
    fx, fy = T.mf_fx_fy(amg, FZ0, 0.05, 0.0, 0.0, 1.0)
    assert fx > 0.0 and fy == 0.0
    fx, _ = T.mf_fx_fy(amg, FZ0, -0.05, 0.0, 0.0, 1.0)
    assert fx < 0.0
    assert T.mf_cornering_stiffness(amg, FZ0) > 0.0 and T.mf_slip_stiffness(amg, FZ0) > 0.0


def test_pure_fy_peak_and_cornering_stiffness_at_nominal_load(amg):
    dy = PDY1 * LMUY * FZ0  # dfz = 0, gamma = 0, shifts zeroed
    assert dy == pytest.approx(6091.3296, rel=1e-12)
    assert T.mf_peak_fy(amg, FZ0, 1.0) == pytest.approx(dy, rel=1e-12)
    peak, at = _scan_max(lambda a: T.mf_fy_pure(amg, FZ0, a, 0.0, 1.0), 0.0, 0.6)
    assert peak == pytest.approx(dy, rel=1e-8)
    assert 0.2 < at < 0.3
    # the combined function at kappa = 0 is the pure one
    assert T.mf_fx_fy(amg, FZ0, 0.0, at, 0.0, 1.0)[1] == T.mf_fy_pure(amg, FZ0, at, 0.0, 1.0)

    ky = abs(PKY1) * FZ0 * math.sin(2.0 * math.atan(1.0 / PKY2)) * 1.0
    assert ky == pytest.approx(64247.2459, rel=1e-8)
    assert T.mf_cornering_stiffness(amg, FZ0) == pytest.approx(ky, rel=1e-12)
    h = 1e-6
    slope = (T.mf_fy_pure(amg, FZ0, h, 0.0, 1.0) - T.mf_fy_pure(amg, FZ0, -h, 0.0, 1.0)) / (2 * h)
    assert slope == pytest.approx(ky, rel=1e-7)


def test_pure_fx_peak_and_slip_stiffness_at_nominal_load(amg):
    dx = PDX1 * LMUX * FZ0
    assert T.mf_peak_fx(amg, FZ0, 1.0) == pytest.approx(dx, rel=1e-12)
    peak, at = _scan_max(lambda k: T.mf_fx_pure(amg, FZ0, k, 0.0, 1.0), 0.0, 0.5)
    assert peak == pytest.approx(dx, rel=1e-8)
    assert 0.1 < at < 0.2
    # braking peak too (PEX4 makes the curvature differ, not the peak)
    peak_b, _ = _scan_max(lambda k: -T.mf_fx_pure(amg, FZ0, -k, 0.0, 1.0), 0.0, 0.5)
    assert peak_b == pytest.approx(dx, rel=1e-8)

    kx = PKX1 * FZ0  # Fz (PKX1 + PKX2 dfz) exp(PKX3 dfz) at dfz = 0
    assert T.mf_slip_stiffness(amg, FZ0) == pytest.approx(kx, rel=1e-12)
    h = 1e-7
    slope = (T.mf_fx_pure(amg, FZ0, h, 0.0, 1.0) - T.mf_fx_pure(amg, FZ0, -h, 0.0, 1.0)) / (2 * h)
    assert slope == pytest.approx(kx, rel=1e-6)


def test_load_sensitivity_at_twice_nominal(amg):
    fz = 2.0 * FZ0  # dfz = 1
    assert T.mf_peak_fy(amg, fz, 1.0) / fz == pytest.approx((PDY1 + PDY2) * LMUY, rel=1e-12)
    assert T.mf_peak_fx(amg, fz, 1.0) / fz == pytest.approx((PDX1 + PDX2) * LMUX, rel=1e-12)
    peak, _ = _scan_max(lambda a: T.mf_fy_pure(amg, fz, a, 0.0, 1.0), 0.0, 0.8)
    assert peak / fz == pytest.approx((PDY1 + PDY2) * LMUY, rel=1e-8)
    ky = abs(PKY1) * FZ0 * math.sin(2.0 * math.atan(2.0 / PKY2))
    assert T.mf_cornering_stiffness(amg, fz) == pytest.approx(ky, rel=1e-12)
    kx = fz * (PKX1 + PKX2) * math.exp(PKX3)
    assert T.mf_slip_stiffness(amg, fz) == pytest.approx(kx, rel=1e-12)
    # half load: dfz = -0.5
    assert T.mf_peak_fy(amg, 0.5 * FZ0, 1.0) / (0.5 * FZ0) == pytest.approx((PDY1 - 0.5 * PDY2) * LMUY, rel=1e-12)


def test_friction_scale_scales_peaks_not_stiffness(amg):
    for fz in (0.5 * FZ0, FZ0, 1.7 * FZ0):
        full, _ = _scan_max(lambda a: T.mf_fy_pure(amg, fz, a, 0.0, 1.0), 0.0, 1.0, 50_001)
        half, _ = _scan_max(lambda a: T.mf_fy_pure(amg, fz, a, 0.0, 0.5), 0.0, 1.0, 50_001)
        assert half == pytest.approx(0.5 * full, rel=1e-6)
        fullx, _ = _scan_max(lambda k: T.mf_fx_pure(amg, fz, k, 0.0, 1.0), 0.0, 1.0, 50_001)
        halfx, _ = _scan_max(lambda k: T.mf_fx_pure(amg, fz, k, 0.0, 0.5), 0.0, 1.0, 50_001)
        assert halfx == pytest.approx(0.5 * fullx, rel=1e-6)
        assert T.mf_peak_fy(amg, fz, 0.5) == pytest.approx(0.5 * T.mf_peak_fy(amg, fz, 1.0), rel=1e-15)
        assert T.mf_peak_fx(amg, fz, 0.5) == pytest.approx(0.5 * T.mf_peak_fx(amg, fz, 1.0), rel=1e-15)
        h = 1e-7
        s1 = T.mf_fy_pure(amg, fz, h, 0.0, 1.0) / h
        s2 = T.mf_fy_pure(amg, fz, h, 0.0, 0.5) / h
        assert s2 == pytest.approx(s1, rel=1e-5)
    assert T.mf_fx_fy(amg, FZ0, 0.1, 0.1, 0.0, 0.0) == (0.0, 0.0)


def test_symmetry_of_the_symmetric_tyre(amg):
    for fz in (2000.0, FZ0, 9000.0):
        for k in (-0.8, -0.1, -0.01, 0.0, 0.02, 0.15, 1.2):
            for a in (0.001, 0.03, 0.2, 0.7, 1.4):
                fxp, fyp = T.mf_fx_fy(amg, fz, k, a, 0.0, 1.0)
                fxm, fym = T.mf_fx_fy(amg, fz, k, -a, 0.0, 1.0)
                assert fym == -fyp
                assert fxm == fxp
    assert T.mf_fx_fy(amg, FZ0, 0.0, 0.0, 0.0, 1.0) == (0.0, 0.0)


def test_asymmetric_tyre_keeps_the_measured_shifts(amg_asym):
    """symmetric=False: hand-evaluate Fy at zero slip (dfz = 0): the file's conicity/ply-steer
    shifts, with the sign mapping alpha_file = -alpha, Fy = +Fy_file."""
    tp = amg_asym
    dy = PDY1 * LMUY * FZ0
    ky_file = PKY1 * FZ0 * math.sin(2.0 * math.atan(1.0 / PKY2))
    by = ky_file / (PCY1 * dy)
    shy = PHY1
    ey = PEY1 * (1.0 - PEY3 * 1.0)  # sgn(alpha_y) = sgn(SHy) = +1
    x = by * shy
    fy = dy * math.sin(PCY1 * math.atan(x - ey * (x - math.atan(x)))) + FZ0 * PVY1 * LMUY
    assert T.mf_fy_pure(tp, FZ0, 0.0, 0.0, 1.0) == pytest.approx(fy, rel=1e-12)
    # combined at kappa = 0: Gyk = 1 and SVyk = 0 (RVY6 = 0)
    assert T.mf_fx_fy(tp, FZ0, 0.0, 0.0, 0.0, 1.0)[1] == pytest.approx(fy, rel=1e-12)
    # Fx at kappa = 0: SHx, SVx
    dx = PDX1 * FZ0
    bx = PKX1 * FZ0 / (PCX1 * dx)
    ex = PEX1 * (1.0 - PEX4 * -1.0)  # sgn(kappa_x) = sgn(PHX1) = -1
    x = bx * PHX1
    fx = dx * math.sin(PCX1 * math.atan(x - ex * (x - math.atan(x)))) + FZ0 * PVX1
    assert T.mf_fx_pure(tp, FZ0, 0.0, 0.0, 1.0) == pytest.approx(fx, rel=1e-12)
    assert fx < -150.0  # ~190 N of drag: why symmetric=True zeroes LHX/LVX
    # it really is asymmetric
    assert T.mf_fy_pure(tp, FZ0, 0.1, 0.0, 1.0) != -T.mf_fy_pure(tp, FZ0, -0.1, 0.0, 1.0)


def test_combined_slip_weights_by_hand(amg):
    fz, k, a = FZ0, 0.1, 0.1  # dfz = 0
    fx0 = T.mf_fx_pure(amg, fz, k, 0.0, 1.0)
    fy0 = T.mf_fy_pure(amg, fz, a, 0.0, 1.0)
    fx, fy = T.mf_fx_fy(amg, fz, k, a, 0.0, 1.0)
    assert abs(fx) < abs(fx0) and abs(fy) < abs(fy0)

    a_file = -a
    # Gxa: Bxa = RBX1 cos(atan(RBX2 kappa)), Cxa = RCX1, Exa = REX1, SHxa zeroed (symmetric)
    bxa = RBX1 * math.cos(math.atan(RBX2 * k))
    x = bxa * a_file
    gxa = math.cos(RCX1 * math.atan(x - REX1 * (x - math.atan(x))))
    # Gyk: Byk = RBY1 cos(atan(RBY2 (alpha - RBY3))) with RBY3 zeroed, SHyk = RHY1 (dfz = 0)
    byk = RBY1 * math.cos(math.atan(RBY2 * a_file))
    x = byk * (k + RHY1)
    x0 = byk * RHY1
    gyk = (math.cos(RCY1 * math.atan(x - REY1 * (x - math.atan(x))))
           / math.cos(RCY1 * math.atan(x0 - REY1 * (x0 - math.atan(x0)))))
    assert gxa == pytest.approx(0.68376, abs=1e-5)
    assert gyk == pytest.approx(0.87138, abs=1e-5)
    assert fx / fx0 == pytest.approx(gxa, rel=1e-12)
    assert fy / fy0 == pytest.approx(gyk, rel=1e-12)


def test_combined_slip_unsymmetrised_shifts_by_hand(amg_asym):
    """RHX1 and RBY3 kept (symmetric=False): the Gxa / Gyk normalisation and alpha shift."""
    fz, k, a = FZ0, -0.05, 0.12
    a_file = -a
    bxa = RBX1 / math.sqrt(1.0 + (RBX2 * k) ** 2)
    g = lambda b, c, e, s: math.cos(c * math.atan(b * s - e * (b * s - math.atan(b * s))))  # noqa: E731
    gxa = g(bxa, RCX1, REX1, a_file + RHX1) / g(bxa, RCX1, REX1, RHX1)
    byk = RBY1 / math.sqrt(1.0 + (RBY2 * (a_file - RBY3)) ** 2)
    gyk = g(byk, RCY1, REY1, k + RHY1) / g(byk, RCY1, REY1, RHY1)
    fx, fy = T.mf_fx_fy(amg_asym, fz, k, a, 0.0, 1.0)
    assert fx == pytest.approx(T.mf_fx_pure(amg_asym, fz, k, 0.0, 1.0) * gxa, rel=1e-12)
    assert fy == pytest.approx(T.mf_fy_pure(amg_asym, fz, a, 0.0, 1.0) * gyk, rel=1e-12)


def test_zero_or_negative_load_gives_zero(amg):
    for fz in (0.0, -1.0, -1e6):
        assert T.mf_fx_fy(amg, fz, 0.1, 0.1, 0.0, 1.0) == (0.0, 0.0)
        assert T.mf_fx_pure(amg, fz, 0.1, 0.0, 1.0) == 0.0
        assert T.mf_fy_pure(amg, fz, 0.1, 0.0, 1.0) == 0.0
        assert T.mf_peak_fx(amg, fz, 1.0) == 0.0 and T.mf_peak_fy(amg, fz, 1.0) == 0.0
        assert T.mf_cornering_stiffness(amg, fz) == 0.0 and T.mf_slip_stiffness(amg, fz) == 0.0


def test_slips_are_clamped_to_the_files_ranges(amg):
    # KPUMIN/KPUMAX = -1.5/1.5, ALPMIN/ALPMAX = -1.5708/1.5708
    assert T.mf_fx_fy(amg, FZ0, 3.0, 0.2, 0.0, 1.0) == T.mf_fx_fy(amg, FZ0, 1.5, 0.2, 0.0, 1.0)
    assert T.mf_fx_fy(amg, FZ0, -7.0, 0.2, 0.0, 1.0) == T.mf_fx_fy(amg, FZ0, -1.5, 0.2, 0.0, 1.0)
    assert T.mf_fx_fy(amg, FZ0, 0.1, 2.5, 0.0, 1.0) == T.mf_fx_fy(amg, FZ0, 0.1, 1.5708, 0.0, 1.0)
    assert T.mf_fy_pure(amg, FZ0, -4.0, 0.0, 1.0) == T.mf_fy_pure(amg, FZ0, -1.5708, 0.0, 1.0)


def test_sedan_needs_pure_only(mf_tir):
    sedan = read_tir(SEDAN)
    with pytest.raises(TirError) as exc:
        T.tire_array(sedan)
    assert str(SEDAN) in str(exc.value) and "RBX1" in str(exc.value)
    tp = T.tire_array(sedan, pure_only=True)
    # the file's own LFZO = 0.81: Fz0' = 4850 * 0.81
    fz0 = 4850.0 * 0.81
    assert tp[T.T_FZ0P] == pytest.approx(fz0, rel=1e-15)
    assert T.mf_peak_fy(tp, fz0, 1.0) == pytest.approx(1.0489 * fz0, rel=1e-12)
    assert T.mf_cornering_stiffness(tp, fz0) == pytest.approx(
        21.92 * fz0 * math.sin(2.0 * math.atan(1.0 / 2.0012)), rel=1e-12)
    assert tp[T.T_PDX3] == 0.0  # camber-only coefficient absent from the file
    assert T.rolling_resistance(tp) == 0.0 and T.unloaded_radius(tp) == 0.344
    fx, fy = T.mf_fx_fy(tp, 3000.0, 0.2, 0.2, 0.0, 1.0)  # combined weighting 1
    assert fx == T.mf_fx_pure(tp, 3000.0, 0.2, 0.0, 1.0)
    assert fy == T.mf_fy_pure(tp, 3000.0, 0.2, 0.0, 1.0)
    # supplying the combined coefficients makes it a combined tyre
    comb = {k: mf_tir.get(k) for k in ("RBX1", "RBX2", "RCX1", "REX1", "REX2", "RHX1", "RBY1", "RBY2", "RBY3",
                                        "RCY1", "REY1", "REY2", "RHY1", "RHY2", "RVY1", "RVY2", "RVY4", "RVY5",
                                        "RVY6")}
    tpc = T.tire_array(sedan, overrides=comb)
    assert tpc[T.T_COMBINED] == 1.0
    assert abs(T.mf_fx_fy(tpc, 3000.0, 0.2, 0.2, 0.0, 1.0)[1]) < abs(fy)


def test_use_mode_overrides_and_errors(mf_tir):
    base = dict(nominal_load_n=FZ0, lmuy=LMUY)
    pure = T.tire_array(mf_tir, overrides={"USE_MODE": 3}, **base)
    assert pure[T.T_COMBINED] == 0.0
    assert T.mf_fx_fy(pure, FZ0, 0.1, 0.1, 0.0, 1.0) == (
        T.mf_fx_pure(pure, FZ0, 0.1, 0.0, 1.0), T.mf_fy_pure(pure, FZ0, 0.1, 0.0, 1.0))
    fy_only = T.tire_array(mf_tir, overrides={"USE_MODE": 12}, **base)
    fx, fy = T.mf_fx_fy(fy_only, FZ0, 0.1, 0.1, 0.0, 1.0)
    assert fx == 0.0 and fy > 0.0
    fx_only = T.tire_array(mf_tir, overrides={"USE_MODE": 1}, **base)
    fx, fy = T.mf_fx_fy(fx_only, FZ0, 0.1, 0.1, 0.0, 1.0)
    assert fx > 0.0 and fy == 0.0
    # mirroring (USE_MODE < 0 or mirror=True) reflects the measured asymmetry y -> -y
    asym = T.tire_array(mf_tir, symmetric=False, **base)
    for mirrored in (T.tire_array(mf_tir, symmetric=False, overrides={"USE_MODE": -4}, **base),
                     T.tire_array(mf_tir, symmetric=False, mirror=True, **base)):
        for k, a in ((0.0, 0.0), (0.1, 0.05), (-0.2, -0.3)):
            fxm, fym = T.mf_fx_fy(mirrored, FZ0, k, a, 0.0, 1.0)
            fxa, fya = T.mf_fx_fy(asym, FZ0, k, -a, 0.0, 1.0)
            assert fym == -fya and fxm == fxa
    # the L* arguments multiply the file's factors, overrides replace file values
    tp = T.tire_array(mf_tir, lkx=0.5, lky=2.0, overrides={"PDY1": 1.0})
    assert tp[T.T_LKX] == 0.5 and tp[T.T_LKY] == 2.0 and tp[T.T_PDY1] == 1.0
    assert tp[T.T_LFZO] == 1.0  # no nominal_load_n: the file's LFZO
    with pytest.raises(TirError, match="override PDY9"):
        T.tire_array(mf_tir, overrides={"PDY9": 1.0})
    with pytest.raises(TirError, match="USE_MODE: unsupported mode 5"):
        T.tire_array(mf_tir, overrides={"USE_MODE": 5})
    with pytest.raises(TirError, match="PKY1: must be negative"):
        T.tire_array(mf_tir, overrides={"PKY1": 12.0})
    with pytest.raises(TirError, match="nominal_load_n"):
        T.tire_array(mf_tir, nominal_load_n=-1.0)


def test_missing_and_string_coefficients_are_errors(tmp_path):
    text = MF.read_text().replace("PCY1                     = 1.4675", "PCY1                     = 'x'")
    f = tmp_path / "bad.tir"
    f.write_text(text)
    with pytest.raises(TirError, match=r"bad\.tir:\d+: PCY1: expected a number"):
        T.tire_array(read_tir(f))
    f.write_text(MF.read_text().replace("PKX1 ", "$PKX1 "))
    with pytest.raises(TirError, match=r"bad\.tir: PKX1: missing"):
        T.tire_array(read_tir(f))
    f.write_text(MF.read_text().replace("LENGTH                   ='meter'", "LENGTH = 'mm'"))
    with pytest.raises(TirError, match="LENGTH: only SI units"):
        T.tire_array(read_tir(f))


def test_array_wrapper_matches_scalars(amg):
    k = np.linspace(-0.3, 0.3, 7)[:, None]
    a = np.linspace(-0.5, 0.5, 5)[None, :]
    fx, fy = T.mf_fx_fy_array(amg, 4000.0, k, a, 0.0, 0.9)
    assert fx.shape == (7, 5)
    for i in range(7):
        for j in range(5):
            assert (fx[i, j], fy[i, j]) == T.mf_fx_fy(amg, 4000.0, k[i, 0], a[0, j], 0.0, 0.9)


_SYM = T.load_tire()
_ASYM = T.tire_array(read_tir(MF), nominal_load_n=FZ0, lmuy=LMUY, symmetric=False)


@settings(max_examples=400, deadline=None)
@given(
    fz=st.floats(-2000.0, 3.0 * FZ0),
    kappa=st.floats(-5.0, 5.0),
    alpha=st.floats(-3.0, 3.0),
    gamma=st.floats(-0.05, 0.05),
    mu=st.floats(0.0, 1.5),
    sym=st.booleans(),
)
def test_property_finite_and_bounded_by_peak(fz, kappa, alpha, gamma, mu, sym):
    """|F| <= 1.05 x the pure-slip peak D. The unsymmetrised tyre is checked at gamma = 0 only:
    its camber thrust (PVY3, PVY4) adds ~8 % of D at 3 Fz0' and 0.05 rad, which is physics, not
    a bug; its zero-camber shifts stay below 4.5 %."""
    tp = _SYM if sym else _ASYM
    if not sym:
        gamma = 0.0
    fx, fy = T.mf_fx_fy(tp, fz, kappa, alpha, gamma, mu)
    assert math.isfinite(fx) and math.isfinite(fy)
    assert abs(fx) <= 1.05 * T.mf_peak_fx(tp, fz, mu) + 1e-9
    assert abs(fy) <= 1.05 * T.mf_peak_fy(tp, fz, mu) + 1e-9
    if fz <= 0.0 or mu == 0.0:
        assert abs(fx) < 1e-6 and abs(fy) < 1e-6


_TP_AMG = T.load_tire()
_TP_PURE = _TP_AMG.copy()
_TP_PURE[T.T_COMBINED] = 0.0


@settings(max_examples=300, deadline=None)
@given(fz=st.floats(-100.0, 12000.0), kappa=st.floats(-2.0, 2.0), alpha=st.floats(-1.6, 1.6),
       gamma=st.floats(-0.1, 0.1), mu=st.floats(-0.1, 1.5), which=st.sampled_from(["combined", "pure"]))
def test_fy_alone_is_the_combined_fy_bit_for_bit(fz, kappa, alpha, gamma, mu, which):
    """mf_fy (the predictor's front wheels) computes exactly mf_fx_fy's Fy."""
    tp = _TP_AMG if which == "combined" else _TP_PURE
    fy = T.mf_fy(tp, fz, kappa, alpha, gamma, mu)
    want = T.mf_fx_fy(tp, fz, kappa, alpha, gamma, mu)[1]
    assert fy == want or (math.isnan(fy) and math.isnan(want))


@settings(max_examples=500, deadline=None)
@given(fz=st.floats(-100.0, 12000.0), alpha=st.one_of(st.floats(-1.6, 1.6), st.sampled_from([0.0, -0.0])),
       gamma=st.sampled_from([0.0, -0.0, 0.02]), mu=st.floats(-0.1, 1.5), which=st.sampled_from(["combined", "pure"]))
def test_free_rolling_fy_is_the_combined_fy_at_zero_slip_bit_for_bit(fz, alpha, gamma, mu, which):
    """mf_fy_free_rolling (the predictor's free-rolling front wheels) is mf_fx_fy's Fy at
    kappa = 0 exactly, the sign of a zero force included."""
    tp = _TP_AMG if which == "combined" else _TP_PURE
    fy = T.mf_fy_free_rolling(tp, fz, alpha, gamma, mu)
    want = T.mf_fx_fy(tp, fz, 0.0, alpha, gamma, mu)[1]
    assert (fy == want and math.copysign(1.0, fy) == math.copysign(1.0, want)) or (math.isnan(fy) and math.isnan(want))


@settings(max_examples=300, deadline=None)
@given(fz=st.one_of(st.floats(-100.0, 12000.0), st.sampled_from([0.0, 1e-12])),
       alphas=st.lists(st.one_of(st.floats(-3.0, 3.0), st.sampled_from([0.0, -0.0])), min_size=1, max_size=8),
       gamma=st.sampled_from([0.0, -0.0, 0.02, -0.05]), mu=st.floats(-0.1, 1.5), sym=st.booleans())
def test_fy_pure_split_in_load_and_slip_is_mf_fy_pure_bit_for_bit(fz, alphas, gamma, mu, sym):
    """fy_pure_coeffs + fy_pure_at (the NMI's steering grid: one load, many slip angles) compute
    exactly mf_fy_pure, the sign of a zero force included, at an offset into a shared array."""
    tp = _SYM if sym else _ASYM
    c = np.full(3 * T.N_FYC, np.nan)
    T.fy_pure_coeffs(tp, fz, gamma, mu, c, T.N_FYC)
    for a in alphas:
        fy = T.fy_pure_at(tp, c, T.N_FYC, a)
        want = T.mf_fy_pure(tp, fz, a, gamma, mu)
        assert fy == want and math.copysign(1.0, fy) == math.copysign(1.0, want)
    assert np.isnan(c[:T.N_FYC]).all() and np.isnan(c[2 * T.N_FYC:]).all()  # nothing outside its slots


def _variant(name):
    """The car's tyre, and variants that take every branch of the combined-slip formula: pure slip
    only, Fx only, Fy only, a kappa-induced side force (the car's file has RVY6 = 0), no Fy shift,
    an Fx shift."""
    tp = _TP_AMG.copy()
    if name == "pure":
        tp[T.T_COMBINED] = 0.0
    elif name == "fx_only":
        tp[T.T_USE_FY] = 0.0
    elif name == "fy_only":
        tp[T.T_USE_FX] = 0.0
    elif name == "svyk":
        tp[T.T_RVY1], tp[T.T_RVY4], tp[T.T_RVY5], tp[T.T_RVY6] = 0.05, 10.0, 1.9, 8.0
    elif name == "no_shifts":
        tp[T.T_RHY1] = tp[T.T_RHY2] = 0.0
    elif name == "shift_xa":  # the car's tyre is packed with RHX1 = 0 (symmetrised): the file's value
        tp[T.T_RHX1] = 0.001683
    return tp


_FK_VARIANTS = {n: _variant(n) for n in ("car", "pure", "fx_only", "fy_only", "svyk", "no_shifts", "shift_xa")}


def _same(a, b):
    return (a == b and math.copysign(1.0, a) == math.copysign(1.0, b)) or (math.isnan(a) and math.isnan(b))


@settings(max_examples=400, deadline=None)
@given(fz=st.one_of(st.floats(-100.0, 12000.0), st.sampled_from([0.0, 1e-12])),
       alpha=st.one_of(st.floats(-1.6, 1.6), st.sampled_from([0.0, -0.0])),
       kappas=st.lists(st.one_of(st.floats(-2.0, 2.0), st.sampled_from([0.0, -0.0])), min_size=1, max_size=8),
       gamma=st.sampled_from([0.0, -0.0, 0.02]), mu=st.one_of(st.floats(-0.1, 1.5), st.sampled_from([0.0, 1e-12])),
       which=st.sampled_from(sorted(_FK_VARIANTS)))
def test_fx_fy_split_in_slip_angle_and_slip_ratio_is_mf_fx_fy_bit_for_bit(fz, alpha, kappas, gamma, mu, which):
    """fx_fy_coeffs + fx_fy_at / fx_at (the rear axle's wheel-speed sweeps: one load and slip angle,
    many slip ratios) compute exactly mf_fx_fy, the sign of a zero force included, at an offset into
    a shared array, on every branch of the formula."""
    tp = _FK_VARIANTS[which]
    c = np.full(3 * T.N_FKC, np.nan)
    T.fx_fy_coeffs(tp, fz, alpha, gamma, mu, c, T.N_FKC)
    for k in kappas:
        fx, fy = T.fx_fy_at(tp, c, T.N_FKC, k)
        want_x, want_y = T.mf_fx_fy(tp, fz, k, alpha, gamma, mu)
        assert _same(fx, want_x) and _same(fy, want_y)
        assert _same(T.fx_at(tp, c, T.N_FKC, k), want_x)
    assert np.isnan(c[:T.N_FKC]).all() and np.isnan(c[2 * T.N_FKC:]).all()  # nothing outside its slots


def test_load_tire_packs_each_file_once_and_hands_out_copies(tmp_path):
    import msgspec

    vp = load_params()
    path = T.default_tire_path(vp)
    a = T.load_tire(vp=vp)
    a[T.T_LMUY] = -1.0  # a caller's change stays its own
    b = T.load_tire(vp=vp)
    assert np.array_equal(b, T._pack_tire(read_tir(path), vp.tire))  # what parsing the file gives
    edited = tmp_path / "edited.tir"  # another file's bytes: packed anew
    edited.write_text(path.read_text(encoding="latin-1").replace("PDY1                     = 0.94002",
                                                                 "PDY1                     = 0.84002", 1),
                      encoding="latin-1")
    c = T.load_tire(edited, vp=vp)
    assert c[T.T_PDY1] == 0.84002 and b[T.T_PDY1] == 0.94002
    vp2 = msgspec.structs.replace(vp, tire=msgspec.structs.replace(vp.tire, lmuy=vp.tire.lmuy * 0.5))
    assert T.load_tire(vp=vp2)[T.T_LMUY] == pytest.approx(0.5 * b[T.T_LMUY])  # another scaling: anew
    with pytest.raises(TirError):
        T.load_tire(tmp_path / "missing.tir", vp=vp)
