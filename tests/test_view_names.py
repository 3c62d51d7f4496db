"""Per-view files are named by the view's image path in its scene (``Camera.output_name``), the
one rule of genls render, pca-viz, query --scene and fit-rgb --save-renders: a Blender capture's
train/r_0 and test/r_0 share a base name and must not overwrite each other."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from genls_cli.formats.ply import GaussianCloud, write_ply


def _read(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None, path
    return img


@pytest.fixture(scope="module")
def blender_field(tmp_path_factory):
    """A tiny Blender-dialect scene (train/r_0 ... and test/r_0 ...) and a language field of
    opaque coloured Gaussians around its origin, with a tiny random autoencoder."""
    from genls_cli.models.autoencoder import LanguageAutoencoder, save_autoencoder
    from genls_cli.synth import generate

    d = tmp_path_factory.mktemp("view_names")
    generate(d / "bl", preset="tiny", seed=1, format="blender")
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    n = 400
    ae = LanguageAutoencoder(in_dim=512, latent_dim=4, encoder_dims=[8], decoder_dims=[8])
    cloud = GaussianCloud(
        means=(0.4 * rng.standard_normal((n, 3))).astype(np.float32),
        sh=rng.standard_normal((n, 1, 3)).astype(np.float32),
        opacity_logits=np.full(n, 3.0, np.float32),
        log_scales=np.full((n, 3), np.log(0.08), np.float32),
        quats=np.tile(np.float32([1, 0, 0, 0]), (n, 1)),
        lang={"m": rng.standard_normal((n, 4)).astype(np.float32)},
        meta={"ae_sha256": save_autoencoder(d / "ae.safetensors", ae, {})},
    )
    write_ply(d / "f.ply", cloud)
    return d


def _same_base_names(scene_dir: Path):
    from genls_cli.scenes import load_scene

    cams = load_scene(scene_dir).cameras
    twins = {c.name for c in cams if Path(c.name).name == "r_0.png"}
    assert twins >= {"train/r_0.png", "test/r_0.png"}, twins  # what the test is about
    return cams


def test_output_name_keeps_folders_and_stays_inside():
    from genls_cli.scenes import Camera

    def name(n: str, suffix: str = ".png") -> str:
        cam = Camera(n, Path(n), np.eye(4), np.eye(3), 4, 4)
        return cam.output_name(suffix).as_posix()

    assert name("train/r_0.png") == "train/r_0.png" and name("test/r_0") == "test/r_0.png"
    assert name("images/frame_00001.jpg", "") == "images/frame_00001"
    assert name("../../etc/x.JPG") == "etc/x.png" and name("/abs/./y.png") == "abs/y.png"
    assert name("a\\b.png") == "a/b.png"


def test_pca_viz_and_render_write_one_png_per_view_under_the_same_names(blender_field, tmp_path):
    from genls_cli.viz.pca import PcaVizSettings, run_pca_viz
    from genls_cli.viz.views import RenderSettings, run_render

    d = blender_field
    cams = _same_base_names(d / "bl")
    expect = sorted(c.output_name(".png").as_posix() for c in cams)
    doc = run_pca_viz(PcaVizSettings(d / "f.ply", tmp_path / "pv", space="latent", level="m", scene=d / "bl"))
    pngs = sorted(Path(p).relative_to(tmp_path / "pv" / "m").as_posix() for p in doc["levels"]["m"]["pngs"])
    on_disk = sorted(p.relative_to(tmp_path / "pv" / "m").as_posix() for p in (tmp_path / "pv" / "m").rglob("*.png"))
    assert pngs == on_disk == expect, (pngs, on_disk)
    train0, test0 = (_read(tmp_path / "pv" / "m" / s / "r_0.png") for s in ("train", "test"))
    assert np.abs(train0.astype(int) - test0).max() > 0  # two cameras, two pictures
    run_render(RenderSettings(d / "f.ply", d / "bl", tmp_path / "r", views="all", pca=True, space="latent", level="m"))
    for rel in expect:  # genls render names (and draws) each view as pca-viz does
        np.testing.assert_array_equal(_read(tmp_path / "r" / rel), _read(tmp_path / "pv" / "m" / rel), err_msg=rel)


def test_query_scene_writes_each_views_maps_in_its_own_folder(blender_field, tmp_path):
    from genls_cli.query.request import QueryRequest, run_query

    d = blender_field
    cams = _same_base_names(d / "bl")
    q = run_query(
        QueryRequest(
            d / "f.ply",
            d / "ae.safetensors",
            ["teapot"],
            scene=d / "bl",
            out_dir=tmp_path / "q",
            clip_model="genls-tiny",
            clip_pretrained=None,
        )
    )
    heat = {v["view"]: Path(v["queries"][0]["heatmap"]) for v in q["views"]}
    assert sorted(heat) == sorted(c.name for c in cams)
    for cam in cams:
        assert heat[cam.name] == tmp_path / "q" / cam.output_name("") / heat[cam.name].name, heat[cam.name]
        assert (
            heat[cam.name].is_file()
            and heat[cam.name].with_name(heat[cam.name].name.replace("heatmap", "mask")).is_file()
        )
    assert len(set(heat.values())) == len(cams)
    doc = json.loads((tmp_path / "q" / "query.json").read_text())
    assert [v["view"] for v in doc["views"]] == [v["view"] for v in q["views"]]


def test_fit_rgb_save_renders_of_every_view_keeps_the_splits_apart(blender_field, tmp_path):
    from genls_cli.fitting.rgb import RGBConfig
    from genls_cli.fitting.rgb_run import RGBRun, run_fit_rgb

    d = blender_field
    cams = _same_base_names(d / "bl")
    cfg = RGBConfig(iterations=1, sh_degree=0, start="random", max_points=300)
    out = tmp_path / "s.ply"
    doc = run_fit_rgb(RGBRun(d / "bl", out, tmp_path / "s.ckpt", cfg, save_renders=tmp_path / "renders"))
    written = sorted(Path(p).relative_to(tmp_path / "renders").as_posix() for p in doc["renders"])
    assert written == sorted(c.output_name(".png").as_posix() for c in cams)
    assert len(list((tmp_path / "renders").rglob("*.png"))) == len(cams)
