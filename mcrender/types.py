"""Core containers and the one estimator interface every harness sees.

All containers are ``NamedTuple`` pytrees: immutable, unpack in loop carries, need no
registration.  Host-side options are frozen dataclasses (hashable, never traced).
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol

import jax

Array = jax.Array

__all__ = [
    "LUMINANCE",
    "luminance",
    "Array",
    "Ray",
    "Hit",
    "EmitterSample",
    "StepOutput",
    "EstimatorInfo",
    "WalkInit",
    "WalkStep",
    "Estimator",
]

#: Rec. 709 / sRGB-primaries luminance weights of linear RGB: the scalar statistic of
#: the harness, light selection by power, shadow-ray roulette and the image tests.
LUMINANCE = (0.2126, 0.7152, 0.0722)


def luminance(rgb):
    """Luminance of linear RGB [..., 3] (jax or numpy), written out element-wise."""
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    return LUMINANCE[0] * r + LUMINANCE[1] * g + LUMINANCE[2] * b


class Ray(NamedTuple):
    """A ray ``origin + t * direction``; ``direction`` has unit length."""

    origin: Array  # [..., 3]
    direction: Array  # [..., 3]


class Hit(NamedTuple):
    """The first surface point seen along a ray.

    ``normal`` is the geometric normal turned to face the ray's origin (the side the
    light leaves from); ``emission`` is the radiance emitted from ``point`` towards the
    ray's origin (zero on the back of a one-sided emitter).
    """

    valid: Array  # bool []
    t: Array  # []
    point: Array  # [3]
    normal: Array  # [3]
    albedo: Array  # [3] Lambertian reflectance
    emission: Array  # [3] radiance towards the ray origin
    prim: Array  # int32 [] primitive id (-1 where none)


class EmitterSample(NamedTuple):
    """A point sampled on the emitters, with its density in the *area* measure.

    ``pdf_area`` already includes the probability of choosing the emitter (one shadow
    ray for all the lights).
    """

    point: Array  # [3]
    normal: Array  # [3] emitting side
    emission: Array  # [3] radiance leaving along the normal side
    pdf_area: Array  # []
    prim: Array  # int32 []


class StepOutput(NamedTuple):
    """What one step of a walk hands to the harness."""

    contribution: Array  # [3] part of the estimate that belongs to term L_depth
    depth: Array  # int32 [] the term index k the contribution belongs to
    rays: Array  # int32 [] rays traced by this step (extension + shadow)
    done: Array  # bool [] the walk ended with this step
    terminated_by_rr: Array  # bool [] the walk ended by a roulette decision
    #: int32 [] vertices this step adds to the sample, for a walk whose steps are not
    #: one bounce each (a split walk: a step that resumes a waiting continuation adds
    #: none); the sample's path_length is then their sum minus one, summed over all
    #: its branches.  None: one per step, and path_length is the last step's depth.
    vertices: Array | None = None


class EstimatorInfo(NamedTuple):
    """Per-sample diagnostics of one estimate.

    ``per_bounce[k]`` is the part of the estimate that belongs to L_k; with roulette the
    walk is unbounded and the last row gathers every deeper term, so that
    ``estimate == per_bounce.sum(0)``.
    """

    per_bounce: Array  # [max_depth, 3]
    path_length: Array  # int32 [] number of bounces (vertices after the first)
    terminated_by_rr: Array  # bool []
    rays: Array  # int32 [] rays traced (query/camera, extension and shadow rays)


class WalkInit(Protocol):
    def __call__(self, key: Any, scene: Any, ray: Ray, params: Any) -> Any: ...


class WalkStep(Protocol):
    def __call__(
        self, state: Any, scene: Any, params: Any
    ) -> tuple[Any, StepOutput]: ...


class Estimator(NamedTuple):
    """An estimator as a resumable walk: ``init`` then ``step`` until ``done``.

    Every estimator (path tracing, per-term area estimators, ...) is written as a pure
    walk so that a harness can run it either one sample at a time (``vmap`` of a
    ``while_loop``, see :func:`mcrender.estimators.sample`) or with *path
    regeneration* (a lane whose walk ends starts the next sample), which keeps all
    lanes busy.  Both layouts give the same value for the same address (to float32
    rounding: XLA may contract a product and a sum into one FMA in one program and
    not in another).

    ``init(key, scene, ray, params)`` is cheap (no ray is traced); each ``step`` traces
    the rays of one vertex.  ``options`` is the hashable build-time configuration.
    """

    name: str
    options: Any
    init: WalkInit
    step: WalkStep
