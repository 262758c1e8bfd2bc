"""Named poses for Anny as per-bone rotations.

Anny's default ``local-ref`` pose parameterisation: each bone's 4×4 delta is a rotation about the bone's head in
world-aligned axes (Z up, −Y front, body's left = +X). Identity deltas give Anny's reference pose (an A-pose with
the arms 48° below horizontal). Signs used below: about +Y a positive angle lowers the left arm and moves the
left foot inwards; about +X a negative angle swings a thigh forward, a positive one bends a knee (shin back) or
tilts the spine forward.

A pose is given as a name from ``POSES``, ``random-<seed>`` (a plausible random pose), or a dict
``{bone_label: [rx, ry, rz]}`` of rotation vectors in degrees (optionally with ``"base": <name>``, and
``"translation": [x, y, z]`` in metres: the root bone's delta translation, i.e. the body's global offset — the
body fit writes it).
"""
from __future__ import annotations

import numpy as np

# bone: rotation vector (degrees) in world-aligned axes
POSES = {
    "reference": {},
    # legs apart, arms lowered and clear of the torso (the canonical pose of lgs-mi)
    "canonical": {"upperleg01.L": [0, -12, 0], "upperleg01.R": [0, 12, 0],
                  "upperarm01.L": [0, -13, 0], "upperarm01.R": [0, 13, 0]},
    "a_pose": {"upperarm01.L": [0, -3, 0], "upperarm01.R": [0, 3, 0]},
    "t_pose": {"upperarm01.L": [0, -48, 0], "upperarm01.R": [0, 48, 0]},
    "arms_raised": {"upperarm01.L": [0, -125, 0], "upperarm01.R": [0, 125, 0]},
    "walking": {"upperleg01.L": [-25, 0, 0], "upperleg01.R": [15, 0, 0], "lowerleg01.R": [25, 0, 0],
                "lowerleg01.L": [6, 0, 0], "upperarm01.L": [18, 0, 0], "upperarm01.R": [-18, 0, 0],
                "lowerarm01.R": [-15, 0, 0]},
    "seated_bend": {"upperleg01.L": [-65, -14, 0], "upperleg01.R": [-65, 14, 0], "lowerleg01.L": [70, 0, 0],
                    "lowerleg01.R": [70, 0, 0], "spine03": [8, 0, 0], "upperarm01.L": [-12, -14, 0],
                    "upperarm01.R": [-12, 14, 0]},
}

# ranges (degrees) of the random plausible poses: bone -> (axis, lo, hi)
_RANDOM = [
    ("upperarm01.L", 1, -45, 25), ("upperarm01.R", 1, -25, 45), ("upperarm01.L", 0, -30, 30),
    ("upperarm01.R", 0, -30, 30), ("upperleg01.L", 0, -30, 15), ("upperleg01.R", 0, -30, 15),
    ("upperleg01.L", 1, -15, 2), ("upperleg01.R", 1, -2, 15), ("lowerleg01.L", 0, 0, 35), ("lowerleg01.R", 0, 0, 35),
    ("spine03", 0, -8, 15), ("spine03", 2, -15, 15), ("neck01", 2, -25, 25), ("lowerarm01.L", 0, -30, 0),
    ("lowerarm01.R", 0, -30, 0),
]


def rotvec_matrix(rv_deg) -> np.ndarray:
    rv = np.radians(np.asarray(rv_deg, dtype=np.float64))
    th = np.linalg.norm(rv)
    if th < 1e-12:
        return np.eye(3)
    k = rv / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def pose_rotations(pose) -> dict:
    """Resolve a pose spec to ``{bone: rotation vector in degrees}``."""
    if isinstance(pose, str):
        if pose.startswith("random-"):
            try:
                seed = int(pose.split("-", 1)[1])
            except ValueError:
                raise ValueError(f"pose {pose!r}: random poses are named 'random-<integer seed>'") from None
            rng = np.random.default_rng(seed)
            out: dict = {}
            for bone, axis, lo, hi in _RANDOM:
                v = out.setdefault(bone, [0.0, 0.0, 0.0])
                v[axis] += float(rng.uniform(lo, hi))
            return out
        if pose not in POSES:
            raise ValueError(f"unknown pose {pose!r}; known: {sorted(POSES)} or 'random-<seed>'")
        return {k: list(v) for k, v in POSES[pose].items()}
    if isinstance(pose, dict):
        base = pose.get("base", "reference")
        out = pose_rotations(base)
        for k, v in pose.items():
            if k == "base":
                continue
            if k == "translation":
                t = np.asarray(v, dtype=np.float64)
                if t.shape != (3,) or not np.all(np.isfinite(t)):
                    raise ValueError(f"pose translation: expected [x, y, z] in metres, got {v!r}")
                out[k] = t.tolist()
                continue
            v = np.asarray(v, dtype=np.float64)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise ValueError(f"pose bone {k!r}: expected a rotation vector [rx, ry, rz] in degrees, got {v.tolist()}")
            out[k] = v.tolist()
        return out
    raise ValueError(f"pose: expected a name or a dict of bone rotations, got {type(pose).__name__}")


def pose_parameters(pose, bone_labels) -> np.ndarray:
    """(B,4,4) local-ref pose deltas for Anny's bones; unknown bone names raise ValueError."""
    rots = pose_rotations(pose)
    trans = rots.pop("translation", None)
    index = {b: i for i, b in enumerate(bone_labels)}
    unknown = sorted(set(rots) - set(index))
    if unknown:
        raise ValueError(f"pose: unknown bones {unknown}")
    P = np.tile(np.eye(4), (len(bone_labels), 1, 1))
    for b, rv in rots.items():
        P[index[b], :3, :3] = rotvec_matrix(rv)
    if trans is not None:
        P[index[bone_labels[0]], :3, 3] = trans      # bone 0 is Anny's root
    return P


def walk_cycle(frames: int = 12) -> list:
    """A walking cycle as ``frames`` pose dicts: the ``walking`` pose's rotations scaled by sin of the phase, so the
    legs and arms swing forward and back in turn (the knees bend by |sin|: a knee never bends backwards)."""
    if frames < 2:
        raise ValueError(f"walk_cycle: need at least 2 frames, got {frames}")
    out = []
    for i in range(frames):
        s = float(np.sin(2 * np.pi * i / frames))
        pose = {}
        for bone, rv in POSES["walking"].items():
            k = abs(s) if bone.startswith("lowerleg") or bone.startswith("lowerarm") else s
            pose[bone] = [k * a for a in rv]
        out.append(pose)
    return out
