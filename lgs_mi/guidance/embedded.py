"""The embedded prior: a compact pixel-space conditional diffusion model that ships with the package.

Model: diffusers' ``UNet2DConditionModel`` on the 64² image folded 2×2 into 12 channels at 32² (pixel-unshuffle,
so the UNet works at 32² and stays cheap on a CPU), with the OpenPose skeleton image folded the same way and
concatenated as 12 more input channels, and cross-attention on the caption. The caption encoder is a learned
word embedding over the caption grammar's closed vocabulary (:data:`VOCAB`: genders, garments, colours, view
directions) plus learned positions — the captions the project writes are all it must read; unknown words map to
``<unk>`` and are reported. Cosine noise schedule (1000 steps), x₀ = 2·image − 1. The network predicts
``v = √ᾱ ε − √(1−ᾱ) x₀`` (``prediction="v"``, the shipped weights) or ε (``"epsilon"``, the first weights);
:func:`predict_eps` turns either into ε̂ for SDS and the held-out losses. With ε-prediction the loss weights x₀
errors by the SNR, so at high noise — where the caption and the skeleton decide the picture — it hardly trains
at all: the first ε weights gave the same held-out loss with the conditioning removed or swapped. v-prediction
weights x₀ errors by SNR + 1, which keeps the high-noise steps in the objective.

Classifier-free guidance as SD + ControlNet in guess mode: the unconditional branch has an empty caption *and* no
skeleton (a black image); training drops each with probability 0.1.
"""
from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass
from pathlib import Path

from ..backend import one_torch_thread
from ..schema import check, merge, ranged
from .sds import Prior

WEIGHTS = Path(__file__).parent / "weights" / "embedded_prior.safetensors"

VOCAB = ["<pad>", "<bos>", "<unk>", "a", "an", "photo", "of", "man", "woman", "men", "women", "person", "wearing",
         "and", "with", "the", "view", "front", "side", "back", "pants", "trousers", "shorts", "shirt", "t-shirt",
         "long-sleeve", "sweater", "tank", "top", "striped", "checked", "white", "black", "grey", "gray", "blue",
         "navy", "red", "green", "yellow", "brown", "beige", "pink", "purple", "orange", "naked", "body"]
WORD = {w: i for i, w in enumerate(VOCAB)}


@dataclass
class EmbeddedPriorConfig:
    resolution: int = ranged(64, lo=8, hi=1024)
    channels: tuple = ranged((32, 64, 128), lo=4, length=None)
    text_dim: int = ranged(64, lo=1)
    max_tokens: int = ranged(20, lo=1)
    attention_head_dim: int = ranged(8, lo=1)
    timesteps: int = ranged(1000, lo=1)
    prediction: str = ranged("epsilon", choices=("epsilon", "v"))   # what the network outputs

    def __post_init__(self):
        check(self, "prior config")


def tokenize(texts: list, max_tokens: int = 20) -> tuple:
    """(ids (B, max_tokens) int64, unknown words) — lower-case words, commas dropped, <bos> first."""
    import torch
    ids, unknown = [], set()
    for t in texts:
        words = [w for w in re.split(r"[\s,]+", t.lower().strip()) if w]
        row = [WORD["<bos>"]]
        for w in words:
            if w not in WORD:
                unknown.add(w)
            row.append(WORD.get(w, WORD["<unk>"]))
        row = (row + [WORD["<pad>"]] * max_tokens)[:max_tokens]
        ids.append(row)
    return torch.tensor(ids, dtype=torch.int64), sorted(unknown)


