"""CLIP score and DINO similarity from local transformers folders (tiny random models): values, agreement with the
models' own outputs, no-weights and bad-folder handling."""
import numpy as np
import pytest

from tiny_sd import make_tiny_clip


@pytest.fixture(scope="module")
def clip_dir(tmp_path_factory):
    return make_tiny_clip(tmp_path_factory.mktemp("clip"))


def test_clip_score_matches_clipmodel_logits(clip_dir):
    import torch
    from transformers import CLIPModel, CLIPTokenizer

    from lgs_mi.guidance.clip_score import CLIPScorer
    rng = np.random.default_rng(0)
    imgs = rng.random((3, 48, 40, 3)).astype(np.float32)
    texts = ["a photo of a man", "a photo of a woman wearing red shorts", "back view"]
    sc = CLIPScorer(clip_dir)
    s = sc.scores(imgs, texts)
    assert len(s) == 3 and all(0 <= v <= 100 for v in s)
    assert s == sc.scores(imgs, texts)
    # independent path: CLIPModel's forward gives logit_scale.exp() · cos for every (image, text) pair
    m = CLIPModel.from_pretrained(clip_dir).eval()
    tok = CLIPTokenizer.from_pretrained(clip_dir)(texts, padding=True, return_tensors="pt")
    with torch.no_grad():
        out = m(input_ids=tok["input_ids"], attention_mask=tok["attention_mask"], pixel_values=sc._pixels(imgs))
    cos = (out.logits_per_image.diagonal() / m.logit_scale.exp()).detach().numpy()
    np.testing.assert_allclose(s, 100 * np.maximum(cos, 0), atol=1e-3)


def test_clip_score_without_weights(monkeypatch, tmp_path):
    from lgs_mi.guidance.clip_score import NO_WEIGHTS, clip_score
    monkeypatch.delenv("LGS_MI_CLIP_PATH", raising=False)
    assert clip_score(np.zeros((1, 8, 8, 3)), "x") == NO_WEIGHTS
    with pytest.raises(FileNotFoundError, match="not a CLIP model folder"):
        clip_score(np.zeros((1, 8, 8, 3)), "x", path=str(tmp_path))


def test_dino_similarity_is_the_cosine_of_dinov2_cls_features(tmp_path, monkeypatch):
    import torch
    from transformers import Dinov2Model

    from lgs_mi.dino_score import DinoScorer, dino_similarity
    from lgs_mi.guidance.clip_score import NO_WEIGHTS
    from tiny_sd import make_tiny_dino
    path = make_tiny_dino(tmp_path / "dino")
    rng = np.random.default_rng(0)
    a, b = rng.random((2, 40, 48, 3)), rng.random((2, 40, 48, 3))
    s = DinoScorer(path).similarities(a, b)
    m = Dinov2Model.from_pretrained(path).eval()
    # the reference: 32² centre crop of the bicubic resize (shorter side 40 -> 32), ImageNet-normalised
    def cls(x):
        t = torch.nn.functional.interpolate(torch.tensor(x, dtype=torch.float32).permute(0, 3, 1, 2), size=(32, 38),
                                            mode="bicubic", align_corners=False).clamp(0, 1)[..., 3:35]
        t = (t - torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)) / torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
        with torch.no_grad():
            return m(pixel_values=t).last_hidden_state[:, 0]
    ref = torch.nn.functional.cosine_similarity(cls(a), cls(b), dim=-1).tolist()
    assert np.allclose(s, ref, atol=1e-5)
    assert abs(dino_similarity(a, a, path) - 1.0) < 1e-5
    monkeypatch.delenv("LGS_MI_DINO_PATH", raising=False)
    assert dino_similarity(a, b) == NO_WEIGHTS
