"""Losses in Dr.Jit on ``mi.TensorXf`` images of shape (H, W, C); every loss takes an optional (H, W, 1) mask
and averages over the masked pixels (weights in [0, 1] allowed)."""
from .geometry import depth_distortion, normal_consistency, normals_from_depth
from .image import dssim, l1, ssim_map
from .segmentation import hidden_coverage, segmentation

__all__ = ["l1", "dssim", "ssim_map", "depth_distortion", "normal_consistency", "normals_from_depth", "segmentation", "hidden_coverage"]
