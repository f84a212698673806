"""Path matching: project the vehicle onto the sampled reference path, continuous in s.

The path is the polyline through the trajectory samples (s, x, y) with the exact tangent
headings psi_path at the samples; a point is projected onto segment [i, i+1] along the linearly
interpolated normals (continuous in s across the samples, independent of the lateral offset),
and s is interpolated linearly along the segment. `match` searches only the segments within +-window_m of
the previous arc length, so at the figure-eight's self-crossing (and where the approach line and
the return straight coincide) the match stays on the branch being driven and s is continuous.
`match_global` is the start-up search: over the whole path, optionally gated by heading, and
among near-equal candidates (laps driven over the same circle, coincident approach/return
lines) it takes the one with the smallest s.

Signed lateral error e > 0 when the point is LEFT of the path (ISO, y left). The first and the
last segment are extended as straight lines beyond the path ends: s is clamped to [0, s_end],
e stays the perpendicular offset.

Course-angle error dphi = wrap(phi - psi_path(s)) with phi = psi + beta the course angle.

The numba kernels take plain float64 arrays; `PathMatcher` is the small stateful wrapper the
controller uses at 100 Hz.
"""

from __future__ import annotations

import math

import msgspec
import numpy as np
from numba import njit

from driftgate.mission.trajectory import (
    N_REF, REF_A, REF_BETA, REF_DBETA, REF_DRIFT, REF_KAPPA, REF_LAP, REF_PSI, REF_R, REF_SEG,
    REF_V, Trajectory,
)

_TWO_PI = 2.0 * math.pi


@njit(cache=True)
def wrap_angle(a: float) -> float:
    """Wrap to [-pi, pi)."""
    return (a + math.pi) % _TWO_PI - math.pi


@njit(cache=True)
def path_normals(psis, out):
    """The path's unit normals at the samples into out (2, n): (-sin psi, cos psi), computed once
    per path (what `_project` evaluated for both ends of every segment it tried)."""
    for i in range(psis.shape[0]):
        out[0, i] = -math.sin(psis[i])
        out[1, i] = math.cos(psis[i])


def normals(psis: np.ndarray) -> np.ndarray:
    out = np.empty((2, psis.shape[0]))
    path_normals(np.ascontiguousarray(psis, dtype=np.float64), out)
    return out


FOOT_SIN2 = 1e-18  # a foot point's normal within 1e-9 rad of the point's direction (Newton: ~1e-16)
FOOT_ABS2 = 1.0  # [m^2] ... or within 1e-9 m of the point (a point on the path has no direction)


@njit(cache=True)
def _project(ss, xs, ys, nrm, i, x, y, ext_lo, ext_hi):
    """Project (x, y) onto segment i along the linearly interpolated exact path normals.

    The foot point p(t) = p_i + t (p_{i+1} - p_i) is the one whose interpolated normal
    n(t) = (1 - t) n_i + t n_{i+1} passes through the point; this makes s continuous across the
    vertices for points off the path (a plain chord projection stalls on the convex side and
    jumps on the concave side), and s(P) does not depend on the lateral offset.
    Returns (ok, s, e, e^2): ok is False when the foot point lies outside the segment (unless the
    segment is a path end and ext_lo / ext_hi allows extending it as a straight line) or Newton
    found none (FOOT_SIN2): then |e| is the distance to a point of the chord."""
    x0 = xs[i]
    y0 = ys[i]
    dx = xs[i + 1] - x0
    dy = ys[i + 1] - y0
    n0x = nrm[0, i]
    n0y = nrm[1, i]
    dnx = nrm[0, i + 1] - n0x
    dny = nrm[1, i + 1] - n0y
    wx = x - x0
    wy = y - y0
    # f(t) = (w - t d) x (n0 + t dn) = c + b t + a t^2
    c = wx * n0y - wy * n0x
    b = (wx * dny - wy * dnx) - (dx * n0y - dy * n0x)
    a = -(dx * dny - dy * dnx)
    if b == 0.0:
        return False, ss[i], 0.0, np.inf
    t = -c / b
    for _ in range(3):  # Newton on the (nearly linear) quadratic
        fp = 2.0 * a * t + b
        if fp == 0.0:
            break
        t -= (c + b * t + a * t * t) / fp
    if t < 0.0:
        if not ext_lo or t < -1e6:
            return False, ss[i], 0.0, np.inf
    elif t > 1.0:
        if not ext_hi or t > 1e6:
            return False, ss[i + 1], 0.0, np.inf
    nx = n0x + t * dnx
    ny = n0y + t * dny
    nn = math.sqrt(nx * nx + ny * ny)
    qx = wx - t * dx
    qy = wy - t * dy
    # the foot point's normal passes through the point, (P - p(t)) x n(t) = 0, to rounding; where
    # Newton did not get there (a point far outside a tight curve's fan) there is no foot point,
    # and e (the offset's component along a normal that misses the point) would be smaller than
    # the distance: such a segment is not a candidate (what lets _search prune on the distance)
    cr = qx * ny - qy * nx
    if cr * cr > FOOT_SIN2 * (qx * qx + qy * qy + FOOT_ABS2) * (nn * nn):
        return False, ss[i], 0.0, np.inf
    e = (qx * nx + qy * ny) / nn
    tc = min(max(t, 0.0), 1.0)
    return True, ss[i] + tc * (ss[i + 1] - ss[i]), e, e * e


