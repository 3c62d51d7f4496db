"""genls render: views with the metrics fit-rgb --eval reports, comparisons, camera paths and videos,
language colourings, on scenes in every dialect genls synth writes."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_one_line_error, run_genls

from genls_cli.scenes.camera import Camera
from genls_cli.scenes.camera_path import camera_path, focus_point, look_at


@pytest.fixture(scope="module")
def fitted(tiny_scene, tmp_path_factory):
    """A short fit-rgb --eval of the tiny scene: the PLY and fit-rgb's own report."""
    out = tmp_path_factory.mktemp("fit") / "tiny.ply"
    proc = run_genls("fit-rgb", tiny_scene, "-o", out, "--iterations", "30", "--eval", "--json")
    assert proc.returncode == 0, proc.stderr
    return out, json.loads(proc.stdout)


def test_render_metrics_equal_fit_rgb_eval_and_compare_is_photo_render_error(tiny_scene, fitted, tmp_path):
    import cv2

    ply, fit = fitted
    out = tmp_path / "r"
    proc = run_genls("render", ply, "--scene", tiny_scene, "--views", "test", "--compare", "-o", out, "--json")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert len(doc["views"]) == fit["test"]["views"] == 2
    assert doc["mean"]["psnr"] == pytest.approx(fit["test"]["psnr"], abs=1e-4)
    assert doc["mean"]["ssim"] == pytest.approx(fit["test"]["ssim"], abs=1e-4)
    assert "lpips" in doc["mean"] or doc["lpips"].startswith("skipped")
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    assert [r["view"] for r in rows] == [v["view"] for v in doc["views"]] + ["mean"]
    assert float(rows[-1]["psnr"]) == pytest.approx(doc["mean"]["psnr"], abs=1e-5)
    assert json.loads((out / "metrics.json").read_text())["mean"] == doc["mean"]
    view = doc["views"][0]["view"]
    render = cv2.imread(str(out / f"{Path(view).stem}.png"))
    side = cv2.imread(str(out / "compare" / f"{Path(view).stem}.png"))
    h, w = render.shape[:2]
    assert side.shape[:2] == (h, 3 * w)
    assert np.array_equal(side[:, w : 2 * w], render)  # photo | render | error
    photo = cv2.imread(str(tiny_scene / "images" / view))
    assert np.abs(side[:, :w].astype(int) - photo).max() <= 1
    # the PSNR of the written render against the photo is the reported one (8-bit rounding aside)
    mse = np.mean((render.astype(float) - photo.astype(float)) ** 2) / 255**2
    assert -10 * np.log10(mse) == pytest.approx(doc["views"][0]["psnr"], abs=0.05)
    assert "render: 2/2 (100%)" in proc.stderr  # a progress line (stderr is a pipe)


