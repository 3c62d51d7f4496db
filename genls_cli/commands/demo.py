"""``genls demo``: the whole pipeline on synthetic scenes, in minutes, without weights or a GPU."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from genls_cli.commands._common import (
    DEFAULT_CLIP_MODEL,
    ClipModelOpt,
    ClipPretrainedOpt,
    DeviceOpt,
    JsonOpt,
    QuietOpt,
    SeedOpt,
    console,
    emit_json,
    log,
)


def demo(
    out_dir: Annotated[Path, typer.Argument(help="Folder for everything the demo writes.")] = Path("genls-demo"),
    quick: Annotated[
        bool,
        typer.Option(
            "--quick",
            help="A smaller scene and shorter fits: under 2 minutes on 2 CPU cores (the full demo: under 10).",
        ),
    ] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an earlier demo in OUT_DIR.")] = False,
    sam_checkpoint: Annotated[
        Path | None,
        typer.Option(
            "--sam-checkpoint",
            show_default=False,
            help="Real SAM weights (with --clip-pretrained): run genls preprocess instead of planting features.",
        ),
    ] = None,
    sam_model: Annotated[
        str, typer.Option("--sam-model", help="vit_h, vit_l or vit_b, matching --sam-checkpoint.")
    ] = "vit_h",
    clip_model: ClipModelOpt = DEFAULT_CLIP_MODEL,
    clip_pretrained: ClipPretrainedOpt = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Show every stage's own progress and logs.")] = False,
    device: DeviceOpt = "auto",
    seed: SeedOpt = 0,
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Run Gen-LangSplat end to end on synthetic scenes: pretrain ONE autoencoder on several scenes,
    then build and query the language field of an UNSEEN scene.

    Stages: synth, planted features (or the real preprocess when SAM and CLIP weights are
    given), ae-pretrain, ae-eval on the unseen scene, fit-rgb, fit-lang, query, eval (LERF-OVS),
    pca-viz. Each is a real genls command; the summary lists them so any step can be rerun.

    Example: genls demo /tmp/genls-demo --quick
    """
    import contextlib

    from genls_cli.pipeline_demo import DemoConfig, report, run_demo

    cfg = DemoConfig(
        out_dir=out_dir,
        quick=quick,
        seed=seed,
        device=device,
        sam_checkpoint=sam_checkpoint,
        sam_model=sam_model,
        clip_model=clip_model,
        clip_pretrained=clip_pretrained,
        verbose=verbose,
    )
    con = console()
    # a spinner on a terminal; in a file, one line per stage and the stages' own progress lines
    status = con.status("genls demo", spinner="dots") if con.is_terminal and not verbose else None
    now = ["genls demo"]

    def say(line: str, stage: bool = False) -> None:  # a stage starts (stage) or reports progress
        now[0] = f"genls demo: {line}" if stage else now[0]
        if status is not None:
            status.update(now[0] if stage else f"{now[0]}  {line}")
        else:
            log(f"--- {line}" if stage else line)

    def on_done(stage) -> None:
        con.print(f"[green]done[/green] {stage.name:<12} {stage.seconds:>7.1f} s  {stage.metric}", highlight=False)

    with status or contextlib.nullcontext():
        result = run_demo(cfg, overwrite, lambda what: say(what, True), on_done, say)
    for part in report(result):
        con.print(part)
    if json_out:
        emit_json(result)
