"""genls view end to end in a real headless Chromium (selenium): the page loads and draws the
splats, a query typed into viser's text box recolours the pixels of the queried object (checked
against the synthetic scene's ground-truth mask for the starting view), and the Export button
writes the selection PLY.

Needs /usr/bin/chromium and /usr/bin/chromedriver (Debian: apt-get install chromium
chromium-driver; .ci/run installs them). Screenshots: tests/artifacts/view_{before,after}.png.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT, run_genls

CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"
ARTIFACTS = ROOT / "tests" / "artifacts"
QUERY = "white teapot, toy blocks"  # the first is the current query: its heatmap is shown
START = "frame_00001"


def _browser(tmp_path: Path):
    if not (Path(CHROMIUM).exists() and Path(CHROMEDRIVER).exists()):
        if os.environ.get("CI"):
            pytest.fail("CI must have chromium and chromedriver (.ci/run installs them)")
        pytest.skip("no /usr/bin/chromium + /usr/bin/chromedriver (apt-get install chromium chromium-driver)")
    webdriver = pytest.importorskip("selenium.webdriver")
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--enable-unsafe-swiftshader",
        "--use-angle=swiftshader",
        "--window-size=960,720",
        f"--user-data-dir={tmp_path / 'chromium-profile'}",
    ):
        opts.add_argument(flag)
    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)


def _shot(driver, path: Path) -> np.ndarray:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    driver.save_screenshot(str(path))
    return cv2.imread(str(path))[:, :, ::-1].astype(np.float64)  # RGB


def _wait(cond, timeout: float, what: str):
    end = time.time() + timeout
    while time.time() < end:
        v = cond()
        if v is not None and v is not False:
            return v
        time.sleep(0.5)
    raise AssertionError(f"timed out waiting for {what}")


def _canvas_mask(mask: np.ndarray, cam, h_c: int, w_c: int) -> np.ndarray:
    """A camera-image mask in canvas pixels: the viewer starts at ``cam``'s pose with its vertical
    field of view, so canvas pixel (u, v) sees the camera pixel (u - w_c/2, v - h_c/2) * H/h_c + (cx, cy)."""
    v, u = np.mgrid[0:h_c, 0:w_c]
    s = cam.height / h_c
    x = np.floor((u + 0.5 - w_c / 2) * s + cam.K[0, 2]).astype(int)
    y = np.floor((v + 0.5 - h_c / 2) * s + cam.K[1, 2]).astype(int)
    ok = (x >= 0) & (x < cam.width) & (y >= 0) & (y < cam.height)
    out = np.zeros((h_c, w_c), bool)
    out[ok] = mask[y[ok], x[ok]]
    return out


@pytest.mark.slow
def test_view_in_chromium_query_recolours_the_object_and_exports(lang_world, tmp_path):
    import cv2

    from genls_cli.formats.ply import read_ply

    W = lang_world
    driver = _browser(tmp_path)
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    export = tmp_path / "export"
    server = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "genls_cli",
            "view",
            str(W.lang_ply),
            "--ae",
            str(W.ae_path),
            "--clip-model",
            "genls-tiny",
            "--clip-pretrained",
            "none",
            "--compete",
            "--scene",
            str(W.scene_dir),
            "--view",
            START,
            "--port",
            "0",
            "-o",
            str(export),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        url = server.stdout.readline().strip()
        assert url.startswith("http://127.0.0.1:"), server.stderr.read() if server.poll() is not None else url
        from selenium.webdriver.common.by import By
        from selenium.webdriver.common.keys import Keys

        driver.get(url)
        _wait(lambda: "Type a query." in driver.find_element(By.TAG_NAME, "body").text, 90, "the 3D cache")
        for b in driver.find_elements(By.CSS_SELECTOR, ".mantine-Notification-root button"):
            b.click()  # close notifications (software WebGL, cache ready) so they hide nothing
        time.sleep(1.5)  # their closing animation
        # it draws: the splats, not a blank canvas
        before = _wait(
            lambda: (lambda im: im if im[150:, :600].std() > 20 else None)(_shot(driver, tmp_path / "view_before.png")),
            60,
            "a drawn canvas",
        )
        box = driver.find_element(
            By.XPATH,
            "//label[normalize-space()='Queries']/ancestor::div[contains(@class,'mantine-Flex-root')][1]//input",
        )
        box.send_keys(QUERY, Keys.ENTER)
        _wait(lambda: "Gaussians at level" in driver.find_element(By.TAG_NAME, "body").text, 60, "the query result")
        after = _wait(
            lambda: (lambda im: im if np.abs(im - before)[150:, :600].mean() > 10 else None)(
                _shot(driver, tmp_path / "view_after.png")
            ),
            60,
            "the recoloured splats",
        )
        time.sleep(2)  # the last frame of the update
        after = _shot(driver, tmp_path / "view_after.png")

        # where the teapot is in the starting view: ground truth of the ray caster, level m
        cam = W.scene.camera(START)
        ids = W.gt_ids(cam.stem)
        h_c, w_c = before.shape[:2]
        obj = _canvas_mask(ids[1] == W.levels["m"].index("white teapot"), cam, h_c, w_c)
        obj = cv2.erode(obj.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)  # keep off the outline
        with np.load(W.scene_dir / "gt" / f"{cam.stem}.npz") as z:
            surface = np.isfinite(z["depth"])  # not the empty background, where viser shows white
        table = _canvas_mask((ids[2] == -1) & surface, cam, h_c, w_c)  # the table: neither blocks nor teapot
        table = cv2.erode(table.astype(np.uint8), np.ones((25, 25), np.uint8)).astype(bool)
        panel = np.zeros_like(obj)
        panel[:380, 600:] = True  # the GUI panel floats top right
        obj &= ~panel
        table &= ~panel
        assert obj.sum() > 2000 and table.sum() > 20000
        b_obj, a_obj, a_tab = before[obj].mean(0), after[obj].mean(0), after[table].mean(0)
        assert abs(b_obj[0] - b_obj[2]) < 30, b_obj  # before: the white-grey teapot, in RGB
        assert a_obj[0] > 90 and a_obj[0] - a_obj[2] > 60 and a_obj[0] - a_obj[1] > 60, a_obj  # turbo's red
        assert a_tab[0] < 80 and a_tab[2] > a_tab[0], a_tab  # the rest: turbo's low end, dark blue-violet

        driver.find_element(By.XPATH, "//button[normalize-space()='Export selection']").click()
        doc_path = export / "white_teapot_toy_blocks.json"
        _wait(doc_path.exists, 30, "the export")
        doc = json.loads(doc_path.read_text())
        first = doc["gaussians"][0]
        assert doc["queries"] == ["white teapot", "toy blocks"] and first["count"] > 100
        sel = read_ply(first["output"])
        assert sel.num == first["count"] and sel.meta["query"] == "white teapot"
        # the exported Gaussians are where the teapot is: most project into its ground-truth mask
        pc = (cam.viewmat @ np.c_[sel.means, np.ones(sel.num)].T).T
        uv = (cam.K @ pc[:, :3].T).T
        x, y = (uv[:, 0] / uv[:, 2]).astype(int), (uv[:, 1] / uv[:, 2]).astype(int)
        ok = (x >= 0) & (x < cam.width) & (y >= 0) & (y < cam.height)
        teapot = ids[1] == W.levels["m"].index("white teapot")
        grown = cv2.dilate(teapot.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        # (72% when written: the rest is the pink block, which the random tiny text tower rates close
        # to "white teapot", as the heatmap shows; the teapot covers a few % of the view)
        assert ok.sum() > 50 and grown[y[ok], x[ok]].mean() > 0.6
    finally:
        driver.quit()
        if server.poll() is None:
            server.send_signal(signal.SIGINT)
            try:
                server.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                server.kill()
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        for name in ("view_before.png", "view_after.png"):
            if (tmp_path / name).exists():
                shutil.copy(tmp_path / name, ARTIFACTS / name)
    assert server.returncode == 0


def _planted_fit(scene_dir: Path, out: Path, prune: bool) -> Path:
    """fit-rgb's loop on a start with a Gaussian at every camera centre (floaters that cover a
    camera, as a sparse start grows them), then its final near-plane prune (or not), as a PLY."""
    from genls_cli.fitting.rgb import RGBConfig, RGBTrainer, train
    from genls_cli.formats.ply import write_ply
    from genls_cli.scenes import load_scene
    from genls_cli.scenes.points import Start

    scene = load_scene(scene_dir)
    centers = np.stack([c.center for c in scene.cameras]).astype(np.float32)
    pts = np.concatenate([scene.points, centers]).astype(np.float32)
    cols = np.concatenate([scene.colors, np.full((len(centers), 3), 0.9, np.float32)])
    trainer = RGBTrainer(scene, RGBConfig(iterations=60, sh_degree=0), start=Start(pts, cols, "scene points"))
    train(trainer, 60)
    with __import__("torch").no_grad():  # the planted floaters opaque, as the capture had them
        far = trainer.gaussians.opacity_logits[-len(centers) :]
        far.clamp_(min=0.0)
    if prune:
        assert trainer.prune_inside_near_plane() >= len(centers) - 1
    write_ply(out, trainer.cloud())
    return out


def _viewer_shot(ply: Path, scene_dir: Path, view: str, tmp_path: Path, name: str) -> np.ndarray:
    """A screenshot of genls view of ``ply`` started at camera ``view``."""
    driver = _browser(tmp_path)
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [sys.executable, "-m", "genls_cli", "view", str(ply), "--scene", str(scene_dir), "--view", view]
    server = subprocess.Popen([*cmd, "--port", "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        url = server.stdout.readline().strip()
        assert url.startswith("http://127.0.0.1:"), server.stderr.read() if server.poll() is not None else url
        from selenium.webdriver.common.by import By

        driver.get(url)
        _wait(lambda: driver.find_elements(By.TAG_NAME, "canvas"), 90, "the canvas")
        time.sleep(3)
        for b in driver.find_elements(By.CSS_SELECTOR, ".mantine-Notification-root button"):
            b.click()
        time.sleep(2)
        _wait(lambda: (lambda im: im if im[:, :600].std() > 5 else None)(_shot(driver, tmp_path / name)), 60, "splats")
        time.sleep(2)
        return _shot(driver, tmp_path / name)
    finally:
        driver.quit()
        if server.poll() is None:
            server.send_signal(signal.SIGINT)
            try:
                server.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                server.kill()
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        if (tmp_path / name).exists():
            shutil.copy(tmp_path / name, ARTIFACTS / name)


def _camera_crop(shot: np.ndarray, cam) -> np.ndarray:
    """The canvas region the camera's image covers (the viewer keeps its vertical fov), at the
    camera's size; NaN where viser's GUI panel floats (top right)."""
    import cv2

    h_c, w_c = shot.shape[:2]
    s = h_c / cam.height
    u0, v0 = w_c / 2 - cam.K[0, 2] * s, h_c / 2 - cam.K[1, 2] * s
    img = shot.copy()
    img[:380, 600:] = np.nan
    crop = img[int(round(v0)) : int(round(v0 + cam.height * s)), int(round(u0)) : int(round(u0 + cam.width * s))]
    return cv2.resize(crop, (cam.width, cam.height), interpolation=cv2.INTER_AREA)


@pytest.mark.slow
def test_viewer_at_a_training_camera_matches_genls_render(tiny_scene, tmp_path):
    """What fit-rgb writes looks the same in viser as in genls render at a training camera: the
    floaters that cover a camera (culled at genls's near plane, drawn by viser) are pruned."""
    import cv2

    from genls_cli.scenes import load_scene

    cam = load_scene(tiny_scene).cameras[1]
    diffs = {}
    for prune in (True, False):
        ply = _planted_fit(tiny_scene, tmp_path / f"fit_{prune}.ply", prune)
        out = tmp_path / f"render_{prune}"
        proc = run_genls("render", ply, "--scene", tiny_scene, "--views", cam.name, "--background", "1,1,1", "-o", out)
        assert proc.returncode == 0, proc.stderr
        ours = cv2.imread(str(out / f"{cam.stem}.png"))[:, :, ::-1].astype(np.float64)
        theirs = _camera_crop(_viewer_shot(ply, tiny_scene, cam.stem, tmp_path, f"view_near_{prune}.png"), cam)
        diffs[prune] = float(np.nanmean(np.abs(theirs - ours)))
    assert diffs[True] < 20 and diffs[False] > diffs[True] + 10, diffs
