"""Nonlinear model inversion, tangent space and yaw-stability-preserving projection.

Single-track model with a saturated rear axle (paper eq. FrictionCircle): the rear
force has the constant magnitude mu_r*F_zr and the thrust angle gamma,
F_yr = mu_r F_zr sin(gamma), F_xr = mu_r F_zr cos(gamma). The inputs (delta, gamma)
map to the state derivatives

    r_dot   = (a F_yf(delta) cos(delta) - b mu_r F_zr sin(gamma)) / I_z
    phi_dot = (F_yf(delta) cos(delta - beta) + mu_r F_zr sin(gamma - beta)) / (m V)

with F_yf the MF5.2 front-axle lateral force at the current state (both front
wheels at their load-transfer loads, free rolling). The paper's NMI (eqs. NMI1-3)
eliminates gamma with the r_dot equation,

    F_yr(delta) = (a F_yf cos(delta) - I_z r_dot_des) / b           (NMI1)
    F_xr(delta) = sqrt(mu_r^2 F_zr^2 - F_yr^2)                      (NMI2)
    f(delta)    = F_yf cos(beta - delta) + F_yr cos(beta) - F_xr sin(beta) - m V phi_dot_des = 0   (NMI3)

and solves f(delta) = 0 for delta. Here f is scanned on a grid over the steering
range to bracket every root (the map is not monotone once the front tyre
saturates), the bracket nearest the previous command is refined by safeguarded
Newton–Raphson (a Newton step that leaves the bracket is replaced by bisection),
and "no solution" is reported explicitly.

Admissible set ("tangent space"): the image of the box |delta| <= lock,
gamma in [gamma_lo, gamma_hi] — gamma limited by the drivetrain force range and by
the wheel-speed constraint |omega_des(gamma) - omega| <= d_omega_max mapped through
the tyre slip mapping (controller/slip_mapping.py). Its boundary is the image of
the four box edges plus the fold where the map's Jacobian is singular (front tyre
saturating); `tangent_space_boundary` computes both, without assuming convexity.

A demand outside is projected by YSPP (Goh 2019; paper Fig. "Tangent Space"):
keep r_dot_des (sideslip / yaw stability first) and move phi_dot along that line to
the nearest achievable value; if the line r_dot = r_dot_des misses the space, take
the achievable r_dot closest to it and the achievable phi_dot closest to the
demand there.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from driftgate.vehicle.tire import N_FYC, fy_pure_at, fy_pure_coeffs, mf_fy_pure

# context array ------------------------------------------------------------------
N_A = 0
N_B = 1
N_IZ = 2
N_M = 3
N_LOCK = 4
N_MUFR = 5  # mu_r * F_zr [N]
N_V = 6
N_BETA = 7
N_R = 8
N_FZFL = 9
N_FZFR = 10
N_MUF = 11  # friction scale at the front tyres
N_GLO = 12  # admissible thrust-angle interval [rad]
N_GHI = 13
N_APEAK = 14  # front slip angle of peak lateral force [rad]: the steering domain's fold
N_FY0 = 15  # N_FY0 .. N_FY0+N_GRID-1: F_yf on the steering grid (scratch, filled by nmi_solve)

# solution array -----------------------------------------------------------------
O_DELTA = 0
O_GAMMA = 1
O_FYR = 2
O_FXR = 3
O_RDOT = 4  # achieved (projected) r_dot
O_PHIDOT = 5  # achieved (projected) phi_dot
O_STATUS = 6
O_FYF = 7
O_SIZE = 8

STATUS_INSIDE = 0  # demand achievable: exact inversion
STATUS_YSPP = 1  # phi_dot projected along r_dot = r_dot_des
STATUS_CLOSEST = 2  # r_dot_des unreachable: closest achievable r_dot, then phi_dot
STATUS_NO_SOLUTION = 3  # degenerate state (no rear force, no speed)
STATUS_COLLAPSED = 4  # the thrust-angle range collapsed to a point: closest r_dot at it (_fill_degenerate)

V_FLOOR = 0.5
N_GRID = 41  # steering grid over the admissible range (<= 1.7 deg); roots are refined by Newton
N_DEGEN = N_FY0 + N_GRID  # 1: a collapsed thrust-angle range solved at its point (_fill_degenerate)
N_EDGE = N_DEGEN + 1  # the edge steering of a collapsed range (N_DEGEN 0): theta + this x (edge - theta)
# scratch of nmi_solve_weighted: per thrust angle of its grid, b F sin(gamma) and F sin(gamma - beta)
N_WR0 = N_EDGE + 1
N_WP0 = N_WR0 + N_GRID
# scratch of nmi_solve: the front wheels' tyre coefficients at their loads (tire.fy_pure_coeffs), FL then FR
N_FC0 = N_WP0 + N_GRID
N_SIZE = N_FC0 + 2 * N_FYC


@njit(cache=True)
def steering_domain(ctx):
    """Admissible steering range: the lock, intersected with the front tyre's unsaturated
    branch |alpha_f| <= alpha_peak. Past the peak the front force falls again, the map
    (delta, gamma) -> (r_dot, phi_dot) folds over, and a second, physically useless
    preimage (steering into the drift with a saturated front) appears; the fold is the
    boundary of the tangent space there."""
    lock = ctx[N_LOCK]
    theta = delta_offset(ctx)
    lo = max(-lock, theta - ctx[N_APEAK])
    hi = min(lock, theta + ctx[N_APEAK])
    if lo > hi:  # the unsaturated branch lies beyond the lock: only the lock itself remains
        lo = hi = lock if theta > 0.0 else -lock
    return lo, hi


@njit(cache=True)
def delta_offset(ctx):
    """Steering angle of zero front slip: alpha_f = delta - delta_offset."""
    V = ctx[N_V]
    beta = ctx[N_BETA]
    vx = max(V * math.cos(beta), V_FLOOR)
    return math.atan2(V * math.sin(beta) + ctx[N_A] * ctx[N_R], vx)


@njit(cache=True)
def front_force(ctx, tp, delta):
    """Front-axle lateral force F_yf(delta) [N] (wheel frame, both wheels)."""
    alpha = delta - delta_offset(ctx)
    return mf_fy_pure(tp, ctx[N_FZFL], alpha, 0.0, ctx[N_MUF]) + mf_fy_pure(tp, ctx[N_FZFR], alpha, 0.0, ctx[N_MUF])


@njit(cache=True)
def _front_force_c(ctx, tp, delta, theta):
    """`front_force` from the front tyres' coefficients nmi_solve stored in ctx (bit for bit), with
    the context's zero-slip steering angle theta = delta_offset(ctx) given (a solve evaluates the
    force at many angles on one state: its atan2 once)."""
    alpha = delta - theta
    return fy_pure_at(tp, ctx, N_FC0, alpha) + fy_pure_at(tp, ctx, N_FC0 + N_FYC, alpha)


@njit(cache=True)
def ts_map(ctx, tp, delta, gamma):
    """(r_dot, phi_dot) produced by inputs (delta, gamma) at the context's state."""
    fyf = front_force(ctx, tp, delta)
    F = ctx[N_MUFR]
    beta = ctx[N_BETA]
    V = max(ctx[N_V], V_FLOOR)
    rdot = (ctx[N_A] * fyf * math.cos(delta) - ctx[N_B] * F * math.sin(gamma)) / ctx[N_IZ]
    phidot = (fyf * math.cos(delta - beta) + F * math.sin(gamma - beta)) / (ctx[N_M] * V)
    return rdot, phidot


