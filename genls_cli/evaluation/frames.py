"""Matching labelled frames to scene cameras by image NAME, never by sorted position.

LangSplat maps label ``frame_N`` to the (N-1)-th sorted render, which silently pairs the wrong
images as soon as a scene lacks a frame or names them differently. genls looks each label up by
name, in this order, and takes the first rule that finds exactly one camera:

1. the camera's name equals the label's image name (``frame_00042.jpg``);
2. the base names are equal (the label or the camera carries a folder);
3. the stems are equal (``frame_00042.jpg`` labels a ``frame_00042.png`` image; a 3D-OVS view
   folder ``12`` names image ``12.jpg``);
4. both stems are decimal numbers of the same value (view folder ``2`` for image ``02.jpg``).

Two cameras matching one label under the deciding rule is an error (ambiguous), as is a label
that matches no camera unless the caller asks to skip those (then they are reported).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import PurePosixPath

from genls_cli.errors import GenlsError
from genls_cli.scenes import Camera


def _stem(name: str) -> str:
    return PurePosixPath(name.replace("\\", "/")).stem


def _base(name: str) -> str:
    return PurePosixPath(name.replace("\\", "/")).name


def find_camera(name: str, cameras: Sequence[Camera]) -> Camera | None:
    """The one camera named ``name`` under the rules above, None when none; GenlsError when two."""
    rules = (
        lambda c: c.name == name,
        lambda c: _base(c.name) == _base(name),
        lambda c: _stem(c.name) == _stem(name),
        lambda c: _stem(c.name).isdigit() and _stem(name).isdigit() and int(_stem(c.name)) == int(_stem(name)),
    )
    for rule in rules:
        hits = [c for c in cameras if rule(c)]
        if len(hits) == 1:
            return hits[0]
        if len(hits) > 1:
            raise GenlsError(
                f"label image {name!r} matches several cameras "
                f"({', '.join(c.name for c in hits[:4])}); rename them so names are unique"
            )
    return None


def match_frames(
    names: Sequence[str], cameras: Sequence[Camera], skip_missing: bool = False, what: str = "label"
) -> tuple[list[tuple[str, Camera]], list[str]]:
    """([(name, camera)], [names without a camera]). Without ``skip_missing`` a name without a
    camera is an error that lists them and the scene's first camera names."""
    found, missing = [], []
    for name in names:
        cam = find_camera(name, cameras)
        if cam is None:
            missing.append(name)
        else:
            found.append((name, cam))
    if missing and not skip_missing:
        shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
        have = ", ".join(c.name for c in list(cameras)[:3])
        raise GenlsError(
            f"{len(missing)} {what} frame(s) name images that are not in the scene: {shown} "
            f"(the scene has {len(cameras)} cameras, e.g. {have}); check --scene and --labels, "
            "or pass --skip-missing to leave them out (reported)"
        )
    seen: dict[str, str] = {}
    for name, cam in found:
        if cam.name in seen:
            raise GenlsError(f"{what}s {seen[cam.name]!r} and {name!r} both name camera {cam.name!r}")
        seen[cam.name] = name
    return found, missing
