"""Reference trajectories: geometry of the paper's figure-eight and the circle, profiles.

Expectations are derived by hand (Fresnel integrals for the entry clothoid, the figure-eight's
symmetry for the swept angles), not read back from the builder.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.special import fresnel

from driftgate.mission import trajectory as T

R8, D8, B8 = 22.0, 45.0, 0.6


@pytest.fixture(scope="module")
def f8() -> T.Trajectory:
    return T.figure_eight()


@pytest.fixture(scope="module")
def c10() -> T.Trajectory:
    return T.circle(radius_m=10.0, laps=3)


def fit_circle(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """Algebraic (Kasa) least-squares circle fit."""
    A = np.column_stack([x, y, np.ones_like(x)])
    rhs = x * x + y * y
    (a, b, c), *_ = np.linalg.lstsq(A, rhs, rcond=None)
    cx, cy = a / 2, b / 2
    return cx, cy, math.sqrt(c + cx * cx + cy * cy)


def clothoid_end(length: float, radius: float) -> tuple[float, float, float]:
    """Clothoid 0 -> 1/radius from the origin heading 0 (scipy Fresnel, pi t^2/2 convention)."""
    A = math.sqrt(radius * length)
    S, C = fresnel(length / (A * math.sqrt(math.pi)))
    k = A * math.sqrt(math.pi)
    return k * C, k * S, length / (2 * radius)


def expected_centres(start=(0.0, 0.0, 0.0), R=R8, D=D8, approach=70.0, lc=10.0):
    xe, ye, he = clothoid_end(lc, R)
    cx_l, cy_l = approach + xe - R * math.sin(he), ye + R * math.cos(he)  # start frame
    c, s = math.cos(start[2]), math.sin(start[2])
    c1 = np.array([start[0] + c * cx_l - s * cy_l, start[1] + s * cx_l + c * cy_l])
    c2 = c1 - D * np.array([c, s])  # circle 2 lies behind circle 1 along the approach direction
    return c1, c2


def poly_dist(px, py, x, y) -> float:
    """Distance from (px, py) to the polyline through (x, y)."""
    dx, dy = np.diff(x), np.diff(y)
    t = np.clip(((px - x[:-1]) * dx + (py - y[:-1]) * dy) / (dx * dx + dy * dy), 0, 1)
    return float(np.min(np.hypot(x[:-1] + t * dx - px, y[:-1] + t * dy - py)))


# ---------------------------------------------------------------------------
# figure-eight geometry
# ---------------------------------------------------------------------------
def test_entry_clothoid_matches_fresnel(f8):
    j = [i for i, el in enumerate(f8.elements) if el.label == "entry" and el.kind == "clothoid"][0]
    poses = T.element_poses(f8.elements, f8.start_pose)
    xe, ye, he = clothoid_end(10.0, R8)
    np.testing.assert_allclose(poses[j + 1], [70.0 + xe, ye, he], atol=1e-9)


def test_circle_centres_and_radius(f8):
    c1, c2 = expected_centres()
    for label, centre in (("circle_ccw", c1), ("circle_cw", c2)):
        m = f8.segment_mask(label)
        cx, cy, r = fit_circle(f8.x[m], f8.y[m])
        assert math.hypot(cx - centre[0], cy - centre[1]) < 0.01, label
        assert abs(r - R8) < 0.01, label
        # every sample of the label lies on that circle
        np.testing.assert_allclose(np.hypot(f8.x[m] - centre[0], f8.y[m] - centre[1]), R8, atol=1e-3)
    np.testing.assert_allclose(f8.params["center1"], c1, atol=1e-6)
    np.testing.assert_allclose(f8.params["center2"], c2, atol=1e-6)
    (ax, ay, _), (bx, by, _) = (fit_circle(f8.x[f8.segment_mask(l)], f8.y[f8.segment_mask(l)])
                                for l in ("circle_ccw", "circle_cw"))
    assert abs(math.hypot(ax - bx, ay - by) - D8) < 0.01


def test_transition_length_solution(f8):
    lt = f8.params["transition_length_m"]
    # small-angle hand estimate: half-S of length h ends at distance ~ R + h^2/(6R) from C1,
    # which must be D/2  =>  h = sqrt(6 R (D/2 - R)) = 8.12 m, S ~ 16.2 m
    assert abs(lt - 2 * math.sqrt(6 * R8 * (D8 / 2 - R8))) < 0.3
    for run in f8.runs("transition"):
        assert abs((f8.s[run.stop - 1] - f8.s[run.start]) - lt) < 2 * f8.ds
        k = f8.kappa[run]
        assert k[0] * k[-1] < 0  # curvature reverses sign through the S


def test_circles_driven_in_the_right_sense(f8):
    assert np.all(f8.kappa[f8.segment_mask("circle_ccw")] == pytest.approx(1 / R8))
    assert np.all(f8.kappa[f8.segment_mask("circle_cw")] == pytest.approx(-1 / R8))


def test_transitions_pass_through_midpoint(f8):
    c1, c2 = expected_centres()
    mid = 0.5 * (c1 + c2)
    runs = f8.runs("transition")
    assert len(runs) == 2 * 2 - 1
    headings = []
    for run in runs:
        sl = slice(run.start - 1, run.stop + 1)
        assert poly_dist(mid[0], mid[1], f8.x[sl], f8.y[sl]) < 1e-3
        i = run.start + int(np.argmin(np.abs(f8.kappa[run])))  # kappa = 0 at the centre of the S
        assert math.hypot(f8.x[i] - mid[0], f8.y[i] - mid[1]) < f8.ds
        headings.append(f8.psi_path[i])
    # the branches really cross at M (not tangent): the crossing angle is 2*(sigma - Lt/(4R))
    cross = abs(math.remainder(headings[0] - headings[1], 2 * math.pi))
    assert cross == pytest.approx(f8.params["crossing_angle_rad"], abs=0.01)
    assert 0.2 < cross < 0.6


def test_curvature_and_heading_continuity(f8, c10):
    slopes = {  # steepest planned curvature slope [1/m^2]
        f8: max(2 / R8 / f8.params["transition_length_m"], 1 / R8 / 10.0),  # S, entry/exit clothoid
        c10: max(0.1 / 8.0, 1 / c10.params["uturn_radius_m"] / 6.0),  # entry/exit, U-turn clothoid
    }
    for tr in (f8, c10):
        dk = np.abs(np.diff(tr.kappa))
        assert dk.max() < 1.01 * slopes[tr] * tr.ds  # no curvature jump anywhere
        # heading: psi' = kappa (trapezoid of the piecewise-linear kappa; exact except for the
        # kink of kappa at element joins between two samples: error <= dslope ds^2 / 8)
        dpsi = np.diff(tr.psi_path)
        np.testing.assert_allclose(dpsi, 0.5 * (tr.kappa[1:] + tr.kappa[:-1]) * np.diff(tr.s), atol=1e-4)
        assert np.max(np.abs(dpsi)) < 0.11 * tr.ds
        # positions: consecutive samples are one ds apart along a smooth curve
        step = np.hypot(np.diff(tr.x), np.diff(tr.y))
        np.testing.assert_allclose(step, tr.ds, atol=1e-4)
        # tangent heading agrees with the direction of the chords
        chord = np.arctan2(np.diff(tr.y), np.diff(tr.x))
        mid = 0.5 * (tr.psi_path[1:] + tr.psi_path[:-1])
        assert np.max(np.abs(np.remainder(chord - mid + np.pi, 2 * np.pi) - np.pi)) < 1e-4


def test_swept_angles_and_laps(f8):
    c1, c2 = expected_centres()
    sigma = f8.params["transition_sigma_rad"]
    hc = 10.0 / (2 * R8)
    full = 2 * math.pi - 2 * sigma
    expected = {
        "circle_ccw": [1.5 * math.pi - sigma - hc - 15.0 / R8, full],
        "circle_cw": [-full, -(0.5 * math.pi - sigma - hc - 8.0 / R8)],
    }
    for label, centre in (("circle_ccw", c1), ("circle_cw", c2)):
        runs = f8.runs(label)
        assert len(runs) == 2
        for run, exp in zip(runs, expected[label]):
            sl = slice(run.start - 1, run.stop + 1)  # include the neighbours across the boundaries
            integral = np.trapezoid(f8.kappa[sl], f8.s[sl])
            polar = np.unwrap(np.arctan2(f8.y[sl] - centre[1], f8.x[sl] - centre[0]))
            assert integral == pytest.approx(polar[-1] - polar[0], abs=1e-3)
            # the circle part alone (between the element boundaries) sweeps the planned angle
            j = int(f8.element[run.start])
            el = f8.elements[j]
            assert el.length_m * el.kappa0 == pytest.approx(exp, abs=1e-9)
    # one lap = circle 1 + S + circle 2 + S: net heading change 0; the full manoeuvre turns
    # from the approach heading to the reverse: integral of kappa over the path = pi
    assert np.trapezoid(f8.kappa, f8.s) == pytest.approx(math.pi, abs=1e-3)
    assert f8.psi_path[-1] - f8.psi_path[0] == pytest.approx(math.pi, abs=1e-9)
    for lap in (1, 2):
        m = (f8.lap == lap) & np.isin(f8.segment_id, [T.SEG_CIRCLE_CCW, T.SEG_CIRCLE_CW])
        assert np.any(f8.kappa[m] > 0) and np.any(f8.kappa[m] < 0)


def test_returns_to_start_at_rest(f8, c10):
    for tr in (f8, c10):
        assert math.hypot(tr.x[-1] - tr.x[0], tr.y[-1] - tr.y[0]) < 1.0
        assert math.hypot(tr.x[-1] - tr.x[0], tr.y[-1] - tr.y[0]) < 1e-6  # it closes exactly
        assert tr.V_ref[0] == 0.0 and tr.V_ref[-1] == 0.0
        assert tr.segment[-1] == "stop" and tr.segment[0] == "approach"
    # figure-eight comes back along the approach line heading the other way
    assert math.cos(f8.psi_path[-1] - f8.psi_path[0]) == pytest.approx(-1.0)
    # circle comes back heading the same way, having turned laps + 1 times
    assert c10.psi_path[-1] - c10.psi_path[0] == pytest.approx(2 * math.pi * 4, abs=1e-9)


def test_start_pose_is_first_sample_and_frame_moves_with_it():
    start = (12.0, -7.0, 0.7)
    tr = T.figure_eight(start=start)
    assert (tr.x[0], tr.y[0], tr.psi_path[0]) == pytest.approx(start)
    c1, c2 = expected_centres(start=start)
    cx, cy, r = fit_circle(tr.x[tr.segment_mask("circle_ccw")], tr.y[tr.segment_mask("circle_ccw")])
    assert math.hypot(cx - c1[0], cy - c1[1]) < 0.01 and abs(r - R8) < 0.01
    cx, cy, r = fit_circle(tr.x[tr.segment_mask("circle_cw")], tr.y[tr.segment_mask("circle_cw")])
    assert math.hypot(cx - c2[0], cy - c2[1]) < 0.01
    assert math.hypot(tr.x[-1] - start[0], tr.y[-1] - start[1]) < 1e-6


# ---------------------------------------------------------------------------
# sideslip, yaw rate and speed profiles
# ---------------------------------------------------------------------------
def test_beta_ref_signs_and_smoothness(f8):
    seg = f8.segment
    assert np.all(f8.beta_ref[seg == "circle_ccw"] == -B8)  # CCW drift: beta < 0
    assert np.all(f8.beta_ref[seg == "circle_cw"] == B8)
    assert np.all(f8.beta_ref[seg == "approach"] == 0.0)
    assert np.all(f8.beta_ref[(seg == "stop") | (seg == "return")] == 0.0)
    assert not np.any(f8.in_drift[(seg == "approach") | (seg == "stop")])
    assert np.all(f8.in_drift[np.isin(seg, ["entry", "circle_ccw", "transition", "circle_cw", "exit"])])
    # entry ramps monotonically 0 -> -b, exit +b -> 0
    ent, ext = f8.beta_ref[seg == "entry"], f8.beta_ref[seg == "exit"]
    assert np.all(np.diff(ent) <= 0) and ent[0] > -0.01 and ent[-1] < -B8 + 0.01
    assert np.all(np.diff(ext) <= 0) and ext[0] > B8 - 0.01 and ext[-1] < 0.01
    # transitions: -b cos(pi u) (CCW -> CW) and the reverse; zero at the S's centre
    lt = f8.params["transition_length_m"]
    for run in f8.runs("transition"):
        b = f8.beta_ref[run]
        assert abs(b[0] + b[-1]) < 0.01 and abs(abs(b[0]) - B8) < 0.01
        i0 = int(np.argmin(np.abs(f8.kappa[run])))
        assert abs(b[i0]) < 0.02
    # C1: slope bounded by the cosine blend's peak (pi b / Lt over a transition) ...
    fd = np.diff(f8.beta_ref) / np.diff(f8.s)
    assert np.max(np.abs(fd)) <= math.pi * B8 / lt * 1.001
    assert np.max(np.abs(f8.dbeta_ref_ds)) == pytest.approx(math.pi * B8 / lt, rel=1e-3)
    # ... the analytic slope is the finite difference, and it has no jumps
    # (beta'' jumps at the knots, so the mid-interval slope may differ by ~beta''max ds / 4)
    np.testing.assert_allclose(fd, 0.5 * (f8.dbeta_ref_ds[1:] + f8.dbeta_ref_ds[:-1]), atol=2e-3)
    # beta'' of the blend peaks at 2b pi^2 / (2 Lt^2) in a transition
    assert np.max(np.abs(np.diff(f8.dbeta_ref_ds))) < 1.01 * 2 * B8 * math.pi ** 2 / (2 * lt ** 2) * f8.ds


def test_r_ref_and_speed(f8):
    v = f8.params["v_drift_mps"]
    assert v == 13.5
    m = np.isin(f8.segment_id, [T.SEG_CIRCLE_CCW, T.SEG_CIRCLE_CW])
    np.testing.assert_allclose(f8.V_ref[m], v)
    np.testing.assert_allclose(f8.r_ref[m], f8.kappa[m] * v)  # steady circle: r = kappa V
    np.testing.assert_allclose(f8.r_ref[f8.segment_mask("circle_ccw")], v / R8)
    np.testing.assert_allclose(f8.r_ref, f8.V_ref * (f8.kappa - f8.dbeta_ref_ds))
    np.testing.assert_allclose(f8.phi_dot_ref, f8.kappa * f8.V_ref)
    # held through the transitions and the entry
    np.testing.assert_allclose(f8.V_ref[f8.segment_mask("transition") | f8.segment_mask("entry")], v)
    # acceleration-limited from rest (3 m/s^2) and to rest at the end (3 m/s^2)
    dv2 = np.diff(f8.V_ref ** 2) / np.diff(f8.s)
    assert dv2.max() <= 2 * 3.0 * (1 + 1e-9) and dv2.min() >= -2 * 3.0 * (1 + 1e-9)
    i = np.searchsorted(f8.s, 10.0)
    assert f8.V_ref[i] == pytest.approx(math.sqrt(2 * 3.0 * f8.s[i]))
    assert f8.V_ref[np.searchsorted(f8.s, 69.0)] == pytest.approx(v)  # entry speed reached on the approach
    assert f8.a_ref[0] == pytest.approx(3.0, rel=1e-6)


def test_v_drift_callable_and_grip_limit(c10):
    calls = []

    def v_eq(kappa_abs, beta_abs):
        calls.append((kappa_abs, beta_abs))
        return 8.0 + beta_abs

    tr = T.circle(radius_m=10.0, laps=1, v_drift=v_eq)
    assert (pytest.approx(0.1), pytest.approx(0.6)) in [tuple(c) for c in calls]
    np.testing.assert_allclose(tr.V_ref[tr.segment_mask("circle_ccw")], 8.6)
    # grip limit on the return U-turn (non-drift): V <= sqrt(mu g / |kappa|)
    m = (c10.segment_id == T.SEG_RETURN) & (np.abs(c10.kappa) > 1e-6)
    assert np.any(m)
    lim = np.sqrt(0.7 * 9.81 / np.abs(c10.kappa[m]))
    assert np.all(c10.V_ref[m] <= lim + 1e-9)
    assert np.min(lim - c10.V_ref[m]) < 1e-6  # and it is the active limit at the apex


def test_circle_geometry(c10):
    m = c10.segment_mask("circle_ccw")
    cx, cy, r = fit_circle(c10.x[m], c10.y[m])
    xe, ye, he = clothoid_end(8.0, 10.0)
    assert math.hypot(cx - (40.0 + xe - 10 * math.sin(he)), cy - (ye + 10 * math.cos(he))) < 0.01
    assert abs(r - 10.0) < 0.01
    drift = c10.in_drift
    assert np.trapezoid(c10.kappa[drift], c10.s[drift]) == pytest.approx(2 * math.pi * 3 + math.pi, abs=0.01)
    assert set(np.unique(c10.lap[drift])) == {1, 2, 3}
    assert np.all(c10.beta_ref[m] == -0.6)


def test_table_for_pyarrow(f8):
    pa = pytest.importorskip("pyarrow")
    tab = pa.table(f8.to_table())
    for col in ("s", "x", "y", "kappa", "beta_ref", "r_ref", "V_ref", "segment", "psi_path", "in_drift"):
        assert col in tab.column_names
    assert tab.schema.field("segment").type == pa.string()
    assert tab.schema.field("V_ref").type == pa.float64()
    assert tab.num_rows == f8.n
    for a in (f8.s, f8.x, f8.kappa, f8.V_ref):
        assert a.dtype == np.float64 and a.flags.c_contiguous


def test_general_builder_and_errors():
    els = [T.straight(10.0, "approach", beta=(0.0, 0.0)),
           T.clothoid(0.0, 0.05, 10.0, "entry", drift=True, hold_speed=True),
           T.arc(0.05, 20.0, "circle_ccw", drift=True, beta=(-0.3, -0.3)),
           T.clothoid(0.05, 0.0, 10.0, "exit", drift=True, hold_speed=True),
           T.straight(30.0, "return", beta=(0.0, 0.0))]
    tr = T.build_trajectory(els, v_drift=9.0, ds=0.5)
    assert tr.length_m == pytest.approx(80.0)
    assert tr.ds == pytest.approx(0.5)
    assert tr.psi_path[-1] == pytest.approx(0.05 * 10 / 2 * 2 + 0.05 * 20)
    with pytest.raises(ValueError, match="center_distance_m"):
        T.figure_eight(center_distance_m=44.0)
    with pytest.raises(ValueError, match="approach_length_m"):
        T.figure_eight(approach_length_m=40.0)
    with pytest.raises(ValueError, match="laps"):
        T.figure_eight(laps=0)
    with pytest.raises(ValueError, match="beta_ref jumps"):
        T.build_trajectory([T.straight(5.0, beta=(0.0, 0.0)), T.arc(0.1, 5.0, beta=(0.5, 0.5))])
    with pytest.raises(ValueError):
        T.arc(0.1, -1.0)
