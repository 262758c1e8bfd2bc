"""CLIP score of rendered images against their prompts (the paper's inpainting metric), from local weights only.

The paper reports CLIP score with open_clip's ViT-B-32. open_clip depends on torchvision, which this project does
not take, so the same model is read in the Hugging Face ``transformers`` layout (``CLIPModel`` +
``CLIPTokenizer``, e.g. a folder holding ``laion/CLIP-ViT-B-32-laion2B-s34B-b79K`` or
``openai/clip-vit-base-patch32``) from ``path`` or ``LGS_MI_CLIP_PATH``; nothing downloads. Images are resized
(bicubic, shorter side) and centre-cropped to the model's input size and normalised with the folder's
``preprocessor_config.json`` mean / std (CLIP's when absent), in torch — no image-processor backend needed.

score = 100 · max(cos(image embedding, text embedding), 0), averaged over the images (torchmetrics' CLIPScore).

ImageReward and LPIPS are not provided: both packages need torchvision (ImageReward also its own BLIP code).
"""
from __future__ import annotations

import json
import os
from pathlib import Path

NO_WEIGHTS = "not computed (no weights)"
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


def clip_path(path: str = "") -> Path | None:
    """The CLIP folder from ``path`` or ``LGS_MI_CLIP_PATH``; None when neither is set; a clear error when the
    folder is not a CLIP model."""
    p = path or os.environ.get("LGS_MI_CLIP_PATH", "")
    if not p:
        return None
    p = Path(p)
    if not (p / "config.json").is_file() or not any((p / f).is_file() for f in ("vocab.json", "tokenizer.json")):
        raise FileNotFoundError(f"{p}: not a CLIP model folder in the transformers layout (config.json, weights, "
                                f"vocab.json + merges.txt or tokenizer.json); see lgs_mi/guidance/clip_score.py")
    return p


def model_pixels(images, size: int, mean, std):
    """(N,H,W,3) or (H,W,3) images in [0,1] → (N,3,size,size) model input: bicubic resize of the shorter side to
    ``size``, centre crop, (x − mean) / std (``mean`` / ``std`` as (1,3,1,1) tensors)."""
    import torch
    x = torch.as_tensor(images, dtype=torch.float32)
    if x.ndim == 3:
        x = x[None]
    x = x.permute(0, 3, 1, 2).clamp(0, 1)
    h, w = x.shape[-2:]
    s = size / min(h, w)
    x = torch.nn.functional.interpolate(x, size=(max(size, round(h * s)), max(size, round(w * s))),
                                        mode="bicubic", align_corners=False).clamp(0, 1)
    top, left = (x.shape[-2] - size) // 2, (x.shape[-1] - size) // 2
    return (x[..., top:top + size, left:left + size] - mean) / std


class CLIPScorer:
    def __init__(self, path, device: str = "cpu"):
        import torch
        from transformers import CLIPModel, CLIPTokenizer
        self.path = Path(path)
        self.model = CLIPModel.from_pretrained(self.path, local_files_only=True).to(device).eval()
        self.tokenizer = CLIPTokenizer.from_pretrained(self.path, local_files_only=True)
        self.device = device
        pre = self.path / "preprocessor_config.json"
        cfg = json.loads(pre.read_text()) if pre.is_file() else {}
        self.mean = torch.tensor(cfg.get("image_mean", CLIP_MEAN)).view(1, 3, 1, 1)
        self.std = torch.tensor(cfg.get("image_std", CLIP_STD)).view(1, 3, 1, 1)
        self.size = int(self.model.config.vision_config.image_size)

    def _pixels(self, images):
        return model_pixels(images, self.size, self.mean, self.std).to(self.device)

    def scores(self, images, texts) -> list:
        """Per image: 100 · max(cos, 0) against its text (one text for all, or one per image)."""
        import torch
        texts = [texts] * len(images) if isinstance(texts, str) else list(texts)
        if len(texts) != len(images):
            raise ValueError(f"CLIP score: {len(images)} images but {len(texts)} texts")
        tok = self.tokenizer(texts, padding=True, truncation=True, return_tensors="pt")
        with torch.no_grad():
            fi = self.model.get_image_features(pixel_values=self._pixels(images))
            ft = self.model.get_text_features(input_ids=tok["input_ids"].to(self.device),
                                              attention_mask=tok["attention_mask"].to(self.device))
            fi = getattr(fi, "pooler_output", fi)
            ft = getattr(ft, "pooler_output", ft)
            cos = torch.nn.functional.cosine_similarity(fi, ft, dim=-1)
        return [float(100 * max(c, 0.0)) for c in cos.tolist()]


def clip_score(images, texts, path: str = ""):
    """Mean CLIP score, or :data:`NO_WEIGHTS` when no CLIP folder is configured."""
    p = clip_path(path)
    if p is None:
        return NO_WEIGHTS
    s = CLIPScorer(p).scores(images, texts)
    return float(sum(s) / len(s))