@njit(cache=True)
def _nearest_vertex(ss, xs, ys, lo, hi, x, y):
    best = np.inf
    j = lo
    for k in range(lo, hi + 1):
        d2 = (x - xs[k]) ** 2 + (y - ys[k]) ** 2
        if d2 < best:
            best = d2
            j = k
    # sign from the segment leaving (or entering) the vertex
    k = j if j < ss.shape[0] - 1 else j - 1
    cross = (xs[k + 1] - xs[k]) * (y - ys[j]) - (ys[k + 1] - ys[k]) * (x - xs[j])
    return ss[j], math.copysign(math.sqrt(best), cross), min(j, ss.shape[0] - 2)


PRUNE_MARGIN_M = 1e-3  # [m] what a skipped segment's chord must lie beyond the best projection (rounding: ~1e-12)


@njit(cache=True)
def _search(ss, xs, ys, nrm, lo, hi, x, y, seed, prune):
    """The best projection over segments lo..hi: the smallest e^2, the first on a tie.

    prune: a segment whose chord lies farther from the point than the best projection so far (or
    the seed segment's, seed >= 0) is not projected: |e| is the distance to a point of the chord,
    at least |P - p_i| - |p_{i+1} - p_i|, so it cannot win (the result is the same bit for bit; a
    test checks it). The path's end segments, extended as lines, are always projected."""
    n = ss.shape[0]
    best_d2 = np.inf
    best_s = ss[lo]
    best_e = 0.0
    best_i = -1
    reach = np.inf
    if prune and seed >= 0:
        ok, _, _, d2 = _project(ss, xs, ys, nrm, seed, x, y, seed == 0, seed == n - 2)
        if ok:
            reach = math.sqrt(d2) + PRUNE_MARGIN_M
    for i in range(lo, hi + 1):
        if reach < np.inf and i != seed and i != 0 and i != n - 2:
            lim = reach + abs(xs[i + 1] - xs[i]) + abs(ys[i + 1] - ys[i])
            if (x - xs[i]) ** 2 + (y - ys[i]) ** 2 > lim * lim:
                continue
        ok, s, e, d2 = _project(ss, xs, ys, nrm, i, x, y, i == 0, i == n - 2)
        if ok and d2 < best_d2:
            best_d2 = d2
            best_s = s
            best_e = e
            best_i = i
            if prune:
                reach = min(reach, math.sqrt(d2) + PRUNE_MARGIN_M)
    if best_i < 0:  # far outside every segment's normal fan: nearest vertex
        return _nearest_vertex(ss, xs, ys, lo, min(hi + 1, n - 1), x, y)
    return best_s, best_e, best_i


def match(ss, xs, ys, psis, x, y, s_prev, window_m):
    """Windowed projection of (x, y) onto the sampled path (ss, xs, ys, psis) around s_prev.

    Returns (s, e, idx): interpolated arc length, signed lateral error (left > 0) and the index of
    the segment [idx, idx + 1] the point projects onto. (`PathMatcher` keeps the normals.)"""
    return _match(ss, xs, ys, normals(psis), float(x), float(y), float(s_prev), float(window_m))


