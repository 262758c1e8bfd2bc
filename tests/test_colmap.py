"""Cameras from photos: similarity fits, COLMAP model round trips, error measures, rig checks, and COLMAP itself on
a small synthetic capture in front of the textured room."""
from pathlib import Path

import numpy as np
import pytest

from lgs_mi.dataset.colmap import (SfMError, SfMOptions, camera_errors, check_rig, read_colmap_model,
                                   robust_similarity, rotation_error_deg, run_sfm, transform_camera, umeyama,
                                   write_colmap_model)
from lgs_mi.render import Camera

ROOT = Path(__file__).resolve().parents[1]


def _rot(axis, ang):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K


def _ring(n=12, r=3.0, res=64):
    cams = {}
    for i in range(n):
        az = 2 * np.pi * i / n
        eye = [r * np.sin(az), -r * np.cos(az), 1.0 + 0.3 * (i % 2)]
        cams[f"v{i:02d}.png"] = Camera.look_at(eye, [0, 0, 1.0], width=res, height=res, fov_y_deg=40, name=f"v{i:02d}")
    return cams


def test_umeyama_and_ransac_recover_a_similarity_with_outliers():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(40, 3))
    R, s, t = _rot([1, 2, 3], 0.8), 2.5, np.array([0.3, -1.0, 2.0])
    dst = s * src @ R.T + t
    s2, R2, t2 = umeyama(src, dst)
    assert abs(s2 - s) < 1e-9 and rotation_error_deg(R2, R) < 1e-6 and np.allclose(t2, t)
    bad = dst.copy()
    bad[:8] += rng.normal(0, 3, (8, 3))
    s3, R3, t3, inl = robust_similarity(src, bad, tol=0.05)
    assert inl[8:].all() and not inl[:8].any()
    assert abs(s3 - s) < 1e-9 and rotation_error_deg(R3, R) < 1e-6


@pytest.mark.parametrize("binary", [True, False])
def test_colmap_model_round_trip(tmp_path, binary):
    cams = _ring()
    write_colmap_model(cams, tmp_path / "m", binary=binary)
    assert (tmp_path / "m" / ("images.bin" if binary else "images.txt")).is_file()
    back = read_colmap_model(tmp_path / "m")
    assert set(back) == set(cams)
    for n, c in cams.items():
        b = back[n]
        assert np.allclose(b.c2w, c.c2w, atol=1e-9) and (b.fx, b.fy, b.cx, b.cy) == pytest.approx((c.fx, c.fy, c.cx, c.cy))
    with pytest.raises(ValueError, match="not a COLMAP model"):
        read_colmap_model(tmp_path)


def test_camera_errors_are_zero_under_a_similarity_and_flag_a_mirrored_view():
    gt = _ring()
    R, s, t = _rot([0.2, 1, 0.1], 1.1), 0.37, np.array([4.0, 1.0, -2.0])
    Ri = R.T
    est = {n: transform_camera(c, 1 / s, Ri, -Ri @ t / s) for n, c in gt.items()}
    e = camera_errors(est, gt)
    assert e["rotation_deg_max"] < 1e-5 and e["centre_rel_max"] < 1e-8 and e["wrong"] == []
    # a back view registered as its front counterpart (the COLMAP failure mode of docs/sources.md §3)
    est["v06.png"] = est["v00.png"]
    e = camera_errors(est, gt)
    assert e["wrong"] == ["v06.png"] and e["per_image"]["v06.png"]["rotation_deg"] > 90


def test_check_rig_flags_a_camera_looking_away():
    cams = _ring()
    assert check_rig(cams) == []
    c = cams["v03.png"]
    cams["v03.png"] = Camera.look_at(c.center, 2 * c.center - np.array([0, 0, 1.0]), width=64, height=64,
                                     fov_y_deg=40)
    probs = check_rig(cams)
    assert probs and "v03.png" in probs[0]


def test_too_few_images_is_a_clear_error(tmp_path):
    from PIL import Image
    (tmp_path / "im").mkdir()
    for i in range(3):
        Image.fromarray(np.zeros((32, 32, 3), np.uint8)).save(tmp_path / "im" / f"{i}.png")
    with pytest.raises(SfMError, match="3 images"):
        run_sfm(tmp_path / "im", tmp_path / "w")
    Image.fromarray(np.zeros((40, 32, 3), np.uint8)).save(tmp_path / "im" / "odd.png")
    with pytest.raises(SfMError, match="different sizes"):
        run_sfm(tmp_path / "im", tmp_path / "w", SfMOptions(min_images=3))


@pytest.fixture(scope="module")
def room_capture(tmp_path_factory):
    """24 views at 256² of the tiny scene in front of the textured room, GT cameras withheld."""
    from lgs_mi.dataset.photos import export_photos
    from lgs_mi.dataset.rig import RigConfig
    from lgs_mi.dataset.writer import write_dataset
    from lgs_mi.scan.layered import build_scan, load_spec
    d = tmp_path_factory.mktemp("cap")
    scan = build_scan(load_spec(ROOT / "scenes" / "tiny.yaml"), texture_size=256)
    write_dataset(scan, d / "ds", RigConfig(resolution=256, elevations_deg=(0.0, 20.0), azimuths=12), progress=False)
    export_photos(d / "ds", d / "photos", "room")
    return d / "photos"


