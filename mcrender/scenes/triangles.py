"""Triangle scenes: a pytree of padded arrays and its jit-side operations.

A :class:`TriangleScene` holds world-space triangles with one-sided Lambertian
materials (black seen from the back, as in Mitsuba), per-triangle RGB albedo and
emitted radiance, and the tables to sample points by area (over all surfaces) and on
the emitters (each emitting triangle is one light; it is chosen with a probability
proportional to its emitted power, uniformly, or in proportion to its area, then a
point is drawn uniformly on it).  Host-side loading (OBJ/MTL, PLY, glTF, trimesh) lives
in :mod:`mcrender.scenes.mesh` and :mod:`mcrender.scenes.loaders`, the tables are built
by :mod:`mcrender.scenes.tables`; this module only needs jax.

Intersection tests each ray against every primitive (triangle or parallelogram) in
small scenes (the dense loop), and walks a bounding volume hierarchy from
``tables.BVH_FROM`` primitives on (``TriangleScene.bvh``; built on the host by
:mod:`mcrender.scenes.bvh` and ``tables.acceleration_table``; ``accel="dense"`` or
``"bvh"`` forces either).  Both run the same primitive test on the same rows, so they
give the same hits (see "BVH" below and ``tests/unit/test_bvh.py``).

Layout (what runs, and why)
---------------------------

Every function here is written for *one* ray and runs under ``vmap`` (lanes = rays).

* **Parallelograms.**  Two triangles that share an edge and together form a
  parallelogram (any mesh made of quads: every one of the Cornell box's 36 triangles
  pairs up into 18 rectangles) are tested as *one* primitive: the same test with the
  condition max(b1, b2) <= 1 instead of b1 + b2 <= 1, and the triangle hit read from
  which side of the shared diagonal the point lies on (b1 >= b2 or not).  Half the
  tests; the pairs are found on the host by ``tables.intersection_table`` (shared
  edge, opposite corners r, s with r + s = p + q to 1e-7 of the scene scale).
* **Per-primitive rows, precomputed.**  ``TriangleScene.rows`` is a [13, P] table
  (structure of arrays): origin ``p``, ``n0 = a x b``, ``n1 = (b x n0) / |n0|^2``,
  ``n2 = (n0 x a) / |n0|^2`` (the precomputed form of Möller–Trumbore of Havel &
  Herout 2010, evaluated relative to ``p``; computed in float64 on the host) and the
  shape ``s`` (1: triangle, 0: parallelogram).  With ``r = o - p``: ``det = d . n0``,
  ``t = -(r . n0) / det`` and, with ``P = det r + (-(r . n0)) d``,
  ``b1 = (P . n1) / det``, ``b2 = (P . n2) / det`` -- the barycentrics of
  Möller–Trumbore, from 21 multiply-adds and one division.
* **A loop over triangles, vectorised over rays.**  ``fori_loop`` over the table
  (``_UNROLL`` triangles per iteration), so every op is an elementwise op on [rays]
  vectors; no [rays, T] array is materialised and nothing reduces over a length-3
  axis.
* **One fused min carrying (t, prim).**  XLA:CPU splits a loop body with two
  outputs (t and prim) into two fusions that each recompute the whole test, and runs
  a variadic (t, index) reduction several times slower than a plain min.  So the
  nearest hit is found with *one* int32 min over ``key = bits(t) with its low b bits
  replaced by the triangle's index within its block`` (t > 0, so the int order of the
  bits is the float order), then ``t`` is recomputed exactly (float32) for the
  winner.  Blocks hold at most 64 triangles (b <= 6): within a block, two candidates
  whose t agree in all but the last b mantissa bits (a relative 2^(b-23) <= 7.6e-6,
  far below ``eps_offset``) are ordered by index; across blocks the exact t decides.
  The Cornell box (18 primitives) is one block.
* **Visibility** is the same loop with a boolean OR as the carry.

BVH (larger scenes):

* **Items, threaded.**  A SAH BVH with one primitive per leaf is listed as 2P - 1
  items of 16 floats (64 bytes): an internal node's padded box, or a leaf's
  primitive row (the 13 above), then its skip link and primitive index.  The items
  are in preorder, so a walk needs no stack: from an internal node whose box is hit
  it goes to the next item (the first child), otherwise -- box missed, primitive
  tested -- to the skip link (the item after the subtree).  The walk cannot choose
  the nearer child per ray, so the items are listed six times, once per (axis,
  sign) of the direction a ray travels most along, with the child nearer to such a
  ray first (the multiple-threaded BVH of Hapala et al.); the closest hit then
  shortens ``t_far`` early.  Each step is one 64-byte gather, a slab test and a
  primitive test; the primitive's t (inf where not hit) is the one value both
  running results read (carrying which triangle of a parallelogram was hit made
  XLA test every item again for each output: it is found after the walk).
* **One walk per batch.**  Under ``vmap`` all lanes step together, so a loop runs
  as long as its slowest ray; the walks' lengths are skewed (a few rays graze many
  boxes).  ``intersect`` and ``occluded`` therefore see the whole batch
  (``jax.custom_batching.custom_vmap``) and, once the rays still walking fit in half
  the batch (then an eighth, a thirty-second), gather them into a narrower loop and
  put their results back at the end (as the harness compacts its lanes).
* **Same hits as the dense loop.**  The boxes are padded by ``1e-5 * scene_scale``
  and rounded outwards to float32, far above the barycentric margin and the rounding
  of the slab test, so a primitive the dense loop hits is never culled; a hit must be
  strictly nearer than the best so far (ties keep the first found, where the dense
  loop keeps the lower index within a block: only points on two primitives can
  differ); the skip of the origin's primitive and the visibility interval are the
  same tests.

Why this layout: each alternative was timed (a micro-benchmark, later
``benchmarks/bench_triangles.py``; the figures and their machine are in
``benchmarks/README.md``).  The original code ([T, 3] vectors, ``jnp.cross``, sums
over the length-3 axis, ``argmin`` and gathers) was the slowest by far; a dense
[rays, T] structure of arrays was several times faster; the loop over triangles with
one int32 key min and ``t`` recomputed beat every variant of the dense form, of the
(t, prim) carry and of the unroll factor; testing parallelograms instead of their two
triangles gained again.  Unrolling all 36 triangles of the (t, prim) form made XLA
duplicate the select chains (far slower, and long compilations).

Hits agree with a float64 reference (200,000 random rays in the Cornell box, and
random soups of 1 to 1000 triangles): no missed or extra hit, a different triangle
only where two triangles give the same point (shared edges), hit points within
3-6e-7 of their plane (the original Möller–Trumbore code: 2-9e-7), visibility
identical.  End to end (``benchmarks/bench_cornell.py``, profiled), the triangle
operations are about a third of a path step; the counter hash (``streams``), the
camera rays of path regeneration and the harness take most of the rest.

Epsilon policy (written down, tested):

* A ray leaving a surface at ``p`` starts at ``p + eps(p) * n_side`` where ``n_side``
  is the geometric normal turned to the side the ray leaves towards, and
  ``eps(p) = max(EPS_REL * max(1, max_i |p_i|), EPS_FLOOR * eps_offset)``
  (:func:`eps_at`; ``EPS_REL = 1e-4``, ``EPS_FLOOR = 1e-2``, ``eps_offset = 1e-4 *
  scene_scale``, ``scene_scale`` = largest coordinate magnitude, at least 1): relative
  to the magnitude of the point itself, as in Mitsuba 3, far above float32 rounding
  of the hit point (~1e-7 * |p|), far below any feature of the scenes (the Cornell
  box's smallest gap is 0.01); the floor, 1e-6 * scene_scale, stays ten times above
  the rounding error of a test against the scene's largest triangles (whose error
  grows with their vertices' magnitude, ~1e-7 * scene_scale).  No acne.  Until
  this policy, every offset was ``eps_offset``: one far-away triangle (a large
  ground quad, coordinates 1000) made it 0.1 everywhere, rays then started beyond
  thin gaps (a light 0.02 below a ceiling) and shadow rays ignored occluders near
  their origin, and light leaked (6 % too bright a closed box, against Mitsuba 3).
* ``intersect`` and ``occluded`` can also exclude a triangle (with the parallelogram
  it belongs to) from the test (``skip``, ``skip_p``/``skip_q``), for a caller that
  knows the triangle a ray leaves.  The estimators' scene operations (``ops.intersect``,
  ``ops.visible``) do not pass it: the offset above alone keeps a ray off the
  surface it leaves (``tests/unit/test_triangles.py`` spawns rays at grazing angles
  from large and tilted triangles, and none re-hits its own).
* Barycentric tests are inclusive with a margin of 1e-6 (relative), so a ray through a
  shared edge hits one of the two triangles: no light leaks through edges.
* A shadow ray between x and y is unoccluded when no triangle (other than the two
  endpoints' own, where given) is hit at eps(x) < t < |y - x| - eps(x) - eps(y):
  the surfaces the endpoints lie on (and coplanar neighbours) never occlude them.

References:
    T. Möller, B. Trumbore. Fast, Minimum Storage Ray/Triangle Intersection. JGT 1997.
    M. Hapala, T. Davidovič, I. Wald, V. Havran, P. Slusallek. Efficient Stack-less
    BVH Traversal for Ray Tracing. SCCG 2011 (stackless walks; multiple threading).
    V. Havel, A. Herout. Yet Faster Ray-Triangle Intersection (Using SSE4). IEEE TVCG
    16(3), 2010.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from mcrender.sampling import warps
from mcrender.scenes import base
from mcrender.types import EmitterSample, Hit, Ray

__all__ = [
    "TriangleScene",
    "LIGHT_SELECTION",
    "EPS_REL",
    "eps_at",
    "intersect",
    "occluded",
    "has_bvh",
]

#: Light-selection strategies, in the order of the rows of ``light_cdf``.
LIGHT_SELECTION = ("power", "uniform", "area")

_BARY_EPS = 1e-6
#: Triangles per iteration of the loops over triangles (a multiple of it is padded).
_UNROLL = 6
#: Most triangles per block of the key min (index bits <= 6).
_BLOCK = 64
#: Searches over at most this many CDF entries compare with all of them.
_DENSE_PICK = 64


class TriangleScene(NamedTuple):
    """World-space triangles with one-sided Lambertian materials (arrays, traced).

    Shapes: T triangles, E emitting triangles (E >= 1 where an estimator needs a
    light; scenes with no emitter carry one dummy entry with zero probability).
    """

    v0: jax.Array  # [T, 3] first vertex
    e1: jax.Array  # [T, 3] v1 - v0
    e2: jax.Array  # [T, 3] v2 - v0
    normal: jax.Array  # [T, 3] unit geometric normal of the front side
    albedo: jax.Array  # [T, 3] diffuse reflectance (front side)
    emission: jax.Array  # [T, 3] radiance emitted on the front side
    area: jax.Array  # [T]
    area_cdf: jax.Array  # [T] cumulative area fraction (uniform point on all surfaces)
    emitters: jax.Array  # int32 [E] triangle index of each light
    light_cdf: jax.Array  # [3, E] cumulative pmf per strategy (LIGHT_SELECTION order)
    light_pmf: jax.Array  # [3, T] probability of choosing triangle t as the light
    eps_offset: jax.Array  # [] largest ray offset eps(p) of the scene (see eps_at)
    total_area: jax.Array  # []
    # what rays are tested against (tables.intersection_table): P <= T primitives,
    # each a triangle or a parallelogram made of two triangles
    rows: jax.Array  # [13, P] origin, n0, n1, n2 (Havel-Herout rows), shape s
    prim_tris: jax.Array  # int32 [2, P] triangle hit where b1 >= b2 / where b2 > b1
    tri_prim: jax.Array  # int32 [T] primitive of each triangle
    # the BVH over the primitives (tables.acceleration_table; N = 0: none, every
    # ray tests every primitive): six threadings of N items, each an internal
    # node (its padded box) or a primitive (its row), with its skip link
    bvh: jax.Array  # [6 N, 16] box (6) or row (13), link, primitive, 0


def _selection_index(selection: str) -> int:
    try:
        return LIGHT_SELECTION.index(selection)
    except ValueError:
        raise ValueError(
            f"light selection must be one of {LIGHT_SELECTION}, got {selection!r}"
        ) from None


def _dot3(a, b):
    """Dot product over the last axis, written out (an elementwise op for XLA)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