@njit(cache=True)
def _gamma_for_rdot(ctx, fyf, delta, rdot):
    """Thrust angle that yields r_dot at steering delta (NMI1), or nan if |sin| > 1."""
    F = ctx[N_MUFR]
    s = (ctx[N_A] * fyf * math.cos(delta) - ctx[N_IZ] * rdot) / (ctx[N_B] * F)
    if s > 1.0:
        if s > 1.0 + 1e-12:
            return math.nan
        s = 1.0
    elif s < -1.0:
        if s < -1.0 - 1e-12:
            return math.nan
        s = -1.0
    return math.asin(s)


@njit(cache=True)
def _phidot_on_line(ctx, tp, delta, rdot, theta):
    """phi_dot along the line r_dot = const at steering delta (NMI3 / (m V)); nan if infeasible
    (theta = delta_offset(ctx); the front tyres' coefficients in ctx: within nmi_solve)."""
    return _phidot_given_fyf(ctx, _front_force_c(ctx, tp, delta, theta), delta, rdot)


@njit(cache=True)
def _phidot_given_fyf(ctx, fyf, delta, rdot):
    g = _gamma_for_rdot(ctx, fyf, delta, rdot)
    if math.isnan(g) or g < ctx[N_GLO] - 1e-12 or g > ctx[N_GHI] + 1e-12:
        return math.nan, g, fyf
    beta = ctx[N_BETA]
    V = max(ctx[N_V], V_FLOOR)
    F = ctx[N_MUFR]
    return (fyf * math.cos(delta - beta) + F * math.sin(g - beta)) / (ctx[N_M] * V), g, fyf


