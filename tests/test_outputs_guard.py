"""Outputs never overwrite inputs; failed commands leave the output side as it was; stale temp files.

The commands run in subprocesses on copies of the language world's files (tests/lang_world.py),
so without the guard each refused command would succeed and overwrite what it read. "Nothing
created" is checked by listing the output side (hidden files included) before and after.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import MEMORY_LIMIT, assert_one_line_error, run_genls

from genls_cli.errors import GenlsError
from genls_cli.formats.atomic import StagedFiles, atomic_path, partial_path, remove_stale_partials
from genls_cli.output_guard import check_outputs

TINY_CLIP = ["--clip-model", "genls-tiny", "--clip-pretrained", "none"]


def sha(p: Path) -> str:
    return hashlib.sha256(Path(p).read_bytes()).hexdigest()


def listing(d: Path) -> dict[str, str]:
    """Every file and folder under ``d`` (hidden ones too) with its sha256 ('' for folders)."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(d):
        for n in dirnames:
            out[os.path.relpath(os.path.join(dirpath, n), d)] = ""
        for n in filenames:
            p = Path(dirpath, n)
            out[os.path.relpath(p, d)] = sha(p) if not p.is_symlink() else "link:" + os.readlink(p)
    return out


def dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


@pytest.fixture(scope="module")
def world(lang_world, tmp_path_factory):
    """Copies of the world's scene, PLY and autoencoder that these tests may (fail to) overwrite."""
    d = tmp_path_factory.mktemp("guard")
    scene = d / "scene"
    shutil.copytree(lang_world.scene_dir, scene)
    shutil.copy(lang_world.lang_ply, d / "in.ply")
    shutil.copy(lang_world.ae_path, d / "ae.safetensors")
    return d, scene


def refused(d: Path, *args: str, needle: str = "") -> None:
    before = listing(d)
    proc = run_genls(*args, memory_limit=MEMORY_LIMIT)
    assert_one_line_error(proc, *([needle] if needle else []))
    assert listing(d) == before, "the command changed the output side"


def test_fit_lang_onto_its_input_ply(world):
    d, scene = world
    refused(d, "fit-lang", scene, d / "in.ply", "--ae", d / "ae.safetensors", "-o", d / "in.ply", needle="is an input")


def test_query_onto_its_input_ply(world):
    d, _ = world
    refused(
        d,
        "query",
        d / "in.ply",
        "red cup",
        "--ae",
        d / "ae.safetensors",
        *TINY_CLIP,
        "-o",
        d / "in.ply",
        needle="is an input",
    )
    # several queries write OUTPUT_<query>.ply: here one of them is the input
    shutil.copy(d / "in.ply", d / "in_cup.ply")
    try:
        refused(
            d,
            "query",
            d / "in_cup.ply",
            "cup",
            "bowl",
            "--ae",
            d / "ae.safetensors",
            *TINY_CLIP,
            "-o",
            d / "in.ply",
            needle="in_cup.ply: is an input",
        )
    finally:
        (d / "in_cup.ply").unlink()


def test_ae_pretrain_onto_a_feature_file(world):
    d, scene = world
    refused(
        d,
        "ae-pretrain",
        scene,
        "-o",
        scene / "language_features" / "frame_00001.npz",
        "--epochs",
        "1",
        needle="is an input",
    )


def test_fit_rgb_into_the_images(world):
    d, scene = world
    refused(d, "fit-rgb", scene, "-o", scene / "images" / "frame_00001.png", "--iterations", "1", needle="input folder")
    refused(d, "fit-rgb", scene, "-o", scene / "sparse" / "0" / "new.ply", "--iterations", "1", needle="input folder")


