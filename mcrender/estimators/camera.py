"""Estimators seen through a camera: the query is a pixel, the ray is jittered in it.

:func:`through_camera` wraps any estimator so that its query ``q`` is pixel ``q`` of the
camera's image: each sample draws a uniform offset in the pixel from the stream address
(seed, pixel, sample, bounce 0), so the pixel value is the box-filtered mean radiance
over the pixel footprint, and the wrapped estimator's own bounces use bounces >= 1.
"""

from __future__ import annotations

import functools

from mcrender.sampling import streams
from mcrender.scenes import camera as camera_lib
from mcrender.types import Estimator

__all__ = ["through_camera"]


def _init(estimator: Estimator, cam, key, scene, ray, params):
    del ray
    u = streams.uniforms(key, 0, 0)
    primary = camera_lib.ray(cam, key.query, u[:2])
    return estimator.init(key, scene, primary, params)


@functools.cache
def through_camera(estimator: Estimator, cam) -> Estimator:
    """``estimator`` with pixel queries of camera ``cam`` (memoised: compiles once)."""
    return Estimator(
        name=f"{estimator.name}@camera",
        options=(estimator.options, cam),
        init=functools.partial(_init, estimator, cam),
        step=estimator.step,
    )
