"""The direct estimate of L: one path-traced random walk in the directional measure.

At each vertex x_k the walk (PBRT-style, with the lecture's weights w_k):

1. scores the emission found at x_k (always at k = 0; with next-event estimation only
   there, or MIS-weighted) plus the NEE contribution computed at x_{k-1};
2. samples one direction (uniform or cosine-weighted hemisphere, pdf in solid angle);
3. asks the termination policy whether to compute term k + 1 (weight 1/p_k if so);
4. if it goes on: next-event estimation with **one** shadow ray for all the lights (a
   point sampled by area on the emitters, converted to the directional measure by
   G = cos θ_x cos θ_y / r²), then traces the extension ray.  With
   ``shadow_roulette`` the shadow ray is itself subject to roulette: traced with a
   probability P that grows with its unoccluded contribution (above a floor), and
   weighted by 1/P (:mod:`mcrender.termination.shadow`).

So term L_{k+1} — whether it comes from NEE at x_k or from emission found at x_{k+1} —
carries the same weight w_{k+1}, and FixedDepth(N) computes exactly L_0 … L_N.

Scoring variants:

* ``collision``: score every vertex (the usual estimator).
* ``terminal``: score a term only where the walk *ends*: at a vertex whose decision was
  random (0 < p_k < 1) the term is kept only if the walk stops there, divided by
  1 - p_k; where the decision is certain (p_k = 1, or the walk must stop) it is kept as
  is.  Unbiased: E = (1 - p_k) · term / (1 - p_k).  Its variance is larger; comparing
  both is one of the lecture's questions.

Emission reached by a BSDF-sampled ray is never counted on top of NEE unless MIS
weights the two (balance or power heuristic, Veach 1997).

Splitting.  Under a policy whose static ``max_factor`` is > 1 (factor r > 1: n =
floor(r) or floor(r) + 1 continuations, each weighted 1/r) the walk carries a LIFO
:class:`BranchStack` of C = ``PathOptions.branch_stack`` slots (default 4, at most
256); under every other policy it is the walk above, compiled and computed exactly as
before.  At a split vertex x_k continuation 0 goes on at once (the parent's address)
and continuations 1 … n-1 wait in *one* slot: (x_k, its normal and albedo,
throughput · 1/r, k, the parent's seed word, the next j, how many are left); a step
traces one ray of the current branch, or resumes the next continuation j of the top
slot (direction and NEE sampled from its own address ``streams.branch_key(key, k,
j)``: a split path replays); the sample is ``done`` when a branch ends with the
stack empty, and its contribution, rays (one per vertex, one per shadow ray) and cost
are summed over its branches by the harness.  The policy sees the expected BSDF
weight (throughput · albedo) so that n does not depend on one continuation's sampled
direction.  Bound: at a full stack (C split vertices waiting) the factor is cut to
r' = min(r, 1) and weighted 1/r': E[n · 1/r'] = 1, still unbiased (a full stack
turns splits into plain continuations).  Terminal scoring is refused with a
splitting policy.  ``split_weights = "count"`` (1/n) is the negative control.

Cost.  The stack is part of every step's state (the harness selects and copies the
whole state of every lane at each step), so its size is what a step costs beyond the
classic walk's: one slot per split vertex (not per continuation) lets C = 4 hold
every split of the ``ears`` study's renders (measured: C = 4, 8 and 16 give the same
samples there; C = 2 cuts a few), where the earlier layout of one entry per
continuation needed 16, and a step at C = 4 is 1.4-1.9x faster than at 16
(``benchmarks/bench_split.py``).

References:
    J. Kajiya. The Rendering Equation. SIGGRAPH 1986.
    E. Veach. Robust Monte Carlo Methods for Light Transport Simulation. 1997, ch. 9.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcrender import schema, termination
from mcrender.estimators.base import EstimatorConfig
from mcrender.geometry import dot, to_world
from mcrender.sampling import streams, warps
from mcrender.scenes import base
from mcrender.types import Estimator, Ray, StepOutput, luminance

__all__ = [
    "PathOptions", "PathParams", "PathState", "BranchStack", "BranchState",
    "PathConfig", "build", "DEFAULT_BRANCH_STACK", "MAX_BRANCH_STACK",
]  # fmt: skip

DIRECTION_SAMPLING = ("cosine", "uniform")
SCORING = ("collision", "terminal")
MIS = ("none", "balance", "power")
LIGHT_SELECTION = ("power", "uniform", "area")
SPLIT_WEIGHTS = ("factor", "count")
#: split vertices a split walk keeps waiting by default (one slot holds all the
#: continuations of a vertex), and at most
DEFAULT_BRANCH_STACK = 4
MAX_BRANCH_STACK = 256


@dataclass(frozen=True)
class PathOptions:
    """Build-time (static) options of the path estimator."""

    direction_sampling: str = "cosine"
    nee: bool = False
    scoring: str = "collision"
    mis: str = "none"
    #: False drops the 1/p roulette weights (of the path and, with shadow roulette,
    #: of the shadow ray): a *biased* estimator, kept on purpose as the negative
    #: control that unbiasedness tests must reject.
    roulette_reweighting: bool = True
    #: how NEE picks the light (an emitter): by emitted power, uniformly, or by area
    light_selection: str = "power"
    #: roulette on the NEE shadow ray (its threshold and floor are traced, in
    #: ``PathParams.shadow``): trace it with probability P(unoccluded contribution)
    shadow_roulette: bool = False
    #: capacity C of the branch stack of a walk whose policy may split: split
    #: vertices whose continuations wait, one slot each (static; a policy with
    #: max_factor <= 1 walks without a stack, as if C were 0)
    branch_stack: int = DEFAULT_BRANCH_STACK
    #: weight of each continuation of a decision: ``"factor"`` 1/r (unbiased), or
    #: ``"count"`` 1/n (n the continuations made): biased wherever n may be 0 (a
    #: roulette survivor weighs 1), kept as a negative control like
    #: ``roulette_reweighting``
    split_weights: str = "factor"

    def __post_init__(self):
        if (
            isinstance(self.branch_stack, bool)
            or not isinstance(self.branch_stack, int)
            or not 1 <= self.branch_stack <= MAX_BRANCH_STACK
        ):
            raise ValueError(
                f"branch_stack must be an integer in [1, {MAX_BRANCH_STACK}], "
                f"got {self.branch_stack!r}"
            )
        if self.split_weights not in SPLIT_WEIGHTS:
            raise ValueError(
                f"split_weights must be one of {SPLIT_WEIGHTS}, "
                f"got {self.split_weights!r}"
            )
        if self.direction_sampling not in DIRECTION_SAMPLING:
            raise ValueError(
                f"direction_sampling must be one of {DIRECTION_SAMPLING}, "
                f"got {self.direction_sampling!r}"
            )
        if self.scoring not in SCORING:
            raise ValueError(f"scoring must be one of {SCORING}, got {self.scoring!r}")
        if self.mis not in MIS:
            raise ValueError(f"mis must be one of {MIS}, got {self.mis!r}")
        if self.light_selection not in LIGHT_SELECTION:
            raise ValueError(
                f"light_selection must be one of {LIGHT_SELECTION}, "
                f"got {self.light_selection!r}"
            )
        if self.mis != "none" and not self.nee:
            raise ValueError(
                "mis needs nee = true (it weights NEE against BSDF sampling)"
            )
        if self.shadow_roulette and not self.nee:
            raise ValueError("shadow_roulette needs nee = true (it acts on NEE)")

    @property
    def label(self) -> str:
        parts = ["path", self.direction_sampling]
        if self.nee:
            parts.append("nee" if self.mis == "none" else f"nee+mis-{self.mis}")
        if self.scoring != "collision":
            parts.append(self.scoring)
        if self.nee and self.light_selection != "power":
            parts.append(f"lights-by-{self.light_selection}")
        if self.shadow_roulette:
            parts.append("shadow-rr")
        if not self.roulette_reweighting:
            parts.append("unweighted-rr")
        if self.split_weights != "factor":
            parts.append("split-weights-1/n")
        if self.branch_stack != DEFAULT_BRANCH_STACK:
            parts.append(f"stack-{self.branch_stack}")
        return "/".join(parts)


class PathParams(NamedTuple):
    """Traced parameters of the path estimator (a sweep over them compiles once).

    ``shadow`` is used only when the options ask for shadow-ray roulette.
    """

    termination: termination.Termination
    shadow: termination.Termination = termination.NO_SHADOW_ROULETTE


class PathState(NamedTuple):
    key: streams.SampleKey
    origin: jnp.ndarray  # [3] origin of the ray to trace next
    direction: jnp.ndarray  # [3]
    throughput: jnp.ndarray  # [3] weight of the emission found by that ray (w_k incl.)
    nee: jnp.ndarray  # [3] NEE part of the term of the vertex that ray will find
    depth: jnp.ndarray  # int32: index k of that vertex
    pdf_dir: jnp.ndarray  # solid-angle pdf of ``direction`` (0 for the query ray)


def _mis_weight(kind: str, pdf_a, pdf_b):
    """Weight of strategy a against b (both pdfs in the same measure)."""
    if kind == "power":
        pdf_a, pdf_b = pdf_a * pdf_a, pdf_b * pdf_b
    total = pdf_a + pdf_b
    return jnp.where(total > 0.0, pdf_a / jnp.where(total > 0.0, total, 1.0), 0.0)


def _init(options: PathOptions, key, scene, ray: Ray, params: PathParams):
    del scene
    zero = jnp.zeros(3, jnp.float32)
    state = PathState(
        key=key,
        origin=jnp.asarray(ray.origin, jnp.float32),
        direction=jnp.asarray(ray.direction, jnp.float32),
        throughput=jnp.ones(3, jnp.float32),
        nee=zero,
        depth=jnp.zeros((), jnp.int32),
        pdf_dir=jnp.zeros((), jnp.float32),
    )
    if not _splits(params):
        return state
    _check_split_options(options, params)
    return BranchState(state, jnp.zeros((), bool), _empty_stack(options.branch_stack))


def _splits(params: PathParams) -> bool:
    """Whether the policy may split (static): the walk then carries a branch stack."""
    return params.termination.policy.max_factor > 1.0


def _emitted(options: PathOptions, ops, scene, state: PathState, hit):
    """The emission found at x_k by the ray of ``state``, weighted (NEE, MIS)."""
    k = state.depth
    beta = state.throughput
    if not options.nee:
        return beta * hit.emission
    if options.mis == "none":
        return jnp.where(k == 0, 1.0, 0.0) * beta * hit.emission
    pdf_light = ops.emitter_pdf_area(scene, hit, state.origin, options.light_selection)
    cos_light = jnp.abs(dot(hit.normal, state.direction))
    pdf_light_sa = pdf_light * hit.t * hit.t / jnp.maximum(cos_light, 1e-12)
    w_bsdf = jnp.where(
        k == 0, 1.0, _mis_weight(options.mis, state.pdf_dir, pdf_light_sa)
    )
    return w_bsdf * beta * hit.emission


def _direction(options: PathOptions, u, n, albedo):
    """(wi, solid-angle pdf, BSDF weight f cos / pdf) of a direction sampled at a
    vertex of normal ``n``."""
    if options.direction_sampling == "cosine":
        local = warps.sample_cosine_hemisphere(u[:2])
        pdf_dir = warps.cosine_hemisphere_pdf(local[2])
        bsdf_weight = albedo  # (ρ/π) cos / (cos/π)
    else:
        local = warps.sample_uniform_hemisphere(u[:2])
        pdf_dir = warps.uniform_hemisphere_pdf(local[2])
        bsdf_weight = albedo * (2.0 * local[2])  # (ρ/π) cos · 2π
    return to_world(local, n), pdf_dir, bsdf_weight


def _nee(options, ops, scene, params, key, k, point, n, albedo, beta, rr_weight,
         survive):  # fmt: skip
    """Next-event estimation for term k + 1 at x_k: one shadow ray for all the
    lights.  Returns (the NEE term, with ``beta · rr_weight``; rays it traced)."""
    light = ops.sample_emitter(
        scene,
        streams.uniforms(key, k + 1, 1),
        point,
        options.light_selection,
    )
    d = light.point - point
    r2 = dot(d, d)
    wl = d * jnp.where(r2 > 0.0, 1.0 / jnp.sqrt(jnp.where(r2 > 0.0, r2, 1.0)), 0.0)
    cos_x = dot(n, wl)
    cos_y = -dot(light.normal, wl)
    ok = survive & (r2 > 0.0) & (cos_x > 0.0) & (cos_y > 0.0) & (light.pdf_area > 0.0)
    visible = ops.visible(scene, point, light.point)
    geometry = cos_x * cos_y / jnp.where(r2 > 0.0, r2, 1.0)
    pdf_area = jnp.where(light.pdf_area > 0.0, light.pdf_area, 1.0)
    f = albedo / jnp.pi
    nee = beta * rr_weight * f * light.emission * (geometry / pdf_area)
    if options.mis != "none":
        if options.direction_sampling == "cosine":
            pdf_bsdf_sa = cos_x / jnp.pi
        else:
            pdf_bsdf_sa = jnp.float32(0.5 / jnp.pi)
        pdf_light_sa = pdf_area * r2 / jnp.maximum(cos_y, 1e-12)
        nee = nee * _mis_weight(options.mis, pdf_light_sa, pdf_bsdf_sa)
    if options.shadow_roulette:
        # trace the shadow ray with probability P(c), c = the unoccluded
        # contribution; weight a traced one by 1/P (floor > 0: every light with
        # c > 0 is tested)
        c = jnp.where(ok, nee, 0.0)
        shadow = termination.decide(
            params.shadow,
            termination.vertex(k, c, light.point, light.normal, key.query),
            streams.uniforms(key, k + 1, 2)[0],
        )
        p_trace = shadow.factor
        traced = ok & (shadow.count > 0)
        if options.roulette_reweighting:
            nee = nee / jnp.where(traced, p_trace, 1.0)
        nee = jnp.where(traced & visible, 1.0, 0.0) * nee
        return nee, traced.astype(jnp.int32)
    nee = jnp.where(ok & visible, 1.0, 0.0) * nee
    # a shadow ray is traced only where it can matter (as PBRT does): the light
    # faces the point, the point faces the light, the pdf is positive
    return nee, ok.astype(jnp.int32)


def _step(options: PathOptions, state, scene, params: PathParams):
    if _splits(params):
        return _branch_step(options, state, scene, params)
    ops = base.ops(scene)
    hit = ops.intersect(scene, Ray(state.origin, state.direction))
    k = state.depth
    beta = state.throughput

    # --- emission found at x_k -----------------------------------------------------
    term = _emitted(options, ops, scene, state, hit) + state.nee

    # --- sample a direction at x_k (solid-angle pdf) ---------------------------------
    u = streams.uniforms(state.key, k + 1, 0)
    n = hit.normal
    wi, pdf_dir, bsdf_weight = _direction(options, u, n, hit.albedo)
    beta_next = beta * bsdf_weight

    # --- termination: compute term k + 1 or stop -------------------------------------
    decision = termination.decide(
        params.termination,
        termination.vertex(k, beta_next, hit.point, n, state.key.query),
        u[2],
    )
    rr_weight, p = decision.weight, decision.factor
    survive = (decision.count > 0) & hit.valid
    if options.split_weights == "count":
        rr_weight = jnp.where(survive, 1.0, 0.0).astype(jnp.float32)
    if not options.roulette_reweighting:
        rr_weight = jnp.ones_like(rr_weight)
    if options.scoring == "collision":
        out = term
    else:
        certain = (p >= 1.0) | ~hit.valid
        stop_weight = 1.0 / jnp.maximum(1.0 - p, 1e-30)
        if not options.roulette_reweighting:
            stop_weight = 1.0
        out = jnp.where(certain, 1.0, jnp.where(survive, 0.0, stop_weight)) * term

    # --- next-event estimation for term k + 1: one shadow ray for all the lights ----
    rays = jnp.ones((), jnp.int32)
    if options.nee:
        nee, shadow_rays = _nee(
            options, ops, scene, params, state.key, k, hit.point, n, hit.albedo,
            beta, rr_weight, survive,
        )  # fmt: skip
        rays = rays + shadow_rays
    else:
        nee = jnp.zeros(3, jnp.float32)

    new_state = PathState(
        key=state.key,
        origin=ops.spawn(scene, hit.point, n, wi),
        direction=wi,
        throughput=beta_next * rr_weight,
        nee=nee,
        depth=k + 1,
        pdf_dir=pdf_dir,
    )
    output = StepOutput(
        contribution=out,
        depth=k,
        rays=rays,
        done=~survive,
        terminated_by_rr=hit.valid & ~survive & (p > 0.0),
    )
    return new_state, output


# --- splitting: the branch stack ---------------------------------------------------


class BranchStack(NamedTuple):
    """Split vertices whose continuations wait to be walked, last in first out.

    An entry (a *slot*) is one vertex x_k where the walk split, with all of its
    continuations still waiting: ``branch`` is the next one's index j >= 1 (its
    address is ``branch_key(key, k, j)``) and ``left`` how many remain, so a split
    into n takes one slot whatever n.  What a continuation needs to resume there is
    what its direction and NEE are sampled from: x_k, its normal and albedo, the
    throughput with the split's 1/r, k and the parent address.  Entries [0, size)
    are live (capacity C slots).
    """

    point: jnp.ndarray  # [C, 3] x_k
    normal: jnp.ndarray  # [C, 3]
    albedo: jnp.ndarray  # [C, 3]
    throughput: jnp.ndarray  # [C, 3] path throughput at x_k times the split's 1/r
    depth: jnp.ndarray  # int32 [C] k
    seed: jnp.ndarray  # uint32 [C] the seed word of the split vertex's address
    branch: jnp.ndarray  # uint32 [C] j of the next continuation to walk
    left: jnp.ndarray  # int32 [C] continuations still waiting (>= 1 when live)
    size: jnp.ndarray  # int32 []


class BranchState(NamedTuple):
    """The walk of a sample under a policy that may split.

    ``path`` is the branch being walked.  With ``resume`` the step does not use
    ``path``'s ray: it resumes the next continuation of the top slot of ``stack``.
    """

    path: PathState
    resume: jnp.ndarray  # bool []
    stack: BranchStack


def _empty_stack(capacity: int) -> BranchStack:
    z3 = jnp.zeros((capacity, 3), jnp.float32)
    zi = jnp.zeros((capacity,), jnp.int32)
    zu = jnp.zeros((capacity,), jnp.uint32)
    return BranchStack(z3, z3, z3, z3, zi, zu, zu, zi, jnp.zeros((), jnp.int32))


def _check_split_options(options: PathOptions, params: PathParams) -> None:
    if options.scoring != "collision":
        raise ValueError(
            f"scoring = {options.scoring!r} scores a term where the walk ends, which "
            f"a split walk does not define: policy {params.termination.policy.name!r} "
            "may split; use scoring = 'collision'"
        )


def _top(stack: BranchStack, slot):
    """The fields of slot ``slot`` of ``stack`` (the size is dropped)."""
    return jax.tree.map(lambda a: a[slot], stack._replace(size=stack.depth))


def _branch_step(options: PathOptions, state: BranchState, scene, params: PathParams):
    """One step of a walk that may split: trace the current branch's ray (or resume
    the next continuation of the top slot), score, and decide how many
    continuations to make."""
    _check_split_options(options, params)
    ops = base.ops(scene)
    s, stack, resume = state.path, state.stack, state.resume
    capacity = stack.depth.shape[0]
    hit = ops.intersect(scene, Ray(s.origin, s.direction))

    # --- the vertex of this step: the hit, or the continuation resumed -------------
    top = jnp.maximum(stack.size - 1, 0)
    entry = _top(stack, top)
    resumed_key = streams.branch_key(
        dataclasses.replace(s.key, seed=entry.seed), entry.depth, entry.branch
    )
    key = jax.tree.map(lambda a, b: jnp.where(resume, a, b), resumed_key, s.key)
    k = jnp.where(resume, entry.depth, s.depth)
    point = jnp.where(resume, entry.point, hit.point)
    n = jnp.where(resume, entry.normal, hit.normal)
    albedo = jnp.where(resume, entry.albedo, hit.albedo)
    beta = jnp.where(resume, entry.throughput, s.throughput)
    valid = resume | hit.valid
    # a resumed vertex's own term was scored by the branch that found it
    term = jnp.where(resume, 0.0, _emitted(options, ops, scene, s, hit) + s.nee)

    # --- sample this continuation's direction (its own address) -------------------
    u = streams.uniforms(key, k + 1, 0)
    wi, pdf_dir, bsdf_weight = _direction(options, u, n, albedo)

    # --- continuations of a fresh vertex: a split needs one free slot --------------
    # The policy sees the expected BSDF weight (throughput · albedo), not this
    # continuation's: the count must not depend on the direction of one
    # continuation, or the others would be weighted by it (a bias).  At a full
    # stack the factor is cut to r' = min(r, 1).
    decision = termination.decide(
        params.termination,
        termination.vertex(k, beta * albedo, point, n, key.query),
        u[2],
        limit=jnp.where(
            stack.size >= capacity, 1.0, params.termination.policy.max_factor
        ),
    )
    count, weight, r = decision.count, decision.weight, decision.factor
    if options.split_weights == "count":
        weight = jnp.where(count > 0, 1.0 / jnp.maximum(count, 1), 0.0)
        weight = weight.astype(jnp.float32)
    if not options.roulette_reweighting:
        weight = jnp.ones_like(weight)
    count = jnp.where(resume, 1, count)
    weight = jnp.where(resume, 1.0, weight)  # a resumed entry carries its weight
    survive = (count > 0) & valid

    # --- next-event estimation for term k + 1 of this continuation ------------------
    rays = jnp.where(resume, 0, 1).astype(jnp.int32)
    if options.nee:
        nee, shadow_rays = _nee(
            options, ops, scene, params, key, k, point, n, albedo, beta, weight,
            survive,
        )  # fmt: skip
        rays = rays + shadow_rays
    else:
        nee = jnp.zeros(3, jnp.float32)

    # --- one slot changes: a split writes its entry, a resume advances the top -----
    push = survive & (count > 1)
    slot = jnp.arange(capacity, dtype=jnp.int32)
    new = push & (slot == stack.size)
    advance = resume & (slot == top)

    def put(value, old):
        mask = new.reshape(new.shape + (1,) * (jnp.ndim(old) - 1))
        return jnp.where(mask, value, old)

    size = (
        stack.size
        + push.astype(jnp.int32)
        - (resume & (entry.left <= 1)).astype(jnp.int32)
    )
    stack = BranchStack(
        point=put(point, stack.point),
        normal=put(n, stack.normal),
        albedo=put(albedo, stack.albedo),
        throughput=put(beta * weight, stack.throughput),
        depth=put(k, stack.depth),
        seed=put(key.seed, stack.seed),
        branch=jnp.where(new, jnp.uint32(1), stack.branch + advance.astype(jnp.uint32)),
        left=jnp.where(new, count - 1, stack.left - advance.astype(jnp.int32)),
        size=size,
    )
    # --- end of a branch: resume the next continuation, or end the sample ---------
    pop = ~survive & (size > 0)
    path_state = PathState(
        key=key,
        origin=ops.spawn(scene, point, n, wi),
        direction=wi,
        throughput=beta * bsdf_weight * weight,
        nee=nee,
        depth=k + 1,
        pdf_dir=pdf_dir,
    )
    output = StepOutput(
        contribution=term,
        depth=k,
        rays=rays,
        done=~survive & ~pop,
        terminated_by_rr=hit.valid & ~resume & ~survive & (r > 0.0),
        # a resumed continuation starts from a vertex already counted
        vertices=(~resume).astype(jnp.int32),
    )
    return BranchState(path_state, pop, stack), output


@functools.cache
def build(options: PathOptions = PathOptions()) -> Estimator:
    """The path estimator for ``options`` (memoised: equal options, same functions).

    ``params`` is a :class:`PathParams`; the scene may be any registered scene type.
    """
    return Estimator(
        name=options.label,
        options=options,
        init=functools.partial(_init, options),
        step=functools.partial(_step, options),
    )


# --- host side: the settings of configs and the CLI --------------------------------


@dataclass(frozen=True)
class PathConfig(EstimatorConfig):
    """The path estimator's settings, as configs (``estimator = "path"``, the
    default) and ``mcrender render`` take them.  Shadow-ray roulette is a
    termination policy of the shadow ray (:mod:`mcrender.termination.shadow`), set
    with ``shadow_roulette = true`` and its keys ``shadow_threshold`` and
    ``shadow_floor``."""

    name = "path"
    summary = "path tracing: one random walk, directional sampling, optional NEE/MIS"
    COLUMNS = ("estimator", "direction_sampling", "nee", "mis", "scoring",
               "light_selection", "shadow_threshold", "shadow_floor")  # fmt: skip

    direction_sampling: str = schema.setting(
        schema.Choice(DIRECTION_SAMPLING), "direction sampling at each vertex",
        default="cosine",
    )  # fmt: skip
    nee: bool = schema.setting(
        schema.Boolean(), "next-event estimation (one shadow ray for all the lights)",
        default=False,
    )  # fmt: skip
    mis: str = schema.setting(
        schema.Choice(MIS), "MIS of NEE against BSDF sampling (needs nee)",
        default="none",
    )  # fmt: skip
    scoring: str = schema.setting(
        schema.Choice(SCORING), "score every vertex, or only where the walk ends",
        default="collision",
    )  # fmt: skip
    light_selection: str = schema.setting(
        schema.Choice(LIGHT_SELECTION), "how NEE picks a light", default="power"
    )
    shadow_roulette: bool = schema.setting(
        schema.Boolean(), "roulette on NEE shadow rays (needs nee)", default=False
    )
    #: the shadow-ray policy's settings (keys ``shadow_*``) when shadow_roulette
    shadow: termination.ShadowRouletteConfig | None = None

    def __post_init__(self):
        if self.mis != "none" and not self.nee:
            raise schema.SettingError(
                "mis", "needs nee = true (MIS weights NEE against BSDF sampling)"
            )
        if self.shadow_roulette and not self.nee:
            raise schema.SettingError(
                "shadow_roulette", "needs nee = true (it acts on the shadow ray)"
            )
        if self.shadow_roulette and self.shadow is None:
            raise schema.SettingError(
                "shadow_threshold", "missing (shadow roulette needs a threshold)"
            )

    SHADOW_PREFIX: ClassVar[str] = "shadow_"

    @classmethod
    def documented_settings(cls):
        shadow = schema.settings_fields(termination.ShadowRouletteConfig)
        return super().documented_settings() + [
            (cls.SHADOW_PREFIX + f.name, f) for f in shadow
        ]

    @classmethod
    def keys(cls) -> set[str]:
        return schema.config_keys(cls) | termination.ShadowRouletteConfig.keys(
            cls.SHADOW_PREFIX
        )

    @classmethod
    def parse(cls, table, checker, key):
        shadow_keys = termination.ShadowRouletteConfig.keys(cls.SHADOW_PREFIX)
        own = {k: v for k, v in table.items() if k not in shadow_keys}
        where = f"{key}.shadow_roulette"
        on = checker.boolean(own.get("shadow_roulette", False), where)
        shadow = None
        if on:
            if own.get("nee") is not True:
                checker.fail(where, "needs nee = true (it acts on the shadow ray)")
            shadow = schema.parse(
                termination.ShadowRouletteConfig, table, checker, key,
                cls.SHADOW_PREFIX,
            )  # fmt: skip
        else:
            for k in sorted(shadow_keys & set(table)):
                checker.fail(f"{key}.{k}", "needs shadow_roulette = true")
        return schema.parse(cls, own, checker, key, shadow=shadow)

    # shadow roulette on the command line: on when --shadow-threshold is given
    @classmethod
    def add_arguments(cls, parser, seen, defaults=None) -> None:
        seen.add("shadow_roulette")
        schema.add_arguments(parser, cls, defaults=defaults, seen=seen)
        schema.add_arguments(
            parser, termination.ShadowRouletteConfig, cls.SHADOW_PREFIX, seen=seen
        )

    @classmethod
    def from_arguments(cls, args, defaults=None):
        names = {f.name for f in schema.settings_fields(cls)}
        own = {k: v for k, v in (defaults or {}).items() if k in names}
        on = getattr(args, "shadow_threshold", None) is not None
        shadow = None
        if on:
            shadow = schema.from_arguments(
                termination.ShadowRouletteConfig, args, cls.SHADOW_PREFIX
            )
        elif getattr(args, "shadow_floor", None) is not None:
            raise ValueError("--shadow-floor needs --shadow-threshold")
        settings = schema.from_arguments(
            cls, _Flags(args, shadow_roulette=False), defaults=own
        )
        if on and not settings.nee:
            raise ValueError("--shadow-threshold needs --nee (it acts on shadow rays)")
        return dataclasses.replace(settings, shadow_roulette=on, shadow=shadow)

    @classmethod
    def argument_names(cls) -> set[str]:
        return (schema.argument_names(cls) - {"shadow_roulette"}) | (
            schema.argument_names(termination.ShadowRouletteConfig, cls.SHADOW_PREFIX)
        )

    def to_table(self) -> dict:
        table = schema.to_table(self)
        if self.shadow is not None:
            table.update(schema.to_table(self.shadow, self.SHADOW_PREFIX))
        return table

    def options(self) -> PathOptions:
        return PathOptions(
            direction_sampling=self.direction_sampling,
            nee=self.nee,
            scoring=self.scoring,
            mis=self.mis,
            light_selection=self.light_selection,
            shadow_roulette=self.shadow_roulette,
        )

    def build(self, policy: termination.Termination):
        shadow = (
            self.shadow.build() if self.shadow is not None
            else termination.NO_SHADOW_ROULETTE
        )  # fmt: skip
        return build(self.options()), PathParams(policy, shadow)

    @property
    def label(self) -> str:
        label = self.options().label
        return label if self.shadow is None else label + self.shadow.label

    @property
    def variant(self) -> str:
        return self.options().label

    def columns(self) -> dict:
        shadow = {} if self.shadow is None else self.shadow.columns()
        return {
            "estimator": self.options().label,
            "direction_sampling": self.direction_sampling,
            "nee": self.nee,
            "mis": self.mis,
            "scoring": self.scoring,
            "light_selection": self.light_selection,
            "shadow_threshold": shadow.get("shadow_threshold"),
            "shadow_floor": shadow.get("shadow_floor"),
        }

    def term_cost(self, k: int) -> float:
        """The walk up to vertex k (1 + k rays); with NEE the k-th term comes from
        the shadow ray at vertex k - 1 (1 + (k - 1) + k rays)."""
        return float(2 * k) if self.nee and k > 0 else float(1 + k)

    def moments(self, scene, policy, in_cap):
        """The sphere scenes' closed forms (:func:`analytic.estimator_moments`):
        without MIS or shadow roulette, for policies with a survival sequence."""
        from mcrender.scenes import analytic

        if (
            self.mis != "none"
            or self.shadow_roulette
            or not isinstance(scene, analytic.SphereScene)
        ):
            return None
        rho = float(luminance(np.asarray(scene.albedo, np.float64)))
        survival = policy.survival(rho, self.direction_sampling == "cosine")
        if survival is None:
            return None
        try:
            return analytic.estimator_moments(
                scene, survival, self.direction_sampling, self.nee, self.scoring,
                in_cap,
            )  # fmt: skip
        except ValueError:
            return None


class _Flags:
    """Parsed flags with some values replaced (argparse namespaces are shared)."""

    def __init__(self, args, **values):
        self._args, self._values = args, values

    def __getattr__(self, name):
        if name in self._values:
            return self._values[name]
        return getattr(self._args, name)
