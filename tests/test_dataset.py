"""Layered scans, the Mitsuba ground-truth renderer and the dataset format, on the tiny scene."""
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from lgs_mi.dataset.check import check_dataset
from lgs_mi.dataset.mitsuba_gt import GTScene
from lgs_mi.dataset.rig import RigConfig
from lgs_mi.dataset.writer import write_dataset
from lgs_mi.render import Camera
from lgs_mi.scan.layered import build_scan, load_spec, validate_spec
from lgs_mi.scan.loaders import load_scan
from conftest import write_4d_dress_take
from lgs_mi.scan.mesh import TexturedMesh

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tiny_scan():
    return build_scan(load_spec(ROOT / "scenes" / "tiny.yaml"), texture_size=256)


def test_every_scene_spec_is_valid():
    specs = sorted((ROOT / "scenes").glob("*.yaml"))
    specs = [s for s in specs if s.name != "demo.yaml"]
    assert len(specs) >= 7
    for s in specs:
        load_spec(s)


@pytest.mark.parametrize("patch,msg", [
    ({"garments": [{"kind": "cape"}]}, "garments\\[0\\].kind"),
    ({"garments": [{"kind": "tshirt", "texture": {"pattern": "polka"}}]}, "pattern"),
    ({"garments": [{"kind": "tshirt", "texture": {"color": "#12"}}]}, "colour"),
    ({"subject": {"phenotype": {"weight": 2}}}, "weight"),
    ({"subject": {"pose": "moonwalk"}}, "unknown pose"),
    ({"garments": [{"kind": "tshirt"}, {"kind": "sweater"}]}, "one outer"),
    ({"colour": 1}, "unknown keys"),
])
def test_bad_specs_fail_before_work(patch, msg):
    spec = {"name": "x", **patch}
    with pytest.raises(ValueError, match=msg):
        validate_spec(spec)


def test_a_makehuman_outer_garment_over_inner_garments_is_refused():
    """The suit is fitted to the bare body, so trousers would hide its pants and shorts poke through them (a try-on
    of it onto a body with inner garments would be scored against that); alone on the body it is accepted."""
    suit = {"kind": "makehuman", "layer": "outer",
            "path": str(ROOT / "scenes/assets/makehuman_cc0/female_sportsuit01/female_sportsuit01.mhclo")}
    validate_spec({"name": "x", "garments": [suit]})
    with pytest.raises(ValueError, match=r"garments\[1\]: a MakeHuman outer garment .*\(garments \[0\]\)"):
        validate_spec({"name": "x", "garments": [{"kind": "shorts"}, suit]})


def test_texture_orientation_in_mitsuba():
    """v = 1 is the top row of a texture (OBJ convention) in the GT renderer."""
    tex = np.zeros((4, 4, 3))
    tex[:2] = [1, 0, 0]
    tex[2:] = [0, 0, 1]
    quad = TexturedMesh("q", [[-1, 0, -1], [1, 0, -1], [1, 0, 1], [-1, 0, 1]], [[0, 1, 2], [0, 2, 3]], 5,
                        uv=[[0, 0], [1, 0], [1, 1], [0, 1]], face_uv=[[0, 1, 2], [0, 2, 3]], texture=tex)
    cam = Camera.look_at([0, -3, 0], [0, 0, 0], width=16, height=16, fov_y_deg=20)
    v = GTScene([quad]).render(cam, shading="albedo")
    assert v.rgb[2, 8, 0] > 0.9 and v.rgb[13, 8, 2] > 0.9  # red on top, blue below
    assert (v.labels == 5).all() and abs(v.depth[8, 8] - 3.0) < 1e-4
    np.testing.assert_allclose(v.normal[8, 8], [0, -1, 0], atol=1e-5)


