"""Pictures of the canonical space for run reports: the canonical body beside the observed body, and the error of
posing the canonical vertices through the skinning grid (the check of recipe §1.4 / issue 4 §1)."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def grid_posing_error(can, obs, poser) -> dict:
    """Canonical body vertices posed through the skinning grid against the observed body mesh (metres)."""
    import mitsuba as mi
    x = mi.Point3f(*[mi.Float(can.vertices[:, i].astype(np.float32)) for i in range(3)])
    y, _ = poser.pose_points(x)
    yp = np.stack([np.asarray(c, np.float64) for c in (y.x, y.y, y.z)], 1)
    e = np.linalg.norm(yp - obs.vertices, axis=1)
    return {"mean_mm": float(1e3 * e.mean()), "p99_mm": float(1e3 * np.percentile(e, 99)),
            "max_mm": float(1e3 * e.max())}


def canonical_figure(can, obs, path: Path, width: int = 220, height: int = 300) -> Path:
    """Front and side views of the canonical body (blue) and the observed body (grey), one row, Mitsuba-lit."""
    from ..dataset.mitsuba_gt import GTScene
    from ..render import Camera
    from ..report import save_png
    from ..scan.mesh import TexturedMesh
    tiles = []
    for body, colour in ((can, (0.35, 0.5, 0.8)), (obs, (0.6, 0.6, 0.6))):
        v = np.asarray(body.vertices, np.float64)
        sc = GTScene([TexturedMesh("b", v, np.asarray(body.faces), 1, vertex_colors=np.tile(colour, (len(v), 1)))])
        c = 0.5 * (v.min(0) + v.max(0))
        for eye in ((0.0, -3.6, 0.3), (3.6, 0.0, 0.3)):
            cam = Camera.look_at(c + np.array(eye), c, width=width, height=height, fov_y_deg=36)
            tiles.append(np.clip(sc.render(cam).rgb, 0, 1) ** (1 / 2.2))
    save_png(Path(path), np.concatenate(tiles, 1))
    return Path(path)
