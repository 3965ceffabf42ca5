"""A room lit only through a small skylight: a built-in scene where splitting pays.

The room is the box [-1, 1]^3 (walls of albedo 0.75, a green wall at x = +1, a red
one at x = -1, a grey box on the floor), closed except for a square opening of
half-width ``hole`` in the ceiling (y = 1), centred at (0.35, 1, -0.3).  A one-sided
square light of half-width 0.25 and radiance ``radiance`` faces down at y = 3 above
the opening; nothing else is outside (a ray leaving through the opening and missing
the light escapes).  Direct light reaches only a small patch of the floor and the
box below the opening; every other point the camera sees is lit indirectly, through
that patch.  A path from the camera gathers light only from the rare continuations
that reach the patch (or the opening): its future has a large second moment
relative to its cost, which is where EARS and ADRRS split (and roulette the paths
that wander away from it).

:func:`write` writes ``scene.obj``, ``scene.mtl`` and ``camera.json`` into a folder,
the layout of the shipped Cornell box; the package ships its output as the built-in
scene ``skylight-room`` (``mcrender/data/scenes/skylight-room``; a unit test checks
that :func:`write` reproduces it byte for byte).  30 triangles.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = ["NAME", "quads", "obj_text", "mtl_text", "camera", "write"]

#: the built-in scene's name (its folder under ``mcrender/data/scenes``)
NAME = "skylight-room"

MATERIALS = {
    "white": ((0.75, 0.75, 0.75), (0.0, 0.0, 0.0)),
    "red": ((0.63, 0.065, 0.05), (0.0, 0.0, 0.0)),
    "green": ((0.14, 0.45, 0.09), (0.0, 0.0, 0.0)),
    "grey": ((0.5, 0.5, 0.5), (0.0, 0.0, 0.0)),
}


def _quad(center, u, v):
    """Corners of the rectangle center ± u ± v, counter-clockwise seen from the
    side of u × v (its front)."""
    c, u, v = (np.asarray(x, np.float64) for x in (center, u, v))
    return [c - u - v, c + u - v, c + u + v, c - u + v]


def quads(hole: float = 0.2, radiance: float = 1000.0):
    """The scene as (name, material, corners [4, 3], emission RGB) rectangles."""
    hx, hz = 0.35, -0.3  # the opening's centre
    out = [
        ("floor", "white", _quad((0, -1, 0), (0, 0, 1), (1, 0, 0))),
        ("back", "white", _quad((0, 0, -1), (1, 0, 0), (0, 1, 0))),
        ("front", "white", _quad((0, 0, 1), (0, 1, 0), (1, 0, 0))),
        ("red-wall", "red", _quad((-1, 0, 0), (0, 1, 0), (0, 0, 1))),
        ("green-wall", "green", _quad((1, 0, 0), (0, 0, 1), (0, 1, 0))),
    ]
    # the ceiling (facing down) around the opening: four rectangles
    x0, x1, z0, z1 = hx - hole, hx + hole, hz - hole, hz + hole

    def ceiling(xa, xb, za, zb):
        c = ((xa + xb) / 2, 1.0, (za + zb) / 2)
        return _quad(c, ((xb - xa) / 2, 0, 0), (0, 0, (zb - za) / 2))

    out += [
        ("ceiling-left", "white", ceiling(-1.0, x0, -1.0, 1.0)),
        ("ceiling-right", "white", ceiling(x1, 1.0, -1.0, 1.0)),
        ("ceiling-back", "white", ceiling(x0, x1, -1.0, z0)),
        ("ceiling-front", "white", ceiling(x0, x1, z1, 1.0)),
    ]
    # a box on the floor, part of it under the opening (five faces)
    bx, bz, half, top = 0.2, -0.1, 0.3, -0.4
    mid = (-1.0 + top) / 2
    h = (top + 1.0) / 2
    out += [
        ("box-top", "grey", _quad((bx, top, bz), (0, 0, half), (half, 0, 0))),
        ("box-front", "grey", _quad((bx, mid, bz + half), (half, 0, 0), (0, h, 0))),
        ("box-back", "grey", _quad((bx, mid, bz - half), (0, h, 0), (half, 0, 0))),
        ("box-left", "grey", _quad((bx - half, mid, bz), (0, 0, half), (0, h, 0))),
        ("box-right", "grey", _quad((bx + half, mid, bz), (0, h, 0), (0, 0, half))),
    ]
    light = _quad((hx, 3.0, hz), (0.25, 0, 0), (0, 0, 0.25))  # faces -y
    emission = (radiance, radiance, 0.9 * radiance)
    rows = [(n, m, np.asarray(c), (0.0, 0.0, 0.0)) for n, m, c in out]
    rows.append(("light", "light", np.asarray(light), emission))
    return rows


def _num(x: float) -> str:
    return f"{float(x):.6g}"


def obj_text(hole: float = 0.2, radiance: float = 1000.0) -> str:
    """The OBJ file (two triangles per rectangle, a normal per face)."""
    lines = [
        "# skylight-room: a room lit through a small ceiling opening "
        "(mcrender.scenes.skylight; do not edit by hand)",
        "mtllib scene.mtl",
    ]
    v = 0
    for name, material, corners, _ in quads(hole, radiance):
        n = np.cross(corners[1] - corners[0], corners[2] - corners[0])
        n = n / np.linalg.norm(n)
        lines += ["", f"o {name}", f"g {name}", f"usemtl {material}"]
        lines += ["v " + " ".join(_num(x) for x in c) for c in corners]
        lines += ["vn " + " ".join(_num(x) for x in n)] * 2
        vn = v // 2
        lines.append(f"f {v + 1}//{vn + 1} {v + 2}//{vn + 1} {v + 3}//{vn + 1}")
        lines.append(f"f {v + 1}//{vn + 2} {v + 3}//{vn + 2} {v + 4}//{vn + 2}")
        v += 4
    return "\n".join(lines) + "\n"


def mtl_text(radiance: float = 1000.0) -> str:
    """The MTL file (Lambertian; Ke: emitted radiance)."""
    lines = ["# Lambertian materials, linear RGB (mcrender.scenes.skylight)"]
    items = dict(MATERIALS)
    items["light"] = ((0.0, 0.0, 0.0), (radiance, radiance, 0.9 * radiance))
    for name, (kd, ke) in items.items():
        lines += [
            "",
            f"newmtl {name}",
            "Kd " + " ".join(_num(x) for x in kd),
            "Ks 0 0 0",
            "Ke " + " ".join(_num(x) for x in ke),
            "illum 1",
        ]
    return "\n".join(lines) + "\n"


def camera(width: int = 64, height: int = 64) -> dict:
    """The ``camera.json`` document: inside the room, looking at the back wall."""
    return {
        "model": "pinhole",
        "origin": [0.0, 0.1, 0.95],
        "target": [0.0, -0.25, -1.0],
        "up": [0.0, 1.0, 0.0],
        "fov_y_deg": 70.0,
        "resolution_wh": [int(width), int(height)],
        "note": "inside the room near the front wall; the opening is in the ceiling",
    }


def write(folder, hole: float = 0.2, radiance: float = 1000.0) -> Path:
    """Write ``scene.obj``, ``scene.mtl`` and ``camera.json`` into ``folder``
    (created if needed); returns the folder."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "scene.obj").write_text(obj_text(hole, radiance), encoding="utf-8")
    (folder / "scene.mtl").write_text(mtl_text(radiance), encoding="utf-8")
    (folder / "camera.json").write_text(
        json.dumps(camera(), indent=2) + "\n", encoding="utf-8"
    )
    return folder
