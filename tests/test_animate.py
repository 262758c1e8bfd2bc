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


def _flipped_halves(cloud):
    """The cloud with every second surfel turned over (its normal reversed: a surfel has no front side)."""
    from lgs_mi.geometry import rotmat_to_quat
    from lgs_mi.surfels import SurfelCloud
    d = cloud.to_numpy()
    R = _frames(cloud)
    R[::2] = R[::2] * np.array([1.0, -1.0, -1.0])         # 180° about the surfel's first axis
    return SurfelCloud.from_numpy(d["means"], rotmat_to_quat(R), d["log_scales"], d["opacity_logits"], d["sh"],
                                  d["layers"])


def _lambert(normals, unshadowed=(0, 1)):
    """(N,) a lit dataset's irradiance at unit ``normals``: ambient plus the lights numbered in ``unshadowed``."""
    from lgs_mi.dataset.mitsuba_gt import AMBIENT, LIGHTS
    return AMBIENT + sum(LIGHTS[j][1] * np.maximum(0.0, normals @ (np.asarray(LIGHTS[j][0]) /
                                                                  np.linalg.norm(LIGHTS[j][0]))) for j in unshadowed)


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


def test_a_garment_keeps_its_clearance_over_the_body_where_its_inner_layer_has_a_hole():
    """A skin-tight garment (1 cm out) over an inner layer that lost its lower half (as the MakeHuman suit's lost
    its legs): over the inner mesh the lower garment lies 10+ cm from anything, over the body 1 cm. The clearance
    is the smaller; on another body (2 cm wider) the de-penetrated garment then sits 1 cm out, not 3."""
    from lgs_mi.mesh.deform import DepenetrationConfig, body_depth, depenetrate, garment_clearance
    bv, bf = _sphere(subdivisions=4, radius=0.3)
    gv, gf = _sphere(subdivisions=4, radius=0.31)
    iv = bv.copy()
    iv[iv[:, 2] < 0, 2] *= 0.05                 # the inner mesh: the upper half, its lower half squashed flat
    c = garment_clearance(gv, (iv, bf), (bv, bf))
    assert np.allclose(c, 0.01, atol=1.5e-3), np.abs(c - 0.01).max()
    low = gv[:, 2] < -0.15
    assert body_depth(gv[low], iv, bf)[0].min() > 0.1          # what the inner mesh alone would have given
    wider = (bv * (0.32 / 0.3), bf)
    x, counts = depenetrate(gv, gf, *wider, DepenetrationConfig(), c)
    d = body_depth(x, *wider)[0]
    assert counts["inside_after"] == 0 and np.median(d) < 0.013 and d.min() > 0.008


