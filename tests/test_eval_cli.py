"""`genls eval` and `genls pca-viz` end to end on a synthetic scene: with an oracle language field
(tests/eval_scaffold.py), which pins the protocol, and with the field the real pipeline fits
(tests/lang_world.py).

The synthetic demo scene is 160x120: LangSplat's 30x30 mean filter and 7x7 majority filter are
sized for LERF's ~1000 px wide images and wider than most of its objects (5-20 px), so the
acceptance runs use the same protocol at this image size, --mean-filter 5 --smooth-filter 3
(the default constants are exercised on hand-made maps in test_eval.py).
"""

from __future__ import annotations

import csv
import json
import shutil

import numpy as np
import pytest
import torch
from conftest import assert_one_line_error, run_genls

VIEW = "frame_00001.png"
SCALED = ["--mean-filter", "5", "--smooth-filter", "3"]
TINY_CLIP = ["--clip-model", "genls-tiny", "--clip-pretrained", "none"]


@pytest.fixture(scope="module")
def planted(tmp_path_factory):
    from eval_scaffold import build

    from genls_cli.models.clip import load_clip
    from genls_cli.synth import generate

    root = tmp_path_factory.mktemp("eval")
    scene = root / "demo"
    generate(scene, "demo", 0)
    b = build(scene, load_clip("genls-tiny", None), root / "field", [VIEW])
    # the labelled subset: the view the field was built from
    labels = root / "label"
    labels.mkdir()
    shutil.copy(scene / "label" / "frame_00001.json", labels)
    seg = root / "segmentations"
    shutil.copytree(scene / "segmentations" / "frame_00001", seg / "frame_00001")
    classes = (scene / "segmentations" / "classes.txt").read_text().split("\n")
    # a class without a mask PNG and one whose mask is empty: both must be reported skips
    (seg / "classes.txt").write_text("\n".join([c for c in classes if c] + ["purple vase", "grey ball"]) + "\n")
    import cv2

    cv2.imwrite(str(seg / "frame_00001" / "grey ball.png"), np.zeros((120, 160), np.uint8))
    return {"scene": scene, "labels": labels, "seg": seg, **b}


def eval_args(p, *extra, ae=None):
    return ["eval", p["ply"], "--scene", p["scene"], "--ae", ae or p["ae"], *TINY_CLIP, *extra]


