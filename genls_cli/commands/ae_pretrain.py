"""genls ae-pretrain: one autoencoder for the features of many scenes (Gen-LangSplat)."""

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
    fmt,
    print_split,
    quiet_on_other_ranks,
    world_size,
)
from genls_cli.commands._common import DeviceOpt, JsonOpt, QuietOpt, SeedOpt, console, emit_json, setting_option


def ae_pretrain(
    feature_dirs: DirsArg,
    output: Annotated[
        Path,
        typer.Option(
            "--output",
            "-o",
            help="Checkpoint to write (.safetensors); rewritten atomically at every held-out improvement.",
        ),
    ],
    latent_dim: Annotated[
        int, setting_option(TrainConfig, "latent_dim", "--latent-dim", "-k")
    ] = TrainConfig.latent_dim,
    encoder_dims: EncOpt = ENCODER_DIMS,
    decoder_dims: DecOpt = DECODER_DIMS,
    norm: NormOpt = TrainConfig.norm,
    residual: ResidualOpt = TrainConfig.residual,
    loss: LossOpt = TrainConfig.loss,
    cos_weight: CosOpt = TrainConfig.cos_weight,
    epochs: EpochsOpt = TrainConfig.epochs,
    batch_size: BatchOpt = TrainConfig.batch_size,
    lr: LrOpt = TrainConfig.lr,
    val_scenes: ValOpt = None,
    allow_shared_parent: SharedParentOpt = False,
    patience: PatienceOpt = TrainConfig.patience,
    val_share: Annotated[float, setting_option(TrainConfig, "val_share", "--val-share")] = TrainConfig.val_share,
    buffer_rows: BufferOpt = TrainConfig.buffer_rows,
    feature_dim: FeatDimOpt = TrainConfig.feature_dim,
    method: Annotated[str, setting_option(TrainConfig, "method", "--method")] = TrainConfig.method,
    init: Annotated[Path | None, setting_option(TrainConfig, "init", "--init", show_default=False)] = TrainConfig.init,
    resume: Annotated[
        bool, typer.Option("--resume", help="Continue from OUTPUT.resume (written after every epoch) if it exists.")
    ] = False,
    device: DeviceOpt = "auto",
    seed: SeedOpt = 0,
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Pretrain ONE language autoencoder (512 -> k -> 512) across scenes; no per-scene training later.

    Features are streamed file by file through a shuffle pool (--buffer-rows), whole scenes given
    with --val-scenes are held out for early stopping and the reported metrics. Data-parallel with
    torchrun (gloo on CPU, NCCL on GPU); only rank 0 writes and prints.

    Example:
      genls ae-pretrain train/*/ -o ae.safetensors --latent-dim 16 --val-scenes 'val/*'
      torchrun --nproc_per_node 4 -m genls_cli ae-pretrain train/*/ -o ae.safetensors
    """
    from genls_cli.ae.config import parse_dims
    from genls_cli.ae.data import split_scenes
    from genls_cli.settings import from_flags

    with quiet_on_other_ranks():
        cfg = from_flags(
            TrainConfig,
            locals(),
            encoder_dims=tuple(parse_dims(encoder_dims, "--encoder-dims")),
            decoder_dims=tuple(parse_dims(decoder_dims, "--decoder-dims")),
            init=None if init is None else str(init),
        )
        cfg.check(world_size())
        train, val = split_scenes(feature_dirs, val_scenes or [], feature_dim, allow_shared_parent)
        print_split(train, val)
        from genls_cli.ae.distributed import init_distributed
        from genls_cli.ae.pretrain import pretrain
        from genls_cli.ae.train import resume_path

        check_ae_outputs([output, resume_path(output)], [], [*train, *val])

        dist = init_distributed(device)
        try:
            if dist.is_main:
                unvalidated = not val and method != "pca" and val_share == 0
                _notices(resume and not resume_path(output).exists(), resume_path(output), unvalidated)
            with TrainProgress(dist.is_main) as bar:
                res = pretrain(train, val, cfg, output, dist=dist, resume=resume, on_event=bar)
            _finish(dist, res, train, val, json_out)
        finally:
            dist.close()


def _finish(dist, res, train: list, val: list, json_out: bool) -> None:
    """Rank 0 reports; then every rank meets the others, so the group is torn down together (a
    rank that left while rank 0 was still reporting aborted in gloo)."""
    if dist.is_main:
        _report(res)
        if json_out:
            emit_json(
                {
                    **res.to_json(),
                    "training_scenes": [s.summary() for s in train],
                    "heldout_scenes": [s.summary() for s in val],
                }
            )
    dist.barrier()


def _notices(nothing_to_resume: bool, resume_file: Path, unvalidated: bool) -> None:
    """What rank 0 says before training: a --resume without a resume file, a run without held-out scenes."""
    if nothing_to_resume:
        console().print(f"no {resume_file}: nothing to resume, starting from scratch", markup=False)
    if unvalidated:
        console().print(
            "warning: no --val-scenes and --val-share 0: no held-out metrics and no early stopping; "
            "the checkpoint is rewritten after every epoch",
            markup=False,
        )


def _report(res) -> None:
    from rich.table import Table

    t = Table(
        title=f"{res.output}  (best epoch {res.best_epoch} of {res.epochs_run}"
        f"{', stopped early' if res.stopped_early else ''})"
    )
    for col in ("", "MSE", "cosine", "loss", "features"):
        t.add_column(col, justify="right")
    rows = [("train (running)", res.train), ("held-out scenes", res.heldout)]
    for name, m in rows + ([("validation share", res.validation)] if res.validation else []):
        t.add_row(name, fmt(m, "mse", ".3e"), fmt(m, "cosine", ".4f"), fmt(m, "loss", ".5f"), fmt(m, "features", "d"))
    console().print(t)
    console().print(
        f"weights sha256 {res.weights_sha256}  ({res.samples_per_s:,.0f} samples/s, {res.world_size} process(es))",
        markup=False,
    )
