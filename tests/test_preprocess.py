"""genls preprocess with tiny random-weight SAM and CLIP built through the real loaders.

Scenes are small COLMAP text models written here: 64x48 PNGs with coloured shapes, PINHOLE
cameras, empty points3D.txt. The CLI runs in subprocesses as a user would run it.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch
from conftest import assert_one_line_error, run_genls

from genls_cli.errors import GenlsError
from genls_cli.formats.features import read_features
from genls_cli.preprocess.batch import parse_shard, select_cameras
from genls_cli.preprocess.crops import level_map, mask_box_xywh, mask_crop
from genls_cli.preprocess.mask_filter import mask_filter

W, H = 64, 48
LEVELS = ("default", "s", "m", "l")
# Tiny models, and SAM's filters relaxed so that random weights still give several masks per level
# (random heads predict IoU ~0 and stability 0). The mask filter keeps LangSplat's IoU and inner rules.
TINY = [
    "--sam-model",
    "tiny",
    "--clip-model",
    "genls-tiny",
    "--clip-pretrained",
    "none",
    "--device",
    "cpu",
    "--points-per-side",
    "8",
    "--pred-iou-thresh",
    "0",
    "--stability-score-thresh",
    "0",
    "--box-nms-thresh",
    "1",
    "--crop-nms-thresh",
    "1",
    "--nms-score-thr",
    "-1",
]
ENV = {"OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}  # tiny ops run faster on one thread


def make_scene(root: Path, n: int = 3, sizes: dict[int, tuple[int, int]] | None = None) -> Path:
    """A COLMAP text scene of n images; ``sizes`` overrides the file size of some images."""
    (root / "images").mkdir(parents=True)
    (root / "sparse" / "0").mkdir(parents=True)
    lines = []
    for i in range(n):
        w, h = (sizes or {}).get(i, (W, H))
        img = np.full((h, w, 3), (40 + 30 * i, 90, 150), np.uint8)
        cv2.rectangle(img, (4 + 2 * i, 5), (26, 30 + i), (20, 20, 230), -1)
        cv2.circle(img, (44 - i, 26), 10, (30, 220, 40), -1)
        cv2.line(img, (0, h - 4), (w - 1, h - 10 + i), (250, 250, 250), 2)
        name = f"frame_{i:03d}.png"
        cv2.imwrite(str(root / "images" / name), img)
        lines.append(f"{i + 1} 1 0 0 0 {0.2 * i} 0 0 1 {name}\n\n")
    (root / "sparse" / "0" / "cameras.txt").write_text(f"1 PINHOLE {W} {H} 50 50 32 24\n")
    (root / "sparse" / "0" / "images.txt").write_text("".join(lines))
    (root / "sparse" / "0" / "points3D.txt").write_text("")
    return root


def preprocess(scene: Path, *extra: str, env: dict | None = None):
    proc = run_genls("preprocess", str(scene), *TINY, "--json", *extra, env={**ENV, **(env or {})})
    doc = json.loads(proc.stdout) if proc.returncode == 0 else None
    return proc, doc


def feature_files(scene: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((scene / "language_features").glob("*"))}


def load_npz(path: Path) -> tuple[np.ndarray, np.ndarray]:
    with np.load(path) as z:
        return z["features"], z["seg_maps"]


@pytest.fixture(scope="module")
def done_scene(tmp_path_factory):
    scene = make_scene(tmp_path_factory.mktemp("done") / "scene", n=3)
    proc, doc = preprocess(scene)
    assert proc.returncode == 0, proc.stderr
    return scene, doc


def copy_scene(src: Path, dst: Path, with_features: bool) -> Path:
    shutil.copytree(src, dst, ignore=None if with_features else shutil.ignore_patterns("language_features"))
    return dst


# ---------------------------------------------------------------------------- outputs


def test_outputs_shapes_dtypes_and_level_order(done_scene):
    scene, doc = done_scene
    assert doc["images"] == {"selected": 3, "done": 3, "skipped": 0, "failed": 0}
    assert set(doc["seconds_per_image"]) == {"sam", "filter", "clip", "write"}
    assert doc["clip"]["dim"] == 512 and doc["generator"]["points_per_side"] == 8
    totals = dict.fromkeys(LEVELS, 0)
    for entry in doc["done"]:
        stem = Path(entry["image"]).stem
        features, seg = load_npz(scene / "language_features" / f"{stem}.npz")
        counts = entry["masks"]
        assert features.dtype == np.float16 and seg.dtype == np.int32
        assert seg.shape == (4, H, W)
        assert features.shape == (sum(counts.values()), 512)
        assert np.allclose(np.linalg.norm(features.astype(np.float32), axis=1), 1.0, atol=2e-3)
        start = 0
        for li, level in enumerate(LEVELS):
            n = counts[level]
            assert n <= entry["sam_masks"][level]
            vals = np.unique(seg[li])
            ids = vals[vals >= 0]
            # a level's map points only at its own rows, default first, then s, m, l
            assert ids.min(initial=start) >= start and ids.max(initial=start) < start + max(n, 1)
            if n:
                assert len(ids) >= 1
            else:
                assert (seg[li] == -1).all()
            start += n
            totals[level] += n
    assert doc["masks"] == totals
    assert totals["s"] > 0 and totals["l"] > 0  # the relaxed tiny setup gives real masks
    assert sum(totals.values()) > 8


def test_unmasked_pixels_are_minus_one(done_scene):
    scene, _ = done_scene
    feats = read_features(scene / "language_features" / "frame_000.npz")
    seg = feats.seg_maps
    assert (seg == -1).any()  # some level leaves pixels uncovered
    assert ((seg >= -1) & (seg < feats.num_masks)).all()


def test_zero_masks_give_minus_one_maps_and_empty_features(tmp_path):
    """An image without masks is written (seg -1, no rows) with a warning; when no image of the run
    has any (a wrong or damaged SAM checkpoint), the run ends with one error and leaves no empty file."""
    scene = make_scene(tmp_path / "scene", n=2)
    proc, doc = preprocess(scene, "--pred-iou-thresh", "1000")  # no mask can pass
    assert_one_line_error(proc, "SAM found no mask in any of the 2 images", "--sam-checkpoint")
    warned = [ln for ln in proc.stderr.splitlines() if ln.startswith("warning: ") and "SAM found no mask" in ln]
    assert [w.split()[1] for w in warned] == ["frame_000.png:", "frame_001.png:"], proc.stderr
    assert not list((scene / "language_features").glob("*.npz"))


# ---------------------------------------------------------------------------- resume and shards


def test_resume_skips_valid_and_redoes_corrupt(done_scene, tmp_path):
    scene = copy_scene(done_scene[0], tmp_path / "scene", with_features=True)
    before = feature_files(scene)
    proc, doc = preprocess(scene)
    assert proc.returncode == 0, proc.stderr
    assert doc["images"]["done"] == 0 and doc["images"]["skipped"] == 3
    assert "sam" not in doc  # nothing to do: no model was loaded
    assert feature_files(scene) == before

    target = scene / "language_features" / "frame_001.npz"
    target.write_bytes(before["frame_001.npz"][:100])  # truncated
    proc, doc = preprocess(scene)
    assert proc.returncode == 0, proc.stderr
    assert [d["image"] for d in doc["done"]] == ["frame_001.png"]
    assert doc["images"]["skipped"] == 2
    after = read_features(target)
    orig_f, orig_s = load_npz(done_scene[0] / "language_features" / "frame_001.npz")
    assert np.array_equal(after.features, orig_f) and np.array_equal(after.seg_maps, orig_s)  # deterministic

    proc, doc = preprocess(scene, "--overwrite", "--images", "frame_00[02]*")
    assert proc.returncode == 0, proc.stderr
    assert [d["image"] for d in doc["done"]] == ["frame_000.png", "frame_002.png"]


def test_shards_cover_every_image_once_with_identical_results(done_scene, tmp_path):
    scene = copy_scene(done_scene[0], tmp_path / "scene", with_features=False)
    seen = []
    for i in range(2):
        proc, doc = preprocess(scene, "--shard", f"{i}/2")
        assert proc.returncode == 0, proc.stderr
        seen += [d["image"] for d in doc["done"]]
    assert sorted(seen) == ["frame_000.png", "frame_001.png", "frame_002.png"]
    assert len(seen) == len(set(seen))
    full = feature_files(done_scene[0])
    for name in feature_files(scene):
        a, b = load_npz(scene / "language_features" / name), load_npz(done_scene[0] / "language_features" / name)
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert set(feature_files(scene)) == set(full)


@pytest.mark.parametrize("n", [1, 2, 3, 5, 8])
def test_select_cameras_shards_partition(n):
    cams = [SimpleNamespace(name=f"img_{k:02d}.jpg", stem=f"img_{k:02d}") for k in (7, 3, 0, 11, 5, 1, 2)]
    parts = [[c.name for c in select_cameras(cams, None, (i, n))] for i in range(n)]
    flat = [x for p in parts for x in p]
    assert sorted(flat) == sorted(c.name for c in cams) and len(flat) == len(set(flat))
    assert max(map(len, parts)) - min(map(len, parts)) <= 1


def test_shard_and_glob_parsing():
    assert parse_shard("2/5") == (2, 5) and parse_shard(None) is None
    for bad in ("5/5", "-1/3", "1", "a/b", "0/0"):
        with pytest.raises(GenlsError):
            parse_shard(bad)
    cams = [SimpleNamespace(name=n, stem=Path(n).stem) for n in ("a1.png", "a2.png", "b1.png")]
    assert [c.name for c in select_cameras(cams, "a*")] == ["a1.png", "a2.png"]
    with pytest.raises(GenlsError, match="matches no image"):
        select_cameras(cams, "zzz*")


# ---------------------------------------------------------------------------- LangSplat files


def test_langsplat_round_trip(done_scene, tmp_path):
    scene, _ = done_scene
    out = tmp_path / "langsplat"
    proc = run_genls("preprocess", str(scene), "--to-langsplat", str(out), "--json", env=ENV)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["exported"] == ["frame_000", "frame_001", "frame_002"]
    f = np.load(out / "frame_000_f.npy")
    s = np.load(out / "frame_000_s.npy")
    assert f.dtype == np.float32 and f.shape[1] == 512 and s.dtype == np.float32 and s.shape == (4, H, W)

    fresh = copy_scene(scene, tmp_path / "fresh", with_features=False)
    proc = run_genls("preprocess", str(fresh), "--from-langsplat", str(out), "--json", env=ENV)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["imported"] == ["frame_000", "frame_001", "frame_002"]
    for stem in ("frame_000", "frame_001", "frame_002"):
        a = load_npz(scene / "language_features" / f"{stem}.npz")
        b = load_npz(fresh / "language_features" / f"{stem}.npz")
        assert a[0].dtype == b[0].dtype and np.array_equal(a[0], b[0])
        assert a[1].dtype == b[1].dtype and np.array_equal(a[1], b[1])

    # maps of another size than the scene's images are refused
    proc = run_genls("preprocess", str(fresh), "--from-langsplat", str(out), "-r", "2", "--overwrite", env=ENV)
    assert_one_line_error(proc, "frame_000_s.npy", "64x48", "32x24")


# ---------------------------------------------------------------------------- errors


def test_missing_sam_checkpoint_names_flag_and_download(tmp_path):
    scene = make_scene(tmp_path / "scene", n=1)
    t = time.perf_counter()
    proc = run_genls("preprocess", str(scene), env=ENV)
    assert time.perf_counter() - t < 20
    assert_one_line_error(
        proc,
        "--sam-checkpoint",
        "sam_vit_h_4b8939.pth",
        "https://dl.fbaipublicfiles.com/segment_anything/sam_vit_h_4b8939.pth",
    )
    proc = run_genls("preprocess", str(scene), "--sam-model", "vit_b", "--sam-checkpoint", str(tmp_path / "x.pth"))
    assert_one_line_error(proc, "--sam-checkpoint", "x.pth", "file not found", "sam_vit_b_01ec64.pth")
    assert not (scene / "language_features").exists()


def test_offline_clip_tag_fails_fast_naming_the_flag(tmp_path):
    scene = make_scene(tmp_path / "scene", n=1)
    args = [a for a in TINY if a not in ("--clip-pretrained", "none", "genls-tiny", "--clip-model")]
    t = time.perf_counter()
    proc = run_genls("preprocess", str(scene), *args, env=ENV)
    assert time.perf_counter() - t < 30
    assert_one_line_error(
        proc, "--clip-pretrained", "open_clip_pytorch_model.bin", "huggingface.co/laion/CLIP-ViT-B-16-laion2B-s34B-b88K"
    )


def test_corrupt_and_wrong_size_images_are_reported_and_others_done(tmp_path):
    scene = make_scene(tmp_path / "scene", n=3, sizes={2: (80, 60)})
    (scene / "images" / "frame_001.png").write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    proc, _ = preprocess(scene)
    assert_one_line_error(proc, "2 of 3 images failed", "frame_001.png")
    assert "frame_002.png: image is 80x60 but its camera is 64x48" in proc.stderr
    doc = json.loads(proc.stdout)
    assert [d["image"] for d in doc["done"]] == ["frame_000.png"]
    assert sorted(f["image"] for f in doc["failed"]) == ["frame_001.png", "frame_002.png"]
    assert sorted(p.name for p in (scene / "language_features").iterdir()) == ["frame_000.npz"]  # no temp files


def test_help_does_not_import_torch():
    code = "import sys, genls_cli.app; print(any(m == 'torch' or m.startswith('torch.') for m in sys.modules))"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    import subprocess

    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.stdout.strip() == "False", out.stderr


# ---------------------------------------------------------------------------- crops and maps


def test_crop_tall_mask_hand_made():
    rng = np.random.default_rng(0)
    image = rng.integers(1, 256, (300, 260, 3), dtype=np.uint8)
    mask = np.zeros((300, 260), bool)
    mask[20:245, 50:151] = True  # rows 20..244, cols 50..150: SAM's box w = 100, h = 224
    mask[100:110, 60:70] = False  # a hole: black in the crop
    assert mask_box_xywh(mask) == (50, 20, 100, 224)
    crop = mask_crop(image, mask)
    assert crop.shape == (224, 224, 3) and crop.dtype == np.uint8
    expected = np.zeros((224, 224, 3), np.uint8)
    expected[:, 62:162] = image[20:244, 50:150]  # centred: (224 - 100) // 2 = 62; last row/col cut
    expected[80:90, 72:82] = 0
    assert np.array_equal(crop, expected)


def test_crop_wide_mask_and_single_pixel():
    image = np.zeros((240, 240, 3), np.uint8)
    image[..., 0] = np.arange(240, dtype=np.uint8)[None, :]  # red = column
    image[..., 1] = 77
    mask = np.zeros((240, 240), bool)
    mask[100:201, 5:230] = True  # w = 224, h = 100
    crop = mask_crop(image, mask)
    expected = np.zeros((224, 224, 3), np.uint8)
    expected[62:162, :] = image[100:200, 5:229]
    assert np.array_equal(crop, expected)

    one = np.zeros((240, 240), bool)
    one[7, 9] = True  # LangSplat's crop would be empty: genls uses the pixel itself
    assert np.array_equal(mask_crop(image, one), np.broadcast_to(image[7, 9], (224, 224, 3)))


def test_level_map_later_masks_win_and_offset():
    m = torch.zeros(3, 4, 5, dtype=torch.bool)
    m[0, :2, :3] = True
    m[1, 1:3, 2:5] = True
    m[2, 0, 0] = True
    expected = torch.tensor(
        [[12, 10, 10, -1, -1], [10, 10, 11, 11, 11], [-1, -1, 11, 11, 11], [-1, -1, -1, -1, -1]], dtype=torch.int32
    )
    assert torch.equal(level_map(m, offset=10), expected)
    assert (level_map(m[:0]) == -1).all()


# ---------------------------------------------------------------------------- library pipeline


@pytest.fixture(scope="module")
def tiny_models():
    from genls_cli.models.clip import load_clip
    from genls_cli.models.sam import load_sam

    torch.set_num_threads(1)
    return load_sam("tiny"), load_clip("genls-tiny", None)


def scene_image() -> np.ndarray:
    img = np.full((H, W, 3), (150, 90, 40), np.uint8)
    cv2.rectangle(img, (4, 5), (26, 30), (230, 20, 20), -1)
    cv2.circle(img, (44, 26), 10, (40, 220, 30), -1)
    return img


def test_levels_are_the_three_multimask_outputs(tiny_models):
    """Without filters, level s/m/l hold exactly the predictor's outputs 0/1/2 for the grid points."""
    from segment_anything import SamPredictor
    from segment_anything.utils.amg import build_point_grid

    from genls_cli.preprocess.sam_levels import GeneratorSettings, HierarchicalMaskGenerator

    sam, _ = tiny_models
    img = scene_image()
    settings = GeneratorSettings(
        points_per_side=4,
        points_per_batch=5,
        pred_iou_thresh=0,
        stability_score_thresh=0,
        box_nms_thresh=1.0,
        crop_n_layers=0,
        min_mask_region_area=0,
    )
    levels = HierarchicalMaskGenerator(sam, settings).generate(img)

    pred = SamPredictor(sam)
    pred.set_image(img)
    points = build_point_grid(4) * np.array([W, H])
    expected = {k: [] for k in LEVELS}
    with torch.inference_mode():
        for p in points:
            masks, ious, _ = pred.predict(point_coords=p[None], point_labels=np.array([1]), multimask_output=True)
            for k in range(3):
                expected[LEVELS[1 + k]].append((masks[k].tobytes(), round(float(ious[k]), 4)))
                expected["default"].append((masks[k].tobytes(), round(float(ious[k]), 4)))
    for level in LEVELS:
        got = [(m.tobytes(), round(float(i), 4)) for m, i in zip(levels[level].masks(), levels[level].predicted_iou)]
        assert sorted(got) == sorted(expected[level]), level


