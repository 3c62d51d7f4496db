"""fit-rgb: the 3DGS recipe on the op layer, densification rules, checkpoints, bad input."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from conftest import ROOT, assert_one_line_error, run_genls

from genls_cli.fitting import densify as D
from genls_cli.fitting.adam import Adam
from genls_cli.fitting.init_points import init_from_points, knn_mean_sq_dist
from genls_cli.fitting.metrics import SSIM_C1, psnr, ssim, ssim_map
from genls_cli.fitting.rgb import RGBConfig, RGBTrainer, expon_lr, train
from genls_cli.formats.ply import read_ply
from genls_cli.scenes import load_scene
from genls_cli.splats import Gaussians, inverse_sigmoid


def test_short_fit_raises_test_psnr(tiny_scene):
    scene = load_scene(tiny_scene)
    trainer = RGBTrainer(
        scene, RGBConfig(iterations=300, densify_from=100, densify_until=250, densify_interval=50), eval=True
    )
    before = trainer.evaluate()["psnr"]
    train(trainer, 300)
    after = trainer.evaluate()
    assert after["views"] == 2
    assert after["psnr"] > before + 5.0, (before, after)
    assert after["psnr"] > 20.0
    assert trainer.gaussians.num != 1500  # densification changed the count


def test_densification_schedule_scales_with_the_run(tiny_scene):
    """Unset, the schedule is 3DGS's for long runs and scales down for short ones, so a 1000-iteration
    run from a sparse start grows (3DGS's 500..iterations/2 never densified it)."""
    from genls_cli.scenes.points import Start

    assert RGBConfig(iterations=30_000).densify_schedule() == (500, 15_000, 100)
    assert RGBConfig(iterations=2000).densify_schedule() == (100, 1600, 100)
    assert RGBConfig(iterations=1000).densify_schedule() == (100, 800, 100)
    assert RGBConfig(iterations=200).densify_schedule() == (100, 160, 100)  # too short: no densification
    assert [RGBConfig(iterations=n).reset_interval() for n in (30_000, 10_000, 2000, 1000)] == [3000, 1600, 320, 3000]
    assert RGBConfig(iterations=2000, opacity_reset_interval=700).reset_interval() == 700
    assert RGBConfig(iterations=1000, densify_from=7, densify_until=9, densify_interval=3).densify_schedule() == (
        7,
        9,
        3,
    )
    scene = load_scene(tiny_scene)
    sparse = Start(scene.points[::60].copy(), scene.colors[::60].copy(), "scene points")
    trainer = RGBTrainer(scene, RGBConfig(iterations=1000, sh_degree=0), start=sparse)
    n0 = trainer.gaussians.num
    grown = []
    train(trainer, 201, on_step=lambda it, info: grown.append(info.get("cloned", 0) + info.get("split", 0)))
    assert n0 == len(scene.points[::60]) and sum(grown) > 0 and trainer.gaussians.num > n0, (n0, grown)


def test_gaussians_inside_a_training_cameras_near_plane_are_pruned(tiny_scene):
    """Gaussians planted at the training cameras (a floater covering a camera, as a sparse start
    grows them) are culled at that camera's near plane, so its view never trains them: the fit
    prunes them, and only them."""
    from genls_cli.scenes.points import Start

    scene = load_scene(tiny_scene)
    centers = np.stack([c.center for c in scene.cameras]).astype(np.float32)
    pts = np.concatenate([scene.points, centers]).astype(np.float32)
    cols = np.concatenate([scene.colors, np.full((len(centers), 3), 0.9, np.float32)])
    trainer = RGBTrainer(scene, RGBConfig(iterations=20, sh_degree=0), start=Start(pts, cols, "scene points"))
    train(trainer, 20)
    viewmats = torch.stack([c.tensors()[0] for c in trainer.train_cams])
    inside = D.inside_near_plane(trainer.gaussians, viewmats)
    assert int(inside.sum()) >= len(centers) - 1, int(inside.sum())  # the planted ones survived training
    # by hand: depth <= the near plane and the camera inside 3 sigma
    g, cam = trainer.gaussians, trainer.train_cams[0]
    z = (g.means @ viewmats[0][2, :3] + viewmats[0][2, 3]) <= 0.01
    d = (g.means - torch.as_tensor(cam.center, dtype=torch.float32)).norm(dim=1) < 3 * g.scales().max(1).values
    assert bool((inside >= (z & d)).all())
    n = trainer.gaussians.num
    assert trainer.prune_inside_near_plane() == int(inside.sum())
    assert trainer.gaussians.num == n - int(inside.sum()) and not D.inside_near_plane(trainer.gaussians, viewmats).any()
    assert trainer.opt.state_tensors()["adam.m.means"].shape[0] == trainer.gaussians.num


def test_initialisation_follows_3dgs():
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3], [5, 5, 5]], np.float32)
    cols = np.array([[0.5, 0.5, 0.5], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0.2, 0.4, 0.6]], np.float32)
    g = init_from_points(pts, cols, sh_degree=3)
    # point 0's neighbours are at distances 1, 2, 3: mean squared distance 14/3
    assert g.log_scales[0, 0].item() == pytest.approx(math.log(math.sqrt(14 / 3)), rel=1e-6)
    assert (g.log_scales[:, 0] == g.log_scales[:, 2]).all()
    torch.testing.assert_close(g.opacities(), torch.full((5,), 0.1))
    torch.testing.assert_close(g.colors(torch.zeros(3), 0), torch.from_numpy(cols), atol=1e-6, rtol=0)
    assert g.sh_rest.shape == (5, 15, 3) and (g.sh_rest == 0).all()
    assert (g.quats == torch.tensor([1.0, 0, 0, 0])).all()
    d = knn_mean_sq_dist(torch.from_numpy(pts), k=1)
    assert d[4].item() == pytest.approx(float(np.sum((pts[4] - pts[3]) ** 2)))


