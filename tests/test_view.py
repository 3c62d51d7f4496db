"""genls view without a browser: what the browser is sent, the colour modes against independent
computations, the camera conversion, the query and export handlers (against `genls query` run as
a subprocess), the wired GUI worker, and the command's errors and signals.

The end-to-end run in a real browser is tests/test_view_browser.py."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import ROOT, assert_one_line_error, run_genls

pytest.importorskip("viser")

TINY_CLIP = ["--clip-model", "genls-tiny", "--clip-pretrained", "none"]
SH_C0 = 0.28209479177387814


def _random_cloud(n: int, degree: int = 3, seed: int = 0):
    from genls_cli.formats.ply import GaussianCloud

    rng = np.random.default_rng(seed)
    return GaussianCloud(
        means=rng.normal(size=(n, 3)).astype(np.float32),
        sh=rng.normal(size=(n, (degree + 1) ** 2, 3)).astype(np.float32),
        opacity_logits=rng.normal(size=n).astype(np.float32),
        log_scales=rng.uniform(-4, -1, (n, 3)).astype(np.float32),
        quats=rng.normal(size=(n, 4)).astype(np.float32),
    )


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """v rotated by the unit quaternion q (w, x, y, z): q v q*, by Hamilton products."""

    def mul(a, b):
        w1, x1, y1, z1 = a
        w2, x2, y2, z2 = b
        return np.array(
            [
                w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            ]
        )

    q = q / np.linalg.norm(q)
    return mul(mul(q, np.r_[0.0, v]), q * np.array([1, -1, -1, -1]))[1:]


# ------------------------------------------------------------------------------------ display


def test_display_index_subsamples_with_a_fixed_seed():
    from genls_cli.viewer.display import display_index

    assert np.array_equal(display_index(50, 100), np.arange(50))
    a, b, c = display_index(10_000, 1000, seed=0), display_index(10_000, 1000, seed=0), display_index(10_000, 1000, 1)
    assert len(a) == 1000 and len(np.unique(a)) == 1000 and np.all(np.diff(a) > 0)
    assert a.min() >= 0 and a.max() < 10_000
    assert np.array_equal(a, b) and not np.array_equal(a, c)


@pytest.mark.parametrize("degree", [0, 1, 3])
def test_splats_are_the_ply_geometry_and_dc_colour(tmp_path, degree):
    from genls_cli.formats.ply import read_ply, write_ply
    from genls_cli.viewer.display import splats

    write_ply(tmp_path / "s.ply", _random_cloud(300, degree))  # through the file, as the viewer gets it
    cloud = read_ply(tmp_path / "s.ply")
    sp = splats(cloud, max_splats=120, seed=3)
    assert sp.num == 120
    i = sp.index
    assert np.array_equal(sp.centers, cloud.means[i])
    assert np.allclose(sp.rgbs, np.clip(SH_C0 * cloud.sh[i, 0] + 0.5, 0, 1), atol=1e-6)
    assert np.allclose(sp.opacities[:, 0], 1 / (1 + np.exp(-cloud.opacity_logits[i])), atol=1e-6)
    for row in range(0, 120, 17):  # Σ = R S² Rᵀ: its eigenvectors are the rotated axes, eigenvalues s²
        g = i[row]
        s = np.exp(cloud.log_scales[g].astype(np.float64))
        for axis in range(3):
            e = _rotate(cloud.quats[g].astype(np.float64), np.eye(3)[axis])
            assert np.allclose(sp.covariances[row] @ e, s[axis] ** 2 * e, rtol=1e-4, atol=1e-9)


# ------------------------------------------------------------------------------------ colours


def test_relevancy_colours_are_the_heatmap_pngs_turbo():
    from genls_cli.query.outputs import heatmap_rgb
    from genls_cli.viewer.colors import relevancy_colors

    rel = np.linspace(0, 1, 11, dtype=np.float32)
    c = relevancy_colors(rel)
    assert np.array_equal(np.round(c * 255).astype(np.uint8), heatmap_rgb(rel[None])[0])
    # turbo's ends: dark blue-violet at 0, dark red at 1 (Google's published table: 48,18,59 and 122,4,3)
    assert np.abs(c[0] * 255 - [48, 18, 59]).max() <= 3 and np.abs(c[-1] * 255 - [122, 4, 3]).max() <= 3


def test_selection_colours_keep_the_selected_and_fade_the_rest():
    from genls_cli.viewer.colors import selection_colors

    rgb = np.random.default_rng(0).random((6, 3)).astype(np.float32)
    chosen = np.array([1, 0, 1, 0, 0, 1], bool)
    c = selection_colors(rgb, chosen)
    assert np.array_equal(c[chosen], rgb[chosen])
    assert np.allclose(c[~chosen], 0.25 * rgb[~chosen] + 0.75 * 0.8, atol=1e-6)


# ------------------------------------------------------------------------------------ cameras


def test_frustum_pose_is_the_camera_to_world_transform(lang_world):
    import viser.transforms as vtf

    from genls_cli.viewer.frusta import pose_of, vertical_fov, viser_pose, world_up

    cams = lang_world.scene.cameras
    rng = np.random.default_rng(0)
    up = world_up([c.viewmat for c in cams])
    for cam in cams[::5]:
        wxyz, pos = viser_pose(cam.viewmat)
        T = vtf.SE3.from_rotation_and_translation(vtf.SO3(wxyz), pos)  # viser's own quaternion maths
        p_cam = rng.normal(size=(5, 3)) + [0, 0, 3]
        p_world = np.stack([T.apply(p) for p in p_cam])
        back = (cam.viewmat @ np.c_[p_world, np.ones(5)].T).T[:, :3]
        assert np.allclose(back, p_cam, atol=1e-9)  # OpenCV camera axes in viser's frame
        # the vertical field of view: a point on the top image edge is fov/2 above the axis
        fov = vertical_fov(cam.K, cam.height)
        top = np.linalg.solve(cam.K, [cam.K[0, 2], 0.0, 1.0])
        assert np.isclose(np.arctan2(-top[1], top[2]), fov / 2)
        # the initial view: its look-at point projects to the principal point, its up is image-up
        p = pose_of(cam, lang_world.field().cloud.means.mean(0))
        la = cam.viewmat @ np.r_[p.look_at, 1.0]
        assert la[2] > 0 and np.allclose(cam.K[:2, :2] @ (la[:2] / la[2]) + cam.K[:2, 2], cam.K[:2, 2])
        assert np.allclose(cam.viewmat[:3, :3] @ p.up, [0, -1, 0], atol=1e-9)
        assert np.dot(up, p.up) > 0.5  # the synthetic orbit keeps every camera upright


# ------------------------------------------------------------------------------------ session


@pytest.fixture(scope="module")
def session(lang_world, tmp_path_factory):
    """A viewer session with a query cache (text store, feature caches) of this module's own, for
    its tests and the genls query they run beside it."""
    from genls_cli.viewer.session import open_session

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("GENLS_QUERY_CACHE", str(tmp_path_factory.mktemp("query_cache")))
        yield open_session(lang_world.lang_ply, lang_world.ae_path, "genls-tiny", None, max_splats=4000, compete=True)


def _exact(field, queries, levels, threshold):
    from genls_cli.query.selection import gaussian_relevancy, select

    rel = gaussian_relevancy(field, queries, levels, exact=True)
    return rel, select(rel, queries.texts, threshold)


def test_query_handler_selects_as_exact_decoding(session):
    from genls_cli.viewer.session import parse_texts

    assert parse_texts(" white   teapot ,, toy blocks,") == ["white teapot", "toy blocks"]
    assert session.query(" , ", "auto", 0.5) is None and session.result is None
    for level in ("auto", "s"):
        r = session.query("white teapot, toy blocks", level, 0.5)
        assert r.texts == ["white teapot", "toy blocks"]
        assert r.levels == (session.field.levels if level == "auto" else ("s",))
        rel, sels = _exact(session.field, r.queries, r.levels, 0.5)
        for mine, ref in zip(r.selections, sels):
            assert mine.level == ref.level and np.array_equal(mine.index, ref.index)
        for lv in r.levels:
            np.testing.assert_allclose(r.rel[lv], rel[lv], atol=0.02, rtol=0)
    r = session.query("white teapot, toy blocks", "auto", 0.5)
    assert len(r.selections[0].index) > 100  # a real object, not an empty selection


def test_colours_of_each_mode_for_the_displayed_subsample(session):
    from genls_cli.query.outputs import heatmap_rgb

    r = session.query("white teapot, toy blocks", "auto", 0.5)
    sp = session.splats
    assert sp.num == 4000 < session.cloud.num
    assert np.array_equal(
        session.colors("rgb"), np.clip(SH_C0 * session.cloud.sh[sp.index, 0] + 0.5, 0, 1).astype(np.float32)
    )
    for qi, sel in enumerate(r.selections):
        heat = session.colors("relevancy", qi)
        ref = heatmap_rgb(r.rel[sel.level][:, qi][None, sp.index])[0]
        assert np.array_equal(np.round(heat * 255).astype(np.uint8), ref)
        shown = session.colors("selection", qi)
        chosen = np.isin(sp.index, sel.index)
        assert chosen.sum() > 10
        assert np.array_equal(shown[chosen], sp.rgbs[chosen]) and not np.allclose(shown[~chosen], sp.rgbs[~chosen])
    # PCA: eigenvectors of the decoded features' covariance (numpy, float64), signs so the largest
    # loading is positive, each component stretched between its 1st and 99th percentile
    lv = session.pca_level(0)
    assert lv == r.selections[0].level
    z = session.field.latents(lv)[sp.index].astype(np.float64)
    z = z / np.maximum(np.linalg.norm(z, axis=1, keepdims=True), 1e-9)
    with torch.no_grad():
        f = session.field.ae.decode(torch.from_numpy(z).float()).double().numpy()
    evals, evecs = np.linalg.eigh(np.cov(f.T))
    comps = evecs[:, ::-1][:, :3].T
    comps *= np.sign(comps[np.arange(3), np.abs(comps).argmax(1)])[:, None]
    proj = (f - f.mean(0)) @ comps.T
    lo, hi = np.percentile(proj, 1, axis=0), np.percentile(proj, 99, axis=0)
    ref = np.clip((proj - lo) / (hi - lo), 0, 1)
    got = session.colors("pca", 0)
    assert np.percentile(np.abs(got - ref), 99) < 0.02


@pytest.mark.numeric
def test_export_writes_what_genls_query_writes(session, lang_world, tmp_path):
    """The viewer encodes its texts through genls query's text-embedding store, so both decide
    with the same embeddings: the open_clip and numpy text towers, and one text encoded alone or
    in a batch, agree only to float32 rounding, which moves Gaussians near the threshold."""
    from genls_cli.formats.ply import read_ply
    from genls_cli.query.relevancy import CANONICAL_PHRASES

    session.query("white teapot, toy blocks", "auto", 0.4)
    assert session.clip.missing(["white teapot", "toy blocks", *CANONICAL_PHRASES]) == []  # stored for genls query
    out = session.export(tmp_path / "view")
    assert [Path(p).name for p in out["plys"]] == [
        "white_teapot_toy_blocks_white_teapot.ply",
        "white_teapot_toy_blocks_toy_blocks.ply",
    ]
    ref_ply = tmp_path / "ref" / "white_teapot_toy_blocks.ply"
    ref_ply.parent.mkdir()
    proc = run_genls(
        "query",
        lang_world.lang_ply,
        "white teapot",
        "toy blocks",
        "--ae",
        lang_world.ae_path,
        *TINY_CLIP,
        "--compete",
        "--threshold",
        "0.4",
        "-o",
        ref_ply,
        "--json",
    )
    assert proc.returncode == 0, proc.stderr
    ref = json.loads(proc.stdout)
    mine = json.loads(Path(out["json"]).read_text())
    # Given the embeddings, selections, counts, best levels and maxima equal on every path
    # (docs/design.md, "Exactness under rounding"); the mean of the selected scores is a mean of
    # reported scores, which the viewer and the CLI may take from different paths (exact, grouped,
    # the feature cache), each within its proven bound of the exact score (0.01 at most).
    for doc in (ref, mine):
        for g in doc["gaussians"]:
            g["output"] = Path(g["output"]).name
    for a, b in zip(mine["gaussians"], ref["gaussians"], strict=True):
        assert abs(a.pop("mean_score") - b.pop("mean_score")) <= 0.01
    assert mine == ref
    for g in ref["gaussians"]:
        a, b = read_ply(tmp_path / "view" / g["output"]), read_ply(ref_ply.parent / g["output"])
        assert a.num == g["count"] and np.array_equal(a.means, b.means) and a.meta == b.meta
        assert all(np.array_equal(a.lang[lv], b.lang[lv]) for lv in a.levels)


def test_gui_worker_queries_recolours_and_exports(session, tmp_path):
    """The Viewer wired as the browser drives it: set the text box, the worker answers."""
    from genls_cli.viewer.server import Viewer

    v = Viewer(session, port=0, out_dir=tmp_path / "exp")
    try:

        def settle():
            for _ in range(200):
                if v.idle():
                    time.sleep(0.2)  # the worker may still be on the last item
                    if v.idle():
                        return
                time.sleep(0.05)
            raise AssertionError("worker did not finish")

        settle()
        assert session.cache_ready()
        v.gui.texts.value = "toy blocks, white teapot"
        settle()
        assert v.last_error is None
        assert v.mode() == "relevancy" and v.current_index() == 0  # RGB switched to the heatmap
        expect = np.round(session.colors("relevancy", 0) * 255).astype(np.uint8)
        assert np.abs(v.splats.rgbs.astype(int) - expect).max() <= 1
        v.gui.current.value = v.gui.current.options[1]
        v.gui.mode.value = "Selection"
        settle()
        expect = np.round(session.colors("selection", 1) * 255).astype(np.uint8)
        assert np.abs(v.splats.rgbs.astype(int) - expect).max() <= 1
        v.request("export")
        settle()
        assert sorted(p.suffix for p in (tmp_path / "exp").iterdir()) == [".json", ".ply", ".ply"]
        with urllib.request.urlopen(v.url, timeout=10) as resp:  # the client is served
            assert resp.status == 200 and b"<html" in resp.read(2000).lower()
    finally:
        v.close()


# ------------------------------------------------------------------------------------ the command


def test_bad_inputs_are_one_line(lang_world, tmp_path):
    from genls_cli.models.autoencoder import LanguageAutoencoder, save_autoencoder

    W = lang_world
    assert_one_line_error(run_genls("view", tmp_path / "missing.ply", "--port", "0"), "missing.ply", "not found")
    other = tmp_path / "other_ae.safetensors"
    torch.manual_seed(1)
    save_autoencoder(other, LanguageAutoencoder(latent_dim=16, encoder_dims=(128, 64), decoder_dims=(64, 128)))
    assert_one_line_error(run_genls("view", W.lang_ply, "--ae", other, *TINY_CLIP, "--port", "0"), "sha256")
    assert_one_line_error(
        run_genls("view", W.rgb_ply, "--ae", W.ae_path, *TINY_CLIP, "--port", "0"), "no language latents"
    )
    assert_one_line_error(run_genls("view", W.rgb_ply, "--view", "frame_00001"), "--view", "--scene")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        assert_one_line_error(run_genls("view", W.rgb_ply, "--port", str(port)), f"--port {port}", "in use")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_serves_and_stops_cleanly_on_signals(lang_world, sig):
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "genls_cli",
            "view",
            str(lang_world.rgb_ply),
            "--port",
            "0",
            "--scene",
            str(lang_world.scene_dir),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        url = p.stdout.readline().strip()
        assert url.startswith("http://127.0.0.1:"), p.stderr.read() if p.poll() is not None else url
        with urllib.request.urlopen(url, timeout=10) as resp:
            assert resp.status == 200
        p.send_signal(sig)
        out, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    assert out == "" and "Traceback" not in err and "stopping" in err
