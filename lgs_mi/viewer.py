"""``lgs-mi view RUN``: the run's layers in an interactive browser viewer (``viser``, which serves its own client:
it works offline).

What it shows, from a run folder:
- the layers as Gaussian splats: a surfel is a flat 3D Gaussian (its two scales in the plane, the third 1 % of
  the smaller one, as in ``lgs-mi export --format 3dgs``), its colour the SH DC term (view-dependent SH bands are
  dropped), its opacity the sigmoid of its logit. A decomposition run (``RUN/layers/``) has an inner and an outer
  layer, each with a checkbox (both on: the composite); a stage run (``surfels_*.ply``) has one;
- a pose dropdown: canonical, the captured pose, and each pose of a ``lgs-mi repose`` / ``tryon`` output given with
  ``--poses OUT`` (``OUT/<pose>/{inner,outer}_posed.ply``);
- the ground-truth scan mesh of a synthetic dataset beside it (captured and canonical pose), as a toggle;
- the training cameras as frustums with their images, as a toggle;
- a panel with the run's held-out scores (``metrics.json``).

The frozen dummy layers of stages 2 and 3 (``stageN/dummy_*.ply``: opaque surfels on the canonical body and on the
garment mesh, random colours, which guided the depth of the hidden parts) have their own checkboxes, off at start.

``lgs-mi view FILE.ply`` shows one PLY file: a 3DGS PLY (``lgs-mi export --format 3dgs``, or another tool's)
decoded by the 3DGS rules alone, or an lgs-mi surfel PLY.

:func:`open_viewer` returns a :class:`Viewer` (the server runs in its own threads), so tests and notebooks can drive
it; the command blocks until Ctrl-C.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .export import FLAT_FRACTION as FLAT
from .geometry import quat_matrix, rotmat_to_quat
from .render.surfel_math import SH_C0


DUMMIES = {"dummy body": "stage2", "dummy garment": "stage3"}   # viewer layer -> stage folder of a decomposition


@dataclass
class Splats:
    centers: np.ndarray      # (N,3)
    covariances: np.ndarray  # (N,3,3)
    rgbs: np.ndarray         # (N,3) in [0,1]
    opacities: np.ndarray    # (N,1)


def splats(d: dict) -> Splats:
    """A surfel dict (``lgs_mi.ply.read_surfel_ply``) as flat 3D Gaussians."""
    R = quat_matrix(d["quats"])
    s = np.exp(np.asarray(d["log_scales"], np.float64))
    s3 = np.concatenate([s, FLAT * s.min(1, keepdims=True)], 1)
    cov = np.einsum("nij,nj,nkj->nik", R, s3 ** 2, R)
    rgb = np.clip(SH_C0 * np.asarray(d["sh"])[:, 0, :] + 0.5, 0.0, 1.0)
    op = 1.0 / (1.0 + np.exp(-np.asarray(d["opacity_logits"], np.float64)))
    return Splats(np.asarray(d["means"], np.float32), cov.astype(np.float32), rgb.astype(np.float32),
                  op[:, None].astype(np.float32))


@dataclass
class RunScene:
    """What a run folder offers the viewer: layer splats per pose, the GT scan meshes, cameras, scores."""
    name: str
    poses: dict = field(default_factory=dict)        # pose -> {layer: Splats}
    gt_meshes: dict = field(default_factory=dict)    # 'captured' / 'canonical' -> trimesh.Trimesh
    cameras: list = field(default_factory=list)      # (Camera, RGB image (h,w,3) uint8)
    metrics: dict = field(default_factory=dict)
    data: Path | None = None


def _vertices(path: Path):
    from plyfile import PlyData
    try:
        return PlyData.read(str(path))["vertex"].data
    except Exception as e:  # plyfile raises PlyParseError, KeyError, ValueError ... for damaged files
        raise ValueError(f"{path}: not a readable PLY file with a 'vertex' element ({type(e).__name__}: {e})") \
            from None


def gaussians_ply(path, v=None) -> Splats:
    """A 3DGS PLY (``lgs-mi export --format 3dgs``, or any 3DGS trainer's) decoded by the 3DGS rules alone: three
    log scales, the w x y z quaternion normalised, the sigmoid of the opacity logit, RGB = SH_C0 · f_dc + 0.5.
    ``v``: its vertex rows, when already read."""
    path = Path(path)
    v = _vertices(path) if v is None else v
    need = ["x", "y", "z", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3", "opacity",
            "f_dc_0", "f_dc_1", "f_dc_2"]
    missing = [k for k in need if k not in v.dtype.names]
    if missing:
        raise ValueError(f"{path}: missing 3DGS properties {missing}")
    col = lambda *ks: np.stack([v[k] for k in ks], 1).astype(np.float64)
    q = col("rot_0", "rot_1", "rot_2", "rot_3")
    R = quat_matrix(q / np.linalg.norm(q, axis=1, keepdims=True))
    s = np.exp(col("scale_0", "scale_1", "scale_2"))
    cov = np.einsum("nij,nj,nkj->nik", R, s ** 2, R)
    rgb = np.clip(SH_C0 * col("f_dc_0", "f_dc_1", "f_dc_2") + 0.5, 0.0, 1.0)
    op = 1.0 / (1.0 + np.exp(-v["opacity"].astype(np.float64)))
    if not (np.isfinite(cov).all() and np.isfinite(col("x", "y", "z")).all() and np.isfinite(op).all()):
        raise ValueError(f"{path}: non-finite positions, scales, rotations or opacities")
    return Splats(col("x", "y", "z").astype(np.float32), cov.astype(np.float32), rgb.astype(np.float32),
                  op[:, None].astype(np.float32))


def load_ply(path) -> RunScene:
    """One PLY file for the viewer: a 3DGS PLY (it has ``scale_2``) or an lgs-mi surfel PLY (2DGS layout)."""
    from .ply import read_surfel_ply
    path = Path(path)
    v = _vertices(path)
    g = gaussians_ply(path, v) if "scale_2" in v.dtype.names else splats(read_surfel_ply(path))
    return RunScene(path.name, poses={"file": {path.stem: g}})


def load_run(run, poses_dir=None, max_cameras: int = 24) -> RunScene:
    """Read a decomposition or stage run folder (and optionally a repose/try-on output) for the viewer, or one
    PLY file (``load_ply``)."""
    from .ply import read_surfel_ply
    run = Path(run)
    if run.is_file() and run.suffix.lower() == ".ply":
        if poses_dir is not None:
            raise ValueError(f"{run}: --poses needs a run folder (the poses join its layers), not a PLY file")
        return load_ply(run)
    if not run.is_dir():
        raise ValueError(f"{run}: not a run folder (lgs-mi decompose / train output) or a PLY file")
    sc = RunScene(run.name)
    layers = run / "layers"
    if (layers / "inner_canonical.ply").is_file():
        for pose, tag in (("canonical", "canonical"), ("captured", "posed")):
            files = {n: layers / f"{n}_{tag}.ply" for n in ("inner", "outer")}
            files.update({n: run / st / f"dummy_{tag}.ply" for n, st in DUMMIES.items()})
            sc.poses[pose] = {n: splats(read_surfel_ply(f)) for n, f in files.items() if f.is_file()}
    else:
        for pose, tag in (("canonical", "canonical"), ("captured", "posed")):
            files = sorted(run.glob(f"*_{tag}.ply"))
            if files:
                sc.poses[pose] = {f.stem.rsplit("_", 1)[0]: splats(read_surfel_ply(f)) for f in files}
    if not sc.poses:
        raise ValueError(f"{run}: no surfel layers found (expected layers/inner_canonical.ply of a decomposition "
                         f"or surfels_canonical.ply of a stage run)")
    if poses_dir is not None:
        pd = Path(poses_dir)
        found = sorted(d for d in pd.iterdir() if (d / "inner_posed.ply").is_file()) if pd.is_dir() else []
        if not found:
            raise ValueError(f"{pd}: no posed layers (expected <pose>/inner_posed.ply of lgs-mi repose / tryon)")
        for d in found:
            sc.poses[d.name] = {n: splats(read_surfel_ply(d / f"{n}_posed.ply")) for n in ("inner", "outer")
                                if (d / f"{n}_posed.ply").is_file()}
    if (run / "metrics.json").is_file():
        sc.metrics = json.loads((run / "metrics.json").read_text())
    info = next((run / n for n in ("decompose.json", "config.json") if (run / n).is_file()), None)
    data = json.loads(info.read_text()).get("data") if info else None
    if data and Path(data).is_dir():
        sc.data = Path(data)
        _dataset_extras(sc, Path(data), max_cameras)
    return sc


def _dataset_extras(sc: RunScene, data: Path, max_cameras: int) -> None:
    import trimesh
    from PIL import Image

    from .render.camera import Camera
    for pose, sub in (("captured", "posed"), ("canonical", "canonical")):
        p = data / "gt" / "meshes" / sub / "scan.ply"
        if p.is_file():
            sc.gt_meshes[pose] = trimesh.load(p, process=False)
    tf = json.loads((data / "transforms.json").read_text())
    frames = tf["frames"]
    pick = np.linspace(0, len(frames) - 1, min(max_cameras, len(frames))).astype(int)
    for i in pick:
        f = frames[i]
        cam = Camera.from_nerf(f, {"w": tf["w"], "h": tf["h"]}, name=Path(f["file_path"]).stem)
        im = Image.open(data / f["file_path"]).convert("RGBA")
        a = np.asarray(im, np.float32) / 255.0
        rgb = a[..., :3] * a[..., 3:] + (1 - a[..., 3:])        # on white, as the report shows them
        sc.cameras.append((cam, (255 * rgb).astype(np.uint8)))


def _metrics_markdown(m: dict) -> str:
    if not m:
        return "No `metrics.json` in this run."
    rows = []
    comp = m.get("composite") or m.get("final", {}).get("mean")
    if comp:
        rows.append(f"| composite PSNR (masked) | {comp.get('psnr', float('nan')):.2f} "
                    f"({comp.get('psnr_masked', float('nan')):.2f}) dB |")
    lay = m.get("layers", {})
    for k, label in (("inner_psnr", "inner PSNR"), ("inner_psnr_hidden", "inner PSNR, hidden"),
                     ("outer_iou", "outer IoU"), ("outer_psnr", "outer PSNR")):
        if k in lay:
            rows.append(f"| {label} | {lay[k]:.3f} |" if "iou" in k else f"| {label} | {lay[k]:.2f} dB |")
    b = m.get("body_under_garment", {})
    if "mean_m" in b:
        rows.append(f"| body under the garment | {1000 * b['mean_m']:.1f} mm mean |")
    return "**Held-out scores**\n\n| | |\n|---|---|\n" + "\n".join(rows) if rows else "No scores."


class Viewer:
    """A running viewer: ``server`` (viser), the scene handles, and the GUI controls."""

    def __init__(self, scene: RunScene, host: str = "127.0.0.1", port: int = 8080):
        import viser
        self.scene = scene
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.scene.set_up_direction("+z")
        self.server.gui.configure_theme(show_logo=False)
        s = self.server.scene
        self.layer_nodes = {}       # (pose, layer) -> handle
        for pose, layers in scene.poses.items():
            for name, g in layers.items():
                self.layer_nodes[(pose, name)] = s.add_gaussian_splats(
                    f"/layers/{pose}/{name}", centers=g.centers, covariances=g.covariances, rgbs=g.rgbs,
                    opacities=g.opacities, visible=False)
        self.gt_nodes = {pose: s.add_mesh_trimesh(f"/gt/{pose}", m, visible=False)
                         for pose, m in scene.gt_meshes.items()}
        self.camera_nodes = []
        for cam, img in scene.cameras:
            R = cam.c2w[:3, :3]
            self.camera_nodes.append(s.add_camera_frustum(
                f"/cameras/{cam.name}", fov=2 * np.arctan(cam.height / (2 * cam.fy)), aspect=cam.width / cam.height,
                scale=0.12, wxyz=tuple(rotmat_to_quat(R).reshape(4)), position=tuple(cam.center), image=img, visible=False))
        gui = self.server.gui
        names = list(dict.fromkeys(n for layers in scene.poses.values() for n in layers))   # inner, outer, dummies
        self.pose = gui.add_dropdown("pose", tuple(scene.poses), initial_value=next(iter(scene.poses)))
        self.layer_boxes = {n: gui.add_checkbox(f"{n} layer", not n.startswith("dummy")) for n in names}
        self.gt_box = gui.add_checkbox("ground-truth scan", False, disabled=not scene.gt_meshes)
        self.camera_box = gui.add_checkbox("training cameras", False, disabled=not scene.cameras)
        gui.add_markdown(_metrics_markdown(scene.metrics))
        for h in (self.pose, self.gt_box, self.camera_box, *self.layer_boxes.values()):
            h.on_update(lambda _: self.refresh())
        self.refresh()

    def refresh(self) -> None:
        """Show what the controls select."""
        pose = self.pose.value
        for (p, n), h in self.layer_nodes.items():
            h.visible = p == pose and self.layer_boxes[n].value
        for p, h in self.gt_nodes.items():
            h.visible = self.gt_box.value and p == ("canonical" if pose == "canonical" else "captured")
        for h in self.camera_nodes:
            h.visible = self.camera_box.value and pose == "captured"

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.server.get_port()}"

    def stop(self) -> None:
        self.server.stop()


def open_viewer(run, poses_dir=None, host: str = "127.0.0.1", port: int = 8080) -> Viewer:
    return Viewer(load_run(run, poses_dir), host, port)