# --- ray / triangle tests -----------------------------------------------------------


#: Ray offsets are this times the magnitude of the point they leave (at least 1).
EPS_REL = 1e-4

#: ... and at least this fraction of ``eps_offset`` (1e-6 times the scene scale,
#: some 17 float32 ulps of the largest coordinate, ten times the rounding error of a
#: ray-triangle test against the scene's largest triangles: no acne on them).
EPS_FLOOR = 1e-2


def eps_at(scene: TriangleScene, point):
    """The ray offset at ``point`` ([..., 3]): ``EPS_REL * max(1, max_i |p_i|)``, at
    least ``EPS_FLOOR * eps_offset`` (see "Epsilon policy" in the module docstring)."""
    a = jnp.abs(jnp.asarray(point, jnp.float32))
    m = jnp.maximum(jnp.maximum(a[..., 0], a[..., 1]), a[..., 2])
    return jnp.maximum(EPS_REL * jnp.maximum(1.0, m), EPS_FLOOR * scene.eps_offset)


def _rows(scene: TriangleScene, multiple: int = 1):
    """[13, P'] rows of the intersection primitives (see the module docstring), P
    padded to a multiple of ``multiple`` with all-zero rows (det = 0: never hit)."""
    rows = scene.rows
    pad = -rows.shape[1] % multiple
    return jnp.pad(rows, ((0, 0), (0, pad))) if pad else rows


