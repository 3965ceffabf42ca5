"""A small Cornell box image job for harness tests: (estimator, scene, rays, params)."""

from __future__ import annotations

import numpy as np

from mcrender import termination
from mcrender.estimators import path
from mcrender.estimators.camera import through_camera
from mcrender.scenes import mesh
from mcrender.types import Ray


def cornell_case(size: int, nee: bool = True):
    """The built-in Cornell box at ``size`` x ``size``, path tracing through its
    camera, throughput roulette from bounce 2 (the query rays are unused: the
    camera makes them)."""
    loaded = mesh.load("cornell-box")
    cam = loaded.camera.with_resolution(size, size)
    est = through_camera(path.build(path.PathOptions(nee=nee)), cam)
    params = path.PathParams(termination.ThroughputRoulette(2, 0.95))
    q = size * size
    rays = Ray(np.zeros((q, 3), np.float32), np.zeros((q, 3), np.float32))
    return est, loaded.scene, rays, params
