"""Diffusion guidance: SDS maths against direct diffusers calls, the gradient through the encoder by finite
differences, Dr.Jit → torch gradients through ``dr.wrap``, the SDS camera sampler, the loaders' errors, the
embedded prior (tokenizer, save/load, training resume, render-data) and stage 1 with SDS from tiny models."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
torch = pytest.importorskip("torch")


@pytest.fixture(scope="module")
def tiny_sd(tmp_path_factory):
    from tiny_sd import make_tiny_sd
    torch.set_num_threads(1)
    return make_tiny_sd(tmp_path_factory.mktemp("sd"))


def _prior(paths, **kw):
    from lgs_mi.guidance.sd import StableDiffusionPrior
    return StableDiffusionPrior(paths["sd_path"], paths["controlnet_path"], paths["taesd_path"], resolution=64, **kw)


def test_sds_gradient_is_w_times_guided_noise_residual(tiny_sd):
    """g = w(t)(ε_u + s(ε_c − ε_u) − ε), ε from UNet/ControlNet called here directly (guess mode, clean latents)."""
    from lgs_mi.guidance.sds import SDS
    pr = _prior(tiny_sd)
    sds = SDS(pr, guidance_scale=12.0, seed=3)
    img = torch.rand(2, 3, 64, 64, generator=torch.Generator().manual_seed(0))
    ctrl = torch.rand(2, 3, 64, 64, generator=torch.Generator().manual_seed(1))
    prompts = ["a photo of a man, front view", "a photo of a man, back view"]
    x0 = pr.encode(img)
    assert x0.shape == (2, 4, 8, 8)
    t, noise = sds.draw(2, x0.shape[1:])
    assert ((t >= 20) & (t <= 980)).all()
    g = sds.grad(x0, t, noise, prompts, ctrl)
    with torch.no_grad():
        a = pr.alphas_cumprod[t].view(-1, 1, 1, 1)
        xt = a.sqrt() * x0 + (1 - a).sqrt() * noise
        txt = pr.text(prompts, "")
        eu = pr.unet(xt, t, encoder_hidden_states=txt["uncond"]).sample
        down, mid = pr.controlnet(x0, t, encoder_hidden_states=txt["cond"], controlnet_cond=ctrl,
                                  conditioning_scale=1.0, guess_mode=True, return_dict=False)
        ec = pr.unet(xt, t, encoder_hidden_states=txt["cond"], down_block_additional_residuals=down,
                     mid_block_additional_residual=mid).sample
        ref = (a.sqrt() * (1 - a)) * (eu + 12.0 * (ec - eu) - noise)
    torch.testing.assert_close(g, ref, rtol=1e-5, atol=1e-6)
    # the ControlNet changes the prediction (the control image is used)
    g0 = sds.grad(x0, t, noise, prompts, None)
    assert float((g - g0).abs().max()) > 1e-6


def test_sds_is_deterministic_for_a_seed(tiny_sd):
    from lgs_mi.guidance.sds import SDS
    pr = _prior(tiny_sd)
    img = torch.rand(1, 3, 96, 96, generator=torch.Generator().manual_seed(0))   # resized to 64²
    out = []
    for seed in (5, 5, 6):
        s = SDS(pr, seed=seed)
        x = img.clone().requires_grad_(True)
        loss, step = s.loss(x, ["a photo of a man"])
        loss.backward()
        out.append((x.grad.clone(), step.t))
    torch.testing.assert_close(out[0][0], out[1][0], rtol=0, atol=0)
    assert not torch.equal(out[0][0], out[2][0])
    assert out[0][0].shape == (1, 3, 96, 96)


def test_sds_gradient_through_the_encoder_matches_finite_differences(tiny_sd):
    """∂loss/∂image = (∂x₀/∂image)ᵀ g: directional derivatives against central differences of Σ g·enc(image)
    in float64 (TAESD and SD-VAE encoders)."""
    from lgs_mi.guidance.sds import SDS
    for taesd in (True, False):
        paths = dict(tiny_sd, taesd_path=tiny_sd["taesd_path"] if taesd else "")
        pr = _prior(paths)
        pr.dtype = torch.float64
        pr.vae.double()
        pr.unet.double()
        pr.controlnet.double()
        sds = SDS(pr, seed=1)
        img = torch.rand(1, 3, 64, 64, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
        x = img.clone().requires_grad_(True)
        x0 = pr.encode(x).double()
        t, noise = sds.draw(1, x0.shape[1:])
        g = sds.grad(x0.detach(), t, noise.double(), ["a photo of a man"], None)
        (g * x0).sum().backward()
        f = lambda im: float((g * pr.encode(im).double()).sum())
        gen = torch.Generator().manual_seed(4)
        for _ in range(3):
            d = torch.randn(img.shape, dtype=torch.float64, generator=gen)
            h = 1e-6      # small: TAESD's ReLU kinks make larger steps cross non-smooth points
            fd = (f(img + h * d) - f(img - h * d)) / (2 * h)
            ad = float((x.grad * d).sum())
            assert abs(fd - ad) <= 1e-6 * max(0.01, abs(ad)), (taesd, fd, ad)


def test_drjit_images_get_the_torch_gradient(tiny_sd):
    """dr.wrap carries the SDS gradient back onto a Dr.Jit tensor exactly as torch computes it."""
    import drjit as dr
    import mitsuba as mi

    from lgs_mi.guidance.sds import SDS
    pr = _prior(tiny_sd)
    rng = np.random.default_rng(0)
    a = rng.random((32, 32, 3)).astype(np.float32)
    prompts = ["a photo of a man"]

    def run(x):
        return SDS(pr, seed=9).loss(x, prompts)[0]

    ref = torch.from_numpy(a.copy()).requires_grad_(True)
    run(ref.permute(2, 0, 1)[None]).backward()
    img = mi.TensorXf(a)
    dr.enable_grad(img)

    @dr.wrap(source="drjit", target="torch")
    def term(x):
        return run(x.permute(2, 0, 1)[None]).reshape(1)

    out = term(img)
    dr.backward(mi.Float(out.array))
    np.testing.assert_allclose(dr.grad(img).numpy(), ref.grad.numpy(), rtol=1e-5, atol=1e-7)


def test_loaders_say_what_is_missing(tmp_path, monkeypatch):
    from lgs_mi.guidance.sd import resolve_paths
    monkeypatch.delenv("LGS_MI_SD_PATH", raising=False)
    monkeypatch.delenv("LGS_MI_CONTROLNET_PATH", raising=False)
    with pytest.raises(FileNotFoundError, match="LGS_MI_SD_PATH"):
        resolve_paths()
    (tmp_path / "sd" / "unet").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="missing text_encoder/, tokenizer/, scheduler/, vae/"):
        resolve_paths(str(tmp_path / "sd"), str(tmp_path))
    from lgs_mi.guidance.embedded import load_prior_net
    with pytest.raises(FileNotFoundError, match="lgs-mi prior train"):
        load_prior_net(tmp_path / "none.safetensors")


def test_sds_camera_sampler():
    from lgs_mi.guidance.cameras import SDSCameraSampler, view_direction
    from lgs_mi.guidance.config import SDSCameraConfig
    assert [view_direction(a) for a in (0, 44, 46, 134, 136, -136, 180, -90)] == \
        ["front", "front", "side", "side", "back", "back", "back", "side"]
    cfg = SDSCameraConfig()
    pelvis = np.array([0.0, 0.0, 0.9])
    s = SDSCameraSampler(cfg, pelvis, 1.7)
    rng = np.random.default_rng(0)
    zooms = {"": 0, "back": 0, "legs": 0}
    for it in (0, 2000):
        for _ in range(200):
            vs = s.sample(rng, 4, it)
            plain = [v for v in vs if not v.zoom]
            for i, v in enumerate(vs):
                zooms[v.zoom] += 1
                c = v.camera
                target = pelvis + [0, 0, {"": 0.0, "back": 0.15, "legs": -0.25}[v.zoom] * 1.7]
                d = np.linalg.norm(c.center - target)
                lo, hi = (0.6, 0.8) if v.zoom else (1.5, 2.0)
                assert lo - 1e-9 <= d <= hi + 1e-9
                # looks at the target
                f = (target - c.center) / d
                assert np.dot(f, c.forward) > 1 - 1e-9
                assert -30 - 1e-9 <= v.elevation <= 30 + 1e-9
                assert 40 - 1e-6 <= c.fov_y_deg <= 70 + 1e-6
                if not v.zoom:       # stratified: view i in slice i of 360°/B
                    assert -180 + 90 * i - 1e-9 <= v.azimuth <= -180 + 90 * (i + 1) + 1e-9
                if v.zoom == "back":
                    assert v.direction == "back" or abs(abs(v.azimuth) - 90) < 45
                    assert it >= 1200
            assert len(plain) <= 4
    n = sum(zooms.values())
    # back: p 0.2 only in the second half (it >= 1200); legs: p 0.1 of what is left
    assert abs(zooms["back"] / (n / 2) - 0.2) < 0.05
    assert 0.05 < zooms["legs"] / n < 0.12


def test_tokenizer_and_default_prompts():
    from lgs_mi.guidance.config import default_prompt
    from lgs_mi.guidance.embedded import VOCAB, tokenize
    from lgs_mi.guidance.prior_data import sample_subject
    ids, unk = tokenize(["a photo of a man wearing pants and a white tank top, back view", ""], 20)
    assert unk == [] and ids.shape == (2, 20)
    assert VOCAB[ids[0, 0]] == "<bos>" and VOCAB[ids[0, 1]] == "a" and VOCAB[ids[1, 1]] == "<pad>"
    assert tokenize(["a photo of a cat"], 20)[1] == ["cat"]
    for stage in ("outer", "inner"):
        for g in ("man", "woman"):
            assert tokenize([default_prompt(stage, g)[0] + ", side view"], 20)[1] == []
    caps = [sample_subject(np.random.default_rng([0, i]), i)["caption"] for i in range(200)]
    assert tokenize([c + ", front view" for c in caps], 20)[1] == []
    assert max(len(c.split()) for c in caps) + 3 <= 20


def _fake_prior_data(folder, n_subjects=6, views=2, R=32, seed=0):
    """A prior-data folder in the render-data format, with random content (tests of the training loop)."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True)
    n = n_subjects * views
    rgba = rng.integers(0, 256, (n, R, R, 4), dtype=np.uint8)
    skel = rng.integers(0, 256, (n, R, R, 3), dtype=np.uint8)
    np.savez_compressed(folder / "shard_000.npz", rgba=rgba, skeleton=skel)
    caps = ["a photo of a man wearing blue pants and a white tank top, front view"] * n
    (folder / "captions.json").write_text(json.dumps({"settings": {"subjects": n_subjects, "views": views,
                                                                    "resolution": R, "seed": seed,
                                                                    "shard_size": n_subjects},
                                                       "shards": {"shard_000.npz": caps}}))
    return folder


