"""Layer segmentation loss (LayerGS stages 2 and 3, recipe §1.9): the renderer's label image — Σ w over the
surfels of each layer, the render of the layers in constant colours, differentiable — against the label masks.

With label channels l_0 (inner) and l_1 (outer), the masks M_body, M_garment, M_bg (H, W, 1; disjoint) and the
view's coverage a (its alpha; 1 when not given):

    L_seg = mean over all pixels of [ M_body·(|l_0 − a| + |l_1|) + M_garment·(|l_0| + |l_1 − a|)
                                      + M_bg·|l_0 + l_1 − a| ] / 2

With a = 1 on the subject and 0 off it this is the recipe's loss (labels are weights, so |l_0 + l_1| = |l_0| + |l_1|).
The coverage matters only on the silhouette's anti-aliased rim: a pixel labelled body or garment there is partly
background (its alpha 0.72 on average on the 128² datasets), one labelled background partly subject (0.28), and hard
targets pull the layer's alpha to 1 and 0 across the rim against the photometric term.

Pixels in no mask (the band between the dilated garment and the body) are left free. The mean runs over every
pixel, as the recipe's ``.mean()`` of masked images; label channels beyond the first two (dummy layers) are
ignored.
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi


def segmentation(labels, body, garment, background, coverage=None):
    """``labels`` (H, W, L ≥ 2) from a render; masks and ``coverage`` (H, W, 1) tensors. Returns a Float."""
    H, W, L = labels.shape
    if L < 2:
        raise ValueError(f"segmentation: the label image needs >= 2 channels (inner, outer), got {L}")
    for name, m in (("body", body), ("garment", garment), ("background", background), ("coverage", coverage)):
        if m is not None and tuple(m.shape) != (H, W, 1):
            raise ValueError(f"segmentation: mask {name} must have shape ({H}, {W}, 1), got {tuple(m.shape)}")
    j = dr.arange(mi.UInt32, H * W)
    l0 = dr.gather(mi.Float, labels.array, j * L)
    l1 = dr.gather(mi.Float, labels.array, j * L + 1)
    mb, mg, mo = body.array, garment.array, background.array
    a = coverage.array if coverage is not None else mb + mg
    per_pixel = mb * (dr.abs(l0 - a) + dr.abs(l1)) + mg * (dr.abs(l0) + dr.abs(l1 - a)) + mo * dr.abs(l0 + l1 - a)
    return dr.mean(0.5 * per_pixel)


def hidden_coverage(labels, mask):
    """Mean over ``mask`` of (1 − l_0), l_0 the first (inner) label channel of a render: the inner layer covers
    those pixels (stage 2, inside the garment mask, on the inner ∪ dummy render)."""
    H, W, L = labels.shape
    if tuple(mask.shape) != (H, W, 1):
        raise ValueError(f"hidden_coverage: mask must have shape ({H}, {W}, 1), got {tuple(mask.shape)}")
    j = dr.arange(mi.UInt32, H * W)
    l0 = dr.gather(mi.Float, labels.array, j * L)
    m = mask.array
    return dr.sum(m * (1.0 - l0)) / dr.maximum(dr.sum(m), 1e-12)