@njit(cache=True)
def _match(ss, xs, ys, nrm, x, y, s_prev, window_m, prune=True):
    n = ss.shape[0]
    lo = np.searchsorted(ss, s_prev - window_m, side="right") - 1
    hi = np.searchsorted(ss, s_prev + window_m, side="left")
    if lo < 0:
        lo = 0
    if hi > n - 2:
        hi = n - 2
    if lo > hi:
        lo = hi
    # seeded with the segment the previous match lay on
    seed = min(max(np.searchsorted(ss, s_prev, side="right") - 1, lo), hi)
    return _search(ss, xs, ys, nrm, lo, hi, x, y, seed, prune)


def match_global(ss, xs, ys, psis, x, y, heading, tol_m):
    """`_match_global` (below) with the path's normals computed here."""
    psis = np.ascontiguousarray(psis, dtype=np.float64)
    return _match_global(ss, xs, ys, psis, normals(psis), float(x), float(y), float(heading), float(tol_m))


@njit(cache=True)
def _match_global(ss, xs, ys, psis, nrm, x, y, heading, tol_m):
    """Whole-path projection for the first call. Segments whose tangent differs from `heading`
    by more than 90 deg are ignored (pass NaN to disable). Among candidates within tol_m of the
    closest distance, the one with the smallest s wins (laps over the same circle, coincident
    approach and return lines). Returns (s, e, idx)."""
    n = ss.shape[0]
    for use_heading in (not math.isnan(heading), False):
        dmin = np.inf
        for i in range(n - 1):
            if use_heading and math.cos(heading - 0.5 * (psis[i] + psis[i + 1])) < 0.0:
                continue
            ok, s, e, d2 = _project(ss, xs, ys, nrm, i, x, y, i == 0, i == n - 2)
            if ok and d2 < dmin:
                dmin = d2
        if dmin == np.inf:
            continue
        dlim = math.sqrt(dmin) + tol_m
        for i in range(n - 1):
            if use_heading and math.cos(heading - 0.5 * (psis[i] + psis[i + 1])) < 0.0:
                continue
            ok, s, e, d2 = _project(ss, xs, ys, nrm, i, x, y, i == 0, i == n - 2)
            if ok and math.sqrt(d2) <= dlim:
                # first branch within tolerance: refine to its local minimum
                hi = i
                while hi < n - 2 and hi < i + 64:
                    hi += 1
                return _search(ss, xs, ys, nrm, i, hi, x, y, -1, True)
    return _nearest_vertex(ss, xs, ys, 0, n - 1, x, y)


@njit(cache=True)
def interp_ref(ss, cols, s, idx, out):
    """Linear interpolation of every row of cols (N_REF, n) at s on segment idx, into out.
    Discrete columns (segment id, drift flag, lap) take the nearest sample."""
    n = ss.shape[0]
    if idx < 0:
        idx = 0
    if idx > n - 2:
        idx = n - 2
    h = ss[idx + 1] - ss[idx]
    t = (s - ss[idx]) / h if h > 0.0 else 0.0
    if t < 0.0:
        t = 0.0
    elif t > 1.0:
        t = 1.0
    near = idx if t < 0.5 else idx + 1
    for k in range(cols.shape[0]):
        if k == REF_SEG or k == REF_DRIFT or k == REF_LAP:
            out[k] = cols[k, near]
        else:
            out[k] = cols[k, idx] + t * (cols[k, idx + 1] - cols[k, idx])


@njit(cache=True)
def match_interp(ss, xs, ys, nrm, cols, x, y, course_angle, s_prev, window_m, out):
    """`match` then `interp_ref` into out, in one call (a matcher's usual step): returns
    (s, e, idx, psi_ref, dphi) with psi_ref = wrap(out[REF_PSI]), dphi = wrap(course - out[REF_PSI])."""
    s, e, idx = _match(ss, xs, ys, nrm, x, y, s_prev, window_m)
    interp_ref(ss, cols, s, idx, out)
    return s, e, idx, wrap_angle(out[REF_PSI]), wrap_angle(course_angle - out[REF_PSI])


@njit(cache=True)
def match_global_interp(ss, xs, ys, psis, nrm, cols, x, y, course_angle, tol_m, out):
    """`_match_global` then `interp_ref` into out, in one call (a matcher's first step; one compiled
    function to load instead of three): returns (s, e, idx, psi_ref, dphi) as `match_interp`."""
    s, e, idx = _match_global(ss, xs, ys, psis, nrm, x, y, course_angle, tol_m)
    interp_ref(ss, cols, s, idx, out)
    return s, e, idx, wrap_angle(out[REF_PSI]), wrap_angle(course_angle - out[REF_PSI])


