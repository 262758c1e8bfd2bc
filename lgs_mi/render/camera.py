"""Pinhole cameras in the OpenCV convention (x right, y down, z forward), pixel centres at +0.5.

A ``Camera`` holds intrinsics ``fx fy cx cy`` in pixels, the image size, and a camera-to-world 4×4 ``c2w``
(OpenCV axes). Pixel (i, j) — column i, row j — has its centre at image coordinates (i + 0.5, j + 0.5); the
ray through image point (x, y) has camera-space direction ((x − cx)/fx, (y − cy)/fy, 1). On disk, cameras
follow the NeRF / instant-ngp ``transforms.json`` convention (OpenGL camera-to-world: x right, y up, z back);
``to_nerf`` / ``from_nerf`` convert.

``lowpass_scale`` (default 1): the camera samples the image plane of a camera that many times finer, so the
trainer renders its screen-space low-pass (σ in pixels) at that finer camera's size: σ / ``lowpass_scale`` of its own
pixels. ``strided`` makes such a camera from every s-th pixel of this one (its rays are the same rays);
``supersampled`` one with n × n rays in each pixel of this one (``lowpass_scale`` 1/n: the low-pass stays this
camera's), whose image ``render.box_average`` takes back to this camera's pixels.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass
class Camera:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    c2w: np.ndarray = field(default_factory=lambda: np.eye(4))
    name: str = ""
    lowpass_scale: float = 1.0

    def __post_init__(self):
        for nm in ("fx", "fy", "cx", "cy"):
            v = getattr(self, nm)
            try:
                v = float(v)
            except (TypeError, ValueError):
                raise ValueError(f"Camera.{nm}: not a number ({v!r})") from None
            if not np.isfinite(v):
                raise ValueError(f"Camera.{nm}: must be finite, got {v}")
            setattr(self, nm, v)
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"Camera.fx/fy: focal lengths must be > 0, got fx={self.fx}, fy={self.fy}")
        if not (np.isfinite(float(self.lowpass_scale)) and float(self.lowpass_scale) > 0.0):
            raise ValueError(f"Camera.lowpass_scale: must be a finite number > 0, got {self.lowpass_scale!r}")
        self.lowpass_scale = float(self.lowpass_scale)
        for nm in ("width", "height"):
            v = getattr(self, nm)
            if int(v) != v or int(v) <= 0:
                raise ValueError(f"Camera.{nm}: must be a positive integer, got {v!r}")
            setattr(self, nm, int(v))
        c2w = np.asarray(self.c2w, dtype=np.float64)
        if c2w.shape != (4, 4):
            raise ValueError(f"Camera.c2w: expected a 4x4 matrix, got shape {c2w.shape}")
        if not np.all(np.isfinite(c2w)):
            raise ValueError("Camera.c2w: contains NaN/inf")
        r = c2w[:3, :3]
        if np.abs(r.T @ r - np.eye(3)).max() > 1e-4 or np.linalg.det(r) < 0:
            raise ValueError("Camera.c2w: the rotation part is not a proper rotation (orthonormal, det +1)")
        if np.abs(c2w[3] - [0, 0, 0, 1]).max() > 1e-9:
            raise ValueError("Camera.c2w: last row must be [0, 0, 0, 1]")
        self.c2w = c2w

    # ---- basic geometry -------------------------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @property
    def w2c(self) -> np.ndarray:
        r, t = self.c2w[:3, :3], self.c2w[:3, 3]
        m = np.eye(4)
        m[:3, :3] = r.T
        m[:3, 3] = -r.T @ t
        return m

    @property
    def center(self) -> np.ndarray:
        return self.c2w[:3, 3].copy()

    @property
    def forward(self) -> np.ndarray:
        return self.c2w[:3, 2].copy()

    @property
    def fov_y_deg(self) -> float:
        return float(np.degrees(2 * np.arctan(0.5 * self.height / self.fy)))

    def project(self, points) -> tuple[np.ndarray, np.ndarray]:
        """World points (M,3) → (pixel coordinates (M,2) with centres at +0.5, camera-space depth z (M,))."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        pc = p @ self.w2c[:3, :3].T + self.w2c[:3, 3]
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([self.fx * pc[:, 0] / z + self.cx, self.fy * pc[:, 1] / z + self.cy], 1)
        return uv, z

    def ray_directions_numpy(self) -> np.ndarray:
        """Unit world-space ray directions (H*W, 3), row-major (index = row * W + column)."""
        x = np.arange(self.width) + 0.5
        y = np.arange(self.height) + 0.5
        xx, yy = np.meshgrid(x, y)
        d = np.stack([(xx - self.cx) / self.fx, (yy - self.cy) / self.fy, np.ones_like(xx)], -1).reshape(-1, 3)
        d = d @ self.c2w[:3, :3].T
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def rays(self):
        """(origin Point3f, unit direction Vector3f, pixel coordinates Point2f) for every pixel, row-major."""
        from .. import backend
        backend.init()
        import drjit as dr
        import mitsuba as mi
        w, h = self.width, self.height
        # camera constants are opaque so that kernels are reused across cameras (no baked-in literals)
        op = lambda v: dr.opaque(mi.Float, float(v))
        idx = dr.arange(mi.UInt32, w * h)
        px = mi.Float(idx % w) + 0.5
        py = mi.Float(idx // w) + 0.5
        dc = mi.Vector3f((px - op(self.cx)) / op(self.fx), (py - op(self.cy)) / op(self.fy), 1.0)
        r = [[op(self.c2w[i, j]) for j in range(3)] for i in range(3)]
        d = mi.Vector3f(
            r[0][0] * dc.x + r[0][1] * dc.y + r[0][2] * dc.z,
            r[1][0] * dc.x + r[1][1] * dc.y + r[1][2] * dc.z,
            r[2][0] * dc.x + r[2][1] * dc.y + r[2][2] * dc.z)
        d = dr.normalize(d)
        zero = dr.zeros(mi.Float, w * h)
        o = mi.Point3f(*[zero + op(v) for v in self.c2w[:3, 3]])
        return o, d, mi.Point2f(px, py)

    def strided(self, stride: int, x0: int = 0, y0: int = 0) -> "Camera":
        """The camera of pixels (x0 + stride·i, y0 + stride·j) of this one, i < width // stride, j < height //
        stride: the same rays, a ``stride``-times coarser grid, the low-pass of this camera (``lowpass_scale``)."""
        s = int(stride)
        if s < 1 or not (0 <= x0 < s and 0 <= y0 < s):
            raise ValueError(f"Camera.strided: stride {stride} >= 1 and an offset in [0, stride) needed, got "
                             f"({x0}, {y0})")
        # pixel centre (i + 0.5) of the strided camera is pixel centre (x0 + s·i + 0.5) of this one
        return Camera(self.fx / s, self.fy / s, (self.cx - x0 - 0.5) / s + 0.5, (self.cy - y0 - 0.5) / s + 0.5,
                      self.width // s, self.height // s, self.c2w, name=self.name,
                      lowpass_scale=self.lowpass_scale * s)

    def supersampled(self, n: int) -> "Camera":
        """The camera of n × n rays in each pixel of this one, at the centres of its n × n sub-pixels (pixel (i, j)'s
        are pixels (n·i + a, n·j + b), a, b < n, of the returned camera), with this camera's low-pass
        (``lowpass_scale`` / n); this camera itself for n = 1."""
        n = int(n)
        if n < 1:
            raise ValueError(f"Camera.supersampled: n must be a positive integer, got {n}")
        if n == 1:
            return self
        # sub-pixel centre (n·i + a + 0.5) / n of this camera's image plane is pixel centre n·i + a + 0.5 there
        return Camera(self.fx * n, self.fy * n, self.cx * n, self.cy * n, self.width * n, self.height * n, self.c2w,
                      name=self.name, lowpass_scale=self.lowpass_scale / n)

    # ---- conversions ----------------------------------------------------------------------------------
    def to_nerf(self) -> dict:
        """A ``transforms.json`` frame: OpenGL camera-to-world and per-frame intrinsics."""
        return {"transform_matrix": (self.c2w @ OPENCV_TO_OPENGL).tolist(), "fl_x": self.fx, "fl_y": self.fy,
                "cx": self.cx, "cy": self.cy, "w": self.width, "h": self.height}

    @classmethod
    def from_nerf(cls, frame: dict, defaults: dict | None = None, name: str = "") -> "Camera":
        """Read a NeRF frame; intrinsics may be per frame or in ``defaults`` (the file's top level).

        Accepts ``fl_x/fl_y`` or ``camera_angle_x`` (horizontal field of view, radians).
        """
        g = dict(defaults or {})
        g.update(frame)
        if "transform_matrix" not in g:
            raise ValueError(f"camera {name or '?'}: frame has no transform_matrix")
        if "w" not in g or "h" not in g:
            raise ValueError(f"camera {name or '?'}: image size w/h missing")
        w, h = int(g["w"]), int(g["h"])
        if "fl_x" in g:
            fx = float(g["fl_x"])
            fy = float(g.get("fl_y", fx))
        elif "camera_angle_x" in g:
            fx = 0.5 * w / np.tan(0.5 * float(g["camera_angle_x"]))
            fy = fx
        else:
            raise ValueError(f"camera {name or '?'}: no focal length (fl_x or camera_angle_x)")
        cx = float(g.get("cx", w / 2))
        cy = float(g.get("cy", h / 2))
        c2w = np.asarray(g["transform_matrix"], dtype=np.float64) @ OPENCV_TO_OPENGL
        return cls(fx, fy, cx, cy, w, h, c2w, name=name)

    @classmethod
    def look_at(cls, eye, target, up=(0, 0, 1), *, width: int, height: int, fov_y_deg: float | None = None,
                fx: float | None = None, name: str = "") -> "Camera":
        """Camera at ``eye`` looking at ``target`` with ``up`` roughly up in the image (default world +Z)."""
        eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
        fwd = target - eye
        if np.linalg.norm(fwd) < 1e-12:
            raise ValueError("Camera.look_at: eye and target coincide")
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, up)
        if np.linalg.norm(right) < 1e-9:
            raise ValueError("Camera.look_at: up is parallel to the viewing direction")
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        c2w = np.eye(4)
        c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, down, fwd, eye
        if fx is None:
            if fov_y_deg is None:
                raise ValueError("Camera.look_at: give fov_y_deg or fx")
            if not 0 < fov_y_deg < 180:
                raise ValueError(f"Camera.look_at: fov_y_deg must be in (0, 180), got {fov_y_deg}")
            fx = 0.5 * height / np.tan(np.radians(fov_y_deg) / 2)
        return cls(fx, fx, width / 2, height / 2, width, height, c2w, name=name)
