"""Path matching: hand-computed projections, continuity through the figure-eight crossing."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from driftgate.mission import trajectory as T
from driftgate.controller.path_matching import (
    MatchResult, PathMatcher, _match, _match_global, _search, interp_column, match, match_global, normals, wrap_angle,
)


@pytest.fixture(scope="module")
def f8() -> T.Trajectory:
    return T.figure_eight()


def arrays(tr):
    return tr.s, tr.x, tr.y, tr.psi_path


def test_straight_projection_signs():
    # straight from (1, 2) heading 30 deg
    psi = math.radians(30.0)
    tr = T.build_trajectory([T.straight(20.0)], start=(1.0, 2.0, psi), v_drift=5.0)
    t_hat = np.array([math.cos(psi), math.sin(psi)])
    n_left = np.array([-math.sin(psi), math.cos(psi)])
    for along, lat in ((5.3, 1.2), (7.0, -0.5), (12.34, 0.0), (0.6, -3.0)):
        p = np.array([1.0, 2.0]) + along * t_hat + lat * n_left
        s, e, idx = match(*arrays(tr), p[0], p[1], along + 0.3, 5.0)
        assert s == pytest.approx(along, abs=1e-9)
        assert e == pytest.approx(lat, abs=1e-9)  # left of the path -> e > 0
        assert tr.s[idx] <= s <= tr.s[idx + 1]


def test_arc_projection():
    # CCW arc of radius 10 from the origin heading +x: centre (0, 10); start at polar -pi/2
    R = 10.0
    tr = T.build_trajectory([T.arc(1 / R, 0.5 * math.pi * R)], v_drift=5.0)
    for theta, rho in ((0.7, 8.0), (1.2, 11.5), (0.31, 10.0)):
        px = rho * math.cos(-0.5 * math.pi + theta)
        py = R + rho * math.sin(-0.5 * math.pi + theta)
        s, e, _ = match(*arrays(tr), px, py, R * theta, 3.0)
        assert s == pytest.approx(R * theta, abs=1e-4)
        # inside a left turn = left = positive; the chords sit inside the arc by at most the
        # sagitta ds^2 / (8 R) = 0.8 mm
        assert e == pytest.approx(R - rho, abs=1e-3)


def test_s_is_smooth_for_offset_points_on_an_arc():
    # a plain chord projection stalls on the convex side / jumps back on the concave side at
    # every sample; projecting along interpolated normals keeps s = R * theta for any offset
    R = 10.0
    tr = T.build_trajectory([T.arc(1 / R, math.pi * R)], v_drift=5.0)
    theta = np.linspace(0.05, math.pi - 0.05, 2001)
    for rho in (6.0, 13.0):
        pm = PathMatcher(tr)
        s = np.array([pm.update(rho * math.sin(th), R - rho * math.cos(th), th).s for th in theta])
        np.testing.assert_allclose(s, R * theta, atol=2e-4)
        assert np.all(np.diff(s) > 0.0)


def test_path_ends_clamp_and_extend():
    tr = T.build_trajectory([T.straight(10.0)], v_drift=5.0)
    s, e, idx = match(*arrays(tr), -2.0, 0.7, 0.0, 3.0)
    assert s == 0.0 and e == pytest.approx(0.7) and idx == 0  # perpendicular, not to the vertex
    s, e, idx = match(*arrays(tr), 13.0, -0.4, 9.9, 5.0)
    assert s == pytest.approx(10.0) and e == pytest.approx(-0.4) and idx == tr.n - 2
    pm = PathMatcher(tr, done_tol_m=0.5)
    assert not pm.update(1.0, 0.0, 0.0).progress_done
    for xq in (4.0, 7.0):
        assert not pm.update(xq, 0.1, 0.0).progress_done
    r = pm.update(9.6, 0.1, 0.0)
    assert r.progress_done and r.s == pytest.approx(9.6)
    assert pm.update(12.0, 0.0, 0.0).s == pytest.approx(10.0)
    assert pm.update(9.0, 0.0, 0.0).progress_done  # latched


def test_wrap_and_dphi_at_pi():
    assert wrap_angle(math.pi + 0.1) == pytest.approx(-math.pi + 0.1)
    assert wrap_angle(-math.pi - 0.1) == pytest.approx(math.pi - 0.1)
    assert wrap_angle(7 * math.pi + 0.2) == pytest.approx(-math.pi + 0.2)
    assert -math.pi <= wrap_angle(math.pi) < math.pi
    # westbound straight: path tangent pi; course angles either side of the +-pi cut
    tr = T.build_trajectory([T.straight(20.0)], start=(0.0, 0.0, math.pi), v_drift=5.0)
    pm = PathMatcher(tr)
    r = pm.update(-5.0, 0.0, -math.pi + 0.1)
    assert r.dphi == pytest.approx(0.1, abs=1e-12)
    r = pm.update(-5.1, 0.0, math.pi - 0.1)
    assert r.dphi == pytest.approx(-0.1, abs=1e-12)
    assert abs(r.psi_ref) == pytest.approx(math.pi)
    # unwrapped tangent after laps of a circle (psi_path ~ 2 pi k) still gives a small dphi
    c = T.circle(radius_m=10.0, laps=2)
    pm = PathMatcher(c)
    i = int(np.flatnonzero(c.lap == 2)[10])
    pm.reset(s_guess=c.s[i])
    r = pm.update(c.x[i], c.y[i], wrap_angle(c.psi_path[i]) + 0.05)
    assert c.psi_path[i] > 2 * math.pi
    assert r.dphi == pytest.approx(0.05, abs=1e-9)


def drive_through(tr, step_m, offset_fn):
    """Points along the path at arc length s_true with a lateral offset; returns the matches."""
    s_true = np.arange(0.0, tr.length_m, step_m)
    x = np.interp(s_true, tr.s, tr.x)
    y = np.interp(s_true, tr.s, tr.y)
    psi = np.interp(s_true, tr.s, tr.psi_path)
    off = offset_fn(s_true)
    px, py = x - off * np.sin(psi), y + off * np.cos(psi)
    pm = PathMatcher(tr)
    res = [pm.update(px[i], py[i], psi[i]) for i in range(s_true.size)]
    return s_true, off, res


def test_continuity_through_self_crossing(f8):
    s_true, off, res = drive_through(f8, 0.135, lambda s: 0.6 * np.sin(s / 7.0))
    s = np.array([r.s for r in res])
    e = np.array([r.e for r in res])
    assert np.all(np.diff(s) > 0.0)  # monotonic, never jumps back or to the other branch
    np.testing.assert_allclose(s, s_true, atol=0.02)
    np.testing.assert_allclose(e, off, atol=0.01)
    # every pass through the crossing point M was matched on its own transition
    mid = np.array(f8.params["midpoint"])
    seg = np.array([r.segment_id for r in res])
    for run in f8.runs("transition"):
        k = (s_true >= f8.s[run.start]) & (s_true <= f8.s[run.stop - 1])
        assert np.all(seg[k] == T.SEG_TRANSITION)
    near = np.hypot(np.interp(s_true, f8.s, f8.x) - mid[0], np.interp(s_true, f8.s, f8.y) - mid[1]) < 1.0
    assert near.sum() > 3 * 10  # we did drive through M three times


_F8 = T.figure_eight()
_F8_NRM = normals(_F8.psi_path)


@settings(max_examples=400, deadline=None)
@given(s0=st.floats(-20.0, 600.0), lateral=st.floats(-30.0, 30.0), along=st.floats(-3.0, 3.0),
       lag=st.floats(-12.0, 12.0), window=st.floats(0.1, 40.0))
def test_pruned_search_is_the_full_search(s0, lateral, along, lag, window):
    """The windowed match skips segments whose chord lies beyond the best projection (the
    pruning): the same (s, e, idx) bit for bit as projecting onto every segment, for points on,
    beside and far off the figure-eight (its crossing, its ends, outside every normal fan) and any
    previous s and window."""
    tr = _F8
    x = float(np.interp(s0, tr.s, tr.x)) + along * math.cos(float(np.interp(s0, tr.s, tr.psi_path)))
    y = float(np.interp(s0, tr.s, tr.y)) + lateral
    s_prev = s0 + lag
    pruned = _match(tr.s, tr.x, tr.y, _F8_NRM, x, y, s_prev, window, True)
    full = _match(tr.s, tr.x, tr.y, _F8_NRM, x, y, s_prev, window, False)
    assert pruned == full
    # the global match (its refinement pruned) against a brute-force minimum over the whole path
    sg, eg, ig = _match_global(tr.s, tr.x, tr.y, tr.psi_path, _F8_NRM, x, y, math.nan, 0.05)
    sf, ef, _ = _match(tr.s, tr.x, tr.y, _F8_NRM, x, y, 0.5 * tr.s[-1], tr.s[-1], False)
    assert abs(eg) <= abs(ef) + 0.05 + 1e-9


def _serpentine():
    """Straights 0.4 m apart joined by half circles: a point between them lies in the normal fans
    of several segments (one per straight), so the search has several candidates to choose from."""
    pts, heads = [], []
    for lane in range(6):
        xs = np.arange(0.0, 20.0, 0.25)
        d = 1.0 if lane % 2 == 0 else -1.0
        y = 0.4 * lane
        pts += [((x if d > 0 else 20.0 - x), y) for x in xs]
        heads += [0.0 if d > 0 else math.pi] * len(xs)
        th = np.linspace(0.0, math.pi, 8, endpoint=False)[1:]
        cx = 20.0 if d > 0 else 0.0
        pts += [(cx + d * 0.2 * math.sin(t), y + 0.2 - 0.2 * math.cos(t)) for t in th]
        heads += [(t if d > 0 else math.pi + t) for t in th]
    xy = np.array(pts)
    ss = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    psis = np.unwrap(np.array(heads))
    return ss, np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1]), normals(psis)


_SERP = _serpentine()


@settings(max_examples=400, deadline=None)
@given(px=st.floats(-3.0, 23.0), py=st.floats(-3.0, 5.0), a=st.integers(0, 10_000), b=st.integers(0, 10_000),
       seed=st.integers(-1, 10_000))
# outside the first half circle's fan, where Newton does not find the foot point of the far lane's
# segment 169 and its e (0.08 m, of a point 0.9 m away) beat the true 0.34 m until _project refused it
@example(px=-0.36328125, py=-0.34375, a=0, b=169, seed=0)
def test_pruning_never_changes_the_best_segment(px, py, a, b, seed):
    """_search with pruning against without, over any range of segments and any seed, on a path
    with several candidate segments at every point (a wrong bound there changes the winner) and
    curves tight enough (0.2 m radius, 26 deg a segment) for the projection's Newton to miss."""
    ss, xs, ys, nrm = _SERP
    n = ss.shape[0] - 1
    lo, hi = sorted((a % n, b % n))
    seed = -1 if seed < 0 else lo + seed % (hi - lo + 1)
    assert _search(ss, xs, ys, nrm, lo, hi, px, py, seed, True) == _search(ss, xs, ys, nrm, lo, hi, px, py, seed, False)


