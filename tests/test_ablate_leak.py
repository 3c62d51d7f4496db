"""Held-out scenes that cannot leak into training (ae-ablate, ae-pretrain): several scenes after one
--val-scenes (comma list, quoted glob expanded by genls), the shell-expanded glob refused, and
unique path-derived scene labels in reports."""

from __future__ import annotations

import glob
import json
from pathlib import Path

import pytest
from conftest import assert_one_line_error, run_genls

from genls_cli.ae.data import expand_scene_args, label_scenes, scan_scenes, split_scenes
from genls_cli.ae.synthetic import write_synthetic_scenes
from genls_cli.errors import GenlsError

THREADS = {"OMP_NUM_THREADS": "1"}
SMALL = ["--encoder-dims", "16", "--decoder-dims", "16", "--batch-size", "64", "--epochs", "1"]


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    """train/scene000..001, val/val000..001, and two held-out scenes that share a folder name:
    other/kitchen/scene000 and other/garden/scene000."""
    root = tmp_path_factory.mktemp("leak")
    write_synthetic_scenes(root / "train", 2, intrinsic_dim=3, images=2, masks_per_image=40)
    write_synthetic_scenes(root / "val", 2, intrinsic_dim=3, images=1, masks_per_image=40, seed=1, prefix="val")
    write_synthetic_scenes(root / "other" / "kitchen", 1, intrinsic_dim=3, images=1, masks_per_image=40, seed=2)
    write_synthetic_scenes(root / "other" / "garden", 1, intrinsic_dim=3, images=1, masks_per_image=40, seed=3)
    return root


def shell_glob(root: Path, pattern: str) -> list[str]:
    """What an unquoted pattern becomes on the command line (relative to ``root``, sorted)."""
    return sorted(str(Path(p).relative_to(root)) for p in glob.glob(str(root / pattern)))


@pytest.mark.parametrize("cmd", ["ae-ablate", "ae-pretrain"])
def test_the_shell_expanded_glob_is_refused(tree, cmd):
    # genls ae-ablate train/* --val-scenes val/*  ->  train/scene000 train/scene001 --val-scenes val/val000 val/val001
    argv = [cmd, *shell_glob(tree, "train/*"), "--val-scenes", *shell_glob(tree, "val/*"), "-o", "out", *SMALL]
    assert argv[1:6] == ["train/scene000", "train/scene001", "--val-scenes", "val/val000", "val/val001"]
    proc = run_genls(*argv, cwd=tree, env=THREADS)
    assert_one_line_error(proc, "val/val001", "--allow-shared-parent", "quote it")
    assert not (tree / "out").exists()


def test_a_training_scene_beside_a_held_out_one_needs_the_flag(tree):
    with pytest.raises(GenlsError, match="training scene in .*val.*allow-shared-parent"):
        split_scenes([tree / "train" / "scene000", tree / "val" / "val001"], [str(tree / "val" / "val000")])
    train, val = split_scenes(
        [tree / "train" / "scene000", tree / "val" / "val001"], [str(tree / "val" / "val000")], allow_shared_parent=True
    )
    assert [s.name for s in train] == ["scene000", "val001"] and [s.name for s in val] == ["val000"]
    with pytest.raises(GenlsError, match="both a training and a validation"):  # the same scene: never
        split_scenes(
            [tree / "val" / "val000" / "language_features"], [str(tree / "val" / "val000")], allow_shared_parent=True
        )


def test_held_out_values_comma_list_quoted_glob_and_repeats(tree, tmp_path):
    v0, v1 = tree / "val" / "val000", tree / "val" / "val001"
    assert expand_scene_args([f"{v0},{v1}"]) == [v0, v1]
    assert expand_scene_args([str(tree / "val" / "*")]) == [v0, v1]
    assert expand_scene_args([str(v1), str(v0)]) == [v1, v0]  # repeated flag: given order
    assert expand_scene_args([f"{tree / 'other' / '*' / 'scene000'}"]) == [
        tree / "other" / "garden" / "scene000",
        tree / "other" / "kitchen" / "scene000",
    ]
    odd = tmp_path / "a,b"
    odd.mkdir()
    assert expand_scene_args([str(odd)]) == [odd]  # an existing path is taken whole
    with pytest.raises(GenlsError, match="matches no folder"):
        expand_scene_args([str(tree / "nope*")])
    with pytest.raises(GenlsError, match="empty entry"):
        expand_scene_args([f"{v0},,{v1}"])


def test_labels_are_the_shortest_unique_path_suffix(tree):
    scenes = scan_scenes(
        [
            tree / "train" / "scene000",
            tree / "train" / "scene001",
            tree / "other" / "kitchen" / "scene000",
            tree / "other" / "garden" / "scene000",
        ]
    )
    assert [s.name for s in scenes] == ["train/scene000", "scene001", "kitchen/scene000", "garden/scene000"]
    label_scenes(scenes[1:2])
    assert scenes[1].name == "scene001"


def test_quoted_glob_trains_on_training_scenes_only_and_labels_are_unique(tree):
    proc = run_genls(
        "ae-ablate",
        "train/scene000",
        "train/scene001",
        "--val-scenes",
        "other/*/scene000",
        "--dims",
        "2",
        "-o",
        "abl",
        *SMALL,
        "--json",
        cwd=tree,
        env=THREADS,
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["heldout_scenes"] == ["garden/scene000", "kitchen/scene000"]
    assert doc["training_scenes"] == ["train/scene000", "scene001"]
    assert doc["heldout_paths"] == [str((tree / "other" / g / "scene000").resolve()) for g in ("garden", "kitchen")]
    assert doc["training_features"] == 2 * 2 * 40 and doc["heldout_features"] == 2 * 40
    lines = proc.stderr.splitlines()
    (tr,) = [line for line in lines if line.startswith("training scenes (2):")]
    (ho,) = [line for line in lines if line.startswith("held-out scenes (2):")]
    assert str((tree / "train" / "scene001").resolve()) in tr and "other" not in tr
    assert str((tree / "other" / "kitchen" / "scene000").resolve()) in ho


def test_ae_pretrain_takes_a_comma_list(tree):
    proc = run_genls(
        "ae-pretrain",
        "train/scene000",
        "train/scene001",
        "--val",
        "val/val000,val/val001",
        "-o",
        "ae.safetensors",
        "--latent-dim",
        "2",
        *SMALL,
        "--json",
        cwd=tree,
        env=THREADS,
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert [s["name"] for s in doc["heldout_scenes"]] == ["val000", "val001"]
    assert [s["name"] for s in doc["training_scenes"]] == ["scene000", "scene001"]
    assert doc["heldout"]["features"] == 2 * 40
    assert "held-out scenes (2):" in proc.stderr
