import numpy as np
import pytest

from lgs_mi.surfels import SurfelCloud


def _arrays(n=5, deg=1, seed=0):
    rng = np.random.default_rng(seed)
    return dict(means=rng.normal(size=(n, 3)), quats=rng.normal(size=(n, 4)), log_scales=rng.normal(-3, 0.3, (n, 2)),
                opacity_logits=rng.normal(size=n), sh=rng.normal(size=(n, (deg + 1) ** 2, 3)),
                layers=rng.integers(0, 3, n))


@pytest.mark.parametrize("field,value,msg", [
    ("means", np.zeros((5, 2)), "means"),
    ("quats", np.zeros((5, 3)), "quats"),
    ("log_scales", np.zeros((4, 2)), "log_scales"),
    ("opacity_logits", np.zeros((5, 1)), "opacity_logits"),
    ("sh", np.zeros((5, 3, 3)), "sh"),
    ("layers", np.zeros(4), "layers"),
])
def test_wrong_shapes_name_the_field(field, value, msg):
    a = _arrays()
    a[field] = value
    with pytest.raises(ValueError, match=f"SurfelCloud.{msg}"):
        SurfelCloud.from_numpy(**a)


def test_nonfinite_zero_quaternion_empty_and_bad_scales():
    a = _arrays()
    a["means"][2, 1] = np.nan
    with pytest.raises(ValueError, match="means.*non-finite.*surfel 2"):
        SurfelCloud.from_numpy(**a)
    a = _arrays()
    a["sh"][1, 0, 0] = np.inf
    with pytest.raises(ValueError, match="sh.*non-finite"):
        SurfelCloud.from_numpy(**a)
    a = _arrays()
    a["quats"][3] = 0
    with pytest.raises(ValueError, match="quats.*zero quaternion.*surfel 3"):
        SurfelCloud.from_numpy(**a)
    with pytest.raises(ValueError, match="empty"):
        SurfelCloud.from_numpy(np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((0, 2)), np.zeros(0), rgb=np.zeros((0, 3)))
    with pytest.raises(ValueError, match="scales"):
        SurfelCloud.from_scales(np.zeros((2, 3)), [[1, 0, 0, 0]] * 2, [[0.1, 0.0], [0.1, 0.1]], [0.5, 0.5],
                                np.zeros((2, 3)))
    with pytest.raises(ValueError, match="opacities"):
        SurfelCloud.from_scales(np.zeros((2, 3)), [[1, 0, 0, 0]] * 2, [[0.1, 0.1]] * 2, [0.5, 1.0], np.zeros((2, 3)))


def test_rgb_to_sh_and_activations():
    c = SurfelCloud.from_scales(np.zeros((2, 3)), [[1, 0, 0, 0]] * 2, [[0.1, 0.2]] * 2, [0.25, 0.75],
                                [[0.2, 0.4, 0.6], [1, 0, 0.5]])
    np.testing.assert_allclose(c.scales_numpy(), [[0.1, 0.2]] * 2, rtol=1e-6)
    np.testing.assert_allclose(c.opacities_numpy(), [0.25, 0.75], rtol=1e-6)
    sh = c.to_numpy()["sh"]
    np.testing.assert_allclose(sh[:, 0] * 0.28209479177387814 + 0.5, [[0.2, 0.4, 0.6], [1, 0, 0.5]], atol=1e-6)


def test_concat_and_subset_are_differentiable():
    import drjit as dr
    a = SurfelCloud.from_numpy(**_arrays(4, seed=1))
    b = SurfelCloud.from_numpy(**_arrays(3, seed=2))
    dr.enable_grad(a.means)
    dr.enable_grad(b.means)
    c = SurfelCloud.concat([a, b])
    assert len(c) == 7
    np.testing.assert_allclose(c.to_numpy()["means"][4:], b.to_numpy()["means"], rtol=1e-6)
    s = c.subset([1, 5])
    dr.backward(dr.sum(s.means.array))
    ga, gb = np.asarray(dr.grad(a.means).numpy()), np.asarray(dr.grad(b.means).numpy())
    assert ga[1].tolist() == [1, 1, 1] and ga.sum() == 3
    assert gb[1].tolist() == [1, 1, 1] and gb.sum() == 3
    m = np.zeros(7, bool)
    m[[0, 6]] = True
    np.testing.assert_array_equal(c.subset(m).to_numpy()["layers"], c.to_numpy()["layers"][[0, 6]])
    with pytest.raises(ValueError):
        c.subset([])
    with pytest.raises(ValueError):
        SurfelCloud.concat([a, SurfelCloud.from_numpy(**_arrays(2, deg=0))])


def test_ply_roundtrip(tmp_path):
    a = _arrays(6, deg=2)
    c = SurfelCloud.from_numpy(**a)
    p = tmp_path / "s.ply"
    c.save_ply(p)
    header = p.read_bytes().split(b"end_header")[0].decode()
    for name in ["x", "nx", "f_dc_0", "f_rest_23", "opacity", "scale_1", "rot_3", "layer"]:
        assert f" {name}\n" in header
    d = SurfelCloud.load_ply(p).to_numpy()
    ref = c.to_numpy()
    for k in ref:
        np.testing.assert_allclose(d[k], ref[k], rtol=1e-6, atol=1e-7)


def test_ply_reads_3dgs_layout_and_rejects_bad_files(tmp_path):
    n = 3
    names = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
             "rot_0", "rot_1", "rot_2", "rot_3"]
    arr = np.zeros(n, dtype=[(k, "<f4") for k in names])
    arr["rot_0"] = 1
    arr["scale_2"] = -9
    head = "ply\nformat binary_little_endian 1.0\nelement vertex 3\n" + \
        "".join(f"property float {k}\n" for k in names) + "end_header\n"
    p = tmp_path / "g.ply"
    p.write_bytes(head.encode() + arr.tobytes())
    c = SurfelCloud.load_ply(p)
    assert len(c) == 3 and c.sh_degree == 0 and c.to_numpy()["layers"].tolist() == [0, 0, 0]
    p.write_bytes(head.encode() + arr.tobytes()[:-4])
    with pytest.raises(ValueError, match="g.ply: not a readable PLY file .*end-of-file"):
        SurfelCloud.load_ply(p)
    p.write_bytes(b"not a ply")
    with pytest.raises(ValueError, match="g.ply: not a readable PLY file"):
        SurfelCloud.load_ply(p)
    with pytest.raises(ValueError, match="no such"):
        SurfelCloud.load_ply(tmp_path / "missing.ply")
