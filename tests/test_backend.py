import pytest

from lgs_mi import backend


def test_old_llvm_is_refused_with_the_fix():
    with pytest.raises(backend.BackendError) as e:
        backend.check_llvm_version((15, 0, 6))
    assert "libllvm19" in str(e.value) and "15.0.6" in str(e.value)
    with pytest.raises(backend.BackendError):
        backend.check_llvm_version(None)


def test_recent_llvm_is_accepted():
    backend.check_llvm_version((17, 0, 0))
    backend.check_llvm_version((19, 1, 7))


def test_variant_is_llvm_and_loaded_llvm_is_recent():
    import drjit as dr
    assert backend.init() == "llvm_ad_rgb"
    assert tuple(dr.detail.llvm_version()) >= (17, 0, 0)


def test_unknown_variant_and_switch_are_refused():
    with pytest.raises(backend.BackendError):
        backend.init("scalar_rgb")
    with pytest.raises(backend.BackendError):
        backend.init("cuda_ad_rgb")  # a different variant than the one already active


def test_thread_count(monkeypatch):
    import drjit as dr
    n = dr.thread_count()
    backend.init(threads=1)
    assert dr.thread_count() == 1
    backend.init(threads=n)
    with pytest.raises(backend.BackendError):
        backend.init(threads=0)
