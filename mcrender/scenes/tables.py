"""The tables of a :class:`~mcrender.scenes.triangles.TriangleScene`, from triangles.

Host side only: numpy, no tracing.  The loaders (:mod:`mcrender.scenes.loaders`) turn a
file into a :class:`MeshData` (per-triangle arrays as the file gives them); this module
checks it (:func:`validate`), orients it (:func:`orient`), finds what to leave out
(:func:`is_degenerate`) and builds every table the estimators read (:func:`build`):
e1/e2, unit front normals, areas, the area CDF, the light-selection tables, the
intersection rows (:func:`intersection_table`) and, for larger scenes, the BVH's
items (:func:`acceleration_table`).  :func:`from_arrays` does all of it
for arrays given in code.

Orientation: the front side of a triangle is the one its vertices wind
counter-clockwise around, ``n = normalize((v1 - v0) x (v2 - v0))``.  A triangle whose
reference normal (from the file, see the loaders; the mean of its corners' normals)
points the other way has its ``v1`` and ``v2`` swapped, so the stored winding always
agrees with ``normal``.

Degenerate triangles -- twice the area at most ``1e-7 * (longest edge)^2``, which
includes exactly zero, or an area that is zero in float32 -- have no normal and no
sampling density: :func:`~mcrender.scenes.mesh.load` drops them (and says so),
:func:`from_arrays` rejects them.

Light selection (the rows of ``light_cdf``/``light_pmf``, in ``LIGHT_SELECTION``
order): ``"power"`` in proportion to the emitted power of a one-sided Lambertian
emitter, ``Phi = pi * A * L_e``, measured by the Rec. 709 luminance of ``L_e``
(weights 0.2126, 0.7152, 0.0722; the constant pi cancels); ``"uniform"`` 1/E per
emitting triangle; ``"area"`` in proportion to A.  Every CDF ends at exactly 1.0.
A scene with no emitter carries one dummy entry (``emitters = [0]``, ``light_cdf`` =
1, ``light_pmf`` = 0 everywhere), so its shapes stay valid and every emitter pdf is 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import jax
import numpy as np

from mcrender import types
from mcrender.scenes import bvh
from mcrender.scenes.base import SceneError
from mcrender.scenes.triangles import LIGHT_SELECTION, TriangleScene

__all__ = [
    "MeshData",
    "validate",
    "check_count",
    "orient",
    "is_degenerate",
    "normalize_rows",
    "build",
    "from_arrays",
    "intersection_table",
    "parallelogram_pairs",
    "luminance",
    "LUMINANCE_WEIGHTS",
    "PARALLELOGRAM_TOL",
    "MAX_TRIANGLES",
    "MAX_COORDINATE",
    "MAX_EMISSION",
    "ACCELERATIONS",
    "BVH_FROM",
    "acceleration_table",
]

#: Rec. 709 / sRGB-primaries luminance weights of linear RGB.
LUMINANCE_WEIGHTS = types.LUMINANCE

_DEGENERATE_REL = 1e-7

#: The most triangles a scene may have: the bound keeps a hostile file from
#: exhausting memory or time while it is read and its BVH built.
MAX_TRIANGLES = 1_000_000

#: The largest coordinate magnitude.  The intersection test runs in float32 and
#: forms products of three coordinates (``(r . n0)`` with ``n0 = a x b``), which
#: overflow float32 (3.4e38) beyond about 7e12; this bound leaves a margin.
MAX_COORDINATE = 1e12

#: The largest emitted radiance in a channel: stored in float32 and multiplied by
#: path throughputs and inverse pdfs, it must stay far below float32's 3.4e38.
MAX_EMISSION = 1e30


def luminance(rgb) -> np.ndarray:
    """Rec. 709 luminance ``0.2126 R + 0.7152 G + 0.0722 B`` of linear RGB [..., 3]."""
    return np.asarray(rgb, dtype=np.float64) @ np.asarray(LUMINANCE_WEIGHTS)


@dataclass
class MeshData:
    """Per-triangle host arrays as a loader read them, before validation.

    Every loader returns one, so :func:`~mcrender.scenes.mesh.load` checks, orients
    and tabulates every format the same way.  ``names``/``materials`` label the
    triangles in error messages and in ``LoadedScene``.
    """

    vertices: np.ndarray  # [T, 3, 3] float64
    albedo: np.ndarray  # [T, 3]
    emission: np.ndarray  # [T, 3]
    normals: np.ndarray | None  # [T, 3] reference normal (zero: none), or None
    names: list[str] = field(default_factory=list)
    materials: list[str] = field(default_factory=list)


def _label(tris: MeshData, t: int) -> str:
    """``triangle t (object 'o', material 'm')``: how messages name a triangle."""
    parts = []
    if tris.names:
        parts.append(f"object {tris.names[t]!r}")
    if tris.materials:
        parts.append(f"material {tris.materials[t]!r}")
    return f"triangle {t}" + (f" ({', '.join(parts)})" if parts else "")


def validate(tris: MeshData, where: str) -> None:
    """Check what the tables need: 1 to :data:`MAX_TRIANGLES` triangles, finite
    coordinates of magnitude at most :data:`MAX_COORDINATE`, albedo in [0, 1] and
    emission in [0, :data:`MAX_EMISSION`].

    Raises:
        SceneError: ``where`` (the file), what is wrong and the first culprit.
    """
    if len(tris.vertices) == 0:
        raise SceneError(f"{where}: no triangles")
    check_count(where, "triangles", len(tris.vertices), MAX_TRIANGLES)
    bad = ~np.all(np.isfinite(tris.vertices), axis=(1, 2))
    if bad.any():
        t = int(np.flatnonzero(bad)[0])
        raise SceneError(
            f"{where}: NaN or infinite vertex coordinate in {int(bad.sum())} "
            f"triangle(s), first {_label(tris, t)}: {tris.vertices[t].tolist()}"
        )
    bad = np.abs(tris.vertices).max(axis=(1, 2)) > MAX_COORDINATE
    if bad.any():
        t = int(np.flatnonzero(bad)[0])
        raise SceneError(
            f"{where}: a vertex coordinate exceeds {MAX_COORDINATE:g} in magnitude "
            f"(the float32 intersection test would overflow) in {int(bad.sum())} "
            f"triangle(s), first {_label(tris, t)}: {tris.vertices[t].tolist()}"
        )
    for what, values, upper in (
        ("albedo", tris.albedo, 1.0),
        ("emission", tris.emission, MAX_EMISSION),
    ):
        ok = np.isfinite(values) & (values >= 0.0) & (values <= upper)
        bad = ~np.all(ok, axis=1)
        if bad.any():
            t = int(np.flatnonzero(bad)[0])
            domain = "[0, 1]" if upper == 1.0 else f">= 0 and at most {upper:g}"
            raise SceneError(
                f"{where}: {what} must be {domain} in every channel, "
                f"{_label(tris, t)} has {values[t].tolist()}"
            )


def check_count(where: str, what: str, count: int, limit: int) -> None:
    """Raise a SceneError naming ``where`` when ``count`` of ``what`` exceed ``limit``
    (checked by the loaders before they allocate, and by :func:`validate`)."""
    if count > limit:
        raise SceneError(
            f"{where}: {count:,} {what}, more than the {limit:,} a scene may have"
        )


def orient(vertices: np.ndarray, normals: np.ndarray | None) -> np.ndarray:
    """Swap v1, v2 where the winding normal disagrees with the reference normal.

    ``normals`` [T, 3] (zero rows: keep the winding) or None (keep every winding);
    the input is not modified.
    """
    if normals is None:
        return vertices
    cross = np.cross(vertices[:, 1] - vertices[:, 0], vertices[:, 2] - vertices[:, 0])
    flip = np.einsum("ij,ij->i", cross, normals) < 0.0
    if not flip.any():
        return vertices
    out = vertices.copy()
    out[flip, 1] = vertices[flip, 2]
    out[flip, 2] = vertices[flip, 1]
    return out


def is_degenerate(vertices: np.ndarray) -> np.ndarray:
    """bool [T]: twice the area <= 1e-7 (longest edge)^2, or zero area in float32."""
    e1 = vertices[:, 1] - vertices[:, 0]
    e2 = vertices[:, 2] - vertices[:, 0]
    e3 = vertices[:, 2] - vertices[:, 1]
    twice_area = np.linalg.norm(np.cross(e1, e2), axis=1)
    longest_sq = np.max(np.stack([np.sum(e * e, axis=1) for e in (e1, e2, e3)]), axis=0)
    return (twice_area <= _DEGENERATE_REL * longest_sq) | (
        np.float32(0.5 * twice_area) == 0.0
    )


def normalize_rows(v: np.ndarray) -> np.ndarray:
    """Unit rows of ``v`` [..., 3]; zero rows stay zero (a missing normal)."""
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.where(n > 0.0, v / np.where(n > 0.0, n, 1.0), 0.0)


#: How rays find the primitives they hit: ``"auto"`` (a BVH from :data:`BVH_FROM`
#: primitives on, else every primitive), ``"bvh"`` or ``"dense"`` (every primitive).
ACCELERATIONS = ("auto", "bvh", "dense")

#: The fewest primitives for which ``"auto"`` builds a BVH (measured:
#: benchmarks/README.md, "Sublinear in triangles").
BVH_FROM = 400

#: BVH boxes are padded by this times the scene scale on every side (above the
#: barycentric margin and float32 rounding, far below any feature).
BVH_PAD = 1e-5


def build(
    vertices: np.ndarray,
    albedo: np.ndarray,
    emission: np.ndarray,
    *,
    require_emitter: bool,
    where: str,
    pair_quads: bool = True,
    accel: str = "auto",
) -> TriangleScene:
    """Every table of a TriangleScene from validated, oriented, non-degenerate input.

    Args:
        vertices: [T, 3, 3] float64 triangles, oriented (:func:`orient`).
        albedo: [T, 3] diffuse reflectance.
        emission: [T, 3] emitted radiance.
        require_emitter: raise when nothing emits (else one dummy light entry).
        where: names the source in messages.
        pair_quads: test parallelogram pairs as one primitive
            (:func:`intersection_table`).
        accel: one of :data:`ACCELERATIONS` (:func:`acceleration_table`).
    """
    if accel not in ACCELERATIONS:
        raise SceneError(
            f"{where}: accel must be one of {ACCELERATIONS}, got {accel!r}"
        )
    v0 = vertices[:, 0]
    e1 = vertices[:, 1] - v0
    e2 = vertices[:, 2] - v0
    cross = np.cross(e1, e2)
    twice_area = np.linalg.norm(cross, axis=1)
    normal = cross / twice_area[:, None]
    area = 0.5 * twice_area
    total_area = float(area.sum())
    area_cdf = np.cumsum(area) / total_area
    area_cdf[-1] = 1.0

    n_tri = len(vertices)
    emitters = np.flatnonzero(np.any(emission > 0.0, axis=1))
    light_pmf = np.zeros((len(LIGHT_SELECTION), n_tri))
    if emitters.size:
        area_e = area[emitters]
        weights = {
            # pi * A * luminance(L_e); the constant pi cancels in the normalisation.
            "power": area_e * luminance(emission[emitters]),
            "uniform": np.ones(emitters.size),
            "area": area_e,
        }
        for row, strategy in enumerate(LIGHT_SELECTION):
            w = weights[strategy]
            light_pmf[row, emitters] = w / w.sum()
        light_cdf = np.cumsum(light_pmf[:, emitters], axis=1)
        light_cdf /= light_cdf[:, -1:]
        light_cdf[:, -1] = 1.0
    else:
        if require_emitter:
            raise SceneError(
                f"{where}: no emitter (no triangle has emission > 0), but one is "
                "required"
            )
        emitters = np.zeros(1, dtype=np.int64)
        light_cdf = np.ones((len(LIGHT_SELECTION), 1))

    scale = max(1.0, float(np.abs(vertices).max()))
    rows, prim_tris, tri_prim = intersection_table(vertices, pair=pair_quads)
    items = acceleration_table(vertices, rows, prim_tris, accel)
    f32, i32 = np.float32, np.int32
    return TriangleScene(
        v0=_device(v0, f32),
        e1=_device(e1, f32),
        e2=_device(e2, f32),
        normal=_device(normal, f32),
        albedo=_device(albedo, f32),
        emission=_device(emission, f32),
        area=_device(area, f32),
        area_cdf=_device(area_cdf, f32),
        emitters=_device(emitters, i32),
        light_cdf=_device(light_cdf, f32),
        light_pmf=_device(light_pmf, f32),
        eps_offset=_device(1e-4 * scale, f32),
        total_area=_device(total_area, f32),
        rows=_device(rows, f32),
        prim_tris=_device(prim_tris, i32),
        tri_prim=_device(tri_prim, i32),
        bvh=_device(items, f32),
    )


def _device(values, dtype) -> jax.Array:
    """``values`` as a device array of ``dtype``, converted by NumPy (the same
    rounding): ``jnp.asarray(x, dtype)`` of a float64 array compiles a conversion
    program, one per table and process (about 20 ms each, cache hits included)."""
    return jax.device_put(np.asarray(values, dtype))


def acceleration_table(vertices, rows, prim_tris, accel: str = "auto") -> np.ndarray:
    """``TriangleScene.bvh``: the BVH's items in six threadings.

    ``"bvh"`` (or ``"auto"`` with at least :data:`BVH_FROM` primitives) builds a
    SAH BVH with one primitive per leaf (:func:`mcrender.scenes.bvh.build`, boxes
    padded by :data:`BVH_PAD` times the scene scale and rounded outwards to float32)
    over the primitives' bounds (the union of their triangles'), and lists its N
    items in the six preorders of :func:`mcrender.scenes.bvh.thread` (nearer child
    first for a ray travelling along +x, -x, +y, -y, +z, -z).  An item is 16 floats:
    an internal node's box (lo, hi; zeros after) or a leaf's primitive row (the 13 of
    ``rows``), then its link -- the position after its subtree, or -1 minus it for a
    primitive -- and the primitive's index (-1 for a node), integers held exactly.
    Otherwise (``"dense"``, or ``"auto"`` below the threshold) there is no item.

    Returns:
        [6 N, 16] float64 (N = 2P - 1), or [0, 16].
    """
    n_rows, n_prim = rows.shape
    if accel == "dense" or (accel == "auto" and n_prim < BVH_FROM):
        return np.zeros((0, 16))
    v = np.asarray(vertices, np.float64)
    corners = np.concatenate([v[prim_tris[0]], v[prim_tris[1]]], axis=1)
    scale = max(1.0, float(np.abs(v).max()))
    tree = bvh.build(
        corners.min(axis=1), corners.max(axis=1), leaf_size=1, pad=BVH_PAD * scale
    )
    n_items = len(tree.second)
    if n_items >= 1 << 24:  # the links must stay exact float32 integers
        raise SceneError(f"{n_prim} primitives: too many for the BVH's links")
    is_prim = tree.count > 0
    prim = np.where(is_prim, tree.order[tree.first], -1)
    data = np.zeros((n_items, n_rows))
    # float32 boxes that still hold the float64 ones
    data[:, :3] = np.nextafter(tree.lo.astype(np.float32), -np.inf)
    data[:, 3:6] = np.nextafter(tree.hi.astype(np.float32), np.inf)
    data[is_prim] = rows[:, prim[is_prim]].T
    items = np.zeros((len(bvh.ORDERINGS), n_items, 16))
    for k, (axis, sign) in enumerate(bvh.ORDERINGS):
        node, skip = bvh.thread(tree, axis, sign)
        items[k, :, :n_rows] = data[node]
        items[k, :, n_rows] = np.where(is_prim[node], -1 - skip, skip)
        items[k, :, n_rows + 1] = prim[node]
    return items.reshape(-1, 16)


#: Two triangles sharing an edge form a parallelogram when their opposite corners r, s
#: and the edge's ends p, q satisfy |r + s - p - q| <= this times the scene scale.
PARALLELOGRAM_TOL = 1e-7


def parallelogram_pairs(vertices: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Greedy pairs (t1, t2, c1, c2) of triangles that share an edge and together are a
    parallelogram; c1 is the corner of t1 opposite the edge, c2 the corner of t2.

    An edge is shared when exactly two triangles have it (bit-equal corners); each
    triangle joins at most one pair, the first in edge order."""
    scale = max(1.0, float(np.abs(vertices).max()))
    edges: dict[tuple, list[tuple[int, int]]] = {}
    keys = [[tuple(c) for c in tri] for tri in vertices.tolist()]
    for t, tri in enumerate(keys):
        for c in range(3):  # the edge opposite corner c
            a, b = tri[(c + 1) % 3], tri[(c + 2) % 3]
            edges.setdefault((min(a, b), max(a, b)), []).append((t, c))
    paired = np.zeros(len(vertices), bool)
    pairs = []
    for (a, b), sharing in edges.items():
        if len(sharing) != 2:
            continue
        (t1, c1), (t2, c2) = sharing
        if t1 == t2 or paired[t1] or paired[t2]:
            continue
        gap = vertices[t1, c1] + vertices[t2, c2] - np.asarray(a) - np.asarray(b)
        if np.abs(gap).max() <= PARALLELOGRAM_TOL * scale:
            paired[[t1, t2]] = True
            pairs.append((t1, t2, c1, c2))
    return pairs


