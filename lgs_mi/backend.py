"""Variant choice, LLVM check and thread count for Mitsuba 3 / Dr.Jit.

``init()`` is idempotent and is called by every module that needs Dr.Jit types. The variant is chosen, in
order, from the ``variant`` argument, the ``LGS_MI_VARIANT`` environment variable, or ``llvm_ad_rgb``.

Dr.Jit's llvm backend needs LLVM >= 17: Debian 12's default libLLVM 14/15 abort while compiling ordinary
kernels (``LLVM ERROR: Cannot select: f32 = fminimum``). ``init()`` reads the version Dr.Jit loaded and stops
with a message naming the fix when it is older.
"""
from __future__ import annotations

import contextlib
import os

SUPPORTED_VARIANTS = ("llvm_ad_rgb", "cuda_ad_rgb")
MIN_LLVM = (17, 0, 0)

_state: dict = {"variant": None}


class BackendError(RuntimeError):
    """The requested Mitsuba / Dr.Jit backend cannot run on this machine."""


LLVM_FIX = (
    "Dr.Jit's llvm backend needs LLVM >= 17 (Debian 12's default libLLVM 14/15 crash while compiling kernels).\n"
    "Fix: install it with `apt-get install libllvm19` (or run `bash .ci/setup.sh`), or point\n"
    "DRJIT_LIBLLVM_PATH at a libLLVM.so of version 17 or newer."
)


def check_llvm_version(version) -> None:
    """Raise BackendError when the LLVM version tuple is older than 17 (or unknown)."""
    if version is None or tuple(version)[:1] == (0,):
        raise BackendError("Dr.Jit could not load any LLVM library.\n" + LLVM_FIX)
    if tuple(version) < MIN_LLVM:
        v = ".".join(str(x) for x in version)
        raise BackendError(f"Dr.Jit loaded LLVM {v}, which is too old.\n" + LLVM_FIX)


def init(variant: str | None = None, threads: int | None = None) -> str:
    """Select the Mitsuba variant (once per process), check LLVM, set the Dr.Jit thread count.

    Returns the active variant name. Asking for a different variant after one was set raises, because
    Dr.Jit arrays of two backends cannot be mixed in one process.
    """
    requested = variant or os.environ.get("LGS_MI_VARIANT") or "llvm_ad_rgb"
    if requested not in SUPPORTED_VARIANTS:
        raise BackendError(f"variant {requested!r} is not supported; choose one of {SUPPORTED_VARIANTS}")
    if _state["variant"] is not None:
        if variant is not None and variant != _state["variant"]:
            raise BackendError(
                f"variant already set to {_state['variant']!r} in this process; cannot switch to {variant!r}")
        if threads is not None:   # LGS_MI_THREADS applies once, at the first init (not again at every render)
            _apply_threads(threads)
        return _state["variant"]

    import drjit as dr
    import mitsuba as mi

    if requested.startswith("llvm"):
        if not dr.has_backend(dr.JitBackend.LLVM):
            check_llvm_version(_loaded_llvm_version())
            raise BackendError("Dr.Jit's llvm backend is unavailable.\n" + LLVM_FIX)
        check_llvm_version(_loaded_llvm_version())
    else:
        if not dr.has_backend(dr.JitBackend.CUDA):
            raise BackendError(
                "variant cuda_ad_rgb was requested but Dr.Jit found no CUDA device: it needs an NVIDIA driver "
                ">= R535 (not 565-569) with libcuda.so and libnvoptix.so.1 on the loader path "
                "(DRJIT_LIBCUDA_PATH / DRJIT_LIBOPTIX_PATH override them).")
    mi.set_variant(requested)
    _state["variant"] = requested
    _apply_threads(threads)
    return requested


def _loaded_llvm_version():
    import drjit as dr
    try:
        return tuple(dr.detail.llvm_version())
    except Exception:  # pragma: no cover - only when the backend failed to load at all
        return None


def _apply_threads(threads: int | None) -> None:
    n = threads if threads is not None else os.environ.get("LGS_MI_THREADS")
    if n is None:
        return
    import drjit as dr
    n = int(n)
    if n < 1:
        raise BackendError(f"thread count must be >= 1, got {n}")
    dr.set_thread_count(n)


def variant() -> str:
    """The active variant (initialising the default one if none was chosen yet)."""
    return init()


def is_cuda() -> bool:
    return variant().startswith("cuda")


@contextlib.contextmanager
def one_torch_thread():
    """Run torch on one intra-op thread, whatever the machine's cores or a batch task's CPUs, so that results do
    not depend on the thread count: oneDNN's convolutions (the embedded prior) block their float sums by it, and
    at 1 and at 2 threads the same input gave other last bits (SDS then steered the run elsewhere; 69 against
    59 ms per batch-1 forward on 2 cores); Anny's float32 body vertices differed in the last bit the same way on an
    AVX-512 machine (a scan, its dataset and every run on it then depended on it; a body takes about 60 ms)."""
    import torch
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)
