"""Per-term estimators of L_k in the area formulation, and their sum.

Each term of L = Σ_k L_k (DESIGN.md §2) is an integral over k surface points:

    L_k = ∫…∫ L_e(y_k → y_{k-1}) Π_{j=1}^{k-1} f_r(y_j) · f_r(x_0)
                Π_{j=1}^{k} G(y_j, y_{j-1}) dy_1 … dy_k,      y_0 = x_0,

with G(y, y') = V(y, y') cos θ_y cos θ_{y'} / |y - y'|² (one-sided surfaces: both
cosines with the front normals must be positive).  x_0 is the first point the query
ray sees.  The estimator draws the k vertices on the surfaces and returns
L_e Π f_r Π G / Π pdf_area — a Monte Carlo integral of dimension 2k, whose pdf is in the
*area* measure like its integrand.

Vertex samplers (one-sample mixtures, weights traced so a sweep compiles once):
    vertex j < k: emitters with probability ``emitter_weight``, else uniform by area;
    vertex k:     emitters with probability ``last_emitter_weight``, else by area.
so (a) every vertex uniform by area is (0, 0) — the last vertex then scores only if
it lands on an emitter; (b) the last vertex on the emitters is (0, 1) — by power, area
or uniformly over the lights (``light_selection``); (c) any other pair is a hybrid
(a defensive mixture when 0 < w < 1).  The pdf of a mixture vertex is
w p_light(y) + (1 - w) / A.

The walk computes the terms k = 0, 1, 2, … one per step, each with its own random
numbers: the *per-term sum* L̂ = Σ_k L̂_k.  Its termination policy acts on the term
index: ``FixedDepth(N)`` sums L̂_0 … L̂_N; roulette draws the number of terms at random
(the lecture's "choose N at random instead of fixing it in advance") and weights each
computed term by 1/P(it is computed), so the sum stays unbiased.  ``per_bounce[k]``
is L̂_k, so every harness treats this estimator and the path estimator the same way.

Cost: 1 query ray, then k visibility rays for term k; dimension 2k.

``mismatched_measure=True`` is a deliberate bug kept as a *negative control*: the pdf
of each vertex is converted to solid angle (pdf_area · r² / cos θ_y) but the integrand
keeps its area-measure G — the missing G conversion that tests must reject.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcrender import schema, termination
from mcrender.estimators.base import EstimatorConfig
from mcrender.geometry import dot
from mcrender.sampling import streams
from mcrender.scenes import base
from mcrender.types import Estimator, Hit, Ray, StepOutput

__all__ = [
    "AreaOptions",
    "AreaParams",
    "AreaConfig",
    "build",
    "term_cost",
    "term_dimension",
]

LIGHT_SELECTION = ("power", "uniform", "area")


@dataclass(frozen=True)
class AreaOptions:
    """Build-time options of the per-term (area formulation) estimator."""

    light_selection: str = "power"
    mismatched_measure: bool = False  # negative control: biased on purpose

    def __post_init__(self):
        if self.light_selection not in LIGHT_SELECTION:
            raise ValueError(
                f"light_selection must be one of {LIGHT_SELECTION}, "
                f"got {self.light_selection!r}"
            )

    @property
    def label(self) -> str:
        label = "area"
        if self.light_selection != "power":
            label += f"/lights-by-{self.light_selection}"
        if self.mismatched_measure:
            label += "/mismatched-measure"
        return label


class AreaParams(NamedTuple):
    """Traced parameters: termination on the term index and the vertex mixture."""

    termination: termination.Termination
    emitter_weight: jnp.ndarray  # [] probability of drawing vertex j < k on a light
    last_emitter_weight: jnp.ndarray  # [] the same for the last vertex y_k

    @classmethod
    def make(cls, policy, emitter_weight=0.0, last_emitter_weight=1.0):
        for name, w in (("emitter_weight", emitter_weight),
                        ("last_emitter_weight", last_emitter_weight)):  # fmt: skip
            if isinstance(w, jax.core.Tracer):
                continue  # traced: cannot be inspected here
            value = np.float32(np.asarray(w, np.float64))
            if np.ndim(w) != 0 or not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be a number in [0, 1], got {w!r}")
        return cls(
            policy,
            jnp.asarray(emitter_weight, jnp.float32),
            jnp.asarray(last_emitter_weight, jnp.float32),
        )


def term_dimension(k: int) -> int:
    """Dimension of the integral L_k: two per surface vertex."""
    return 2 * k


def term_cost(k: int) -> int:
    """Rays traced for term k on its own: the query ray and k visibility rays."""
    return 1 + k


class AreaState(NamedTuple):
    key: streams.SampleKey
    ray: Ray
    x0: Hit
    term: jnp.ndarray  # int32: index k of the next term
    weight: jnp.ndarray  # [] 1 / P(term k is computed)


def _init(key, scene, ray: Ray, params) -> AreaState:
    del params
    zero3 = jnp.zeros(3, jnp.float32)
    x0 = Hit(jnp.zeros((), bool), jnp.zeros(()), zero3, zero3, zero3, zero3,
             jnp.full((), -1, jnp.int32))  # fmt: skip
    return AreaState(
        key=key,
        ray=Ray(
            jnp.asarray(ray.origin, jnp.float32),
            jnp.asarray(ray.direction, jnp.float32),
        ),
        x0=x0,
        term=jnp.zeros((), jnp.int32),
        weight=jnp.ones((), jnp.float32),
    )


def _albedo_at(scene, prim):
    albedo = scene.albedo
    return albedo[prim] if albedo.ndim == 2 else albedo


def _sample_vertex(options, scene, key, address, weight, ref):
    """One vertex from the mixture w·lights + (1-w)·area; returns it and its pdf."""
    u = streams.uniforms(key, address, 0)
    u_light = streams.uniforms(key, address, 1)
    return vertex_from_uniforms(options, scene, u, u_light, weight, ref)


def vertex_from_uniforms(options, scene, u, u_light, weight, ref):
    """The vertex of :func:`_sample_vertex` given its uniforms (primary sample space).

    ``u[:3]`` feed ``sample_surface`` (point, and primitive on triangle scenes),
    ``u[3] < weight`` chooses the light, ``u_light[:3]`` feed ``sample_emitter``.

    Returns:
        (point, normal, albedo, emission, pdf_area of the mixture)
    """
    ops = base.ops(scene)
    on_light = u[3] < weight
    s_point, s_normal, s_albedo, s_emission, s_prim, s_pdf = ops.sample_surface(
        scene, u
    )
    light = ops.sample_emitter(scene, u_light, ref, options.light_selection)
    point = jnp.where(on_light, light.point, s_point)
    normal = jnp.where(on_light, light.normal, s_normal)
    prim = jnp.where(on_light, light.prim, s_prim)
    emission = jnp.where(on_light, light.emission, s_emission)
    albedo = jnp.where(on_light, _albedo_at(scene, light.prim), s_albedo)
    as_hit = Hit(jnp.ones((), bool), jnp.zeros(()), point, normal, albedo, emission,
                 prim.astype(jnp.int32))  # fmt: skip
    p_light = ops.emitter_pdf_area(scene, as_hit, ref, options.light_selection)
    pdf = weight * p_light + (1.0 - weight) / ops.total_area(scene)
    del s_pdf, light
    return point, normal, albedo, emission, pdf


def _geometry(scene, a, n_a, b, n_b):
    """G(a, b) with visibility, one-sided; also |b - a|² and cos at b (for the
    negative control's solid-angle conversion)."""
    d = b - a
    r2 = dot(d, d)
    inv_r = jnp.where(r2 > 0.0, 1.0 / jnp.sqrt(jnp.where(r2 > 0.0, r2, 1.0)), 0.0)
    w = d * inv_r
    cos_a = dot(n_a, w)
    cos_b = -dot(n_b, w)
    ok = (r2 > 0.0) & (cos_a > 0.0) & (cos_b > 0.0)
    visible = base.ops(scene).visible(scene, a, b)
    g = jnp.where(ok & visible, cos_a * cos_b / jnp.where(r2 > 0.0, r2, 1.0), 0.0)
    return g, r2, jnp.maximum(cos_b, 0.0)


def _term(options, scene, params, key, x0: Hit, k):
    """One estimate of L_k (k >= 1) from x_0: sample y_1 … y_k, evaluate the path."""
    first = (k - 1) * k // 2  # stream addresses T(k-1) + j, j = 1..k: all distinct

    def vertex_uniforms(j):
        return (
            streams.uniforms(key, first + j, 0),
            streams.uniforms(key, first + j, 1),
        )

    return term_from_uniforms(options, scene, params, vertex_uniforms, x0, k)


def term_from_uniforms(options, scene, params, vertex_uniforms, x0: Hit, k):
    """L̂_k of :func:`_term` with vertex j's uniforms ``vertex_uniforms(j)``.

    ``vertex_uniforms(j) -> (u[4], u_light[4])`` for j = 1 … k (j may be traced):
    the estimate as a function of its primary samples
    (:mod:`mcrender.estimators.chains.pss`).
    """

    def body(j, carry):
        value, prev_point, prev_normal, prev_albedo, _ = carry
        is_last = j == k
        w = jnp.where(is_last, params.last_emitter_weight, params.emitter_weight)
        u, u_light = vertex_uniforms(j)
        point, normal, albedo, emission, pdf = vertex_from_uniforms(
            options, scene, u, u_light, w, prev_point
        )
        g, r2, cos_y = _geometry(scene, point, normal, prev_point, prev_normal)
        if options.mismatched_measure:
            pdf = pdf * r2 / jnp.maximum(cos_y, 1e-12)  # the missing conversion
        f_prev = prev_albedo / jnp.pi
        factor = f_prev * g / jnp.where(pdf > 0.0, pdf, 1.0)
        factor = jnp.where(pdf > 0.0, factor, 0.0)
        value = value * factor
        return value, point, normal, albedo, emission

    init = (jnp.ones(3, jnp.float32), x0.point, x0.normal, x0.albedo,
            jnp.zeros(3, jnp.float32))  # fmt: skip
    value, last_point, last_normal, _, emission = jax.lax.fori_loop(
        1, k + 1, body, init
    )
    del last_point, last_normal
    # emission of y_k towards y_{k-1}: one-sided, already enforced by cos_b > 0 in G
    return jnp.where(x0.valid, value * emission, 0.0)


def _step(options: AreaOptions, state: AreaState, scene, params: AreaParams):
    termination.require_single(params.termination, "the area estimator")
    ops = base.ops(scene)
    k = state.term
    rays = jnp.ones((), jnp.int32)
    # --- term 0: trace the query ray, score the emission seen -------------------------
    hit = ops.intersect(scene, state.ray)
    x0 = jax.tree.map(lambda new, old: jnp.where(k == 0, new, old), hit, state.x0)
    rays = jnp.where(k == 0, 1, 0) + jnp.where(k > 0, k, 0)
    value = jnp.where(
        k == 0,
        hit.emission,
        _term(options, scene, params, state.key, x0, jnp.maximum(k, 1)),
    )
    contribution = state.weight * value
    # --- how many terms: the policy acts on the term index ----------------------------
    u = streams.uniforms(state.key, k + 1, 3)[0]
    decision = termination.decide(
        params.termination,
        termination.vertex(k, jnp.ones(3, jnp.float32), query=state.key.query),
        u,
    )
    rr_weight, p = decision.weight, decision.factor
    survive = (decision.count > 0) & x0.valid
    new_state = state._replace(x0=x0, term=k + 1, weight=state.weight * rr_weight)
    out = StepOutput(
        contribution=contribution,
        depth=k,
        rays=rays.astype(jnp.int32),
        done=~survive,
        terminated_by_rr=x0.valid & ~survive & (p > 0.0),
    )
    return new_state, out


@functools.cache
def build(options: AreaOptions = AreaOptions()) -> Estimator:
    """The per-term sum estimator (area formulation) for ``options``."""
    return Estimator(
        name=options.label,
        options=options,
        init=_init,
        step=functools.partial(_step, options),
    )


# --- host side: the settings of configs --------------------------------------------

WEIGHT = schema.Number(0.0, 1.0)


@dataclass(frozen=True)
class AreaConfig(EstimatorConfig):
    """The per-term sum's settings (``estimator = "area"``): light selection and the
    two weights of the vertex mixtures."""

    name = "area"
    summary = "per-term sum in the area formulation (each L_k on its own, dim 2k)"
    COLUMNS = ("estimator", "light_selection", "emitter_weight",
               "last_emitter_weight")  # fmt: skip

    light_selection: str = schema.setting(
        schema.Choice(LIGHT_SELECTION), "how a light vertex picks its light",
        default="power",
    )  # fmt: skip
    emitter_weight: float = schema.setting(
        WEIGHT, "P(vertex j < k drawn on a light), else uniform by area", default=0.0
    )
    last_emitter_weight: float = schema.setting(
        WEIGHT, "P(the last vertex drawn on a light), else uniform by area",
        default=1.0,
    )  # fmt: skip

    def options(self) -> AreaOptions:
        return AreaOptions(light_selection=self.light_selection)

    def build(self, policy: termination.Termination):
        params = AreaParams.make(policy, self.emitter_weight, self.last_emitter_weight)
        return build(self.options()), params

    @property
    def label(self) -> str:
        return (
            f"{self.options().label}"
            f"(w={self.emitter_weight:g},w_last={self.last_emitter_weight:g})"
        )

    def columns(self) -> dict:
        return {
            "estimator": self.options().label,
            "light_selection": self.light_selection,
            "emitter_weight": self.emitter_weight,
            "last_emitter_weight": self.last_emitter_weight,
        }

    def term_cost(self, k: int) -> float:
        return float(term_cost(k))
