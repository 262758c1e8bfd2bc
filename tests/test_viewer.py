"""The browser viewer (``lgs-mi view RUN``) and the run report, in a real headless browser: Debian's chromium,
driven by playwright (no browser download), WebGL through chromium's software rasteriser (SwiftShader; these
machines have no GPU)."""
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest

@pytest.fixture(scope="module")
def tiny_run(tiny_dataset, tmp_path_factory):
    from lgs_mi.cli import main
    run = tmp_path_factory.mktemp("viewer") / "run"
    assert main(["train", "stage1", "--data", str(tiny_dataset), "-o", str(run), "--preset", "quick", "--set",
                 "iterations=60", "surfels=2500", "eval_every=60", "checkpoint_every=60", "eval_views=2",
                 "grid_resolution=24"]) == 0
    return run


def _until(fn, timeout: float = 60.0):
    """Poll ``fn`` until it returns something truthy (software WebGL on 2 busy cores can be slow); its last value."""
    t0 = time.time()
    while True:
        r = fn()
        if r or time.time() - t0 > timeout:
            return r
        time.sleep(0.25)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_splats_are_the_surfels_as_flat_gaussians():
    from lgs_mi.geometry import quat_matrix
    from lgs_mi.viewer import FLAT, SH_C0, splats
    rng = np.random.default_rng(0)
    n = 50
    d = {"means": rng.normal(size=(n, 3)), "quats": rng.normal(size=(n, 4)), "log_scales": rng.normal(-4, 0.5, (n, 2)),
         "opacity_logits": rng.normal(size=n), "sh": rng.normal(size=(n, 1, 3))}
    g = splats(d)
    R = quat_matrix(d["quats"])
    s = np.exp(d["log_scales"])
    for i in range(n):
        w, v = np.linalg.eigh(g.covariances[i].astype(np.float64))
        # the flattest axis is the surfel normal with σ = 1 % of the smaller scale; the others its two scales
        assert abs(abs(v[:, 0] @ R[i][:, 2]) - 1) < 1e-3
        np.testing.assert_allclose(np.sqrt(w), np.sort([FLAT * s[i].min(), *s[i]]), rtol=1e-2)   # float32
    np.testing.assert_allclose(g.rgbs, np.clip(SH_C0 * d["sh"][:, 0] + 0.5, 0, 1), rtol=1e-6)
    np.testing.assert_allclose(g.opacities[:, 0], 1 / (1 + np.exp(-d["opacity_logits"])), rtol=1e-6)


class _Seen:
    """The viewer ``v`` in a chromium page, looking from a fixed camera: ``render()`` is the client's RGBA picture,
    ``ref`` the Dr.Jit alpha > 0.5 of the surfel PLY ``ref_ply`` from the same camera."""

    def __init__(self, v, browser, ref_ply, fov: float = 40.0, H: int = 240):
        from lgs_mi.geometry import rotmat_to_quat
        from lgs_mi.render import Camera, RenderOptions, render
        from lgs_mi.surfels import SurfelCloud
        self.page = browser.new_page(viewport={"width": 480, "height": 480})
        self.errors = []
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))
        self.page.goto(v.url)
        assert _until(lambda: v.server.get_clients()), "the browser never connected to the viewer"
        self.client = next(iter(v.server.get_clients().values()))
        self.client.camera.fov = float(np.radians(fov))
        assert _until(lambda: abs(self.client.camera.fov - np.radians(fov)) < 1e-6)
        self.H, self.W = H, int(round(H * self.client.camera.aspect))     # the client renders at its own aspect
        cam = Camera.look_at(np.array([0.9, -2.6, 0.6]), [0, 0, 0.0], width=self.W, height=H, fov_y_deg=fov)
        self.kw = dict(wxyz=tuple(rotmat_to_quat(cam.c2w[:3, :3]).reshape(4)), position=tuple(cam.center),
                       transport_format="png")
        out = render([SurfelCloud.load_ply(ref_ply)], cam, RenderOptions(K=64, background=(1, 1, 1)))
        self.ref = out.numpy("alpha")[..., 0] > 0.5

    def silhouette(self):
        return self.client.get_render(self.H, self.W, **self.kw)[..., 3] > 127

    def iou(self) -> float:
        """Polled until it reaches 0.9: the client draws asynchronously (splats upload, then sort)."""
        def now():
            sil = self.silhouette()
            return (self.ref & sil).sum() / max((self.ref | sil).sum(), 1)
        _until(lambda: now() >= 0.9, 60)
        return float(now())


