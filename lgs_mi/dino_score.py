"""DINO similarity of rendered images to reference images (the try-on metric of VTON360 and the paper's try-on
table: LayerGS 0.506, VTON360 0.455), from local weights only.

A DINOv2 model in the Hugging Face ``transformers`` layout (``Dinov2Model``, e.g. a folder holding
``facebook/dinov2-base``) from ``path`` or ``LGS_MI_DINO_PATH``; nothing downloads. Each image is resized (bicubic,
shorter side) and centre-cropped to the folder's ``crop_size`` (224 when absent) and normalised with its
``image_mean`` / ``image_std`` (ImageNet's when absent), exactly as the CLIP score prepares its images.

similarity = cos(CLS embedding of the render, CLS embedding of its reference), averaged over the pairs. Which
reference: here every render is compared with the ground-truth render of the same camera (the generator's
scan), a stricter pairing than VTON360's one reference photo for all views, so the numbers are not the paper's.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

from .guidance.clip_score import NO_WEIGHTS, model_pixels

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def dino_path(path: str = "") -> Path | None:
    p = path or os.environ.get("LGS_MI_DINO_PATH", "")
    if not p:
        return None
    p = Path(p)
    if not (p / "config.json").is_file():
        raise FileNotFoundError(f"{p}: not a DINOv2 model folder in the transformers layout (config.json and "
                                f"weights); see lgs_mi/dino_score.py")
    return p


class DinoScorer:
    def __init__(self, path, device: str = "cpu"):
        import torch
        from transformers import Dinov2Model
        self.path = Path(path)
        self.model = Dinov2Model.from_pretrained(self.path, local_files_only=True).to(device).eval()
        pre = self.path / "preprocessor_config.json"
        cfg = json.loads(pre.read_text()) if pre.is_file() else {}
        crop = cfg.get("crop_size", 224)
        self.size = int(crop["height"] if isinstance(crop, dict) else crop)
        self.mean = torch.tensor(cfg.get("image_mean", IMAGENET_MEAN)).view(1, 3, 1, 1)
        self.std = torch.tensor(cfg.get("image_std", IMAGENET_STD)).view(1, 3, 1, 1)
        self.device = device

    def embed(self, images):
        import torch
        with torch.no_grad():
            x = model_pixels(images, self.size, self.mean, self.std).to(self.device)
            return self.model(pixel_values=x).pooler_output

    def similarities(self, images, references) -> list:
        import torch
        if len(images) != len(references):
            raise ValueError(f"DINO similarity: {len(images)} images but {len(references)} references")
        return torch.nn.functional.cosine_similarity(self.embed(images), self.embed(references), dim=-1).tolist()


def dino_similarity(images, references, path: str = ""):
    """Mean DINO similarity, or :data:`NO_WEIGHTS` when no DINOv2 folder is configured."""
    p = dino_path(path)
    if p is None:
        return NO_WEIGHTS
    s = DinoScorer(p).similarities(images, references)
    return float(sum(s) / len(s))