def intersection_table(vertices, pair: bool = True):
    """The primitives that rays are tested against, as rows for ``triangles._test``.

    Two triangles that share an edge and form a parallelogram are tested as *one*
    parallelogram (half the tests for meshes of quads, such as the Cornell box: every
    one of its 36 triangles pairs up); the others as triangles.  Each primitive is an
    origin p and edges a, b, hit where p + b1 a + b2 b with b1, b2 >= 0 and
    max(b1, b2) + s min(b1, b2) <= 1: s = 1 for a triangle (b1 + b2 <= 1), s = 0 for a
    parallelogram.  Computed in float64 on the host (the Havel–Herout rows of
    ``triangles``), then stored in float32.

    Args:
        vertices: [T, 3, 3] oriented triangles.
        pair: False tests every triangle on its own (the baseline of the benchmark).

    Returns:
        ``rows`` [13, P] (p, n0 = a x b, n1 = (b x n0)/|n0|², n2 = (n0 x a)/|n0|², s),
        ``prim_tris`` int32 [2, P] (the triangle hit where b1 >= b2, and where b2 > b1),
        ``tri_prim`` int32 [T] (the primitive each triangle belongs to).
    """
    v = np.asarray(vertices, np.float64)
    n_tri = len(v)
    pairs = parallelogram_pairs(v) if pair else []
    in_pair = np.zeros(n_tri, bool)
    origin, edge_a, edge_b, shape, tris = [], [], [], [], []
    for t1, t2, c1, c2 in pairs:
        # the shared edge runs p -> q; t1 = (p, r, q) holds b1 >= b2, t2 = (p, q, s)
        p = v[t1, (c1 + 1) % 3]
        origin.append(p)
        edge_a.append(v[t1, c1] - p)
        edge_b.append(v[t2, c2] - p)
        shape.append(0.0)
        tris.append((t1, t2))
        in_pair[[t1, t2]] = True
    for t in np.flatnonzero(~in_pair):
        origin.append(v[t, 0])
        edge_a.append(v[t, 1] - v[t, 0])
        edge_b.append(v[t, 2] - v[t, 0])
        shape.append(1.0)
        tris.append((t, t))
    o, a, b = np.array(origin), np.array(edge_a), np.array(edge_b)
    n0 = np.cross(a, b)
    inv = 1.0 / np.sum(n0 * n0, axis=1, keepdims=True)
    n1 = np.cross(b, n0) * inv
    n2 = np.cross(n0, a) * inv
    rows = np.concatenate([o.T, n0.T, n1.T, n2.T, np.array(shape)[None]], axis=0)
    prim_tris = np.array(tris, np.int64).T
    tri_prim = np.empty(n_tri, np.int64)
    for i, (t1, t2) in enumerate(tris):
        tri_prim[[t1, t2]] = i
    return rows, prim_tris, tri_prim