def test_crossing_point_is_ambiguous_but_window_keeps_branch(f8):
    mid = f8.params["midpoint"]
    runs = f8.runs("transition")
    for run in runs:
        s_mid = f8.s[run.start + int(np.argmin(np.abs(f8.kappa[run])))]
        s, e, _ = match(*arrays(f8), mid[0], mid[1], s_mid - 0.2, 8.0)
        assert s == pytest.approx(s_mid, abs=0.15) and abs(e) < 1e-3
    # a point slightly beside M: the globally nearest branch is not necessarily ours
    first = f8.s[runs[0].start + int(np.argmin(np.abs(f8.kappa[runs[0]])))]
    second = f8.s[runs[1].start + int(np.argmin(np.abs(f8.kappa[runs[1]])))]
    p = np.array(mid) + 0.3 * np.array([math.cos(f8.psi_path[0]), math.sin(f8.psi_path[0])])
    s1, _, _ = match(*arrays(f8), p[0], p[1], first, 8.0)
    s2, _, _ = match(*arrays(f8), p[0], p[1], second, 8.0)
    assert abs(s1 - first) < 2.0 and abs(s2 - second) < 2.0


def test_global_start_prefers_approach_over_coincident_return(f8):
    # the figure-eight's return straight runs back along the approach line to the start point
    pm = PathMatcher(f8)
    r = pm.update(0.3, 0.05, 0.0)  # at the start, facing along the approach
    assert r.s == pytest.approx(0.3, abs=1e-6) and r.segment_id == T.SEG_APPROACH
    assert not r.progress_done and r.V_ref < 2.0
    # facing the other way, the same point is the end of the return
    s, e, _ = match_global(f8.s, f8.x, f8.y, f8.psi_path, 0.3, 0.05, math.pi, 0.05)
    assert s == pytest.approx(f8.length_m - 0.3, abs=1e-6) and e == pytest.approx(-0.05)
    # without heading: earliest s among equally near candidates
    s, _, _ = match_global(f8.s, f8.x, f8.y, f8.psi_path, 0.3, 0.05, math.nan, 0.05)
    assert s == pytest.approx(0.3, abs=1e-6)
    # starting in the drift on circle 1: the first lap's pass is chosen
    c1 = f8.params["center1"]
    run = f8.runs("circle_ccw")[1]  # the 2nd lap's pass over circle 1; take its top point...
    polar = np.arctan2(f8.y[run] - c1[1], f8.x[run] - c1[0])
    i = run.start + int(np.argmin(np.abs(polar - 0.5 * math.pi)))
    s, _, _ = match_global(f8.s, f8.x, f8.y, f8.psi_path, f8.x[i], f8.y[i], f8.psi_path[i], 0.05)
    assert f8.lap[np.searchsorted(f8.s, s)] == 1  # ...is matched to the same spot in lap 1
    assert s < f8.s[i] - 100.0