@njit(cache=True)
def _write_solution(out, F, delta, g, rdot, phidot, status, fyf):
    """The solution vector (O_*) at steering delta and thrust angle g (rear force F)."""
    out[O_DELTA] = delta
    out[O_GAMMA] = g
    out[O_FYR] = F * math.sin(g)
    out[O_FXR] = F * math.cos(g)
    out[O_RDOT] = rdot
    out[O_PHIDOT] = phidot
    out[O_STATUS] = status
    out[O_FYF] = fyf


@njit(cache=True)
def _fill_solution(ctx, tp, delta, rdot, out, status, theta):
    phid, g, fyf = _phidot_on_line(ctx, tp, delta, rdot, theta)
    _write_solution(out, ctx[N_MUFR], delta, g, rdot, phid, status, fyf)


@njit(cache=True)
def _refine_root(ctx, tp, rdot, phidot, lo, hi, flo, x0, theta):
    """Safeguarded Newton on f(delta) = phi_dot(delta) - phidot inside [lo, hi]
    (f(lo) = flo and f(hi) have opposite signs)."""
    x = min(max(x0, lo), hi)
    for _ in range(40):
        fx, _, _ = _phidot_on_line(ctx, tp, x, rdot, theta)
        if math.isnan(fx):
            x = 0.5 * (lo + hi)
            continue
        fx -= phidot
        if abs(fx) < 1e-10:
            return x
        # keep the bracket
        if (fx > 0.0) == (flo > 0.0):
            lo = x
            flo = fx
        else:
            hi = x
        h = 1e-6
        fp, _, _ = _phidot_on_line(ctx, tp, x + h, rdot, theta)
        fm, _, _ = _phidot_on_line(ctx, tp, x - h, rdot, theta)
        xn = math.nan
        if not (math.isnan(fp) or math.isnan(fm)) and fp != fm:
            xn = x - fx * 2.0 * h / (fp - fm)
        if math.isnan(xn) or xn <= lo or xn >= hi:
            xn = 0.5 * (lo + hi)
        if abs(xn - x) < 1e-12:
            return xn
        x = xn
        if hi - lo < 1e-12:
            return x
    return x