def test_orbit_video_has_the_frames_and_size_asked_for(tiny_scene, fitted, tmp_path):
    import cv2

    out = tmp_path / "p"
    proc = run_genls(
        "render",
        fitted[0],
        "--scene",
        tiny_scene,
        "--path",
        "orbit",
        "--frames",
        "7",
        "--fps",
        "5",
        "-r",
        "2",
        "-o",
        out,
    )
    assert proc.returncode == 0, proc.stderr
    cap = cv2.VideoCapture(str(out / "orbit.mp4"))
    size = (cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    count = 0
    while cap.read()[0]:
        count += 1
    assert count == 7 and size == (32, 24) and cap.get(cv2.CAP_PROP_FPS) == pytest.approx(5)
    assert sorted(p.name for p in (out / "orbit").iterdir()) == [f"frame_{i:05d}.png" for i in range(7)]
    assert not [p for p in out.iterdir() if "partial" in p.name]


def read_png(path) -> np.ndarray:
    import cv2

    return cv2.imread(str(path))[:, :, ::-1]


def _ring(n: int = 6, radius: float = 3.0, height: float = 1.0) -> list[Camera]:
    K = np.array([[50.0, 0, 40], [0, 50.0, 30], [0, 0, 1]])
    cams = []
    for i in range(n):
        t = 2 * np.pi * i / n
        eye = np.array([radius * np.cos(t), radius * np.sin(t), height])
        m = look_at(eye, np.zeros(3), np.array([0.0, 0.0, 1.0]))
        cams.append(Camera(f"c{i}.png", Path(f"c{i}.png"), m, K, 80, 60, (80, 60)))
    return cams


def test_camera_paths_fitted_to_a_ring_of_cameras():
    cams = _ring()
    np.testing.assert_allclose(focus_point(cams), 0, atol=1e-9)
    # look_at: the target projects to the principal point, up is up in the picture
    m = cams[0].viewmat
    np.testing.assert_allclose((m @ [0, 0, 0, 1])[:2], 0, atol=1e-12)
    assert (m @ [0, 0, 2, 1])[1] < (m @ [0, 0, 0, 1])[1]  # a higher point is higher in the image (y down)
    orbit = camera_path(cams, "orbit", 12)
    for c in orbit:
        np.testing.assert_allclose(np.linalg.norm(c.center[:2]), 3.0, atol=1e-9)
        np.testing.assert_allclose(c.center[2], 1.0, atol=1e-9)
        np.testing.assert_allclose((c.viewmat @ [0, 0, 0, 1])[:2], 0, atol=1e-9)
        assert (c.width, c.height) == (80, 60) and np.array_equal(c.K, cams[0].K)
    np.testing.assert_allclose(orbit[0].center, cams[0].center, atol=1e-9)  # starts at the first camera
    inter = camera_path(cams, "interpolate", 18)  # 3 frames a segment: every third is a camera
    for i, c in enumerate(cams):
        np.testing.assert_allclose(inter[3 * i].viewmat, c.viewmat, atol=1e-9)
    spiral = camera_path(cams, "spiral", 10)
    assert len(spiral) == 10 and all(np.all(np.isfinite(c.viewmat)) for c in spiral)


def test_render_bad_flags_are_one_line(tiny_scene, fitted, tmp_path):
    ply = fitted[0]
    for args, needle in [
        (["--pca", "--query", "x", "--ae", ply], "--pca and --query"),
        (["--query", "teapot"], "--query needs --ae"),
        (["--path", "orbit", "--compare"], "--compare"),
        (["--views", "nope"], "no camera for image 'nope'"),
        (["--path", "zigzag"], "--path zigzag"),
    ]:
        proc = run_genls("render", ply, "--scene", tiny_scene, "-o", tmp_path / "o", *args)
        assert_one_line_error(proc, needle)
        assert not (tmp_path / "o").exists()
    proc = run_genls("render", ply, "--pca", "--space", "latent", "--scene", tiny_scene, "-o", tmp_path / "o")
    assert_one_line_error(proc, "no language latents")


@pytest.mark.slow
def test_render_works_on_every_synth_dialect(fitted, tmp_path):
    """synth's dialects keep COLMAP's world: the tiny scene's PLY renders the same in each."""
    from genls_cli.scenes import load_scene
    from genls_cli.synth import generate
    from genls_cli.viz.views import RenderSettings, run_render

    seen = {}
    for fmt in ("colmap", "colmap-text", "nerfstudio", "instant-ngp", "blender"):
        generate(tmp_path / fmt, preset="tiny", seed=1, format=fmt)
        doc = run_render(RenderSettings(fitted[0], tmp_path / fmt, tmp_path / f"out_{fmt}", views="all"))
        assert len(doc["views"]) == len(doc["pngs"]) == 10, (fmt, doc["views"])
        cams = {c.name: c for c in load_scene(tmp_path / fmt).cameras}
        # keyed by camera centre: Blender renames the views (train/r_0, ...)
        seen[fmt] = {tuple(np.round(cams[v["view"]].center, 4)): read_png(p) for v, p in zip(doc["views"], doc["pngs"])}
    for fmt, got in seen.items():  # the same world, the same cameras: the same pictures
        assert got.keys() == seen["colmap"].keys(), fmt
        for k, img in got.items():
            assert np.abs(img.astype(int) - seen["colmap"][k]).max() <= 1, (fmt, k)


@pytest.mark.slow
def test_render_colours_a_language_field_as_pca_viz_and_query_do(lang_world, tmp_path):
    from genls_cli.query.request import QueryRequest, run_query
    from genls_cli.viz.pca import PcaVizSettings, run_pca_viz
    from genls_cli.viz.views import HEAT_WEIGHT, RenderSettings, run_render

    W = lang_world
    view = W.test_cams[0].stem
    pca = run_render(
        RenderSettings(W.lang_ply, W.scene_dir, tmp_path / "pca", views=view, pca=True, ae=W.ae_path, level="m")
    )
    run_pca_viz(PcaVizSettings(W.lang_ply, tmp_path / "pv", ae=W.ae_path, level="m", scene=W.scene_dir, views=[view]))
    assert pca["level"] == "m"
    np.testing.assert_array_equal(
        read_png(tmp_path / "pca" / f"{view}.png"), read_png(tmp_path / "pv" / "m" / f"{view}.png")
    )
    q = run_query(
        QueryRequest(
            W.lang_ply,
            W.ae_path,
            ["white teapot"],
            scene=W.scene_dir,
            views=view,
            out_dir=tmp_path / "q",
            clip_model="genls-tiny",
            clip_pretrained=None,
        )
    )
    level = q["views"][0]["queries"][0]["level"]
    run_render(
        RenderSettings(
            W.lang_ply,
            W.scene_dir,
            tmp_path / "h",
            views=view,
            query="white teapot",
            ae=W.ae_path,
            level=level,
            clip_model="genls-tiny",
            clip_pretrained=None,
        )
    )
    rgb = run_render(RenderSettings(W.lang_ply, W.scene_dir, tmp_path / "rgb", views=view))
    assert rgb["mode"] == "rgb"
    mixed = read_png(tmp_path / "h" / f"{view}.png").astype(float) / 255
    plain = read_png(tmp_path / "rgb" / f"{view}.png").astype(float) / 255
    heat = read_png(Path(q["views"][0]["queries"][0]["heatmap"])).astype(float) / 255
    # the render is the query's own heatmap laid over the RGB render (8-bit rounding aside)
    np.testing.assert_allclose(mixed, (1 - HEAT_WEIGHT) * plain + HEAT_WEIGHT * heat, atol=2.5 / 255)
