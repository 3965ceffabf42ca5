"""Sampling: counter-based random streams, QMC building blocks, and warps (uniforms ->
samples, pdfs)."""

from mcrender.sampling import qmc, streams, warps
from mcrender.sampling.streams import SampleKey, make_key, uniforms

__all__ = ["qmc", "streams", "warps", "SampleKey", "make_key", "uniforms"]