def test_the_viewer_shows_the_run_as_the_renderer_does(tiny_run, browser):
    """``lgs-mi view RUN`` in chromium: the client connects, its picture from a training camera has the subject's
    silhouette of the Dr.Jit render from that camera (IoU ≥ 0.9), and the layer checkbox changes the picture."""
    from lgs_mi.viewer import open_viewer
    v = open_viewer(tiny_run, port=_free_port())
    try:
        v.pose.value = "captured"
        v.refresh()
        seen = _Seen(v, browser, tiny_run / "surfels_posed.ply")
        iou = seen.iou()
        print(f"viewer silhouette IoU against the Dr.Jit render: {iou:.3f} ({seen.W}x{seen.H})")
        assert seen.ref.sum() > 500 and iou >= 0.9, iou
        sil = seen.silhouette()
        box = next(iter(v.layer_boxes.values()))
        box.value = False
        gone = _until(lambda: seen.silhouette().sum() < 0.01 * sil.sum(), 30)
        assert gone, "unticking the layer did not remove it"
        box.value = True
        back = _until(lambda: (seen.silhouette() == sil).mean() > 0.99, 30)
        assert back, "ticking the layer did not bring it back"
        assert not seen.errors, seen.errors
        seen.page.close()
    finally:
        v.stop()


def test_the_viewer_opens_a_3dgs_export_as_the_renderer_draws_the_run(tiny_run, browser, tmp_path):
    """``lgs-mi view FILE.ply`` on the run's 3DGS export, decoded by the 3DGS rules alone: the same silhouette as
    the Dr.Jit render of the run's surfels (IoU ≥ 0.9)."""
    from lgs_mi.export import export_run
    from lgs_mi.viewer import open_viewer
    f = export_run(tiny_run, "3dgs", tmp_path / "splats.ply", pose="posed")
    v = open_viewer(f, port=_free_port())
    try:
        assert list(v.scene.poses) == ["file"] and list(v.scene.poses["file"]) == ["splats"]
        seen = _Seen(v, browser, tiny_run / "surfels_posed.ply")
        iou = seen.iou()
        print(f"3DGS export in the viewer, silhouette IoU against the Dr.Jit render: {iou:.3f}")
        assert seen.ref.sum() > 500 and iou >= 0.9, iou
        assert not seen.errors, seen.errors
        seen.page.close()
    finally:
        v.stop()


GSPLAT_JS = Path(__file__).resolve().parents[1] / ".cache/js/node_modules/gsplat/dist/index.es.js"   # .ci/setup.sh


def _gsplat_page(W: int, H: int, fx: float, position, xyzw) -> str:
    """A page that loads ``/splats.ply`` with gsplat.js (its own PLY reader and WebGL2 splat renderer, no viser, no
    lgs-mi code) and draws it every frame from an OpenCV camera (x right, y down, z forward: gsplat.js's view
    matrix is [R^T | -R^T c] with the projection's y flipped); ``window.shot`` is the canvas as a PNG with alpha."""
    return f"""<!doctype html><html><body style="margin:0">
<canvas id=c style="width:{W}px;height:{H}px;display:block"></canvas>
<script type=module>
import * as SPLAT from "/gsplat.js";
const canvas = document.getElementById("c");
const renderer = new SPLAT.WebGLRenderer(canvas, []);     // no fade-in pass
const scene = new SPLAT.Scene();
const camera = new SPLAT.Camera();
camera.data.fx = {fx}; camera.data.fy = {fx};
camera.position = new SPLAT.Vector3({position[0]}, {position[1]}, {position[2]});
camera.rotation = new SPLAT.Quaternion({xyzw[0]}, {xyzw[1]}, {xyzw[2]}, {xyzw[3]});
await SPLAT.PLYLoader.LoadAsync("/splats.ply", scene);
window.drawn = 0;
const loop = () => {{
  renderer.render(scene, camera);
  window.shot = canvas.toDataURL("image/png"); window.drawn++;
  requestAnimationFrame(loop);
}};
requestAnimationFrame(loop);
</script></body></html>"""


