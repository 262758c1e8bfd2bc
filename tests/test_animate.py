"""Surfels bound to a mesh (identity, rigid motion, stretch, gradients against finite differences), garment
de-penetration, the body-space garment transfer, the walking cycle and pose arguments."""
import drjit as dr
import mitsuba as mi
import numpy as np
import pytest


def _sphere(subdivisions=3, radius=0.3):
    import trimesh
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def _cloud_on(v, f, n=400, seed=0, tilt=0.2):
    """Surfels near the mesh: area samples lifted by up to ±4 mm, tilted (``tilt`` ~ radians) off the surface."""
    import trimesh

    from lgs_mi.geometry import quats_from_normals
    from lgs_mi.surfels import SurfelCloud
    rng = np.random.default_rng(seed)
    m = trimesh.Trimesh(v, f, process=False)
    p, fid = trimesh.sample.sample_surface(m, n, seed=seed)
    nrm = m.face_normals[fid] + rng.normal(0, tilt, (n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    p = p + rng.uniform(-0.004, 0.004, (n, 1)) * m.face_normals[fid]
    return SurfelCloud.from_scales(p, quats_from_normals(nrm, rng), rng.uniform(0.01, 0.03, (n, 2)),
                                   rng.uniform(0.5, 0.95, n), rng.uniform(0.1, 0.9, (n, 3)))


def _frames(cloud):
    from lgs_mi.geometry import quat_matrix
    return quat_matrix(np.asarray(cloud.quats.numpy(), np.float64))


def _render(cloud):
    from lgs_mi.render import Camera, RenderOptions, render
    cam = Camera.look_at([0.2, -1.4, 0.3], [0, 0, 0], width=48, height=48, fov_y_deg=40)
    with dr.suspend_grad():
        return render(cloud, cam, RenderOptions(K=32, background=(1, 1, 1))).numpy("rgb")


def test_identity_deformation_gives_the_same_surfels_and_image():
    from lgs_mi.mesh.binding import Binding
    v, f = _sphere()
    c = _cloud_on(v, f)
    b = Binding.bind(c, v, f)
    d = b.deform(v)
    assert np.abs(d.means.numpy() - c.means.numpy()).max() < 1e-6
    assert np.abs(_frames(d) - _frames(c)).max() < 1e-5
    assert np.abs(d.log_scales.numpy() - c.log_scales.numpy()).max() < 1e-5
    assert np.abs(_render(d) - _render(c)).max() <= 1e-5
    assert np.abs(b.offsets()).max() < 0.006


def test_a_rigid_motion_of_the_mesh_is_the_same_motion_of_the_cloud():
    from lgs_mi.body.poses import rotvec_matrix
    from lgs_mi.mesh.binding import Binding
    v, f = _sphere()
    c = _cloud_on(v, f, seed=1)
    R, t = rotvec_matrix([30, -50, 70]), np.array([0.1, -0.2, 0.05])
    d = Binding.bind(c, v, f).deform(v @ R.T + t)
    assert np.abs(d.means.numpy() - (c.means.numpy() @ R.T + t)).max() < 1e-5
    assert np.abs(_frames(d) - R @ _frames(c)).max() < 1e-4
    assert np.abs(d.log_scales.numpy() - c.log_scales.numpy()).max() < 1e-4


def test_surfels_stretch_with_their_triangles_and_keep_their_offset():
    from lgs_mi.mesh.binding import Binding
    v, f = _sphere()
    c = _cloud_on(v, f, seed=2, tilt=0.0)
    b = Binding.bind(c, v, f)
    d = b.deform(2.0 * v)
    # uniform scaling by 2: the scales of surfels tangent to their triangles double, the surfel stays at its (unscaled) offset from the scaled triangle
    # (up to the few degrees between a surfel's own face and the neighbour it binds to near an edge)
    assert np.abs(d.log_scales.numpy() - c.log_scales.numpy() - np.log(2)).max() < 5e-3
    r0, r1 = np.linalg.norm(c.means.numpy(), axis=1), np.linalg.norm(d.means.numpy(), axis=1)
    assert np.abs((r1 - 0.6) - (r0 - 0.3)).max() < 0.005 and np.abs(r1 - 2 * r0).max() > 0.001


def test_binding_gradients_match_finite_differences():
    from lgs_mi.mesh.binding import Binding
    from lgs_mi.render.surfel_math import quat_to_frame
    rng = np.random.default_rng(3)
    v, f = _sphere(subdivisions=1)
    c = _cloud_on(v, f, n=60, seed=3)
    b = Binding.bind(c, v, f)
    vd = v + rng.normal(0, 0.02, v.shape)          # a non-rigid deformation, away from any special case
    w = [rng.normal(size=(len(c), k)) for k in (3, 9, 2)]

    def loss(x: mi.Float):
        d = b.deform(x)
        tu, tv, n = quat_to_frame(dr.unravel(mi.Vector4f, d.quats.array))
        frame = dr.ravel(mi.Matrix3f(tu.x, tv.x, n.x, tu.y, tv.y, n.y, tu.z, tv.z, n.z))
        return (dr.sum(d.means.array * mi.Float(w[0].ravel())) + dr.sum(frame * mi.Float(w[1].ravel()))
                + dr.sum(d.log_scales.array * mi.Float(w[2].ravel())))

    x = mi.Float(vd.ravel().astype(np.float32))
    dr.enable_grad(x)
    L = loss(x)
    dr.backward(L)
    g = np.asarray(dr.grad(x), np.float64)
    eps = 1e-3
    idx = rng.choice(len(g), 24, replace=False)
    fd = []
    for i in idx:
        e = np.zeros(len(g), np.float32)
        e[i] = eps
        fd.append((float(loss(mi.Float(vd.ravel().astype(np.float32) + e))[0])
                   - float(loss(mi.Float(vd.ravel().astype(np.float32) - e))[0])) / (2 * eps))
    fd = np.array(fd)
    assert np.abs(g[idx] - fd).max() <= 0.02 * np.abs(fd).max() + 1e-3, (g[idx], fd)


def test_depenetration_pushes_a_dented_garment_out_and_keeps_the_rest():
    from lgs_mi.mesh.deform import DepenetrationConfig, body_depth, depenetrate, inside_mesh
    bv, bf = _sphere(radius=0.3)
    gv, gf = _sphere(subdivisions=4, radius=0.32)
    assert inside_mesh(np.array([[0, 0, 0.1], [0.05, 0, 0], [0, 0, 0.5]]), bv, bf).tolist() == [True, True, False]
    dent = gv[:, 0] > 0.22
    gv = gv.copy()
    gv[dent] *= 0.85                                # 6 cm of garment pushed 5 cm into the body
    cfg = DepenetrationConfig(gap=0.003)
    x, counts = depenetrate(gv, gf, bv, bf, cfg)
    assert counts["inside_before"] > 50 and counts["inside_after"] == 0
    depth, _ = body_depth(x, bv, bf)
    assert depth.min() > 0
    far = gv[:, 0] < 0.0
    assert np.linalg.norm(x[far] - gv[far], axis=1).max() < 0.005   # the far side stays where it was
    assert counts["body_self_overlap_vertices"] == 0
    # a body made of two interpenetrating spheres overlaps itself: the count says so
    two = (np.concatenate([bv, bv + [0.3, 0, 0]]), np.concatenate([bf, bf + len(bv)]))
    _, c2 = depenetrate(gv, gf, *two, cfg)
    assert c2["body_self_overlap_vertices"] > 50


def test_points_in_a_fold_of_the_body_escape_by_the_shortest_confirmed_exit():
    """Where the body overlaps itself (two interpenetrating spheres, as an LBS fold), a point in the lens is inside
    both: the ray along its normal leaves one sphere into the other. ``escape`` takes the shortest of 28 exits that
    the inside test confirms; the normal's own exit does not get the points out."""
    from lgs_mi.mesh.deform import BodyMesh, escape
    bv, bf = _sphere(radius=0.3)
    body = BodyMesh(np.concatenate([bv, bv + [0.4, 0, 0]]), np.concatenate([bf, bf + len(bv)]))
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(0.12, 0.28, 40), rng.uniform(-0.05, 0.05, 40), rng.uniform(0.15, 0.2, 40)]
    assert body.inside(pts).all()
    normals = np.tile([1.0, 0, 0], (40, 1))         # into the other sphere, as a garment normal in a crease
    along = pts + (body.exit_distance(pts, normals) + 0.003)[:, None] * normals
    assert body.inside(along).mean() > 0.5
    out, escaped = escape(body, pts, normals, np.full(40, 0.003), max_push=0.2)
    assert escaped.all() and not body.inside(out).any()
    moved = np.linalg.norm(out - pts, axis=1)
    # near the shortest way out of the union (no shorter than out of the ball that holds the point deepest),
    # not through a whole sphere
    fine, _ = _sphere(subdivisions=5, radius=0.3)
    surface = np.concatenate([fine[np.linalg.norm(fine - [0.4, 0, 0], axis=1) >= 0.3],
                              (fine + [0.4, 0, 0])[np.linalg.norm(fine + [0.4, 0, 0], axis=1) >= 0.3]])
    way_out = np.linalg.norm(pts[:, None] - surface[None], axis=2).min(1)     # to the union's surface
    assert (moved <= 1.3 * way_out + 0.004).all(), (moved / way_out).max()
    # from inside sphere A across sphere B: three crossings, counted with hits=3 (not taken for "more than")
    ray = np.array([[-0.1, 0.0, 0.0]]), np.array([[1.0, 0.0, 0.0]])
    np.testing.assert_allclose(body.union_exit(*ray, hits=3), [0.8], atol=2e-3)
    assert body.union_exit(*ray, hits=2)[0] == 0.0
    none, esc = escape(body, pts, normals, np.full(40, 0.003), max_push=0.001)
    assert not esc.any() and np.array_equal(none, pts)       # nothing within reach: left where it was


def test_garment_transfer_follows_the_body_displacement():
    from lgs_mi.pipeline.animate import transfer_points
    rng = np.random.default_rng(4)
    body = rng.normal(size=(500, 3))
    pts = rng.normal(size=(50, 3))
    assert np.allclose(transfer_points(pts, body, body), pts)
    assert np.allclose(transfer_points(pts, body, body + [0.1, 0, -0.2]), pts + [0.1, 0, -0.2])


def test_walk_cycle_and_pose_arguments(tmp_path):
    from lgs_mi.body.poses import POSES, walk_cycle
    from lgs_mi.pipeline.repose import parse_pose
    cyc = walk_cycle(8)
    assert len(cyc) == 8 and all(abs(a) < 1e-9 for r in cyc[0].values() for a in r)
    assert np.allclose(cyc[2]["upperleg01.L"], POSES["walking"]["upperleg01.L"])
    assert np.allclose(cyc[6]["upperleg01.L"], -np.array(POSES["walking"]["upperleg01.L"]))
    assert cyc[6]["lowerleg01.R"][0] > 0                        # a knee never bends backwards
    assert parse_pose("arms_raised") == ("arms_raised", "arms_raised")
    p = tmp_path / "wave.yaml"
    p.write_text("upperarm01.R: [0, 100, 0]\n")
    assert parse_pose(str(p)) == ("wave", {"upperarm01.R": [0, 100, 0]})
    with pytest.raises(ValueError, match="unknown pose"):
        parse_pose("dancing")
    with pytest.raises(ValueError, match="not found"):
        parse_pose(str(tmp_path / "none.json"))
    q = tmp_path / "wave_seq.json"
    q.write_text('[{"upperarm01.R": [0, 60, 0]}, {"upperarm01.R": [0, 100, 0]}]')
    assert parse_pose(str(q)) == ("wave_seq", [{"upperarm01.R": [0, 60, 0]}, {"upperarm01.R": [0, 100, 0]}])
    q.write_text('[{"upperarm01.R": [0, 60, 0]}, {"upperarm01.Q": [0, 100, 0]}]')
    with pytest.raises(ValueError, match=r"wave_seq\.json \(frame 1\).*unknown bones"):
        parse_pose(str(q))
    p.write_text("upperarm01.X: [0, 1, 0]\n")
    with pytest.raises(ValueError, match=r"wave\.yaml.*unknown bones"):
        parse_pose(str(p))


def test_binding_skips_zero_area_triangles():
    from lgs_mi.mesh.binding import Binding
    v, f = _sphere(subdivisions=2)
    c = _cloud_on(v, f, n=100, seed=5)
    v2 = np.concatenate([v, v[:1]])                       # a sliver: two corners on one vertex
    f2 = np.concatenate([f, [[0, len(v), 1]], [[0, 0, 0]]])
    b = Binding.bind(c, v2, f2)
    assert b.face.max() < len(f)
    assert np.abs(b.deform(v2).means.numpy() - c.means.numpy()).max() < 1e-6


def test_exit_distance_is_the_back_face_exit_and_zero_without_one():
    """Inside a ball the exit is the distance to the sphere along the ray; a ray that crosses an open sheet from
    its front and then leaves every surface has no exit (0), not the distance to the sheet."""
    from lgs_mi.mesh.deform import BodyMesh
    bv, bf = _sphere(subdivisions=5, radius=0.3)
    sheet_v = np.array([[-1.0, -1.0, 1.0], [1.0, -1.0, 1.0], [0.0, 1.0, 1.0]])   # z = 1, normal -z (faces the ray)
    body = BodyMesh(np.concatenate([bv, sheet_v]), np.concatenate([bf, [[len(bv), len(bv) + 2, len(bv) + 1]]]))
    assert body.face_normals[-1][2] < -0.99
    pts = np.array([[0.0, 0.0, 0.1], [0.05, 0.0, 0.0], [0.0, 0.0, 0.5]])
    dirs = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    t = body.exit_distance(pts, dirs)
    assert abs(t[0] - 0.2) < 2e-3 and abs(t[1] - 0.25) < 2e-3
    assert t[2] == 0.0          # from z = 0.5 the ray meets only the sheet's front (at 0.5) and then nothing