@pytest.mark.parametrize("faces", [[[0, 1, 2], [0, 2, 3]], [[0, 2, 1], [0, 3, 2]]], ids=["facing", "reversed"])
def test_carried_lighting_is_the_light_where_the_point_was(faces):
    """``lit_as``: a quad turned from facing +x (capture) to facing the camera (-y) is lit as it was lit facing +x,
    from either winding (the side the camera sees keeps its side there), not as the world's lights light it now."""
    from lgs_mi.dataset.mitsuba_gt import AMBIENT, LIGHTS
    col = np.array([0.6, 0.4, 0.2])
    turned = [[-1, 0, -1], [1, 0, -1], [1, 0, 1], [-1, 0, 1]]                 # normal -y (first winding)
    before = [[-y, x, z] for x, y, z in turned]                                 # the same quad facing +x
    mk = lambda v: TexturedMesh("q", v, faces, 1, vertex_colors=np.tile(col, (4, 1)))
    cam = Camera.look_at([0, -3, 0], [0, 0, 0], width=16, height=16, fov_y_deg=20)
    light = lambda n: AMBIENT + sum(i * max(np.dot(n, d) / np.linalg.norm(d), 0) for d, i in LIGHTS)
    now = GTScene([mk(turned)])
    carried = now.render(cam, lit_as=GTScene([mk(before)]))
    lit = now.render(cam)
    np.testing.assert_allclose(carried.rgb[8, 8], col * light([1, 0, 0]), atol=1e-5)
    np.testing.assert_allclose(lit.rgb[8, 8], col * light([0, -1, 0]), atol=1e-5)
    assert light([0, -1, 0]) - light([1, 0, 0]) > 0.2 and light([1, 0, 0]) - AMBIENT > 0.15
    np.testing.assert_array_equal(carried.alpha, lit.alpha)


def test_carried_lighting_takes_the_shadows_of_the_pose_it_was_lit_in():
    """``lit_as``: a blocker that shadowed part of the quad from the first light in the capture pose, and has moved
    out of the way now, still shadows that part (the shadow rays run in the capture pose's scene); the lit render
    of the scene as it is now has no such shadow."""
    from lgs_mi.dataset.mitsuba_gt import AMBIENT, LIGHTS
    col = np.array([0.6, 0.4, 0.2])
    turned = [[-1, 0, -1], [1, 0, -1], [1, 0, 1], [-1, 0, 1]]                 # facing the camera (-y)
    before = [[-y, x, z] for x, y, z in turned]                                 # facing +x, lit by light 1 only
    block = [[0.5, -5, -5], [0.5, -1.5, -5], [0.5, -1.5, 5], [0.5, -5, 5]]      # shadows y < -0.35 of `before`
    away = [[x, y, z + 30] for x, y, z in block]                                # out of view, out of the way
    mk = lambda name, v: TexturedMesh(name, v, [[0, 1, 2], [0, 2, 3]], 1, vertex_colors=np.tile(col, (4, 1)))
    cam = Camera.look_at([0, -3, 0], [0, 0, 0], width=32, height=32, fov_y_deg=60)
    now = GTScene([mk("q", turned), mk("b", away)])
    carried = now.render(cam, lit_as=GTScene([mk("q", before), mk("b", block)]))
    d = np.array(LIGHTS[0][0]) / np.linalg.norm(LIGHTS[0][0])
    lit_there, dark_there = col * (AMBIENT + LIGHTS[0][1] * d[0]), col * AMBIENT
    (p0, p1), _ = cam.project(np.array([[-0.7, 0.0, 0.0], [0.5, 0.0, 0.0]]))  # were at y = -0.7 (shadowed), 0.5
    (c0, r0), (c1, r1) = np.floor(p0).astype(int), np.floor(p1).astype(int)
    np.testing.assert_allclose(carried.rgb[r0, c0], dark_there, atol=1e-4)
    np.testing.assert_allclose(carried.rgb[r1, c1], lit_there, atol=1e-4)
    lit = now.render(cam).rgb
    np.testing.assert_allclose(lit[r0, c0], lit[r1, c1], atol=1e-5)            # no shadow in the pose as it is


def test_carried_lighting_in_the_same_pose_is_the_lit_render(tiny_scan):
    """Lit as in the same scan (its own points, normals and shadows), the render is the lit render; scans that are
    not the same meshes are refused."""
    meshes = tiny_scan.combined_meshes()
    sc = GTScene(meshes)
    cam = Camera.look_at([0.4, -2.5, 1.0], [0, 0, 0.9], width=48, height=48, fov_y_deg=40)
    lit = sc.render(cam)
    same = sc.render(cam, lit_as=GTScene(tiny_scan.combined_meshes(positions_from=tiny_scan)))
    assert lit.alpha.mean() > 0.1
    d = np.abs(same.rgb - lit.rgb)
    assert d.mean() < 1e-4 and d.max() < 0.02, (d.mean(), d.max())
    with pytest.raises(ValueError, match="same meshes"):
        sc.render(cam, lit_as=GTScene(meshes[:1]))
    with pytest.raises(ValueError, match="shading='lit'"):
        sc.render(cam, shading="albedo", lit_as=sc)
    short = dataclasses.replace(tiny_scan, garments=tiny_scan.garments[:-1])
    with pytest.raises(ValueError, match="positions_from"):
        tiny_scan.combined_meshes(positions_from=short)