def _test(c, o, d):
    """(t, hit, b1, b2) of the ray (o, d) (component tuples) against the primitive(s)
    of rows ``c`` (each row a scalar or an array): Möller–Trumbore's t and barycentric
    test, b1 + b2 <= 1 for a triangle (shape c[12] = 1), max(b1, b2) <= 1 for a
    parallelogram (c[12] = 0)."""
    ox, oy, oz = o
    dx, dy, dz = d
    rx, ry, rz = ox - c[0], oy - c[1], oz - c[2]
    det = dx * c[3] + dy * c[4] + dz * c[5]
    tt = -(rx * c[3] + ry * c[4] + rz * c[5])
    px, py, pz = det * rx + tt * dx, det * ry + tt * dy, det * rz + tt * dz
    inv_det = 1.0 / jnp.where(det != 0.0, det, 1.0)
    t = tt * inv_det
    b1 = (px * c[6] + py * c[7] + pz * c[8]) * inv_det
    b2 = (px * c[9] + py * c[10] + pz * c[11]) * inv_det
    hit = (
        (det != 0.0)
        & (jnp.minimum(b1, b2) >= -_BARY_EPS)
        & (jnp.maximum(b1, b2) + c[12] * jnp.minimum(b1, b2) <= 1.0 + _BARY_EPS)
        & (t > 0.0)
    )
    return t, hit, b1, b2


