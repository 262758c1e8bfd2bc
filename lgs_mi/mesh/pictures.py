"""Pictures of meshes for reports: front, side and back views rendered by Mitsuba (``dataset.mitsuba_gt``)."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def mesh_pictures(parts, out_dir: Path, stem: str = "view", size=(240, 300)) -> list:
    """Render ``parts`` — (vertices, faces, linear RGB) triples drawn together — from the front, the side and the
    back; writes ``{stem}_{i}.png`` into ``out_dir`` and returns the paths."""
    from ..dataset.mitsuba_gt import GTScene
    from ..render import Camera
    from ..report import save_png
    from ..scan.mesh import TexturedMesh
    meshes = [TexturedMesh(f"m{i}", v, f, i + 1, vertex_colors=np.tile(np.asarray(rgb, float), (len(v), 1)))
              for i, (v, f, rgb) in enumerate(parts) if len(f)]
    sc = GTScene(meshes)
    c = np.concatenate([np.asarray(v) for v, f, _ in parts if len(f)]).mean(0)
    paths = []
    for i, e in enumerate(([0, -3.2, 0.4], [3.2, -0.6, 0.4], [0, 3.2, 0.4])):
        cam = Camera.look_at(c + np.array(e), c, width=size[0], height=size[1], fov_y_deg=40)
        p = Path(out_dir) / f"{stem}_{i}.png"
        save_png(p, np.clip(sc.render(cam).rgb, 0, 1) ** (1 / 2.2))
        paths.append(p)
    return paths