def test_scan_has_layers_and_no_penetration(tiny_scan):
    assert [m.face_labels[0] for m in tiny_scan.meshes()] == [1, 3, 2]
    assert tiny_scan.checks == {"shorts_body_penetrations": 0, "tshirt_body_penetrations": 0}
    shirt = tiny_scan.garments[-1]
    assert shirt.texture.shape == (256, 256, 3) and shirt.texture.std() > 0.1  # stripes were baked


def test_scan_export_roundtrip(tiny_scan, tmp_path):
    tiny_scan.export(tmp_path / "scan")
    back = load_scan(tmp_path / "scan")
    assert [int(m.face_labels[0]) for m in back.meshes()] == [1, 3, 2]
    for a, b in zip(tiny_scan.meshes(), back.meshes()):
        assert len(a.faces) == len(b.faces)
        if a.texture is not None:  # each layer keeps its own texture (8-bit sRGB round trip)
            np.testing.assert_allclose(b.texture.mean((0, 1)), a.texture.mean((0, 1)), atol=0.01)
    with pytest.raises(ValueError, match="no scan.json"):
        load_scan(tmp_path)
    with pytest.raises(ValueError, match="no such scan file"):
        load_scan(tmp_path / "missing.ply")


def test_dataset_write_check_and_refuse_overwrite(tiny_scan, tmp_path):
    rig = RigConfig(resolution=48, elevations_deg=(0.0, 20.0), azimuths=3)
    out = tmp_path / "ds"
    meta = write_dataset(tiny_scan, out, rig, progress=False)
    assert meta["views"] == {"train": 6, "test": 6}
    r = check_dataset(out)
    assert r["ok"], r["problems"]
    assert r["labels_seen"] == [0, 1, 2, 3] and r["convention_check"]["fraction"] > 0.97
    tf = json.loads((out / "transforms.json").read_text())
    assert len(tf["frames"]) == 6 and len(tf["test_frames"]) == 6
    for p in ("body.json", "contact_sheet.png", "gt/body/test_000.png", "gt/garment/test_000.png",
              "gt/meshes/posed/scan.ply", "gt/meshes/canonical/scan.ply", "gt/depth/train_000.npz"):
        assert (out / p).is_file(), p
    # deterministic for a given seed
    again = tmp_path / "ds2"
    write_dataset(tiny_scan, again, rig, progress=False)
    from PIL import Image
    a, b = (np.asarray(Image.open(d / "images" / "test_004.png")) for d in (out, again))
    assert np.array_equal(a, b)
    # a different dataset is not written over without force
    with pytest.raises(ValueError, match="different lgs-mi dataset"):
        write_dataset(tiny_scan, out, RigConfig(resolution=32, elevations_deg=(0.0,), azimuths=2), progress=False)


def test_convention_check_catches_a_wrong_camera(tiny_scan, tmp_path):
    rig = RigConfig(resolution=48, elevations_deg=(10.0,), azimuths=4)
    out = tmp_path / "ds"
    write_dataset(tiny_scan, out, rig, progress=False)
    tf = json.loads((out / "transforms.json").read_text())
    for f in tf["frames"] + tf["test_frames"]:
        m = np.array(f["transform_matrix"])
        m[:3, :3] = m[:3, :3] @ np.diag([-1.0, 1.0, -1.0])  # mirrored camera: a convention error
        f["transform_matrix"] = m.tolist()
    (out / "transforms.json").write_text(json.dumps(tf))
    r = check_dataset(out)
    assert not r["ok"] and any("convention" in p for p in r["problems"])


