"""What ae-pretrain, ae-ablate, ae-eval and ae-info share: training flags, rank handling, progress."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated

import typer

from genls_cli.commands._common import console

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
EncOpt = Annotated[
    str,
    typer.Option(
        "--encoder-dims",
        help="Hidden widths of the encoder, input and latent excluded (LangSplat: 512-256-128-64-32-k).",
    ),
]
DecOpt = Annotated[
    str,
    typer.Option(
        "--decoder-dims",
        help="Hidden widths of the decoder, latent and output excluded (LangSplat: k-32-64-128-256-256-512).",
    ),
]
NormOpt = Annotated[
    str,
    typer.Option(
        "--norm",
        help="Between encoder layers: layer (LayerNorm, default: batch-"
        "independent), batch (LangSplat's BatchNorm, running stats saved) or none.",
    ),
]
LossOpt = Annotated[str, typer.Option("--loss", help="Reconstruction term: l1 or l2 (mean over the 512 dims).")]
CosOpt = Annotated[float, typer.Option("--cos-weight", help="Weight of the (1 - cosine) term added to the loss.")]
EpochsOpt = Annotated[
    int | None,
    typer.Option(
        "--epochs",
        show_default="auto",
        help="Maximum number of passes over the training features (default: enough for 8000 steps, 100 to 500).",
    ),
]
BatchOpt = Annotated[
    int, typer.Option("--batch-size", help="Global batch size (split evenly over torchrun processes).")
]
LrOpt = Annotated[float, typer.Option("--lr", help="Adam learning rate (constant).")]
PatienceOpt = Annotated[
    int,
    typer.Option(
        "--patience", help="Stop after this many epochs without a held-out improvement (0: never stop early)."
    ),
]
BufferOpt = Annotated[
    int,
    typer.Option(
        "--buffer-rows",
        help="Shuffle pool size in feature rows (1 KiB each): the bound on training rows held in memory per process.",
    ),
]
FeatDimOpt = Annotated[int, typer.Option("--feature-dim", help="Expected feature width (512 for CLIP ViT-B/16).")]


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


def check_ae_outputs(files: list[Path], dirs: list[Path], scenes) -> None:
    """The outputs of a training command must not be, or lie in, the feature folders it reads."""
    from genls_cli.output_guard import check_outputs

    check_outputs(
        files=files, dirs=dirs, reads=[f.path for s in scenes for f in s.files], protect=[s.path for s in scenes]
    )


def fmt(m: dict | None, key: str, spec: str) -> str:
    return "-" if not m else format(m[key], spec)


NOTES = {  # one stderr line per event of genls_cli.ae.train and genls_cli.ae.pca
    "batch_shrunk": "batch {requested} is more than the training features allow; "
    "using {batch} ({steps} steps per epoch)",
    "pca": "principal subspace of {features} features in {seconds:.2f} s ({explained:.1%} of their energy)",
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
            tr, he = kw["train"], kw["heldout"]
            console().print(
                f"  epoch {kw['epoch']:>3}  train mse {fmt(tr, 'mse', '.3e')} cos {fmt(tr, 'cosine', '.4f')}"
                f"  held-out mse {fmt(he, 'mse', '.3e')} cos {fmt(he, 'cosine', '.4f')}"
                + ("  saved" if kw["improved"] else ""),
                markup=False,
                highlight=False,
            )