def test_sfm_registers_a_capture_in_front_of_a_room(room_capture, tmp_path):
    from lgs_mi.dataset.photos import gt_cameras
    gt = gt_cameras(room_capture)
    c = next(iter(gt.values()))
    r = run_sfm(room_capture / "images", tmp_path / "sfm", SfMOptions(intrinsics=(c.fx, c.fy, c.cx, c.cy), threads=1))
    assert len(r.registered) == 24 and r.failed == []
    assert check_rig(r.cameras) == []
    e = camera_errors(r.cameras, gt)
    # measured 0.28° / 0.64 % (24 views at 256²; the 0.5° / 1 % targets are for 72 views at 512²)
    assert e["wrong"] == [] and e["rotation_deg_median"] < 0.6 and e["centre_rel_median"] < 0.015, e


def _masks_like(tmp_path, photos):
    import shutil
    img = tmp_path / "img"
    msk = tmp_path / "msk"
    shutil.copytree(photos / "images", img)
    shutil.copytree(photos / "masks", msk)
    return img, msk


def test_preprocess_refuses_bad_masks_before_any_work(room_capture, tmp_path):
    from PIL import Image

    from lgs_mi.dataset.preprocess import preprocess
    img, msk = _masks_like(tmp_path, room_capture)
    with pytest.raises(ValueError, match="--masks is required"):
        preprocess(img, tmp_path / "o", None, camera_distance=3.0)
    first = sorted(msk.iterdir())[0]
    Image.fromarray(np.zeros((10, 10), np.uint8)).save(first)
    with pytest.raises(ValueError, match="masks do not match"):
        preprocess(img, tmp_path / "o", msk, camera_distance=3.0)
    first.unlink()
    with pytest.raises(ValueError, match="no mask"):
        preprocess(img, tmp_path / "o", msk, camera_distance=3.0)
    assert not (tmp_path / "o").exists() and not (tmp_path / "o.partial").exists()


def test_preprocess_colmap_and_body_fit_make_a_dataset_stage1_accepts(room_capture, tmp_path):
    import json

    from lgs_mi.body.fit import FitConfig
    from lgs_mi.dataset.check import check_dataset
    from lgs_mi.dataset.photos import gt_cameras
    from lgs_mi.dataset.preprocess import evaluate_against_gt, preprocess
    from lgs_mi.train.data import load_dataset
    gt = gt_cameras(room_capture)
    c = next(iter(gt.values()))
    tf = json.loads((room_capture / "gt_transforms.json").read_text())
    dist = float(np.median([np.linalg.norm(g.center - np.array(tf["scene_center"])) for g in gt.values()]))
    rep = preprocess(room_capture / "images", tmp_path / "ds", room_capture / "masks", camera_distance=dist,
                     sfm=SfMOptions(intrinsics=(c.fx, c.fy, c.cx, c.cy), threads=1),   # 1 thread: deterministic
                     fit_cfg=FitConfig(stages=(60, 140, 60)),
                     progress=lambda *a: None)
    assert rep["cameras"]["registered"] == 24
    r = check_dataset(tmp_path / "ds")
    assert r["ok"], (r["problems"], r.get("body_check"))
    train, test, body, _ = load_dataset(tmp_path / "ds")
    assert len(train) + len(test) == 24 and body["model"] == "anny"
    ev = evaluate_against_gt(tmp_path / "ds", room_capture)
    # the body frame comes from the rig alone (up, look-at point, first camera at -Y, given distance)
    assert ev["frame_centre_rel_median"] < 0.05 and ev["cameras"]["rotation_deg_median"] < 0.6
    assert ev["body"]["vertex_error_mm"] < 60       # a short fit (260 iterations) on 24 views at 256²
    # a body that disagrees with the cameras (moved 15 cm) fails the capture check
    b = json.loads((tmp_path / "ds" / "body.json").read_text())
    b["pose"]["translation"] = (np.array(b["pose"]["translation"]) + [0.15, 0, 0]).tolist()
    (tmp_path / "ds" / "body.json").write_text(json.dumps(b))
    bad = check_dataset(tmp_path / "ds")
    assert not bad["ok"] and any("body check" in p for p in bad["problems"])



def test_the_binary_export_leaves_no_temporary_model_when_pycolmap_fails(tmp_path, monkeypatch):
    import tempfile

    import pycolmap
    cams = {"a.png": Camera.look_at(np.array([0.0, -2.0, 0.0]), [0, 0, 0.0], width=32, height=32, fov_y_deg=40)}
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()

    def broken(*a, **k):
        raise RuntimeError("pycolmap could not read the model")
    monkeypatch.setattr(pycolmap, "Reconstruction", broken)
    with pytest.raises(RuntimeError, match="could not read"):
        write_colmap_model(cams, tmp_path / "model")
    assert list((tmp_path / "tmp").iterdir()) == []