def test_4d_dress_loader_maps_labels_and_axes(tmp_path):
    import pickle
    from lgs_mi.scan.loaders import load_4d_dress
    # a tiny 4D-DRESS-like frame: two triangles of skin, two of upper, two of outer; Y-up
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0], [2, 1, 0], [3, 0, 0], [3, 1, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2], [4, 6, 7], [4, 7, 5]])
    (tmp_path / "Meshes_pkl").mkdir()
    (tmp_path / "Semantic" / "labels").mkdir(parents=True)
    with open(tmp_path / "Meshes_pkl" / "mesh-f00011.pkl", "wb") as fh:
        pickle.dump({"vertices": v, "faces": f, "colors": np.full((8, 3), 200, np.uint8)}, fh)
    with open(tmp_path / "Semantic" / "labels" / "label-f00011.pkl", "wb") as fh:
        pickle.dump({"scan_labels": np.array([0, 0, 3, 0, 3, 3, 5, 5])}, fh)
    scan = load_4d_dress(tmp_path / "Meshes_pkl" / "mesh-f00011.pkl")
    labels = sorted(int(m.face_labels[0]) for m in scan.meshes())
    assert labels == [1, 2, 3]  # skin -> body, upper -> inner garment (outfit has an outer), outer -> outer
    assert scan.spec["label_map"]["outer"] == 2 and scan.spec["label_map"]["upper"] == 3
    # Y-up (0,1,0) becomes Z-up (0,0,1)
    body = scan.body
    assert np.isclose(body.vertices[:, 2].max(), 1.0) and np.isclose(body.vertices[:, 1].max(), 0.0)
    with open(tmp_path / "Semantic" / "labels" / "label-f00011.pkl", "wb") as fh:
        pickle.dump({"scan_labels": np.array([0, 0, 9, 0, 3, 3, 5, 5])}, fh)
    with pytest.raises(ValueError, match="outside 0..5"):
        load_4d_dress(tmp_path / "Meshes_pkl" / "mesh-f00011.pkl")


def test_a_4d_dress_frame_in_the_release_layout_renders_as_a_dataset(tmp_path):
    """A frame as 4D-DRESS ships it: the texture from the atlas pickle (its row 0 is v = 0), the take's rotation,
    Y-up to Z-up, the labels mapped; ``lgs-mi render FRAME.pkl`` makes a valid dataset with all three layers."""
    from lgs_mi.cli import main
    from lgs_mi.scan.textures import srgb_to_linear
    pkl = write_4d_dress_take(tmp_path / "4D-DRESS")
    scan = load_scan(pkl)
    assert scan.name == "00122-Outer-Take9-f00011"
    by = {int(m.face_labels[0]): m for m in scan.meshes()}
    assert sorted(by) == [1, 2, 3]        # skin -> body, outer -> outer garment, lower -> inner garment
    allv = np.concatenate([m.vertices for m in scan.meshes()])
    # rotation @ v (90° about Y: the centre (0.3, 1, 0) -> (0, 1, -0.3); its transpose would give (0, 1, 0.3)),
    # then (x, y, z) -> (x, -z, y): (0, 0.3, 1)
    np.testing.assert_allclose([allv[:, 0].mean(), allv[:, 1].mean(), allv[:, 2].min(), allv[:, 2].max()],
                               [0.0, 0.3, 0.7, 1.3], atol=0.02)
    red, blue = srgb_to_linear(np.array([1.0, 0, 0])), srgb_to_linear(np.array([0, 0, 1.0]))
    low, high = by[3].sample_vertex_colors(), by[2].sample_vertex_colors()   # below / above the equator
    assert np.allclose(np.median(low, 0), red, atol=1e-6) and np.allclose(np.median(high, 0), blue, atol=1e-6)
    out = tmp_path / "data"
    assert main(["render", str(pkl), "-o", str(out), "--res", "32"]) == 0
    assert check_dataset(out)["ok"]
    from PIL import Image
    seen = set()
    for f in sorted((out / "masks").glob("*.png")):
        seen |= set(np.unique(np.asarray(Image.open(f))).tolist())
    assert {1, 2, 3} <= seen, seen


