"""One subject, as every stage sees it: the dataset's views, the body, canonical space and its posers, the scene
centre and extents, the spatial learning-rate scale, the low-pass extents, and ``render`` in a pose.

A stage holds a :class:`SubjectContext` and adds only what differs (its layers, terms and hooks). The context
renders a list of canonical-space clouds in one of three poses:

- ``"observed"``: posed by the skinning grid into the dataset's pose (training and held-out views), with an
  optional per-view rigid camera correction ``delta`` (``camera_refine``);
- ``"canonical"`` / ``"sds"``: the canonical pose, or the SDS pose (arms lowered 25°), for the SDS views.

Training renders reuse margin proxies (``RenderOptions.proxy_margin``); ``exact`` renders (evaluation) never do.
The low-pass floor is fixed per context so proxies can be reused: the first training camera at the subject's
centre, and for SDS views the widest, farthest SDS camera (``RenderOptions.lowpass_floor``, the one rule), at
``guidance.cameras.lowpass_scale`` times the SDS view's size: a view rendered at half that size keeps its floor
and its screen-space low-pass (σ halved), so it finds the same surfels with a quarter of the rays. The σ of every
render is the camera's: ``render`` divides ``RenderOptions.lowpass_sigma_px`` by ``camera.lowpass_scale`` (the SDS
sampler's cameras carry ``lowpass_scale``; a strided training view's camera carries its stride, a supersampled one
1/n), one rule for all.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from .. import backend
from .data import load_dataset

POSES = ("observed", "canonical", "sds")
# the stage-config fields that a held-out render of a SubjectContext depends on: which views and at what resolution,
# the skinning grid that poses the surfels, the K-buffer, and the training view whose footprint sets the low-pass
# floor (``train_azimuth`` picks it); ``proxy_margin`` does not enter, held-out renders build exact proxies
HELD_OUT_FIELDS = ("resolution_scale", "eval_views", "grid_resolution", "train_azimuth", "K")


class SubjectContext:
    def __init__(self, data_dir, cfg):
        """``cfg``: a stage config (``resolution_scale``, ``eval_views``, ``grid_resolution``, ``train_azimuth``,
        ``K``, ``proxy_margin``, ``proxy_max_age``, ``guidance.cameras``)."""
        backend.init()
        from ..body import body_model
        from ..body.canonical import canonical_setup
        from ..render import RenderOptions
        self.cfg = cfg
        self.data_dir = Path(data_dir)
        self.train, self.test, body, meta = load_dataset(self.data_dir, cfg.resolution_scale, cfg.eval_views)
        self.meta = meta
        self.dataset_id = meta.get("hash") or hashlib.sha256(
            (self.data_dir / "transforms.json").read_bytes()).hexdigest()[:16]
        self.kind = meta.get("kind", "synthetic")
        self.bm = body_model()
        self.phenotype = body["phenotype"]
        self.can, self.obs, self.grid, self.poser = canonical_setup(self.bm, self.phenotype, body["pose"],
                                                                    cfg.grid_resolution)
        self.scene_centre = self.obs.vertices.mean(0)   # the observed body's centre: azimuths, camera corrections
        if cfg.train_azimuth < 180.0:
            self.train = [v for v in self.train if self.covered(v)]
            if not self.train:
                raise ValueError(f"train_azimuth={cfg.train_azimuth}: no training camera lies in that range")
        ext = np.ptp(self.obs.vertices, 0)
        self.extent = float(np.linalg.norm(ext)) / 2
        # 3DGS's spatial_lr_scale: 1.1 × the largest distance of a training camera from the cameras' centroid
        cc = np.array([v.camera.center for v in self.train])
        self.spatial_lr_scale = 1.1 * float(np.linalg.norm(cc - cc.mean(0), axis=1).max())
        cam0 = self.train[0].camera
        rule = RenderOptions()
        self.lowpass_extent = rule.lowpass_floor(np.linalg.norm(cam0.center - self.scene_centre), cam0.fx)
        c = cfg.guidance.cameras
        f_min = 0.5 * c.resolution / np.tan(np.radians(max(c.fovy)) / 2)
        self.sds_lowpass_extent = RenderOptions(lowpass_sigma_px=rule.lowpass_sigma_px / c.lowpass_scale
                                                ).lowpass_floor(max(c.distance), f_min)
        self._sds_poser = None
        self._targets: dict = {}

    # ---- views -----------------------------------------------------------------------------------------
    def azimuth(self, view) -> float:
        """Degrees of the view's camera around the subject, 0 = in front (−Y), counter-clockwise from above."""
        from ..geometry import azimuth_deg
        return float(azimuth_deg(view.camera.center - self.scene_centre))

    def covered(self, view) -> bool:
        return abs(self.azimuth(view)) <= self.cfg.train_azimuth

    def target(self, view):
        """(rgb, alpha) of a view as Dr.Jit tensors, cached."""
        import mitsuba as mi
        if view.key not in self._targets:
            self._targets[view.key] = (mi.TensorXf(view.rgb), mi.TensorXf(view.alpha))
        return self._targets[view.key]

    def composite_target(self, view, bg):
        """The view's image composited over ``bg`` (a Dr.Jit tensor)."""
        import mitsuba as mi
        rgb_t, a_t = self.target(view)
        bgt = mi.TensorXf(np.broadcast_to(np.asarray(bg, np.float32), view.rgb.shape).copy())
        return rgb_t * a_t + bgt * (1.0 - a_t)

    # ---- bodies and poses ------------------------------------------------------------------------------
    @property
    def sds_body(self):
        from ..guidance.prior_data import SDS_POSE
        return self.bm.instance(self.phenotype, SDS_POSE)

    @property
    def sds_poser(self):
        if self._sds_poser is None:
            from ..body.canonical import Poser
            self._sds_poser = Poser(self.grid, self.can.bone_transforms, self.sds_body.bone_transforms)
        return self._sds_poser

    def pose(self, cloud, pose: str = "observed"):
        if pose == "observed":
            return self.poser.pose_cloud(cloud)
        if pose == "sds":
            return self.sds_poser.pose_cloud(cloud)
        if pose == "canonical":
            return cloud
        raise ValueError(f"pose {pose!r}: expected one of {POSES}")

    def render(self, clouds, camera, bg, pose: str = "observed", exact: bool = False, delta=None, num_labels=None,
               pixels=None):
        """Pose the canonical ``clouds`` (a SurfelCloud or a list) and render them from ``camera`` over ``bg``
        (only the ``pixels`` of ``lgs_mi.render.render`` when given)."""
        from ..render import RenderOptions, render
        from ..surfels import SurfelCloud
        cloud = SurfelCloud.concat([clouds] if isinstance(clouds, SurfelCloud) else clouds)
        posed = self.pose(cloud, pose)
        if delta is not None:
            from .camera_refine import rigid_cloud
            posed = rigid_cloud(posed, delta, self.scene_centre)
        c = self.cfg
        observed = pose == "observed"
        ell = self.lowpass_extent if observed else self.sds_lowpass_extent
        return render(posed, camera, RenderOptions(K=c.K, background=bg, lowpass_extent=ell,
                                                   proxy_margin=0.0 if exact else c.proxy_margin,
                                                   proxy_max_age=c.proxy_max_age, num_labels=num_labels),
                      pixels=pixels)

    # ---- captions --------------------------------------------------------------------------------------
    @property
    def gender(self) -> str:
        return "woman" if float(self.can.phenotype.get("gender", 0)) > 0.5 else "man"

    def caption(self, layer: str) -> str:
        """The dataset's caption for ``layer`` ('inner': the inner garments; 'outer': everything worn), in the
        embedded prior's vocabulary (e.g. "a photo of a man wearing navy pants"); '' without a scene spec."""
        from ..guidance.prior_data import caption_for_spec
        spec = self.meta.get("spec")
        return caption_for_spec(spec, self.gender, layer) if spec else ""
