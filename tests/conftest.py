import os
from pathlib import Path

import pytest

os.environ.setdefault("LGS_MI_VARIANT", "llvm_ad_rgb")


@pytest.fixture(scope="session", autouse=True)
def _backend():
    from lgs_mi import backend
    backend.init()


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """scenes/tiny.yaml rendered at 48² (2 elevations × 6 azimuths), shared by the training and decomposition tests."""
    from lgs_mi.dataset.rig import RigConfig
    from lgs_mi.dataset.writer import write_dataset
    from lgs_mi.scan.layered import build_scan, load_spec
    out = tmp_path_factory.mktemp("data") / "tiny"
    scan = build_scan(load_spec(Path(__file__).resolve().parents[1] / "scenes" / "tiny.yaml"), texture_size=256)
    write_dataset(scan, out, RigConfig(resolution=48, elevations_deg=(0.0, 20.0), azimuths=6), progress=False)
    return out


def decompose_overrides(iterations=16):
    """The tiny decomposition's settings (16 iterations per stage, no prior): for test_decompose and test_batch."""
    ov = []
    for s in ("stage1", "stage2", "stage3"):
        ov += [f"{s}.iterations={iterations}", f"{s}.eval_every={iterations}", f"{s}.checkpoint_every=8",
               f"{s}.eval_views=2", f"{s}.grid_resolution=48", f"{s}.guidance.prior=none", f"{s}.surfels=1200",
               f"{s}.loss.distortion_from=4", f"{s}.loss.normal_from=6"]
    return ov + ["stage1.lr.sh=0.02", "stage3.prune_every=5", "stage3.prune_from=5", "stage3.dummy_normal_from=4",
                 "mesh_resolution=64"]


@pytest.fixture(scope="session")
def decomposed(tiny_dataset, tmp_path_factory):
    from lgs_mi.pipeline.decompose import decompose_config, run_decompose
    run = tmp_path_factory.mktemp("dec") / "run"
    with one_thread():
        m = run_decompose(tiny_dataset, run, decompose_config("quick", decompose_overrides()),
                          progress=lambda *a: None, bars=False)
    return run, m


class one_thread:
    """One Dr.Jit thread (the tests that compare runs bit for bit also hold with float atomics,
    ``RenderOptions.deterministic=False``, at one thread)."""

    def __enter__(self):
        import drjit as dr
        self.n = dr.thread_count()
        dr.set_thread_count(1)

    def __exit__(self, *exc):
        import drjit as dr
        dr.set_thread_count(self.n)


CHROMIUM = "/usr/bin/chromium"      # Debian's, installed by .ci/setup.sh: no browser download
ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-sandbox"]   # software WebGL (no GPU)


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright
    assert Path(CHROMIUM).is_file(), "Debian's chromium is missing: run bash .ci/setup.sh"
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield b
        b.close()
