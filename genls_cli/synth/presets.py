"""Presets of ``genls synth``: a preset fixes the sizes, the seed picks everything else.

Kept free of numpy so that ``genls synth --help`` can list them cheaply.

=======  =========  =====  =======  ======  ==========  ========  ============================
preset   image      views  objects  groups  samples/px  points3D  meant for
=======  =========  =====  =======  ======  ==========  ========  ============================
tiny     64 x 48    10     3        1       2x2         1500      unit tests (< 5 s)
quick    160 x 120  24     3        1       2x2         2000      ``genls demo --quick``, language tests
demo     160 x 120  28     6        2       2x2         6000      the demo, ``fit-rgb --eval``
large    320 x 240  48     8        2       2x2         20000     longer end-to-end runs
=======  =========  =====  =======  ======  ==========  ========  ============================

Every preset has at least one object with named parts and at least one group (of two or more
objects). Test views are every 8th view (index % 8 == 0), the 3DGS ``--eval`` rule.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Preset:
    name: str
    width: int
    height: int
    views: int
    objects: int
    groups: int
    samples: int  # supersampling grid side: samples x samples jittered rays per pixel
    points: int  # COLMAP points3D sampled from the visible surfaces
    purpose: str

    def summary(self) -> str:
        return (
            f"{self.width}x{self.height} px, {self.views} views, {self.objects} objects, "
            f"{self.groups} group{'s' if self.groups != 1 else ''}: {self.purpose}"
        )


PRESETS: dict[str, Preset] = {
    "tiny": Preset("tiny", 64, 48, 10, 3, 1, 2, 1500, "unit tests, under 5 s"),
    "quick": Preset("quick", 160, 120, 24, 3, 1, 2, 2000, "genls demo --quick and the language-field tests"),
    "demo": Preset("demo", 160, 120, 28, 6, 2, 2, 6000, "the demo and fit-rgb --eval"),
    "large": Preset("large", 320, 240, 48, 8, 2, 2, 20000, "longer end-to-end runs"),
}
