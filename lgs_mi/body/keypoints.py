"""COCO keypoints → OpenPose-18 skeleton images (the ControlNet-OpenPose conditioning format).

OpenPose-18 order: nose, neck, r_shoulder, r_elbow, r_wrist, l_shoulder, l_elbow, l_wrist, r_hip, r_knee,
r_ankle, l_hip, l_knee, l_ankle, r_eye, l_eye, r_ear, l_ear; the neck is the midpoint of the shoulders. Limbs
and colours follow the OpenPose / ControlNet annotator convention (limb i drawn in colour i, joints as dots).
"""
from __future__ import annotations

import numpy as np

OPENPOSE18 = ["nose", "neck", "right_shoulder", "right_elbow", "right_wrist", "left_shoulder", "left_elbow",
              "left_wrist", "right_hip", "right_knee", "right_ankle", "left_hip", "left_knee", "left_ankle",
              "right_eye", "left_eye", "right_ear", "left_ear"]
LIMBS = [(1, 2), (1, 5), (2, 3), (3, 4), (5, 6), (6, 7), (1, 8), (8, 9), (9, 10), (1, 11), (11, 12), (12, 13),
         (1, 0), (0, 14), (14, 16), (0, 15), (15, 17)]
COLOURS = [(255, 0, 0), (255, 85, 0), (255, 170, 0), (255, 255, 0), (170, 255, 0), (85, 255, 0), (0, 255, 0),
           (0, 255, 85), (0, 255, 170), (0, 255, 255), (0, 170, 255), (0, 85, 255), (0, 0, 255), (85, 0, 255),
           (170, 0, 255), (255, 0, 255), (255, 0, 170), (255, 0, 85)]


def openpose18(labels, keypoints) -> np.ndarray:
    """(18,3) OpenPose joints from named keypoints (Anny's COCO-23)."""
    k = dict(zip(labels, np.asarray(keypoints)))
    out = []
    for name in OPENPOSE18:
        out.append(0.5 * (k["left_shoulder"] + k["right_shoulder"]) if name == "neck" else k[name])
    return np.array(out)


def skeleton_image(joints3d: np.ndarray, camera, stick_width: int = 4) -> np.ndarray:
    """An RGB uint8 (H,W,3) OpenPose-18 image of world-space joints seen by ``camera`` (black background).
    Joints behind the camera or outside the image are left out, with their limbs."""
    from PIL import Image, ImageDraw
    uv, z = camera.project(joints3d)
    ok = (z > 0) & np.all(np.isfinite(uv), 1)
    img = Image.new("RGB", (camera.width, camera.height))
    d = ImageDraw.Draw(img, "RGBA")
    s = max(1, int(round(stick_width * camera.width / 512)))
    for i, (a, b) in enumerate(LIMBS):
        if ok[a] and ok[b]:
            d.line([tuple(uv[a]), tuple(uv[b])], fill=COLOURS[i] + (153,), width=2 * s)
    for i in range(18):
        if ok[i]:
            x, y = uv[i]
            d.ellipse([x - s, y - s, x + s, y + s], fill=COLOURS[i])
    return np.asarray(img)