def test_symlinked_output(world):
    d, scene = world
    link = d / "link.ply"
    link.symlink_to(d / "in.ply")
    try:
        refused(d, "fit-lang", scene, d / "in.ply", "--ae", d / "ae.safetensors", "-o", link, needle="is an input")
        # a symlinked folder into the scene's images: a new file there is refused too
        (d / "imgs").symlink_to(scene / "images")
        refused(d, "fit-rgb", scene, "-o", d / "imgs" / "new.ply", "--iterations", "1", needle="input folder")
        # .. in the path
        refused(
            d,
            "query",
            d / "in.ply",
            "red cup",
            "--ae",
            d / "ae.safetensors",
            *TINY_CLIP,
            "-o",
            scene / "images" / ".." / ".." / "in.ply",
            needle="is an input",
        )
    finally:
        link.unlink()
        (d / "imgs").unlink(missing_ok=True)


def test_hard_linked_output(world):
    d, scene = world
    hard = d / "hard.ply"
    os.link(d / "in.ply", hard)
    try:
        refused(d, "fit-lang", scene, d / "in.ply", "--ae", d / "ae.safetensors", "-o", hard, needle="is an input")
        os.link(d / "ae.safetensors", d / "ae_link")
        refused(
            d,
            "fit-lang",
            scene,
            d / "in.ply",
            "--ae",
            d / "ae.safetensors",
            "-o",
            d / "ae_link",
            needle="ae.safetensors",
        )
    finally:
        hard.unlink()
        (d / "ae_link").unlink(missing_ok=True)


def test_other_writing_commands_refuse_scene_folders(world, lang_world):
    d, scene = world
    refused(d, "pca-viz", d / "in.ply", "--space", "latent", "-o", scene / "images", needle="input folder")
    refused(d, "preprocess", scene, "--to-langsplat", scene / "language_features", needle="input folder")
    refused(d, "synth", scene / "label" / "new", needle="input folder")
    refused(
        d,
        "eval",
        d / "in.ply",
        "--scene",
        scene,
        "--ae",
        d / "ae.safetensors",
        *TINY_CLIP,
        "--csv",
        scene / "label" / "x.csv",
        needle="input folder",
    )
    refused(
        d,
        "ae-ablate",
        scene,
        "--val-scenes",
        lang_world.ae_scenes[0],
        "-o",
        scene / "language_features",
        needle="input folder",
    )
    refused(d, "demo", scene / "sparse", needle="input folder")


def test_a_legitimate_output_beside_the_inputs_is_written(world, tmp_path):
    d, _ = world
    out = tmp_path / "cup.ply"
    before = sha(d / "in.ply")
    proc = run_genls(
        "query",
        d / "in.ply",
        "red cup",
        "--ae",
        d / "ae.safetensors",
        *TINY_CLIP,
        "-o",
        out,
        "--threshold",
        "0",
        memory_limit=MEMORY_LIMIT,
    )
    assert proc.returncode == 0, proc.stderr
    assert out.is_file() and sha(d / "in.ply") == before


def test_check_outputs_unit(tmp_path):
    a = tmp_path / "a.ply"
    a.write_bytes(b"x")
    with pytest.raises(GenlsError, match="two outputs"):
        check_outputs(files=[tmp_path / "o.ply", tmp_path / "sub" / ".." / "o.ply"])
    with pytest.raises(GenlsError, match="input folder"):
        check_outputs(files=[tmp_path / "in" / "o.ply"], protect=[tmp_path])
    check_outputs(files=[tmp_path / "b.ply"], reads=[a])  # a new file beside an input is fine
    assert not (tmp_path / "sub").exists()  # checking creates nothing


# ---------------------------------------------------------------------------- partial outputs


