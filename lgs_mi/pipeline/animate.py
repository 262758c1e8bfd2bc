"""A decomposed run's layers made animatable: each layer's canonical mesh with its surfels bound to it
(``mesh.binding``), skinned into any Anny pose (``mesh.skinning``), with the garment mesh
de-penetrated from the posed inner-layer mesh by a Laplacian deformation (``mesh.deform``); and the transfer of a
garment onto another subject's body (try-on).

The garment mesh is skinned by weights transferred from the canonical body (``mesh.skinning``: a vertex takes its
closest body point's weights where the body's normal there agrees with its own, the rest are inpainted), the inner
mesh by the training's skinning grid; both are posed by LBS from the capture pose, where they are the canonical
meshes moved by that grid (what the surfels were fitted in), so that the capture pose is those meshes exactly.

A :class:`LayerSet` is one body (phenotype, canonical body, skinned inner layer) wearing one garment. For
try-on the garment of run A is carried into body B's canonical space by the displacement of the canonical Anny
bodies (same topology: vertex i of A's canonical body corresponds to vertex i of B's): a garment vertex moves by
the inverse-distance-weighted displacement v_B − v_A of its ``k`` nearest body vertices. It is then de-penetrated
from B's inner layer in canonical space, takes its weights from B's canonical body and is posed like B's own
garment would be. In every pose and on every
body the garment keeps, vertex by vertex, at least the clearance it had over its own inner layer in canonical space,
but never more than over its canonical body (``mesh.deform.garment_clearance``). B's inner surfels under the
garment are then kept 2 mm behind the deepest of the garment's nearby surfels along its normal, by the rule stage 4
keeps its inner layer behind its outer one with (``mesh.garment.SurfaceSamples.keep_behind``; ``BEHIND_GARMENT``,
and each surfel's own normal: one facing away from the garment stays): they were never fitted to stay behind a
garment that close (on the MakeHuman suit the masked PSNR rose 1.2–2.0 dB with it; docs/animation.md).

A surfel stretches with its triangle (``mesh.binding``), but at most ``max_stretch`` (1.5×) along each tangent over
its scale in the capture pose, where it was fitted: where a pose pulls the garment mesh apart (the armpits of raised
arms, where the capture pose's mesh bridged sleeve and torso) a surfel stretched 3–7× along one tangent is a needle
sticking out of the silhouette. On four runs' raised arms the cap of 1.5 moved masked PSNR by −0.07 to +0.70 dB and
raised the whole image's by 0.06–1.68 dB (docs/animation.md, "Stretched surfels capped").

On a lit generated dataset (``dataset.json`` ``shading: lit``) the layers are relit in every pose by the dataset's
world-fixed lights (``mesh.relight``): each surfel's colour, in linear RGB, times its irradiance there over its
irradiance in the pose its colour was learnt in (a try-on garment: on its own body in its own capture pose).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, replace
from functools import cached_property
from pathlib import Path
from types import MappingProxyType

import numpy as np

from ..mesh.deform import DepenetrationConfig, depenetrate, garment_clearance
from ..mesh.garment import SurfaceSamples

# try-on: the new body's inner surfels under the garment end ``margin`` (m) behind the deepest of the garment's ``k``
# surfels whose footprints lie within ``radius`` (m) of theirs (``SurfaceSamples.keep_behind``; a garment's surfels
# lie about 1 cm apart, stage 4's radius of 1 cm found 3 of them for few inner surfels: on the MakeHuman suit's try-on
# 493 moved and it scored 0.9-1.5 dB lower than with this, docs/animation.md)
BEHIND_GARMENT = MappingProxyType(dict(margin=0.002, radius=0.02, k=8, depth="deepest"))


@dataclass
class LayerSet:
    name: str
    data_dir: Path           # the dataset the body was decomposed from
    phenotype: dict
    capture_pose: object     # the dataset's pose
    can: object              # canonical BodyInstance
    grid: object             # SkinningGrid of the canonical body (the training's)
    inner_mesh: tuple        # (V,3), (F,3) canonical
    outer_mesh: tuple        # canonical, in this body's space (transferred for try-on)
    inner: object            # Binding of the inner surfels to the inner mesh
    outer: object            # Binding of the outer surfels to the outer mesh (as it was bound)
    clearance: np.ndarray | None = None   # (V_outer,) each garment vertex's depth over its own inner mesh (at most
                                          # over the canonical body's)
    K: int = 32
    transfer: dict | None = None   # what try-on did to the garment (counts), None for a run's own garment
    # {'inner', 'outer': (N,)} each bound surfel's irradiance where its colour was learnt (``mesh.relight``);
    # None: colours as learnt in every pose (an albedo dataset, photos, or relight=False)
    capture_light: dict | None = None
    shadow_offset: float = 0.0     # where the shadow rays of the relighting start above the meshes (m)
    skinned: dict | None = None    # {'inner', 'outer': SkinnedMesh} each mesh in the capture pose with its weights
    max_stretch: float = 1.5       # a posed surfel's scales grow at most this much over its capture pose's (docstring)

    @classmethod
    def from_run(cls, run_dir, relight: bool = True) -> "LayerSet":
        """The layers of a finished ``lgs-mi decompose`` run (``RUN/layers``); ``relight``: relit in every pose
        where the run's dataset is a lit generated one (module docstring)."""
        import trimesh

        from ..body import body_model
        from ..body.canonical import SkinningGrid
        from ..mesh.binding import Binding
        from ..mesh.relight import shadow_offset
        from ..surfels import SurfelCloud
        from ..train.stages.base import INNER, OUTER
        run = Path(run_dir)
        lay = run / "layers"
        need = [lay / f"{n}_{k}.ply" for n in ("inner", "outer") for k in ("canonical", "mesh")]
        missing = [str(p.relative_to(run)) for p in need if not p.is_file()]
        info_p = run / "decompose.json"
        if not info_p.is_file() or missing:
            raise ValueError(f"{run}: not a finished 'lgs-mi decompose' run (missing "
                             f"{', '.join(missing) or 'decompose.json'})")
        info = json.loads(info_p.read_text())
        data = Path(info["data"])
        if not (data / "body.json").is_file():
            raise ValueError(f"{run}/decompose.json: its dataset {data} (field 'data') is gone or has no body.json")
        body = json.loads((data / "body.json").read_text())
        bm = body_model()
        can = bm.instance(body["phenotype"], "canonical")
        cfg = info["config"]["stage3"]
        grid = SkinningGrid.build(can.vertices, can.weights, resolution=int(cfg["grid_resolution"]))
        meshes = {}
        for n in ("inner", "outer"):
            m = trimesh.load(lay / f"{n}_mesh.ply", process=False)
            if len(m.faces) == 0:
                raise ValueError(f"{lay / f'{n}_mesh.ply'}: the {n} layer's mesh has no faces")
            meshes[n] = (np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64))
        inner = SurfelCloud.load_ply(lay / "inner_canonical.ply").with_layer(INNER)
        outer = SurfelCloud.load_ply(lay / "outer_canonical.ply").with_layer(OUTER)
        clearance = garment_clearance(meshes["outer"][0], meshes["inner"], (can.vertices, can.faces))
        layers = cls(run.name, data, body["phenotype"], body["pose"], can, grid, meshes["inner"], meshes["outer"],
                     Binding.bind(inner, *meshes["inner"]), Binding.bind(outer, *meshes["outer"]), clearance,
                     int(cfg["K"]))
        layers.skinned = {n: layers.skinned_mesh(n, *meshes[n]) for n in meshes}
        meta_p = data / "dataset.json"
        meta = json.loads(meta_p.read_text()) if meta_p.is_file() else {}
        if relight and meta.get("shading", "lit") == "lit" and "spec" in meta:   # as repose scores it
            layers.shadow_offset = shadow_offset(*meshes["inner"])
            layers.capture_light = layers.irradiance(*layers.posed_meshes("capture")[:2])
        return layers

    # ---- posing ------------------------------------------------------------------------------------------
    def skinned_mesh(self, layer: str, vertices: np.ndarray, faces: np.ndarray):
        """A canonical mesh of one of this body's layers in the capture pose, where the training's grid puts it,
        with its weights (``mesh.skinning.layer_weights``)."""
        from ..body import body_model
        from ..body.canonical import Poser
        from ..mesh.skinning import SkinnedMesh, layer_weights
        T_cap = body_model().instance(self.phenotype, self.capture_pose).bone_transforms
        return SkinnedMesh(Poser(self.grid, self.can.bone_transforms, T_cap).pose_numpy(vertices),
                           layer_weights(layer, vertices, faces, self.can, self.grid), T_cap)

    def posed_meshes(self, pose, dcfg: DepenetrationConfig = DepenetrationConfig()) -> tuple:
        """(inner vertices, garment vertices after de-penetration, penetration counts) in an Anny pose (a name, a
        dict of bone rotations, ``"capture"`` for the dataset's pose)."""
        from ..body import body_model
        T = body_model().instance(self.phenotype, self.capture_pose if pose == "capture" else pose).bone_transforms
        if self.skinned is None:
            raise ValueError(f"LayerSet {self.name}: no skinned meshes (build it with LayerSet.from_run)")
        vi, vo = (self.skinned[n].posed(T) for n in ("inner", "outer"))
        vo, counts = depenetrate(vo, self.outer_mesh[1], vi, self.inner_mesh[1], dcfg, self.clearance)
        return vi, vo, counts

    def irradiance(self, vi: np.ndarray, vo: np.ndarray) -> dict:
        """{'inner', 'outer': (N,)} the bound surfels' irradiance on the layer meshes with these vertices."""
        from ..mesh.relight import SHADOWS, layer_irradiance
        return layer_irradiance({"inner": self.inner, "outer": self.outer},
                                {"inner": (vi, self.inner_mesh[1]), "outer": (vo, self.outer_mesh[1])},
                                self.shadow_offset, SHADOWS)

    def posed(self, pose, dcfg: DepenetrationConfig = DepenetrationConfig()) -> dict:
        """{'inner', 'outer': posed SurfelClouds, 'inner_mesh', 'outer_mesh': posed meshes, 'penetration': counts}
        in an Anny pose (``posed_meshes``); where the layers are relit, also 'baked' ({'inner', 'outer'}: the
        colours as learnt) and 'light_ratio' (the ratios' percentiles 5, 50, 95 over both layers)."""
        vi, vo, counts = self.posed_meshes(pose, dcfg)
        top = self.max_log_scales
        out = {"inner": self.inner.deform(vi, top["inner"]), "outer": self.outer.deform(vo, top["outer"]),
               "inner_mesh": (vi, self.inner_mesh[1]), "outer_mesh": (vo, self.outer_mesh[1]), "penetration": counts}
        if self.capture_light is not None:
            from ..mesh.relight import relight
            out["baked"] = {k: out[k] for k in ("inner", "outer")}
            relit, out["light_ratio"] = relight(out["baked"], self.irradiance(vi, vo), self.capture_light)
            out.update(relit)
        return out

    @cached_property
    def max_log_scales(self) -> dict:
        """{'inner', 'outer': (N,2)} the most log-scales a posed surfel takes: its scales as the binding gives them in
        the capture pose, grown ``max_stretch`` times (module docstring). Once per LayerSet, on the first ``posed``
        (``replace`` makes a new one, which computes its own): set ``skinned`` before that, and change none of
        ``inner``, ``outer``, ``skinned``, ``max_stretch`` after it."""
        return {n: np.asarray(getattr(self, n).deform(self.skinned[n].vertices).log_scales.numpy(), np.float64)
                + np.log(self.max_stretch) for n in ("inner", "outer")}

    # ---- try-on ------------------------------------------------------------------------------------------
    def wearing(self, other: "LayerSet", k: int = 8, dcfg: DepenetrationConfig = DepenetrationConfig()) -> "LayerSet":
        """This body and inner layer wearing ``other``'s garment (module docstring)."""
        if len(other.can.vertices) != len(self.can.vertices):
            raise ValueError(f"try-on: the bodies of {other.name} and {self.name} have different topologies")
        from ..mesh.binding import Binding, face_bases
        v = transfer_points(other.outer_mesh[0], other.can.vertices, self.can.vertices, k)
        v, counts = depenetrate(v, other.outer_mesh[1], *self.inner_mesh, dcfg, other.clearance)
        skinned = {"inner": self.skinned["inner"], "outer": self.skinned_mesh("outer", v, other.outer_mesh[1])}
        light = None if self.capture_light is None or other.capture_light is None else \
            {"inner": self.capture_light["inner"], "outer": other.capture_light["outer"]}
        # this body's inner surfels under the new garment go behind its surfels (module docstring)
        p = np.asarray(self.inner.cloud.means.numpy(), np.float64)
        facing = face_bases(self.inner.vertices, self.inner.faces[self.inner.face])[:, :, 2]
        q, moved = SurfaceSamples(v, other.outer_mesh[1]).keep_behind(
            p, np.asarray(other.outer.deform(v).means.numpy(), np.float64), **BEHIND_GARMENT, facing=facing)
        # each surfel stays bound to its triangle (moved along the garment's normal, its foot shifts a little within
        # it), so its shading normal and learnt light stay those of the capture pose
        inner = Binding.bind(self.inner.cloud.with_means(q), *self.inner_mesh, face=self.inner.face) \
            if moved.any() else self.inner
        return replace(self, name=f"{self.name}+{other.name}", outer_mesh=(v, other.outer_mesh[1]), outer=other.outer,
                       inner=inner, skinned=skinned, clearance=other.clearance, capture_light=light,
                       transfer={"garment_from": other.name, **{f"canonical_{a}": b for a, b in counts.items()},
                                 "inner_surfels_moved_behind": int(moved.sum()),
                                 "inner_surfels_moved_mean_m": float(np.linalg.norm((q - p)[moved], axis=1).mean())
                                 if moved.any() else 0.0})


def transfer_points(points, src_body, dst_body, k: int = 8) -> np.ndarray:
    """Points near ``src_body`` moved by the inverse-distance-weighted displacement of their ``k`` nearest body
    vertices to ``dst_body`` (same topology)."""
    from scipy.spatial import cKDTree
    d, idx = cKDTree(src_body).query(points, k=k)
    w = 1.0 / np.maximum(d, 1e-6) ** 2
    w /= w.sum(1, keepdims=True)
    return points + np.einsum("nk,nkj->nj", w, (dst_body - src_body)[idx])