def test_4d_dress_bad_files_are_named(tmp_path):
    from lgs_mi.scan.textures import srgb_to_linear
    green = srgb_to_linear(np.array([30, 200, 30]) / 255)
    pkl = write_4d_dress_take(tmp_path / "d", atlas=False)      # vertex colours only: read without an atlas
    assert np.allclose(np.median(load_scan(pkl).body.sample_vertex_colors(), 0), green)
    both = write_4d_dress_take(tmp_path / "both", colors=True)    # colours and an atlas: the atlas is the source
    assert not np.allclose(np.median(load_scan(both).body.sample_vertex_colors(), 0), green)
    (pkl.parent / "mesh-f00012.pkl").write_bytes(b"\x80\x04truncated")
    with pytest.raises(ValueError, match="mesh-f00012.pkl: not a readable 4D-DRESS mesh pickle"):
        load_scan(pkl.parent / "mesh-f00012.pkl")
    take = pkl.parent.parent
    with pytest.raises(ValueError, match="a 4D-DRESS take of 1 frames; give one frame"):
        load_scan(take)
    import pickle
    with open(take / "basic_info.pkl", "wb") as fh:
        pickle.dump({"scan_frames": ["00011"], "rotation": np.eye(2)}, fh)
    with pytest.raises(ValueError, match="basic_info.pkl: rotation must be a 3×3"):
        load_scan(pkl)
    with open(pkl.parent / "atlas-f00011.pkl", "wb") as fh:
        pickle.dump(np.zeros((8, 8, 3)), fh)                      # floats 0..1, not the release's uint8
    with open(take / "basic_info.pkl", "wb") as fh:
        pickle.dump({"scan_frames": [11], "rotation": None}, fh)   # frames as numbers: found all the same
    from lgs_mi.scan.loaders import d4dress_frames
    assert d4dress_frames(take) == [pkl]
    with pytest.raises(ValueError, match=r"atlas-f00011.pkl: expected a uint8 \(H, W, 3\) texture"):
        load_scan(pkl)
    (take / "Semantic" / "labels" / "label-f00011.pkl").unlink()
    with pytest.raises(ValueError, match="label-f00011.pkl: the frame's labels pickle is missing"):
        load_scan(pkl)


SHARED = ROOT / "scenes" / "assets" / "makehuman_cc0" / "female_sportsuit01"


def test_mhclo_parse_and_fit_on_the_cc0_fixture():
    from lgs_mi.body import body_model
    from lgs_mi.scan.makehuman import load_mhclo_garment, parse_mhclo
    if not SHARED.is_dir():
        pytest.fail(f"the MakeHuman fixture is expected at {SHARED}")
    clo = parse_mhclo(SHARED / "female_sportsuit01.mhclo")
    assert clo["refs"].shape == (1797, 3) and len(clo["delete_verts"]) > 1000
    bm = body_model()
    base = bm.base_mesh()
    b = bm.instance("female", "a_pose")
    posed, rest = base.base_vertices(b.phenotype, "a_pose")
    # the single-surface body is the base mesh at its base indices
    assert np.abs(posed[bm.base_vertex_index()] - b.vertices).max() < 1e-5
    g, hide = load_mhclo_garment(SHARED / "female_sportsuit01.mhclo", posed, rest, base.weights)
    assert g.texture.shape[2] == 3 and len(g.faces) > 3000
    # the garment sits on the body: every garment vertex within 4 cm of the body surface, most within 1.5 cm
    d = np.concatenate([np.sqrt(((g.vertices[i:i + 256, None, :] - b.vertices[None]) ** 2).sum(-1)).min(1)
                        for i in range(0, len(g.vertices), 256)])
    assert d.max() < 0.04 and np.median(d) < 0.015, (d.max(), np.median(d))
    # re-posing the rest garment with its interpolated weights lands within 3 mm of the direct fit
    assert np.abs(b.skin(g.meta["rest_vertices"], g.weights) - g.vertices).max() < 3e-3


def test_mesh_file_loader_reads_labels_and_textures(tiny_scan, tmp_path):
    from lgs_mi.scan.loaders import load_mesh_file
    tiny_scan.export(tmp_path)
    ms = load_mesh_file(tmp_path / "scan.ply")
    assert sorted(int(m.face_labels[0]) for m in ms) == [1, 2, 3]
    shirt = load_mesh_file(tmp_path / "tshirt.obj", default_label=2)[0]
    assert shirt.texture is not None and shirt.texture.shape[:2] == (256, 256)
    (tmp_path / "tshirt.labels.npz").unlink()
    np.savez(tmp_path / "tshirt.labels.npz", face_labels=np.zeros(3, int))
    with pytest.raises(ValueError, match="face labels for"):
        load_mesh_file(tmp_path / "tshirt.obj")
    (tmp_path / "bad.stl").write_text("solid x")
    with pytest.raises(ValueError, match="unsupported"):
        load_mesh_file(tmp_path / "bad.stl")


