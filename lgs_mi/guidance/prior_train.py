"""Training of the embedded prior (``lgs-mi prior train DATA -o WEIGHTS``): v-prediction MSE (or ε, see
:mod:`.embedded`), AdamW, an EMA of the weights (what ships), optionally starting from other weights (``init``:
the shipped v weights were fine-tuned from the first, ε-predicting ones), caption and skeleton dropout 0.1 each
for classifier-free guidance, RGBA renders composited over a random uniform background per sample (SDS renders use
one). The last 5 % of the subjects are held out; every ``eval_every`` steps the held-out ε-MSE at mid timesteps
(t ∈ [400, 600]) is logged against two trivial predictors, and the high-noise x₀-MSE with the right, shifted and no
conditioning. A checkpoint (``WEIGHTS.ckpt``) every ``checkpoint_every`` steps makes ``--resume`` continue exactly
(with the same settings; ``steps`` may grow, which extends a finished run); the EMA weights are written as fp16
safetensors at the end.
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .embedded import (EmbeddedPriorConfig, build_net, conditioning_losses, load_prior_net, mid_t_losses,
                       noise_schedule, save_prior, tokenize, training_target)


@dataclass
class PriorTrainConfig:
    steps: int = 6000
    batch: int = 16
    lr: float = 4e-4
    warmup: int = 200
    ema: float = 0.999
    drop_caption: float = 0.1
    drop_skeleton: float = 0.1
    holdout: float = 0.05
    eval_every: int = 1000
    checkpoint_every: int = 250
    threads: int = 2
    seed: int = 0
    init: str = ""                  # weights file to start from (same architecture; its prediction may differ)
    model: EmbeddedPriorConfig = field(default_factory=lambda: EmbeddedPriorConfig(prediction="v"))


def _split(n_images: int, views: int, holdout: float):
    subjects = n_images // views
    n_hold = max(1, int(round(holdout * subjects)))
    cut = (subjects - n_hold) * views
    return np.arange(cut), np.arange(cut, n_images)


def _batch(rgba, skel, caps, idx, rng, cfg, torch):
    a = torch.from_numpy(rgba[idx]).float() / 255
    bg = torch.from_numpy(rng.random((len(idx), 1, 1, 3))).float()
    img = a[..., :3] * a[..., 3:] + bg * (1 - a[..., 3:])
    x0 = img.permute(0, 3, 1, 2) * 2 - 1
    sk = torch.from_numpy(skel[idx]).float().permute(0, 3, 1, 2) / 255
    c = [caps[i] for i in idx]
    return x0, sk, c


def train_prior(data_dir, out, cfg: PriorTrainConfig, resume: bool = False, progress: bool = True) -> dict:
    import torch

    from .prior_data import load_prior_data
    torch.set_num_threads(cfg.threads)
    out = Path(out)
    ckpt = out.with_suffix(".ckpt")
    rgba, skel, caps = load_prior_data(data_dir)
    meta = json.loads((Path(data_dir) / "captions.json").read_text())
    views = int(meta["settings"]["views"])
    R = cfg.model.resolution
    if rgba.shape[1] != R:
        raise ValueError(f"{data_dir}: images are {rgba.shape[1]}², the model is {R}²")
    _, unknown = tokenize(caps, cfg.model.max_tokens)
    if unknown:
        raise ValueError(f"{data_dir}: captions use words outside the prior's vocabulary: {unknown}")
    tr, ho = _split(len(rgba), views, cfg.holdout)
    torch.manual_seed(cfg.seed)
    net = build_net(cfg.model)
    if cfg.init:
        src, src_cfg, _ = load_prior_net(cfg.init)
        if {k: v for k, v in asdict(src_cfg).items() if k != "prediction"} != \
                {k: v for k, v in asdict(cfg.model).items() if k != "prediction"}:
            raise ValueError(f"{cfg.init}: another architecture ({src_cfg}) than the model's ({cfg.model})")
        net.load_state_dict(src.state_dict())
        del src
    ema = build_net(cfg.model)
    ema.load_state_dict(net.state_dict())
    ema.requires_grad_(False)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=0.0)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / cfg.warmup))
    a_all = noise_schedule(cfg.model.timesteps)
    rng = np.random.default_rng(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    step, log = 0, {"loss": [], "eval": []}
    if resume:
        if not ckpt.is_file():
            raise ValueError(f"{ckpt}: no checkpoint to resume from")
        try:     # tensors and plain data only: a checkpoint from elsewhere cannot run code
            s = torch.load(ckpt, weights_only=True)
        except Exception as e:
            raise ValueError(f"{ckpt}: damaged or not an lgs-mi prior checkpoint ({type(e).__name__}: "
                             f"{str(e).splitlines()[0] if str(e) else ''})") from None
        same = lambda d: {k: v for k, v in d.items() if k != "steps"}     # resuming may extend the run
        if same(s["config"]) != same(asdict(cfg)) or s["data"] != meta["settings"]:
            raise ValueError(f"{ckpt}: made with other settings or data; use a new output path")
        net.load_state_dict(s["net"])
        ema.load_state_dict(s["ema"])
        opt.load_state_dict(s["opt"])
        sched.load_state_dict(s["sched"])
        rng.bit_generator.state = s["rng"]
        gen.set_state(s["gen"])
        step, log = s["step"], s["log"]
    elif ckpt.is_file():
        raise ValueError(f"{ckpt}: a training run is there already; use --resume or another output path")
    # held-out set, fixed backgrounds
    hrng = np.random.default_rng(12345)
    hx, hs, hc = _batch(rgba, skel, caps, ho, hrng, cfg, torch)
    mean_image = torch.from_numpy(np.asarray(
        _batch(rgba, skel, caps, tr[:: max(1, len(tr) // 512)], hrng, cfg, torch)[0].mean(0)))
    t0 = time.perf_counter()
    n_params = sum(p.numel() for p in net.parameters())

    def evaluate():
        r = mid_t_losses(ema, cfg.model, hx, hs, hc, mean_image)
        sub = slice(None, None, 3)
        c = conditioning_losses(ema, cfg.model, hx[sub], hs[sub], hc[sub])
        r["x0_high_t"] = c
        log["eval"].append({"step": step, **r})
        return r

    bar = None
    if progress and step < cfg.steps:
        from ..report import progress_bar
        bar = progress_bar(cfg.steps, step, "prior")
    while step < cfg.steps:
        idx = rng.choice(tr, cfg.batch, replace=False)
        x0, sk, c = _batch(rgba, skel, caps, idx, rng, cfg, torch)
        drop_c = rng.random(cfg.batch) < cfg.drop_caption
        drop_s = rng.random(cfg.batch) < cfg.drop_skeleton
        c = ["" if d else s for s, d in zip(c, drop_c)]
        sk = sk * torch.from_numpy(~drop_s).float().view(-1, 1, 1, 1)
        ids, _ = tokenize(c, cfg.model.max_tokens)
        t = torch.randint(0, cfg.model.timesteps, (cfg.batch,), generator=gen)
        eps = torch.randn(x0.shape, generator=gen)
        a = a_all[t].view(-1, 1, 1, 1)
        xt = a.sqrt() * x0 + (1 - a).sqrt() * eps
        loss = ((net(xt, t, net.context(ids), sk) - training_target(cfg.model, x0, eps, a)) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()
        sched.step()
        d = min(cfg.ema, (1 + step) / (10 + step))
        with torch.no_grad():
            for pe, p in zip(ema.parameters(), net.parameters()):
                pe.mul_(d).add_(p.detach(), alpha=1 - d)
        step += 1
        log["loss"].append(loss.item())
        if step % cfg.eval_every == 0 or step == cfg.steps:
            r = evaluate()
            if progress:
                print(f"\n  held-out ε-MSE at t∈[400,600]: model {r['model']:.4f}, zero {r['zero']:.4f}, "
                      f"mean image {r['mean_image']:.4f}; x₀-MSE at t∈[700,900]: "
                      + ", ".join(f"{k} {v:.4f}" for k, v in r["x0_high_t"].items()), file=sys.stderr)
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            tmp = ckpt.with_suffix(".tmp")
            torch.save({"net": net.state_dict(), "ema": ema.state_dict(), "opt": opt.state_dict(),
                        "sched": sched.state_dict(), "rng": rng.bit_generator.state, "gen": gen.get_state(),
                        "step": step, "log": log, "config": asdict(cfg), "data": meta["settings"]}, tmp)
            tmp.replace(ckpt)
        if bar is not None:
            bar.update(1)
            if step % 25 == 0:
                bar.set_postfix(loss=f"{float(np.mean(log['loss'][-100:])):.4f}", refresh=False)
    if bar is not None:
        bar.close()
    record = {"steps": step, "images": int(len(tr)), "held_out_images": int(len(ho)), "parameters": int(n_params),
              "data": meta["settings"], "train": {k: v for k, v in asdict(cfg).items() if k != "model"},
              "eval": log["eval"], "seconds_this_run": time.perf_counter() - t0}
    save_prior(ema, cfg.model, out, record)
    return {**record, "loss": log["loss"]}
