"""The fixed value sets of command-line flags, importable without torch (--help stays fast).

Each is an Enum so that typer lists the values in --help and the shell completions offer them.
A member compares equal to its value and prints as it, so library code takes it as a string.
"""

from __future__ import annotations

from enum import Enum

from genls_cli.backends import BACKENDS


class Choice(str, Enum):
    """Prints, formats and hashes as its value (a plain ``str, Enum`` prints as ``Class.name``)."""

    def __str__(self) -> str:
        return str(self.value)

    def __hash__(self) -> int:
        return hash(str(self.value))

    def __format__(self, spec: str) -> str:
        return format(str(self.value), spec)


class Device(Choice):
    auto = "auto"
    cpu = "cpu"
    cuda = "cuda"


Backend = Choice("Backend", [(b, b) for b in BACKENDS], module=__name__)  # the op layer's names


class ClipPrecision(Choice):
    auto = "auto"
    fp16 = "fp16"
    fp32 = "fp32"


class Level(Choice):
    s = "s"
    m = "m"
    l = "l"  # noqa: E741


LEVELS = tuple(lv.value for lv in Level)  # the language levels s, m, l, in this order everywhere


class Method(Choice):
    """``fit-lang --method`` (genls_cli.fitting.lang)."""

    lift = "lift"
    gradient = "gradient"
    lift_gradient = "lift+gradient"


class Start(Choice):
    """``fit-rgb --start``: where the Gaussians start (genls_cli.scenes.points)."""

    auto = "auto"
    points = "points"
    triangulate = "triangulate"
    random = "random"


class Space(Choice):
    """``pca-viz --space``: the decoded 512-d features or the stored latents (genls_cli.viz.pca)."""

    decoded = "decoded"
    latent = "latent"


class CameraPath(Choice):
    """genls render --path: genls_cli.scenes.camera_path."""

    orbit = "orbit"
    spiral = "spiral"
    interpolate = "interpolate"


class Protocol(Choice):
    """``eval --protocol``: LERF-OVS localization and IoU, or 3D-OVS mIoU (genls_cli.evaluation)."""

    lerf = "lerf"
    ovs = "3dovs"


class Maps(Choice):
    """``--maps``: the rules that make relevancy maps from a rendered language field: genls's, or
    LangSplat's evaluation to the letter (genls_cli.query.relevancy.MapRules)."""

    genls = "genls"
    langsplat = "langsplat"


class Source(Choice):
    """``import --from``: what the checkpoints are (genls_cli.migrate.import_request.SOURCES)."""

    auto = "auto"
    langsplat = "langsplat"
    langsplatv2 = "langsplatv2"
    occam = "occam"