def test_position_lr_decays_log_linearly():
    assert expon_lr(0, 1.6e-4, 1.6e-6, 30000) == pytest.approx(1.6e-4)
    assert expon_lr(15000, 1.6e-4, 1.6e-6, 30000) == pytest.approx(1.6e-5)  # geometric mean half-way
    assert expon_lr(40000, 1.6e-4, 1.6e-6, 30000) == pytest.approx(1.6e-6)


def crafted(n_small_hot=1, n_big_hot=1, n_cold=1, n_clear=1, extent=10.0):
    """Gaussians whose fate under the rules is known: small+hot clone, big+hot split,
    cold stay, nearly transparent are pruned."""
    rows = []
    for _ in range(n_small_hot):
        rows.append(("small_hot", 0.05, 0.5, 1e-3))
    for _ in range(n_big_hot):
        rows.append(("big_hot", 0.5, 0.5, 1e-3))
    for _ in range(n_cold):
        rows.append(("cold", 0.5, 0.5, 1e-5))
    for _ in range(n_clear):
        rows.append(("clear", 0.05, 0.001, 1e-5))
    n = len(rows)
    g = Gaussians(
        means=torch.arange(n, dtype=torch.float32)[:, None].repeat(1, 3),
        sh_dc=torch.rand(n, 1, 3),
        sh_rest=torch.zeros(n, 15, 3),
        opacity_logits=inverse_sigmoid(torch.tensor([r[2] for r in rows])),
        log_scales=torch.log(torch.tensor([r[1] for r in rows]))[:, None].repeat(1, 3),
        quats=torch.tensor([[1.0, 0, 0, 0]] * n),
    )
    stats = D.DensifyStats(torch.tensor([r[3] for r in rows]), torch.ones(n), torch.zeros(n))
    opt = Adam(g.params(), {k: 0.0 for k in g.params()})
    return g, opt, stats, [r[0] for r in rows], extent


def test_densify_clones_splits_and_prunes_by_the_rules():
    g, opt, stats, kinds, extent = crafted()
    original = {k: v.clone() for k, v in g.params().items()}
    # percent_dense * extent = 0.1: scale 0.05 is small, 0.5 is big
    counts = D.densify_and_prune(g, opt, stats, D.DensifyConfig(), extent, None, torch.Generator().manual_seed(0))
    assert counts == {"cloned": 1, "split": 1, "pruned": 1}
    # survivors: small_hot, cold, the clone of small_hot, the two halves of big_hot
    assert g.num == 5
    scales = g.scales()[:, 0]
    means = g.means
    # the clone is an exact copy of the small hot Gaussian
    assert torch.equal(means[2], original["means"][0]) and scales[2] == pytest.approx(0.05)
    # the split halves have scale 0.5 / 1.6 and lie near the big Gaussian's centre
    halves = scales[3:]
    torch.testing.assert_close(halves, torch.full((2,), 0.5 / 1.6))
    assert ((means[3:] - original["means"][1]).norm(dim=1) < 0.5 * 4).all()
    assert not torch.equal(means[3], means[4])
    # the big hot original and the clear one are gone
    assert not (g.means == original["means"][1]).all(1).any()
    assert not (g.means == original["means"][3]).all(1).any()
    assert opt.m["means"].shape[0] == 5 and stats.grad_accum.shape[0] == 5
    assert (stats.grad_accum == 0).all()


def test_prune_oversized_only_after_reset():
    g, opt, stats, kinds, extent = crafted(n_small_hot=0, n_big_hot=0, n_cold=2, n_clear=0)
    g.log_scales[1] = math.log(2.0)  # 2.0 > 0.1 * extent: too big in world space
    stats.max_radii[0] = 25.0  # too big on screen
    cfg = D.DensifyConfig()
    assert D.prune(g, opt, stats, cfg, extent, None) == 0
    assert D.prune(g, opt, stats, cfg, extent, 20.0) == 2


