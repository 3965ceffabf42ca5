"""Bayesian fit of the variance-versus-q and cost-versus-q model of Russian roulette.

On a scene without a closed form (the Cornell box) the variance V(q) and the cost
C(q) of the path estimator under roulette with constant termination probability q
after N0 deterministic bounces are measured on a grid of q.  This module fits a
low-dimensional *effective* model to those points with emcee and reports the
posterior of the optimal q,

    q* = argmax_q  1 / (V(q) C(q)),

computed for every posterior sample of the parameters theta, as a median with 68% and
95% equal-tailed credible intervals.

Model (host, numpy float64, vectorised over walkers x q).  The walk is the one of the
sphere scenes of :mod:`mcrender.scenes.analytic` (DESIGN.md §5) with *effective*
per-vertex moments, so that at the sphere's own values it is exactly
:func:`mcrender.scenes.analytic.estimator_moments`:

* ``rho``      E[m], m = f_r cos / pdf the throughput factor of one bounce;
* ``kappa``    E[m²] / E[m]² (1: cosine sampling of a constant albedo, 4/3 uniform);
* ``emission`` mu, the mean contribution scored at a vertex k >= 1: the emission met
  (a L_e on the cap sphere) without NEE, the NEE estimate (rho a L_e) with NEE;
* ``fraction`` f in (0, 1], the "emitter fraction": the contribution is
  (mu / f) x Bernoulli(f) in its first two moments, E[c²] = mu² / f (f = a without NEE
  on the cap sphere, f = 1 for the constant NEE estimate of the spheres);
* ``first``, ``first_fraction`` (collision scoring with NEE only): mean and emitter
  fraction of the NEE contribution of vertex 0 (the direct lighting of the point a
  pixel sees, which on a real scene differs from deeper vertices); ``None`` = the
  same as deeper vertices (the spheres);
* ``hit``      h, probability that an extension ray from a vertex k >= 1 hits the scene
  (cost only: rays escape through the open front of the Cornell box; 1 on a sphere);
  ``first_hit`` h1 the same for the ray leaving vertex 0 (``None``: = h) and
  ``hit_memory`` r in [0, 0.8]: the ray leaving vertex i hits with
  h_i = h + (h1 - h) r^i (walks that survive drift away from the opening, so the
  hit probability relaxes from h1 to h; r = 0: h for every i >= 1);
* ``emitted0`` L_0, the emission seen directly by the query ray (known, fixed).

With D_k = 1[survive]/p_k (E[D] = 1, E[D²] = 1/p_k; p_k = 1 for k < N0 and
s = 1 - q after), the backward recursion is that of ``estimator_moments``, e.g. for
collision scoring with NEE U_k = D_k (c_k + m_k U_{k+1}):

    E[U_k] = mu + rho E[U_{k+1}],
    E[U_k²] = (mu²/f + 2 mu rho E[U_{k+1}] + kappa rho² E[U_{k+1}²]) / p_k,

whose stationary tail (k >= max(N0, 1)) has the closed form
M2 = (mu²/f + 2 mu rho M1) / (s - kappa rho²): the variance is finite iff
s > kappa rho² (DESIGN.md §3, §5).  c_k and m_k are taken independent and the moments
the same at every vertex k >= 1 (exact on the spheres, an approximation elsewhere;
the goodness-of-fit p-value says whether the measured points contradict it).

Cost: rays per sample C(q) = 1 + r E[S], r = 2 with NEE (a shadow ray per surviving
vertex) and 1 without, S the number of vertices at which the walk continues:

    E[S] = sum_{j >= 0} P(continue at vertex j)
         = sum_{j >= 0} prod_{i <= j} p_i prod_{i < j} h_i

(the query ray hits: vertex 0 is always reached), summed explicitly over the
transient of h_i and in closed form over its geometric tail (N0 + s/q at
h = h1 = 1, as in ``estimator_moments``).  Escapes also end walks in the variance
recursion; there they are part of the effective rho and kappa (E[m] and E[m²] count
m = 0 for an escape).

Likelihood of the measured points (independent Gaussians):

* variance: log-normal error on log s², the delta method
  sd(log s²) = se(s²) / s², with se(s²) from the measured 4th moment
  (:func:`mcrender.stats.moments.variance_stderr`: Var(s²) ~ (m4 - s⁴)/n).  The log
  scale is used because V(q) spans decades and s² is right-skewed.
* points whose variance is flagged unreliable (the tail diagnostics of
  :func:`mcrender.stats.tests.diagnose`, or a closed form saying "infinite") are
  treated as *lower bounds*: a heavy-tailed sample variance underestimates the
  variance (typically by far), so they contribute log P(log V >= log s²) =
  log Phi((log V_model - log s²) / sd), which is 0 where the model variance is
  infinite.  They are left out of the goodness-of-fit chi².
* cost: Gaussian on the measured mean rays per sample with its standard error.
* mean: one Gaussian term on the mean of the most precise point (the mean does not
  depend on q; the points share random numbers, so only one is used).

The points must be independent: by default the configurations of a sweep share their
random numbers (the harness addresses samples by (seed, query, sample)), which
correlates their errors positively and would make the intervals too narrow, so with
``[plot] fit = true`` the runner gives every configuration its own seed (seed + its
index), and the coverage test (tests/statistical/test_fit_coverage.py) does likewise.

On an open scene the cost model is an approximation (escapes are not geometric at the
first bounces), good to about 1% on the Cornell box pixel of
configs/cornell-variance-fit.toml but far more precise than that in its measured
standard errors; ``cost_tolerance`` adds that relative model error in quadrature.
q* is searched only inside the measured range of q (no extrapolation); the summary
says which fraction of the posterior sits at an edge of the sweep.

Priors: uniform on bounded internal coordinates (documented in :data:`PRIORS`):
rho ~ U(0, 0.999), kappa ~ U(1, 4), fraction, first_fraction ~ U(0.001, 1),
hit, first_hit ~ U(0.01, 1), hit_memory ~ U(0, 0.8); log emission, log first
~ U(log(1e-4 M), log(10 M)), M = the measured mean (scale-free: the prior spans 5
decades around the data's scale).

Sampler: ``emcee.EnsembleSampler`` (vectorised log-probability, an even number of
walkers >= 2 dim, differential-evolution moves, which cope with the correlated
posteriors of such models better than the stretch move alone), started in a small
ball around the maximum a posteriori point, burn-in (at least 5 tau) discarded, run
until the chain is at least ``tol`` integrated autocorrelation times long (emcee's
``get_autocorr_time``; the run doubles up to ``max_steps``), else
:class:`ChainTooShort` is raised: no interval is reported from a chain too short to
estimate its own autocorrelation.  Thinning by tau / 2.

References:
    J. Arvo, D. Kirk, "Particle transport and image synthesis", SIGGRAPH 1990.
    D. Foreman-Mackey et al., "emcee: The MCMC Hammer", PASP 125, 2013.
    J. Goodman, J. Weare, "Ensemble samplers with affine invariance", CAMCoS 5, 2010.
    C. ter Braak, J. Vrugt, "Differential Evolution Markov Chain with snooker updater
    and fewer chains", Statistics and Computing 18, 2008.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import numpy as np

from mcrender.types import LUMINANCE

__all__ = [
    "PARAMETERS",
    "PRIORS",
    "ChainTooShort",
    "FitError",
    "FitResult",
    "MeasuredPoints",
    "RouletteModel",
    "fit_variance_vs_q",
    "log_likelihood",
    "log_posterior",
    "model_moments",
    "points_from_rows",
    "q_star",
    "sphere_model",
]

#: Every parameter of the model, in the order of a theta vector.
PARAMETERS = (
    "rho", "emission", "fraction", "kappa", "first", "first_fraction", "hit",
    "first_hit",
    "hit_memory",
)  # fmt: skip

#: Prior of each parameter: (internal coordinate, low, high), uniform in the internal
#: coordinate; "log" bounds are multiples of the measured mean M.
PRIORS = {
    "rho": ("linear", 0.0, 0.999),
    "emission": ("log", 1e-4, 10.0),
    "fraction": ("linear", 1e-3, 1.0),
    "kappa": ("linear", 1.0, 4.0),
    "first": ("log", 1e-4, 10.0),
    "first_fraction": ("linear", 1e-3, 1.0),
    "hit": ("linear", 1e-2, 1.0),
    "first_hit": ("linear", 1e-2, 1.0),
    "hit_memory": ("linear", 0.0, 0.8),
}

#: Depths over which the hit probability's transient is summed explicitly.
HIT_TRANSIENT = 64

#: q grid on which q* is searched (fine near both ends, step 1e-3 in the middle).
Q_GRID = np.unique(np.concatenate([
    np.geomspace(1e-4, 1e-2, 40), np.linspace(0.01, 0.99, 981),
    1.0 - np.geomspace(1e-4, 1e-2, 40),
]))  # fmt: skip


class FitError(ValueError):
    """The measured points or the model settings cannot be fitted (names why)."""


class ChainTooShort(FitError):
    """The chain is too short for its integrated autocorrelation time (emcee)."""


@dataclass(frozen=True)
class RouletteModel:
    """Structure of the estimator (fixed) and the values of the fixed parameters.

    Attributes:
        nee: next-event estimation (one shadow ray per surviving vertex).
        scoring: "collision" or "terminal".
        start_depth: N0, the deterministic bounces before roulette.
        free: names of the fitted parameters (a subset of :data:`PARAMETERS`).
        values: values of the parameters that are not fitted; ``first`` and
            ``first_fraction`` may be None (vertex 0 like the others).
        emitted0: L_0, the emission seen directly (known).
        rays_per_bounce: rays per surviving vertex (None: 2 with NEE, 1 without).
        cost_tolerance: relative model error of the cost, added in quadrature to the
            standard error of the measured rays (the geometric-escape cost model is
            an approximation on open scenes; 0 on the spheres, where it is exact).
    """

    nee: bool
    scoring: str = "collision"
    start_depth: int = 0
    free: tuple[str, ...] = ("rho", "emission")
    values: dict = field(
        default_factory=lambda: {
            "rho": 0.5,
            "emission": 1.0,
            "fraction": 1.0,
            "kappa": 1.0,
            "first": None,
            "first_fraction": None,
            "hit": 1.0,
            "first_hit": None,
            "hit_memory": 0.0,
        }  # fmt: skip
    )
    emitted0: float = 0.0
    rays_per_bounce: float | None = None
    cost_tolerance: float = 0.0

    def __post_init__(self):
        if not (math.isfinite(self.cost_tolerance) and 0 <= self.cost_tolerance < 1):
            raise FitError(f"cost_tolerance must lie in [0, 1), got "
                           f"{self.cost_tolerance!r}")  # fmt: skip
        if self.scoring not in ("collision", "terminal"):
            raise FitError(f"scoring must be 'collision' or 'terminal', got "
                           f"{self.scoring!r}")  # fmt: skip
        if int(self.start_depth) != self.start_depth or self.start_depth < 0:
            raise FitError(f"start_depth must be an integer >= 0, got "
                           f"{self.start_depth!r}")  # fmt: skip
        if not self.free:
            raise FitError("free: at least one parameter must be fitted")
        for name in self.free:
            if name not in PARAMETERS:
                raise FitError(f"free: unknown parameter {name!r} (known: "
                               f"{', '.join(PARAMETERS)})")  # fmt: skip
        if len(set(self.free)) != len(self.free):
            raise FitError(f"free: a parameter is repeated in {self.free}")
        first_free = {"first", "first_fraction"} & set(self.free)
        if first_free and not (self.nee and self.scoring == "collision"):
            raise FitError(f"{sorted(first_free)}: a separate vertex-0 contribution "
                           "applies to collision scoring with NEE only")  # fmt: skip
        for name in PARAMETERS:
            if name in self.free:
                continue
            if name not in self.values:
                raise FitError(f"values: missing the fixed value of {name!r}")
            v = self.values[name]
            if v is None and name in ("first", "first_fraction", "first_hit"):
                continue
            if not (isinstance(v, int | float) and math.isfinite(v)):
                raise FitError(f"values: {name} must be a finite number, got {v!r}")

    @property
    def dim(self) -> int:
        return len(self.free)

    @property
    def ray_factor(self) -> float:
        if self.rays_per_bounce is not None:
            return float(self.rays_per_bounce)
        return 2.0 if self.nee else 1.0

    def params(self, theta) -> dict:
        """Natural-unit parameters from a [..., dim] array of free values."""
        theta = np.asarray(theta, np.float64)
        out = {}
        for name in PARAMETERS:
            if name in self.free:
                out[name] = theta[..., self.free.index(name), None]
            else:
                out[name] = self.values[name]
        if out["first"] is None:
            out["first"] = out["emission"]
        if out["first_fraction"] is None:
            out["first_fraction"] = out["fraction"]
        if out["first_hit"] is None:
            out["first_hit"] = out["hit"]
        return out


def sphere_model(
    scene,
    nee: bool,
    direction_sampling: str = "cosine",
    scoring: str = "collision",
    start_depth: int = 0,
    in_cap: bool = True,
    free=None,
) -> tuple[RouletteModel, dict]:
    """The model and true parameters of a sphere scene of :mod:`scenes.analytic`.

    rho = luminance of the albedo, kappa = 1 (cosine) or 4/3 (uniform); without NEE
    mu = a L_e and f = a (emission L_e met with probability a), with NEE mu = rho a L_e
    and f = 1 (the constant NEE estimate); hit = 1 (a closed sphere).

    Returns:
        (model, truth): ``truth`` maps each parameter to its exact value.
    """
    from mcrender.scenes import analytic

    lum = np.asarray(LUMINANCE)
    rho = float(lum @ np.asarray(scene.albedo, np.float64))
    le = float(lum @ np.asarray(scene.emission, np.float64))
    a = analytic.area_fraction(scene)
    truth = {
        "rho": rho,
        "emission": rho * a * le if nee else a * le,
        "fraction": 1.0 if nee else a,
        "kappa": 1.0 if direction_sampling == "cosine" else 4.0 / 3.0,
        "first": None, "first_fraction": None, "hit": 1.0, "first_hit": None,
        "hit_memory": 0.0,
    }  # fmt: skip
    if free is None:
        free = ("rho", "emission") if nee else ("rho", "emission", "fraction")
    model = RouletteModel(
        nee=nee, scoring=scoring, start_depth=start_depth, free=tuple(free),
        values=truth, emitted0=le if in_cap else 0.0,
    )  # fmt: skip
    return model, truth


# --- the model: moments and cost against q (pure, vectorised) ----------------------


class ModelMoments(NamedTuple):
    """Mean, variance (inf where infinite) and rays per sample, shape [..., Q]."""

    mean: np.ndarray
    variance: np.ndarray
    rays: np.ndarray
    finite: np.ndarray


def model_moments(model: RouletteModel, params: dict, q) -> ModelMoments:
    """Exact moments of the effective walk under roulette with constant q after N0.

    Args:
        model: the structure (NEE, scoring, N0) and fixed values.
        params: natural-unit parameters (``model.params(theta)``), each a number or an
            array broadcastable against ``q`` (e.g. [W, 1] for W walkers).
        q: termination probabilities in (0, 1), shape [Q].

    Returns:
        :class:`ModelMoments` broadcast to [..., Q] (float64).
    """
    q = np.asarray(q, np.float64)
    s = 1.0 - q
    rho, mu, f = params["rho"], params["emission"], params["fraction"]
    kappa, hit = params["kappa"], params["hit"]
    mu0, f0 = params["first"], params["first_fraction"]
    m1, m2 = rho, kappa * rho * rho
    c1, c2 = mu, mu * mu / f  # contribution scored at a vertex k >= 1
    first1, first2 = mu0, mu0 * mu0 / f0  # NEE at vertex 0 (collision with NEE)
    e0 = float(model.emitted0)
    nee, terminal = model.nee, model.scoring == "terminal"

    def step(roulette: bool, nxt1, nxt2, first: bool):
        d2 = 1.0 / s if roulette else 1.0  # E[D²]
        k2 = 1.0 / q if roulette else 1.0  # E[keep²] of the terminal rule
        kd = 0.0 if roulette else 1.0  # E[keep D]
        if not nee:
            ea, eb = (e0, e0 * e0) if first else (c1, c2)
            r1 = ea + m1 * nxt1
            if terminal:
                r2 = eb * k2 + 2 * ea * kd * m1 * nxt1 + m2 * d2 * nxt2
            else:
                r2 = eb + 2 * ea * m1 * nxt1 + m2 * d2 * nxt2
        elif not terminal:
            na, nb = (first1, first2) if first else (c1, c2)
            r1 = na + m1 * nxt1
            r2 = d2 * (nb + 2 * na * m1 * nxt1 + m2 * nxt2)
        else:
            pa, pb = (e0, e0 * e0) if first else (c1, c2)
            g1, g2 = (1.0, 1.0) if first else (m1, m2)
            r1 = pa + g1 * nxt1
            r2 = pb * k2 + 2 * pa * kd * g1 * nxt1 + g2 * d2 * nxt2
        return r1, r2

    # --- stationary tail from depth max(N0, 1): constant survival s -----------------
    growth = m2 / s
    finite = growth < 1.0
    tail1 = c1 / (1.0 - m1) + 0.0 * q
    c2_only = step(True, tail1, 0.0, False)[1]
    with np.errstate(divide="ignore", invalid="ignore"):
        tail2 = np.where(finite, c2_only / np.where(finite, 1.0 - growth, 1.0), np.inf)
    n1, n2 = tail1, tail2
    for k in range(max(model.start_depth, 1) - 1, -1, -1):
        n1, n2 = step(k >= model.start_depth, n1, n2, k == 0)
    if nee and not terminal:
        mean = n1 + e0
        second = e0 * e0 + 2 * e0 * n1 + n2
    else:
        mean, second = n1, n2
    with np.errstate(invalid="ignore"):
        variance = np.where(finite, np.maximum(second - mean * mean, 0.0), np.inf)
    # --- cost: 1 + r E[S], E[S] = sum_j P(the walk continues at vertex j) ---------
    # P(continue at j) = prod_{i <= j} p_i prod_{i < j} h_i, h_i = h + (h1 - h) r^i
    # the hit probability of the ray leaving vertex i; summed over j < depth, then
    # the geometric tail with h_i = h (r^depth < 1e-6 under the prior r <= 0.8)
    n0 = model.start_depth
    depth = HIT_TRANSIENT + n0
    j = np.arange(depth)
    p_j = np.where(j < n0, 1.0, s[..., None])  # [Q, depth]
    h = np.asarray(hit, np.float64)[..., None]  # [..., 1, 1]: no q dependence
    h1 = np.asarray(params["first_hit"], np.float64)[..., None]
    r = np.asarray(params["hit_memory"], np.float64)[..., None]
    h_j = h + (h1 - h) * r**j  # [..., 1, depth]
    reach = np.cumprod(np.concatenate([np.ones_like(h_j[..., :1]), h_j], -1), -1)
    cont = np.cumprod(p_j, -1) * reach[..., :-1]
    tail = cont[..., -1] * h_j[..., -1] * s / (1.0 - h[..., 0] * s)
    bounces = np.sum(cont, -1) + tail
    rays = 1.0 + model.ray_factor * bounces
    shape = np.broadcast_shapes(np.shape(mean), np.shape(variance), np.shape(rays))
    return ModelMoments(
        mean=np.broadcast_to(mean, shape),
        variance=np.broadcast_to(variance, shape),
        rays=np.broadcast_to(rays, shape),
        finite=np.broadcast_to(finite, shape),
    )


def q_star(model: RouletteModel, params: dict, grid=Q_GRID) -> np.ndarray:
    """argmax_q 1 / (V(q) C(q)) on ``grid``, for every set of parameters ([...]).

    NaN where the variance is infinite for every q of the grid.  The fit searches
    only the measured range of q (no extrapolation): an optimum at its edge says
    "q* is at or beyond the edge of the sweep".
    """
    m = model_moments(model, params, grid)
    with np.errstate(divide="ignore"):
        eff = np.where(m.finite, 1.0 / (m.variance * m.rays), 0.0)
    best = np.asarray(grid)[np.argmax(eff, axis=-1)]
    return np.where(np.max(eff, axis=-1) > 0, best, np.nan)


# --- measured points ------------------------------------------------------------------


class MeasuredPoints(NamedTuple):
    """Measured figures of one roulette sweep, one entry per q (float64 arrays)."""

    q: np.ndarray
    variance: np.ndarray
    variance_stderr: np.ndarray
    reliable: np.ndarray  # False: a lower bound (heavy tail / infinite variance)
    rays: np.ndarray
    rays_stderr: np.ndarray
    mean: float  # the mean of the most precise point
    mean_stderr: float


def points_from_rows(rows: list[dict]) -> MeasuredPoints:
    """The measured points of one sweep (one scene, one variant of constant-q
    roulette: the caller checks the policy), as plain mappings of columns.

    Uses the columns q, variance, variance_stderr, reliable, finite_variance_theory
    (False: the point is a lower bound), rays_per_sample, rays_stderr, mean, stderr.

    Raises:
        FitError: rows of several variants or scenes, fewer than 3
            usable points, or a missing column.
    """
    if not rows:
        raise FitError("no measured points to fit")
    for key in ("variant", "scene_label"):
        if len({r.get(key) for r in rows}) != 1:
            raise FitError(f"the rows mix several values of {key!r}: fit one sweep")
    need = ("q", "variance", "variance_stderr", "rays_per_sample", "rays_stderr",
            "mean", "stderr")  # fmt: skip
    for key in need:
        if any(r.get(key) is None for r in rows):
            raise FitError(f"a row has no {key!r} value")
    rows = sorted(rows, key=lambda r: r["q"])
    var = np.array([float(r["variance"]) for r in rows])
    se = np.array([float(r["variance_stderr"]) for r in rows])
    usable = np.isfinite(var) & (var > 0) & np.isfinite(se) & (se > 0)
    if usable.sum() < 3:
        raise FitError(
            f"only {int(usable.sum())} points with a positive, finite variance and "
            "standard error: at least 3 are needed"
        )
    rows = [r for r, u in zip(rows, usable, strict=True) if u]
    reliable = np.array([
        bool(r.get("reliable", True)) and r.get("finite_variance_theory") is not False
        for r in rows
    ])  # fmt: skip
    stderr = np.array([float(r["stderr"]) for r in rows])
    best = int(np.argmin(np.where(reliable, stderr, np.inf))) if reliable.any() else 0
    rays_se = np.array([float(r["rays_stderr"]) for r in rows])
    rays = np.array([float(r["rays_per_sample"]) for r in rows])
    return MeasuredPoints(
        q=np.array([float(r["q"]) for r in rows]),
        variance=var[usable],
        variance_stderr=se[usable],
        reliable=reliable,
        rays=rays,
        # deterministic rays have zero standard error: floor it at float32 rounding
        rays_stderr=np.maximum(rays_se, 1e-7 * rays),
        mean=float(rows[best]["mean"]),
        mean_stderr=max(float(rows[best]["stderr"]), 1e-12),
    )


# --- likelihood and prior ------------------------------------------------------------


def _bounds(model: RouletteModel, data: MeasuredPoints):
    """(low, high, is_log) of the internal coordinates of the free parameters."""
    scale = abs(data.mean) if data.mean != 0 else 1.0
    low, high, logs = [], [], []
    for name in model.free:
        kind, lo, hi = PRIORS[name]
        if kind == "log":
            lo, hi = math.log(lo * scale), math.log(hi * scale)
        low.append(lo)
        high.append(hi)
        logs.append(kind == "log")
    return np.array(low), np.array(high), np.array(logs)


def _natural(model, data, x):
    _, _, logs = _bounds(model, data)
    return np.where(logs, np.exp(np.clip(x, -700, 700)), x)


def _internal(model, data, theta):
    _, _, logs = _bounds(model, data)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(logs, np.log(theta), theta)


def log_likelihood(
    model: RouletteModel, data: MeasuredPoints, theta, *, terms: bool = False
):
    """log p(data | theta) for a [..., dim] array of natural-unit free parameters.

    See the module docstring for the terms.  With ``terms=True`` returns the
    standardised residuals of the chi² terms instead: (variance residuals in log space
    [..., Q] of the reliable points, rays residuals [..., Q], mean residual [...]).
    """
    from scipy.special import log_ndtr

    params = model.params(theta)
    m = model_moments(model, params, data.q)
    sd_log = data.variance_stderr / data.variance
    with np.errstate(divide="ignore", invalid="ignore"):
        z_var = (np.log(m.variance) - np.log(data.variance)) / sd_log
    rays_sd = np.hypot(data.rays_stderr, model.cost_tolerance * data.rays)
    z_rays = (m.rays - data.rays) / rays_sd
    z_mean = (m.mean[..., 0] - data.mean) / data.mean_stderr
    if terms:
        return z_var[..., data.reliable], z_rays, z_mean
    # reliable points: Gaussian in log s²; an infinite model variance is impossible
    exact = np.where(np.isfinite(z_var), -0.5 * z_var**2, -np.inf)
    bound = np.where(np.isposinf(z_var), 0.0, log_ndtr(np.nan_to_num(z_var)))
    ll = np.sum(np.where(data.reliable, exact, bound), axis=-1)
    ll = ll - 0.5 * np.sum(z_rays**2, axis=-1) - 0.5 * z_mean**2
    return np.where(np.isnan(ll), -np.inf, ll)


def log_posterior(model: RouletteModel, data: MeasuredPoints, x) -> np.ndarray:
    """log prior + log likelihood at internal coordinates x [W, dim] (vectorised)."""
    x = np.atleast_2d(np.asarray(x, np.float64))
    low, high, _ = _bounds(model, data)
    inside = np.all((x > low) & (x < high), axis=-1)
    out = np.full(x.shape[0], -np.inf)
    if inside.any():
        out[inside] = log_likelihood(model, data, _natural(model, data, x[inside]))
    return out


# --- driver ------------------------------------------------------------------------


@dataclass
class FitResult:
    """Posterior of one fit (natural units).

    Attributes:
        names: free parameter names (columns of ``samples``).
        samples: [S, dim] thinned posterior samples after burn-in.
        log_prob: [S] their log posterior.
        q_star: [S] the optimal q of every sample.
        tau: [dim] integrated autocorrelation time (steps) per parameter.
        acceptance: mean acceptance fraction of the walkers.
        n_walkers, n_steps, burn, thin: the chain's layout.
        best: natural parameters of the highest-posterior sample.
        chi2, dof, p_value: goodness of fit at ``best`` (reliable variance points in
            log space, cost points, mean).
    """

    model: RouletteModel
    data: MeasuredPoints
    names: tuple[str, ...]
    samples: np.ndarray
    log_prob: np.ndarray
    q_star: np.ndarray
    tau: np.ndarray
    acceptance: float
    n_walkers: int
    n_steps: int
    burn: int
    thin: int
    best: dict
    chi2: float
    dof: int
    p_value: float

    def interval(self, values) -> dict:
        """Median and 68% / 95% equal-tailed credible interval of ``values``."""
        v = np.asarray(values, np.float64)
        v = v[np.isfinite(v)]
        if v.size == 0:
            return {"median": None, "ci68": None, "ci95": None}
        lo95, lo68, med, hi68, hi95 = np.quantile(v, [0.025, 0.16, 0.5, 0.84, 0.975])
        return {"median": float(med), "ci68": [float(lo68), float(hi68)],
                "ci95": [float(lo95), float(hi95)]}  # fmt: skip

    def q_star_summary(self) -> dict:
        """Median and credible intervals of q*, the fraction of samples with no finite
        optimum, and the fractions at the lower and upper edge of the sweep."""
        out = self.interval(self.q_star)
        out["no_finite_optimum"] = float(np.mean(~np.isfinite(self.q_star)))
        grid = _measured_grid(self.data)
        out["searched"] = [float(grid[0]), float(grid[-1])]
        out["at_lower_edge"] = float(np.mean(self.q_star == grid[0]))
        out["at_upper_edge"] = float(np.mean(self.q_star == grid[-1]))
        return out

    def bands(self, grid=None, max_samples: int = 2000) -> dict:
        """Posterior quantiles (2.5, 16, 50, 84, 97.5%) of V(q), C(q) and the
        efficiency 1/(V C) on a q grid, for plots."""
        grid = np.linspace(0.005, 0.995, 199) if grid is None else np.asarray(grid)
        take = np.linspace(0, len(self.samples) - 1, min(max_samples,
                           len(self.samples))).astype(int)  # fmt: skip
        m = model_moments(self.model, self.model.params(self.samples[take]), grid)
        with np.errstate(divide="ignore"):
            eff = np.where(m.finite, 1.0 / (m.variance * m.rays), 0.0)
        levels = [0.025, 0.16, 0.5, 0.84, 0.975]

        def quant(a):
            # order statistics (no interpolation between two infinite variances)
            return np.quantile(a, levels, axis=0, method="inverted_cdf").tolist()

        return {"q": grid.tolist(), "levels": levels, "variance": quant(m.variance),
                "rays": quant(m.rays), "efficiency": quant(eff),
                "finite_fraction": np.mean(m.finite, axis=0).tolist()}  # fmt: skip

    def summary(self, bands: bool = True) -> dict:
        """JSON-ready summary: q*, theta, tau, acceptance, goodness of fit."""
        out = {
            "q_star": self.q_star_summary(),
            "theta": {n: self.interval(self.samples[:, i])
                      for i, n in enumerate(self.names)},
            "fixed": {n: v for n, v in self.model.values.items()
                      if n not in self.names},
            "tau": dict(zip(self.names, map(float, self.tau), strict=True)),
            "acceptance": self.acceptance,
            "walkers": self.n_walkers, "steps": self.n_steps, "burn": self.burn,
            "thin": self.thin, "posterior_samples": int(len(self.samples)),
            "chi2": self.chi2, "dof": self.dof, "p_value": self.p_value,
            "points": int(len(self.data.q)),
            "lower_bounds": int(np.sum(~self.data.reliable)),
            "model": {"nee": self.model.nee, "scoring": self.model.scoring,
                      "start_depth": self.model.start_depth,
                      "emitted0": self.model.emitted0},
        }  # fmt: skip
        if bands:
            out["bands"] = self.bands()
        return out


def _measured_grid(data: MeasuredPoints) -> np.ndarray:
    lo, hi = float(np.min(data.q)), float(np.max(data.q))
    inside = Q_GRID[(Q_GRID > lo) & (Q_GRID < hi)]
    return np.concatenate([[lo], inside, [hi]])


def _optimum(model, data, rng, starts: int = 24):
    """Maximum a posteriori point (internal coordinates): Nelder-Mead from the best
    of a few hundred prior draws."""
    from scipy.optimize import minimize

    low, high, _ = _bounds(model, data)
    draws = rng.uniform(low, high, size=(512, model.dim))
    lp = log_posterior(model, data, draws)
    order = np.argsort(-lp)[:starts]
    best_x, best_lp = draws[order[0]], lp[order[0]]

    def neg(x):
        v = log_posterior(model, data, x[None])[0]
        return 1e300 if not np.isfinite(v) else -v

    for i in order:
        if not np.isfinite(lp[i]):
            continue
        options = {"xatol": 1e-6, "fatol": 1e-8, "maxiter": 4000}
        res = minimize(neg, draws[i], method="Nelder-Mead", options=options)
        if -res.fun > best_lp:
            best_x, best_lp = res.x, -res.fun
    if not np.isfinite(best_lp):
        raise FitError("no parameter value inside the prior explains the points "
                       "(every log-likelihood is -inf)")  # fmt: skip
    return best_x


def fit_variance_vs_q(
    data: MeasuredPoints | list[dict],
    model: RouletteModel,
    rng: np.random.Generator,
    *,
    walkers: int | None = None,
    burn: int = 500,
    steps: int = 2000,
    max_steps: int = 20000,
    tol: float = 50.0,
) -> FitResult:
    """Posterior of theta and of q* given the measured points (emcee).

    Args:
        data: :class:`MeasuredPoints`, or results rows (see :func:`points_from_rows`).
        model: structure and fixed values; ``model.free`` are fitted.
        rng: the generator every random choice derives from (the MAP search and the
            seed of emcee's internal ``RandomState``).
        walkers: even, >= 2 dim (default max(32, 4 dim)).
        burn: steps discarded at the start.
        steps: production steps, extended (doubling) up to ``max_steps`` until the
            chain is ``tol`` autocorrelation times long.

    Raises:
        ChainTooShort: the chain stayed shorter than ``tol`` tau (emcee's
            AutocorrError), so no interval is reported.
        FitError: unusable points or settings.
    """
    import emcee
    from scipy.stats import chi2 as chi2_dist

    if not isinstance(data, MeasuredPoints):
        data = points_from_rows(data)
    dim = model.dim
    walkers = max(32, 4 * dim) if walkers is None else int(walkers)
    if walkers % 2 or walkers < 2 * dim:
        raise FitError(f"walkers must be even and >= 2 x {dim} parameters, got "
                       f"{walkers}")  # fmt: skip
    if burn < 0 or steps < 1 or max_steps < steps:
        raise FitError("need burn >= 0, steps >= 1 and max_steps >= steps")
    low, high, _ = _bounds(model, data)
    x0 = _optimum(model, data, rng)
    width = 1e-3 * (high - low)
    start = np.clip(x0 + width * rng.standard_normal((walkers, dim)),
                    low + 1e-9 * (high - low), high - 1e-9 * (high - low))  # fmt: skip
    sampler = emcee.EnsembleSampler(
        walkers, dim, lambda x: log_posterior(model, data, x), vectorize=True,
        moves=[(emcee.moves.DEMove(), 0.8), (emcee.moves.DESnookerMove(), 0.2)],
    )  # fmt: skip
    # emcee 3 draws from a legacy RandomState; seed it from the caller's Generator
    sampler.random_state = np.random.RandomState(
        int(rng.integers(2**32, dtype=np.uint64))
    ).get_state()
    state = sampler.run_mcmc(start, burn + steps, progress=False)
    total = steps
    while True:
        try:
            tau = sampler.get_autocorr_time(discard=burn, tol=tol)
            break
        except emcee.autocorr.AutocorrError as err:
            if total * 2 > max_steps:
                raise ChainTooShort(
                    f"the chain of {total} steps (after {burn} of burn-in) is shorter "
                    f"than {tol:g} integrated autocorrelation times: no credible "
                    f"interval is reported (emcee: {err})"
                ) from None
            state = sampler.run_mcmc(state, total, progress=False)
            total *= 2
    thin = max(1, int(np.max(tau) / 2))
    # burn-in at least 5 tau: the start (a ball around the MAP point) is forgotten
    burn = max(burn, int(math.ceil(5 * np.max(tau))))
    x = sampler.get_chain(discard=burn, thin=thin, flat=True)
    lp = sampler.get_log_prob(discard=burn, thin=thin, flat=True)
    samples = _natural(model, data, x)
    params = model.params(samples)
    qs = q_star(model, params, _measured_grid(data))
    best_theta = samples[int(np.argmax(lp))]
    z_var, z_rays, z_mean = log_likelihood(model, data, best_theta, terms=True)
    chi2 = float(np.sum(z_var**2) + np.sum(z_rays**2) + z_mean**2)
    dof = int(z_var.size + z_rays.size + 1 - dim)
    p_value = float(chi2_dist.sf(chi2, dof)) if dof > 0 else float("nan")
    best = dict(zip(model.free, map(float, best_theta), strict=True))
    return FitResult(
        model=model, data=data, names=model.free, samples=samples, log_prob=lp,
        q_star=qs, tau=np.asarray(tau, np.float64),
        acceptance=float(np.mean(sampler.acceptance_fraction)), n_walkers=walkers,
        n_steps=sampler.iteration, burn=burn, thin=thin, best=best, chi2=chi2, dof=dof,
        p_value=p_value,
    )  # fmt: skip


def with_values(model: RouletteModel, **values) -> RouletteModel:
    """A copy of ``model`` with some fixed values replaced."""
    return replace(model, values={**model.values, **values})


