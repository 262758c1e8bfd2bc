"""Stable Diffusion 1.5 + ControlNet-OpenPose as an SDS prior, from local folders only (``diffusers``).

Layout expected (the Hugging Face repositories, downloaded by the user elsewhere):

    $LGS_MI_SD_PATH/            runwayml/stable-diffusion-v1-5: unet/, text_encoder/, tokenizer/, vae/, scheduler/
    $LGS_MI_CONTROLNET_PATH/    lllyasviel/sd-controlnet-openpose: config.json + diffusion_pytorch_model.*
    $LGS_MI_TAESD_PATH/         optional, madebyollin/taesd: config.json + diffusion_pytorch_model.*

Every ``from_pretrained`` call passes ``local_files_only=True``: nothing downloads. As in the recipe (§1.6):
images in [0, 1] are mapped to [−1, 1] and encoded with TAESD when given (``latents · scaling_factor``), else with
the SD VAE's posterior mean × 0.18215; ᾱ from the SD scheduler config (1000 steps); text from SD's CLIP encoder;
the ControlNet runs in guess mode on the conditional half only, conditioning scale 1. The recipe feeds the
ControlNet the *clean* latents (a quirk of GALA's ``sd.py``); ``controlnet_input='clean'`` keeps that,
``'noisy'`` gives the usual diffusers behaviour.
"""
from __future__ import annotations

import os
from pathlib import Path

from .sds import Prior

SD_PARTS = ("unet", "text_encoder", "tokenizer", "scheduler")


def resolve_paths(sd_path: str = "", controlnet_path: str = "", taesd_path: str = "") -> tuple:
    """(sd, controlnet, taesd or None) as Paths, from the arguments or the environment; a clear error otherwise."""
    sd = sd_path or os.environ.get("LGS_MI_SD_PATH", "")
    cn = controlnet_path or os.environ.get("LGS_MI_CONTROLNET_PATH", "")
    ta = taesd_path or os.environ.get("LGS_MI_TAESD_PATH", "")
    if not sd:
        raise FileNotFoundError(
            "Stable Diffusion guidance needs local weights: set guidance.sd_path or LGS_MI_SD_PATH to a folder "
            "holding runwayml/stable-diffusion-v1-5 in the diffusers layout (unet/, text_encoder/, tokenizer/, "
            "vae/, scheduler/). Nothing is downloaded; use guidance.prior=embedded to run offline.")
    sd = Path(sd)
    missing = [p for p in SD_PARTS if not (sd / p).is_dir()]
    if not ta and not (sd / "vae").is_dir():
        missing.append("vae")
    if missing:
        raise FileNotFoundError(f"{sd}: not a Stable Diffusion folder in the diffusers layout (missing "
                                f"{', '.join(p + '/' for p in missing)})")
    if not cn:
        raise FileNotFoundError("ControlNet-OpenPose weights: set guidance.controlnet_path or "
                                "LGS_MI_CONTROLNET_PATH to a folder holding lllyasviel/sd-controlnet-openpose")
    cn = Path(cn)
    if not (cn / "config.json").is_file():
        raise FileNotFoundError(f"{cn}: no config.json; expected a diffusers ControlNetModel folder")
    if ta:
        ta = Path(ta)
        if not (ta / "config.json").is_file():
            raise FileNotFoundError(f"{ta}: no config.json; expected a diffusers AutoencoderTiny (TAESD) folder")
    return sd, cn, (ta or None)


def _load(cls, folder: Path, path: Path, **kw):
    """``cls.from_pretrained(path, **kw)`` with the failure named (a truncated, empty or foreign weights file, an
    unknown config key, another architecture) and, for a model, its weights checked finite."""
    try:
        obj = cls.from_pretrained(path, **kw)
    except Exception as e:    # diffusers / transformers raise OSError, ValueError, RuntimeError, safetensors errors
        raise ValueError(f"{folder}: cannot load the {cls.__name__} ({type(e).__name__}: "
                         f"{str(e).splitlines()[0] if str(e) else ''}); a truncated or foreign weights file, or "
                         f"weights of another architecture") from None
    import torch
    if isinstance(obj, torch.nn.Module):
        bad = [n for n, p in obj.named_parameters() if not bool(torch.isfinite(p).all())]
        if bad:
            raise ValueError(f"{folder}: the {cls.__name__} weights hold NaN/inf ({len(bad)} tensors, e.g. "
                             f"{bad[0]}): the file is damaged")
    return obj


