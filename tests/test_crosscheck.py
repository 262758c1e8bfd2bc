"""The renderer cross-check (Dr.Jit vs torch reference vs finite differences), one seed per family, and the
contract the reference carries on its own (validation/contract.py): its constants against ``RenderOptions()``,
its cameras against ``Camera`` and Mitsuba's own perspective sensor.

Tolerances are those of ``lgs-mi validate renderer`` (validation/crosscheck.py TOL); the mutation run
(tests/test_mutants.py) shows that they catch planted bugs.
"""
import math

import numpy as np
import pytest

from lgs_mi_validation import contract, crosscheck
from lgs_mi_validation.scenes import FAMILIES, camera_pair


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_family_agrees_with_reference_and_finite_differences(family):
    r = crosscheck.run_scene(FAMILIES[family](0), fd_coords=4, seed=0)
    ok = crosscheck.check_result(r)
    assert all(ok.values()), (ok, crosscheck.margins(r), r["extra"])
    assert r["fd_used"] >= 10


def test_render_options_defaults_are_the_reference_contract():
    from lgs_mi.render import RenderOptions
    o = RenderOptions()
    assert (o.T_min, o.alpha_max, o.alpha_min, o.near) == (contract.T_MIN, contract.ALPHA_MAX, contract.ALPHA_MIN,
                                                           contract.NEAR)
    assert o.lowpass_sigma_px == pytest.approx(contract.LOWPASS_SIGMA_PX, abs=0)
    assert o.support_sigmas == pytest.approx(contract.SUPPORT_SIGMAS, abs=0)
    assert o.support_rule == contract.SUPPORT_RULE
    from lgs_mi.render.surfel_math import OCTAGON_DIAMOND
    assert OCTAGON_DIAMOND == pytest.approx(contract.OCTAGON_DIAMOND, abs=0)
    assert (o.dist_near, o.dist_far) == (contract.DIST_NEAR, contract.DIST_FAR)
    assert o.lowpass and o.proxy_margin == 0