def build_net(cfg: EmbeddedPriorConfig):
    import torch
    from diffusers import UNet2DConditionModel

    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            n = len(cfg.channels)
            self.words = torch.nn.Embedding(len(VOCAB), cfg.text_dim)
            self.pos = torch.nn.Parameter(torch.zeros(cfg.max_tokens, cfg.text_dim))
            self.unet = UNet2DConditionModel(
                sample_size=cfg.resolution // 2, in_channels=24, out_channels=12,
                block_out_channels=tuple(cfg.channels), layers_per_block=1,
                down_block_types=("DownBlock2D",) + ("CrossAttnDownBlock2D",) * (n - 1),
                up_block_types=("CrossAttnUpBlock2D",) * (n - 1) + ("UpBlock2D",),
                cross_attention_dim=cfg.text_dim, attention_head_dim=cfg.attention_head_dim,
                norm_num_groups=min(16, cfg.channels[0]))

        def context(self, ids):
            return self.words(ids) + self.pos[: ids.shape[1]]

        def forward(self, x_t, t, ctx, skeleton):
            F = torch.nn.functional
            h = torch.cat([F.pixel_unshuffle(x_t, 2), F.pixel_unshuffle(skeleton, 2)], 1)
            return F.pixel_shuffle(self.unet(h, t, encoder_hidden_states=ctx).sample, 2)

    return Net()


def predict_eps(net, cfg: EmbeddedPriorConfig, x_t, t, ctx, skeleton, alphas_cumprod):
    """ε̂ from the network, whatever it predicts (v: ε = √(1−ᾱ) x_t + √ᾱ v)."""
    out = net(x_t, t, ctx, skeleton)
    if cfg.prediction == "epsilon":
        return out
    a = alphas_cumprod[t].view(-1, 1, 1, 1).to(x_t.dtype)
    return (1 - a).sqrt() * x_t + a.sqrt() * out


def training_target(cfg: EmbeddedPriorConfig, x0, eps, a):
    """What the network is trained to output for x₀, ε at ᾱ = a (B,1,1,1)."""
    return eps if cfg.prediction == "epsilon" else a.sqrt() * eps - (1 - a).sqrt() * x0


def noise_schedule(T: int = 1000):
    """ᾱ_t of the cosine schedule (Nichol & Dhariwal 2021; diffusers 'squaredcos_cap_v2')."""
    from diffusers import DDPMScheduler
    return DDPMScheduler(num_train_timesteps=T, beta_schedule="squaredcos_cap_v2").alphas_cumprod.float()


def save_prior(net, cfg: EmbeddedPriorConfig, path, record: dict) -> Path:
    """fp16 safetensors with the config and the training record in the metadata."""
    from safetensors.torch import save_file
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sd = {k: v.detach().to("cpu").half().contiguous() for k, v in net.state_dict().items()}
    tmp = path.with_suffix(".tmp")
    save_file(sd, str(tmp), metadata={"config": json.dumps(asdict(cfg)), "record": json.dumps(record)})
    tmp.replace(path)
    return path


def weights_file(path=None) -> Path:
    """The embedded prior's weights file (default: the package's own); a FileNotFoundError saying how to make it
    when it is missing."""
    path = Path(path) if path else WEIGHTS
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: no embedded prior weights file. Train them with `lgs-mi prior render-data -o DATA` and "
            f"`lgs-mi prior train DATA -o {path}` (about 2 hours on 2 cores), or use guidance.prior=sd with "
            f"local Stable Diffusion weights")
    return path


