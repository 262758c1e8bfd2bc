"""Canonical space: skinning grid, posing of points and surfels, against a float64 numpy reference and FD."""
import numpy as np
import pytest

import drjit as dr
import mitsuba as mi

from lgs_mi.body import body_model
from lgs_mi.body.canonical import Poser, canonical_setup
from lgs_mi.surfels import SurfelCloud


@pytest.fixture(scope="module")
def setup():
    bm = body_model()
    return canonical_setup(bm, bm.instance("male", "walking").phenotype, "walking", resolution=64)


def _np_pose(grid, T_can, T_obs, x):
    W = grid.lookup_numpy(x, len(T_can))
    Ac = np.einsum("nb,bij->nij", W, T_can)
    Ao = np.einsum("nb,bij->nij", W, T_obs)
    M = Ao @ np.linalg.inv(Ac)
    return np.einsum("nij,nj->ni", M, np.concatenate([x, np.ones((len(x), 1))], 1))[:, :3], M[:, :3, :3]


def test_canonical_vertices_land_on_the_posed_mesh(setup):
    can, obs, grid, poser = setup
    x = mi.Point3f(*[mi.Float(can.vertices[:, i].astype(np.float32)) for i in range(3)])
    y, _ = poser.pose_points(x)
    y = np.stack([np.asarray(c) for c in (y.x, y.y, y.z)], 1)
    err = np.linalg.norm(y - obs.vertices, axis=1)
    # trilinear interpolation of 3.5 cm voxels: sub-millimetre on average, a few mm where weights turn fast
    assert err.mean() < 5e-4 and np.percentile(err, 99) < 3e-3 and err.max() < 2e-2, (err.mean(), err.max())


def test_posing_matches_numpy_reference_and_keeps_rotations(setup):
    can, obs, grid, poser = setup
    rng = np.random.default_rng(0)
    idx = rng.choice(len(can.vertices), 200, replace=False)
    p = can.vertices[idx] + rng.normal(0, 0.01, (200, 3))
    cloud = SurfelCloud.from_numpy(p, rng.normal(size=(200, 4)), np.full((200, 2), -5.0), np.zeros(200),
                                   rgb=np.full((200, 3), 0.5))
    posed = poser.pose_cloud(cloud)
    ref, M = _np_pose(grid, can.bone_transforms, obs.bone_transforms, p)
    np.testing.assert_allclose(posed.to_numpy()["means"], ref, atol=2e-5)
    from lgs_mi_validation.reference import quat_to_rotmat
    import torch
    R0 = quat_to_rotmat(torch.tensor(cloud.to_numpy()["quats"])).numpy()
    R1 = quat_to_rotmat(torch.tensor(posed.to_numpy()["quats"])).numpy()
    np.testing.assert_allclose(np.einsum("nij,nik->njk", R1, R1), np.broadcast_to(np.eye(3), (200, 3, 3)), atol=1e-5)
    assert np.allclose(np.linalg.det(R1), 1, atol=1e-5)
    # t_u follows the deformation's linear part; t_v stays in the deformed tangent plane
    a = np.einsum("nij,nj->ni", M, R0[:, :, 0])
    np.testing.assert_allclose(R1[:, :, 0], a / np.linalg.norm(a, axis=1, keepdims=True), atol=1e-4)
    b = np.einsum("nij,nj->ni", M, R0[:, :, 1])
    assert np.abs(np.einsum("ni,ni->n", np.cross(R1[:, :, 0], R1[:, :, 1]), b)).max() < 1e-4


def test_identity_pose_leaves_surfels_unchanged(setup):
    can, _, grid, _ = setup
    poser = Poser(grid, can.bone_transforms, can.bone_transforms)
    rng = np.random.default_rng(1)
    p = can.vertices[rng.choice(len(can.vertices), 50)]
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    cloud = SurfelCloud.from_numpy(p, q, np.full((50, 2), -5.0), np.zeros(50), rgb=np.full((50, 3), 0.5))
    out = poser.pose_cloud(cloud).to_numpy()
    np.testing.assert_allclose(out["means"], p, atol=2e-5)
    same = np.abs(np.abs((out["quats"] * q).sum(1)) - 1)
    assert same.max() < 1e-4  # same rotation (q or -q)


def test_pose_gradient_matches_finite_differences(setup):
    can, obs, grid, poser = setup
    rng = np.random.default_rng(2)
    p = can.vertices[rng.choice(len(can.vertices), 40)] + rng.normal(0, 0.005, (40, 3))
    wts = rng.normal(size=(40, 3))
    x = mi.TensorXf(p.astype(np.float32))
    dr.enable_grad(x)
    y, _ = poser.pose_points(dr.unravel(mi.Point3f, x.array))
    loss = dr.sum(y.x * mi.Float(wts[:, 0].astype(np.float32)) + y.y * mi.Float(wts[:, 1].astype(np.float32))
                  + y.z * mi.Float(wts[:, 2].astype(np.float32)))
    dr.backward(loss)
    g = np.asarray(dr.grad(x).numpy(), np.float64)
    f = lambda pp: (_np_pose(grid, can.bone_transforms, obs.bone_transforms, pp)[0] * wts).sum()
    h = 1e-5
    fd = np.zeros_like(p)
    for i in range(40):
        for j in range(3):
            e = np.zeros_like(p)
            e[i, j] = h
            fd[i, j] = (f(p + e) - f(p - e)) / (2 * h)
    assert np.linalg.norm(g - fd) / np.linalg.norm(fd) < 2e-3
