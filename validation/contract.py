"""The reference's own contract: the 2DGS constants and a pinhole camera built from raw numbers.

Nothing here is imported from ``lgs_mi``: the torch reference must not share a default, a focal-length formula
or a pixel convention with the renderer it checks, or a wrong value would change both sides alike and pass
(issue 19, "shared-mode blindness"). The constants are those of 2DGS (``hbb1/diff-surfel-rasterization``,
``forward.cu``; the paper, §4) and of the renderer contract in ``docs/validation.md``:

- T_MIN = 1e-4 (stop once T·(1 − α) < 1e-4), ALPHA_MAX = 0.99, ALPHA_MIN = 1/255, NEAR = 0.2 (``near_n``);
- the object-space low-pass ρ2D = FILTER_INV_SQUARE·‖c − pixel‖² with FILTER_INV_SQUARE = 2 (σ = 1/√2 px);
- the distortion's NDC-like depth m = f/(f − n)·(1 − n/z) with n = 0.2, f = 100;
- the support of a surfel in σ units: k(o) = sqrt(2 ln(o / ALPHA_MIN)) (beyond it o·G < ALPHA_MIN), at most
  SUPPORT_SIGMAS = sqrt(2 ln 255), 0 for o ≤ ALPHA_MIN (SUPPORT_RULE "opacity"; "fixed": SUPPORT_SIGMAS always);
- the support's shape, with half-extents E = k·max(s, ℓ): the octagon |ξ| ≤ E_u, |η| ≤ E_v, |ξ|/E_u + |η|/E_v ≤
  OCTAGON_DIAMOND = √2, the regular octagon around the ellipse of half-axes E (our choice, not 2DGS's: its
  rasteriser cuts a screen-space square);
- the low-pass floor ℓ of the support: σ_lp pixels at the distance from the eye to the centre of the cloud's
  bounding box, with the mean of the two focal lengths, and at least NEAR.

Cameras (``RefCamera``) are OpenCV pinholes given as raw K (3×3) and world-to-camera R, t; pixel (i, j) has
its centre at (i + 0.5, j + 0.5). ``ref_camera`` builds one from eye / target / up / vertical field of view
with its own maths, then applies a roll about the optical axis, an fx/fy ratio and a principal-point offset.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

T_MIN = 1e-4
ALPHA_MAX = 0.99
ALPHA_MIN = 1.0 / 255.0
NEAR = 0.2
FILTER_INV_SQUARE = 2.0
LOWPASS_SIGMA_PX = 1.0 / math.sqrt(FILTER_INV_SQUARE)
SUPPORT_SIGMAS = math.sqrt(2.0 * math.log(255.0))
SUPPORT_RULE = "opacity"
OCTAGON_DIAMOND = math.sqrt(2.0)
DIST_NEAR = 0.2
DIST_FAR = 100.0


@dataclass(frozen=True)
class RefCamera:
    K: np.ndarray        # 3×3 intrinsics, pixels
    R: np.ndarray        # 3×3 world → camera rotation (rows: camera x right, y down, z forward in world)
    t: np.ndarray        # world → camera translation: x_cam = R x_world + t
    width: int
    height: int

    @property
    def eye(self) -> np.ndarray:
        return -self.R.T @ self.t

    @property
    def P(self) -> np.ndarray:
        """3×4 projection K [R | t]."""
        return self.K @ np.concatenate([self.R, self.t[:, None]], 1)


def ref_camera(eye, target, up=(0.0, 0.0, 1.0), *, width: int, height: int, fov_y_deg: float, roll_deg: float = 0.0,
               fx_over_fy: float = 1.0, principal_offset=(0.0, 0.0)) -> RefCamera:
    """A pinhole at ``eye`` looking at ``target``; image y points along −``up`` (projected). fy from the vertical
    field of view, fx = fx_over_fy·fy, principal point at the image centre plus ``principal_offset`` pixels; the
    camera is then rolled by ``roll_deg`` about its optical axis (positive: the image content turns clockwise)."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target - eye
    z = z / np.linalg.norm(z)
    y = -(up - (up @ z) * z)          # image "down" is minus the up vector, orthogonalised against z
    y = y / np.linalg.norm(y)
    x = np.cross(y, z)                # right-handed: x = y × z
    c, s = math.cos(math.radians(roll_deg)), math.sin(math.radians(roll_deg))
    x, y = c * x + s * y, -s * x + c * y
    R = np.stack([x, y, z], 0)
    fy = 0.5 * height / math.tan(0.5 * math.radians(fov_y_deg))
    K = np.array([[fx_over_fy * fy, 0.0, 0.5 * width + principal_offset[0]],
                  [0.0, fy, 0.5 * height + principal_offset[1]],
                  [0.0, 0.0, 1.0]])
    return RefCamera(K, R, -R @ eye, int(width), int(height))


def lowpass_floor(means: np.ndarray, cam: RefCamera) -> float:
    """ℓ (metres): σ_lp pixels at the distance from the eye to the bounding-box centre of ``means``."""
    m = np.asarray(means, dtype=np.float64)
    centre = 0.5 * (m.min(0) + m.max(0))
    dist = max(float(np.linalg.norm(centre - cam.eye)), NEAR)
    return LOWPASS_SIGMA_PX * dist / (0.5 * (cam.K[0, 0] + cam.K[1, 1]))
