"""Streaming central moments of Monte Carlo samples, as a pytree.

Samples are reduced on the device, per batch, by :func:`from_samples` (pure ``jnp``,
``jit``/``vmap``-safe, in the dtype of the samples: float32 in practice).  The small
per-batch :class:`Moments` are then copied to the host with :func:`to_host` and
combined there in float64 with the exact pairwise update of :func:`merge`
(:func:`merge_all`, :func:`reduce`), so that the accuracy of the total does not
degrade with the number of batches.

Within a batch :func:`from_samples` is a *two-pass* algorithm: the data are shifted by
one of their own samples (exactly, in floating point), the mean is computed, then the
central sums, with the Chan, Golub & LeVeque (1979) correction of the mean by the sum
of the residuals.  This keeps float32 batches of ~1e6 samples accurate even when the
mean is many standard deviations away from zero, where the naive
``sum(x**2) - sum(x)**2 / n`` loses every digit.

The combination of two batches is the exact pairwise update of Chan, Golub & LeVeque
(1979) for the second central sum and of Pébay (2008) (also Terriberry, 2007) for the
third and fourth.

References:
    T. F. Chan, G. H. Golub, R. J. LeVeque, "Updating formulae and a pairwise
    algorithm for computing sample variances", Stanford CS Report STAN-CS-79-773,
    1979.

    P. Pébay, "Formulas for robust, one-pass parallel computation of covariances and
    arbitrary-order statistical moments", Sandia Report SAND2008-6212, 2008.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

__all__ = [
    "Moments",
    "from_samples",
    "from_samples_host",
    "to_host",
    "merge",
    "merge_all",
    "reduce",
    "empty",
    "variance",
    "stderr",
    "variance_stderr",
    "skewness",
    "excess_kurtosis",
    "max_share",
]


class Moments(NamedTuple):
    """Count, mean, central sums of order 2-4 and range of a batch of samples.

    Every field has the batch shape.  ``m2``, ``m3`` and ``m4`` are *sums* (not
    averages) of ``(x - mean)**k`` over the samples, so that two batches combine
    exactly with :func:`merge`.  An empty batch has ``count == 0``, ``mean == 0``,
    ``m2 == m3 == m4 == 0``, ``min == +inf`` and ``max == -inf``.
    """

    count: Any  # number of samples (float)
    mean: Any
    m2: Any  # sum of (x - mean)**2
    m3: Any  # sum of (x - mean)**3
    m4: Any  # sum of (x - mean)**4
    min: Any
    max: Any


# ---------------------------------------------------------------------------------
# Device side
# ---------------------------------------------------------------------------------


def from_samples(x: Any, axis: int = 0, mask: Any | None = None) -> Moments:
    """Estimates the count, mean, central sums and range of samples along an axis.

    Two-pass algorithm in the dtype of ``x`` (integer and boolean samples are
    promoted to the default float dtype): the samples are shifted by a pivot (the
    first valid sample of each batch, an exact subtraction for data of one sign and
    magnitude), the mean of the shifted data is taken, then the central sums of
    order 2-4 are accumulated and corrected by the residual sum ``c = sum(d) / n`` as
    in Chan, Golub & LeVeque (1979): ``m2 = sum(d**2) - n c**2`` and the analogous
    binomial shifts for ``m3`` and ``m4``.  Pure ``jnp``: safe under ``jit``
    (``axis`` static) and ``vmap``.

    Args:
        x: Samples, any shape; ``axis`` indexes the samples, every other axis is a
            batch axis (e.g. ``[queries, samples, depth, 3]`` with ``axis=1``).
        axis: The sample axis (negative values count from the end).
        mask: Optional validity mask (bool or 0/1), broadcastable to ``x``; samples
            where it is false/zero are excluded (their values may be NaN or inf).

    Returns:
        :class:`Moments` of ``jnp`` arrays with the batch shape (``x.shape`` without
        ``axis``).  A batch with no valid sample has count 0, mean 0, zero central
        sums, min ``+inf`` and max ``-inf``.
    """
    x = jnp.asarray(x)
    if jnp.issubdtype(x.dtype, jnp.complexfloating):
        raise TypeError("from_samples: complex samples are not supported")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    if x.ndim == 0:
        raise ValueError("from_samples: x needs at least one (sample) axis")
    axis = int(axis)
    if not -x.ndim <= axis < x.ndim:
        raise ValueError(f"from_samples: axis {axis} out of range for {x.ndim}-d x")
    axis %= x.ndim
    if x.shape[axis] == 0:
        return _empty_like(x.shape[:axis] + x.shape[axis + 1 :], x.dtype)
    if mask is not None:
        mask = jnp.asarray(mask)
    return _from_samples(x, mask, axis)


@partial(jax.jit, static_argnames="axis")
def _from_samples(x: Array, mask: Array | None, axis: int) -> Moments:
    """Compiled body of :func:`from_samples` (``axis`` normalised, non-empty)."""
    dtype = x.dtype
    batch_shape = x.shape[:axis] + x.shape[axis + 1 :]
    if mask is None:
        count = jnp.full(batch_shape, x.shape[axis], dtype=dtype)
        pivot = jax.lax.index_in_dim(x, 0, axis, keepdims=True)
        y = x - pivot
        my = jnp.sum(y, axis=axis, keepdims=True) / x.shape[axis]
        d = y - my
        lo = jnp.min(x, axis=axis)
        hi = jnp.max(x, axis=axis)
    else:
        w = jnp.broadcast_to(mask != 0, x.shape)
        count = jnp.sum(w, axis=axis, dtype=dtype)
        safe = jnp.maximum(jnp.expand_dims(count, axis), 1)
        first = jnp.argmax(w, axis=axis, keepdims=True)
        pivot = jnp.take_along_axis(x, first, axis=axis)
        pivot = jnp.where(jnp.any(w, axis=axis, keepdims=True), pivot, 0)
        y = jnp.where(w, x - pivot, 0)
        my = jnp.sum(y, axis=axis, keepdims=True) / safe
        d = jnp.where(w, y - my, 0)
        lo = jnp.min(jnp.where(w, x, jnp.inf), axis=axis)
        hi = jnp.max(jnp.where(w, x, -jnp.inf), axis=axis)

    d2 = d * d
    s1 = jnp.sum(d, axis=axis)
    s2 = jnp.sum(d2, axis=axis)
    s3 = jnp.sum(d2 * d, axis=axis)
    s4 = jnp.sum(d2 * d2, axis=axis)
    c = s1 / jnp.maximum(count, 1)
    nc2 = count * c * c
    m2 = jnp.maximum(s2 - nc2, 0)
    m3 = s3 - 3 * c * s2 + 2 * nc2 * c
    m4 = jnp.maximum(s4 - 4 * c * s3 + 6 * c * c * s2 - 3 * nc2 * c * c, 0)
    mean = jnp.squeeze(pivot + my, axis=axis) + c
    mean = jnp.where(count > 0, mean, 0)
    return Moments(count, mean, m2, m3, m4, lo, hi)


def from_samples_host(x: Any, axis: int = 0) -> Moments:
    """:func:`from_samples` on the host, in float64 (numpy, two passes).

    For a few values that are themselves estimates (the replicate means of
    randomised QMC): their spread may be far below float32's resolution of them.
    """
    x = np.moveaxis(np.asarray(x, dtype=np.float64), axis, 0)
    if x.shape[0] == 0:
        return _host(_empty_like(x.shape[1:], jnp.float32))
    n = np.full(x.shape[1:], float(x.shape[0]))
    mean = np.mean(x, axis=0)
    d = x - mean
    d2 = d * d
    return Moments(
        count=n,
        mean=mean,
        m2=np.sum(d2, axis=0),
        m3=np.sum(d2 * d, axis=0),
        m4=np.sum(d2 * d2, axis=0),
        min=np.min(x, axis=0),
        max=np.max(x, axis=0),
    )


def _empty_like(shape: tuple[int, ...], dtype: Any) -> Moments:
    zero = jnp.zeros(shape, dtype)
    return Moments(
        zero, zero, zero, zero, zero, jnp.full(shape, jnp.inf, dtype),
        jnp.full(shape, -jnp.inf, dtype),
    )  # fmt: skip


# ---------------------------------------------------------------------------------
# Host side (numpy float64)
# ---------------------------------------------------------------------------------


def to_host(m: Moments) -> Moments:
    """Copies moments to the host as numpy float64 arrays.

    Args:
        m: Moments with ``jnp`` or numpy fields.

    Returns:
        A new :class:`Moments` of numpy float64 arrays (fields broadcast to a common
        batch shape).
    """
    fields = np.broadcast_arrays(*(np.array(f, dtype=np.float64) for f in m))
    return Moments(*(np.array(f) for f in fields))


def _host(m: Moments) -> Moments:
    """Numpy float64 view of ``m`` without a copy where possible."""
    return Moments(*(np.asarray(f, dtype=np.float64) for f in m))


def empty(shape: int | Sequence[int] = ()) -> Moments:
    """Returns the moments of empty batches (the identity of :func:`merge`).

    Args:
        shape: Batch shape.

    Returns:
        Numpy float64 :class:`Moments` with count 0, mean 0, zero central sums,
        min ``+inf`` and max ``-inf``.
    """
    zero = np.zeros(shape, np.float64)
    return Moments(
        zero, zero.copy(), zero.copy(), zero.copy(), zero.copy(),
        np.full(shape, np.inf), np.full(shape, -np.inf),
    )  # fmt: skip


def merge(a: Moments, b: Moments) -> Moments:
    """Estimates the moments of the union of two batches from their moments.

    Exact pairwise combination, elementwise over the (broadcast) batch shapes: the
    update of Chan, Golub & LeVeque (1979) for ``m2`` and of Pébay (2008) for ``m3``
    and ``m4``.  With ``n = na + nb``, ``delta = mean_b - mean_a``::

        m2 = m2a + m2b + delta**2 na nb / n
        m3 = m3a + m3b + delta**3 na nb (na - nb) / n**2
             + 3 delta (na m2b - nb m2a) / n
        m4 = m4a + m4b + delta**4 na nb (na**2 - na nb + nb**2) / n**3
             + 6 delta**2 (na**2 m2b + nb**2 m2a) / n**2
             + 4 delta (na m3b - nb m3a) / n

    A side with count 0 is the identity (the other side is returned unchanged).
    Host-side: ``jnp`` inputs are accepted but converted to numpy float64, so this is
    not traceable under ``jit``.

    Args:
        a: Moments of the first batch(es).
        b: Moments of the second batch(es).

    Returns:
        Numpy float64 :class:`Moments` of the union.
    """
    a = _host(a)
    b = _host(b)
    na, nb = a.count, b.count
    n = na + nb
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        nn = np.where(n > 0, n, 1.0)
        wa = na / nn
        wb = nb / nn
        delta = b.mean - a.mean
        d2 = delta * delta
        mean = a.mean + delta * wb
        m2 = a.m2 + b.m2 + d2 * na * wb
        m3 = (
            a.m3
            + b.m3
            + d2 * delta * na * wb * (wa - wb)
            + 3.0 * delta * (wa * b.m2 - wb * a.m2)
        )
        m4 = (
            a.m4
            + b.m4
            + d2 * d2 * na * wb * (wa * wa - wa * wb + wb * wb)
            + 6.0 * d2 * (wa * wa * b.m2 + wb * wb * a.m2)
            + 4.0 * delta * (wa * b.m3 - wb * a.m3)
        )
    a_empty = na == 0
    b_empty = nb == 0

    def pick(fa: np.ndarray, fb: np.ndarray, fm: np.ndarray) -> np.ndarray:
        return np.where(a_empty, fb, np.where(b_empty, fa, fm))

    return Moments(
        count=n + np.zeros_like(mean),
        mean=pick(a.mean, b.mean, mean),
        m2=pick(a.m2, b.m2, m2),
        m3=pick(a.m3, b.m3, m3),
        m4=pick(a.m4, b.m4, m4),
        min=np.minimum(a.min, b.min) + np.zeros_like(mean),
        max=np.maximum(a.max, b.max) + np.zeros_like(mean),
    )


def merge_all(moments: Iterable[Moments]) -> Moments:
    """Estimates the moments of the union of many batches, merging as a pairwise tree.

    Neighbours are merged level by level (not a left fold), which keeps the rounding
    error growth logarithmic in the number of batches (Chan, Golub & LeVeque, 1979).

    Args:
        moments: An iterable of :class:`Moments` with broadcast-compatible shapes.

    Returns:
        Numpy float64 :class:`Moments` of all batches together.

    Raises:
        ValueError: If ``moments`` is empty.
    """
    level = [_host(m) for m in moments]
    if not level:
        raise ValueError("merge_all: no moments given")
    if len(level) == 1:
        return to_host(level[0])
    while len(level) > 1:
        nxt = [merge(level[i], level[i + 1]) for i in range(0, len(level) - 1, 2)]
        if len(level) % 2:
            nxt.append(level[-1])
        level = nxt
    return level[0]


def reduce(m: Moments, axis: int | Sequence[int] | None = None) -> Moments:
    """Estimates the moments of the pooled samples of batches along batch axes.

    Merges (pairwise tree, see :func:`merge`) along ``axis`` of the batch shape, e.g.
    ``reduce(m, axis=(0, 1))`` pools all pixels of an ``[H, W, 3]`` image.

    Args:
        m: Moments with a batch shape.
        axis: Batch axis or axes to merge over; ``None`` merges all of them.

    Returns:
        Numpy float64 :class:`Moments` whose shape is the batch shape without
        ``axis``.
    """
    h = to_host(m)
    shape = h.count.shape
    ndim = len(shape)
    if axis is None:
        axes = tuple(range(ndim))
    elif isinstance(axis, int | np.integer):
        axes = (int(axis),)
    else:
        axes = tuple(int(a) for a in axis)
    for a in axes:
        if not -ndim <= a < ndim:
            raise ValueError(f"reduce: axis {a} out of range for batch shape {shape}")
    axes = tuple(sorted({a % ndim for a in axes})) if ndim else ()
    keep = tuple(i for i in range(ndim) if i not in axes)
    out_shape = tuple(shape[i] for i in keep)
    size = int(np.prod([shape[i] for i in axes], dtype=np.int64))
    if size == 0:
        return empty(out_shape)
    fields = [np.transpose(f, keep + axes).reshape(out_shape + (size,)) for f in h]
    cur = Moments(*fields)
    while cur.count.shape[-1] > 1:
        k = cur.count.shape[-1]
        left = Moments(*(f[..., 0 : k - 1 : 2] for f in cur))
        right = Moments(*(f[..., 1:k:2] for f in cur))
        merged = merge(left, right)
        if k % 2:
            merged = Moments(
                *(
                    np.concatenate([fm, f[..., -1:]], axis=-1)
                    for fm, f in zip(merged, cur, strict=True)
                )
            )
        cur = merged
    return Moments(*(f[..., 0] for f in cur))


# ---------------------------------------------------------------------------------
# Derived quantities (numpy float64, vectorised over the batch shape)
# ---------------------------------------------------------------------------------


def _constant(h: Moments) -> np.ndarray:
    """True where every sample is equal (zero spread), a guard against round-off."""
    return (h.count > 0) & (h.min == h.max) & np.isfinite(h.min)


def variance(m: Moments, ddof: int = 1) -> np.ndarray:
    """Estimates the variance of the sample distribution: ``m2 / (n - ddof)``.

    Args:
        m: Moments.
        ddof: Delta degrees of freedom (1: unbiased sample variance).

    Returns:
        Float64 array of the batch shape; exactly 0 for zero-variance data, NaN where
        ``n <= ddof`` or ``n == 0`` (so NaN for ``n < 2`` with the default ``ddof``).
    """
    h = _host(m)
    n = h.count
    dof = n - ddof
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.maximum(h.m2, 0.0) / np.where(dof > 0, dof, 1.0)
    v = np.where(_constant(h), 0.0, v)
    return np.where((dof > 0) & (n > 0), v, np.nan)


def stderr(m: Moments) -> np.ndarray:
    """Estimates the standard error of the sample mean: ``sqrt(s**2 / n)``.

    Args:
        m: Moments.

    Returns:
        Float64 array of the batch shape; 0 for zero-variance data, NaN for ``n < 2``.
    """
    h = _host(m)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.sqrt(variance(h) / h.count)


def variance_stderr(m: Moments) -> np.ndarray:
    """Estimates the standard error of the unbiased sample variance ``s**2``.

    Uses ``Var(s**2) = (mu4 - (n - 3) / (n - 1) * sigma**4) / n`` with the consistent
    plug-in estimators ``mu4 = m4 / n`` and ``sigma**2 = s**2`` (clipped at zero, which
    the plug-in can undershoot for tiny ``n``).

    Args:
        m: Moments.

    Returns:
        Float64 array of the batch shape; 0 for zero-variance data, NaN for ``n < 2``.
    """
    h = _host(m)
    n = h.count
    s2 = variance(h)
    with np.errstate(divide="ignore", invalid="ignore"):
        mu4 = np.maximum(h.m4, 0.0) / n
        var_s2 = (mu4 - (n - 3.0) / (n - 1.0) * s2 * s2) / n
    out = np.sqrt(np.maximum(var_s2, 0.0))
    return np.where(np.isnan(s2), np.nan, np.where(s2 == 0, 0.0, out))


def skewness(m: Moments) -> np.ndarray:
    """Estimates the skewness ``g1 = sqrt(n) m3 / m2**1.5`` (moment ratio, biased).

    Args:
        m: Moments.

    Returns:
        Float64 array of the batch shape; NaN where the variance is zero or ``n == 0``
        (undefined).
    """
    h = _host(m)
    ok = (h.count > 0) & (h.m2 > 0) & ~_constant(h)
    with np.errstate(divide="ignore", invalid="ignore"):
        g1 = np.sqrt(h.count) * h.m3 / np.where(ok, h.m2, 1.0) ** 1.5
    return np.where(ok, g1, np.nan)


def excess_kurtosis(m: Moments) -> np.ndarray:
    """Estimates the excess kurtosis ``g2 = n m4 / m2**2 - 3`` (moment ratio, biased).

    Args:
        m: Moments.

    Returns:
        Float64 array of the batch shape (0 for a Gaussian, 6 for an exponential);
        NaN where the variance is zero or ``n == 0`` (undefined).
    """
    h = _host(m)
    ok = (h.count > 0) & (h.m2 > 0) & ~_constant(h)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        g2 = h.count * h.m4 / np.where(ok, h.m2, 1.0) ** 2 - 3.0
    return np.where(ok, g2, np.nan)


def max_share(m: Moments) -> np.ndarray:
    """Estimates the share of the largest sample in the sum of squares.

    ``max(|min|, |max|)**2 / sum(x**2)`` with ``sum(x**2) = m2 + n mean**2``: close to
    1 when one sample dominates the second moment, a symptom of a heavy tail (of an
    infinite variance).  It is not shift invariant: a large mean hides a tail.

    Args:
        m: Moments.

    Returns:
        Float64 array in ``[0, 1]`` of the batch shape; 0 where every sample is 0,
        NaN where ``n == 0``.
    """
    h = _host(m)
    n = h.count
    sumsq = np.maximum(h.m2, 0.0) + n * h.mean * h.mean
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        big = np.maximum(np.abs(h.min), np.abs(h.max)) ** 2
        share = np.minimum(big / np.where(sumsq > 0, sumsq, 1.0), 1.0)
    share = np.where(sumsq > 0, share, 0.0)
    return np.where(n > 0, share, np.nan)