def test_opacity_reset_caps_at_one_percent():
    g, opt, stats, _, _ = crafted()
    opt.m["opacity_logits"] += 1.0
    D.reset_opacity(g, opt)
    assert g.opacities().max().item() <= 0.01 + 1e-7
    assert g.opacities().min().item() == pytest.approx(0.001, rel=1e-4)  # lower ones stay
    assert (opt.m["opacity_logits"] == 0).all()


def test_densify_stats_use_ndc_scaled_gradient_norms():
    stats = D.DensifyStats.zeros(3, "cpu")
    grad = torch.tensor([[1.0, 0.0], [0.0, 2.0], [3.0, 4.0]])
    radii = torch.tensor([[2, 2], [3, 3], [0, 0]], dtype=torch.int32)
    stats.add(grad, radii, width=100, height=50)
    torch.testing.assert_close(stats.grad_accum, torch.tensor([50.0, 50.0, 0.0]))
    torch.testing.assert_close(stats.denom, torch.tensor([1.0, 1.0, 0.0]))
    torch.testing.assert_close(stats.max_radii, torch.tensor([2.0, 3.0, 0.0]))


def test_resume_continues_to_the_same_state(tiny_scene, tmp_path):
    scene = load_scene(tiny_scene)
    cfg = RGBConfig(
        iterations=40,
        densify_from=5,
        densify_until=40,
        densify_interval=10,
        opacity_reset_interval=25,
        sh_interval=15,
        random_background=True,
        seed=3,
    )
    straight = RGBTrainer(scene, cfg, eval=True)
    train(straight, 40)
    first = RGBTrainer(scene, cfg, eval=True)
    train(first, 23)
    first.save_checkpoint(tmp_path / "c.safetensors")
    resumed = RGBTrainer(scene, cfg, eval=True)
    resumed.load_checkpoint(tmp_path / "c.safetensors")
    assert resumed.iteration == 23
    train(resumed, 40)
    for k, v in straight.gaussians.params().items():
        assert torch.equal(v, resumed.gaussians.params()[k]), k
    assert straight.active_sh == resumed.active_sh == 2


def test_ssim_hand_checked():
    a = torch.full((31, 31, 3), 0.5)
    b = torch.full((31, 31, 3), 0.25)
    # constant images, far from the zero-padded border: (2 mu_x mu_y + C1) / (mu_x^2 + mu_y^2 + C1)
    expected = (2 * 0.5 * 0.25 + SSIM_C1) / (0.25 + 0.0625 + SSIM_C1)
    assert ssim_map(a, b)[15, 15, 0].item() == pytest.approx(expected, rel=1e-5)
    x = torch.rand(40, 50, 3, generator=torch.Generator().manual_seed(0))
    assert ssim(x, x).item() == pytest.approx(1.0, abs=1e-6)
    noisy = (x + 0.3 * torch.randn(x.shape, generator=torch.Generator().manual_seed(1))).clamp(0, 1)
    assert ssim(x, noisy).item() < 0.9
    assert psnr(x, x) == float("inf")
    assert psnr(torch.zeros(4), torch.full((4,), 0.1)) == pytest.approx(20.0)


