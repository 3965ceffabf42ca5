"""The termination-policy interface: how many continuations a walk makes at a vertex.

A policy is two values, in the manner of optax's ``GradientTransformation``:

* :class:`TerminationPolicy`: a small value of *pure functions*, captured by jitted
  code and never traced.  ``factor(params, vertex)`` returns r >= 0, the expected
  number of continuations of the walk at ``vertex``:

      r = 0       stop (truncation),
      0 < r < 1   Russian roulette: go on with probability r, weight 1/r,
      r = 1       go on, weight 1,
      r > 1       splitting: floor(r) or floor(r) + 1 continuations (E = r), each 1/r.

  So E[count · weight] = 1 wherever r > 0: every policy is unbiased where it does not
  truncate (Arvo & Kirk 1990).  ``max_factor`` is a static bound on r: 1 for
  roulette, larger only for policies that split, which a walk must support (a walk
  without a branch stack refuses them).
* a **params** pytree of arrays (q, a start depth, a learned cache...): the traced
  part, so a sweep over a policy's params reuses one compiled program.

:class:`Termination` binds the two into one pytree whose *static* part is the policy
(its treedef) and whose leaves are the params, so estimators take it as part of their
traced parameters: the same policy with other params hits the jit cache, another
policy compiles its own program.

The host side of a policy (its settings for configs and the CLI, label, result
columns, closed-form hooks) is a :class:`PolicyConfig`, registered by name in
:mod:`mcrender.plugins`.

References:
    J. Arvo, D. Kirk. Particle Transport and Image Synthesis. SIGGRAPH 1990.
    M. Pharr, W. Jakob, G. Humphreys. PBRT, 4th ed., §13.1.
"""

from __future__ import annotations

import abc
import dataclasses
from collections.abc import Callable
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcrender import schema

__all__ = [
    "Vertex",
    "vertex",
    "Decision",
    "TerminationPolicy",
    "Termination",
    "bind",
    "decide",
    "survival_probability",
    "describe",
    "require_single",
    "PolicyConfig",
    "concrete",
]


class Vertex(NamedTuple):
    """What the walk knows at a vertex when it decides whether to go on.

    ``throughput`` is the weight a continuation would carry: the path throughput
    including the BSDF weight of the bounce about to be taken and the earlier
    termination weights (for a shadow-ray decision: the unoccluded contribution).
    ``point`` and ``normal`` locate the vertex (zeros where the walk has none, as in
    the per-term estimators), for policies that learn per region of the scene.
    ``query`` is the walk's query (the pixel of an image: the ``query`` word of its
    sample's address, 0 where the walk does not say), for policies that normalise
    by the query's own estimate (EARS, ADRRS).  A factor may depend on anything the
    walk knows before its decision, never on the sample's future.
    """

    depth: jax.Array  # int32 []: k, the decision is whether to compute term k + 1
    throughput: jax.Array  # [3]
    point: jax.Array  # [3]
    normal: jax.Array  # [3]
    query: jax.Array  # uint32 []: the query (pixel) of the walk


def vertex(depth, throughput, point=None, normal=None, query=None) -> Vertex:
    """A :class:`Vertex`; ``point`` and ``normal`` default to zeros, ``query`` to 0."""
    zero = jnp.zeros(3, jnp.float32)
    return Vertex(
        depth=depth,
        throughput=throughput,
        point=zero if point is None else point,
        normal=zero if normal is None else normal,
        query=jnp.zeros((), jnp.uint32) if query is None else query,
    )


class Decision(NamedTuple):
    """The outcome of one decision, drawn from one uniform."""

    count: jax.Array  # int32 []: continuations (0 stop, 1 go on, > 1 split)
    weight: jax.Array  # float32 []: weight of each continuation, 1/factor (0 if r = 0)
    factor: jax.Array  # float32 []: r = E[count] (the survival probability if <= 1)


FactorFn = Callable[[Any, Vertex], jax.Array]


class TerminationPolicy(NamedTuple):
    """A policy's pure functions (hashable: captured by jitted code, never traced).

    Attributes:
        name: the registered name.
        factor: ``(params, vertex) -> r``, float32 [] >= 0 (see the module doc).
        max_factor: static bound of r (1: roulette and truncation only).
        describe: ``(params) -> str``, a readable description of concrete params.
    """

    name: str
    factor: FactorFn
    max_factor: float = 1.0
    describe: Callable[[Any], str] | None = None


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Termination:
    """A policy bound to its params: a pytree whose treedef holds the policy."""

    policy: TerminationPolicy = dataclasses.field(metadata={"static": True})
    params: Any


def bind(policy: TerminationPolicy, params) -> Termination:
    """``Termination(policy, params)``."""
    return Termination(policy, params)


def survival_probability(termination: Termination, throughput, depth, point=None,
                         normal=None, query=None):  # fmt: skip
    """r at a vertex of depth ``depth`` with ``throughput`` (float32)."""
    v = vertex(depth, throughput, point, normal, query)
    return jnp.asarray(
        termination.policy.factor(termination.params, v), jnp.float32
    ).astype(jnp.float32)