def test_preprocessor_rows_maps_and_crops(tiny_models):
    """Maps are LangSplat's overwrite loop over the kept masks; each row is CLIP of that mask's crop."""
    from genls_cli.preprocess.pipeline import FilterSettings, Preprocessor
    from genls_cli.preprocess.sam_levels import GeneratorSettings

    sam, clip = tiny_models
    gen = GeneratorSettings(
        points_per_side=8, pred_iou_thresh=0, stability_score_thresh=0, box_nms_thresh=1.0, crop_nms_thresh=1.0
    )
    pre = Preprocessor(sam, clip, gen, FilterSettings(score_thr=-1), clip_batch_size=3)
    img = scene_image()
    res = pre.process(img.astype(np.float32) / 255.0, keep_masks=True)
    feats = res.features
    row = 0
    for li, level in enumerate(LEVELS):
        kept = res.kept_masks[level]
        assert len(kept) == res.masks_per_level[level]
        seg = -np.ones((H, W), np.int32)
        for i, m in enumerate(kept):
            seg[m] = row + i
        assert np.array_equal(feats.seg_maps[li], seg), level
        for i, m in enumerate(kept):
            x = torch.from_numpy(mask_crop(img, m)).permute(2, 0, 1)[None].float() / 255
            mean = torch.tensor(clip.mean).view(1, 3, 1, 1)
            std = torch.tensor(clip.std).view(1, 3, 1, 1)
            with torch.no_grad():
                ref = clip.model.encode_image((x - mean) / std).float()
            ref = (ref / ref.norm()).numpy()[0]
            assert np.allclose(feats.features[row + i].astype(np.float32), ref, atol=2e-3)
        row += len(kept)
    assert row == feats.num_masks > 3


