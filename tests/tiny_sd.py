"""Tiny randomly initialised Stable Diffusion + ControlNet + TAESD folders, in the diffusers layout, for tests.

The same classes as the real models (UNet2DConditionModel, ControlNetModel, CLIPTextModel with a CLIPTokenizer,
AutoencoderKL, AutoencoderTiny, the SD scheduler config), a few thousand parameters each, written with
``save_pretrained`` so the loader under test reads them exactly as it would read the real weights. Latents are
1/8 of the image size, as SD's.
"""
from __future__ import annotations

import json
import string
from pathlib import Path


def _tokenizer(out: Path, max_len: int = 16):
    from transformers import CLIPTokenizer
    out.mkdir(parents=True, exist_ok=True)
    chars = list(string.ascii_lowercase + string.digits + ",.-'")
    vocab = {}
    for tok in ["<|startoftext|>", "<|endoftext|>"] + chars + [c + "</w>" for c in chars]:
        vocab.setdefault(tok, len(vocab))
    (out / "vocab.json").write_text(json.dumps(vocab))
    (out / "merges.txt").write_text("#version: 0.2\n")
    tok = CLIPTokenizer(str(out / "vocab.json"), str(out / "merges.txt"), model_max_length=max_len)
    tok.save_pretrained(out)
    return len(vocab)


def make_tiny_sd(root, seed: int = 0, taesd: bool = True) -> dict:
    """Write tiny SD / ControlNet / TAESD folders under ``root``; returns their paths."""
    import torch
    from diffusers import AutoencoderKL, AutoencoderTiny, ControlNetModel, DDPMScheduler, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel
    root = Path(root)
    sd, cn, ta = root / "sd", root / "controlnet", root / "taesd"
    torch.manual_seed(seed)
    n_vocab = _tokenizer(sd / "tokenizer")
    CLIPTextModel(CLIPTextConfig(vocab_size=n_vocab, hidden_size=32, intermediate_size=37, num_hidden_layers=2,
                                 num_attention_heads=4, max_position_embeddings=16, bos_token_id=0,
                                 eos_token_id=1, pad_token_id=1)).save_pretrained(sd / "text_encoder")
    unet_kw = dict(block_out_channels=(16, 32), layers_per_block=1, cross_attention_dim=32, attention_head_dim=4,
                   norm_num_groups=8, down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"))
    unet = UNet2DConditionModel(sample_size=8, in_channels=4, out_channels=4,
                                up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"), **unet_kw)
    unet.save_pretrained(sd / "unet")
    control = ControlNetModel(in_channels=4, conditioning_embedding_out_channels=(8, 8, 8, 16), **unet_kw)
    with torch.no_grad():     # its zero convolutions start at 0 (no effect); a trained one has weights there
        for p in list(control.controlnet_down_blocks.parameters()) + list(control.controlnet_mid_block.parameters()):
            p.normal_(0, 0.05)
    control.save_pretrained(cn)
    AutoencoderKL(in_channels=3, out_channels=3, latent_channels=4, block_out_channels=(8, 8, 8, 8),
                  down_block_types=("DownEncoderBlock2D",) * 4, up_block_types=("UpDecoderBlock2D",) * 4,
                  layers_per_block=1, norm_num_groups=4, sample_size=64).save_pretrained(sd / "vae")
    DDPMScheduler(num_train_timesteps=1000, beta_start=0.00085, beta_end=0.012,
                  beta_schedule="scaled_linear").save_pretrained(sd / "scheduler")
    paths = {"sd_path": str(sd), "controlnet_path": str(cn), "taesd_path": ""}
    if taesd:
        AutoencoderTiny(encoder_block_out_channels=(8, 8, 8, 8), decoder_block_out_channels=(8, 8, 8, 8),
                        num_encoder_blocks=(1, 1, 1, 1), num_decoder_blocks=(1, 1, 1, 1)).save_pretrained(ta)
        paths["taesd_path"] = str(ta)
    return paths


def make_tiny_clip(root, seed: int = 0) -> str:
    """A tiny random ``CLIPModel`` folder (text + vision towers, tokenizer, preprocessor config)."""
    import torch
    from transformers import CLIPConfig, CLIPModel
    root = Path(root)
    torch.manual_seed(seed)
    n_vocab = _tokenizer(root, max_len=64)
    cfg = CLIPConfig(text_config=dict(vocab_size=n_vocab, hidden_size=32, intermediate_size=37, num_hidden_layers=2,
                                      num_attention_heads=4, max_position_embeddings=64, bos_token_id=0,
                                      eos_token_id=1, pad_token_id=1),
                     vision_config=dict(hidden_size=32, intermediate_size=37, num_hidden_layers=2,
                                        num_attention_heads=4, image_size=32, patch_size=8),
                     projection_dim=16)
    CLIPModel(cfg).save_pretrained(root)
    (root / "preprocessor_config.json").write_text(json.dumps(
        {"image_mean": [0.48145466, 0.4578275, 0.40821073], "image_std": [0.26862954, 0.26130258, 0.27577711],
         "crop_size": 32}))
    return str(root)


def make_tiny_dino(root, seed: int = 0) -> str:
    """A tiny random ``Dinov2Model`` folder with a preprocessor config."""
    import torch
    from transformers import Dinov2Config, Dinov2Model
    root = Path(root)
    torch.manual_seed(seed)
    Dinov2Model(Dinov2Config(hidden_size=32, num_hidden_layers=2, num_attention_heads=4, intermediate_size=37,
                             image_size=32, patch_size=8)).save_pretrained(root)
    (root / "preprocessor_config.json").write_text(json.dumps({"crop_size": {"height": 32, "width": 32},
                                                               "image_mean": [0.485, 0.456, 0.406],
                                                               "image_std": [0.229, 0.224, 0.225]}))
    return str(root)