def _rgb_rows(value, n: int, name: str) -> np.ndarray:
    """``value`` as [n, 3] float64 rows (a single [3] is broadcast)."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise SceneError(
            f"from_arrays: {name} must be numbers, got {value!r}"
        ) from None
    if arr.shape == (3,):
        arr = np.broadcast_to(arr, (n, 3))
    if arr.shape != (n, 3):
        raise SceneError(
            f"from_arrays: {name} must have shape [T, 3] or [3] with T = {n}, "
            f"got {arr.shape}"
        )
    return np.array(arr)


def from_arrays(
    vertices,
    albedo,
    emission,
    normals=None,
    *,
    require_emitter: bool = False,
    pair_quads: bool = True,
    accel: str = "auto",
) -> TriangleScene:
    """A :class:`TriangleScene` from world-space triangles and their materials.

    Builds e1/e2, the unit front normals, areas, the area CDF, the emitter list and
    the light-selection pmfs/CDFs of every strategy (see the module docstring), the
    largest ray offset ``eps_offset = 1e-4 * max(1, max |coordinate|)`` (the offset at
    a point p is ``triangles.eps_at(p)``, relative to |p|) and the total area.

    Args:
        vertices: [T, 3, 3] corners of each triangle.
        albedo: [T, 3] (or [3] for all) linear-RGB diffuse reflectance in [0, 1].
        emission: [T, 3] (or [3]) emitted radiance L_e >= 0 of the front side; a
            triangle with any channel > 0 is an emitter.
        normals: optional [T, 3] (per triangle) or [T, 3, 3] (per corner, averaged)
            normals: a triangle whose winding normal points away from them is
            re-wound (v1 and v2 swapped).  Without them the winding decides.
        require_emitter: raise when no triangle emits (otherwise one dummy light
            entry with zero probability is stored).
        pair_quads: test pairs of triangles that form a parallelogram as one
            primitive (:func:`intersection_table`); False: every triangle alone.
        accel: ``"auto"``, ``"bvh"`` or ``"dense"`` (:func:`acceleration_table`).

    Returns:
        The scene; float32 arrays, ``emitters`` int32.

    Raises:
        SceneError: wrong shapes, no triangles, non-finite coordinates, albedo outside
            [0, 1] or negative emission, degenerate (zero-area) triangles, or no
            emitter where one is required.
    """
    where = "from_arrays"
    try:
        v = np.array(vertices, dtype=np.float64)
    except (TypeError, ValueError):
        raise SceneError(f"{where}: vertices must be numbers") from None
    if v.ndim != 3 or v.shape[1:] != (3, 3):
        raise SceneError(f"{where}: vertices must have shape [T, 3, 3], got {v.shape}")
    n = len(v)
    ref = None
    if normals is not None:
        ref = np.asarray(normals, dtype=np.float64)
        if ref.shape == (n, 3, 3):
            ref = normalize_rows(ref).sum(axis=1)
        if ref.shape != (n, 3):
            raise SceneError(
                f"{where}: normals must have shape [T, 3] or [T, 3, 3] with T = {n}, "
                f"got {ref.shape}"
            )
        ref = np.where(np.isfinite(ref), ref, 0.0)
    tris = MeshData(
        v, _rgb_rows(albedo, n, "albedo"), _rgb_rows(emission, n, "emission"), ref
    )
    validate(tris, where)
    bad = is_degenerate(tris.vertices)
    if bad.any():
        raise SceneError(
            f"{where}: {int(bad.sum())} degenerate (zero-area) triangle(s), first "
            f"index {int(np.flatnonzero(bad)[0])}; drop them before building"
        )
    return build(
        orient(tris.vertices, ref),
        tris.albedo,
        tris.emission,
        require_emitter=require_emitter,
        where=where,
        pair_quads=pair_quads,
        accel=accel,
    )