def test_preprocessor_keeps_what_mask_filter_keeps(tiny_models):
    from genls_cli.preprocess.pipeline import FilterSettings, Preprocessor
    from genls_cli.preprocess.sam_levels import GeneratorSettings, HierarchicalMaskGenerator

    sam, clip = tiny_models
    gen = GeneratorSettings(
        points_per_side=6, pred_iou_thresh=0, stability_score_thresh=0, box_nms_thresh=1.0, crop_nms_thresh=1.0
    )
    img = scene_image()
    res = Preprocessor(sam, clip, gen, FilterSettings()).process(img, keep_masks=True)
    levels = HierarchicalMaskGenerator(sam, gen).generate(img)
    for level in LEVELS:
        masks = levels[level].masks()
        keep = mask_filter(torch.from_numpy(masks), torch.from_numpy(levels[level].scores()))
        assert np.array_equal(res.kept_masks[level], masks[keep.numpy()])


def test_interrupt_while_writing_leaves_no_partial_file(tiny_models, tmp_path, monkeypatch):
    from genls_cli.preprocess.batch import run_images
    from genls_cli.preprocess.pipeline import Preprocessor
    from genls_cli.preprocess.sam_levels import GeneratorSettings
    from genls_cli.scenes import load_scene

    scene = make_scene(tmp_path / "scene", n=2)
    sam, clip = tiny_models
    pre = Preprocessor(sam, clip, GeneratorSettings(points_per_side=2, crop_n_layers=0))
    cams = load_scene(scene).cameras

    def interrupted_write(file, **arrays):  # the writer passes an open temp file
        if hasattr(file, "write"):
            file.write(b"PK\x03\x04 half an archive")
        else:
            Path(file).write_bytes(b"PK\x03\x04 half an archive")
        raise KeyboardInterrupt

    monkeypatch.setattr(np, "savez_compressed", interrupted_write)
    with pytest.raises(KeyboardInterrupt):
        list(run_images(scene, cams, pre))
    out = scene / "language_features"  # made with the first file written, removed if that write fails
    assert not out.exists() or list(out.iterdir()) == []