def test_from_langsplat_with_a_bad_second_file_leaves_nothing(tmp_path):
    from genls_cli.formats.features import export_langsplat, make_features

    src = tmp_path / "langsplat"
    src.mkdir()
    rng = np.random.default_rng(0)
    feats = rng.normal(size=(3, 512)).astype(np.float32)
    feats /= np.linalg.norm(feats, axis=1, keepdims=True)
    seg = np.full((4, 6, 8), -1, np.int32)
    seg[:, :3] = 0
    seg[1:, 3:] = 1
    seg[3, :, :2] = 2
    export_langsplat(make_features(feats, seg), src, "a_first")
    export_langsplat(make_features(feats, seg), src, "b_second")
    data = (src / "b_second_f.npy").read_bytes()
    (src / "b_second_f.npy").write_bytes(data[: len(data) // 2])  # truncated
    root = tmp_path / "scene"
    root.mkdir()
    refused(root, "preprocess", root, "--from-langsplat", src, needle="b_second_f.npy")
    assert not (root / "language_features").exists()
    # the same with a good second file imports both
    export_langsplat(make_features(feats, seg), src, "b_second")
    proc = run_genls("preprocess", root, "--from-langsplat", src, memory_limit=MEMORY_LIMIT)
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in (root / "language_features").iterdir()) == ["a_first.npz", "b_second.npz"]


def test_save_renders_into_an_impossible_folder_leaves_nothing(world, tmp_path):
    _, scene = world
    blocker = tmp_path / "file"
    blocker.write_text("x")
    refused(
        tmp_path,
        "fit-rgb",
        scene,
        "-o",
        tmp_path / "o.ply",
        "--iterations",
        "2",
        "--save-renders",
        blocker / "renders",
        needle="not a directory",
    )
    renders = tmp_path / "renders"
    (renders / "frame_00001.png").mkdir(parents=True)  # a render's name taken by a folder
    refused(
        tmp_path,
        "fit-rgb",
        scene,
        "-o",
        tmp_path / "o.ply",
        "--iterations",
        "2",
        "--eval",
        "--save-renders",
        renders,
        needle="frame_00001.png",
    )


def test_staged_files_all_or_nothing(tmp_path):
    out = tmp_path / "new" / "deeper"
    with pytest.raises(RuntimeError):
        with StagedFiles() as st:
            for i in range(3):
                st.path(out / f"{i}.txt").write_text(str(i))
            raise RuntimeError("third file failed")
    assert listing(tmp_path) == {}  # no file, no temp file, no folder left
    with StagedFiles() as st:
        for i in range(3):
            st.path(out / f"{i}.txt").write_text(str(i))
        assert not (out / "0.txt").exists()
        st.commit()
    assert sorted(p.name for p in out.iterdir()) == ["0.txt", "1.txt", "2.txt"]


# ---------------------------------------------------------------------------- debris of killed writes


def test_stale_partial_of_a_dead_process_is_removed_by_the_next_write(world, tmp_path):
    d, _ = world
    out = tmp_path / "cup.ply"
    out.write_bytes(b"previous output")
    stale = partial_path(out, pid=dead_pid())
    stale.write_bytes(b"half a PLY")
    live = partial_path(out, pid=os.getpid())  # a running process's write: left alone
    live.write_bytes(b"in progress")
    assert stale.name.startswith(".cup.ply.genls-partial-")
    proc = run_genls(
        "query",
        d / "in.ply",
        "red cup",
        "--ae",
        d / "ae.safetensors",
        *TINY_CLIP,
        "-o",
        out,
        "--threshold",
        "0",
        memory_limit=MEMORY_LIMIT,
    )
    assert proc.returncode == 0, proc.stderr
    assert not stale.exists() and live.exists()
    assert out.read_bytes()[:3] == b"ply"


def test_partial_names_are_not_read_as_outputs(tmp_path):
    from genls_cli.formats.features import list_feature_files

    lf = tmp_path / "language_features"
    lf.mkdir()
    partial_path(lf / "frame_00001.npz", pid=dead_pid()).write_bytes(b"half")
    assert list_feature_files(tmp_path) == []  # a killed write is not a feature file
    target = tmp_path / "x.bin"
    with pytest.raises(KeyboardInterrupt):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"part")
            raise KeyboardInterrupt
    assert not target.exists() and not any(".genls-partial-" in p.name for p in tmp_path.iterdir())
    assert remove_stale_partials(lf / "frame_00001.npz") and not any(lf.iterdir())