def _xyz(v):
    return v[0], v[1], v[2]


_MISS = 0x7F800000  # bits of +inf: above the key of every finite t > 0


def _nearest(scene: TriangleScene, origin, direction, skip):
    """(t, triangle) of the nearest hit, t = inf where none (triangle is then 0);
    ``skip`` is a primitive index (-1: none)."""
    n = scene.rows.shape[1]
    unroll = min(_UNROLL, n)
    block = min(-(-n // unroll) * unroll, _BLOCK - _BLOCK % unroll)
    blocks = -(-n // block)
    rows = _rows(scene, block)
    bits = max(1, (block - 1).bit_length())
    low = jnp.int32((1 << bits) - 1)
    miss = jnp.int32(_MISS)
    o, d = _xyz(origin), _xyz(direction)

    def block_nearest(b, carry):
        t_best, prim = carry
        first = b * block

        def step(j, key):
            i = first + j
            t, hit, _, _ = _test(jax.lax.dynamic_index_in_dim(rows, i, 1, False), o, d)
            k = (jax.lax.bitcast_convert_type(t, jnp.int32) & ~low) | j
            return jnp.minimum(key, jnp.where(hit & (i != skip), k, miss))

        key = jax.lax.fori_loop(0, block, step, miss, unroll=unroll)
        i = first + (key & low)
        # the winner again, exactly (float32 t), and which of its triangles was hit
        t, _, b1, b2 = _test(jnp.take(rows, i, axis=1, mode="clip"), o, d)
        tri = jnp.take(scene.prim_tris, i, axis=1, mode="clip")
        tri = jnp.where(b2 > b1, tri[1], tri[0])
        closer = (key < miss) & (t < t_best)
        return jnp.where(closer, t, t_best), jnp.where(closer, tri, prim)

    init = (jnp.float32(jnp.inf), jnp.int32(0))
    if blocks == 1:
        return block_nearest(0, init)
    return jax.lax.fori_loop(0, blocks, block_nearest, init)


# --- BVH traversal ----------------------------------------------------------------

_ORDERINGS = 6  # threadings of the BVH, one per (axis, sign) of the ray direction
_LINK, _PRIM = 13, 14  # columns of an item's link and primitive


def has_bvh(scene: TriangleScene) -> bool:
    """Whether ``scene`` carries a BVH (static: from the shapes)."""
    return scene.bvh.shape[0] > 0


def _inverse(d):
    """1 / d per component, zero components made tiny (no 0 * inf in the slabs)."""
    return tuple(1.0 / jnp.where(jnp.abs(x) > 1e-30, x, 1e-30) for x in d)


def _box_hit(row, o, inv, t_far):
    """Whether the ray (o, 1/d = inv) meets the box row[0:3]-row[3:6] at
    0 <= t <= t_far (slab test)."""
    near, far = jnp.float32(0.0), t_far
    for k in range(3):
        t0 = (row[k] - o[k]) * inv[k]
        t1 = (row[3 + k] - o[k]) * inv[k]
        near = jnp.maximum(near, jnp.minimum(t0, t1))
        far = jnp.minimum(far, jnp.maximum(t0, t1))
    return near <= far


def _ordering(d):
    """The threading a ray walks: 2 * (axis it travels most along) + (sign < 0)."""
    ax, ay, az = (jnp.abs(x) for x in d)
    axis = jnp.where((ax >= ay) & (ax >= az), 0, jnp.where(ay >= az, 1, 2))
    along = jnp.where(axis == 0, d[0], jnp.where(axis == 1, d[1], d[2]))
    return 2 * axis + (along < 0.0)


#: Widths of the walk's stages, as divisors of the batch: once the lanes still
#: walking fit in the next stage, they are gathered into it (see ``_walk``).
_STAGES = (2, 8, 32)
_MIN_STAGE = 64  # no stage narrower than this


def _walk(scene: TriangleScene, lanes, carry, step, t_far, more=None):
    """The stackless walk of a batch of rays through the BVH (arrays [B] per lane).

    ``lanes`` holds each ray's ``o``, ``d`` (component tuples) and what ``step``
    needs; ``carry`` its running result.  At each position of its threading a lane
    reads one item (an internal node's box, or a primitive): ``step(row, is_prim,
    lanes, carry) -> carry`` scores it (``row``: its 16 floats as [B] columns; only
    a primitive item can be hit); the lane goes to the next position (the first
    child) where an internal node's box is hit at t <= ``t_far(lanes, carry)``,
    else to the skip link (the position after the item's subtree); it is done past
    the last position, or where ``more(carry)`` is false.

    All lanes step together, so a loop runs as long as its slowest lane: once the
    lanes still walking fit in B / 2 (then B / 8, B / 32), they are gathered into a
    narrower loop, and their results are put back in place at the end.
    """
    n = scene.bvh.shape[0] // _ORDERINGS
    width = jax.tree.leaves(carry)[0].shape[0]

    def body(lanes, state):
        pos, carry = state
        row = jnp.take(scene.bvh, lanes["base"] + pos, axis=0, mode="clip")
        row = [row[:, k] for k in range(_PRIM + 1)]
        link = row[_LINK].astype(jnp.int32)
        is_prim = link < 0
        box_hit = _box_hit(row, lanes["o"], lanes["inv"], t_far(lanes, carry))
        nxt = jnp.where(
            box_hit & ~is_prim, pos + 1, jnp.where(is_prim, -1 - link, link)
        )
        walking = _walking(state)
        new = step(row, is_prim & walking, lanes, carry)
        return jnp.where(walking, nxt, pos), new

    def _walking(state):
        going = state[0] < n
        return going if more is None else going & more(state[1])

    lanes = dict(lanes, inv=_inverse(lanes["d"]), base=_ordering(lanes["d"]) * n)
    state = (jnp.zeros(width, jnp.int32), carry)
    widths = [width // k for k in _STAGES if width // k >= _MIN_STAGE] + [0]
    taken = []
    for narrower in widths:
        state = jax.lax.while_loop(
            lambda st, w=narrower: jnp.sum(_walking(st)) > w,
            lambda st, ln=lanes: body(ln, st),
            state,
        )
        if not narrower:
            break
        order = jnp.argsort(~_walking(state), stable=True)[:narrower]
        taken.append((order, state))
        lanes, state = jax.tree.map(lambda x, i=order: x[i], (lanes, state))
    for order, wider in reversed(taken):
        state = jax.tree.map(lambda w, x, i=order: w.at[i].set(x), wider, state)
    return state[1]


def _broadcast(axis_size, batched, args):
    """``args`` with a leading axis of ``axis_size`` on every leaf."""
    return jax.tree.map(
        lambda x, b: x if b else jnp.broadcast_to(x, (axis_size, *jnp.shape(x))),
        args, batched,
    )  # fmt: skip


def _one_ray(batched_fn):
    """``batched_fn(scene, *rays)`` (each ray argument [B, ...]) as a function of
    one ray whose ``vmap`` calls ``batched_fn`` on the whole batch: the walk sees
    all lanes, so that it can gather the ones still walking (``_walk``)."""

    def plain(scene, *ray):
        out = batched_fn(scene, *(jnp.expand_dims(x, 0) for x in ray))
        return jax.tree.map(lambda x: x[0], out)

    one = jax.custom_batching.custom_vmap(plain)

    @one.def_vmap
    def rule(axis_size, in_batched, scene, *ray):
        scene_batched, *ray_batched = in_batched
        if any(jax.tree.leaves(scene_batched)):  # a batch of scenes: lane by lane
            axes = (jax.tree.map(lambda b: 0 if b else None, scene_batched),
                    *(0 if b else None for b in ray_batched))  # fmt: skip
            out = jax.vmap(plain, in_axes=axes)(scene, *ray)
        else:
            out = batched_fn(scene, *_broadcast(axis_size, tuple(ray_batched), ray))
        return out, jax.tree.map(lambda _: True, out)

    return one


def _bvh_nearest_batch(scene: TriangleScene, origin, direction, skip):
    o = tuple(origin[:, k] for k in range(3))
    d = tuple(direction[:, k] for k in range(3))

    def step(row, is_prim, lanes, carry):
        t_best, prim = carry
        t, hit, _, _ = _test(row, lanes["o"], lanes["d"])
        here = row[_PRIM].astype(jnp.int32)
        t_hit = jnp.where(is_prim & hit & (here != lanes["skip"]), t, jnp.inf)
        return jnp.minimum(t_hit, t_best), jnp.where(t_hit < t_best, here, prim)

    width = origin.shape[0]
    init = (jnp.full(width, jnp.inf, jnp.float32), jnp.zeros(width, jnp.int32))
    lanes = {"o": o, "d": d, "skip": skip}
    t, prim = _walk(scene, lanes, init, step, lambda lanes, c: c[0])
    # the winner again, for which of its triangles was hit (b1 >= b2 or not)
    _, _, b1, b2 = _test(jnp.take(scene.rows, prim, axis=1, mode="clip"), o, d)
    tri = jnp.take(scene.prim_tris, prim, axis=1, mode="clip")
    return t, jnp.where(b2 > b1, tri[1], tri[0])


def _bvh_occluded_batch(scene: TriangleScene, origin, direction, t_min, t_max, skip_p,
                        skip_q):  # fmt: skip
    o = tuple(origin[:, k] for k in range(3))
    w = tuple(direction[:, k] for k in range(3))

    def step(row, is_prim, lanes, blocked):
        t, hit, _, _ = _test(row, lanes["o"], lanes["d"])
        here = row[_PRIM].astype(jnp.int32)
        hit = hit & (t > lanes["t_min"]) & (t < lanes["t_max"])
        hit = hit & (here != lanes["skip_p"]) & (here != lanes["skip_q"])
        return blocked | (is_prim & hit)

    lanes = {"o": o, "d": w, "t_min": t_min, "t_max": t_max, "skip_p": skip_p,
             "skip_q": skip_q}
    init = jnp.zeros(origin.shape[0], bool)
    return _walk(scene, lanes, init, step, lambda lanes, c: lanes["t_max"],
                 more=lambda c: ~c)  # fmt: skip


_bvh_nearest_ray = _one_ray(_bvh_nearest_batch)
_bvh_occluded_ray = _one_ray(_bvh_occluded_batch)


def _bvh_nearest(scene: TriangleScene, origin, direction, skip):
    """``_nearest`` through the BVH."""
    return _bvh_nearest_ray(scene, origin, direction, jnp.asarray(skip, jnp.int32))


def _prim_of(scene: TriangleScene, triangle):
    """The primitive holding ``triangle`` (-1 stays -1: nothing to skip)."""
    return jnp.where(triangle >= 0, _take(scene.tri_prim, triangle), -1)


def _take(a, prim):
    return jnp.take(a, prim, axis=0, mode="clip")


def intersect(scene: TriangleScene, ray: Ray, skip=-1) -> Hit:
    """First triangle hit along ``ray``, ignoring triangle ``skip`` (the origin's;
    with it the parallelogram it belongs to, whose other half is coplanar)."""
    nearest = _bvh_nearest if has_bvh(scene) else _nearest
    t_hit, prim = nearest(scene, ray.origin, ray.direction, _prim_of(scene, skip))
    valid = jnp.isfinite(t_hit)
    n = _take(scene.normal, prim)
    front = _dot3(n, ray.direction) < 0.0
    point = ray.origin + jnp.where(valid, t_hit, 0.0) * ray.direction
    # One-sided materials: the back of a surface is black (neither reflects nor emits).
    lit = valid & front
    return Hit(
        valid=valid,
        t=jnp.where(valid, t_hit, 0.0),
        point=point,
        normal=jnp.where(front, n, -n),
        albedo=jnp.where(lit, _take(scene.albedo, prim), 0.0),
        emission=jnp.where(lit, _take(scene.emission, prim), 0.0),
        prim=jnp.where(valid, prim, -1),
    )


def occluded(scene: TriangleScene, p, q, skip_p=-1, skip_q=-1):
    """Whether the open segment p–q is blocked (endpoints' own triangles ignored)."""
    d = q - p
    dist = jnp.sqrt(_dot3(d, d))
    direction = d / jnp.where(dist > 0.0, dist, 1.0)
    eps = eps_at(scene, p)
    t_max = dist - eps - eps_at(scene, q)
    skip_p, skip_q = _prim_of(scene, skip_p), _prim_of(scene, skip_q)
    if has_bvh(scene):
        return _bvh_occluded_ray(scene, p, direction, eps, t_max, skip_p, skip_q)
    n = scene.rows.shape[1]
    unroll = min(2 * _UNROLL, n)
    rows = _rows(scene, unroll)
    o, w = _xyz(p), _xyz(direction)

    def step(i, blocked):
        t, hit, _, _ = _test(jax.lax.dynamic_index_in_dim(rows, i, 1, False), o, w)
        hit = hit & (t > eps) & (t < t_max) & (i != skip_p) & (i != skip_q)
        return blocked | hit

    return jax.lax.fori_loop(0, rows.shape[1], step, jnp.bool_(False), unroll=unroll)


# --- scene operations -------------------------------------------------------------


def _intersect(scene: TriangleScene, ray: Ray) -> Hit:
    return intersect(scene, ray)


def _visible(scene: TriangleScene, p, q):
    return ~occluded(scene, p, q)


def _pick(cdf, u):
    method = "compare_all" if cdf.shape[0] <= _DENSE_PICK else "scan"
    i = jnp.searchsorted(cdf, u, side="right", method=method)
    return jnp.clip(i, 0, cdf.shape[0] - 1).astype(jnp.int32)


def _point_on(scene: TriangleScene, prim, u2):
    b = warps.sample_uniform_triangle(u2)
    v0, e1, e2 = (_take(a, prim) for a in (scene.v0, scene.e1, scene.e2))
    return v0 + b[1] * e1 + b[2] * e2


def _sample_emitter(scene: TriangleScene, u, ref_point, selection: str = "power"):
    del ref_point
    row = _selection_index(selection)
    light = _pick(scene.light_cdf[row], u[2])
    prim = _take(scene.emitters, light)
    pmf = scene.light_pmf[row, prim]
    return EmitterSample(
        point=_point_on(scene, prim, u[:2]),
        normal=_take(scene.normal, prim),
        emission=_take(scene.emission, prim),
        pdf_area=pmf / _take(scene.area, prim),
        prim=prim,
    )


def _emitter_pdf_area(scene: TriangleScene, hit: Hit, ref_point, selection="power"):
    del ref_point
    row = _selection_index(selection)
    prim = jnp.maximum(hit.prim, 0)
    pdf = scene.light_pmf[row, prim] / scene.area[prim]
    emits = hit.valid & jnp.any(hit.emission > 0.0)
    return jnp.where(emits, pdf, 0.0)


def _spawn(scene: TriangleScene, point, normal, direction):
    side = jnp.where(_dot3(normal, direction) >= 0.0, 1.0, -1.0)
    return point + (side * eps_at(scene, point)) * normal


def _total_area(scene: TriangleScene):
    return scene.total_area


def _sample_surface(scene: TriangleScene, u):
    prim = _pick(scene.area_cdf, u[2])
    point = _point_on(scene, prim, u[:2])
    return (
        point,
        _take(scene.normal, prim),
        _take(scene.albedo, prim),
        _take(scene.emission, prim),
        prim,
        1.0 / scene.total_area,
    )


base.register(
    TriangleScene,
    base.SceneOps(
        intersect=_intersect,
        visible=_visible,
        sample_emitter=_sample_emitter,
        emitter_pdf_area=_emitter_pdf_area,
        spawn=_spawn,
        total_area=_total_area,
        sample_surface=_sample_surface,
    ),
)