def test_cli_fit_writes_a_3dgs_ply_and_json(tiny_scene, tmp_path):
    out = tmp_path / "scene.ply"
    proc = run_genls(
        "fit-rgb",
        tiny_scene,
        "-o",
        out,
        "--iterations",
        "60",
        "--eval",
        "--sh-degree",
        "1",
        "--save-renders",
        tmp_path / "renders",
        "--json",
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["iterations"] == 60 and doc["test"]["views"] == 2 and doc["test"]["psnr"] > 10
    cloud = read_ply(out)
    assert cloud.num == doc["gaussians"] and cloud.sh_degree == 1 and cloud.lang == {}
    assert sorted(p.name for p in (tmp_path / "renders").iterdir()) == ["frame_00001.png", "frame_00009.png"]


def test_ctrl_c_saves_a_checkpoint_and_a_ply_then_resumes(tiny_scene, tmp_path):
    out = tmp_path / "scene.ply"
    env_code = (
        "import sys; sys.argv = ['genls', 'fit-rgb', sys.argv[1], '-o', sys.argv[2], '--iterations', '100000'];"
        "from genls_cli.app import main; main()"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", env_code, str(tiny_scene), str(out)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    seen = ""
    while "fit-rgb:" not in seen and proc.poll() is None:  # training starts after this line
        seen += proc.stderr.readline()
    time.sleep(1)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    err = seen + err
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "--resume" in err
    ckpt = tmp_path / "scene.ply.ckpt.safetensors"
    assert read_ply(out).num > 0 and ckpt.is_file()
    done = RGBTrainer(load_scene(tiny_scene), RGBConfig())
    done.load_checkpoint(ckpt)
    assert done.iteration > 0
    proc = run_genls("fit-rgb", tiny_scene, "-o", out, "--iterations", str(done.iteration + 5), "--resume", "--json")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["resumed_from"] == done.iteration and doc["iterations"] == done.iteration + 5


def test_resume_does_not_compute_the_start_it_replaces(tmp_path):
    """A Blender scene has no points: a resumed run must not triangulate (the checkpoint replaces it)."""
    from genls_cli.synth import generate

    generate(tmp_path / "bl", preset="tiny", seed=1, format="blender")
    out = tmp_path / "s.ply"
    first = run_genls(
        "fit-rgb", tmp_path / "bl", "-o", out, "--iterations", "4", "--save-every", "4", "--start", "random"
    )
    assert first.returncode == 0, first.stderr
    proc = run_genls("fit-rgb", tmp_path / "bl", "-o", out, "--iterations", "6", "--resume", "--json")
    assert proc.returncode == 0, proc.stderr
    assert "start: the checkpoint's Gaussians" in proc.stderr and "triangulat" not in proc.stderr, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["resumed_from"] == 4 and doc["iterations"] == 6 and doc["gaussians"] == read_ply(out).num > 1


def test_bad_input_fails_before_work(tiny_scene, tmp_path):
    empty = tmp_path / "empty"
    (empty / "images").mkdir(parents=True)
    (empty / "sparse" / "0").mkdir(parents=True)
    (empty / "sparse" / "0" / "cameras.txt").write_text("1 PINHOLE 4 4 4 4 2 2\n")
    (empty / "sparse" / "0" / "images.txt").write_text("")
    (empty / "sparse" / "0" / "points3D.txt").write_text("")
    assert_one_line_error(run_genls("fit-rgb", empty, "-o", tmp_path / "o.ply"), "no images")

    lone = tmp_path / "lone"
    (lone / "images").mkdir(parents=True)
    (lone / "sparse" / "0").mkdir(parents=True)
    import cv2

    cv2.imwrite(str(lone / "images" / "a.png"), np.zeros((4, 4, 3), np.uint8))
    (lone / "sparse" / "0" / "cameras.txt").write_text("1 PINHOLE 4 4 4 4 2 2\n")
    (lone / "sparse" / "0" / "images.txt").write_text("1 1 0 0 0 0 0 0 1 a.png\n\n")
    (lone / "sparse" / "0" / "points3D.txt").write_text("")
    assert_one_line_error(run_genls("fit-rgb", lone, "-o", tmp_path / "o.ply"), "no 3D points and no bounds")
    assert_one_line_error(run_genls("fit-rgb", lone, "-o", tmp_path / "o.ply", "-r", "8"), "0x0")

    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    assert_one_line_error(run_genls("fit-rgb", tiny_scene, "-o", blocker / "out.ply"), "out.ply")
    assert_one_line_error(run_genls("fit-rgb", tmp_path / "missing", "-o", tmp_path / "o.ply"), "not found")
    assert_one_line_error(run_genls("fit-rgb", tiny_scene, "--background", "2,0,0"), "--background")
    assert not (tmp_path / "o.ply").exists()


def test_random_background_composites_the_photo_on_the_same_colour(tmp_path, tiny_scene):
    """--random-background renders on a random colour: a photo with alpha must show that colour
    where it is transparent (it was compared on the fixed background: 21.6 dB held-out against
    36.3 without the flag on a Blender capture), and a photo without alpha stays as it is."""
    from dataclasses import replace

    from genls_cli.fitting.rgb import ImageCache
    from genls_cli.synth import generate

    generate(tmp_path / "bl", preset="tiny", seed=1, format="blender")
    rgba = load_scene(tmp_path / "bl").cameras[:2]
    opaque = load_scene(tiny_scene).cameras[:1]
    cache = ImageCache(rgba + opaque, "cpu", clear=True)
    colour = (0.2, 0.7, 0.4)
    bg = torch.tensor(colour)
    for cam in rgba:
        want = replace(cam, background=colour).load_image()  # loaded on that colour: the reference
        got = cache.get(cam, bg).numpy()
        assert np.abs(got - want).max() <= 1.01 / 255  # two uint8 roundings
        assert (np.abs(got - cache.get(cam).numpy()) > 0.1).mean() > 0.05  # the background did change
    assert torch.equal(cache.get(opaque[0], bg), cache.get(opaque[0]))
    assert not ImageCache(rgba, "cpu").clear  # without the flag nothing more is kept
