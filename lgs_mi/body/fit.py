"""Fit Anny's phenotype, pose and global offset to multi-view label masks (issue 5 §2).

Observation: per view a camera and a label map (0 background, 1 skin/body, ≥ 2 garment; labels.json). No 2D
keypoint detector is available offline, so the fit uses silhouettes and labels only; across 72 views they bound
the body like a visual hull does.

Terms, per step over ``views_per_step`` random views (pixels; Anny forward in torch, float32, differentiable):

- **inside**: every body vertex projects inside the subject (skin or garment): mean of DT_out(π(v)), where
  DT_out is the distance (px) to the nearest subject pixel, read bilinearly. The body may not leave the
  silhouette anywhere, which also keeps it inside the garment where garment covers it.
- **skin**: every skin pixel is covered: for sampled skin pixels, the distance to the nearest projected vertex.
  The body must reach the silhouette where skin is seen.
- **cover** (weight 0.3): the same for sampled garment pixels — garments are close-fitting, so the body should
  not shrink far inside them; the weight lets loose cloth win over it.

Distances enter linearly (not squared, not truncated): a foot 60 px from the leg that should cover it pulls as
hard as one 2 px away, which is what gets a limb out of a wrong start (with a 20 px truncation, the first
version left one leg of a walking pose crossed over the other: 87 mm mean vertex error).
- **priors**: squared rotation angles of the fitted bones (radians², weight ``pose_prior``) and the phenotype's
  squared distance from its start (weight ``phenotype_prior``).

Phenotype through a sigmoid (Anny clamps to [0, 1], which would zero its gradient). Coarse to fine: stage 1 the
global offset, root rotation and height; stage 2 adds the limbs, spine, neck and head; stage 3 adds every
phenotype value. Fitted bones: ``FIT_BONES``; the rest keep Anny's reference pose.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .phenotype import PHENOTYPE_LABELS

LIMB_BONES = ["upperarm01.L", "upperarm01.R", "lowerarm01.L", "lowerarm01.R", "upperleg01.L", "upperleg01.R",
              "lowerleg01.L", "lowerleg01.R", "spine03", "neck01", "clavicle.L", "clavicle.R", "wrist.L", "wrist.R",
              "foot.L", "foot.R", "spine05", "head"]


@dataclass
class FitConfig:
    stages: tuple = (80, 220, 200)       # iterations of the three stages
    views_per_step: int = 8
    lr: float = 0.02
    skin_samples: int = 300
    cover_samples: int = 200
    vertex_stride: int = 3               # every n-th vertex for the coverage distances
    w_inside: float = 1.0
    w_skin: float = 1.0
    w_cover: float = 0.3
    pose_prior: float = 2.0
    phenotype_prior: float = 0.5
    start_phenotype: dict = field(default_factory=lambda: {"gender": 0.5, "age": 0.8, "muscle": 0.5,
                                                           "weight": 0.5, "height": 0.37, "proportions": 0.5})
    seed: int = 0
    torch_threads: int = 1               # 2 threads ran 7.6× slower than 1 beside a Dr.Jit job (0.27 vs 2.0 s/it)


@dataclass
class Observation:
    camera: object
    labels: np.ndarray                   # (H, W) uint8


@dataclass
class FitResult:
    phenotype: dict
    pose: dict                           # {bone: rotvec degrees, "translation": [x, y, z]}
    vertices: np.ndarray
    history: list
    residuals: dict


def load_observations(dataset_dir, split: str = "frames", stride: int = 1) -> list:
    from PIL import Image

    from ..render.camera import Camera
    root = Path(dataset_dir)
    tf = json.loads((root / "transforms.json").read_text())
    obs = []
    for f in tf[split][::stride]:
        cam = Camera.from_nerf(f, {"w": tf["w"], "h": tf["h"]}, name=Path(f["file_path"]).stem)
        lab = np.asarray(Image.open(root / f["mask_path"]))
        if lab.shape != (cam.height, cam.width):
            raise ValueError(f"{f['mask_path']}: mask is {lab.shape[::-1]}, camera is {cam.width}x{cam.height}")
        obs.append(Observation(cam, lab))
    return obs


def _rodrigues(rv):
    import torch
    th = torch.sqrt((rv * rv).sum(-1, keepdim=True) + 1e-12)
    k = rv / th
    K = torch.zeros(rv.shape[:-1] + (3, 3), dtype=rv.dtype)
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = k[..., 2], -k[..., 1], k[..., 0]
    s, c = torch.sin(th)[..., None], torch.cos(th)[..., None]
    return torch.eye(3, dtype=rv.dtype) + s * K + (1 - c) * K @ K


class _Prepared:
    """Per view: DT_out as a torch image, skin and garment pixel lists, the projection matrices."""

    def __init__(self, o: Observation):
        import torch
        from scipy.ndimage import distance_transform_edt
        subj = o.labels > 0
        self.H, self.W = o.labels.shape
        self.dt = torch.tensor(distance_transform_edt(~subj), dtype=torch.float32)[None, None]
        ys, xs = np.nonzero(o.labels == 1)
        self.skin = np.stack([xs + 0.5, ys + 0.5], 1).astype(np.float32)
        ys, xs = np.nonzero(o.labels >= 2)
        self.garment = np.stack([xs + 0.5, ys + 0.5], 1).astype(np.float32)
        c = o.camera
        self.K = torch.tensor([[c.fx, 0, c.cx], [0, c.fy, c.cy], [0, 0, 1]], dtype=torch.float32)
        w2c = c.w2c
        self.R = torch.tensor(w2c[:3, :3], dtype=torch.float32)
        self.t = torch.tensor(w2c[:3, 3], dtype=torch.float32)

    def project(self, v):
        x = v @ self.R.T + self.t
        uvw = x @ self.K.T
        return uvw[:, :2] / uvw[:, 2:3].clamp(min=1e-4)

    def sample_dt(self, uv):
        import torch
        g = torch.stack([uv[:, 0] / self.W * 2 - 1, uv[:, 1] / self.H * 2 - 1], -1)[None, None]
        return torch.nn.functional.grid_sample(self.dt, g, mode="bilinear", padding_mode="border",
                                               align_corners=False)[0, 0, 0]


def fit_body(observations: list, cfg: FitConfig | None = None, progress=None) -> FitResult:
    import torch
    cfg = cfg or FitConfig()
    prev = torch.get_num_threads()
    torch.set_num_threads(cfg.torch_threads)
    try:
        return _fit(observations, cfg, progress)
    finally:
        torch.set_num_threads(prev)


def _fit(observations: list, cfg: FitConfig, progress) -> FitResult:
    import torch

    from ..dataset.colmap import look_at_point
    from . import body_model
    if len(observations) < 4:
        raise ValueError(f"body fit: {len(observations)} views; need at least 4 (72 around the subject is typical)")
    bm = body_model()
    model = bm.model
    B = len(bm.bone_labels)
    index = {b: i for i, b in enumerate(bm.bone_labels)}
    fit_ids = [index[b] for b in LIMB_BONES]
    rng = np.random.default_rng(cfg.seed)
    torch.manual_seed(cfg.seed)
    prep = [_Prepared(o) for o in observations]

    start = np.array([cfg.start_phenotype[k] for k in PHENOTYPE_LABELS], np.float64)
    logit0 = torch.tensor(np.log(start / (1 - start)), dtype=torch.float32)
    logit = logit0.clone().requires_grad_(True)
    bone_rv = torch.zeros(len(fit_ids), 3, requires_grad=True)
    root_rv = torch.zeros(3, requires_grad=True)
    trans = torch.zeros(3, requires_grad=True)
    # start the offset at the centre of the cameras' common look-at point (the subject)
    trans.data[:] = torch.tensor(look_at_point([o.camera for o in observations]) - _rest_centre(bm), dtype=torch.float32)
    h_idx = PHENOTYPE_LABELS.index("height")

    def forward(full_pheno: bool):
        P = torch.eye(4).repeat(1, B, 1, 1)
        P[0, fit_ids, :3, :3] = _rodrigues(bone_rv)
        P[0, 0, :3, :3] = _rodrigues(root_rv)
        P[0, 0, :3, 3] = trans
        ph = torch.sigmoid(logit)
        if not full_pheno:   # stage 1: only the height moves
            mask = torch.zeros(len(PHENOTYPE_LABELS))
            mask[h_idx] = 1
            ph = torch.sigmoid(logit0) * (1 - mask) + ph * mask
        out = model(pose_parameters=P, phenotype_kwargs={k: ph[i:i + 1] for i, k in enumerate(PHENOTYPE_LABELS)})
        return out["vertices"][0], ph

    history = []
    stages = [([root_rv, trans, logit], False), ([root_rv, trans, logit, bone_rv], False),
              ([root_rv, trans, logit, bone_rv], True)]
    it_total = sum(cfg.stages)
    it = 0
    for (params, full), n_it in zip(stages, cfg.stages):
        opt = torch.optim.Adam(params, lr=cfg.lr)
        for _ in range(n_it):
            views = rng.choice(len(prep), min(cfg.views_per_step, len(prep)), replace=False)
            v, ph = forward(full)
            terms = _terms(v, views, prep, cfg, rng)
            pose_pen = (bone_rv * bone_rv).sum() * cfg.pose_prior / max(1, len(fit_ids))
            ph_pen = ((ph - torch.sigmoid(logit0)) ** 2).sum() * cfg.phenotype_prior
            loss = terms["inside"] * cfg.w_inside + terms["skin"] * cfg.w_skin + terms["cover"] * cfg.w_cover \
                + pose_pen + ph_pen
            opt.zero_grad()
            loss.backward()
            opt.step()
            history.append({"it": it, "loss": float(loss.detach()), **{k: float(x.detach()) for k, x in terms.items()},
                            "pose_prior": float(pose_pen.detach()), "phenotype_prior": float(ph_pen.detach())})
            it += 1
            if progress and (it % 25 == 0 or it == it_total):
                progress(it, it_total, float(loss))
    with torch.no_grad():
        v, ph = forward(True)
        res = _terms(v, np.arange(len(prep)), prep, cfg, np.random.default_rng(1), reduce=False)
    pheno = {k: float(ph[i]) for i, k in enumerate(PHENOTYPE_LABELS)}
    pose = {b: np.degrees(r).tolist() for b, r in zip(LIMB_BONES, bone_rv.detach().numpy().astype(np.float64))}
    pose["root"] = np.degrees(root_rv.detach().numpy().astype(np.float64)).tolist()
    pose["translation"] = trans.detach().numpy().astype(np.float64).tolist()
    return FitResult(pheno, pose, v.detach().numpy().astype(np.float64), history, res)


def _terms(v, views, prep, cfg, rng, reduce: bool = True):
    import torch
    vs = v[::cfg.vertex_stride]
    inside, skin, cover = [], [], []
    for i in views:
        p = prep[i]
        uv = p.project(v)
        inside.append(p.sample_dt(uv).mean())
        uvs = p.project(vs)
        for pix, n, acc in ((p.skin, cfg.skin_samples, skin), (p.garment, cfg.cover_samples, cover)):
            if len(pix) == 0:
                acc.append(torch.zeros(()))
                continue
            s = torch.tensor(pix[rng.choice(len(pix), min(n, len(pix)), replace=False)])
            acc.append(torch.cdist(s, uvs).min(1).values.mean())
    if not reduce:
        return {"inside_px_mean": float(torch.stack(inside).mean()), "skin_px_mean": float(torch.stack(skin).mean()),
                "garment_px_mean": float(torch.stack(cover).mean())}
    return {"inside": torch.stack(inside).mean(), "skin": torch.stack(skin).mean(), "cover": torch.stack(cover).mean()}


def _rest_centre(bm) -> np.ndarray:
    inst = bm.instance({"gender": 0.5, "age": 0.8, "muscle": 0.5, "weight": 0.5, "height": 0.37,
                        "proportions": 0.5}, "reference")
    lo, hi = inst.vertices.min(0), inst.vertices.max(0)
    return 0.5 * (lo + hi)


# ---- evaluation against a GT body ---------------------------------------------------------------------------
def body_errors(fit_body: dict, gt_body: dict, observations: list, similarity=(1.0, np.eye(3), np.zeros(3))) -> dict:
    """Vertex error (all, and skin-visible: vertices seen on a skin pixel in some view), keypoint (joint) error and
    height error of a fitted body.json against the GT one (same topology). ``similarity`` (s, R, t) maps the fit's
    frame into the GT frame first (identity when both share it); ``observations`` carry GT-frame cameras."""
    from . import body_model
    bm = body_model()
    s, R, t = similarity
    gt = bm.instance(gt_body["phenotype"], gt_body["pose"])
    fit = bm.instance(fit_body["phenotype"], fit_body["pose"])
    err = np.linalg.norm(s * fit.vertices @ np.asarray(R).T + t - gt.vertices, axis=1)
    vis = skin_visible(gt, observations)
    kp = np.linalg.norm(s * fit.coco17() @ np.asarray(R).T + t - gt.coco17(), axis=1)
    height = lambda ph: float(np.ptp(bm.instance(ph, "reference").vertices[:, 2]))
    h_fit, h_gt = s * height(fit_body["phenotype"]), height(gt_body["phenotype"])
    return {"vertex_error_mm": float(1e3 * err.mean()), "vertex_error_skin_visible_mm": float(1e3 * err[vis].mean()),
            "skin_visible_vertices": int(vis.sum()), "joint_error_mm": float(1e3 * kp.mean()),
            "height_error_mm": float(1e3 * (h_fit - h_gt)), "height_fit_m": h_fit, "height_gt_m": h_gt,
            "phenotype_fit": fit_body["phenotype"], "phenotype_gt": gt.phenotype}


def evaluate_fit(result: FitResult, gt_body: dict, observations: list) -> dict:
    """:func:`body_errors` of a fit made with the GT cameras."""
    return body_errors({"phenotype": result.phenotype, "pose": result.pose}, gt_body, observations)


def skin_visible(gt, observations) -> np.ndarray:
    """GT vertices that project onto a skin pixel, unoccluded (a ray test against the GT body), in some view."""
    import mitsuba as mi
    import drjit as dr

    from ..dataset.mitsuba_gt import GTScene
    from ..scan.mesh import TexturedMesh
    sc = GTScene([TexturedMesh("b", gt.vertices, gt.faces, 1, vertex_colors=np.full(gt.vertices.shape, 0.5))])
    vis = np.zeros(len(gt.vertices), bool)
    V = gt.vertices
    for o in observations:
        c = o.camera
        uv, z = c.project(V)
        x, y = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        ok = (z > 0) & (x >= 0) & (x < c.width) & (y >= 0) & (y < c.height)
        ok[ok] &= o.labels[y[ok], x[ok]] == 1
        d = V - c.center
        dist = np.linalg.norm(d, axis=1)
        dn = d / dist[:, None]
        ray = mi.Ray3f(mi.Point3f(*[mi.Float(np.full(len(V), c.center[i], np.float32)) for i in range(3)]),
                       mi.Vector3f(*[mi.Float(dn[:, i].astype(np.float32)) for i in range(3)]))
        pi = sc.scene.ray_intersect_preliminary(ray)
        t = np.asarray(dr.select(pi.is_valid(), pi.t, 1e9))
        vis |= ok & (t > dist - 0.01)
    return vis


def fit_figure(result: FitResult, observations: list, path, views: int = 4) -> Path:
    """Fitted body silhouette (red outline) over the label masks of a few views."""
    from scipy.ndimage import binary_dilation

    from ..report import save_png
    from . import body_model
    from ..dataset.mitsuba_gt import GTScene
    from ..scan.mesh import TexturedMesh
    bm = body_model()
    inst = bm.instance(result.phenotype, result.pose)
    sc = GTScene([TexturedMesh("b", inst.vertices, inst.faces, 1, vertex_colors=np.full(inst.vertices.shape, 0.5))])
    colours = np.array([[1, 1, 1], [0.9, 0.75, 0.62], [0.3, 0.75, 0.35], [0.35, 0.45, 0.9], [0.85, 0.8, 0.2]])
    tiles = []
    for i in np.linspace(0, len(observations) - 1, views).astype(int):
        o = observations[i]
        r = sc.render(o.camera, 1, "albedo")
        sil = r.alpha > 0.5
        edge = binary_dilation(sil, iterations=1) & ~sil
        img = colours[np.clip(o.labels, 0, 4)].copy()
        img[sil] = 0.6 * img[sil] + 0.4 * np.array([0.8, 0.2, 0.2])
        img[edge] = [0.8, 0.0, 0.0]
        tiles.append(img)
    save_png(Path(path), np.concatenate(tiles, 1))
    return Path(path)