@njit(cache=True)
def interp_column(ss, col, s):
    """Linear interpolation of one column at s (clamped to the path)."""
    n = ss.shape[0]
    i = np.searchsorted(ss, s, side="right") - 1
    if i < 0:
        i = 0
    if i > n - 2:
        i = n - 2
    h = ss[i + 1] - ss[i]
    t = (s - ss[i]) / h
    if t < 0.0:
        t = 0.0
    elif t > 1.0:
        t = 1.0
    return col[i] + t * (col[i + 1] - col[i])


class MatchResult(msgspec.Struct, frozen=True):
    """Reference at the matched point. psi_ref is wrapped to [-pi, pi); dphi = wrap(phi - psi_ref).
    a_ref = V_ref dV_ref/ds (reference acceleration), dbeta_ref_ds for beta_ref_dot = V dbeta/ds."""

    s: float
    e: float
    dphi: float
    kappa: float
    beta_ref: float
    r_ref: float
    V_ref: float
    psi_ref: float
    idx: int
    segment_id: int
    in_drift: bool
    progress_done: bool
    a_ref: float = 0.0
    dbeta_ref_ds: float = 0.0
    lap: int = 0


class PathMatcher:
    """Stateful matcher: keeps s_prev between calls.

    update(x, y, course_angle) -> MatchResult. The first call (or after `reset()`) searches the
    whole path gated by course_angle (at standstill pass the yaw angle psi), preferring the
    earliest s; later calls search +-window_m around the previous s. `progress_done` latches
    once s >= s_end - done_tol_m.
    """

    def __init__(self, traj: Trajectory, window_m: float = 8.0, done_tol_m: float = 0.5,
                 global_tol_m: float = 0.05) -> None:
        if not window_m > 0.0:
            raise ValueError("window_m must be > 0")
        self.traj = traj
        self.window_m = float(window_m)
        self.done_tol_m = float(done_tol_m)
        self.global_tol_m = float(global_tol_m)
        self._ss = np.ascontiguousarray(traj.s, dtype=np.float64)
        self._xs = np.ascontiguousarray(traj.x, dtype=np.float64)
        self._ys = np.ascontiguousarray(traj.y, dtype=np.float64)
        self._psis = np.ascontiguousarray(traj.psi_path, dtype=np.float64)
        self._nrm = normals(self._psis)
        self._cols = traj.ref_columns()
        self._out = np.zeros(N_REF)
        self.s_end = float(self._ss[-1])
        self.s_prev: float | None = None
        self.done = False

    def reset(self, s_guess: float | None = None) -> None:
        """Forget the state; with s_guess the next update searches around it instead of globally."""
        self.s_prev = None if s_guess is None else float(s_guess)
        self.done = False

    def update(self, x: float, y: float, course_angle: float) -> MatchResult:
        o = self._out
        if self.s_prev is None:
            s, e, idx, psi_ref, dphi = match_global_interp(self._ss, self._xs, self._ys, self._psis, self._nrm,
                                                           self._cols, float(x), float(y), float(course_angle),
                                                           self.global_tol_m, o)
        else:  # the usual step: one call (the same operations)
            s, e, idx, psi_ref, dphi = match_interp(self._ss, self._xs, self._ys, self._nrm, self._cols, float(x),
                                                    float(y), float(course_angle), self.s_prev, self.window_m, o)
        self.s_prev = s
        if s >= self.s_end - self.done_tol_m:
            self.done = True
        r = o.tolist()
        # (positional, in the fields' order: s, e, dphi, kappa, beta_ref, r_ref, V_ref, psi_ref, idx,
        # segment_id, in_drift, progress_done, a_ref, dbeta_ref_ds, lap)
        return MatchResult(
            float(s), float(e), float(dphi), r[REF_KAPPA], r[REF_BETA], r[REF_R], r[REF_V], float(psi_ref), int(idx),
            int(r[REF_SEG]), r[REF_DRIFT] > 0.5, self.done, r[REF_A], r[REF_DBETA], int(r[REF_LAP]),
        )
