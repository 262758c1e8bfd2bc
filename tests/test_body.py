"""Body model wrapper (Anny). The first test to run builds Anny's cache (~1-2 min on 2 cores, once)."""
import numpy as np
import pytest

from lgs_mi.body import body_model, phenotype_preset, pose_parameters
from lgs_mi.body.model import COCO17, PART_NAMES
from lgs_mi.body.phenotype import check_phenotype, random_adult


def test_presets_and_bad_phenotypes():
    p = phenotype_preset("female-heavy-tall")
    assert p["gender"] == 1.0 and p["weight"] > 0.8 and p["height"] > 0.45 and p["age"] == 0.8
    assert phenotype_preset("male")["gender"] == 0.0
    for bad in ("alien", "male-female", "male-slim-heavy", ""):
        with pytest.raises(ValueError, match="phenotype preset"):
            phenotype_preset(bad)
    with pytest.raises(ValueError, match="weight"):
        check_phenotype({"weight": 1.5})
    with pytest.raises(ValueError, match="unknown keys"):
        check_phenotype({"bmi": 0.5})
    r = random_adult(np.random.default_rng(0))
    assert set(r) == {"gender", "age", "muscle", "weight", "height", "proportions"} and r["age"] >= 0.77


def test_bad_poses():
    bm = body_model()
    with pytest.raises(ValueError, match="unknown pose"):
        pose_parameters("moonwalk", bm.bone_labels)
    with pytest.raises(ValueError, match="unknown bones"):
        pose_parameters({"tail": [0, 0, 10]}, bm.bone_labels)
    with pytest.raises(ValueError, match="rotation vector"):
        pose_parameters({"spine03": [0, 10]}, bm.bone_labels)


def test_instance_mesh_weights_transforms_parts_keypoints():
    bm = body_model()
    b = bm.instance("male", "walking")
    assert b.vertices.shape == (13348, 3) and b.faces.shape == (26692, 3)
    np.testing.assert_allclose(b.weights.sum(1), 1.0, atol=1e-5)
    # the per-bone transforms reproduce the posed mesh from the rest mesh (LBS), to float32 precision
    assert np.abs(b.skin(b.rest_vertices, b.weights) - b.vertices).max() < 1e-5
    counts = np.bincount(b.vertex_part, minlength=len(PART_NAMES))
    assert (counts > 20).all(), dict(zip(PART_NAMES, counts))
    # Z up, facing -Y, body's left at +X: the left wrist is on the +X side, the head on top, nose in front
    k = dict(zip(b.keypoint_labels, b.keypoints))
    assert k["left_wrist"][0] > 0.2 > -0.2 > k["right_wrist"][0]
    assert k["nose"][2] > k["left_hip"][2] > k["left_ankle"][2]
    assert k["nose"][1] < b.vertices[:, 1].mean()
    height = np.ptp(b.vertices[:, 2])
    assert 1.6 < height < 1.9
    assert b.coco17().shape == (17, 3) and len(COCO17) == 17


def test_canonical_pose_separates_the_limbs():
    bm = body_model()
    ref = bm.instance("female", "reference")
    can = bm.instance("female", "canonical")
    kr, kc = dict(zip(ref.keypoint_labels, ref.keypoints)), dict(zip(can.keypoint_labels, can.keypoints))
    gap = lambda k: abs(k["left_ankle"][0] - k["right_ankle"][0])
    assert gap(kc) > gap(kr) + 0.1  # legs apart
    assert kc["left_wrist"][2] > kr["left_wrist"][2]  # arms raised a little from the 48 degree A-pose


def test_openpose_skeleton_image():
    from lgs_mi.body.keypoints import COLOURS, openpose18, skeleton_image
    from lgs_mi.render import Camera
    b = body_model().instance("male", "t_pose")
    j = openpose18(b.keypoint_labels, b.keypoints)
    assert j.shape == (18, 3)
    np.testing.assert_allclose(j[1], 0.5 * (j[2] + j[5]))
    c = b.vertices.mean(0)
    cam = Camera.look_at(c + [0, -3, 0], c, width=128, height=128, fov_y_deg=45)
    img = skeleton_image(j, cam)
    assert img.shape == (128, 128, 3) and (img.sum(-1) > 0).mean() > 0.01
    # seen from the front, the subject's right wrist (OpenPose joint 4) is on the image left
    uv, _ = cam.project(j[[4, 7]])
    assert uv[0, 0] < 64 < uv[1, 0]
    x, y = np.round(uv[0]).astype(int)
    assert np.abs(img[y, x].astype(int) - COLOURS[4]).max() < 60


def test_a_body_has_the_same_bits_at_any_torch_thread_count():
    """Anny's float32 forward pass summed differently at 1 and 2 torch threads on an AVX-512 machine (other machines
    give the same bits with or without the pin, so there this test cannot tell): a scan, its dataset and a batch
    worker's run (one thread) then differed from the same command run directly."""
    import torch
    bm = body_model()
    n = torch.get_num_threads()
    got = []
    try:
        for k in (1, 2, 4):
            torch.set_num_threads(k)
            b = bm.instance("female", "a_pose")
            assert torch.get_num_threads() == k      # the pin gives the caller's thread count back
            got.append((b.vertices, b.bone_transforms))
    finally:
        torch.set_num_threads(n)
    for v, T in got[1:]:
        np.testing.assert_array_equal(v, got[0][0])
        np.testing.assert_array_equal(T, got[0][1])
