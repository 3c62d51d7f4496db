"""``genls ae-pretrain``'s one library entry: the MLP autoencoder trained (genls_cli/ae/train.py)
or the closed-form PCA one written (genls_cli/ae/linear.py), whichever ``cfg.method`` names. It
lives apart from both so that neither imports the other's caller (pca.py builds on train.py)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from genls_cli.ae.config import TrainConfig
from genls_cli.ae.data import Scene
from genls_cli.ae.distributed import Dist
from genls_cli.ae.train import Event, TrainResult, train_autoencoder


def pretrain(
    train_scenes: Sequence[Scene],
    val_scenes: Sequence[Scene],
    cfg: TrainConfig,
    output: str | Path,
    dist: Dist | None = None,
    resume: bool = False,
    on_event: Event | None = None,
) -> TrainResult:
    """``genls ae-pretrain``: the MLP trained (:func:`genls_cli.ae.train.train_autoencoder`) or, for
    ``cfg.method == "pca"``, the closed-form linear autoencoder (:func:`genls_cli.ae.linear.fit_pca`)."""
    if cfg.method == "pca":
        from genls_cli.ae.linear import fit_pca

        cfg.check((dist or Dist()).world)
        return fit_pca(train_scenes, val_scenes, cfg, output, dist, on_event)
    return train_autoencoder(train_scenes, val_scenes, cfg, output, dist, resume, on_event)