def decide(termination: Termination, v: Vertex, u, limit=None) -> Decision:
    """The continuations at vertex ``v`` from one uniform ``u`` in [0, 1).

    ``count = floor(r) + [u < r - floor(r)]`` so E[count] = r, and each continuation
    weighs 1/r: E[count · weight] = 1 wherever r > 0.  For a policy with
    ``max_factor <= 1`` this is ``count = [u < r]``.

    ``limit`` (traced, >= 1), when given, caps the factor: r' = min(r, limit), and the
    decision is drawn for r' (weight 1/r').  The path walk passes 1 when its branch
    stack is full (no split then) and ``max_factor`` otherwise: E[count · weight] is
    still 1, so bounding the stack this way is unbiased (only the variance changes).
    """
    r = jnp.asarray(termination.policy.factor(termination.params, v), jnp.float32)
    if limit is not None and termination.policy.max_factor > 1.0:
        r = jnp.minimum(r, jnp.asarray(limit, jnp.float32))
    if termination.policy.max_factor <= 1.0:
        count = (u < r).astype(jnp.int32)
    else:
        whole = jnp.floor(r)
        count = (whole + (u < r - whole)).astype(jnp.int32)
    weight = jnp.where(r > 0.0, 1.0 / jnp.where(r > 0.0, r, 1.0), 0.0)
    return Decision(count=count, weight=weight, factor=r)


def require_single(termination: Termination, walk: str) -> None:
    """Raise (at trace time) if the policy may split: ``walk`` has no branch stack."""
    if termination.policy.max_factor > 1.0:
        raise ValueError(
            f"{walk} makes at most one continuation per vertex; policy "
            f"{termination.policy.name!r} may split (max_factor "
            f"{termination.policy.max_factor:g}); the path estimator has a branch "
            "stack and supports it"
        )


def describe(termination: Termination) -> str:
    """Readable one-line description of a policy with concrete params."""
    if termination.policy.describe is None:
        return termination.policy.name
    return termination.policy.describe(termination.params)


# --- the host side ------------------------------------------------------------------


def concrete(value):
    """The value as a NumPy scalar, or None when it is traced (a traced value cannot
    be checked at build time; configs and the CLI check every value they pass)."""
    if isinstance(value, jax.core.Tracer):
        return None
    arr = np.asarray(value)
    return arr if arr.ndim == 0 else None


def param(value, dtype):
    """``value`` as a parameter of ``dtype``: a host number (Python or NumPy) as a
    NumPy scalar, a JAX array or traced value through ``jnp.asarray``.  The kernels
    see the same shapes and dtypes either way; a host number just costs no device
    operation (the first eager one of a process dispatches, and compiles, a
    conversion: 0.02 s of a start)."""
    if isinstance(value, jax.Array):
        return jnp.asarray(value, dtype)
    return np.asarray(value, dtype)


@dataclasses.dataclass(frozen=True)
class PolicyConfig(schema.PluginSettings, abc.ABC):
    """Host side of a termination policy: its settings and what the hosts read.

    A subclass is a frozen dataclass whose fields are declared with
    :func:`mcrender.schema.setting`: configs (``termination = NAME`` and the fields
    as keys of the estimator entry) and the CLI (one flag per field) parse and
    validate them from that one declaration.  Hosts never branch on a policy's name:
    they read the hooks below.
    """

    #: registered name (the config's ``termination = ...``)
    name: ClassVar[str] = ""
    #: one line for ``--help`` and the README
    summary: ClassVar[str] = ""
    #: the setting a variance-against-parameter plot sweeps (``"q"``), if any
    swept: ClassVar[str | None] = None

    @abc.abstractmethod
    def build(self) -> Termination:
        """The traced policy (raises ValueError on values outside their domain)."""

    @property
    @abc.abstractmethod
    def label(self) -> str:
        """Short description of these settings (appended to the estimator's label)."""

    @property
    def variant(self) -> str:
        """The label without the swept setting: one series of a sweep's plot."""
        return self.label

    def columns(self) -> dict:
        """Result columns of a row run with these settings (declared in ``COLUMNS``)."""
        return {}

    #: the result columns this policy may fill (the union over policies is the CSV's)
    COLUMNS: ClassVar[tuple[str, ...]] = ()

    @property
    def truncation_depth(self) -> int | None:
        """N where the policy computes exactly L_0 … L_N (a known bias), else None."""
        return None

    @property
    def unbiased(self) -> bool:
        """True where E[count · weight] = 1 at every vertex (no truncation)."""
        return self.truncation_depth is None

    @property
    def sweep_value(self) -> float | None:
        """The value of the swept setting (``swept``), for plots."""
        return None if self.swept is None else getattr(self, self.swept)

    def survival(
        self, albedo: float, deterministic_throughput: bool, length: int = 512
    ) -> np.ndarray | None:
        """Closed-form hook: the survival probabilities p_0 … p_{length-1} of a walk
        whose throughput is ``albedo``^k times its earlier weights (the sphere
        scenes); ``deterministic_throughput`` is False where the BSDF weight varies
        per sample (uniform sampling).  None where the policy has no such sequence
        (the analytic moments then report nothing)."""
        return None

    def describe(self) -> str:
        return describe(self.build())

    def trained(
        self, estimator_settings, scene, rays, seed: int, record_depth: int = 8,
        on_progress=None,
    ) -> Termination:  # fmt: skip
        """The traced policy for a run on ``scene`` with query ``rays`` (a Ray or
        the image's Camera): :meth:`build` here; a learned policy (EARS, ADRRS)
        trains its cache first, at addresses disjoint from the run's."""
        del estimator_settings, scene, rays, seed, record_depth, on_progress
        return self.build()