@pytest.mark.parametrize("prediction", ["v", "epsilon"])
def test_prior_training_resumes_and_weights_round_trip(tmp_path, prediction):
    from lgs_mi.guidance.embedded import EmbeddedPrior, EmbeddedPriorConfig, load_prior_net
    from lgs_mi.guidance.prior_train import PriorTrainConfig, train_prior
    data = _fake_prior_data(tmp_path / "data")
    cfg = PriorTrainConfig(steps=6, batch=2, warmup=2, eval_every=3, checkpoint_every=3, holdout=0.34, threads=1,
                           model=EmbeddedPriorConfig(resolution=32, channels=(8, 16), prediction=prediction))
    a = train_prior(data, tmp_path / "a.safetensors", cfg, progress=False)
    # stopped at 3 (its checkpoint), then resumed with more steps: the same losses as the uninterrupted run
    import dataclasses
    c_path = tmp_path / "c.safetensors"
    train_prior(data, c_path, dataclasses.replace(cfg, steps=3), progress=False)
    c = train_prior(data, c_path, cfg, resume=True, progress=False)
    np.testing.assert_allclose(c["loss"], a["loss"], rtol=1e-5)
    with pytest.raises(ValueError, match="--resume"):
        train_prior(data, c_path, cfg, progress=False)
    # a checkpoint from elsewhere cannot run code: a pickle that would is refused unread
    import pickle

    class Payload:
        def __reduce__(self):
            return (Path.write_text, (tmp_path / "pwned", "x"))
    c_path.with_suffix(".ckpt").write_bytes(pickle.dumps({"net": Payload()}))
    with pytest.raises(ValueError, match="damaged or not an lgs-mi prior checkpoint"):
        train_prior(data, c_path, cfg, resume=True, progress=False)
    assert not (tmp_path / "pwned").exists()
    net, mcfg, rec = load_prior_net(tmp_path / "a.safetensors")
    assert mcfg == cfg.model and rec["steps"] == 6 and rec["held_out_images"] == 4
    assert set(rec["eval"][-1]) >= {"model", "zero", "mean_image", "x0_high_t"}
    assert set(rec["eval"][-1]["x0_high_t"]) == {"right", "other_skeleton", "other_caption", "none"}
    # fine-tuning starts from the weights given (the first loss of a 0-lr run is the trained net's)
    d = train_prior(data, tmp_path / "d.safetensors", dataclasses.replace(cfg, steps=1, lr=0.0,
                                                                           init=str(tmp_path / "a.safetensors")),
                    progress=False)
    fresh = train_prior(data, tmp_path / "e.safetensors", dataclasses.replace(cfg, steps=1, lr=0.0), progress=False)
    assert d["loss"][0] != fresh["loss"][0]
    with pytest.raises(ValueError, match="architecture"):
        train_prior(data, tmp_path / "f.safetensors", dataclasses.replace(
            cfg, init=str(tmp_path / "a.safetensors"), model=EmbeddedPriorConfig(resolution=32, channels=(8, 8))),
            progress=False)
    p = EmbeddedPrior(tmp_path / "a.safetensors")
    x = torch.rand(2, 3, 32, 32)
    t = torch.tensor([100, 700])
    e1 = p.eps(x, t, p.text(["a photo of a man"] * 2, ""), torch.rand(2, 3, 32, 32))
    assert e1[0].shape == (2, 3, 32, 32) and torch.isfinite(e1[1]).all()


