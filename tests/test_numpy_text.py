"""The numpy CLIP text tower and tokenizer (genls_cli/models/numpy_text.py) against open_clip's,
its export guard, and the text store that uses it instead of loading CLIP."""

from __future__ import annotations

import numpy as np
import pytest

from genls_cli.models.clip import ClipEncoder, load_clip
from genls_cli.models.numpy_text import ClipTokenizer, NumpyTextTower, export_text_tower, merges_file, tower_arrays

TEXTS = [
    "red teapot",
    "Ramen BOWL",
    "a photo of a ramen bowl on a wooden table",
    "über-cool café's 3rd mug",
    "naïve  crêpes\tand\nwaffles",
    "&amp; &lt;b&gt; html",
    "it's they're we've I'm you'll he'd",
    "😀 🍜 emoji",
    "<end_of_text> inside",
    "<start_of_text>",
    "1234567 digits",
    "snake_case-and.dots",
    "   ",
    "",
    "word " * 120,
    "日本語のテキスト",
    "Ελληνικά κείμενα",
    "ﬁ ligature and ½",
]


@pytest.fixture(scope="module")
def tiny_clip():
    return load_clip("genls-tiny", "none")


def test_tokenizer_gives_open_clips_tokens(tiny_clip):
    """Unicode, HTML entities, contractions, special tokens, digits, empty and over-long texts."""
    mine = ClipTokenizer(merges_file())
    theirs = tiny_clip.tokenizer(TEXTS).numpy()
    for row, text in zip(theirs, TEXTS):
        ids = mine.ids(text)
        assert len(ids) <= 77 and ids[0] == mine.start and ids[-1] == mine.end
        assert list(row[: len(ids)]) == ids and not row[len(ids) :].any(), text


@pytest.mark.parametrize("quick_gelu", [False, True], ids=["gelu", "quick-gelu"])
def test_numpy_tower_gives_open_clips_embeddings(tiny_clip, tmp_path, quick_gelu):
    """The exported tower (written, read back memory-mapped) against open_clip's encode_text on
    the CPU in float32, for both MLP activations, and only texts' rows up to their end token."""
    clip = tiny_clip
    if quick_gelu:
        import open_clip
        import torch

        torch.manual_seed(1)
        model = open_clip.create_model("genls-tiny", pretrained=None, force_quick_gelu=True).eval()
        clip = ClipEncoder(
            model=model,
            tokenizer=tiny_clip.tokenizer,
            name="genls-tiny",
            pretrained=None,
            device="cpu",
            dtype=torch.float32,
            dim=512,
            image_size=224,
            mean=tiny_clip.mean,
            std=tiny_clip.std,
        )
    assert export_text_tower(clip, tmp_path / "tower")
    tower = NumpyTextTower.load(tmp_path / "tower")
    assert tower.meta["act"] == ("quick_gelu" if quick_gelu else "gelu")
    got, ref = tower.encode_text(TEXTS), clip.encode_text(TEXTS)
    assert got.dtype == np.float32 and got.shape == ref.shape
    assert float(np.abs(got - ref).max()) < 1e-5
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-6)


def test_a_tower_the_numpy_encoder_does_not_reproduce_is_not_written(tiny_clip, tmp_path, monkeypatch):
    """The export checks the tower on probe texts before writing: a weight it would read wrong,
    another tokenizer cleaning, or a model not on the CPU in float32 write nothing."""
    import genls_cli.models.numpy_text as nt

    real = nt.tower_arrays

    def off_by_a_bit(clip):
        arrays, meta = real(clip)
        arrays["block1.c_proj_wt"] = arrays["block1.c_proj_wt"] * 1.01
        return arrays, meta

    monkeypatch.setattr(nt, "tower_arrays", off_by_a_bit)
    assert not export_text_tower(tiny_clip, tmp_path / "a")
    monkeypatch.undo()
    assert tower_arrays(ClipEncoder(**{**vars(tiny_clip), "device": "cuda"})) is None
    import torch

    assert tower_arrays(ClipEncoder(**{**vars(tiny_clip), "dtype": torch.float16})) is None
    other = type(tiny_clip.tokenizer)(clean="whitespace")
    assert tower_arrays(ClipEncoder(**{**vars(tiny_clip), "tokenizer": other})) is None
    assert not any(tmp_path.iterdir())


def test_the_text_store_encodes_new_texts_with_the_stored_tower_and_never_loads_clip(tiny_clip, tmp_path, monkeypatch):
    """Once a CLIP load has stored the tower, a new text is encoded by numpy: no CLIP load, no
    child process, open_clip's embedding to 1e-5; without a tower (or for fp16) CLIP is loaded."""
    import subprocess

    from genls_cli.query.textcache import CachedTextEncoder

    folder = tmp_path / "text"
    first = CachedTextEncoder(lambda: tiny_clip, "genls-tiny", None, "cpu", folder)
    first.encode_text(["red teapot"])
    assert first.loaded and first.numpy_tower() is None
    first.store_tower()

    def no_clip():
        raise AssertionError("CLIP was loaded")

    def no_child(*a, **k):
        raise AssertionError("a child process was started")

    monkeypatch.setattr(subprocess, "Popen", no_child)
    later = CachedTextEncoder(no_clip, "genls-tiny", None, "cpu", folder)
    assert later.numpy_tower() is not None
    with later.prefetch(["green apple", "tea set"]):
        pass
    got = later.encode_text(["green apple", "red teapot", "tea set"])
    assert not later.loaded
    assert float(np.abs(got - tiny_clip.encode_text(["green apple", "red teapot", "tea set"])).max()) < 1e-5
    assert later.missing(["green apple", "tea set"]) == []  # stored for the next query
    # a damaged tower is not used, and the next CLIP load writes it again
    (tower_dir,) = (folder / "towers").iterdir()
    np.save(tower_dir / "block1.c_fc_wt.npy", np.zeros((3, 3), np.float32))  # a valid file, the wrong shape
    assert CachedTextEncoder(no_clip, "genls-tiny", None, "cpu", folder).numpy_tower() is None
    (tower_dir / "token_embedding.npy").write_bytes(b"garbage")
    assert CachedTextEncoder(no_clip, "genls-tiny", None, "cpu", folder).numpy_tower() is None
    repair = CachedTextEncoder(lambda: tiny_clip, "genls-tiny", None, "cpu", folder)
    repair.encode_text(["blue vase"])
    assert repair.loaded
    repair.store_tower()
    assert CachedTextEncoder(no_clip, "genls-tiny", None, "cpu", folder).numpy_tower() is not None
    fp16 = CachedTextEncoder(no_clip, "genls-tiny", None, "cpu", folder, precision="fp16")
    assert fp16.numpy_tower() is None
    with pytest.raises(AssertionError, match="CLIP was loaded"):
        fp16.encode_text(["blue vase"])
