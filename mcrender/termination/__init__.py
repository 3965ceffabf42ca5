"""Termination policies: how many continuations a walk makes at each vertex.

:mod:`~mcrender.termination.base` defines the interface (a policy's pure functions
plus a params pytree, bound into one :class:`Termination`); each other module is one
policy with its library constructor and its host-side settings:

========================  =====================  =================================
module                    constructor            config ``termination = ...``
========================  =====================  =================================
:mod:`.fixed`             ``FixedDepth(N)``      ``"fixed"`` (``depth``)
:mod:`.roulette`          ``RussianRoulette``    ``"roulette"`` (``q``, ``start_depth``)
:mod:`.throughput`        ``ThroughputRoulette`` ``"throughput"`` (``start_depth``,
                                                 ``max_survival``)
:mod:`.split`             ``Split``              ``"split"`` (``factor``,
                                                 ``start_depth``, ``max_depth``)
:mod:`.split`             ``PerDepth``           ``"per-depth"`` (``factors``)
:mod:`.ears`              ``EARS(cache)``        ``"ears"`` (cache and training
                                                 settings, ``r_min``, ``r_max``)
:mod:`.ears`              ``ADRRS(cache)``       ``"adrrs"`` (the same, ``window``)
:mod:`.shadow`            ``shadow_roulette``    path estimator's ``shadow_roulette``
========================  =====================  =================================

``split`` and ``per-depth`` may split (factor r > 1), and ``ears`` and ``adrrs`` with
r_max > 1: only the path estimator, which has a branch stack, takes them.  ``ears``
and ``adrrs`` learn a cache (:mod:`.cache`, trained by :mod:`.training` through
their config's ``trained``); built untrained they are throughput roulette.

Because a policy's params are traced, a sweep over q, N0, N or a cap reuses one
compiled program per policy.  Writing a new one: see "Extending mcrender" in the
README (one module of your own, registered through an entry point).
"""

from mcrender.termination import (
    base,
    cache,
    ears,
    fixed,
    roulette,
    shadow,
    split,
    throughput,
    training,
)
from mcrender.termination.base import (
    Decision,
    PolicyConfig,
    Termination,
    TerminationPolicy,
    Vertex,
    bind,
    decide,
    describe,
    require_single,
    survival_probability,
    vertex,
)
from mcrender.termination.ears import ADRRS, EARS, AdrrsConfig, EarsConfig
from mcrender.termination.fixed import FixedDepth, FixedDepthConfig
from mcrender.termination.roulette import RouletteConfig, RussianRoulette
from mcrender.termination.shadow import (
    NO_SHADOW_ROULETTE,
    ShadowRouletteConfig,
    shadow_probability,
    shadow_roulette,
)
from mcrender.termination.split import PerDepth, PerDepthConfig, Split, SplitConfig
from mcrender.termination.throughput import ThroughputConfig, ThroughputRoulette

__all__ = [
    "base", "cache", "ears", "fixed", "roulette", "shadow", "split", "throughput",
    "training",
    "Decision", "PolicyConfig", "Termination", "TerminationPolicy", "Vertex",
    "bind", "decide", "describe", "require_single", "survival_probability", "vertex",
    "FixedDepth", "FixedDepthConfig", "RussianRoulette", "RouletteConfig",
    "ThroughputRoulette", "ThroughputConfig", "shadow_roulette",
    "shadow_probability", "NO_SHADOW_ROULETTE", "ShadowRouletteConfig",
    "Split", "SplitConfig", "PerDepth", "PerDepthConfig",
    "EARS", "EarsConfig", "ADRRS", "AdrrsConfig",
    "BUILTIN",
]  # fmt: skip

#: The package's own policies, by registered name (mcrender.plugins adds the entry
#: points'); shadow-ray roulette is a setting of the path estimator, not a
#: ``termination = ...`` choice.
BUILTIN = {
    c.name: c
    for c in (
        FixedDepthConfig, RouletteConfig, ThroughputConfig, SplitConfig,
        PerDepthConfig, EarsConfig, AdrrsConfig,
    )
}  # fmt: skip
