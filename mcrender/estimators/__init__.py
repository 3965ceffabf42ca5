"""Estimators as resumable walks, their host-side settings, and the single-sample
runner.

Each estimator module holds the walk (``build(options) -> Estimator``) and its
settings for configs (an :class:`~mcrender.estimators.base.EstimatorConfig`);
``BUILTIN`` lists the package's own by registered name (:mod:`mcrender.plugins`
adds the entry points').
"""

from mcrender.estimators import area, base, path
from mcrender.estimators.area import AreaConfig
from mcrender.estimators.base import EstimatorConfig
from mcrender.estimators.core import sample
from mcrender.estimators.path import PathConfig, PathOptions, PathParams

__all__ = [
    "area", "base", "path", "sample", "PathOptions", "PathParams", "PathConfig",
    "AreaConfig", "EstimatorConfig", "BUILTIN",
]  # fmt: skip

BUILTIN = {c.name: c for c in (PathConfig, AreaConfig)}