def test_v_prediction_gives_the_noise():
    """predict_eps of a network that outputs the exact v (or ε) is the exact ε, and training_target is that v."""
    from lgs_mi.guidance.embedded import EmbeddedPriorConfig, noise_schedule, predict_eps, training_target
    A = noise_schedule(1000).double()
    g = torch.Generator().manual_seed(0)
    x0, eps = torch.rand(3, 3, 8, 8, generator=g, dtype=torch.float64) * 2 - 1, \
        torch.randn(3, 3, 8, 8, generator=g, dtype=torch.float64)
    t = torch.tensor([20, 500, 980])
    a = A[t].view(-1, 1, 1, 1)
    x_t = a.sqrt() * x0 + (1 - a).sqrt() * eps
    for pred in ("v", "epsilon"):
        cfg = EmbeddedPriorConfig(prediction=pred)
        target = training_target(cfg, x0, eps, a)
        net = lambda x, tt, ctx, sk: target
        torch.testing.assert_close(predict_eps(net, cfg, x_t, t, None, None, A), eps, rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError, match="prediction"):
        predict_eps(lambda *a: x0, EmbeddedPriorConfig(prediction="x0"), x_t, t, None, None, A)


def test_render_prior_data_writes_resumable_shards(tmp_path):
    from lgs_mi.guidance.prior_data import load_prior_data, render_prior_data
    msgs = []
    render_prior_data(tmp_path / "d", subjects=2, views=2, resolution=32, shard_size=1, progress=msgs.append)
    rgba, skel, caps = load_prior_data(tmp_path / "d")
    assert rgba.shape == (4, 32, 32, 4) and skel.shape == (4, 32, 32, 3) and len(caps) == 4
    assert all(c.startswith("a photo of a ") and c.endswith(" view") for c in caps)
    cover = (rgba[..., 3] > 127).mean(axis=(1, 2))
    assert (cover > 0.01).all()            # a person is in every image
    assert (skel.reshape(4, -1).max(1) > 0).all()
    again = []
    render_prior_data(tmp_path / "d", subjects=2, views=2, resolution=32, shard_size=1, progress=again.append)
    assert again == [] and len(msgs) == 2
    with pytest.raises(ValueError, match="other settings"):
        render_prior_data(tmp_path / "d", subjects=3, views=2, resolution=32, shard_size=1)


