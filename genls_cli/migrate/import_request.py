"""What ``genls import`` is asked, importable without torch or numpy (``--help`` reads its
defaults and help: genls_cli/settings.py)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from genls_cli.errors import GenlsError
from genls_cli.settings import setting

SOURCES = ("auto", "langsplat", "langsplatv2", "occam")
LATENT_MAX = 64  # a 13-item checkpoint whose language tensor is at most this wide holds LangSplat latents


@dataclass
class ImportRequest:
    """The checkpoints, the output and the flags of one import (docs/design.md, "Importing
    LangSplat-family results")."""

    checkpoints: list[Path]
    output: Path
    source: str = setting(
        "auto",
        f"What the checkpoints are; auto: 14 items are LangSplatV2, 13 are LangSplat when the language tensor is "
        f"at most {LATENT_MAX} wide, else Occam's LGS.",
    )
    autoencoder: Path | None = None  # LangSplat's best_ckpt.pth, or a folder holding it
    ae: Path | None = None  # a genls autoencoder for 512-d features
    ae_out: Path | None = None  # where LangSplat's converted autoencoder goes
    topk: int = setting(4, "LangSplatV2: codebook entries kept per layer (TOPK of its train.sh).")
    device: str = "cpu"

    def check(self) -> None:
        if str(self.source) not in SOURCES:
            raise GenlsError(f"--from {self.source}: expected one of {', '.join(SOURCES)}")
        if self.topk < 1:
            raise GenlsError(f"--topk {self.topk}: must be at least 1")

    def default_ae_out(self) -> Path:
        return self.ae_out or self.output.with_name(self.output.stem + ".ae.safetensors")
