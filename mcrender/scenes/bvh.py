"""A bounding volume hierarchy over the intersection primitives, built on the host.

Host side only: numpy, no tracing.  :func:`build` takes the axis-aligned bounds of
the primitives (triangles and parallelograms of ``tables.intersection_table``) and
returns a SAH BVH with its nodes numbered in preorder (the first child of an internal
node is the next node; ``second`` is the other, ``size`` the nodes of each subtree);
:func:`thread` lists the nodes in the preorder where the child nearer to a ray
travelling along an axis (by its box centre) comes first, with the skip links of a
stackless walk: the position after each node's subtree, where the walk goes when the
node's box is missed or a leaf is done.  ``tables.acceleration_table`` turns the six
threadings (+x, -x, +y, -y, +z, -z) into the items that ``triangles`` walks.

Boxes are padded by ``pad`` on every side, so a ray that hits a primitive (the
barycentric tests are inclusive with a margin) passes every box above it, also for
flat primitives whose boxes have no thickness.

Splits: at each node the primitives are sorted by centroid along each axis and the
split of least surface area heuristic cost ``A(left) N(left) + A(right) N(right)``
among all n - 1 positions of the three orders is taken (a full sweep, where binning
would approximate it); a node of at most ``leaf_size`` primitives is a leaf.

References:
    I. Wald. On fast Construction of SAH-based Bounding Volume Hierarchies. IEEE
    Symposium on Interactive Ray Tracing, 2007.
    B. Smits. Efficiency Issues for Ray Tracing. JGT 3(2), 1998 (skip pointers).
    M. Hapala et al. Efficient Stack-less BVH Traversal for Ray Tracing. SCCG 2011.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["HostBVH", "build", "thread", "ORDERINGS", "LEAF_SIZE"]

#: Primitives per leaf (at most).
LEAF_SIZE = 1


class HostBVH(NamedTuple):
    """A BVH (numpy; N nodes numbered in the preorder of the build, P primitives)."""

    lo: np.ndarray  # [N, 3] padded box
    hi: np.ndarray  # [N, 3]
    second: np.ndarray  # int [N] second child (the first is the next node), -1: leaf
    first: np.ndarray  # int [N] first primitive of a leaf (in ``order``), else 0
    count: np.ndarray  # int [N] primitives of a leaf, 0 for an internal node
    order: np.ndarray  # int [P] primitive (input index) at each position
    size: np.ndarray  # int [N] nodes in the subtree (itself included)


def _half_area(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Half the surface area of boxes [..., 3] (empty boxes: 0)."""
    e = np.maximum(hi - lo, 0.0)
    return e[..., 0] * e[..., 1] + e[..., 1] * e[..., 2] + e[..., 2] * e[..., 0]


def _split(lo, hi, centre) -> np.ndarray:
    """Positions [k] of the left side of the least-cost SAH split, from a sweep over
    the primitives sorted by centroid along each axis (every split is a candidate)."""
    n = len(lo)
    order = np.argsort(centre, axis=0, kind="stable")  # [n, axis]
    blo, bhi = lo[order], hi[order]  # [n, axis, 3]
    left = _half_area(
        np.minimum.accumulate(blo, axis=0), np.maximum.accumulate(bhi, axis=0)
    )[:-1]
    right = _half_area(
        np.minimum.accumulate(blo[::-1], axis=0)[::-1],
        np.maximum.accumulate(bhi[::-1], axis=0)[::-1],
    )[1:]
    k = np.arange(1, n)[:, None]
    cost = left * k + right * (n - k)  # [n - 1, axis]
    split, axis = np.unravel_index(int(np.argmin(cost)), cost.shape)
    return order[: split + 1, axis]


def build(lo, hi, *, leaf_size: int = LEAF_SIZE, pad: float = 0.0) -> HostBVH:
    """A SAH BVH over boxes ``lo``/``hi`` [P, 3], flattened depth first.

    Args:
        lo: [P, 3] lower corners of the primitives' bounds.
        hi: [P, 3] upper corners.
        leaf_size: most primitives per leaf (>= 1).
        pad: every node's box is grown by this on every side.

    Returns:
        :class:`HostBVH`; node 0 is the root.
    """
    lo = np.asarray(lo, np.float64)
    hi = np.asarray(hi, np.float64)
    if leaf_size < 1 or len(lo) == 0:
        raise ValueError("a BVH needs primitives and leaf_size >= 1")
    centre = 0.5 * (lo + hi)
    node_lo, node_hi, second, first, count = [], [], [], [], []
    order: list[np.ndarray] = []
    placed = 0
    # nodes to come, in preorder (left child on top); parent of a right child
    stack: list[tuple[np.ndarray, int]] = [(np.arange(len(lo)), -1)]
    while stack:
        idx, parent = stack.pop()
        i = len(second)
        if parent >= 0:
            second[parent] = i
        node_lo.append(lo[idx].min(axis=0) - pad)
        node_hi.append(hi[idx].max(axis=0) + pad)
        second.append(-1)
        n = len(idx)
        if n <= leaf_size:
            first.append(placed)
            count.append(n)
            order.append(idx)
            placed += n
            continue
        first.append(0)
        count.append(0)
        left = np.zeros(n, bool)
        left[_split(lo[idx], hi[idx], centre[idx]) if n > 2 else 0] = True
        stack.append((idx[~left], i))
        stack.append((idx[left], -1))
    second_a = np.array(second, np.int64)
    size = np.ones(len(second_a), np.int64)
    for i in range(len(second_a) - 1, -1, -1):  # children come after their parent
        if second_a[i] >= 0:
            size[i] = 1 + size[i + 1] + size[second_a[i]]
    return HostBVH(
        lo=np.array(node_lo),
        hi=np.array(node_hi),
        second=second_a,
        first=np.array(first, np.int64),
        count=np.array(count, np.int64),
        order=np.concatenate(order),
        size=size,
    )


#: The orderings of :func:`thread`: (axis, sign) of the direction a ray travels most
#: along, in the order ``2 * axis + (sign < 0)``.
ORDERINGS = tuple((axis, sign) for axis in range(3) for sign in (1, -1))


def thread(tree: HostBVH, axis: int, sign: int) -> tuple[np.ndarray, np.ndarray]:
    """The nodes in a preorder where the child nearer to a ray travelling along
    ``sign`` times ``axis`` comes first (by its box centre), and their skip links.

    Returns:
        ``node`` [N] (the node at each position) and ``skip`` [N] (the position
        after its subtree: where the walk goes when the box is missed or a leaf is
        done; N ends it).
    """
    n = len(tree.second)
    centre = (tree.lo[:, axis] + tree.hi[:, axis]) * sign
    pos = np.zeros(n, np.int64)
    level = np.zeros(1, np.int64)  # the root at position 0; then level by level
    while level.size:
        inner = level[tree.second[level] >= 0]
        a, b = inner + 1, tree.second[inner]
        a_first = centre[a] <= centre[b]
        first, other = np.where(a_first, a, b), np.where(a_first, b, a)
        pos[first] = pos[inner] + 1
        pos[other] = pos[inner] + 1 + tree.size[first]
        level = np.concatenate([first, other])
    node = np.empty(n, np.int64)
    node[pos] = np.arange(n)
    return node, np.arange(n) + tree.size[node]
