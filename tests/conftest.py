import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("LGS_MI_VARIANT", "llvm_ad_rgb")


@pytest.fixture(scope="session", autouse=True)
def _backend():
    from lgs_mi import backend
    backend.init()


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """scenes/tiny.yaml rendered at 48² (2 elevations × 6 azimuths), shared by the training and decomposition tests."""
    from lgs_mi.dataset.rig import RigConfig
    from lgs_mi.dataset.writer import write_dataset
    from lgs_mi.scan.layered import build_scan, load_spec
    out = tmp_path_factory.mktemp("data") / "tiny"
    scan = build_scan(load_spec(Path(__file__).resolve().parents[1] / "scenes" / "tiny.yaml"), texture_size=256)
    write_dataset(scan, out, RigConfig(resolution=48, elevations_deg=(0.0, 20.0), azimuths=6), progress=False)
    return out


def decompose_overrides(iterations=16):
    """The tiny decomposition's settings (16 iterations per stage, no prior): for test_decompose and test_batch."""
    ov = []
    for s in ("stage1", "stage2", "stage3", "stage4"):
        ov += [f"{s}.iterations={iterations}", f"{s}.eval_every={iterations}", f"{s}.checkpoint_every=8",
               f"{s}.eval_views=2", f"{s}.grid_resolution=48", f"{s}.guidance.prior=none", f"{s}.surfels=1200",
               f"{s}.loss.distortion_from=4", f"{s}.loss.normal_from=6"]
    return ov + ["stage1.lr.sh=0.02", "stage3.prune_every=5", "stage3.prune_from=5", "stage3.dummy_normal_from=4",
                 "mesh_resolution=64"]


@pytest.fixture(scope="session")
def decomposed(tiny_dataset, tmp_path_factory):
    from lgs_mi.pipeline.decompose import decompose_config, run_decompose
    run = tmp_path_factory.mktemp("dec") / "run"
    with one_thread():
        m = run_decompose(tiny_dataset, run, decompose_config("quick", decompose_overrides()),
                          progress=lambda *a: None, bars=False)
    return run, m


class one_thread:
    """One Dr.Jit thread (the tests that compare runs bit for bit also hold with float atomics,
    ``RenderOptions.deterministic=False``, at one thread)."""

    def __enter__(self):
        import drjit as dr
        self.n = dr.thread_count()
        dr.set_thread_count(1)

    def __exit__(self, *exc):
        import drjit as dr
        dr.set_thread_count(self.n)


CHROMIUM = "/usr/bin/chromium"      # Debian's, installed by .ci/setup.sh: no browser download
ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-sandbox"]   # software WebGL (no GPU)


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright
    assert Path(CHROMIUM).is_file(), "Debian's chromium is missing: run bash .ci/setup.sh"
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield b
        b.close()


def write_4d_dress_take(root: Path, frame: str = "00011", atlas: bool = True, colors: bool = False) -> Path:
    """A 4D-DRESS take in the release layout (``SUBJECT/OUTFIT/TAKE``): one frame, a sphere of radius 0.3 m at
    (0.3, 1.0, 0) Y-up — skin cap on top, outer garment above the equator, lower garment below — with per-vertex uvs
    (v = height), a 64² atlas (rows 0-31 red, 32-63 blue: row 0 is v = 0) and/or green vertex ``colors``,
    ``basic_info.pkl`` turning the scan by 90° about Y (x → −z), an SMPL body-model PLY that is not a scan; the
    mesh pickle path."""
    import pickle

    import trimesh
    take = root / "00122" / "Outer" / "Take9"
    for d in ("Meshes_pkl", "Semantic/labels", "SMPL"):
        (take / d).mkdir(parents=True, exist_ok=True)
    sph = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    v = sph.vertices + [0.3, 1.0, 0.0]
    h = sph.vertices[:, 1] / 0.3                          # -1 (bottom) .. 1 (top)
    mesh = {"vertices": v, "faces": np.asarray(sph.faces), "normals": sph.vertex_normals,
            "uvs": np.stack([0.5 + 0.5 * np.arctan2(sph.vertices[:, 2], sph.vertices[:, 0]) / np.pi, (h + 1) / 2], 1)}
    if colors or not atlas:
        mesh["colors"] = np.tile([[30, 200, 30]], (len(v), 1)).astype(np.uint8)
    with open(take / "Meshes_pkl" / f"mesh-f{frame}.pkl", "wb") as fh:
        pickle.dump(mesh, fh)
    if atlas:
        img = np.zeros((64, 64, 3), np.uint8)
        img[:32, :, 0] = 255
        img[32:, :, 2] = 255
        with open(take / "Meshes_pkl" / f"atlas-f{frame}.pkl", "wb") as fh:
            pickle.dump(img, fh)
    labels = np.where(h > 0.6, 0, np.where(h > 0, 5, 4))
    with open(take / "Semantic" / "labels" / f"label-f{frame}.pkl", "wb") as fh:
        pickle.dump({"scan_labels": labels}, fh)
    with open(take / "basic_info.pkl", "wb") as fh:
        pickle.dump({"scan_frames": [frame], "rotation": np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]]),
                     "offset": np.zeros(3)}, fh)
    sph.export(take / "SMPL" / f"mesh-f{frame}_smpl.ply")
    return take / "Meshes_pkl" / f"mesh-f{frame}.pkl"
