"""Anny wrapper: construction with a project cache, posed instances with weights, transforms, parts, keypoints."""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..backend import one_torch_thread
from .phenotype import PHENOTYPE_LABELS, check_phenotype, phenotype_preset
from .poses import pose_parameters

TOPOLOGY = "anny-noeyes-notongue"  # one watertight component (V = 13,348, F = 26,692); never smpl/smplx
DEFAULT_CACHE = Path(__file__).resolve().parents[2] / ".cache" / "anny"

# body parts from skinning weights: part -> bone name prefixes (".L"/".R" handled per side)
PART_BONES = {
    "head": ["head", "eye"],
    "neck": ["neck01", "neck02", "neck03"],
    "torso_upper": ["spine01", "spine02", "spine03", "clavicle"],
    "torso_lower": ["spine04", "spine05"],
    "pelvis": ["root", "pelvis"],
    "upper_arm": ["shoulder01", "upperarm01", "upperarm02"],
    "forearm": ["lowerarm01", "lowerarm02"],
    "hand": ["wrist", "finger", "metacarpal"],
    "thigh": ["upperleg01", "upperleg02"],
    "shin": ["lowerleg01", "lowerleg02"],
    "foot": ["foot", "toe"],
}
SIDED = {"upper_arm", "forearm", "hand", "thigh", "shin", "foot"}
PART_NAMES = ["head", "neck", "torso_upper", "torso_lower", "pelvis"] + \
    [f"{p}_{s}" for p in ("upper_arm", "forearm", "hand", "thigh", "shin", "foot") for s in ("l", "r")]

COCO17 = ["nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_shoulder", "right_shoulder", "left_elbow",
          "right_elbow", "left_wrist", "right_wrist", "left_hip", "right_hip", "left_knee", "right_knee",
          "left_ankle", "right_ankle"]