def test_look_at_project_and_nerf_against_hand_computed_values():
    from lgs_mi.render import Camera
    # looking along +y from (0, -3, 0) with z up: right = +x, down = -z; fov_y 90° on 64x48 → fy = 24
    cam = Camera.look_at([0, -3, 0], [0, 0, 0], width=64, height=48, fov_y_deg=90)
    np.testing.assert_allclose(cam.c2w[:3, :3], [[1, 0, 0], [0, 0, 1], [0, -1, 0]], atol=1e-12)
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == pytest.approx((24, 24, 32, 24))
    uv, z = cam.project([[0.5, 0, 0.25], [0, 1, 0]])
    np.testing.assert_allclose(uv, [[32 + 24 * 0.5 / 3, 24 - 24 * 0.25 / 3], [32, 24]], atol=1e-12)
    np.testing.assert_allclose(z, [3, 4], atol=1e-12)
    # the reference builds the same camera with its own code; rolled, fx ≠ fy and off-centre too
    for kw in ({}, {"roll_deg": 30.0, "fx_over_fy": 1.2, "principal_offset": (2.5, -1.5)}):
        c, ref = camera_pair([0.4, -2.5, 0.7], [0, 0.1, 0.2], width=40, height=30, fov_y_deg=45, **kw)
        pts = np.random.default_rng(0).normal(0, 0.3, (20, 3))
        uv, z = c.project(pts)
        h = np.c_[pts, np.ones(20)] @ ref.P.T
        np.testing.assert_allclose(uv, h[:, :2] / h[:, 2:], atol=1e-9)
        np.testing.assert_allclose(z, h[:, 2], atol=1e-12)
    # NeRF frames: OpenGL camera-to-world (y up, z back) and intrinsics, both ways
    f = cam.to_nerf()
    np.testing.assert_allclose(np.asarray(f["transform_matrix"])[:3, :3], [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)
    back = Camera.from_nerf(f)
    np.testing.assert_allclose(back.c2w, cam.c2w, atol=1e-12)
    assert Camera.from_nerf({"transform_matrix": f["transform_matrix"], "w": 64, "h": 48,
                             "camera_angle_x": 2 * math.atan(32 / 24)}).fx == pytest.approx(24)


def test_camera_rays_are_mitsubas_perspective_sensor_rays():
    """Ray directions of a rolled, off-centre, fx ≠ fy camera equal Mitsuba's ``perspective`` sensor's at the same
    film positions (square Mitsuba pixels: the film aspect carries fx/fy; Mitsuba's camera x is left, y up)."""
    import mitsuba as mi

    from lgs_mi import backend
    backend.init()
    from lgs_mi_validation.mitsuba_check import RigCamera, _c2w
    from lgs_mi.render import Camera
    rc = RigCamera("t", (0.3, -3, 0.4), (0, 0, 0.1), 40, 30, 50.0, 40.0, 23.0, 13.5, 25.0)
    cam = Camera(rc.fx, rc.fy, rc.cx, rc.cy, rc.width, rc.height, _c2w(rc))
    ours = cam.ray_directions_numpy()
    aspect = (rc.width / rc.fx) / (rc.height / rc.fy)
    s = mi.load_dict({"type": "perspective", "fov_axis": "x", "fov": math.degrees(2 * math.atan(20 / rc.fx)),
                      "principal_point_offset_x": -(rc.cx - 20) / 40, "principal_point_offset_y": -(rc.cy - 15) / 30,
                      "to_world": mi.ScalarTransform4f((cam.c2w @ np.diag([-1.0, -1, 1, 1])).tolist()),
                      "film": {"type": "hdrfilm", "width": round(aspect * 600), "height": 600}})
    j = np.arange(40 * 30)
    pos = mi.Point2f(mi.Float(((j % 40) + 0.5) / 40), mi.Float(((j // 40) + 0.5) / 30))
    ray, _ = s.sample_ray(0.0, 0.0, pos, mi.Point2f(0.5, 0.5))
    theirs = np.stack([np.asarray(c.numpy()) for c in (ray.d.x, ray.d.y, ray.d.z)], 1)
    assert np.abs(ours - theirs).max() < 2e-3   # Mitsuba's film aspect is rounded to whole pixels
    # Mitsuba starts its rays on the near clip plane: the origin lies on the ray through the eye
    o = np.stack([np.asarray(c.numpy()) for c in (ray.o.x, ray.o.y, ray.o.z)], 1) - np.asarray(rc.eye)
    assert np.abs(np.cross(o, theirs)).max() < 1e-5


def test_forward_tolerance_catches_a_small_colour_error():
    """The check can fail: a 0.1 % colour error is far above the forward tolerance."""
    import torch

    from lgs_mi_validation.reference import render_reference
    sc = FAMILIES["random_cloud"](0)
    p = crosscheck._concat_parts(sc.parts)
    P = {g: torch.tensor(p[g]) for g in ("means", "quats", "log_scales", "opacity_logits", "sh")}
    a = render_reference(P, p["layers"], sc.ref_camera)
    P2 = dict(P)
    P2["sh"] = P["sh"] * 1.001
    b = render_reference(P2, p["layers"], sc.ref_camera)
    assert (a["rgb"] - b["rgb"]).abs().max() / a["rgb"].abs().max() > 3 * crosscheck.TOL["forward"]["rgb"]


def test_reference_refuses_a_renderer_camera():
    import torch

    from lgs_mi_validation.reference import render_reference
    sc = FAMILIES["random_cloud"](0)
    p = crosscheck._concat_parts(sc.parts)
    P = {g: torch.tensor(p[g]) for g in ("means", "quats", "log_scales", "opacity_logits", "sh")}
    with pytest.raises(TypeError, match="RefCamera"):
        render_reference(P, p["layers"], sc.camera)


def test_mitsuba_cross_check_passes_on_the_built_in_mesh(tmp_path):
    from lgs_mi_validation.mitsuba_check import run_mitsuba_check
    r = run_mitsuba_check(out=tmp_path)
    assert r["pass"], r["cameras"]
    assert set(r["cameras"]) == {"plain", "roll_offset", "fx_ne_fy"}
    assert (tmp_path / "validate_mitsuba.png").is_file()
