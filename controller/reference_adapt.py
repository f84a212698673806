"""Friction-adaptive reference (driftgate's extension, issue 9): the reference speed re-planned
from the controller's own friction estimate.

The mission plans V_ref on the drift equilibrium at the controller's prior friction
`controller.mu_model` (mission/build.py). On another surface the equilibrium moves: at the same
radius and sideslip the rear axle holds less lateral force, so the car drifts slower. The
mission also tabulates the equilibrium speed V_eq(mu) of the track's drift circle (radius R,
sideslip beta_ref) over a grid of surface frictions (`Mission.mu_speed`, the two-track drift
equilibrium of vehicle/equilibrium.py, solved once at build time: ~10 ms per point, never in the
control loop). Here the reference is scaled by the ratio of the equilibrium speeds

    k(mu_plan) = V_eq(mu_plan) / V_eq(mu_prior)       (linear interpolation in the table)

    V_ref' = k V_ref,  r_ref' = k r_ref,  a_ref' = k^2 a_ref   (r_ref = kappa V - dbeta/ds V,
                                                              a_ref = V dV/ds, both scale)

in the drift; outside it (launch, return, stop) k is capped at 1 (the grip segments were
planned for the prior and never speed up) and the grip speed limit's friction scales by
min(1, mu_plan / mu_prior). The equilibrium is nearly V_eq ~ sqrt(mu) (the lateral force
m V^2 / R is proportional to the friction): k(0.75) ~ 0.87.

mu_plan follows the estimate slowly and rate limited, so a damp patch of a few metres hardly
moves it while a lasting change of the surface does:

    mu_f    <- mu_f + dt / (dt + T) (mu_hat - mu_f)        only while the estimator measures
                                                          (the rear axle sliding)
    mu_t    = mu_prior + dz(mu_f - mu_prior, band)         dz(e, b) = e - b sign(e) for |e| > b,
                                                          else 0 (a soft deadband around the prior)
    mu_plan <- mu_plan + clip(mu_t - mu_plan, -rate_down dt, rate_up dt)

with a faster way down than up (a wrong high plan risks a spin, a wrong low one a slow drift);
the plan stays where it started until the estimator has measured (the rear axle sliding), and on
an unknown surface the first `learn_s` of measurement (the entry) may raise it at
`rate_up_learn_per_s`.
On a known surface mu_plan starts at the prior (k = 1: the mission's own reference); on an
unknown surface (`controller.surface = "unknown"`) at the conservative `controller.mu_launch`,
so the launch and the entry are planned for that friction and the plan rises as the estimator
learns the surface during the entry.

Everything here is a few float operations per step (no solver, no allocation beyond Python
floats).
"""

from __future__ import annotations

import math

import msgspec