@njit(cache=True)
def _fill_degenerate(ctx, tp, rdot_des, phidot_des, d_lo, step, out):
    """The solution at the grid steering closest to r_dot_des (then phi_dot_des) with the thrust
    angle fixed at the admissible range's middle (the front forces on the grid in ctx)."""
    g = 0.5 * (ctx[N_GLO] + ctx[N_GHI])
    F = ctx[N_MUFR]
    beta = ctx[N_BETA]
    V = max(ctx[N_V], V_FLOOR)
    best = 1e300
    kb = 0
    rb = 0.0
    pb = 0.0
    for k in range(N_GRID):
        d = d_lo + k * step
        fyf = ctx[N_FY0 + k]
        rd = (ctx[N_A] * fyf * math.cos(d) - ctx[N_B] * F * math.sin(g)) / ctx[N_IZ]
        pd = (fyf * math.cos(d - beta) + F * math.sin(g - beta)) / (ctx[N_M] * V)
        J = abs(rd - rdot_des) + 1e-6 * abs(pd - phidot_des)
        if J < best:
            best = J
            kb = k
            rb = rd
            pb = pd
    _write_solution(out, F, d_lo + kb * step, g, rb, pb, STATUS_COLLAPSED, ctx[N_FY0 + kb])
    return STATUS_COLLAPSED


@njit(cache=True)
def nmi_solve(ctx, tp, rdot_des, phidot_des, delta_prev, out, grid_ready=False):
    """Invert the model for (r_dot_des, phi_dot_des) with YSPP projection.

    Writes the solution (O_*) into out and returns its status (STATUS_*). grid_ready: the front
    forces on the steering grid in ctx are this state's already (a second solve at the same state,
    nmi_solve_weighted): they are not evaluated again.
    """
    lock = ctx[N_LOCK]
    if ctx[N_MUFR] <= 1.0 or ctx[N_V] < V_FLOOR or ctx[N_GHI] < ctx[N_GLO]:
        out[:] = 0.0
        out[O_DELTA] = min(max(delta_prev, -lock), lock)
        out[O_STATUS] = STATUS_NO_SOLUTION
        return STATUS_NO_SOLUTION
    n = N_GRID
    if not grid_ready:  # the front tyres' load-dependent coefficients, once per state
        fy_pure_coeffs(tp, ctx[N_FZFL], 0.0, ctx[N_MUF], ctx, N_FC0)
        fy_pure_coeffs(tp, ctx[N_FZFR], 0.0, ctx[N_MUF], ctx, N_FC0 + N_FYC)
    d_lo, d_hi = steering_domain(ctx)
    theta = delta_offset(ctx)  # the state's zero front slip steering angle (front_force's)
    step = (d_hi - d_lo) / (n - 1)
    # reachable r_dot over the box, to detect a line r_dot = r_dot_des that misses the space
    F = ctx[N_MUFR]
    s_lo = math.sin(ctx[N_GLO])
    s_hi = math.sin(ctx[N_GHI])
    r_max = -1e300
    r_min = 1e300
    for k in range(n):
        d = d_lo + k * step
        if grid_ready:
            fyf = ctx[N_FY0 + k]
        else:
            fyf = _front_force_c(ctx, tp, d, theta)
            ctx[N_FY0 + k] = fyf
        af = ctx[N_A] * fyf * math.cos(d)
        r_max = max(r_max, (af - ctx[N_B] * F * s_lo) / ctx[N_IZ])
        r_min = min(r_min, (af - ctx[N_B] * F * s_hi) / ctx[N_IZ])
    status = STATUS_INSIDE
    rdot = rdot_des
    if rdot > r_max:
        rdot = r_max
        status = STATUS_CLOSEST
    elif rdot < r_min:
        rdot = r_min
        status = STATUS_CLOSEST
    # scan phi_dot along the line r_dot = rdot; bracket roots of phi_dot - phidot_des
    best_root = math.nan
    best_dist = 1e300
    prev_d = math.nan
    prev_f = math.nan
    ph_min = 1e300
    ph_max = -1e300
    d_at_min = 0.0
    d_at_max = 0.0
    for k in range(n):
        d = d_lo + k * step
        ph, _, _ = _phidot_given_fyf(ctx, ctx[N_FY0 + k], d, rdot)
        if math.isnan(ph):
            prev_d = math.nan
            continue
        if ph < ph_min:
            ph_min = ph
            d_at_min = d
        if ph > ph_max:
            ph_max = ph
            d_at_max = d
        f = ph - phidot_des
        if f == 0.0:
            dist = abs(d - delta_prev)
            if dist < best_dist:
                best_dist = dist
                best_root = d
        elif not math.isnan(prev_d) and (f > 0.0) != (prev_f > 0.0):
            mid = 0.5 * (prev_d + d)
            dist = abs(mid - delta_prev)
            if dist < best_dist:
                best_dist = dist
                best_root = _refine_root(ctx, tp, rdot, phidot_des, prev_d, d, prev_f, mid, theta)
        prev_d = d
        prev_f = f
    if ph_min > ph_max:
        # numerically empty line: the thrust-angle range has (nearly) collapsed to a point (the
        # drivetrain, Delta-omega and kappa_min limits disjoint), so the line r_dot = r_dot_des meets
        # the box in no grid point. Keep the thrust angle at the range's middle and take the steering
        # whose r_dot is closest to the demand (YSPP's priority), then the closest phi_dot there
        if ctx[N_DEGEN] != 0.0:
            return _fill_degenerate(ctx, tp, rdot_des, phidot_des, d_lo, step, out)
        d = d_lo if abs(d_lo - delta_prev) < abs(d_hi - delta_prev) else d_hi
        d = theta + ctx[N_EDGE] * (d - theta)
        _fill_solution(ctx, tp, d, rdot, out, STATUS_NO_SOLUTION, theta)
        out[O_PHIDOT] = phidot_des
        return STATUS_NO_SOLUTION
    if not math.isnan(best_root):
        _fill_solution(ctx, tp, best_root, rdot, out, status, theta)
        return status
    # YSPP: the demand lies off the achievable phi_dot range on this line
    d = d_at_max if phidot_des > ph_max else d_at_min
    if status == STATUS_INSIDE:
        status = STATUS_YSPP
    _fill_solution(ctx, tp, d, rdot, out, status, theta)
    return status


