"""lgs-mi: layered 2D Gaussian surfels on Mitsuba 3 / Dr.Jit.

Import order matters: ``lgs_mi.backend.init()`` selects the Mitsuba variant (llvm_ad_rgb by default,
cuda_ad_rgb on request) and checks the LLVM library Dr.Jit loaded. Modules that need Dr.Jit types call it.
"""

__version__ = "0.1.0"
