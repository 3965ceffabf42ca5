"""Render an image: each pixel a query of the harness, box-filtered, with variance."""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from mcrender.estimators.camera import through_camera
from mcrender.stats import harness, moments
from mcrender.types import Estimator, Ray

__all__ = ["Image", "render"]


class Image(NamedTuple):
    """A rendered image and its per-pixel statistics (float64, [H, W, 3])."""

    rgb: np.ndarray  # mean radiance over the pixel
    variance: np.ndarray  # per-sample variance of the pixel estimator
    stderr: np.ndarray  # standard error of ``rgb``
    spp: int
    seconds: float  # compilation excluded
    compile_seconds: float
    rays_per_sample: float
    path_length: float
    result: harness.RunResult
    rays_map: np.ndarray  # [H, W] mean rays per sample of each pixel
    stderr_y: np.ndarray  # [H, W] standard error of the pixel luminance
    #: [H, W] samples each pixel holds (int64): ``spp`` everywhere in a complete
    #: image; in a partial one (a time limit) nearly equal counts, ``spp`` the fewest
    samples: np.ndarray
    #: the samples per pixel asked for, when the image is partial; 0 if complete
    asked: int = 0

    @property
    def partial(self) -> bool:
        """True for an image stopped at its time limit (fewer samples than asked)."""
        return self.asked > 0

    @property
    def paths_per_second(self) -> float:
        return float(np.sum(self.samples)) / self.seconds

    @property
    def rays_per_second(self) -> float:
        return self.paths_per_second * self.rays_per_sample


def render(
    estimator: Estimator,
    scene,
    cam,
    params,
    spp: int,
    seed: int = 0,
    on_chunk: Callable[[int], None] | None = None,
    chunk: int = harness.DEFAULT_CHUNK,
    lanes: int = harness.DEFAULT_LANES,
    record_depth: int = 1,
    stream=None,
    replicates: int = 0,
) -> Image:
    """Render ``spp`` samples per pixel of camera ``cam`` (a :class:`Camera`).

    ``record_depth`` > 1 keeps per-pixel statistics of each term L_k in
    ``image.result.per_bounce`` ([pixels, K, 4]).  ``stream`` and ``replicates``
    choose the sampler (:func:`mcrender.stats.harness.run`; the stream is given the
    resolution, :meth:`~mcrender.sampling.streams.Stream.for_image`): with R >= 2
    replicates, ``spp`` = R × N and each pixel's error bar is the spread of its R
    replicate means; ``variance`` is then N times the variance of a replicate mean
    (the per-sample variance independent samples would need for that error).

    In a partial harness session (a time limit, :class:`harness.Session`) the image
    may come back partial: each pixel's statistics are those of the samples it holds
    (``samples``; the grid takes samples of every pixel before more of any, so the
    counts are nearly equal), ``spp`` the fewest and ``asked`` the ``spp`` asked.
    """
    if replicates and spp % replicates:
        raise ValueError(f"spp = {spp} is not a multiple of replicates = {replicates}")
    width, height = cam.width, cam.height
    if stream is not None:  # a screen-space stream learns where each pixel lies
        stream = stream.for_image(width, height)
    queries = Ray(
        np.zeros((width * height, 3), np.float32),
        np.zeros((width * height, 3), np.float32),
    )
    result = harness.run(
        through_camera(estimator, cam), scene, queries, params,
        spp // replicates if replicates else spp, seed=seed,
        record_depth=record_depth, chunk=chunk, lanes=lanes, on_chunk=on_chunk,
        stream=stream, replicates=replicates,
    )  # fmt: skip
    scale = result.points if result.replicates else 1
    held = np.asarray(result.estimate.count[:, 0], np.float64) * scale
    rgb_m = moments.Moments(*(np.asarray(f)[:, :3] for f in result.estimate))
    shape = (height, width, 3)
    rays = moments.reduce(result.rays, axis=0)
    length = moments.reduce(result.path_length, axis=0)
    return Image(
        rgb=np.asarray(rgb_m.mean).reshape(shape),
        variance=(np.asarray(moments.variance(rgb_m)) * scale).reshape(shape),
        stderr=np.asarray(moments.stderr(rgb_m)).reshape(shape),
        spp=int(held.min()) if result.partial else int(spp),
        seconds=result.seconds,
        compile_seconds=result.compile_seconds,
        rays_per_sample=float(rays.mean),
        path_length=float(length.mean),
        result=result,
        rays_map=np.asarray(result.rays.mean).reshape(height, width),
        stderr_y=np.asarray(
            moments.stderr(
                moments.Moments(*(np.asarray(f)[:, 3] for f in result.estimate))
            )
        ).reshape(height, width),
        samples=np.rint(held).astype(np.int64).reshape(height, width),
        asked=int(spp) if result.partial else 0,
    )
