"""The renderer cross-check (Dr.Jit vs torch reference vs finite differences), one seed per family.

Tolerances are those of ``lgs-mi validate renderer`` (validation/crosscheck.py TOL): forward max abs error
≤ 1e-4 (float32 against float64 at metre-scale depths), gradient relative L2 ≤ 1e-3 against the reference,
reference against central differences ≤ 1e-4 (float64, h = 1e-6).
"""
import pytest

from lgs_mi_validation import crosscheck
from lgs_mi_validation.scenes import FAMILIES


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_family_agrees_with_reference_and_finite_differences(family):
    r = crosscheck.run_scene(FAMILIES[family](0), fd_coords=4, seed=0)
    ok = crosscheck.check_result(r)
    assert all(ok.values()), (ok, r["forward"], r["grad_vs_reference"], r["reference_vs_fd"], r["drjit_vs_fd"],
                              r["extra"])
    assert r["fd_used"] >= 10


def test_forward_tolerance_catches_a_small_colour_error():
    """The check can fail: a 0.1 % colour error is far above the 1e-4 forward tolerance."""
    import torch

    from lgs_mi_validation.reference import render_reference
    sc = FAMILIES["random_cloud"](0)
    p = crosscheck._concat_parts(sc.parts)
    P = {g: torch.tensor(p[g]) for g in ("means", "quats", "log_scales", "opacity_logits", "sh")}
    a = render_reference(P, p["layers"], sc.camera)
    P2 = dict(P)
    P2["sh"] = P["sh"] * 1.001
    b = render_reference(P2, p["layers"], sc.camera)
    assert (a["rgb"] - b["rgb"]).abs().max() > 1e-4
