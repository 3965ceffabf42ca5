"""Sampling: counter-based random streams and warps (uniforms -> samples, pdfs)."""

from mcrender.sampling import streams, warps
from mcrender.sampling.streams import SampleKey, make_key, uniforms

__all__ = ["streams", "warps", "SampleKey", "make_key", "uniforms"]
