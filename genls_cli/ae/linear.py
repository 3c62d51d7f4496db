"""The closed-form linear autoencoder (``genls ae-pretrain --method pca``).

The k-dim principal subspace of the training features' second moment E[f fᵀ] (uncentered:
features are unit vectors whose mean is long, 0.8-0.9 for CLIP, so the subspace takes the mean
direction in as its first axis), from moments streamed file by file in float64
(:class:`genls_cli.models.feature_stats.Moments`) over any number of scenes. With U (D, k) its
orthonormal basis the autoencoder is::

    encode(f) = normalize(Uᵀ f)        decode(z) = normalize(U z)

so decode(encode(f)) = P f / |P f| with P = U Uᵀ: the latent's normalisation loses nothing, and
of all autoencoders whose decoder is linear and bias-free it gives every feature the highest
cosine. It is written as a genls autoencoder with no hidden layers (encoder one Linear D -> k,
decoder one Linear k -> D, biases zero: docs/design.md, "Autoencoder fidelity"), so every command
and both runtimes use it unchanged. Under torchrun each process sums the moments of its shard.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from genls_cli.ae.config import TrainConfig
from genls_cli.ae.data import RowSource, Scene, partition
from genls_cli.ae.distributed import Dist
from genls_cli.models.autoencoder import LanguageAutoencoder, save_autoencoder
from genls_cli.models.feature_stats import FeatureStats, Moments, principal_basis


def scene_moments(scenes: Sequence[Scene], feature_dim: int, dist: Dist) -> Moments:
    """Moments of every row of ``scenes`` (each process reads its shard of the files; summed)."""
    from genls_cli.ae.train import reduce_moments

    files = [f for s in scenes for f in s.files]
    src = RowSource(files, feature_dim, cache_rows=0)
    mom = Moments(feature_dim)
    for i in partition(files, dist.world, 0)[dist.rank]:
        mom.add(src.load(i))
    return reduce_moments(mom, dist)


def pca_autoencoder(mom: Moments, k: int) -> tuple[LanguageAutoencoder, float]:
    """(the linear autoencoder of the k-dim principal subspace of the moments' E[f fᵀ], the share
    of E|f|² that subspace holds)."""
    d = len(mom.s1)
    k = min(k, d)
    u, explained = principal_basis(mom, k)
    model = LanguageAutoencoder(d, k, (), (), "none")
    with torch.no_grad():
        model.encoder[0].weight.copy_(torch.from_numpy(u.T.astype(np.float32)))
        model.decoder[0].weight.copy_(torch.from_numpy(u.astype(np.float32)))
        model.encoder[0].bias.zero_()
        model.decoder[0].bias.zero_()
    return model.eval(), explained


def fit_pca(
    train: Sequence[Scene],
    val: Sequence[Scene],
    cfg: TrainConfig,
    output: str | Path,
    dist: Dist | None = None,
    on_event: Callable[..., None] | None = None,
    moments: Moments | None = None,
):
    """Write the PCA autoencoder of ``train`` to ``output`` (rank 0) with its train and held-out
    metrics (the same measures as a trained one); returns a TrainResult. ``moments``: those of
    ``train`` when the caller has them (:func:`scene_moments`)."""
    from genls_cli.ae.train import TrainResult, evaluate_scenes

    dist = dist or Dist()
    t0 = time.perf_counter()
    mom = moments if moments is not None else scene_moments(train, cfg.feature_dim, dist)
    model, explained = pca_autoencoder(mom, cfg.latent_dim)
    model.to(dist.device)
    seconds = time.perf_counter() - t0
    metrics = {
        name: evaluate_scenes(model, scenes, cfg.loss, cfg.cos_weight, cfg.eval_batch, dist, cfg.feature_dim)["overall"]
        if scenes
        else None
        for name, scenes in (("train", train), ("heldout", val))
    }
    meta = {
        "kind": "genls linear autoencoder: principal subspace of the training features (ae-pretrain --method pca)",
        "method": "pca",
        "lineage": None,
        "loss": {"reconstruction": cfg.loss, "cos_weight": cfg.cos_weight, "formula": "closed form (metrics only)"},
        "training": {
            "scenes": [s.summary() for s in train],
            "features": mom.n,
            "heldout_scenes": [s.summary() for s in val],
            "heldout_features": sum(s.rows for s in val),
            "explained_energy": explained,
            "seconds": round(seconds, 3),
            "world_size": dist.world,
            "feature_dim": cfg.feature_dim,
            "finished": True,
            "epochs_run": 0,
            "best_epoch": 0,
        },
        "metrics": metrics,
    }
    sha = ""
    if dist.is_main:
        sha = save_autoencoder(output, model.cpu(), meta, FeatureStats.from_moments(mom))
    dist.barrier()
    if on_event:
        on_event("pca", features=mom.n, seconds=seconds, explained=explained)
    return TrainResult(
        output=Path(output),
        weights_sha256=dist.gather_objects(sha)[0],
        best_epoch=0,
        epochs_run=0,
        stopped_early=False,
        train=metrics["train"],
        heldout=metrics["heldout"],
        samples_per_s=mom.n / seconds if seconds else 0.0,
        world_size=dist.world,
        meta=meta,
        latent_dim=model.latent_dim,
    )
