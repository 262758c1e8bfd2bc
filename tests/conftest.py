import os

import pytest

os.environ.setdefault("LGS_MI_VARIANT", "llvm_ad_rgb")


@pytest.fixture(scope="session", autouse=True)
def _backend():
    from lgs_mi import backend
    backend.init()
