import numpy as np
import pytest

from lgs_mi.render.camera import Camera


def _cam():
    return Camera.look_at([1.0, -2.0, 1.5], [0, 0, 1], width=40, height=30, fov_y_deg=50)


def test_look_at_axes():
    c = _cam()
    fwd = np.array([0, 0, 1.0]) - c.center
    np.testing.assert_allclose(c.forward, fwd / np.linalg.norm(fwd), atol=1e-12)
    # world up (+Z) appears upwards in the image, i.e. along −y of OpenCV
    assert c.c2w[:3, 1] @ np.array([0, 0, 1.0]) < 0
    uv, z = c.project([[0, 0, 1.0]])
    np.testing.assert_allclose(uv[0], [20, 15], atol=1e-9)
    assert z[0] > 0


def test_rays_pass_through_pixel_centres():
    c = _cam()
    o, d, pix = c.rays()
    d = np.stack([np.asarray(x) for x in (d.x, d.y, d.z)], 1)
    np.testing.assert_allclose(d, c.ray_directions_numpy(), atol=1e-6)
    idx = 7 * 40 + 13  # row 7, column 13
    uv, _ = c.project(c.center + 3.0 * d[idx])
    np.testing.assert_allclose(uv[0], [13.5, 7.5], atol=1e-4)
    assert float(np.asarray(pix.x)[idx]) == 13.5 and float(np.asarray(pix.y)[idx]) == 7.5


def test_nerf_roundtrip_and_opengl_convention():
    c = _cam()
    f = c.to_nerf()
    m = np.array(f["transform_matrix"])
    # OpenGL camera looks along −z
    np.testing.assert_allclose(-m[:3, 2], c.forward, atol=1e-12)
    c2 = Camera.from_nerf(f)
    np.testing.assert_allclose(c2.c2w, c.c2w, atol=1e-12)
    assert (c2.fx, c2.fy, c2.cx, c2.cy, c2.width, c2.height) == (c.fx, c.fy, c.cx, c.cy, 40, 30)
    c3 = Camera.from_nerf({"transform_matrix": f["transform_matrix"]}, {"camera_angle_x": 1.0, "w": 40, "h": 30})
    assert abs(c3.fx - 20 / np.tan(0.5)) < 1e-9 and c3.cx == 20


@pytest.mark.parametrize("kw,msg", [
    (dict(fx=0), "fx"), (dict(fy=-1), "fx/fy"), (dict(cx=np.nan), "cx"), (dict(width=0), "width"),
    (dict(height=2.5), "height"), (dict(c2w=np.eye(3)), "c2w"), (dict(c2w=np.diag([1, 1, -1, 1.0])), "rotation"),
])
def test_bad_intrinsics_and_poses(kw, msg):
    args = dict(fx=10, fy=10, cx=5, cy=5, width=10, height=10, c2w=np.eye(4))
    args.update(kw)
    with pytest.raises(ValueError, match=msg):
        Camera(**args)
    with pytest.raises(ValueError):
        Camera.look_at([0, 0, 0], [0, 0, 0], width=4, height=4, fov_y_deg=40)