def load_prior_net(path=None):
    """(net fp32 eval, config, training record) from a weights file (default: the package's own), validated
    before use: a safetensors header, a config of known keys and types, every tensor the network has with its
    shape (a file for another architecture is named), and finite values."""
    from safetensors import SafetensorError, safe_open
    path = weights_file(path)
    try:
        with safe_open(str(path), "pt") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise ValueError(f"{path}: not a readable safetensors file (empty, truncated or another format: {e})") \
            from None
    try:
        d = json.loads(meta.get("config", "{}"))
        record = json.loads(meta.get("record", "{}"))
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: the metadata 'config' / 'record' is not valid JSON ({e})") from None
    cfg = merge(EmbeddedPriorConfig(), d, f"{path} (metadata config)")
    net = build_net(cfg)
    want = net.state_dict()
    missing, extra = sorted(set(want) - set(tensors)), sorted(set(tensors) - set(want))
    wrong = [k for k in want if k in tensors and tuple(tensors[k].shape) != tuple(want[k].shape)]
    if missing or extra or wrong:
        raise ValueError(f"{path}: weights of another architecture than its config {asdict(cfg)}: "
                         + "; ".join(x for x in (
                             f"{len(missing)} tensors missing (e.g. {missing[0]})" if missing else "",
                             f"{len(extra)} unknown (e.g. {extra[0]})" if extra else "",
                             f"{len(wrong)} of another shape (e.g. {wrong[0]}: {tuple(tensors[wrong[0]].shape)}, "
                             f"expected {tuple(want[wrong[0]].shape)})" if wrong else "") if x))
    import torch
    bad = [k for k, v in tensors.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise ValueError(f"{path}: {len(bad)} weight tensors hold NaN/inf (e.g. {bad[0]}): the file is damaged")
    net.load_state_dict({k: v.float() for k, v in tensors.items()})
    net.eval().requires_grad_(False)
    return net, cfg, record


class EmbeddedPrior(Prior):
    """The shipped prior behind the :class:`Prior` interface (pixel space: ``encode`` is 2·x − 1)."""
    name = "embedded"

    def __init__(self, path=None, net=None, cfg: EmbeddedPriorConfig | None = None):
        if net is None:
            net, cfg, self.record = load_prior_net(path)
        else:
            self.record = {}
        self.net, self.cfg = net, cfg
        self.resolution = cfg.resolution
        self.alphas_cumprod = noise_schedule(cfg.timesteps)
        self.path = str(path or WEIGHTS)
        self.unknown_words: set = set()

    def describe(self) -> str:
        r = self.record
        steps = f", {r['steps']} training steps" if "steps" in r else ""
        init = (r.get("train") or {}).get("init")
        if init:
            steps += f" (fine-tuned from {Path(init).name})"
        return f"embedded pixel prior ({Path(self.path).name}, {self.resolution}²{steps})"

    def encode(self, images):
        return images * 2 - 1

    def text(self, prompts: list, negative: str):
        import torch
        ids, unk = tokenize(prompts, self.cfg.max_tokens)
        self.unknown_words |= set(unk)
        neg, unk2 = tokenize([negative] * len(prompts), self.cfg.max_tokens)
        if unk2:   # a negative prompt written for SD (words it never saw): the trained unconditional instead
            self.unknown_words |= {f"(negative) {w}" for w in unk2}
            neg, _ = tokenize([""] * len(prompts), self.cfg.max_tokens)
        with torch.no_grad(), one_torch_thread():
            return {"cond": self.net.context(ids), "uncond": self.net.context(neg)}

    def eps(self, x_t, t, text, control, x0=None):
        import torch
        with torch.no_grad(), one_torch_thread():
            B = x_t.shape[0]
            sk = control if control is not None else torch.zeros_like(x_t)
            if sk.shape[-1] != x_t.shape[-1]:
                sk = torch.nn.functional.interpolate(sk, size=x_t.shape[-2:], mode="bilinear", antialias=True)
            x2 = torch.cat([x_t, x_t])
            t2 = torch.cat([t, t])
            ctx = torch.cat([text["uncond"], text["cond"]])
            sk2 = torch.cat([torch.zeros_like(sk), sk])
            e = predict_eps(self.net, self.cfg, x2, t2, ctx, sk2, self.alphas_cumprod)
            return e[:B], e[B:]


def sample(net, cfg: EmbeddedPriorConfig, prompts: list, skeletons, steps: int = 50, scale: float = 3.0,
           seed: int = 0):
    """Ancestral (DDPM) samples (B,3,R,R) in [0,1] for captions and skeleton images (B,3,R,R) in [0,1], ``steps``
    strided steps. Deterministic DDIM (η = 0) left a grain of unremoved noise over the whole image with the shipped
    weights; the ancestral sampler gives the flat backgrounds of the training renders."""
    import torch
    from diffusers import DDPMScheduler
    sch = DDPMScheduler(num_train_timesteps=cfg.timesteps, beta_schedule="squaredcos_cap_v2", clip_sample=True)
    A = sch.alphas_cumprod.float()
    sch.set_timesteps(steps)
    g = torch.Generator().manual_seed(seed)
    B = len(prompts)
    x = torch.randn((B, 3, cfg.resolution, cfg.resolution), generator=g)
    ids, _ = tokenize(prompts, cfg.max_tokens)
    nul, _ = tokenize([""] * B, cfg.max_tokens)
    with torch.no_grad():
        ctx = torch.cat([net.context(nul), net.context(ids)])
        sk = torch.cat([torch.zeros_like(skeletons), skeletons])
        for t in sch.timesteps:
            tt = torch.full((2 * B,), int(t), dtype=torch.int64)
            e = predict_eps(net, cfg, torch.cat([x, x]), tt, ctx, sk, A)
            eu, ec = e[:B], e[B:]
            x = sch.step(eu + scale * (ec - eu), t, x, generator=g).prev_sample
    return ((x + 1) / 2).clamp(0, 1)


def mid_t_losses(net, cfg: EmbeddedPriorConfig, x0, skeletons, prompts, mean_image, t_lo: int = 400,
                 t_hi: int = 600, seed: int = 0, batch: int = 32) -> dict:
    """Held-out ε-MSE at t ∈ [t_lo, t_hi] for the model and two trivial predictors: ε̂ = 0 (MSE ≈ 1) and the
    best predictor if every image were the training mean, ε̂ = (x_t − √ᾱ μ)/√(1 − ᾱ)."""
    import torch
    a_all = noise_schedule(cfg.timesteps)
    g = torch.Generator().manual_seed(seed)
    tot = {"model": 0.0, "zero": 0.0, "mean_image": 0.0}
    n = 0
    with torch.no_grad():
        for i in range(0, len(x0), batch):
            x = x0[i:i + batch]
            B = len(x)
            t = torch.randint(t_lo, t_hi + 1, (B,), generator=g)
            eps = torch.randn(x.shape, generator=g)
            a = a_all[t].view(-1, 1, 1, 1)
            xt = a.sqrt() * x + (1 - a).sqrt() * eps
            ids, _ = tokenize(prompts[i:i + batch], cfg.max_tokens)
            e = predict_eps(net, cfg, xt, t, net.context(ids), skeletons[i:i + batch], a_all)
            tot["model"] += float(((e - eps) ** 2).mean()) * B
            tot["zero"] += float((eps ** 2).mean()) * B
            em = (xt - a.sqrt() * mean_image) / (1 - a).sqrt()
            tot["mean_image"] += float(((em - eps) ** 2).mean()) * B
            n += B
    return {k: v / n for k, v in tot.items()}


def conditioning_losses(net, cfg: EmbeddedPriorConfig, x0, skeletons, prompts, t_lo: int = 700, t_hi: int = 900,
                        seed: int = 0, batch: int = 32) -> dict:
    """Held-out x₀-MSE (of x̂₀ from ε̂, in [−1, 1] units) at high noise with the right conditioning, with each
    part shifted to another image of the set (another subject's or view's skeleton, another caption), and with
    none (the unconditional branch). A prior that reads its conditioning scores ``right`` clearly below the
    others; the same noise and t serve every variant."""
    import torch
    a_all = noise_schedule(cfg.timesteps)
    g = torch.Generator().manual_seed(seed)
    n = len(x0)
    shift = max(1, n // 2)       # far apart in the set: another subject, not a neighbouring view
    perm = (torch.arange(n) + shift) % n
    variants = {"right": (prompts, skeletons), "other_skeleton": (prompts, skeletons[perm]),
                "other_caption": ([prompts[int(j)] for j in perm], skeletons),
                "none": ([""] * n, torch.zeros_like(skeletons))}
    t = torch.randint(t_lo, t_hi + 1, (n,), generator=g)
    eps = torch.randn(x0.shape, generator=g)
    tot = dict.fromkeys(variants, 0.0)
    with torch.no_grad():
        for i in range(0, n, batch):
            sl = slice(i, i + batch)
            a = a_all[t[sl]].view(-1, 1, 1, 1)
            xt = a.sqrt() * x0[sl] + (1 - a).sqrt() * eps[sl]
            for k, (pr, sk) in variants.items():
                ids, _ = tokenize(pr[sl], cfg.max_tokens)
                e = predict_eps(net, cfg, xt, t[sl], net.context(ids), sk[sl], a_all)
                x0h = ((xt - (1 - a).sqrt() * e) / a.sqrt()).clamp(-1, 1)
                tot[k] += float(((x0h - x0[sl]) ** 2).mean()) * len(xt)
    return {k: v / n for k, v in tot.items()}