@njit(cache=True)
def tangent_space_boundary(ctx, tp, n_edge, edges_out, fold_out):
    """Image of the admissible box's boundary and of its fold.

    edges_out: (4*n_edge, 2) closed polyline (r_dot, phi_dot): gamma = gamma_lo for
    delta -lock..lock, delta = lock for gamma lo..hi, gamma = gamma_hi for delta
    lock..-lock, delta = -lock for gamma hi..lo.
    fold_out: (n_edge, 2) points of the fold curve det J = 0 inside the box, nan
    where the fold leaves the box. Returns the number of fold points.
    """
    d_lo, d_hi = steering_domain(ctx)
    glo = ctx[N_GLO]
    ghi = ctx[N_GHI]
    m = n_edge
    for k in range(m):
        u = k / (m - 1)
        d = d_lo + (d_hi - d_lo) * u
        g = glo + (ghi - glo) * u
        r0, p0 = ts_map(ctx, tp, d, glo)
        edges_out[k, 0] = r0
        edges_out[k, 1] = p0
        r1, p1 = ts_map(ctx, tp, d_hi, g)
        edges_out[m + k, 0] = r1
        edges_out[m + k, 1] = p1
        r2, p2 = ts_map(ctx, tp, d_hi + d_lo - d, ghi)
        edges_out[2 * m + k, 0] = r2
        edges_out[2 * m + k, 1] = p2
        r3, p3 = ts_map(ctx, tp, d_lo, ghi - (ghi - glo) * u)
        edges_out[3 * m + k, 0] = r3
        edges_out[3 * m + k, 1] = p3
    # fold: det J(delta, gamma) = 0  <=>  A cos(gamma - beta) + B cos(gamma) = 0 with
    # A = dr/ddelta / (m V), B = (b / I_z) dphi/ddelta
    beta = ctx[N_BETA]
    V = max(ctx[N_V], V_FLOOR)
    nf = 0
    h = 1e-6
    lock = ctx[N_LOCK]
    for k in range(m):
        d = -lock + 2.0 * lock * k / (m - 1)
        f0 = front_force(ctx, tp, d)
        fd = (front_force(ctx, tp, d + h) - front_force(ctx, tp, d - h)) / (2.0 * h)
        dr_dd = ctx[N_A] * (fd * math.cos(d) - f0 * math.sin(d)) / ctx[N_IZ]
        dp_dd = (fd * math.cos(d - beta) - f0 * math.sin(d - beta)) / (ctx[N_M] * V)
        A = dr_dd / (ctx[N_M] * V)
        B = ctx[N_B] / ctx[N_IZ] * dp_dd
        den = A * math.sin(beta)
        num = -(A * math.cos(beta) + B)
        g = math.atan2(num, den) if den >= 0.0 else math.atan2(-num, -den)
        # tan is pi-periodic: bring into (-pi/2, pi/2]
        if g > 0.5 * math.pi:
            g -= math.pi
        elif g <= -0.5 * math.pi:
            g += math.pi
        if glo <= g <= ghi:
            rr, pp = ts_map(ctx, tp, d, g)
            fold_out[k, 0] = rr
            fold_out[k, 1] = pp
            nf += 1
        else:
            fold_out[k, 0] = math.nan
            fold_out[k, 1] = math.nan
    return nf