@dataclass
class BodyInstance:
    """One body: numpy arrays in metres (Z up, facing −Y)."""
    phenotype: dict
    pose: object
    vertices: np.ndarray          # (V,3) posed
    rest_vertices: np.ndarray     # (V,3) phenotype-shaped rest mesh (MakeHuman A-pose)
    faces: np.ndarray             # (F,3)
    weights: np.ndarray           # (V,B) dense skinning weights, rows sum to 1
    bone_transforms: np.ndarray   # (B,4,4) rest → posed
    bone_labels: list
    vertex_part: np.ndarray       # (V,) index into PART_NAMES
    face_part: np.ndarray         # (F,)
    keypoints: np.ndarray         # (23,3) posed keypoints (COCO-17 + 6 foot points), names in keypoint_labels
    keypoint_labels: list

    @property
    def part_names(self):
        return PART_NAMES

    def coco17(self) -> np.ndarray:
        idx = [self.keypoint_labels.index(k) for k in COCO17]
        return self.keypoints[idx]

    def skin(self, rest_points: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """Pose points given in the rest frame with their own skinning weights (N,B)."""
        A = np.einsum("nb,bij->nij", weights, self.bone_transforms)
        p = np.concatenate([rest_points, np.ones((len(rest_points), 1))], 1)
        return np.einsum("nij,nj->ni", A, p)[:, :3]

    def to_json(self) -> dict:
        return {"model": "anny", "topology": TOPOLOGY, "phenotype": self.phenotype,
                "pose": self.pose if isinstance(self.pose, (str, dict)) else str(self.pose),
                "bone_labels": self.bone_labels, "bone_transforms": self.bone_transforms.tolist(),
                "keypoints": {k: v.tolist() for k, v in zip(self.keypoint_labels, self.keypoints)}}


class BodyModel:
    """Anny, built once per process. First use builds the cache (~60–100 s, written under ``ANNY_CACHE_DIR``)."""

    def __init__(self, cache_dir=None):
        import torch
        cache = Path(cache_dir or os.environ.get("ANNY_CACHE_DIR") or DEFAULT_CACHE)
        cache.mkdir(parents=True, exist_ok=True)
        os.environ["ANNY_CACHE_DIR"] = str(cache)
        import anny
        anny.paths.set_anny_cache_path(str(cache))          # anny==0.6.2 (pyproject) has it
        self.cache_dir = cache
        self.model = anny.Anny(topology=TOPOLOGY, skinning_method="lbs").to(dtype=torch.float32)
        _prune_cache(cache)
        m = self.model
        self.bone_labels = list(m.bone_labels)
        self.faces = m.faces.cpu().numpy().astype(np.int64)
        from anny.skinning.skinning import dense_bone_weights
        self.weights = dense_bone_weights(m.vertex_bone_weights, m.vertex_bone_indices, m.bone_count).cpu().numpy()
        self.uv = m.texture_coordinates.cpu().numpy()
        self.face_uv = m.face_texture_coordinate_indices.cpu().numpy().astype(np.int64)
        self.vertex_part, self.face_part = self._parts()
        self.kp_labels, self.kp_weights = self._keypoint_weights()

    def _parts(self):
        groups = np.zeros((len(self.bone_labels), len(PART_NAMES)))
        for b, name in enumerate(self.bone_labels):
            side = "l" if name.endswith(".L") else "r" if name.endswith(".R") else None
            for part, prefixes in PART_BONES.items():
                if any(name.startswith(p) for p in prefixes):
                    key = f"{part}_{side or 'l'}" if part in SIDED else part
                    groups[b, PART_NAMES.index(key)] = 1
                    break
        pw = self.weights @ groups
        vpart = pw.argmax(1)
        fpart = (pw[self.faces].sum(1)).argmax(1)
        return vpart, fpart

    def _keypoint_weights(self):
        import torch
        from anny.paths import get_anny_root_dir
        d = torch.load(get_anny_root_dir() / "data" / "keypoints" / "coco.pth", weights_only=True)
        idx = self.model.base_mesh_vertex_indices.cpu()
        labels, rows = [], []
        for k, v in d.items():
            w = v[idx].double().numpy()
            # the eye keypoints lose the eyeball vertices of the single-surface topology (70 % of their weight);
            # renormalised they sit on the eyelids around the eye
            if w.sum() <= 0:
                raise RuntimeError(f"keypoint {k} has no weight on this topology")
            labels.append(k)
            rows.append(w / w.sum())
        return labels, np.stack(rows)

    def base_mesh(self) -> "BaseMeshModel":
        if getattr(self, "_base", None) is None:
            self._base = BaseMeshModel(self.cache_dir)
        return self._base

    def base_vertex_index(self) -> np.ndarray:
        """hm08 base-mesh index of each vertex of the single-surface topology."""
        return self.model.base_mesh_vertex_indices.cpu().numpy()

    def instance(self, phenotype="male", pose="canonical") -> BodyInstance:
        """A body for a phenotype (preset name or dict) in a pose (name, 'random-<seed>' or bone dict)."""
        import torch
        ph = phenotype_preset(phenotype) if isinstance(phenotype, str) else check_phenotype(dict(phenotype))
        P = torch.tensor(pose_parameters(pose, self.bone_labels), dtype=torch.float32)[None]
        with torch.no_grad(), one_torch_thread():
            out = self.model(pose_parameters=P, phenotype_kwargs={k: torch.tensor([ph[k]]) for k in PHENOTYPE_LABELS})
            T, _ = self.model.get_bone_transforms(P, out["rest_bone_poses"])
        verts = out["vertices"][0].double().numpy()
        return BodyInstance(ph, pose, verts, out["rest_vertices"][0].double().numpy(), self.faces, self.weights,
                            T[0].double().numpy(), self.bone_labels, self.vertex_part, self.face_part,
                            self.kp_weights @ verts, self.kp_labels)


class BaseMeshModel:
    """Anny's ``anny-full`` topology: every vertex of the MakeHuman hm08 base mesh (19,158, clothing helpers
    included) in base-mesh order, for fitting ``.mhclo`` garments. Built on first use (~1.5 min, cached)."""

    def __init__(self, cache_dir):
        import torch

        import anny
        from anny.skinning.skinning import dense_bone_weights
        self.model = anny.Anny(topology="anny-full", skinning_method="lbs").to(dtype=torch.float32)
        _prune_cache(Path(cache_dir))
        m = self.model
        order = m.base_mesh_vertex_indices.cpu().numpy()
        if len(order) != 19158 or not np.array_equal(np.sort(order), np.arange(19158)):
            raise RuntimeError("anny-full does not hold the hm08 base mesh vertices one to one")
        self.inverse = np.argsort(order)
        self.weights = dense_bone_weights(m.vertex_bone_weights, m.vertex_bone_indices, m.bone_count).cpu().numpy()[
            self.inverse]
        self.bone_labels = list(m.bone_labels)

    def base_vertices(self, phenotype: dict, pose) -> tuple[np.ndarray, np.ndarray]:
        """(posed, rest) base-mesh vertices (19158,3) for a phenotype dict and pose."""
        import torch
        P = torch.tensor(pose_parameters(pose, self.bone_labels), dtype=torch.float32)[None]
        with torch.no_grad(), one_torch_thread():
            out = self.model(pose_parameters=P, phenotype_kwargs={k: torch.tensor([phenotype[k]])
                                                                 for k in PHENOTYPE_LABELS})
        return (out["vertices"][0].double().numpy()[self.inverse], out["rest_vertices"][0].double().numpy()[self.inverse])


def _prune_cache(cache: Path) -> None:
    """Keep only Anny's compact model file (~50 MB): the intermediate build files (~0.75 GB) are needed only to
    build it, and a cache holding the compact file alone loads in under a second."""
    for sub in cache.glob("v*"):
        if any(sub.glob("build_compact_model_data_*.safetensors")):
            for f in list(sub.glob("load_data_*.safetensors")) + list(sub.glob("build_model_data_*.safetensors")):
                f.unlink(missing_ok=True)


_MODEL: BodyModel | None = None


def body_model() -> BodyModel:
    """The process-wide BodyModel."""
    global _MODEL
    if _MODEL is None:
        _MODEL = BodyModel()
    return _MODEL