def test_generator_iou_and_stability_thresholds(tiny_models):
    """Each level keeps exactly its masks with predicted IoU > t1 and stability >= t2."""
    from genls_cli.preprocess.sam_levels import GeneratorSettings, HierarchicalMaskGenerator

    sam, _ = tiny_models
    img = scene_image()
    base = dict(
        points_per_side=4, crop_n_layers=0, box_nms_thresh=1.0, min_mask_region_area=0, stability_score_offset=0.01
    )  # random logits are ~0.1: a small offset spreads the random model's stability scores
    everything = HierarchicalMaskGenerator(
        sam, GeneratorSettings(**base, pred_iou_thresh=0, stability_score_thresh=0)
    ).generate(img)
    pool = everything["default"]
    t1 = float(np.median(pool.predicted_iou))
    t2 = float(np.median(pool.stability_score))
    assert 0 < t2 < 1
    filtered = HierarchicalMaskGenerator(
        sam, GeneratorSettings(**base, pred_iou_thresh=t1, stability_score_thresh=t2)
    ).generate(img)
    for level in LEVELS:
        allm = everything[level]
        sel = (allm.predicted_iou > t1) & (allm.stability_score >= t2)
        want = sorted(m.tobytes() for m, k in zip(allm.masks(), sel) if k)
        got = sorted(m.tobytes() for m in filtered[level].masks())
        assert got == want, level
    assert 0 < len(filtered["default"]) < len(pool)