def test_interpolated_reference(f8):
    pm = PathMatcher(f8)
    pm.reset(s_guess=20.0)
    s_q = 20.1
    x = float(np.interp(s_q, f8.s, f8.x))
    y = float(np.interp(s_q, f8.s, f8.y))
    r = pm.update(x, y, 0.0)
    assert isinstance(r, MatchResult)
    assert r.s == pytest.approx(s_q, abs=1e-9)
    assert r.V_ref == pytest.approx(np.interp(s_q, f8.s, f8.V_ref))
    assert r.a_ref == pytest.approx(np.interp(s_q, f8.s, f8.a_ref))
    assert interp_column(f8.s, f8.V_ref, s_q) == pytest.approx(r.V_ref)
    # in the circle: kappa, beta_ref, r_ref of the steady drift
    i = f8.runs("circle_ccw")[0].start + 100
    pm.reset(s_guess=f8.s[i])
    r = pm.update(f8.x[i], f8.y[i], f8.psi_path[i] - 0.6)
    assert r.kappa == pytest.approx(1 / 22.0) and r.beta_ref == pytest.approx(-0.6)
    assert r.r_ref == pytest.approx(13.5 / 22.0) and r.in_drift and r.lap == 1
    assert r.segment_id == T.SEG_CIRCLE_CCW and r.dphi == pytest.approx(-0.6)