def test_a_3dgs_export_opens_in_gsplat_js_as_the_renderer_draws_the_run(tiny_run, browser, tmp_path):
    """A second, independent splat reader: gsplat.js (npm) opens the run's 3DGS export in chromium and draws, from
    a camera, the silhouette of the Dr.Jit render of the run's surfels (IoU ≥ 0.9) in their colours (gsplat.js draws
    the SH DC term alone, so the reference does too; flat Gaussians with the
    3DGS screen-space blur and 8-bit colour are not the ray-traced disks: ≥ 24 dB where both cover the pixel)."""
    from lgs_mi.export import export_run
    from lgs_mi.geometry import rotmat_to_quat
    from lgs_mi.ply import read_surfel_ply, write_surfel_ply
    from lgs_mi.render import Camera, RenderOptions, render
    from lgs_mi.surfels import SurfelCloud
    assert GSPLAT_JS.is_file(), f"{GSPLAT_JS} is missing: run bash .ci/setup.sh"
    # the run's surfels made opaque (0.98) and 25 % smaller: a rasteriser sorting whole splats by their centres
    # blends the tiny run's translucent, overlapping surfels in another order than a per-ray sort (18.9 dB),
    # which says nothing about the file
    d = read_surfel_ply(tiny_run / "surfels_posed.ply")
    d.update(opacity_logits=np.full_like(d["opacity_logits"], 4.0), log_scales=d["log_scales"] + np.log(0.75))
    write_surfel_ply(tmp_path / "opaque.ply", d)
    ply = export_run(tmp_path / "opaque.ply", "3dgs", tmp_path / "splats.ply")
    W = H = 240
    fov = 40.0
    cam = Camera.look_at(np.array([0.9, -2.6, 0.6]), [0, 0, 0.0], width=W, height=H, fov_y_deg=fov)
    dc = SurfelCloud.from_numpy(d["means"], d["quats"], d["log_scales"], d["opacity_logits"], d["sh"][:, :1])
    out = render([dc], cam, RenderOptions(K=64, background=(1, 1, 1)))    # gsplat.js draws the DC term alone
    ref, ref_rgb = out.numpy("alpha")[..., 0] > 0.5, out.numpy("rgb")
    w, x, y, z = rotmat_to_quat(cam.c2w[:3, :3]).reshape(4)
    files = {"/": (_gsplat_page(W, H, 0.5 * H / np.tan(np.radians(fov) / 2), cam.center, (x, y, z, w)).encode(),
                   "text/html"),
             "/gsplat.js": (GSPLAT_JS.read_bytes(), "text/javascript"),
             "/splats.ply": (ply.read_bytes(), "application/octet-stream"),
             "/favicon.ico": (b"", "image/x-icon")}
    page = browser.new_page(viewport={"width": W, "height": H})
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)

    def serve(route):       # the page, gsplat.js and the export; anything else is a 404 (and a console error)
        body, kind = files.get(route.request.url.removeprefix("http://lgs-mi.test"), (b"", None))
        route.fulfill(status=200 if kind else 404, body=body, headers={"content-type": kind or "text/plain"})
    page.route("http://lgs-mi.test/**", serve)
    try:
        _gsplat_check(page, errors, ref, ref_rgb)
    finally:
        page.close()


def _gsplat_check(page, errors, ref, ref_rgb):
    import base64
    import io

    from PIL import Image
    page.goto("http://lgs-mi.test/")

    def shot():
        if page.evaluate("window.drawn || 0") < 3:        # the sort worker's first order arrives after a frame
            return None
        data = page.evaluate("window.shot").split(",", 1)[1]
        return np.asarray(Image.open(io.BytesIO(base64.b64decode(data))).convert("RGBA"), np.float64) / 255

    def iou(img):
        sil = img[..., 3] > 0.5
        return (sil & ref).sum() / max((sil | ref).sum(), 1)
    last = {}

    def good():
        last["img"] = shot()
        return last["img"] is not None and iou(last["img"]) >= 0.9
    _until(good, 90)
    img = last["img"]
    assert img is not None and not errors, errors
    rgb = img[..., :3] + (1 - img[..., 3:])            # premultiplied colour over white, as the Dr.Jit render
    both = (img[..., 3] > 0.5) & ref
    psnr = -10 * np.log10(((rgb - ref_rgb)[both] ** 2).mean())
    print(f"gsplat.js on the 3DGS export: silhouette IoU {iou(img):.3f}, PSNR inside {psnr:.2f} dB")
    assert ref.sum() > 500 and iou(img) >= 0.9, iou(img)
    assert psnr >= 24, psnr


