"""SAM loader: the official ``segment-anything`` classes, one builder for real and tiny models.

``build_sam(config)`` assembles :class:`segment_anything.modeling.Sam` from the package's own
ImageEncoderViT, PromptEncoder, MaskDecoder and TwoWayTransformer. The ``vit_h``/``vit_l``/
``vit_b`` configs carry the numbers of ``segment_anything.build_sam`` (a test checks that the
state-dict layout equals ``sam_model_registry``'s), so the official checkpoints load unchanged.
``tiny`` is the same architecture shrunk (64 px input, depth 2, width 32): with random weights and
a seed it stands in for SAM in tests, through exactly the same code.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from genls_cli.errors import GenlsError

SAM_REPO = "https://github.com/facebookresearch/segment-anything"
SAM_DOWNLOAD = "https://dl.fbaipublicfiles.com/segment_anything"


@dataclass(frozen=True)
class SamConfig:
    name: str
    encoder_embed_dim: int
    encoder_depth: int
    encoder_num_heads: int
    encoder_global_attn_indexes: tuple[int, ...]
    image_size: int = 1024
    patch_size: int = 16
    window_size: int = 14
    prompt_embed_dim: int = 256
    mask_in_chans: int = 16
    decoder_depth: int = 2
    decoder_mlp_dim: int = 2048
    decoder_num_heads: int = 8
    iou_head_depth: int = 3
    iou_head_hidden_dim: int = 256
    checkpoint_file: str | None = None  # the official file name, for messages


SAM_CONFIGS: dict[str, SamConfig] = {
    "vit_h": SamConfig("vit_h", 1280, 32, 16, (7, 15, 23, 31), checkpoint_file="sam_vit_h_4b8939.pth"),
    "vit_l": SamConfig("vit_l", 1024, 24, 16, (5, 11, 17, 23), checkpoint_file="sam_vit_l_0b3195.pth"),
    "vit_b": SamConfig("vit_b", 768, 12, 12, (2, 5, 8, 11), checkpoint_file="sam_vit_b_01ec64.pth"),
    # For tests: random weights, no checkpoint needed.
    "tiny": SamConfig(
        "tiny",
        32,
        2,
        2,
        (1,),
        image_size=64,
        patch_size=8,
        window_size=4,
        prompt_embed_dim=32,
        mask_in_chans=4,
        decoder_mlp_dim=64,
        decoder_num_heads=2,
        iou_head_hidden_dim=32,
    ),
}
REAL_SAM_MODELS = ("vit_h", "vit_l", "vit_b")


def build_sam(config: SamConfig, checkpoint: str | Path | None = None, seed: int = 0):
    """Assemble SAM for ``config``; load ``checkpoint`` (a state dict) or initialise with ``seed``."""
    from functools import partial

    import torch
    from segment_anything.modeling import ImageEncoderViT, MaskDecoder, PromptEncoder, Sam, TwoWayTransformer

    emb = config.image_size // config.patch_size
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        sam = Sam(
            image_encoder=ImageEncoderViT(
                depth=config.encoder_depth,
                embed_dim=config.encoder_embed_dim,
                img_size=config.image_size,
                mlp_ratio=4,
                norm_layer=partial(torch.nn.LayerNorm, eps=1e-6),
                num_heads=config.encoder_num_heads,
                patch_size=config.patch_size,
                qkv_bias=True,
                use_rel_pos=True,
                global_attn_indexes=config.encoder_global_attn_indexes,
                window_size=config.window_size,
                out_chans=config.prompt_embed_dim,
            ),
            prompt_encoder=PromptEncoder(
                embed_dim=config.prompt_embed_dim,
                image_embedding_size=(emb, emb),
                input_image_size=(config.image_size, config.image_size),
                mask_in_chans=config.mask_in_chans,
            ),
            mask_decoder=MaskDecoder(
                num_multimask_outputs=3,
                transformer=TwoWayTransformer(
                    depth=config.decoder_depth,
                    embedding_dim=config.prompt_embed_dim,
                    mlp_dim=config.decoder_mlp_dim,
                    num_heads=config.decoder_num_heads,
                ),
                transformer_dim=config.prompt_embed_dim,
                iou_head_depth=config.iou_head_depth,
                iou_head_hidden_dim=config.iou_head_hidden_dim,
            ),
            pixel_mean=[123.675, 116.28, 103.53],
            pixel_std=[58.395, 57.12, 57.375],
        )
    sam.eval()
    if checkpoint is not None:
        _load_checkpoint(sam, Path(checkpoint), config)
    return sam


def load_sam(model_type: str = "vit_h", checkpoint: str | Path | None = None, device: str = "cpu", seed: int = 0):
    """SAM of ``model_type`` (vit_h, vit_l, vit_b; ``tiny`` for tests) on ``device``.

    The real models need their official checkpoint; without one the error names the flag and the
    file to download. ``tiny`` takes a checkpoint when given, random weights (``seed``) otherwise.
    """
    check_checkpoint(model_type, checkpoint)
    config = SAM_CONFIGS[model_type]
    sam = build_sam(config, checkpoint, seed=seed)
    return sam.to(device)


def check_checkpoint(model_type: str, checkpoint: str | Path | None) -> None:
    """The checks of :func:`load_sam` that need no torch: call before any heavy work."""
    config = SAM_CONFIGS.get(model_type)
    if config is None:
        raise GenlsError(f"--sam-model {model_type}: expected one of {', '.join(REAL_SAM_MODELS)}")
    if checkpoint is None:
        if model_type in REAL_SAM_MODELS:
            raise GenlsError(f"--sam-checkpoint is required for --sam-model {model_type}: {download_hint(config)}")
        return
    p = Path(checkpoint)
    if not p.is_file():
        what = "is a directory" if p.is_dir() else "file not found"
        raise GenlsError(f"--sam-checkpoint {p}: {what}; {download_hint(config)}")
    if p.stat().st_size == 0:
        raise GenlsError(f"--sam-checkpoint {p}: the file is empty; {download_hint(config)}")


def download_hint(config: SamConfig) -> str:
    if not config.checkpoint_file:
        return f"pass the path of a state dict saved from a --sam-model {config.name} SAM"
    f = config.checkpoint_file
    return (
        f"download {f} ({SAM_DOWNLOAD}/{f}, linked from {SAM_REPO}#model-checkpoints) "
        f"and pass --sam-checkpoint /path/to/{f}"
    )


def _load_checkpoint(sam, path: Path, config: SamConfig) -> None:
    import pickle

    import torch

    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError) as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise GenlsError(f"--sam-checkpoint {path}: not a readable SAM checkpoint ({msg})") from None
    if isinstance(state, dict) and "model" in state and isinstance(state["model"], dict):
        state = state["model"]
    if not isinstance(state, dict):
        raise GenlsError(f"--sam-checkpoint {path}: not a SAM state dict")
    try:
        sam.load_state_dict(state)
    except RuntimeError as e:
        first = next((ln.strip() for ln in str(e).splitlines()[1:] if ln.strip()), str(e).splitlines()[0])
        raise GenlsError(
            f"--sam-checkpoint {path}: does not match --sam-model {config.name} ({first[:200]}); "
            f"pass the --sam-model the checkpoint was made for"
        ) from None