class StableDiffusionPrior(Prior):
    name = "stable-diffusion-1.5+controlnet-openpose"

    def __init__(self, sd_path="", controlnet_path="", taesd_path="", resolution: int = 512, device: str = "cpu",
                 half: bool | None = None, controlnet_input: str = "clean"):
        import torch
        from diffusers import (AutoencoderKL, AutoencoderTiny, ControlNetModel, DDPMScheduler,
                               UNet2DConditionModel)
        from transformers import CLIPTextModel, CLIPTokenizer
        sd, cn, ta = resolve_paths(sd_path, controlnet_path, taesd_path)
        if controlnet_input not in ("clean", "noisy"):
            raise ValueError("controlnet_input must be 'clean' or 'noisy'")
        self.device = torch.device(device)
        half = (self.device.type == "cuda") if half is None else half
        self.dtype = torch.float16 if half else torch.float32
        from diffusers.utils import logging as dlog
        from transformers.utils import logging as tlog
        dlog.set_verbosity_error()      # "accelerate not found" and dtype notices on every load
        tlog.set_verbosity_error()
        tlog.disable_progress_bar()
        kw = dict(local_files_only=True)
        dk = dict(kw, torch_dtype=self.dtype)
        self.tokenizer = _load(CLIPTokenizer, sd / "tokenizer", subfolder="tokenizer", path=sd, **kw)
        self.text_encoder = _load(CLIPTextModel, sd / "text_encoder", subfolder="text_encoder", path=sd, **kw)
        self.unet = _load(UNet2DConditionModel, sd / "unet", subfolder="unet", path=sd, **dk)
        self.controlnet = _load(ControlNetModel, cn, path=cn, **dk)
        if ta is not None:
            self.vae, self.taesd = _load(AutoencoderTiny, ta, path=ta, **dk), True
        else:
            self.vae = _load(AutoencoderKL, sd / "vae", subfolder="vae", path=sd, **dk)
            self.taesd = False
        for m in (self.text_encoder, self.unet, self.controlnet, self.vae):
            m.to(self.device).eval().requires_grad_(False)
        sched = _load(DDPMScheduler, sd / "scheduler", subfolder="scheduler", path=sd, **kw)
        self.alphas_cumprod = sched.alphas_cumprod.to(torch.float32)
        self.resolution = int(resolution)
        self.controlnet_input = controlnet_input
        self.paths = {"sd": str(sd), "controlnet": str(cn), "taesd": str(ta) if ta else ""}

    def describe(self) -> str:
        enc = "TAESD" if self.taesd else "SD VAE"
        return f"{self.name} ({self.paths['sd']}; encoder {enc}; {self.resolution}²)"

    def encode(self, images):
        import torch
        x = (images.to(self.device, self.dtype) * 2 - 1)
        if self.taesd:
            z = self.vae.encode(x).latents
        else:
            z = self.vae.encode(x).latent_dist.mean
        z = z * self.vae.config.scaling_factor
        return z.float() if z.dtype == torch.float16 else z

    def text(self, prompts: list, negative: str):
        import torch
        tok = self.tokenizer
        with torch.no_grad():
            def emb(texts):
                ids = tok(texts, padding="max_length", max_length=tok.model_max_length, truncation=True,
                          return_tensors="pt").input_ids.to(self.device)
                return self.text_encoder(ids)[0].to(self.dtype)
            return {"cond": emb(list(prompts)), "uncond": emb([negative] * len(prompts))}

    def eps(self, x_t, t, text, control, x0=None):
        import torch
        with torch.no_grad():
            xt = x_t.to(self.device, self.dtype)
            tt = t.to(self.device)
            eu = self.unet(xt, tt, encoder_hidden_states=text["uncond"]).sample
            res = {}
            if control is not None:
                cin = xt if (self.controlnet_input == "noisy" or x0 is None) else x0.to(self.device, self.dtype)
                down, mid = self.controlnet(cin, tt, encoder_hidden_states=text["cond"],
                                            controlnet_cond=control.to(self.device, self.dtype),
                                            conditioning_scale=1.0, guess_mode=True, return_dict=False)
                res = {"down_block_additional_residuals": down, "mid_block_additional_residual": mid}
            ec = self.unet(xt, tt, encoder_hidden_states=text["cond"], **res).sample
            return eu.float().cpu(), ec.float().cpu()
