"""genls ae-ablate: held-out MSE and cosine against the latent dim k (the paper's ablation)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from genls_cli.ae.config import TrainConfig
from genls_cli.commands._ae import (
    DECODER_DIMS,
    ENCODER_DIMS,
    BatchOpt,
    BufferOpt,
    CosOpt,
    DecOpt,
    DirsArg,
    EncOpt,
    EpochsOpt,
    FeatDimOpt,
    LossOpt,
    LrOpt,
    NormOpt,
    PatienceOpt,
    ResidualOpt,
    SharedParentOpt,
    TrainProgress,
    ValOpt,
    check_ae_outputs,
    print_split,
    quiet_on_other_ranks,
    world_size,
)
from genls_cli.commands._common import DeviceOpt, JsonOpt, QuietOpt, SeedOpt, console, emit_json


def ae_ablate(
    feature_dirs: DirsArg,
    output: Annotated[
        Path,
        typer.Option(
            "--output",
            "-o",
            help="Output directory: ae_k<k>.safetensors and pca_k<k>.safetensors per k, ablation.csv, "
            "ablation.json, ablation.png.",
        ),
    ],
    dims: Annotated[
        str, typer.Option("--dims", help="Latent dims to train, comma-separated.")
    ] = "1,2,3,4,8,16,32,64,128",
    val_scenes: ValOpt = None,
    allow_shared_parent: SharedParentOpt = False,
    knee_eps: Annotated[
        float, typer.Option("--knee-eps", help="Knee: the smallest k whose held-out cosine is within this of the best.")
    ] = 0.01,
    encoder_dims: EncOpt = ENCODER_DIMS,
    decoder_dims: DecOpt = DECODER_DIMS,
    norm: NormOpt = TrainConfig.norm,
    residual: ResidualOpt = TrainConfig.residual,
    loss: LossOpt = TrainConfig.loss,
    cos_weight: CosOpt = TrainConfig.cos_weight,
    epochs: EpochsOpt = TrainConfig.epochs,
    batch_size: BatchOpt = TrainConfig.batch_size,
    lr: LrOpt = TrainConfig.lr,
    patience: PatienceOpt = TrainConfig.patience,
    buffer_rows: BufferOpt = TrainConfig.buffer_rows,
    feature_dim: FeatDimOpt = TrainConfig.feature_dim,
    device: DeviceOpt = "auto",
    seed: SeedOpt = 0,
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Train one autoencoder per latent dim on the same scenes; compare them on held-out scenes.

    Hidden layers narrower than k are widened to k for that run. The knee is the smallest k whose
    held-out cosine is within --knee-eps of the best one. Table on stderr, JSON on stdout (--json),
    CSV and a PNG plot in the output directory.

    Example:
      genls ae-ablate train/*/ --dims 1,2,4,8,16,32,64 --val-scenes 'val/*' -o ablation/
    """
    from genls_cli.ae.config import parse_dims
    from genls_cli.ae.data import split_scenes
    from genls_cli.errors import GenlsError
    from genls_cli.settings import from_flags

    with quiet_on_other_ranks():
        ks = parse_dims(dims)
        cfg = from_flags(
            TrainConfig,
            locals(),
            encoder_dims=tuple(parse_dims(encoder_dims, "--encoder-dims")),
            decoder_dims=tuple(parse_dims(decoder_dims, "--decoder-dims")),
        )
        for k in ks:
            TrainConfig(**{**cfg.__dict__, "latent_dim": k}).check(world_size())
        if not val_scenes:
            raise GenlsError("ae-ablate measures on held-out scenes: give at least one --val-scenes DIR")
        if output.exists() and not output.is_dir():
            raise GenlsError(f"{output}: exists and is not a directory")
        train, val = split_scenes(feature_dirs, val_scenes, feature_dim, allow_shared_parent)
        print_split(train, val)
        check_ae_outputs(_outputs(output, ks), [output], [*train, *val])
        from genls_cli.ae.ablate import run_ablation
        from genls_cli.ae.distributed import init_distributed

        dist = init_distributed(device)
        try:
            with TrainProgress(dist.is_main, "ablation") as bar:
                doc = run_ablation(train, val, cfg, ks, output, dist=dist, eps=knee_eps, on_event=bar)
            if dist.is_main:
                _table(doc)
                if json_out:
                    emit_json(doc)
        finally:
            dist.close()


def _outputs(output: Path, ks: list[int]) -> list[Path]:
    """Every file an ablation over ``ks`` writes into ``output``."""
    return (
        [output / f"ae_k{k}.safetensors" for k in ks]
        + [output / f"ae_k{k}.safetensors.resume" for k in ks]
        + [output / f"pca_k{k}.safetensors" for k in ks]
        + [output / f"ablation.{ext}" for ext in ("csv", "json", "png")]
    )


def _table(doc) -> None:
    from rich.table import Table

    t = Table(
        title=f"latent-dim ablation on {len(doc['heldout_scenes'])} held-out scene(s)  "
        f"(knee k={doc['knee']}: {doc['knee_rule']})"
    )
    for col in (
        "k",
        "held-out MSE",
        "held-out cosine",
        "PCA cosine",
        "neighbours kept",
        "PCA neighbours",
        "train cosine",
        "best epoch",
        "parameters",
        "",
    ):
        t.add_column(col, justify="right")
    for r in doc["rows"]:
        t.add_row(
            str(r["latent_dim"]),
            f"{r['heldout_mse']:.3e}",
            f"{r['heldout_cosine']:.4f}",
            f"{r['pca_heldout_cosine']:.4f}",
            f"{r['heldout_neighbours_kept']:.3f}",
            f"{r['pca_heldout_neighbours_kept']:.3f}",
            f"{r['train_cosine']:.4f}",
            f"{r['best_epoch']}/{r['epochs_run']}",
            f"{r['parameters']:,}",
            "knee" if r["knee"] else "",
        )
    console().print(t)
    console().print(f"wrote {doc['csv']}, {doc['plot']}, {doc['json']}", markup=False)