def test_points_under_a_garment_sheet_go_behind_its_surfels_and_no_others_move():
    """Try-on's rule (stage 4's ``SurfaceSamples.keep_behind`` with the points' own normals): a garment sheet (the
    upper half of a 31 cm sphere, open at the equator) whose surfels lie 5 mm inside it, 7 mm apart; points
    scattered 28–32 cm out: those under the sheet end 2 mm behind the surfels along the normal, those past its hem
    (the lower half), beyond its reach (3.5 cm out), facing away from it and already deep enough stay where they
    are."""
    from lgs_mi.mesh.garment import BEHIND_REACH, SurfaceSamples
    from lgs_mi.pipeline.animate import BEHIND_GARMENT
    gv, gf = _sphere(subdivisions=4, radius=0.31)
    keep = gv[gf].mean(1)[:, 2] > 0.0
    gf = gf[keep]
    rng = np.random.default_rng(3)
    u = rng.normal(size=(3000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    i = np.arange(12000) + 0.5                                 # the garment's surfels: a Fibonacci lattice, 7 mm apart
    z, a = 1.0 - i / 12000, np.pi * (3.0 - np.sqrt(5.0)) * i
    surf = 0.305 * np.c_[np.sqrt(1 - z * z) * np.cos(a), np.sqrt(1 - z * z) * np.sin(a), z]
    r = rng.uniform(0.28, 0.32, len(u))
    r[:40] = 0.31 + BEHIND_REACH + 0.005                       # beyond the sheet's reach
    pts = u * r[:, None]
    facing = u.copy()
    facing[40:80] *= -1                                        # a surface facing away (another limb before it)
    S = SurfaceSamples(gv, gf)
    y, moved = S.keep_behind(pts, surf, **BEHIND_GARMENT, facing=facing)
    move = y - pts
    assert not moved[:80].any() and (move[:80] == 0).all()
    assert (np.linalg.norm(move, axis=1) > 0).tolist() == moved.tolist()
    rest = np.arange(len(u)) >= 80                             # the checks below are for the others
    new_r = np.linalg.norm(y, axis=1)
    under = (u[:, 2] > 0.2) & rest                             # well inside the sheet, away from its hem
    assert (new_r[under] <= 0.303 + 1e-3).all()
    deep = under & (r < 0.298)       # (the deepest surfels nearby lie ~0.5 mm deeper along a flat triangle's normal)
    assert np.array_equal(y[deep], pts[deep])                  # deep enough already: not moved
    assert not moved[u[:, 2] < -0.02].any()                    # past the hem: not under the garment
    radial = np.einsum("ij,ij->i", move, u)
    assert (radial <= 1e-9).all() and (radial[under & (r > 0.306)] < -0.002).all()   # inwards only
    assert S.keep_behind(pts[:0], surf, **BEHIND_GARMENT, facing=facing[:0])[0].shape == (0, 3)


def test_an_escape_whose_clearance_lands_in_another_part_takes_the_least_gap():
    """A ball inside a hollow shell 12 mm out: a garment 3 mm deep in the ball with 2 cm of clearance would land in
    the shell's wall at every exit; it escapes into the space between with the least gap instead (the Laplacian and
    projection rounds off, so the escape alone is tested)."""
    import trimesh

    from lgs_mi.mesh.deform import DepenetrationConfig, depenetrate
    sph = lambda r: (lambda m: (np.asarray(m.vertices), np.asarray(m.faces)))(trimesh.creation.icosphere(3, r))
    (av, af), (ov, of), (iv, if_) = sph(0.10), sph(0.13), sph(0.112)
    body_v = np.concatenate([av, ov, iv])
    body_f = np.concatenate([af, of + len(av), if_[:, ::-1] + len(av) + len(ov)])   # the inner wall faces in
    gv, gf = sph(0.097)
    x, c = depenetrate(gv, gf, body_v, body_f, DepenetrationConfig(iterations=0, project_rounds=0),
                       np.full(len(gv), 0.02))
    r = np.linalg.norm(x, axis=1)
    assert c["inside_before"] == len(gv) and c["escaped"] == len(gv) and c["inside_after"] == 0
    assert (r > 0.1).all() and (r < 0.112).all()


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


def test_tryon_ground_truth_keeps_the_bodys_inner_garments_and_takes_the_outer_one():
    from pathlib import Path

    from lgs_mi.pipeline.repose import tryon_spec
    from lgs_mi.scan.layered import load_spec
    scenes = Path(__file__).resolve().parents[1] / "scenes"
    suit, bare, male = (load_spec(scenes / f"{n}.yaml") for n in
                        ("female_makehuman_sportsuit", "female_tall_tshirt_only", "male_tshirt_trousers"))
    s = tryon_spec(bare, suit)                         # the MakeHuman suit on a body with nothing under its t-shirt
    assert s["name"] == "female_tall_tshirt_only_wearing_female_makehuman_sportsuit"
    assert s["subject"] == bare["subject"] and s["garments"] == suit["garments"]
    assert Path(s["garments"][0]["path"]).is_file()    # resolved when the garment's spec was read
    s = tryon_spec(male, bare)
    assert [g["kind"] for g in s["garments"]] == ["trousers", "tshirt"]
    assert s["garments"][1] == bare["garments"][0] and s["garments"][0] == male["garments"][0]
    inner_only = {**male, "garments": [male["garments"][0]]}
    with pytest.raises(ValueError, match="no outer garment"):
        tryon_spec(bare, inner_only)
    with pytest.raises(ValueError, match=r"try-on male_tshirt_trousers_wearing_.*MakeHuman outer garment"):
        tryon_spec(male, suit)                         # trousers would hide the suit's pants in the GT


def test_tryon_the_generator_cannot_dress_is_refused_before_the_layers_load(tmp_path):
    import json
    from pathlib import Path

    from lgs_mi.pipeline.repose import run_tryon
    from lgs_mi.scan.layered import load_spec
    scenes = Path(__file__).resolve().parents[1] / "scenes"
    runs = []
    for n in ("male_tshirt_trousers", "female_makehuman_sportsuit"):     # runs without layers: only their specs
        (tmp_path / f"d_{n}").mkdir()
        (tmp_path / f"d_{n}" / "dataset.json").write_text(json.dumps({"spec": load_spec(scenes / f"{n}.yaml")}))
        (tmp_path / n).mkdir()
        (tmp_path / n / "decompose.json").write_text(json.dumps({"data": str(tmp_path / f"d_{n}")}))
        runs.append(tmp_path / n)
    with pytest.raises(ValueError, match="cannot be worn over inner garments"):
        run_tryon(*runs, [], tmp_path / "out", progress=lambda *a: None)
    with pytest.raises(ValueError, match="not a finished 'lgs-mi decompose' run"):   # the other way round: posed
        run_tryon(*runs[::-1], [], tmp_path / "out", progress=lambda *a: None)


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


def test_bound_surfels_stretch_at_most_to_their_bound():
    """``Binding.deform(max_log_scales=...)``: on a square stretched 3× along x, a surfel's tangent scales grow as
    without a bound up to it and stop there, on each tangent alone; a square shrunk to half keeps them as they
    would be without one."""
    from lgs_mi.mesh.binding import Binding
    v, f = _square(np.zeros(3), np.array([0.0, 0.0, 1.0]), half=0.3)
    c = _cloud_on(v, f, n=200, seed=8, tilt=0.0)
    b = Binding.bind(c, v, f)
    ls0 = np.asarray(c.log_scales.numpy(), np.float64)
    top = ls0 + np.log(1.5)
    wide = v * np.array([3.0, 1.0, 1.0])
    free = np.asarray(b.deform(wide).log_scales.numpy(), np.float64)
    capped = np.asarray(b.deform(wide, top).log_scales.numpy(), np.float64)
    over = free > top
    assert over[:, 0].sum() > 20 and over[:, 1].sum() > 20 and (~over).sum() > 20     # both tangents, and some not
    np.testing.assert_allclose(capped[over], top[over], atol=1e-6)
    np.testing.assert_array_equal(capped[~over], free[~over].astype(np.float32))
    assert (np.exp(free - ls0).max(0) > 2.5).all()                                       # the stretch was there
    small = v * 0.5
    np.testing.assert_array_equal(b.deform(small, top).log_scales.numpy(), b.deform(small).log_scales.numpy())
    with pytest.raises(ValueError, match="max_log_scales"):
        b.deform(wide, top[:5])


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


def _square(centre, normal, half=0.1, n=4):
    """An n×n-quad grid square of half-size ``half`` at ``centre`` facing ``normal`` (outward winding)."""
    normal = np.asarray(normal, np.float64) / np.linalg.norm(normal)
    a = np.cross(normal, [0.0, 0.0, 1.0] if abs(normal[2]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    s = np.linspace(-half, half, n + 1)
    v = np.array([np.asarray(centre) + x * a + y * b for y in s for x in s])
    f = []
    for j in range(n):
        for i in range(n):
            k = j * (n + 1) + i
            f += [[k, k + 1, k + n + 2], [k, k + n + 2, k + n + 1]]
    return v, np.array(f, np.int64)


def test_relit_colours_are_the_albedo_in_the_light_of_the_new_pose():
    """``mesh.relight`` against the lit datasets' lights written out by hand: tilted surfels on a square (every second
    one turned over) lit by both lights, coloured as a dataset image shows them there (the sRGB encoding of albedo ×
    ambient-plus-Lambert at each surfel's own normal), then the square turned and a plate put between it and the first
    light: relit, the colours are the encoded albedo in the new light (the first light shadowed), channel by channel,
    and in the pose they were learnt in every surfel keeps its bits."""
    from lgs_mi.body.poses import rotvec_matrix
    from lgs_mi.dataset.mitsuba_gt import LIGHTS
    from lgs_mi.dataset.writer import linear_to_srgb
    from lgs_mi.mesh.binding import Binding
    from lgs_mi.mesh.relight import layer_irradiance, relight, surface_frames
    from lgs_mi.surfels import SH_C0, SurfelCloud
    ls = [np.asarray(d) / np.linalg.norm(d) for d, _ in LIGHTS]
    n0 = (ls[0] + ls[1]) / np.linalg.norm(ls[0] + ls[1])
    v, f = _square(np.zeros(3), n0)
    assert (np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]) @ n0 > 0).all()
    rng = np.random.default_rng(3)
    c = _flipped_halves(_cloud_on(v, f, n=60, seed=3, tilt=0.3))
    z = _frames(c)[:, :, 2]
    assert (z @ n0 < 0).sum() == 30 and np.degrees(np.arccos(np.abs(z @ n0))).max() > 15
    ns = z * np.sign(z @ n0)[:, None]                                  # the surfels' normals on the square's side
    albedo = rng.uniform(0.002, 0.7, (60, 3))                            # dark ones in the encoding's linear toe
    cloud = SurfelCloud.from_numpy(c.means.numpy(), c.quats.numpy(), c.log_scales.numpy(), c.opacity_logits.numpy(),
                                   rgb=linear_to_srgb(albedo * _lambert(ns)[:, None]))
    b = Binding.bind(cloud, v, f)
    R = rotvec_matrix([30.0, -50.0, 40.0])
    v1 = (v - 0.02) @ R.T + np.array([0.1, 0.05, -0.2])
    n1 = R @ n0
    p1, nn = surface_frames(b, v1)
    np.testing.assert_allclose(nn, np.tile(n1, (60, 1)), atol=1e-6)
    plate = _square(p1.mean(0) + 0.5 * ls[0], -ls[0], half=0.4)       # between the square and the first light
    learnt = layer_irradiance({"s": b}, {"s": (v, f)}, 0.005, {"s": ("s",)})
    np.testing.assert_allclose(learnt["s"], _lambert(ns), rtol=1e-5)
    now = layer_irradiance({"s": b}, {"s": (v1, f), "plate": plate}, 0.005, {"s": ("s", "plate")})
    want = _lambert(ns @ R.T, unshadowed=(1,))
    assert (want < _lambert(ns @ R.T) - 0.05).mean() > 0.5            # the plate takes a share of the light
    np.testing.assert_allclose(now["s"], want, rtol=1e-5)
    moved = b.deform(v1)
    relit, q = relight({"s": moved}, now, learnt)
    np.testing.assert_allclose(relit["s"].rgb_numpy(), linear_to_srgb(albedo * want[:, None]), atol=2e-6)
    ratio = want / _lambert(ns)
    assert q[0] <= np.percentile(ratio, 5) + 1e-6 and np.percentile(ratio, 95) <= q[2] + 2e-6
    # a colour of 0 takes the ratio itself (the encoding is linear there), one above 1 the factor of 1
    from lgs_mi.mesh.relight import encoded_gain
    g = encoded_gain(np.array([[0.0, 1.0, 1.4]]), np.array([0.6]))
    np.testing.assert_allclose(g, [[0.6, float(linear_to_srgb(0.6)), float(linear_to_srgb(0.6))]], rtol=1e-12)
    same, q = relight({"s": moved}, learnt, learnt)                    # the pose the colours were learnt in
    assert np.array_equal(same["s"].sh.numpy(), moved.sh.numpy()) and q == [1.0, 1.0, 1.0]
    # SH bands above the first scale with the colour too
    sh = np.asarray(rng.normal(0, 0.2, (60, 4, 3)))
    c3 = SurfelCloud.from_numpy(c.means.numpy(), c.quats.numpy(), c.log_scales.numpy(), c.opacity_logits.numpy(), sh=sh)
    for r in (rng.uniform(0.5, 2.0, 60), rng.uniform(0.5, 2.0, (60, 3))):   # one ratio per surfel, or per channel
        rc = r.reshape(60, -1)
        out = np.asarray(c3.with_radiance_scaled(r).sh.numpy(), np.float64)
        np.testing.assert_allclose(out[:, 1:], sh[:, 1:] * rc[:, None, :], atol=1e-6)
        np.testing.assert_allclose(SH_C0 * out[:, 0] + 0.5, rc * (SH_C0 * sh[:, 0] + 0.5), atol=1e-6)


def test_relit_feet_and_normals_of_surfels_on_a_ball():
    """The feet of surfels bound to a ball are their centres less their offsets along their triangles' normals (where
    the foot lies inside the triangle), on the ball scaled twice as large twice as far out, and their interpolated
    normals point out of it."""
    from lgs_mi.mesh.binding import Binding, face_bases
    from lgs_mi.mesh.relight import surface_frames
    v, f = _sphere(subdivisions=3, radius=0.3)
    c = _cloud_on(v, f, n=300, seed=4)
    b = Binding.bind(c, v, f)
    u, w = b.coords[:, 0, 0], b.coords[:, 1, 0]
    inside = (u > 0.02) & (w > 0.02) & (u + w < 0.98)
    assert inside.sum() > 200
    p0, _ = surface_frames(b, v)
    foot = np.asarray(c.means.numpy(), np.float64) - b.offsets()[:, None] * face_bases(v, f)[b.face][:, :, 2]
    np.testing.assert_allclose(p0[inside], foot[inside], atol=1e-6)
    p, n = surface_frames(b, 2.0 * v)
    np.testing.assert_allclose(p, 2.0 * p0, atol=1e-9)
    r = np.linalg.norm(p, axis=1)
    assert 0.59 < r.min() and r.max() <= 0.6 + 1e-9
    assert (np.einsum("ij,ij->i", n, p / r[:, None]) > np.cos(np.radians(3))).all()


def test_relit_layers_take_the_shadows_of_the_meshes_named_for_them():
    """``mesh.relight.SHADOWS``: the garment shades the inner layer in no pose (its colours there were not learnt in
    that light), the inner layer shades the garment: a plate of one layer between the other's square and the first
    light."""
    from lgs_mi.dataset.mitsuba_gt import LIGHTS
    from lgs_mi.mesh.binding import Binding
    from lgs_mi.mesh.relight import SHADOWS, layer_irradiance
    ls = [np.asarray(d) / np.linalg.norm(d) for d, _ in LIGHTS]
    n0 = (ls[0] + ls[1]) / np.linalg.norm(ls[0] + ls[1])
    v, f = _square(np.zeros(3), n0)
    plate = _square(0.5 * ls[0], -ls[0], half=0.4)
    c = _flipped_halves(_cloud_on(v, f, n=40, seed=6, tilt=0.3))
    z = _frames(c)[:, :, 2]
    ns = z * np.sign(z @ n0)[:, None]
    lit, shaded = _lambert(ns), _lambert(ns, unshadowed=(1,))
    b = Binding.bind(c, v, f)
    pb = Binding.bind(_cloud_on(*plate, n=10, seed=7), *plate)
    e = layer_irradiance({"inner": b, "outer": pb}, {"inner": (v, f), "outer": plate}, 0.005, SHADOWS)
    np.testing.assert_allclose(e["inner"], lit, rtol=1e-5)                 # the garment's plate: no shadow
    e = layer_irradiance({"outer": b, "inner": pb}, {"outer": (v, f), "inner": plate}, 0.005, SHADOWS)
    np.testing.assert_allclose(e["outer"], shaded, rtol=1e-5)              # the inner layer's plate: its shadow


def _arm_beside_torso():
    """A 'torso' box (bone 0) and an 'arm' cylinder (bone 1) 5 cm beside it, and a loose 'sleeve' tube round the
    arm whose underside lies 2 cm from the torso but 3 cm from the arm."""
    import trimesh
    torso = trimesh.creation.box(extents=[0.3, 0.2, 0.8])                    # x in [-0.15, 0.15]
    arm = trimesh.creation.cylinder(radius=0.04, height=0.6, sections=32)
    arm.apply_translation([0.24, 0, 0])                                    # x in [0.20, 0.28]
    bv = np.concatenate([torso.vertices, arm.vertices])
    bf = np.concatenate([torso.faces, arm.faces + len(torso.vertices)])
    bw = np.zeros((len(bv), 3))
    bw[:len(torso.vertices), 0] = 1
    bw[len(torso.vertices):, 1] = 1
    sleeve = trimesh.creation.cylinder(radius=0.07, height=0.3, sections=48)
    sleeve = sleeve.subdivide().subdivide()
    sleeve.apply_translation([0.24, 0, 0])                                 # underside at x = 0.17
    return bv, bf, bw, np.asarray(sleeve.vertices, np.float64), np.asarray(sleeve.faces, np.int64)


def test_transferred_weights_keep_a_sleeve_off_the_torso_beside_it():
    """The closest body point of the sleeve's underside is the torso; the normal test refuses it and the
    inpainting gives the underside the arm's weights, as the accepted rest of the sleeve has."""
    from lgs_mi.mesh.skinning import WeightTransfer, transfer_weights
    bv, bf, bw, sv, sf = _arm_beside_torso()
    nearest = transfer_weights(sv, sf, bv, bf, bw, WeightTransfer(max_angle=180.0)).dense(3)
    torso = nearest[:, 0] > 0.99                           # closest points alone: the torso's weights there
    assert torso.sum() > 50 and (sv[torso, 0] < 0.19).all()
    s = transfer_weights(sv, sf, bv, bf, bw)
    W = s.dense(3)
    assert not s.accepted[torso].any() and s.accepted.mean() > 0.5
    assert np.allclose(W.sum(1), 1) and W[:, 1].min() > 0.999
    far = transfer_weights(sv, sf, bv, bf, bw, WeightTransfer(max_distance=0.001))
    assert not far.accepted.any()                         # nothing that near: every vertex is its closest point's
    assert np.allclose(far.dense(3), nearest)


def test_lbs_moves_a_mesh_between_two_poses_with_its_bones():
    from lgs_mi.mesh.skinning import SkinnedMesh, SkinWeights, lbs
    rng = np.random.default_rng(2)
    x = rng.normal(size=(60, 3))
    rot = lambda a, t: np.array([[np.cos(a), -np.sin(a), 0, t[0]], [np.sin(a), np.cos(a), 0, t[1]],
                                 [0, 0, 1, t[2]], [0, 0, 0, 1]])
    T0 = np.stack([rot(0.3, [0, 0, 0]), rot(-0.4, [0.5, 0, 1])])
    T1 = np.stack([rot(1.1, [0.2, 0.1, 0]), rot(0.2, [0, -1, 0])])
    one = SkinWeights(np.ones((60, 2), np.int32) * [1, 0], np.ones((60, 2), np.float32) * [1, 0], np.ones(60, bool))
    assert np.allclose(lbs(x, one, T0, T1), (T1[1] @ np.linalg.inv(T0[1]) @ np.c_[x, np.ones(60)].T).T[:, :3])
    half = SkinWeights(np.ones((60, 2), np.int32) * [0, 1], np.full((60, 2), 0.5, np.float32), np.ones(60, bool))
    A0, A1 = 0.5 * (T0[0] + T0[1]), 0.5 * (T1[0] + T1[1])
    assert np.allclose(lbs(x, half, T0, T1), (A1 @ np.linalg.inv(A0) @ np.c_[x, np.ones(60)].T).T[:, :3])
    assert np.allclose(lbs(x, half, T0, T0), x, atol=1e-12)
    m = SkinnedMesh(x, half, T0)
    assert np.array_equal(m.posed(T0.copy()), x) and m.posed(T0) is not x
    assert np.allclose(m.posed(T1), lbs(x, half, T0, T1))
