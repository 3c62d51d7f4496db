"""Training settings shared by ae-pretrain and ae-ablate (no torch import: flags are checked fast)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from genls_cli.errors import GenlsError
from genls_cli.models.autoencoder_spec import DEFAULT_LATENT_DIM, NORMS, TRAIN_DECODER_DIMS, TRAIN_ENCODER_DIMS
from genls_cli.settings import setting

LOSSES = ("l1", "l2")
METHODS = ("mlp", "pca")


@dataclass
class TrainConfig:
    """One autoencoder training run; the defaults and help of ae-pretrain's and ae-ablate's flags."""

    latent_dim: int = setting(DEFAULT_LATENT_DIM, "Latent width k.")
    encoder_dims: tuple[int, ...] = setting(
        TRAIN_ENCODER_DIMS,
        "Hidden widths of the encoder, input and latent excluded (the paper's: 256,128,64,32).",
    )
    decoder_dims: tuple[int, ...] = setting(
        TRAIN_DECODER_DIMS,
        "Hidden widths of the decoder, latent and output excluded (the paper's: 32,64,128,256,256).",
    )
    residual: bool = setting(
        True,
        "Residual autoencoder: the PCA map plus the MLPs, starting at PCA's solution and kept only "
        "where it improves on it (--no-residual: the paper's plain MLP).",
    )
    norm: str = setting(
        "layer",
        "Between encoder layers: layer (LayerNorm, default: batch-independent), batch (LangSplat's "
        "BatchNorm, running stats saved) or none.",
    )
    loss: str = setting("l1", "Reconstruction term: l1 or l2 (mean over the 512 dims).")
    cos_weight: float = setting(0.1, "Weight of the (1 - cosine) term added to the loss.")
    # None: auto (genls_cli.ae.train.auto_epochs: a step budget)
    epochs: int | None = setting(
        None, "Maximum number of passes over the training features (default: enough for 8000 steps, 100 to 500)."
    )
    batch_size: int = setting(4096, "Global batch size (split evenly over torchrun processes).")
    lr: float = setting(1e-3, "Adam learning rate (constant).")
    patience: int = setting(10, "Stop after this many epochs without a held-out improvement (0: never stop early).")
    val_share: float = setting(
        0.1,
        "Without --val-scenes: the share of the training features held out for early stopping and "
        "the best checkpoint (0: none, the last epoch is kept).",
    )
    seed: int = 0
    buffer_rows: int = setting(
        262144,
        "Shuffle pool size in feature rows (1 KiB each): the bound on training rows held in memory per process.",
    )
    feature_dim: int = setting(512, "Expected feature width (512 for CLIP ViT-B/16).")
    eval_batch: int = 65536
    # or "pca": the closed-form linear autoencoder (genls_cli.ae.linear)
    method: str = setting(
        "mlp",
        "mlp: train the MLP autoencoder; pca: write the closed-form linear one (the principal subspace "
        "of the features, streamed; seconds, no training), in the same file format.",
    )
    # continue from this autoencoder (its architecture replaces the widths above)
    init: str | None = setting(
        None,
        "Continue from this genls autoencoder (its architecture and weights; the widths flags are "
        "ignored): adapt a pretrained one to new scenes; early stopping usually ends it in a few "
        "epochs. The output records the lineage.",
    )

    def check(self, world: int = 1) -> None:
        if self.norm not in NORMS:
            raise GenlsError(f"--norm {self.norm}: expected one of {', '.join(NORMS)}")
        if self.loss not in LOSSES:
            raise GenlsError(f"--loss {self.loss}: expected one of {', '.join(LOSSES)}")
        if not math.isfinite(self.cos_weight) or self.cos_weight < 0:
            raise GenlsError(f"--cos-weight {self.cos_weight}: expected a finite number >= 0")
        if not math.isfinite(self.val_share) or not 0 <= self.val_share < 0.5:
            raise GenlsError(f"--val-share {self.val_share}: expected a number in [0, 0.5)")
        if not math.isfinite(self.lr) or self.lr <= 0:
            raise GenlsError(f"--lr {self.lr}: expected a positive number")
        if self.method not in METHODS:
            raise GenlsError(f"--method {self.method}: expected one of {', '.join(METHODS)}")
        if self.method == "pca" and self.init is not None:
            raise GenlsError("--init continues training an autoencoder; --method pca has no training to continue")
        for name in ("epochs", "batch_size", "latent_dim", "buffer_rows", "feature_dim", "eval_batch"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise GenlsError(f"--{name.replace('_', '-')} {getattr(self, name)}: expected >= 1")
        if self.batch_size % world:
            raise GenlsError(
                f"--batch-size {self.batch_size} is the global batch and must be divisible "
                f"by the number of processes ({world})"
            )
        if self.buffer_rows < self.batch_size // world:
            raise GenlsError(
                f"--buffer-rows {self.buffer_rows} must hold at least one per-process batch "
                f"({self.batch_size // world} rows)"
            )

    def fingerprint(self) -> dict[str, Any]:
        """What a resumed run must share with the run that wrote the resume state."""
        d = asdict(self)
        for k in ("epochs", "patience", "eval_batch"):
            d.pop(k)
        d["encoder_dims"], d["decoder_dims"] = list(self.encoder_dims), list(self.decoder_dims)
        return d


def parse_dims(text: str, what: str = "--dims") -> list[int]:
    try:
        dims = [int(t) for t in text.replace(" ", "").split(",") if t]
    except ValueError:
        raise GenlsError(f"{what} {text!r}: expected comma-separated integers, e.g. 1,2,4,8,16") from None
    if not dims or any(d < 1 for d in dims):
        raise GenlsError(f"{what} {text!r}: expected positive integers")
    return dims
