"""``genls view``: a local web viewer of a Gaussian PLY, with live text queries of its language field."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from genls_cli.commands._common import (
    DEFAULT_CLIP_MODEL,
    DEFAULT_CLIP_PRETRAINED,
    ClipModelOpt,
    ClipPretrainedOpt,
    DeviceOpt,
    JsonOpt,
    SeedOpt,
    emit_json,
    log,
)

_MODEL = "Models"
_QUERY = "Queries"


def view(
    scene_ply: Annotated[
        Path, typer.Argument(help="A 3DGS PLY (fit-rgb, 3DGS) or a language field (fit-lang).", show_default=False)
    ],
    ae: Annotated[
        Path | None,
        typer.Option(
            "--ae", show_default=False, rich_help_panel=_MODEL, help="The field's autoencoder: enables text queries."
        ),
    ] = None,
    port: Annotated[int, typer.Option("--port", min=0, max=65535, help="Port to listen on (0: any free one).")] = 8080,
    host: Annotated[str, typer.Option("--host", help="Address to listen on (0.0.0.0: every interface).")] = "127.0.0.1",
    scene: Annotated[
        Path | None,
        typer.Option("--scene", show_default=False, help="Scene folder: show its cameras and start at one."),
    ] = None,
    view_name: Annotated[
        str | None,
        typer.Option("--view", show_default=False, help="Start at this camera of --scene (default: its first)."),
    ] = None,
    max_splats: Annotated[
        int,
        typer.Option(
            "--max-splats",
            min=1,
            help="Gaussians sent to the browser (a fixed-seed subsample); queries always use all.",
        ),
    ] = 200_000,
    threshold: Annotated[
        float,
        typer.Option("--threshold", min=0.0, max=1.0, rich_help_panel=_QUERY, help="Initial selection threshold."),
    ] = 0.5,
    compete: Annotated[
        bool,
        typer.Option(
            "--compete",
            rich_help_panel=_QUERY,
            help="The queries are negatives of each other (as genls query --compete).",
        ),
    ] = False,
    negative: Annotated[
        list[str] | None,
        typer.Option(
            "--negative", show_default=False, rich_help_panel=_QUERY, help="An extra negative phrase (repeatable)."
        ),
    ] = None,
    output: Annotated[Path, typer.Option("--output", "-o", help="Folder the Export button writes into.")] = Path(
        "view_export"
    ),
    open_browser: Annotated[bool, typer.Option("--open", help="Open the URL in a web browser.")] = False,
    clip_model: ClipModelOpt = DEFAULT_CLIP_MODEL,
    clip_pretrained: ClipPretrainedOpt = DEFAULT_CLIP_PRETRAINED,
    force: Annotated[
        bool,
        typer.Option("--force", help="Continue when the autoencoder's sha256 differs from the one the PLY records."),
    ] = False,
    device: DeviceOpt = "auto",
    seed: SeedOpt = 0,
    json_out: JsonOpt = False,
) -> None:
    """Explore a Gaussian scene in the browser, and query its language field with text.

    Prints the viewer's URL (--json: a JSON document with it) and serves until Ctrl-C or SIGTERM.
    The browser gets at most --max-splats Gaussians (SH DC colours); with --ae, a text box takes
    comma-separated queries, answered over every Gaussian as `genls query` does, and shown as a
    relevancy heatmap, a selection or the field's PCA colours. Export writes the selection (PLY) and
    the query's JSON into -o.

    Example: genls view scene_lang.ply --ae ae.safetensors --scene scenes/demo
    """
    from genls_cli.errors import GenlsError, require_dir

    if view_name is not None and scene is None:
        raise GenlsError("--view needs --scene SCENE_DIR (the cameras)")
    if output.exists() and not output.is_dir():
        raise GenlsError(f"{output}: exists and is not a directory")
    if scene is not None:
        require_dir(scene, "scene directory")

    from genls_cli.device import resolve_device
    from genls_cli.viewer.server import check_port, require_viser, serve
    from genls_cli.viewer.session import open_session

    require_viser()
    if port != 0:
        check_port(host, port)  # before minutes of loading
    session = open_session(
        scene_ply,
        ae,
        clip_model,
        clip_pretrained,
        resolve_device(device),
        max_splats,
        seed,
        compete,
        negative or (),
        force,
        warn=lambda m: log(f"warning: {m}"),
    )
    sc = _cameras(scene, view_name)
    log(
        f"{scene_ply}: {session.cloud.num:,} Gaussians, {session.splats.num:,} sent to the browser"
        + ("" if session.can_query else " (RGB only: no --ae)" if session.cloud.lang else " (RGB only)")
    )
    announce = _announcer(session, scene_ply, json_out)
    serve(session, host, port, sc, view_name, threshold, output, open_browser, on_url=announce, log=log)


def _cameras(scene: Path | None, view_name: str | None):
    """The scene whose cameras the viewer offers (None without --scene); an unknown --view is an
    error now, not in the server."""
    if scene is None:
        return None
    from genls_cli.scenes import load_scene

    sc = load_scene(scene)
    if view_name is not None:
        sc.camera(view_name)
    return sc


def _announcer(session, scene_ply: Path, json_out: bool):
    """What the server calls with its URL once it listens: the URL (or --json's document) on stdout."""

    def announce(url: str) -> None:
        if json_out:
            emit_json(
                {
                    "url": url,
                    "ply": str(scene_ply),
                    "gaussians": session.cloud.num,
                    "shown": session.splats.num,
                    "queries": session.can_query,
                }
            )
        else:
            print(url, flush=True)  # the result, on stdout; what to do with it, on stderr
        log(f"genls view: serving on {url} (Ctrl-C to stop)")

    return announce
