"""Training settings shared by ae-pretrain and ae-ablate (no torch import: flags are checked fast)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from genls_cli.errors import GenlsError
from genls_cli.models.autoencoder_spec import DEFAULT_DECODER_DIMS, DEFAULT_ENCODER_DIMS, NORMS

LOSSES = ("l1", "l2")
METHODS = ("mlp", "pca")


@dataclass
class TrainConfig:
    latent_dim: int = 16
    encoder_dims: tuple[int, ...] = DEFAULT_ENCODER_DIMS
    decoder_dims: tuple[int, ...] = DEFAULT_DECODER_DIMS
    norm: str = "layer"
    loss: str = "l1"
    cos_weight: float = 0.1
    epochs: int | None = None  # None: auto (genls_cli.ae.train.auto_epochs: a step budget)
    batch_size: int = 4096
    lr: float = 1e-3
    patience: int = 10
    seed: int = 0
    buffer_rows: int = 262144
    feature_dim: int = 512
    eval_batch: int = 65536
    method: str = "mlp"  # or "pca": the closed-form linear autoencoder (genls_cli.ae.pca)
    init: str | None = None  # continue from this autoencoder (its architecture replaces the widths above)

    def check(self, world: int = 1) -> None:
        if self.norm not in NORMS:
            raise GenlsError(f"--norm {self.norm}: expected one of {', '.join(NORMS)}")
        if self.loss not in LOSSES:
            raise GenlsError(f"--loss {self.loss}: expected one of {', '.join(LOSSES)}")
        if not math.isfinite(self.cos_weight) or self.cos_weight < 0:
            raise GenlsError(f"--cos-weight {self.cos_weight}: expected a finite number >= 0")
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