def test_thuman_folder_and_render_command(tiny_scan, tmp_path):
    from lgs_mi.cli import main
    from lgs_mi.scan.loaders import load_thuman2
    tiny_scan.export(tmp_path / "scan")
    # a THuman2.0-like folder: one textured OBJ, Y-up
    import trimesh
    shirt = trimesh.load(tmp_path / "scan" / "tshirt.obj", process=False)
    v = np.asarray(shirt.vertices)
    shirt.vertices = np.stack([v[:, 0], v[:, 2], -v[:, 1]], 1)  # Z-up -> Y-up
    (tmp_path / "0001").mkdir()
    shirt.export(tmp_path / "0001" / "0001.obj")
    th = load_thuman2(tmp_path / "0001")
    assert th.body.texture is not None and int(th.body.face_labels[0]) == 1
    np.testing.assert_allclose(th.body.vertices[:, 2].max(), v[:, 2].max(), atol=1e-6)  # back to Z-up
    out = tmp_path / "ds"
    assert main(["render", str(tmp_path / "scan"), "-o", str(out), "--res", "48"]) == 0
    assert check_dataset(out)["ok"]


def test_loader_refuses_missing_textures_and_unknown_labels(tiny_scan, tmp_path):
    from lgs_mi.scan.loaders import load_mesh_file
    tiny_scan.export(tmp_path)
    for png in tmp_path.glob("*.png"):
        png.unlink()
    with pytest.raises(ValueError, match="texture .* is missing"):
        load_mesh_file(tmp_path / "tshirt.obj")
    np.savez(tmp_path / "scan.labels.npz", face_labels=np.full(len(np.load(tmp_path / "scan.labels.npz")
                                                                    ["face_labels"]), 7))
    with pytest.raises(ValueError, match="unknown labels \\[7\\]"):
        load_mesh_file(tmp_path / "scan.ply")


def test_glb_scan_with_texture(tiny_scan, tmp_path):
    import trimesh
    from lgs_mi.scan.loaders import load_mesh_file
    tiny_scan.export(tmp_path)
    trimesh.load(tmp_path / "tshirt.obj", process=False).export(tmp_path / "shirt.glb")
    m = load_mesh_file(tmp_path / "shirt.glb", default_label=2)[0]
    assert m.texture is not None and int(m.face_labels[0]) == 2
    ref = load_mesh_file(tmp_path / "tshirt.obj", default_label=2)[0]
    np.testing.assert_allclose(m.texture.mean((0, 1)), ref.texture.mean((0, 1)), atol=0.02)
    np.testing.assert_allclose(np.sort(m.vertices[:, 2])[[0, -1]], np.sort(ref.vertices[:, 2])[[0, -1]], atol=1e-5)


def test_penetration_check_finds_a_garment_pushed_into_the_body(tiny_scan):
    from lgs_mi.scan.garments import interior_vertices, penetrations
    b = tiny_scan.body_instance
    normals = tiny_scan.body.vertex_normals()
    shirt = tiny_scan.garments[-1]
    cov = interior_vertices(shirt)
    assert len(penetrations(b.vertices, normals, shirt, cov)) == 0
    # sink a patch of the shirt 2 cm into the chest: both tests of the check must see it
    vid = shirt.meta["body_vertex"]
    nv = len(vid) // 2
    centre = b.vertices[cov[len(cov) // 2]]
    patch = np.nonzero(np.linalg.norm(shirt.vertices[:nv] - centre, axis=1) < 0.05)[0]
    v = shirt.vertices.copy()
    for idx in (patch, patch + nv):
        v[idx] -= normals[vid[idx]] * 0.04
    bad = penetrations(b.vertices, normals, shirt.with_vertices(v), cov)
    assert len(bad) >= 3
    assert np.linalg.norm(b.vertices[cov[bad]] - centre, axis=1).max() < 0.08