@pytest.mark.parametrize("min_area", [0, 30])
def test_default_level_is_the_official_generator_output(tiny_models, min_area):
    """Level 'default' equals SamAutomaticMaskGenerator's masks, in the same order."""
    from segment_anything import SamAutomaticMaskGenerator

    from genls_cli.preprocess.sam_levels import GeneratorSettings, HierarchicalMaskGenerator

    sam, _ = tiny_models
    img = scene_image()
    kw = dict(
        points_per_side=6,
        points_per_batch=16,
        pred_iou_thresh=0.0,
        stability_score_thresh=0.1,
        stability_score_offset=0.01,
        box_nms_thresh=1.0,
        crop_n_layers=1,
        crop_nms_thresh=1.0,
        min_mask_region_area=min_area,
    )
    ours = HierarchicalMaskGenerator(sam, GeneratorSettings(**kw)).generate(img)["default"]
    official = SamAutomaticMaskGenerator(sam, **kw).generate(img)
    assert len(official) > 3
    assert len(ours) == len(official)
    for mask, box, iou, stab, ref in zip(ours.masks(), ours.boxes, ours.predicted_iou, ours.stability_score, official):
        assert np.array_equal(mask, ref["segmentation"])
        assert [box[0], box[1], box[2] - box[0], box[3] - box[1]] == ref["bbox"]
        assert iou == pytest.approx(ref["predicted_iou"], abs=1e-6)
        assert stab == pytest.approx(ref["stability_score"], abs=1e-6)
