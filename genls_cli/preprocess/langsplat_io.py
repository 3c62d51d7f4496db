"""Whole-folder conversion between genls feature files and LangSplat's ``_f.npy``/``_s.npy`` pairs."""

from __future__ import annotations

from pathlib import Path

from genls_cli.errors import GenlsError, require_dir
from genls_cli.formats.atomic import StagedFiles
from genls_cli.formats.features import (
    export_langsplat,
    feature_path,
    import_langsplat,
    is_valid_feature_file,
    langsplat_stems,
    list_feature_files,
    read_features,
    write_features,
)


def export_scene(scene_dir: str | Path, out_dir: str | Path, stems: list[str] | None = None) -> list[str]:
    """Write ``<stem>_f.npy``/``<stem>_s.npy`` for each feature file of the scene (or ``stems``)."""
    root = require_dir(scene_dir, "scene directory")
    files = list_feature_files(root) if (root / "language_features").is_dir() else []
    if stems is not None:
        wanted = set(stems)
        files = [f for f in files if f.stem in wanted]
    if not files:
        raise GenlsError(f"{root}: no language_features/*.npz to export (run genls preprocess first)")
    out = Path(out_dir)
    from genls_cli.output_guard import check_outputs

    check_outputs(files=[out / f"{f.stem}_{k}.npy" for f in files for k in "fs"], dirs=[out], reads=files)
    done = []
    with StagedFiles() as staged:  # all pairs appear at the end, or none
        for f in files:
            export_langsplat(read_features(f), out, f.stem, staged)
            done.append(f.stem)
        staged.commit()
    return done


def import_scene(
    scene_dir: str | Path,
    src_dir: str | Path,
    sizes: dict[str, tuple[int, int]] | None = None,
    overwrite: bool = False,
    stems: list[str] | None = None,
) -> tuple[list[str], list[str]]:
    """Read LangSplat pairs from ``src_dir`` into ``scene_dir/language_features``.

    ``sizes`` maps a stem to its camera's (width, height): maps of another size are an error,
    since they would not line up with the images genls renders. Returns (imported, skipped).
    """
    src = require_dir(src_dir, "LangSplat feature directory")
    all_stems = langsplat_stems(src)
    if stems is not None:
        wanted = set(stems)
        all_stems = [s for s in all_stems if s in wanted]
    if not all_stems:
        raise GenlsError(f"{src}: no LangSplat feature pairs (<stem>_f.npy with <stem>_s.npy)")
    imported, skipped = [], []
    with StagedFiles() as staged:  # every file is checked before the first one appears
        for stem in all_stems:
            target = feature_path(scene_dir, stem)
            if not overwrite and target.exists() and is_valid_feature_file(target):
                skipped.append(stem)
                continue
            feats = import_langsplat(src / f"{stem}_f.npy", src / f"{stem}_s.npy")
            if sizes is not None:
                if stem not in sizes:
                    raise GenlsError(f"{src / (stem + '_f.npy')}: no image of the scene has the stem {stem!r}")
                w, h = sizes[stem]
                if feats.size != (h, w):
                    raise GenlsError(
                        f"{src / (stem + '_s.npy')}: segmentation maps are {feats.size[1]}x{feats.size[0]} but "
                        f"the image is used at {w}x{h}; preprocess at the same --resolution"
                    )
            write_features(staged.path(target), feats)
            imported.append(stem)
        staged.commit()
    return imported, skipped


def export_features(scene_dir: str | Path, out_dir: str | Path, images: str | None = None) -> dict:
    """``preprocess --to-langsplat``: :func:`export_scene` of the feature files whose stem matches
    the ``images`` glob (all without one); returns {"exported": stems, "output"}."""
    import fnmatch

    stems = None
    if images:
        stems = [f.stem for f in list_feature_files(scene_dir) if fnmatch.fnmatchcase(f.stem, images)]
    return {"exported": export_scene(scene_dir, out_dir, stems), "output": str(out_dir)}


def import_features(
    scene_dir: str | Path,
    src_dir: str | Path,
    resolution: int | None = None,
    images: str | None = None,
    overwrite: bool = False,
    log=lambda m: None,
) -> dict:
    """``preprocess --from-langsplat``: :func:`import_scene` of the pairs whose stem matches the
    ``images`` glob, their map sizes checked against the scene's cameras when it has any;
    returns {"imported": stems, "skipped": stems, "output"}."""
    import fnmatch

    from genls_cli.formats.features import FEATURE_DIR
    from genls_cli.output_guard import check_outputs
    from genls_cli.scenes import load_scene
    from genls_cli.scenes.scene import find_colmap_model

    root, src = Path(scene_dir), Path(src_dir)
    sizes = None
    if find_colmap_model(root) is not None or any(
        (root / f).is_file() for f in ("transforms.json", "transforms_train.json")
    ):
        sizes = {c.stem: (c.width, c.height) for c in load_scene(root, resolution).cameras}
    else:
        log(f"{root} has no cameras: importing without checking map sizes")
    stems = None
    if images:
        stems = [s for s in langsplat_stems(src) if fnmatch.fnmatchcase(s, images)]
    check_outputs(
        files=[feature_path(root, s) for s in (stems if stems is not None else langsplat_stems(src))],
        reads=[src / f"{s}_{k}.npy" for s in langsplat_stems(src) for k in "fs"],
        own=[root / FEATURE_DIR],
    )
    imported, skipped = import_scene(root, src, sizes, overwrite, stems)
    return {"imported": imported, "skipped": skipped, "output": str(root / "language_features")}
