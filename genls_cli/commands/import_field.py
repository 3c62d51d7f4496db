"""``genls import``: LangSplat, LangSplatV2 and Occam's LGS checkpoints as a genls language field."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from genls_cli.choices import Source
from genls_cli.commands._common import DeviceOpt, JsonOpt, emit_json, log, setting_option
from genls_cli.migrate.import_request import ImportRequest

_AE = "Autoencoders"


def import_field(
    checkpoints: Annotated[
        list[Path],
        typer.Argument(
            help="The level checkpoints in order s, m, l (LangSplat's runs 1, 2, 3); or output/<scene> for the "
            "runs output/<scene>_1/2/3; or a folder holding those runs or Occam's chkpnt<it>_langfeat_1/2/3.pth; "
            "or one RGB-only checkpoint or 3DGS PLY (a plain scene).",
            show_default=False,
        ),
    ],
    output: Annotated[
        Path, typer.Option("--output", "-o", show_default=False, help="Output PLY: the genls field (or scene).")
    ],
    source: Annotated[Source, setting_option(ImportRequest, "source", "--from", case_sensitive=False)] = (
        ImportRequest.source
    ),
    autoencoder: Annotated[
        Path | None,
        typer.Option(
            "--autoencoder",
            show_default=False,
            rich_help_panel=_AE,
            help="LangSplat: its autoencoder best_ckpt.pth, or a folder holding it (ckpt/<scene>/ or "
            "<scene>/ae_ckpt/).",
        ),
    ] = None,
    ae: Annotated[
        Path | None,
        typer.Option(
            "--ae",
            show_default=False,
            rich_help_panel=_AE,
            help="LangSplatV2, Occam: the genls autoencoder (genls ae-pretrain) that compresses the 512-d features.",
        ),
    ] = None,
    ae_out: Annotated[
        Path | None,
        typer.Option(
            "--ae-out",
            show_default=False,
            rich_help_panel=_AE,
            help="LangSplat: where its converted autoencoder is written (default: OUTPUT with .ae.safetensors).",
        ),
    ] = None,
    topk: Annotated[int, setting_option(ImportRequest, "topk", "--topk", min=1)] = ImportRequest.topk,
    device: DeviceOpt = "cpu",
    json_out: JsonOpt = False,
) -> None:
    """Import a LangSplat, LangSplatV2 or Occam's LGS result: query, view, eval and pca-viz it then.

    LangSplat's 3-d latents are kept as trained and its autoencoder is converted (written beside
    the field); 512-d features are compressed with a genls autoencoder and its reconstruction
    cosine is reported. Checkpoints are loaded as weights only: nothing is unpickled.

    Example (LangSplat): genls import output/teatime --autoencoder autoencoder/ckpt/teatime -o teatime.ply

    Example (LangSplatV2): genls import output/teatime_0_1/chkpnt10000.pth output/teatime_0_2/chkpnt10000.pth
    output/teatime_0_3/chkpnt10000.pth --ae ae.safetensors -o teatime.ply

    Example (Occam's LGS): genls import output/teatime --from occam --ae ae.safetensors -o teatime.ply

    Example (3DGS): genls import point_cloud.ply -o scene.ply
    """
    from genls_cli.device import resolve_device
    from genls_cli.migrate.importer import run_import

    req = ImportRequest(
        checkpoints=list(checkpoints),
        output=output,
        source=str(source),
        autoencoder=autoencoder,
        ae=ae,
        ae_out=ae_out,
        topk=topk,
        device=resolve_device(device),
    )
    doc = run_import(req, log=log)
    if json_out:
        emit_json(doc)
