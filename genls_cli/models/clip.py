"""OpenCLIP loader shared by preprocess (image tower) and query/demo (text tower).

``load_clip(model, pretrained, device, precision)`` returns a :class:`ClipEncoder` whose
``encode_images`` and ``encode_text`` give L2-normalised float32 embeddings.

``pretrained`` is an OpenCLIP tag (``laion2b_s34b_b88k``, fetched from the Hugging Face hub or
found in its local cache), a local weights file (``open_clip_pytorch_model.bin`` or
``.safetensors``), or ``None``/``"none"`` for random weights. Random weights exist for tests:
``genls-tiny`` is a registered OpenCLIP config (512-d embeddings, 2-layer ViT-B/32-shaped vision
tower of width 64, small text tower) built through this same function, so nothing downloads.

Without network access and without a cached copy, a hub tag fails at once with a message naming
``--clip-pretrained`` and where the file comes from (open_clip itself would retry for ~50 s).
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from genls_cli.errors import GenlsError

DEFAULT_CLIP_MODEL = "ViT-B-16"
DEFAULT_CLIP_PRETRAINED = "laion2b_s34b_b88k"
TINY_CLIP_MODEL = "genls-tiny"
CONFIG_DIR = Path(__file__).resolve().parent / "configs"

# OpenAI CLIP normalisation, which LangSplat hard-codes for its crops.
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)

_NO_WEIGHTS = ("", "none", "random")


@dataclass
class ClipEncoder:
    """An OpenCLIP model in eval mode with its tokenizer and image normalisation."""

    model: Any  # open_clip CLIP module
    tokenizer: Any
    name: str
    pretrained: str | None
    device: str
    dtype: Any  # torch dtype of the weights
    dim: int
    image_size: int
    mean: tuple[float, float, float]
    std: tuple[float, float, float]

    def encode_images(self, batch):
        """(B, 3, S, S) images, already mean/std normalised -> (B, D) unit float32 tensor."""
        import torch

        if batch.ndim != 4 or batch.shape[1] != 3:
            raise ValueError(f"expected a (B, 3, H, W) batch, got {tuple(batch.shape)}")
        with torch.inference_mode():
            x = batch.to(device=self.device, dtype=self.dtype)
            emb = self.model.encode_image(x).float()
            return emb / emb.norm(dim=-1, keepdim=True).clamp_min(1e-12)

    def encode_text(self, texts: Sequence[str], normalize_in: str = "float32"):
        """Strings -> (n, D) unit float32 numpy array, L2-normalised in ``normalize_in``:
        "float32", or "float16" as LangSplat's evaluation does (the embedding rounded to fp16,
        divided by its fp16 norm, then widened to float32)."""
        import torch

        if normalize_in not in ("float32", "float16"):
            raise ValueError(f"normalize_in must be float32 or float16, got {normalize_in!r}")
        texts = [str(t) for t in texts]
        if not texts:
            import numpy as np

            return np.zeros((0, self.dim), np.float32)
        with torch.inference_mode():
            tokens = self.tokenizer(texts).to(self.device)
            emb = self.model.encode_text(tokens)
            if normalize_in == "float16":
                emb = emb.half()
                emb = (emb / emb.norm(dim=-1, keepdim=True)).float()
            else:
                emb = emb.float()
                emb = emb / emb.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        return emb.cpu().numpy()

    def normalize(self, images):
        """(B, 3, H, W) float images in [0, 1] -> mean/std normalised (same dtype and device)."""
        import torch

        mean = torch.tensor(self.mean, dtype=images.dtype, device=images.device).view(1, 3, 1, 1)
        std = torch.tensor(self.std, dtype=images.dtype, device=images.device).view(1, 3, 1, 1)
        return (images - mean) / std

    def describe(self) -> dict:
        return {
            "model": self.name,
            "pretrained": self.pretrained,
            "dim": self.dim,
            "precision": str(self.dtype).replace("torch.", ""),
            "device": self.device,
        }


def register_tiny_config() -> None:
    """Make ``genls-tiny`` (and any other config shipped in models/configs) known to open_clip."""
    import open_clip

    if TINY_CLIP_MODEL not in open_clip.list_models():
        open_clip.add_model_config(CONFIG_DIR)


def load_clip(
    model: str = DEFAULT_CLIP_MODEL,
    pretrained: str | None = DEFAULT_CLIP_PRETRAINED,
    device: str = "cpu",
    precision: str | None = None,
    seed: int = 0,
) -> ClipEncoder:
    """Build an OpenCLIP model and its tokenizer.

    ``precision``: ``fp16``/``fp32``/``bf16``, or None for fp16 on CUDA and fp32 elsewhere.
    ``seed`` fixes the random initialisation when no weights are loaded (tests), without touching
    the caller's random state.
    """
    import open_clip
    import torch

    register_tiny_config()
    if model not in open_clip.list_models():
        raise GenlsError(f"--clip-model {model}: unknown OpenCLIP model (e.g. {DEFAULT_CLIP_MODEL})")
    if precision is None or precision == "auto":
        precision = "fp16" if str(device).startswith("cuda") else "fp32"
    if precision not in ("fp16", "fp32", "bf16"):
        raise GenlsError(f"CLIP precision {precision}: expected fp16, fp32 or bf16")

    pretrained_arg, label, tag_cfg = _resolve_weights(model, pretrained)
    try:
        with torch.random.fork_rng(devices=[]), _quiet_random_init(pretrained_arg is None):
            torch.manual_seed(seed)
            clip = open_clip.create_model(
                model, pretrained=pretrained_arg, precision=precision, device=device, weights_only=True
            )
    except (RuntimeError, OSError, ValueError, KeyError) as e:
        msg = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
        raise GenlsError(f"--clip-pretrained {label}: cannot load CLIP weights for {model} ({msg})") from None
    clip.eval()
    tokenizer = open_clip.get_tokenizer(model)

    pcfg = open_clip.get_model_preprocess_cfg(clip)
    mean = tuple(tag_cfg.get("mean") or pcfg.get("mean") or CLIP_MEAN)
    std = tuple(tag_cfg.get("std") or pcfg.get("std") or CLIP_STD)
    size = pcfg.get("size", 224)
    size = int(size[0] if isinstance(size, (tuple, list)) else size)
    dim = (
        int(clip.text_projection.shape[1])
        if getattr(clip, "text_projection", None) is not None
        else int(open_clip.get_model_config(model)["embed_dim"])
    )
    dtype = next(clip.visual.parameters()).dtype
    return ClipEncoder(
        model=clip,
        tokenizer=tokenizer,
        name=model,
        pretrained=label,
        device=str(device),
        dtype=dtype,
        dim=dim,
        image_size=size,
        mean=mean,
        std=std,
    )


@contextlib.contextmanager
def _quiet_random_init(quiet: bool):
    """open_clip warns that a model 'initialized randomly'; for pretrained=None that is the intent."""
    logger = logging.getLogger("open_clip")
    old = logger.level
    if quiet:
        logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(old)


def _resolve_weights(model: str, pretrained: str | None) -> tuple[str | None, str | None, dict]:
    """(what to pass open_clip as ``pretrained``, a label for messages, the tag's config)."""
    from open_clip.pretrained import get_pretrained_cfg, list_pretrained_tags_by_model

    if pretrained is None or str(pretrained).strip().lower() in _NO_WEIGHTS:
        return None, None, {}
    pretrained = str(pretrained)
    if os.path.isfile(pretrained):
        return pretrained, pretrained, {}
    looks_like_path = os.sep in pretrained or pretrained.endswith((".bin", ".pt", ".pth", ".safetensors"))
    if looks_like_path:
        raise GenlsError(f"--clip-pretrained {pretrained}: file not found")
    cfg = get_pretrained_cfg(model, pretrained)
    if not cfg:
        tags = ", ".join(list_pretrained_tags_by_model(model)) or "none"
        raise GenlsError(
            f"--clip-pretrained {pretrained}: neither a file nor a known OpenCLIP tag for {model} (tags: {tags})"
        )
    hub = cfg.get("hf_hub", "")
    if not hub:
        # URL-hosted (OpenAI) weights: open_clip downloads and caches them itself.
        if not _hub_reachable(cfg.get("url", "")):
            raise GenlsError(
                f"--clip-pretrained {pretrained}: weights for {model} are not available offline; "
                f"download {cfg.get('url')} and pass --clip-pretrained /path/to/that/file"
            )
        return pretrained, pretrained, cfg
    repo_id, filename = hub.rstrip("/"), None
    if not hub.endswith("/"):
        repo_id, filename = os.path.split(hub)
    cached = _cached_hub_file(repo_id, filename)
    if cached:
        return cached, f"{pretrained} ({cached})", cfg
    if not _hub_reachable("https://huggingface.co"):
        fname = filename or "open_clip_pytorch_model.bin"
        raise GenlsError(
            f"--clip-pretrained {pretrained}: CLIP weights for {model} are not cached and huggingface.co is not "
            f"reachable; download {fname} from https://huggingface.co/{repo_id} on a machine with internet and "
            f"pass --clip-pretrained /path/to/{fname}"
        )
    return pretrained, pretrained, cfg


def _cached_hub_file(repo_id: str, filename: str | None) -> str | None:
    try:
        from huggingface_hub import try_to_load_from_cache
    except ImportError:
        return None
    names = [filename] if filename else ["open_clip_model.safetensors", "open_clip_pytorch_model.bin"]
    for name in names:
        try:
            hit = try_to_load_from_cache(repo_id, name)
        except Exception:  # malformed cache: treat as absent
            hit = None
        if isinstance(hit, str) and os.path.isfile(hit):
            return hit
    return None


def _hub_reachable(url: str, timeout: float = 3.0) -> bool:
    """False when offline mode is set or the host cannot be reached quickly; True with a proxy."""
    if os.environ.get("HF_HUB_OFFLINE", "").strip().lower() in ("1", "true", "yes", "on"):
        return False
    if any(os.environ.get(k) for k in ("HTTPS_PROXY", "https_proxy", "ALL_PROXY", "all_proxy")):
        return True
    if "huggingface.co" in url:
        url = os.environ.get("HF_ENDPOINT", url)
    host = url.split("://", 1)[-1].split("/", 1)[0].split(":")[0]
    if not host:
        return False
    try:
        with socket.create_connection((host, 443), timeout=timeout):
            return True
    except OSError:
        return False
