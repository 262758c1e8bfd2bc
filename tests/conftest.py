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
