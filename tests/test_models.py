"""The shared CLIP and SAM loaders: real loading code, exercised with tiny random-weight models."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from genls_cli.errors import GenlsError
from genls_cli.models.clip import load_clip
from genls_cli.models.sam import REAL_SAM_MODELS, SAM_CONFIGS, build_sam, load_sam


@pytest.fixture(scope="module")
def tiny_clip():
    return load_clip("genls-tiny", None)


def test_tiny_clip_contract(tiny_clip):
    clip = tiny_clip
    assert clip.dim == 512 and clip.image_size == 224 and clip.dtype == torch.float32
    assert clip.mean == pytest.approx((0.48145466, 0.4578275, 0.40821073))
    x = clip.normalize(torch.rand(5, 3, 224, 224))
    emb = clip.encode_images(x)
    assert emb.shape == (5, 512) and emb.dtype == torch.float32
    assert torch.allclose(emb.norm(dim=1), torch.ones(5), atol=1e-5)
    assert torch.allclose(clip.encode_images(x[2:3]), emb[2:3], atol=1e-5)  # batching does not matter
    text = clip.encode_text(["a red chair", "a chair", "a red chair"])
    assert text.shape == (3, 512) and text.dtype == np.float32
    assert np.allclose(np.linalg.norm(text, axis=1), 1, atol=1e-5)
    assert np.allclose(text[0], text[2]) and not np.allclose(text[0], text[1])
    assert clip.encode_text([]).shape == (0, 512)


def test_clip_same_seed_same_weights_and_local_file(tiny_clip, tmp_path):
    again = load_clip("genls-tiny", "none")
    other = load_clip("genls-tiny", None, seed=1)
    sd, sd2, sd3 = (m.model.state_dict() for m in (tiny_clip, again, other))
    assert all(torch.equal(sd[k], sd2[k]) for k in sd)
    assert not all(torch.equal(sd[k], sd3[k]) for k in sd)

    path = tmp_path / "open_clip_pytorch_model.bin"
    torch.save(other.model.state_dict(), path)
    loaded = load_clip("genls-tiny", str(path))
    assert loaded.pretrained == str(path)
    x = loaded.normalize(torch.rand(2, 3, 224, 224))
    assert torch.allclose(loaded.encode_images(x), other.encode_images(x), atol=1e-6)


def test_clip_errors_are_fast_and_name_the_flag(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    t = time.perf_counter()
    with pytest.raises(GenlsError, match="--clip-pretrained /path/to/open_clip_pytorch_model.bin"):
        load_clip("ViT-B-16", "laion2b_s34b_b88k")
    assert time.perf_counter() - t < 5
    with pytest.raises(GenlsError, match="file not found"):
        load_clip("ViT-B-16", "/no/such/open_clip_pytorch_model.bin")
    with pytest.raises(GenlsError, match="neither a file nor a known OpenCLIP tag"):
        load_clip("ViT-B-16", "no_such_tag")
    with pytest.raises(GenlsError, match="unknown OpenCLIP model"):
        load_clip("ViT-Nope", None)


@pytest.mark.parametrize("name", REAL_SAM_MODELS)
def test_sam_configs_match_the_official_registry(name):
    """The checkpoints of segment-anything load into build_sam's models: same keys, same shapes."""
    from segment_anything import sam_model_registry

    with torch.device("meta"):
        ours = build_sam(SAM_CONFIGS[name]).state_dict()
        official = sam_model_registry[name]().state_dict()
    assert list(ours) == list(official)
    assert all(ours[k].shape == official[k].shape for k in ours)


def test_tiny_sam_seeded_and_checkpoint_round_trip(tmp_path):
    a, b, c = load_sam("tiny"), load_sam("tiny"), load_sam("tiny", seed=1)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)
    path = tmp_path / "tiny.pth"
    torch.save(sc, path)
    loaded = load_sam("tiny", path).state_dict()
    assert all(torch.equal(loaded[k], sc[k]) for k in sc)

    bad = dict(sc)
    key = next(k for k in bad if k.endswith("pos_embed"))
    bad[key] = torch.zeros(1, 2, 2, 3)
    torch.save(bad, tmp_path / "bad.pth")
    with pytest.raises(GenlsError, match="does not match --sam-model tiny"):
        load_sam("tiny", tmp_path / "bad.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(GenlsError, match="not a readable SAM checkpoint"):
        load_sam("tiny", tmp_path / "junk.pth")


def test_sam_missing_checkpoint_messages(tmp_path):
    with pytest.raises(GenlsError, match="--sam-checkpoint is required.*sam_vit_h_4b8939.pth"):
        load_sam("vit_h")
    with pytest.raises(GenlsError, match="file not found.*sam_vit_l_0b3195.pth"):
        load_sam("vit_l", tmp_path / "missing.pth")
    with pytest.raises(GenlsError, match="--sam-model vit_x"):
        load_sam("vit_x")
