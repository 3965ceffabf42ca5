"""Estimators as resumable walks, and the single-sample runner."""

from mcrender.estimators import area, path, registry
from mcrender.estimators.core import sample
from mcrender.estimators.path import PathOptions, PathParams

__all__ = ["area", "path", "registry", "sample", "PathOptions", "PathParams"]
