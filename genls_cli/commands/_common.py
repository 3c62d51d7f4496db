"""What every command shares: stderr console, JSON on stdout, progress bars, common options."""

from __future__ import annotations

import json
import sys
from typing import Annotated, Any

import typer

from genls_cli.choices import Backend, ClipPrecision, Device, Level, Maps, Method, Protocol, Space, Start  # noqa: F401
from genls_cli.models.clip import DEFAULT_CLIP_MODEL, DEFAULT_CLIP_PRETRAINED  # noqa: F401  (defaults of the CLIP flags)
from genls_cli.settings import help_of
from genls_cli.terminal import console, log, progress, set_quiet  # noqa: F401  (the one owner of stderr)


def setting_option(cls: type, name: str, *decls: str, **kw: Any) -> Any:
    """The typer option of the settings field ``cls.name``: its help is the field's, and the
    parameter's default is written ``= cls.name`` (genls_cli/settings.py). ``setting`` records the
    field for tests/test_defaults.py, which checks every such default against the library's."""
    info = typer.Option(*decls, help=help_of(cls, name), **kw)
    info.setting = (cls, name)
    return info


def comma_list(values: tuple) -> str:
    """(256, 128) -> "256,128", (0.0, 1.0) -> "0,1": a tuple default as the comma list its flag takes."""
    return ",".join(f"{v:g}" for v in values)


# Options with the same name and meaning on every command.
DeviceOpt = Annotated[
    Device,
    typer.Option(
        "--device", case_sensitive=False, help="Where to compute: auto is cuda when a GPU is usable, else cpu."
    ),
]
BackendOpt = Annotated[
    Backend,
    typer.Option(
        "--backend",
        case_sensitive=False,
        help="Rasterizer: auto (cuda for CUDA tensors, else the C++ kernel), torch (the reference), cpu or cuda.",
    ),
]
ClipModelOpt = Annotated[str, typer.Option("--clip-model", rich_help_panel="Models", help="OpenCLIP model name.")]
ClipPretrainedOpt = Annotated[
    str,
    typer.Option(
        "--clip-pretrained",
        rich_help_panel="Models",
        help="OpenCLIP tag (from the Hugging Face hub or its cache) or a local weights file; "
        "none: random weights (tests only).",
    ),
]
ClipPrecisionOpt = Annotated[
    ClipPrecision,
    typer.Option(
        "--clip-precision", case_sensitive=False, rich_help_panel="Models", help="auto: fp16 on CUDA, fp32 on CPU."
    ),
]
ResolutionOpt = Annotated[
    int | None,
    typer.Option(
        "--resolution",
        "-r",
        show_default=False,
        help="Image size as in 3DGS: 1, 2, 4, 8 divide it, other values are a target width "
        "(default: LangSplat's rule, height at most 1080).",
    ),
]
LevelsOpt = Annotated[
    str | None,
    typer.Option("--levels", show_default=False, help="Comma list of levels among s, m, l (default: all in the PLY)."),
]
ViewsOpt = Annotated[
    str | None,
    typer.Option("--views", show_default=False, help="Comma list of image names or stems, or all (needs --scene)."),
]


def _quiet(value: bool) -> bool:
    if value:
        set_quiet()
    return value


QuietOpt = Annotated[
    bool,
    typer.Option(
        "--quiet",
        "-q",
        callback=_quiet,
        help="Only warnings and errors on stderr (no progress, no tables). Off a terminal, progress is "
        "one line per 5% or 30 s.",
    ),
]
SeedOpt = Annotated[int, typer.Option("--seed", help="Random seed: same seed, same output on the same backend.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON document with the results on stdout.")]
MapsOpt = Annotated[
    Maps,
    typer.Option(
        "--maps",
        case_sensitive=False,
        help="Rules from rendered latents to relevancy maps. genls: pixels with language support < 0.5 score 0, "
        "each rendered latent is normalised before decoding, text embeddings are normalised in float32. "
        "langsplat: LangSplat's evaluation as published (every pixel scored, latents decoded as rendered, "
        "in float32; CLIP text tower in fp16, embeddings normalised in fp16).",
    ),
]


def parse_background(text: str) -> tuple[float, float, float]:
    """--background R,G,B with every value in [0, 1]."""
    from genls_cli.errors import GenlsError

    try:
        bg = tuple(float(v) for v in text.split(","))
    except ValueError:
        bg = ()
    if len(bg) != 3 or not all(0.0 <= v <= 1.0 for v in bg):
        raise GenlsError(f"--background {text}: expected three numbers in [0, 1], e.g. 1,1,1")
    return bg


def emit_json(doc: Any) -> None:
    from genls_cli.jsonable import json_default_report

    sys.stdout.write(json.dumps(doc, indent=2, default=json_default_report) + "\n")
    sys.stdout.flush()