def make_context(tp: np.ndarray | None = None, fz_front_wheel: float = 5400.0) -> np.ndarray:
    """A zeroed context; with the tyre, N_APEAK is set to its peak slip angle at the given load."""
    ctx = np.zeros(N_SIZE)
    ctx[N_APEAK] = 0.5 * math.pi
    ctx[N_EDGE] = 1.0
    if tp is not None:
        ctx[N_APEAK] = peak_slip_angle(tp, fz_front_wheel)
    return ctx


def peak_slip_angle(tp: np.ndarray, fz: float) -> float:
    """Slip angle of the pure lateral force peak at load fz (golden-section search)."""
    lo, hi = 0.01, 1.2
    g = (math.sqrt(5.0) - 1.0) / 2.0
    a, b = hi - g * (hi - lo), lo + g * (hi - lo)
    fa, fb = mf_fy_pure(tp, fz, a, 0.0, 1.0), mf_fy_pure(tp, fz, b, 0.0, 1.0)
    for _ in range(80):
        if fa > fb:
            hi, b, fb = b, a, fa
            a = hi - g * (hi - lo)
            fa = mf_fy_pure(tp, fz, a, 0.0, 1.0)
        else:
            lo, a, fa = a, b, fb
            b = lo + g * (hi - lo)
            fb = mf_fy_pure(tp, fz, b, 0.0, 1.0)
    return 0.5 * (lo + hi)


@njit(cache=True)
def _jr(ctx, af, iz, rdot_des, jg):
    """nmi_solve_weighted's r_dot term of the objective at grid thrust angle jg (its expression)."""
    rd = (af - ctx[N_WR0 + jg]) / iz
    return (rd - rdot_des) ** 2


@njit(cache=True)
def _improving_range(ctx, af, iz, rdot_des, j_best, n):
    """The grid thrust angles [j_lo, j_hi) of one steering row whose r_dot term alone is below
    j_best: where nmi_solve_weighted's search can improve (every other point it skips). With the
    terms b F sin(gamma) non-decreasing over the grid (the caller checks it) and iz > 0, r_dot is
    non-increasing in jg (IEEE subtraction and division by a positive number are monotone), so the
    term is non-increasing up to the first jg with r_dot <= r_dot_des and non-decreasing from there:
    the set is one interval, found by bisection. The caller scans it in order with the full loop's
    test, so the search's result is the full loop's, to the last bit."""
    # the first jg whose r_dot is at or below the demand (n if none)
    a = 0
    b = n
    while a < b:
        m = (a + b) // 2
        if (af - ctx[N_WR0 + m]) / iz - rdot_des <= 0.0:
            b = m
        else:
            a = m + 1
    j0 = a
    # left of j0 the term is non-increasing: the first jg in [0, j0) below j_best
    a = 0
    b = j0
    while a < b:
        m = (a + b) // 2
        if _jr(ctx, af, iz, rdot_des, m) < j_best:
            b = m
        else:
            a = m + 1
    j_lo = a
    # from j0 on it is non-decreasing: the first jg in [j0, n) at or above j_best
    a = j0
    b = n
    while a < b:
        m = (a + b) // 2
        if _jr(ctx, af, iz, rdot_des, m) >= j_best:
            b = m
        else:
            a = m + 1
    return j_lo, a