COND_MARGIN = 0.9


def test_shipped_prior_beats_trivial_predictors_on_fresh_renders(tmp_path):
    """The package's embedded prior on subjects it never saw (another seed): held-out ε-MSE at mid timesteps well
    below the mean-image predictor (the best that ignores the image content), and the conditioning matters."""
    import torch

    from lgs_mi.guidance.embedded import WEIGHTS, conditioning_losses, load_prior_net, mid_t_losses
    from lgs_mi.guidance.prior_data import load_prior_data, render_prior_data
    assert WEIGHTS.is_file(), "the embedded prior's weights must ship with the package"
    net, cfg, record = load_prior_net()
    assert cfg.resolution == 64 and record["steps"] >= 1000
    render_prior_data(tmp_path, subjects=6, views=4, resolution=cfg.resolution, seed=777, progress=lambda *a: None)
    rgba, skel, caps = load_prior_data(tmp_path)
    a = torch.from_numpy(rgba).float() / 255
    bg = torch.from_numpy(np.random.default_rng(0).random((len(a), 1, 1, 3))).float()
    x0 = (a[..., :3] * a[..., 3:] + bg * (1 - a[..., 3:])).permute(0, 3, 1, 2) * 2 - 1
    sk = torch.from_numpy(skel).float().permute(0, 3, 1, 2) / 255
    r = mid_t_losses(net, cfg, x0, sk, caps, x0.mean(0))
    assert r["model"] < 0.3 * r["mean_image"] and r["mean_image"] < r["zero"], r
    # it reads its conditioning: at high noise its clean-image estimate is clearly worse with another image's
    # skeleton, another caption, or none (the first, ε-predicting weights scored all four within 0.5 %)
    c = conditioning_losses(net, cfg, x0, sk, caps)
    assert c["right"] < COND_MARGIN * min(c["other_skeleton"], c["none"]), c
    assert c["right"] < c["other_caption"], c