def test_the_run_report_opens_with_every_image_and_no_console_error(tiny_run, browser):
    page = browser.new_page()
    problems = []
    page.on("console", lambda m: problems.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: problems.append(str(e)))
    page.goto((tiny_run / "report.html").resolve().as_uri())
    page.wait_for_load_state("load")
    imgs = page.eval_on_selector_all("img", "els => els.map(e => [e.getAttribute('src'), e.naturalWidth])")
    assert len(imgs) >= 3
    missing = [s for s, w in imgs if not w]
    assert not missing and not problems, (missing, problems)
    assert f"lgs-mi view {tiny_run}" in page.content()
    page.close()


def test_the_view_command_serves_until_stopped(tiny_run, tmp_path):
    """The real command: ``lgs-mi view RUN --port P`` prints the address and serves the viewer's page."""
    import subprocess
    import sys
    import urllib.request
    port = _free_port()
    p = subprocess.Popen([sys.executable, "-m", "lgs_mi.cli", "view", str(tiny_run), "--port", str(port)],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         cwd=Path(__file__).resolve().parents[1])
    try:
        lines = []
        reader = threading.Thread(target=lambda: lines.extend(iter(p.stdout.readline, "")), daemon=True)
        reader.start()
        t0 = time.time()
        while not any(f":{port}" in ln for ln in lines) and time.time() - t0 < 120 and p.poll() is None:
            time.sleep(0.2)
        assert any(f"http://127.0.0.1:{port}" in ln for ln in lines), lines
        page = urllib.request.urlopen(f"http://127.0.0.1:{port}", timeout=30).read().decode()
        assert "<title>Viser</title>" in page
    finally:
        p.terminate()
        p.wait(timeout=30)


def test_a_3dgs_export_read_back_by_plyfile_is_what_the_viewer_draws(tiny_run, tmp_path):
    """The 3DGS export, read back with plyfile and decoded by the 3DGS rules alone (exp scales, sigmoid opacity,
    normalised w x y z quaternion, RGB = SH_C0 · f_dc + 0.5), gives the Gaussians the viewer draws."""
    from plyfile import PlyData

    from lgs_mi.export import export_run
    from lgs_mi.ply import read_surfel_ply
    from lgs_mi.viewer import splats
    out = export_run(tiny_run, "3dgs", tmp_path / "s.ply", pose="posed")
    v = PlyData.read(str(out))["vertex"].data
    q = np.stack([v[f"rot_{i}"] for i in range(4)], 1).astype(np.float64)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    R = np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], 1),
                  np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], 1),
                  np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], 1)], 1)
    S = np.exp(np.stack([v[f"scale_{i}"] for i in range(3)], 1).astype(np.float64))
    cov = np.einsum("nij,nj,nkj->nik", R, S ** 2, R)
    g = splats(read_surfel_ply(tiny_run / "surfels_posed.ply"))
    np.testing.assert_allclose(np.stack([v["x"], v["y"], v["z"]], 1), g.centers, rtol=1e-6, atol=1e-7)
    scale = np.abs(cov).max(axis=(1, 2), keepdims=True)
    np.testing.assert_allclose(cov / scale, g.covariances / scale, atol=1e-4)
    np.testing.assert_allclose(1 / (1 + np.exp(-v["opacity"])), g.opacities[:, 0], rtol=1e-5)
    np.testing.assert_allclose(np.clip(0.28209479177387814 * np.stack([v[f"f_dc_{i}"] for i in range(3)], 1) + 0.5,
                                       0, 1), g.rgbs, atol=1e-6)
    from lgs_mi.viewer import gaussians_ply
    h = gaussians_ply(out)        # what ``lgs-mi view FILE.ply`` draws: the same Gaussians
    np.testing.assert_allclose(h.centers, g.centers, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(h.covariances / scale, g.covariances / scale, atol=1e-4)
    np.testing.assert_allclose(h.opacities, g.opacities, rtol=1e-5)
    np.testing.assert_allclose(h.rgbs, g.rgbs, atol=1e-6)