def test_lerf_acceptance_on_planted_features(planted, tmp_path):
    out_csv, vis = tmp_path / "pairs.csv", tmp_path / "vis"
    proc = run_genls(
        *eval_args(planted, "--labels", planted["labels"], *SCALED, "--json", "--csv", out_csv, "--save-vis", vis)
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    from genls_cli.formats.labels import read_lerf_labels

    cats = read_lerf_labels(planted["labels"])[0].categories()
    assert sorted(p["label"] for p in doc["pairs"]) == sorted(cats) and doc["skipped"] == []
    assert all(p["camera"] == VIEW for p in doc["pairs"])
    s = doc["summary"]
    assert s["pairs"] == len(cats) and s["localization"] == 1.0 and s["iou"] >= 0.8, s
    # levels: parts are found on s, objects on m, groups on l
    level = {p["label"]: p["loc_level"] for p in doc["pairs"]}
    assert level["teapot lid"] == "s" and level["red teapot"] == "m" and level["tea set"] == "l"
    assert doc["params"] == {"mean_filter": 5, "smooth_filter": 3, "mask_threshold": 0.4}
    rows = list(csv.DictReader(out_csv.open()))
    assert len(rows) == len(cats) and {r["label"] for r in rows} == set(cats)
    assert np.mean([float(r["iou"]) for r in rows]) == pytest.approx(s["iou"], abs=1e-5)
    pngs = {p.name for p in (vis / "frame_00001").iterdir()}
    assert {"red_teapot.heatmap.png", "red_teapot.mask.png", "red_teapot.points.png"} <= pngs
    assert len(pngs) == 3 * len(cats)
    assert "LERF-OVS" in proc.stderr and "100.0" in proc.stderr


def test_a_wrong_autoencoder_is_refused_and_with_force_scores_low(planted):
    proc = run_genls(*eval_args(planted, "--labels", planted["labels"], *SCALED, ae=planted["wrong_ae"]))
    assert_one_line_error(proc, "--force")
    proc = run_genls(
        *eval_args(planted, "--labels", planted["labels"], *SCALED, "--force", "--json", ae=planted["wrong_ae"])
    )
    assert proc.returncode == 0, proc.stderr
    s = json.loads(proc.stdout)["summary"]
    assert s["localization"] <= 0.5 and s["iou"] < 0.3, s
    assert "warning" in proc.stderr and "--force" in proc.stderr


@pytest.mark.numeric
def test_3dovs_miou_with_reported_skips(planted):
    """What holds on every CPU. The planted field's autoencoder is trained here, so its maps move
    with the CPU's rounding, and a class with no clear stable run (yellow block, orange block,
    green apple) lands on whichever level the protocol's rules pick: its IoU is an accident. The
    objects the field separates (IoU 0.99) and the rules themselves are not."""
    proc = run_genls(
        *eval_args(planted, "--protocol", "3dovs", "--labels", planted["seg"], "--smooth-filter", "3", "--json")
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    s = doc["summary"]
    assert s["pairs"] == 6 and s["per_class"]["red teapot"] >= 0.9 and s["per_class"]["brown cup"] >= 0.9, s
    for p in doc["pairs"]:
        if not p["stable_run"]:  # no stable run on any level: slope 999 everywhere, the first level, t = 0.5
            assert p["level"] == "s" and p["threshold"] == 0.5, p
        assert 0.0 <= p["iou"] <= 1.0 and 0.0 < p["threshold"] < 1.0
    assert s["no_stable_run"] == sum(not p["stable_run"] for p in doc["pairs"])
    reasons = {(k["label"], k["reason"]) for k in doc["skipped"]}
    assert reasons == {
        ("purple vase", "no mask PNG for this class in this view"),
        ("grey ball", "mask is empty (class not visible)"),
    }
    assert doc["params"]["threshold"].startswith("dynamic") and doc["params"]["stability"] == 0.4
    assert s["miou"] == pytest.approx(np.mean([p["iou"] for p in doc["pairs"]]), abs=1e-5)


def test_bad_label_inputs_fail_with_one_clear_line(planted, tmp_path):
    # a label naming an image the scene does not have
    labels = tmp_path / "label"
    labels.mkdir()
    doc = json.loads((planted["labels"] / "frame_00001.json").read_text())
    doc["info"]["name"] = "frame_00999.jpg"
    (labels / "frame_00999.json").write_text(json.dumps(doc))
    assert_one_line_error(run_genls(*eval_args(planted, "--labels", labels)), "frame_00999.jpg", "--skip-missing")
    # with --skip-missing and nothing else left: still an error, never a silent 0
    assert_one_line_error(
        run_genls(*eval_args(planted, "--labels", labels, "--skip-missing")), "image not in the scene"
    )
    empty = tmp_path / "empty"
    empty.mkdir()
    assert_one_line_error(run_genls(*eval_args(planted, "--labels", empty)), "no LERF-OVS label files")
    assert_one_line_error(run_genls(*eval_args(planted, "--labels", planted["labels"], "--smooth-filter", "4")), "odd")


def test_pca_viz_colours_match_a_numpy_pca(planted, tmp_path):
    import cv2

    from genls_cli.formats.ply import read_ply
    from genls_cli.models.autoencoder import decode, load_autoencoder
    from genls_cli.ops.sh import SH_C0

    out = tmp_path / "pca"
    proc = run_genls(
        "pca-viz",
        planted["ply"],
        "--ae",
        planted["ae"],
        "--level",
        "m",
        "--scene",
        planted["scene"],
        "--views",
        VIEW,
        "-o",
        out,
        "--json",
    )
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout)["levels"]["m"]
    src = read_ply(planted["ply"])
    colored = read_ply(out / "pca_m.ply")
    assert colored.lang == {} and colored.meta == {} and colored.num == src.num
    np.testing.assert_array_equal(colored.means, src.means)
    rgb = colored.sh[:, 0, :] * SH_C0 + 0.5

    # independent reference: decode with the AE, numpy eigenvectors of the covariance of all
    # Gaussians (fewer than --sample), 1/99 percentiles
    model, _ = load_autoencoder(planted["ae"])
    z = src.lang["m"] / np.linalg.norm(src.lang["m"], axis=1, keepdims=True)
    x = decode(model, z).astype(np.float64)
    xc = x - x.mean(0)
    ev, vec = np.linalg.eigh(xc.T @ xc)
    vt, var = vec[:, ::-1].T, ev[::-1]
    comps = vt[:3] * np.sign(vt[:3][np.arange(3), np.abs(vt[:3]).argmax(1)])[:, None]
    proj = xc @ comps.T
    lo, hi = np.percentile(proj, 1, axis=0), np.percentile(proj, 99, axis=0)
    ref = np.clip((proj - lo) / (hi - lo), 0, 1)
    np.testing.assert_allclose(rgb, ref, atol=2e-3)
    np.testing.assert_allclose(res["explained_variance"], var[:3] / var.sum(), atol=1e-4)

    # the render of the view the field was built from shows each pixel's own Gaussian colour
    png = cv2.cvtColor(cv2.imread(str(out / "m" / "frame_00001.png")), cv2.COLOR_BGR2RGB) / 255.0
    with np.load(planted["scene"] / "gt" / "frame_00001.npz") as gt:
        depth = gt["depth"]
    ii, jj = np.nonzero(np.isfinite(depth))  # the scaffold's Gaussians, in this order
    assert png.shape == (120, 160, 3)
    assert np.median(np.abs(png[ii, jj] - rgb[: len(ii)])) < 0.03


def test_pca_viz_latent_space_needs_no_autoencoder(planted, tmp_path):
    import torch

    from genls_cli.formats.ply import read_ply
    from genls_cli.viz.pca import pca_colors

    z = torch.from_numpy(read_ply(planted["ply"]).lang["s"])
    colors, pca, used = pca_colors(z, "latent", None, sample=1000, seed=3)
    assert used == 1000 and colors.shape == (len(z), 3)
    assert float(colors.min()) >= 0.0 and float(colors.max()) <= 1.0
    # one colour per distinct latent: Gaussians of the same entity share it
    _, inv = np.unique(z.numpy(), axis=0, return_inverse=True)
    for k in np.unique(inv)[:5]:
        assert float(colors[torch.from_numpy(inv == k)].std(0).max()) < 1e-6
    again, _, _ = pca_colors(z, "latent", None, sample=1000, seed=3)
    assert torch.equal(colors, again)
    proc = run_genls("pca-viz", planted["ply"], "--space", "decoded", "-o", tmp_path / "x")
    assert_one_line_error(proc, "--ae")


# ---------------------------------------------------------------------------- the real pipeline


def test_lerf_acceptance_on_the_fit_lang_field(lang_world, tmp_path):
    """The acceptance on a field made by the real pipeline: planted features of a held-out
    synthetic scene, an autoencoder pretrained on other scenes, fit-rgb, fit-lang (lift). All
    labels of the test views are scored by `genls eval`. Filters are scaled to the 160x120 images
    (LangSplat's 30/7 are set for ~1000 px wide views) and labels compete with each other: the
    random test text encoder places names that share a word ("teapot lid", "teapot body")
    closer to each other than to the canonical phrases, which real CLIP does not."""
    from genls_cli.models.autoencoder import LanguageAutoencoder, load_autoencoder, save_autoencoder

    w = lang_world
    args = ["eval", w.lang_ply, "--scene", w.scene_dir, "--ae", w.ae_path, *TINY_CLIP, *SCALED, "--compete", "--json"]
    proc = run_genls(*args)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    s = doc["summary"]
    assert s["frames"] == len(w.test_cams) and s["skipped"] == 0 and doc["compete"] is True
    assert s["localization"] == 1.0 and s["iou"] >= 0.8, s

    # a deliberately wrong autoencoder (same shape, other weights) is refused, and scores low when forced
    model, meta = load_autoencoder(w.ae_path)
    torch.manual_seed(123)
    wrong = LanguageAutoencoder(
        model.in_dim,
        model.latent_dim,
        meta["architecture"]["encoder_dims"],
        meta["architecture"]["decoder_dims"],
        meta["architecture"]["norm"],
    )
    wrong_path = tmp_path / "wrong.safetensors"
    save_autoencoder(wrong_path, wrong, {})
    wrong_args = ["eval", w.lang_ply, "--scene", w.scene_dir, "--ae", wrong_path, *TINY_CLIP, *SCALED, "--compete"]
    assert_one_line_error(run_genls(*wrong_args), "--force")
    proc = run_genls(*wrong_args, "--force", "--json")
    assert proc.returncode == 0, proc.stderr
    bad = json.loads(proc.stdout)["summary"]
    assert bad["localization"] < s["localization"] - 0.3 and bad["iou"] < s["iou"] - 0.3, bad


def test_unscorable_labels_are_skipped_with_one_line_each_and_maps_langsplat_runs(planted, tmp_path):
    labels = tmp_path / "label"
    labels.mkdir()
    src = planted["labels"] / "frame_00001.json"
    doc = json.loads(src.read_text())
    good = [o["category"] for o in doc["objects"]]
    broken = dict(doc["objects"][0], category="broken box", bbox=[1.0, float("nan"), 5.0, 5.0])
    doc["objects"].append(broken)
    (labels / "frame_00001.json").write_text(json.dumps(doc))
    proc = run_genls(*eval_args(planted, "--labels", labels, *SCALED, "--maps", "langsplat", "--json"))
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert sorted(p["label"] for p in out["pairs"]) == sorted(dict.fromkeys(good))
    (skip,) = out["skipped"]
    assert skip["label"] == "broken box" and skip["file"] == str(labels / "frame_00001.json")
    lines = [line for line in proc.stderr.splitlines() if "broken box" in line]
    assert len(lines) == 1 and str(labels / "frame_00001.json") in lines[0] and "not finite" in lines[0]
    assert out["maps"]["name"] == "langsplat" and out["maps"]["min_support"] == 0.0
    assert out["clip"]["precision"] == "float16"


def test_eval_help_lists_the_choices():
    proc = run_genls("eval", "--help", env={"COLUMNS": "200"})
    assert proc.returncode == 0
    assert "lerf|3dovs" in proc.stdout and "genls|langsplat" in proc.stdout
    assert_one_line_error(run_genls("eval", "x.ply", "--scene", ".", "--ae", "a", "--maps", "paper"), "--maps")


def test_query_2d_takes_the_same_map_rules(planted, tmp_path):
    docs = {}
    for rules in ("genls", "langsplat"):
        proc = run_genls(
            "query",
            planted["ply"],
            planted["names"][0],
            "--ae",
            planted["ae"],
            *TINY_CLIP,
            "--scene",
            planted["scene"],
            "--views",
            VIEW,
            "--out-dir",
            tmp_path / rules,
            "--maps",
            rules,
            "--json",
        )
        assert proc.returncode == 0, proc.stderr
        docs[rules] = json.loads(proc.stdout)
        assert docs[rules]["maps"] == rules
    q = {r: docs[r]["views"][0]["queries"][0] for r in docs}
    assert q["genls"]["max"] != q["langsplat"]["max"]  # unit latents vs latents as rendered