@njit(cache=True)
def nmi_solve_weighted(ctx, tp, rdot_des, phidot_des, delta_prev, out, w_phi):
    """`nmi_solve`, with a demand outside the tangent space projected to the achievable point
    minimising (r_dot - r_dot_des)^2 + (w_phi (phi_dot - phi_dot_des))^2 instead of YSPP's
    (w_phi -> 0 is YSPP: r_dot_des kept). The minimum is searched on the admissible box's grid
    (the solve's N_GRID steering angles x N_GRID thrust angles, the YSPP solution a candidate too);
    the grid point found is the solution (status STATUS_YSPP): the model's exact preimage of the
    image point, which a second solve for it found again to its Newton tolerance (1e-10 in phi_dot)
    for ~5 us more. The thrust angle's terms are computed once per grid thrust angle (ctx scratch),
    and per steering row only the thrust angles whose r_dot term alone is below the best found so
    far are visited (`_improving_range`): the same numbers and the same point as evaluating the
    objective at every grid point."""
    status = nmi_solve(ctx, tp, rdot_des, phidot_des, delta_prev, out)
    if status == STATUS_INSIDE or status == STATUS_NO_SOLUTION or w_phi <= 0.0:
        return status
    j_best = (out[O_RDOT] - rdot_des) ** 2 + (w_phi * (out[O_PHIDOT] - phidot_des)) ** 2
    d_lo, d_hi = steering_domain(ctx)
    n = N_GRID
    step = (d_hi - d_lo) / (n - 1)
    glo = ctx[N_GLO]
    ghi = ctx[N_GHI]
    F = ctx[N_MUFR]
    beta = ctx[N_BETA]
    V = max(ctx[N_V], V_FLOOR)
    bF = ctx[N_B] * F
    iz = ctx[N_IZ]
    mV = ctx[N_M] * V
    monotone = iz > 0.0
    for jg in range(n):
        g = glo + (ghi - glo) * jg / (n - 1)
        ctx[N_WR0 + jg] = bF * math.sin(g)
        ctx[N_WP0 + jg] = F * math.sin(g - beta)
        if jg > 0 and not ctx[N_WR0 + jg - 1] <= ctx[N_WR0 + jg]:
            monotone = False
    r_b = math.nan
    p_b = math.nan
    k_b = 0
    j_b = 0
    for k in range(n):
        d = d_lo + k * step
        fyf = ctx[N_FY0 + k]
        af = ctx[N_A] * fyf * math.cos(d)
        pf = fyf * math.cos(d - beta)
        j_lo = 0
        j_hi = n
        if monotone and math.isfinite(af):
            j_lo, j_hi = _improving_range(ctx, af, iz, rdot_des, j_best, n)
        for jg in range(j_lo, j_hi):
            rd = (af - ctx[N_WR0 + jg]) / iz
            jr = (rd - rdot_des) ** 2
            if jr >= j_best:  # J = jr + a square >= jr: it cannot improve (the same result, skipped)
                continue
            pd = (pf + ctx[N_WP0 + jg]) / mV
            J = jr + (w_phi * (pd - phidot_des)) ** 2
            if J < j_best:
                j_best = J
                r_b = rd
                p_b = pd
                k_b = k
                j_b = jg
    if math.isnan(r_b):
        return status
    # the grid point found is the model's exact preimage of its image (r_b, p_b): its solution
    st = STATUS_COLLAPSED if status == STATUS_COLLAPSED else STATUS_YSPP
    _write_solution(out, F, d_lo + k_b * step, glo + (ghi - glo) * j_b / (n - 1), r_b, p_b, st, ctx[N_FY0 + k_b])
    return st