class _FixedPrior:
    """A stand-in prior whose noise prediction is NaN, or exactly the noise that was added (ᾱ = 0: x_t is the
    noise itself)."""
    name = "fixed"
    resolution = 8

    def __init__(self, mode):
        self.mode = mode
        self.alphas_cumprod = torch.zeros(1000) if mode == "exact" else torch.linspace(0.999, 0.01, 1000)

    def encode(self, images):
        return 2 * images - 1

    def text(self, prompts, negative):
        return None

    def describe(self):
        return f"test prior ({self.mode})"

    def eps(self, x_t, t, text, control, x0=None):
        a = self.alphas_cumprod[t].view(-1, 1, 1, 1)
        e = (x_t - a.sqrt() * x0) / (1 - a).sqrt()          # the very noise that was added
        if self.mode == "nan":
            e = e * float("nan")
        return e, e


def test_a_prior_that_cannot_guide_stops_instead_of_guiding_with_zeros():
    from lgs_mi.guidance.sds import SDS
    img = torch.rand(1, 3, 8, 8, generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="SDS gradient of exactly zero"):
        SDS(_FixedPrior("exact"), seed=1).loss(img, ["a man"])
    loss, step = SDS(_FixedPrior("nan"), seed=1).loss(img, ["a man"])
    assert not torch.isfinite(loss).all()          # not cleaned to 0: the trainer's NaN stop sees it


def test_the_embedded_prior_gives_the_same_bits_at_any_torch_thread_count():
    """oneDNN blocks its float sums by the thread count: the prior pins its forward to one thread, so a run (and a
    batch task with one CPU) steers SDS the same way on any machine."""
    import torch

    from lgs_mi.guidance.embedded import EmbeddedPrior
    p = EmbeddedPrior()
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 3, p.resolution, p.resolution, generator=g)
    t = torch.tensor([300, 700])
    n = torch.get_num_threads()
    try:
        outs = []
        for k in (1, 2, 4):
            torch.set_num_threads(k)
            text = p.text(["a photo of a man wearing a red t-shirt"] * 2, "")
            outs.append(p.eps(x, t, text, None))
            assert torch.get_num_threads() == k          # the caller's setting is given back
    finally:
        torch.set_num_threads(n)
    for u, c in outs[1:]:
        assert torch.equal(u, outs[0][0]) and torch.equal(c, outs[0][1])
