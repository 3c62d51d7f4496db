"""What ae-pretrain, ae-ablate, ae-eval and ae-info share: training flags, rank handling, progress."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated

import typer

from genls_cli.ae.config import TrainConfig
from genls_cli.commands._common import comma_list, console, setting_option

DirsArg = Annotated[
    list[Path],
    typer.Argument(
        help="Scene feature directories: a scene root holding language_features/, or that folder itself "
        "(genls <stem>.npz or LangSplat <stem>_f.npy).",
        show_default=False,
    ),
]
ValOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--val-scenes",
        "--val",
        help="Held-out scene directories: a comma list (a,b), a QUOTED glob ('val/*', "
        "expanded by genls; unquoted, the shell would make all but the first training scenes), or the flag "
        "repeated. Whole scenes, never trained on; early stopping and the reported held-out metrics use them. "
        "A training scene in the folder of a held-out one is refused (see --allow-shared-parent).",
        show_default=False,
    ),
]
SharedParentOpt = Annotated[
    bool,
    typer.Option(
        "--allow-shared-parent",
        help="Allow training scenes in the same folder as a held-out scene (by default "
        "refused: it is what an unquoted --val-scenes glob looks like after the shell expanded it).",
    ),
]
EncOpt = Annotated[str, setting_option(TrainConfig, "encoder_dims", "--encoder-dims")]
DecOpt = Annotated[str, setting_option(TrainConfig, "decoder_dims", "--decoder-dims")]
NormOpt = Annotated[str, setting_option(TrainConfig, "norm", "--norm")]
ResidualOpt = Annotated[bool, setting_option(TrainConfig, "residual", "--residual/--no-residual")]
LossOpt = Annotated[str, setting_option(TrainConfig, "loss", "--loss")]
CosOpt = Annotated[float, setting_option(TrainConfig, "cos_weight", "--cos-weight")]
EpochsOpt = Annotated[int | None, setting_option(TrainConfig, "epochs", "--epochs", show_default="auto")]
BatchOpt = Annotated[int, setting_option(TrainConfig, "batch_size", "--batch-size")]
LrOpt = Annotated[float, setting_option(TrainConfig, "lr", "--lr")]
PatienceOpt = Annotated[int, setting_option(TrainConfig, "patience", "--patience")]
BufferOpt = Annotated[int, setting_option(TrainConfig, "buffer_rows", "--buffer-rows")]
FeatDimOpt = Annotated[int, setting_option(TrainConfig, "feature_dim", "--feature-dim")]
# the defaults of the two widths flags, as comma lists (ae-pretrain and ae-ablate write them after '=')
ENCODER_DIMS = comma_list(TrainConfig.encoder_dims)
DECODER_DIMS = comma_list(TrainConfig.decoder_dims)


def rank() -> int:
    return int(os.environ.get("RANK", "0") or 0)


def world_size() -> int:
    """The number of torchrun processes (1 outside torchrun)."""
    return max(1, int(os.environ.get("WORLD_SIZE", "1") or 1))


@contextlib.contextmanager
def quiet_on_other_ranks() -> Iterator[None]:
    """Under torchrun only rank 0 reports: other ranks exit with the same code, silently."""
    from genls_cli.errors import GenlsError

    try:
        yield
    except GenlsError as e:
        if rank() != 0:
            raise typer.Exit(e.exit_code) from None
        raise


def print_split(train, val) -> None:
    """The training and held-out scenes, one line each, on rank 0."""
    from genls_cli.ae.data import describe_split

    if rank() == 0:
        for line in describe_split(train, val):
            console().print(line, markup=False, highlight=False)


def check_ae_outputs(files: list[Path], dirs: list[Path], scenes) -> None:
    """The outputs of a training command must not be, or lie in, the feature folders it reads."""
    from genls_cli.output_guard import check_outputs

    check_outputs(
        files=files, dirs=dirs, reads=[f.path for s in scenes for f in s.files], protect=[s.path for s in scenes]
    )


def fmt(m: dict | None, key: str, spec: str) -> str:
    return "-" if not m else format(m[key], spec)


NOTES = {  # one stderr line per event of genls_cli.ae.train and genls_cli.ae.linear
    "batch_shrunk": "batch {requested} is more than the training features allow; "
    "using {batch} ({steps} steps per epoch)",
    "pca": "principal subspace of {features} features in {seconds:.2f} s ({explained:.1%} of their energy)",
    "start_point": "starting from {start}: {where} loss {loss:.5f} cos {cosine:.4f} (kept unless an epoch beats it)",
    "start_kept": "no epoch beat {start} on the {where} in {epochs} epochs: the result is {start} itself "
    "(the training features may be too few for more; more epochs or --patience may help)",
}


class TrainProgress:
    """The event callback of genls_cli.ae.train drawn as a rich progress bar (rank 0 only)."""

    def __init__(self, enabled: bool, label: str = "ae-pretrain") -> None:
        self.enabled = enabled
        self.label = label
        self.bar = None
        self.task = None
        self._stack = contextlib.ExitStack()

    def __enter__(self) -> TrainProgress:
        if self.enabled:
            from genls_cli.commands._common import progress

            self.bar = self._stack.enter_context(progress())
        return self

    def __exit__(self, *exc) -> None:
        self._stack.close()

    def __call__(self, event: str, **kw) -> None:
        if not self.enabled or self.bar is None:
            return
        if event == "ablation_dim":
            self.label = f"k={kw['latent_dim']}"
        elif event in NOTES:
            console().print(f"{self.label}: " + NOTES[event].format(**kw), markup=False, soft_wrap=True)
        elif event == "start":
            total = (kw["epochs"] - kw["start_epoch"]) * kw["steps"]
            if self.task is not None:
                self.bar.remove_task(self.task)
            self.task = self.bar.add_task(self.label, total=total, status="")
            console().print(
                f"{self.label}: {kw['train_rows']} training and {kw['val_rows']} held-out features, "
                f"{kw['steps']} steps per epoch, {kw['epochs']} epochs, {kw['params']} parameters, "
                f"{kw['world']} process(es)"
                + (
                    f", resuming at epoch {kw['start_epoch'] + 1} step {kw['start_step']}"
                    if kw.get("start_step")
                    else f", resuming after epoch {kw['start_epoch']}"
                    if kw["start_epoch"]
                    else ""
                ),
                markup=False,
            )
        elif event == "step":
            if kw["step"] % 20 == 0 or kw["step"] == kw["steps"] - 1:
                self.bar.update(self.task, status=f"epoch {kw['epoch'] + 1} loss {float(kw['loss']):.5f}")
            self.bar.advance(self.task)
        elif event == "epoch":
            tr, he = kw["train"], kw.get("heldout", kw.get("validation"))
            console().print(
                f"  epoch {kw['epoch']:>3}  train mse {fmt(tr, 'mse', '.3e')} cos {fmt(tr, 'cosine', '.4f')}"
                f"  {'held-out' if 'heldout' in kw else 'validation'} mse {fmt(he, 'mse', '.3e')}"
                f" cos {fmt(he, 'cosine', '.4f')}" + ("  saved" if kw["improved"] else ""),
                markup=False,
                highlight=False,
            )
