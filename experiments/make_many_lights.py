"""Write the built-in ``many-lights`` scene: the Cornell box lit by 36 weak lights.

The room, boxes and materials are the Cornell box's; its single ceiling light is
replaced by a 6 × 6 grid of small one-sided square lights under the ceiling, with
emitted radiances that differ by a factor of up to ~10 (a few warm, most dim), and
whose total power is about the Cornell light's.  Most NEE samples then pick a light
whose unoccluded contribution is small: the case shadow-ray roulette is made for.

    python experiments/make_many_lights.py   # rewrites mcrender/data/scenes/many-lights
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SOURCE = ROOT / "mcrender" / "data" / "scenes" / "cornell-box"
TARGET = ROOT / "mcrender" / "data" / "scenes" / "many-lights"
GRID = 6
SIZE = 0.12  # side of one light
Y = 0.99  # height of the lights (facing down)


def _room_without_light(obj_text: str) -> list[str]:
    """The Cornell box OBJ groups, minus the light, with renumbered vertices."""
    lines, out, keep = obj_text.splitlines(), [], True
    vertices, normals, remap_v, remap_n = 0, 0, {}, {}
    seen_v, seen_n = 0, 0
    for line in lines:
        head = line.split(maxsplit=1)[0] if line.strip() else ""
        if head == "o":
            keep = line.split()[1] != "light"
        if head == "v":
            seen_v += 1
            if keep:
                vertices += 1
                remap_v[seen_v] = vertices
        elif head == "vn":
            seen_n += 1
            if keep:
                normals += 1
                remap_n[seen_n] = normals
        if not keep or head in ("mtllib", "#"):
            continue
        if head == "f":
            parts = []
            for ref in line.split()[1:]:
                v, _, n = ref.split("/")
                parts.append(f"{remap_v[int(v)]}//{remap_n[int(n)]}")
            line = "f " + " ".join(parts)
        out.append(line)
    return out, vertices, normals


def main() -> None:
    room, nv, nn = _room_without_light((SOURCE / "cornell_box.obj").read_text())
    rng = np.random.default_rng(7)
    # radiance scale per light: most dim, a few brighter (ratio up to ~10)
    scale = np.exp(rng.uniform(np.log(0.3), np.log(3.0), GRID * GRID))
    warm = np.array([18.387, 13.9873, 6.75357]) / 14.40  # the Cornell light's colour
    cornell_power = 14.40 * 0.46 * 0.38
    base = cornell_power / (SIZE * SIZE * scale.sum())
    obj = [
        "# Cornell box room lit by a 6 x 6 grid of weak one-sided lights (README).",
        "mtllib scene.mtl",
        *room,
    ]
    mtl = [(SOURCE / "cornell_box.mtl").read_text().split("# the light")[0].rstrip()]
    centres = np.linspace(-0.75, 0.75, GRID)
    i = 0
    for gz in centres:
        for gx in centres:
            x0, x1 = gx - SIZE / 2, gx + SIZE / 2
            z0, z1 = gz - SIZE / 2, gz + SIZE / 2
            name = f"light{i:02d}"
            ke = warm * base * scale[i]
            mtl += [
                "",
                f"newmtl {name}",
                "Kd 0.885809 0.698859 0.666422",
                "Ks 0 0 0",
                f"Ke {ke[0]:.6g} {ke[1]:.6g} {ke[2]:.6g}",
                "illum 1",
            ]
            # counter-clockwise seen from below: normal (0, -1, 0)
            obj += [
                f"o {name}",
                f"g {name}",
                f"usemtl {name}",
                f"v {x0:.6g} {Y} {z0:.6g}",
                f"v {x1:.6g} {Y} {z0:.6g}",
                f"v {x1:.6g} {Y} {z1:.6g}",
                f"v {x0:.6g} {Y} {z1:.6g}",
                "vn 0 -1 0",
                f"f {nv + 1}//{nn + 1} {nv + 2}//{nn + 1} {nv + 3}//{nn + 1}",
                f"f {nv + 1}//{nn + 1} {nv + 3}//{nn + 1} {nv + 4}//{nn + 1}",
            ]
            nv, nn, i = nv + 4, nn + 1, i + 1
    TARGET.mkdir(parents=True, exist_ok=True)
    (TARGET / "scene.obj").write_text("\n".join(obj) + "\n")
    (TARGET / "scene.mtl").write_text("\n".join(mtl) + "\n")
    shutil.copy(SOURCE / "camera.json", TARGET / "camera.json")
    camera = json.loads((TARGET / "camera.json").read_text())
    camera.pop("mitsuba_to_world", None)
    (TARGET / "camera.json").write_text(json.dumps(camera, indent=2) + "\n")
    print(
        f"wrote {TARGET}: {GRID * GRID} lights, radiance x{scale.min():.2f}"
        f"..x{scale.max():.2f} of {base:.3g}"
    )


if __name__ == "__main__":
    main()