class ReferenceAdaptGains(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    enabled: bool = True
    time_constant_s: float = 0.8  # low-pass of the estimate before it moves the plan
    rate_down_per_s: float = 0.15  # [mu/s] the plan's fastest fall
    rate_up_per_s: float = 0.06  # [mu/s] and rise
    # an unknown surface: the first learn_s of measurement (the entry) may raise the plan faster
    learn_s: float = 2.0
    rate_up_learn_per_s: float = 0.3
    # an unknown surface: the friction estimate (the NMI's rear force) starts this fraction of the
    # way from the prior to mu_launch. 1 (at mu_launch): no spin-out in 40 Monte Carlo runs over
    # mu 0.7-1.05, worst beta 0.74 rad; 0.5: the low-mu entries reached beta 0.98 rad and 8.8 m
    start_estimate: float = 1.0
    # the prior is kept while the filtered estimate stays within this band of it (the estimator's
    # accuracy on the default plant: -0.04 on dry asphalt, damp patches of -0.08): a soft
    # deadband, the plan follows the estimate beyond it, offset by the band
    prior_band: float = 0.06
    # the planned friction also replaces the prior in the models of the whole car the controller
    # runs on the same surface: the NMI's front tyre and the predictor (the rear force has the fast
    # estimate already)
    models: bool = True
    models_predictor: bool = True
    models_band: float = 0.08  # a further soft deadband on mu_plan before the models take it


def interp_table(x: float, xs, ys) -> float:
    """Piecewise-linear y(x) through the increasing knots xs, held constant outside."""
    n = len(xs)
    if x <= xs[0]:
        return float(ys[0])
    if x >= xs[n - 1]:
        return float(ys[n - 1])
    lo, hi = 0, n - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if xs[mid] <= x:
            lo = mid
        else:
            hi = mid
    t = (x - xs[lo]) / (xs[hi] - xs[lo])
    return float(ys[lo] + t * (ys[hi] - ys[lo]))


def _deadzone(e: float, band: float) -> float:
    """dz(e, b) = e - b sign(e) for |e| > b, else 0."""
    return e - band if e > band else (e + band if e < -band else 0.0)


class ReferenceAdapter:
    """mu_plan from the friction estimate and the speed scale k(mu_plan) of the reference.

    mu_grid, v_grid: the drift equilibrium speed over surface friction (increasing mu); None or
    fewer than two points: no table, k = sqrt(mu_plan / mu_prior) (the equilibrium's scaling law).
    """

    def __init__(self, mu_prior: float, mu_start: float | None = None, mu_grid=None, v_grid=None,
                 gains: ReferenceAdaptGains | None = None, dt: float = 0.01):
        self.g = gains or ReferenceAdaptGains()
        self.mu_prior = float(mu_prior)
        self.mu_start = float(mu_prior if mu_start is None else mu_start)
        self.dt = float(dt)
        ok = mu_grid is not None and v_grid is not None and len(mu_grid) >= 2 and len(mu_grid) == len(v_grid)
        self.mu_grid = tuple(float(v) for v in mu_grid) if ok else ()
        self.v_grid = tuple(float(v) for v in v_grid) if ok else ()
        self.v_prior = self.v_eq(self.mu_prior)
        self._scale_at = math.nan  # `scale`'s last argument and value
        self._scale = 1.0
        self.reset()

    def reset(self) -> None:
        self.mu_center = self.mu_prior  # the deadbands' centre: the prior, or a probe's measurement
        self.mu_f = self.mu_start
        self.mu_plan = self.mu_start if self.g.enabled else self.mu_prior
        self.k = self.scale(self.mu_plan)
        self.measured_s = 0.0  # time the estimator has measured since the reset
        self.probed = False  # the launch's friction probe measured the surface (set_surface)

    def set_surface(self, mu: float) -> None:
        """The launch's friction probe (friction_probe.py) measured the surface: plan on it from
        now, with the deadbands centred on it (it replaces the prior as the surface's best guess)."""
        if not self.g.enabled:
            return
        self.mu_center = self.mu_f = self.mu_plan = float(mu)
        self.k = self.scale(self.mu_plan)
        self.probed = True

    def v_eq(self, mu: float) -> float:
        """The drift equilibrium speed at surface friction mu (the table; sqrt law without one)."""
        if self.mu_grid:
            return interp_table(mu, self.mu_grid, self.v_grid)
        return max(mu, 1e-6) ** 0.5

    def scale(self, mu: float) -> float:
        """k(mu) = V_eq(mu) / V_eq(mu_prior) (the last one kept: the plan stands still most periods)."""
        if mu == self._scale_at:
            return self._scale
        k = self.v_eq(mu) / self.v_prior if self.v_prior > 0.0 else 1.0
        self._scale_at, self._scale = mu, k
        return k

    def update(self, mu_hat: float, measuring: bool) -> float:
        """One control period: the estimate mu_hat (surface friction, the plant's units), whether
        the estimator measured this period. Returns k."""
        g = self.g
        if not g.enabled:
            return self.k
        dt = self.dt
        if measuring:
            self.mu_f += dt / (dt + g.time_constant_s) * (mu_hat - self.mu_f)
            self.measured_s += dt
        if self.measured_s <= 0.0:
            return self.k  # nothing learnt yet: the plan stays where it started
        target = self.mu_center + _deadzone(self.mu_f - self.mu_center, g.prior_band)
        d = target - self.mu_plan
        learning = self.mu_start != self.mu_prior and self.measured_s <= g.learn_s and not self.probed
        lo = -g.rate_down_per_s * dt
        hi = (g.rate_up_learn_per_s if learning else g.rate_up_per_s) * dt
        self.mu_plan += hi if d > hi else (lo if d < lo else d)
        self.k = self.scale(self.mu_plan)
        return self.k

    @property
    def mu_models(self) -> float:
        """The friction of the front tyre and predictor models: mu_plan (or the prior)."""
        if not (self.g.enabled and self.g.models) or (self.measured_s <= 0.0 and not self.probed):
            return self.mu_prior
        return self.mu_center + _deadzone(self.mu_plan - self.mu_center, self.g.models_band)

    @property
    def mu_predictor(self) -> float:
        return self.mu_models if self.g.models_predictor else self.mu_prior

    @property
    def k_grip(self) -> float:
        """The speed scale outside the drift (never above the mission's plan)."""
        return min(self.k, 1.0)

    @property
    def grip_scale(self) -> float:
        """The grip speed limit's friction scale min(1, mu_plan / mu_prior)."""
        return min(1.0, self.mu_plan / self.mu_prior) if self.mu_prior > 0.0 else 1.0


class ScaledReference:
    """A reference (MatchResult, frozen) seen with V_ref, r_ref and a_ref scaled by k."""

    __slots__ = ("_ref", "V_ref", "r_ref", "a_ref")

    def __init__(self, ref, k: float):
        self._ref = ref
        self.V_ref = k * ref.V_ref
        self.r_ref = k * ref.r_ref
        self.a_ref = k * k * ref.a_ref

    def __getattr__(self, name: str):
        return getattr(self._ref, name)
