"""fit-lang and query: the lift identity, the relevancy rule, acceptance on a synthetic scene with
known answers (tests/lang_world.py), the CLI and its bad-input errors."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
import torch
from conftest import assert_one_line_error, run_genls

from genls_cli.fitting.lang import LangConfig
from genls_cli.fitting.lang_gradient import GradientFitter, masked_losses
from genls_cli.fitting.lang_targets import FrozenGeometry, ViewTargets
from genls_cli.fitting.lift import lift_sums
from genls_cli.formats.ply import read_ply
from genls_cli.query import encode_queries, queries_from_embeddings, relevancy_maps
from genls_cli.query.cache import build_cache, scores
from genls_cli.query.map_filters import mean_filter, tie_tolerance
from genls_cli.query.outputs import LOCALIZATION_FILTER, localization_point
from genls_cli.query.relevancy import CANONICAL_PHRASES
from genls_cli.query.selection import gaussian_relevancy
from genls_cli.scenes import make_camera
from genls_cli.splats import Gaussians

ENV = {"OMP_NUM_THREADS": "1"}  # two shared cores: one thread per process is faster and steadier
CLIP = ["--clip-model", "genls-tiny", "--clip-pretrained", "none"]


def random_gaussians(n: int, seed: int = 0) -> Gaussians:
    g = torch.Generator().manual_seed(seed)
    means = torch.rand(n, 3, generator=g) * torch.tensor([1.6, 1.2, 0.6]) - torch.tensor([0.8, 0.6, 0.3])
    return Gaussians(
        means=means,
        sh_dc=torch.zeros(n, 1, 3),
        sh_rest=torch.zeros(n, 0, 3),
        opacity_logits=torch.randn(n, generator=g),
        log_scales=torch.log(0.05 + 0.1 * torch.rand(n, 3, generator=g)),
        quats=torch.randn(n, 4, generator=g),
    )


def camera_at(z: float, x: float, width: int, height: int):
    viewmat = np.eye(4)
    viewmat[:3, 3] = [-x, 0.0, z]  # looking down +z at the origin from (x, 0, -z)
    K = np.array([[40.0, 0, width / 2], [0, 40.0, height / 2], [0, 0, 1]])
    return make_camera(f"v{z}_{x}.png", f"v{z}_{x}.png", viewmat, K, (width, height), None, None)


# ---------------------------------------------------------------------------- lift


def test_lift_sums_equal_a_direct_computation_of_the_weights():
    """Σ_p w_ip·target_p, Σ_p w_ip·mask_p and Σ_p w_ip from one backward, against the weights
    w_ip read off a forward render of one-hot features (the torch reference backend)."""
    n, k, L, W, H = 30, 4, 2, 20, 14
    g = random_gaussians(n)
    gen = torch.Generator().manual_seed(1)
    views = []
    for cam in (camera_at(2.0, 0.0, W, H), camera_at(2.5, 0.3, W, H)):
        latents = torch.nn.functional.normalize(torch.randn(3, k, generator=gen), dim=1)
        seg = torch.randint(-1, 3, (L, H, W), generator=gen, dtype=torch.int32)
        views.append(ViewTargets(cam, latents, seg))
    for backend in ("torch", "cpu"):
        sums = lift_sums(FrozenGeometry(g, backend), views)
        ref_weighted = torch.zeros(n, L, k, dtype=torch.float64)
        ref_covered = torch.zeros(n, L, dtype=torch.float64)
        ref_total = torch.zeros(n, dtype=torch.float64)
        geom = FrozenGeometry(g, "torch")
        for v in views:
            with torch.no_grad():
                w = geom.render(torch.eye(n), v.camera).image.double()  # (H, W, n): w_ip
            targets, mask = v.dense()
            ref_weighted += torch.einsum("hwn,hwlk->nlk", w, targets.double().reshape(H, W, L, k))
            ref_covered += torch.einsum("hwn,hwl->nl", w, mask.double())
            ref_total += w.sum((0, 1))
        assert ref_total.min() < 1e-9 < ref_total.max()  # some Gaussians unseen, some seen
        torch.testing.assert_close(sums.weighted.double(), ref_weighted, atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(sums.covered.double(), ref_covered, atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(sums.total.double(), ref_total, atol=1e-5, rtol=1e-4)
        z = sums.latents(0.5)
        support = (ref_covered > 0) & (ref_covered >= 0.5 * ref_total[:, None])
        assert torch.equal(z.norm(dim=-1) > 0, support)
        expect = ref_weighted / ref_weighted.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        torch.testing.assert_close(z[support].double(), expect[support], atol=1e-4, rtol=1e-4)


def test_gradient_and_lift_agree_on_separated_gaussians():
    """Opaque Gaussians far apart, each inside one mask: lift gives each exactly its mask's latent
    (the closed form); gradient descent on the paper's loss gets at least as low a loss and the
    same directions (L1 with α < 1 pulls them slightly off the target)."""
    W, H, k = 40, 20, 4
    centres = torch.tensor([[-0.6, 0.0, 0.0], [0.0, 0.0, 0.0], [0.6, 0.0, 0.0]])
    n = len(centres)
    g = Gaussians(
        means=centres,
        sh_dc=torch.zeros(n, 1, 3),
        sh_rest=torch.zeros(n, 0, 3),
        opacity_logits=torch.full((n,), 4.0),
        log_scales=torch.full((n, 3), math.log(0.06)),
        quats=torch.tensor([[1.0, 0, 0, 0]] * n),
    )
    cam = camera_at(2.0, 0.0, W, H)
    latents = torch.nn.functional.normalize(torch.tensor([[1.0, 0.2, 0, 0], [0, 1.0, 0.5, 0], [0.1, 0, 0, 1.0]]), dim=1)
    seg = torch.full((1, H, W), -1, dtype=torch.int32)
    seg[0, :, :14], seg[0, :, 14:27], seg[0, :, 27:] = 0, 1, 2  # one mask per Gaussian's third
    view = ViewTargets(cam, latents, seg)
    geom = FrozenGeometry(g, "cpu")
    lifted = lift_sums(geom, [view]).latents(0.5)[:, 0]
    torch.testing.assert_close(lifted, latents, atol=1e-5, rtol=0)
    cfg = LangConfig(method="gradient", levels=("s",))

    def loss(z):
        targets, mask = view.dense()
        l1, omc, _ = masked_losses(geom.render(z, cam).image, targets, mask, k)
        return float((l1 + cfg.cos_weight * omc).sum())

    fitter = GradientFitter(geom, [view], cfg)
    first = fitter.step()["loss"]
    for _ in range(300):
        fitter.step()
    fitted = fitter.latents()[:, 0]
    assert loss(fitted) < first and loss(fitted) <= loss(lifted) + 1e-4
    assert float((fitted * latents).sum(1).min()) > 0.99


def test_masked_losses_use_covered_pixels_only():
    r = torch.zeros(2, 2, 2 * 2)
    t = torch.zeros(2, 2, 2 * 2)
    t[0, 0, :2] = torch.tensor([1.0, 0.0])  # level 0, a covered pixel
    t[1, 1, 2:] = torch.tensor([0.0, 5.0])  # level 1, an uncovered pixel: ignored
    r[..., :] = torch.tensor([0.0, 1.0, 1.0, 0.0])
    mask = torch.zeros(2, 2, 2)
    mask[0, 0, 0] = 1.0
    l1, omc, count = masked_losses(r, t, mask, 2)
    torch.testing.assert_close(l1, torch.tensor([1.0, 0.0]))  # mean |(0,1) - (1,0)| = 1
    torch.testing.assert_close(omc, torch.tensor([1.0, 0.0]))  # orthogonal: 1 - cos = 1
    torch.testing.assert_close(count, torch.tensor([1.0, 0.0]))


# ---------------------------------------------------------------------------- the relevancy rule


def test_relevancy_is_lerfs_min_over_pairwise_softmax():
    rng = np.random.default_rng(0)
    unit = lambda a: a / np.linalg.norm(a, axis=-1, keepdims=True)  # noqa: E731
    feats, pos, neg = unit(rng.normal(size=(50, 8))), unit(rng.normal(size=(3, 8))), unit(rng.normal(size=(4, 8)))
    for compete in (False, True):
        q = queries_from_embeddings(["a", "b", "c"], pos, neg, compete=compete)
        got = q.scores(feats.astype(np.float32))
        for qi in range(3):
            others = [neg[j] for j in range(4)] + ([pos[j] for j in range(3) if j != qi] if compete else [])
            pairs = [
                np.exp(10 * feats @ pos[qi]) / (np.exp(10 * feats @ pos[qi]) + np.exp(10 * feats @ o)) for o in others
            ]
            np.testing.assert_allclose(got[:, qi], np.min(pairs, axis=0), rtol=1e-5, atol=1e-6)
    # a text given twice does not compete with itself
    twice = queries_from_embeddings(["a", "b", "c", "a"], np.vstack([pos, pos[:1]]), neg, compete=True)
    once = queries_from_embeddings(["a", "b", "c"], pos, neg, compete=True)
    f = feats.astype(np.float32)
    np.testing.assert_allclose(twice.scores(f), once.scores(f)[:, [0, 1, 2, 0]], rtol=0, atol=1e-7)


def test_localization_is_the_argmax_of_the_30x30_mean():
    rel = np.zeros((60, 80), np.float32)
    rel[20:26, 50:58] = 0.9  # a 6x8 bright box
    rel[22, 53] = 1.0  # its brightest pixel
    rel[5, 5] = 1.0  # a lone hot pixel: the highest raw value too, but a low mean
    other = np.full((60, 80), 0.02, np.float32)
    loc = localization_point({"s": other, "m": rel})
    # reference: at (y, x) the mean over rows y-15..y+14, cols x-15..x+14 (the anchor of an even
    # kernel), the image mirrored at its borders without repeating the edge
    padded = np.pad(rel.astype(np.float64), ((15, 14), (15, 14)), mode="reflect")
    csum = np.pad(padded, ((1, 0), (1, 0))).cumsum(0).cumsum(1)
    box = (csum[30:, 30:] - csum[:-30, 30:] - csum[30:, :-30] + csum[:-30, :-30]) / 900.0
    assert box.shape == rel.shape and loc["level"] == "m"
    assert loc["smoothed_max"] == pytest.approx(box.max(), rel=1e-5)
    tied = np.argwhere(np.isclose(box, box.max(), rtol=1e-6))  # every window holding the whole box
    assert loc["ties"] == len(tied) == 25 * 23
    assert loc["ties_bbox"] == [tied[:, 1].min(), tied[:, 0].min(), tied[:, 1].max(), tied[:, 0].max()]
    assert loc["point"] == [53.5, 22.5]  # among the tied pixels, the brightest raw one


# ---------------------------------------------------------------------------- acceptance


def _report(scores) -> str:
    return "\n".join(
        f"  {s.name:16s} {s.level}  IoU {s.iou:.3f}  ({s.pixels} px, mean width {s.width:.1f} px)" for s in scores
    )


THIN = 2.0  # px of effective width 2·area/perimeter; see test_queries_select_each_entity_on_heldout_views


def test_queries_select_each_entity_on_heldout_views(lang_world):
    """Every entity's name selects its pixels on the held-out views with IoU >= 0.8 at every level
    where it exists (all the scene's names are queried together, with --compete's rule; IoU
    pooled over the test views).

    The bar applies to every object and group and to every part whose masks are at least THIN
    (2 px) wide in effect (2·area/perimeter: a w-px strip gives w). Thinner parts, every pixel of
    which is a boundary pixel (here the teapot's spout and handle, 1.7-1.9 px), are held to 0.5:
    the images are anti-aliased while the ground truth is pixel-centre membership, so a shift δ
    of the boundary that the images cannot pin down costs (w - δ)/(w + δ); the ground-truth
    oracle on the same Gaussians does no better (benchmarks/bench_lang_fit.py)."""
    w = lang_world
    scores = entity_scores(w, w.field())
    print("\n" + _report(scores))
    expected = set()
    for cam in w.test_cams:
        ids = w.gt_ids(cam.stem)
        for li, lv in enumerate("sml"):
            expected |= {(w.levels[lv][e], lv) for e in np.unique(ids[li]) if e >= 0}
    assert {(s.name, s.level) for s in scores} == expected
    objects = set(w.levels["m"]) | set(w.levels["l"])
    held = [s for s in scores if s.name in objects or s.width >= THIN]
    for s in scores:
        bar = 0.8 if s in held else 0.5
        assert s.iou >= bar, f"{s.name}/{s.level}: IoU {s.iou:.3f} < {bar}\n{_report(scores)}"
    assert len(held) >= len(scores) - 2


def entity_scores(w, field, compete=True):
    from lang_world import entity_ious

    return entity_ious(w, field, encode_queries(w.clip, w.names, compete=compete))


def test_canonical_phrases_alone_suffice_where_the_embedding_separates_names(lang_world):
    """With LERF's rule unchanged (no competing queries), the names that the text encoder itself
    keeps apart — perfect features of every other name at the level score below 0.5 for them —
    are selected with IoU >= 0.8; the others are not, with perfect features either."""
    w = lang_world
    scores = entity_scores(w, w.field(), compete=False)
    canon = w.embed(CANONICAL_PHRASES)
    separable = set()
    for lv in "sml":
        emb = w.embed(w.levels[lv])
        ideal = queries_from_embeddings(w.levels[lv], emb, canon).scores(emb)  # rows: pixel's true name
        for i, name in enumerate(w.levels[lv]):
            others = np.concatenate([ideal[:i, i], ideal[i + 1 :, i]])
            if others.size == 0 or float(others.max()) < 0.5:
                separable.add((name, lv))
    print("\n" + _report(scores), "\n  separable:", sorted(separable))
    assert separable  # the groups of this scene are far apart in the tiny encoder
    for s in scores:
        if (s.name, s.level) in separable:
            assert s.iou >= 0.8, (s.name, s.level, s.iou)


def test_3d_selection_finds_each_entitys_gaussians(lang_world):
    """3D mode: the Gaussians selected for a name are that entity's, and they are most of its
    Gaussians (ground truth: LangWorld.gaussian_labels, from the ray caster's id and depth maps).
    Gaussians never on a visible surface (inside objects, floaters) have no ground truth."""
    w = lang_world
    field = w.field()
    q = encode_queries(w.clip, w.names, compete=True)
    rel = gaussian_relevancy(field, q, exact=True)
    labels = w.gaussian_labels(field.cloud.means)
    for li, lv in enumerate("sml"):
        has = field.has_language(lv)
        for e, name in enumerate(w.levels[lv]):
            known = labels[:, li] >= -1
            sel = (rel[lv][:, w.names.index(name)] > 0.5) & known
            mine = (labels[:, li] == e) & has
            if mine.sum() < 10:
                continue
            precision = (labels[sel, li] == e).mean()
            recall = sel[mine].mean()
            share_known = sel.sum() / (rel[lv][:, w.names.index(name)] > 0.5).sum()
            print(
                f"  {name:16s} {lv}: {sel.sum():5d} selected with ground truth ({share_known:.0%}), "
                f"precision {precision:.3f}, recall {recall:.3f}"
            )
            assert share_known > 0.6 and precision >= 0.9 and recall >= 0.8, (name, lv, precision, recall)


def test_cached_features_give_exact_selections_and_bounded_scores(lang_world):
    """The low-rank feature cache: every cached score within its proven bound of exact decoding,
    and with a threshold the selection is exactly exact decoding's."""
    w = lang_world
    field = w.field()
    q = encode_queries(w.clip, w.names, compete=True)
    exact = gaussian_relevancy(field, q, exact=True)
    exact_t = gaussian_relevancy(field, q, exact=True, threshold=0.5)
    cache = build_cache(field, field.levels, rank=6)  # a low rank, so that the bound matters here
    assert cache.stats["max_residual"] > 0.01
    redone = total = 0
    for lv in field.levels:
        idx, m, bound = cache.margins(q, lv)
        p = np.clip(exact[lv][idx].astype(np.float64), 1e-12, 1 - 1e-12)
        exact_margin = np.log(p / (1 - p)) / q.temperature
        ok = np.abs(exact_margin - m) <= bound[:, None] + 1e-5
        assert ok[exact[lv][idx] < 0.999].all()  # (logit of a saturated float is not recoverable)
        approx, info = scores(cache, field, q, lv)
        assert float(np.abs(approx - exact[lv]).max()) <= 10 / 4 * float(bound.max()) + 1e-4
        checked, info = scores(cache, field, q, lv, threshold=0.5)
        assert np.array_equal(checked > 0.5, exact_t[lv] > 0.5)
        redone, total = redone + info["decoded_exactly"], total + info["latents"]
    assert 0 < redone < total  # some latents had to be decoded again, not all
    via_api = gaussian_relevancy(field, q, cache=cache, threshold=0.5)
    assert all(np.array_equal(via_api[lv] > 0.5, exact_t[lv] > 0.5) for lv in field.levels)


# ---------------------------------------------------------------------------- fit-lang CLI


def test_fit_lang_cli_writes_latents_header_and_report(lang_world, tmp_path):
    from genls_cli.models.autoencoder import autoencoder_sha256

    w = lang_world
    out = tmp_path / "lang.ply"
    proc = run_genls(
        "fit-lang", w.scene_dir, w.rgb_ply, "--ae", w.ae_path, "-o", out, "--prune-unseen", "--json", env=ENV
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    cloud, ref = read_ply(out), read_ply(w.lang_ply)
    rgb = read_ply(w.rgb_ply)
    assert doc["method"] == "lift" and doc["levels"] == ["s", "m", "l"] and doc["latent_dim"] == 16
    assert doc["gaussians"] == cloud.num == rgb.num - doc["unseen"] and doc["pruned"] == doc["unseen"]
    assert cloud.meta["ae_sha256"] == autoencoder_sha256(w.ae_path) == doc["ae_sha256"]
    assert cloud.meta["lang_method"] == "lift" and cloud.meta["levels"] == "s,m,l" and cloud.lang_dim == 16
    seen = ref.lang["s"].any(1) | ref.lang["m"].any(1) | ref.lang["l"].any(1)
    # pruning removed exactly the Gaussians no training view renders; geometry untouched
    assert doc["unseen"] == w.fit_report["unseen"] and (~seen).sum() >= doc["unseen"]
    keep = np.ones(rgb.num, bool)
    # the pruned file's Gaussians are the unpruned file's in order, minus the unseen ones
    kept_means = {tuple(m) for m in cloud.means}
    keep = np.array([tuple(m) in kept_means for m in rgb.means])
    np.testing.assert_array_equal(cloud.means, rgb.means[keep])
    for lv in "sml":
        np.testing.assert_allclose(cloud.lang[lv], ref.lang[lv][keep], atol=1e-6)
        norms = np.linalg.norm(cloud.lang[lv], axis=1)
        assert np.all((norms < 1e-6) | (np.abs(norms - 1) < 1e-4))  # unit latents or "no language" zeros
        err = doc["fit_error"]["levels"][lv]
        assert doc["fit_error"]["views"] == "heldout" and err["pixels"] > 0 and err["cosine"] > 0.97
    assert "lift" in proc.stderr  # the progress bar went to stderr


def test_gradient_fitting_reaches_lifts_iou(lang_world, tmp_path):
    """The paper's gradient fit (through the CLI, all levels in one pass) selects the entities as
    well as lift: mean IoU within 0.02 on the held-out views. 120 iterations (5 epochs of the 21
    training views) are enough on this scene; benchmarks/bench_lang_fit.py measures the curve."""
    from genls_cli.query import load_field

    w = lang_world
    out = tmp_path / "grad.ply"
    proc = run_genls(
        "fit-lang",
        w.scene_dir,
        w.rgb_ply,
        "--ae",
        w.ae_path,
        "-o",
        out,
        "--method",
        "gradient",
        "--iterations",
        "120",
        "--json",
        env=ENV,
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["method"] == "gradient" and doc["iterations"] == 120 and read_ply(out).meta["lang_method"] == "gradient"
    lift = {(s.name, s.level): s.iou for s in entity_scores(w, w.field())}
    grad = {(s.name, s.level): s.iou for s in entity_scores(w, load_field(out, w.ae_path))}
    print("\n" + "\n".join(f"  {k[0]:16s} {k[1]}  lift {lift[k]:.3f}  gradient {grad[k]:.3f}" for k in lift))
    assert grad.keys() == lift.keys()
    assert abs(np.mean(list(grad.values())) - np.mean(list(lift.values()))) <= 0.02
    assert doc["gradient_seconds"] > 0 and doc["lift_seconds"] > 0


def test_fit_lang_names_missing_feature_files(lang_world, tmp_path):
    w = lang_world
    scene = tmp_path / "scene"
    shutil.copytree(w.scene_dir, scene)
    for stem in ("frame_00002", "frame_00003", "frame_00009"):  # two training views, one test view
        (scene / "language_features" / f"{stem}.npz").unlink()
    proc = run_genls("fit-lang", scene, w.rgb_ply, "--ae", w.ae_path, "-o", tmp_path / "x.ply", env=ENV)
    assert_one_line_error(proc, "2 of 21 training views", "frame_00002", "genls preprocess")
    assert not (tmp_path / "x.ply").exists()
    proc = run_genls("fit-lang", scene, w.rgb_ply, "--ae", w.ae_path, "-o", tmp_path / "x.ply", "--levels", "m,q")
    assert_one_line_error(proc, "--levels", "q")
    proc = run_genls("fit-lang", scene, w.rgb_ply, "--ae", w.ae_path, "-o", tmp_path / "x.ply", "--method", "magic")
    assert_one_line_error(proc, "--method magic")


# ---------------------------------------------------------------------------- query CLI


def test_query_cli_3d_writes_the_selection_and_a_summary(lang_world, tmp_path):
    w = lang_world
    texts = ["white teapot"] + [n for n in w.names if n != "white teapot"]
    out = tmp_path / "sel.ply"
    env = {**ENV, "GENLS_QUERY_CACHE": str(tmp_path / "cache")}
    proc = run_genls(
        "query",
        w.lang_ply,
        texts[0],
        "--ae",
        w.ae_path,
        *CLIP,
        "--compete",
        "--stdin",
        "-o",
        out,
        input="\n" + "\n".join(texts[1:]) + "\n",
        env=env,
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["queries"] == texts and doc["compete"] and doc["negatives"] == list(CANONICAL_PHRASES)
    field = w.field()
    rel = gaussian_relevancy(field, encode_queries(w.clip, texts, compete=True), exact=True)
    for qi, s in enumerate(doc["gaussians"]):
        best = max("sml", key=lambda lv: float(rel[lv][:, qi].max()))
        sel = np.flatnonzero(rel[s["best_level"]][:, qi] > 0.5)
        assert s["query"] == texts[qi] and s["best_level"] in "sml"
        assert float(rel[s["best_level"]][:, qi].max()) == pytest.approx(float(rel[best][:, qi].max()), abs=0.02)
        assert s["count"] == len(sel)  # the cached features select exactly what exact decoding does
        if s["count"]:
            pts = field.cloud.means[sel]
            np.testing.assert_allclose(s["centroid"], pts.mean(0), atol=0.01)
            sub = read_ply(s["output"])
            assert sub.num == s["count"] and sub.lang_dim == 16 and sub.meta["query"] == s["query"]
            assert np.all(sub.means >= np.array(s["bbox"]["min"]) - 1e-5)
            assert np.all(sub.means <= np.array(s["bbox"]["max"]) + 1e-5)
    teapot = doc["gaussians"][0]
    assert teapot["count"] > 100 and teapot["best_level"] in ("m", "l") and teapot["mean_score"] > 0.5
    # the second run reuses the feature cache and gives the same answer; a repeated query does not
    # compete with itself
    again = run_genls("query", w.lang_ply, *texts, texts[0], "--ae", w.ae_path, *CLIP, "--compete", env=env)
    assert again.returncode == 0, again.stderr
    counts = [s["count"] for s in json.loads(again.stdout)["gaussians"]]
    assert counts[0] == counts[-1] == teapot["count"] and counts[:-1] == [s["count"] for s in doc["gaussians"]]
    assert "cached feature cache" in again.stderr and list((tmp_path / "cache").glob("*.npz"))


def test_a_2d_query_reads_the_autoencoder_once_and_cleans_its_texts_once(lang_world, tmp_path, monkeypatch):
    """A 2D query decodes with the torch module only: the autoencoder file is read, and its weights
    digest computed, once (the numpy decoder used to read and hash it first). Its texts reach the
    text encoder cleaned, and the cleaning runs once per text."""
    from pathlib import Path

    from genls_cli import lang_options
    from genls_cli.models import ae_file
    from genls_cli.query import relevancy
    from genls_cli.query.request import QueryRequest, run_query

    w = lang_world
    reads, digests, cleaned = [], [], []
    load, digest, clean = ae_file.load_tensors, ae_file.weights_sha256, lang_options.clean_text
    monkeypatch.setattr(ae_file, "load_tensors", lambda p, **kw: reads.append(Path(p)) or load(p, **kw))
    monkeypatch.setattr(ae_file, "weights_sha256", lambda state: digests.append(1) or digest(state))
    monkeypatch.setattr(lang_options, "clean_text", lambda t: cleaned.append(t) or clean(t))
    monkeypatch.setattr(relevancy, "clean_text", lang_options.clean_text)
    monkeypatch.setenv("GENLS_QUERY_CACHE", str(tmp_path / "cache"))
    texts = [f"  {w.names[0]}\t", w.names[1]]
    req = QueryRequest(
        Path(w.lang_ply),
        Path(w.ae_path),
        texts,
        negatives=(" chair  ",),
        scene=Path(w.scene_dir),
        views=w.test_cams[1].stem,
        out_dir=tmp_path / "q",
        clip_model="genls-tiny",
        clip_pretrained="none",
    )
    doc = run_query(req)
    assert reads == [Path(w.ae_path)] and len(digests) == 1
    assert [q["query"] for q in doc["views"][0]["queries"]] == [w.names[0], w.names[1]]
    assert doc["negatives"][-1] == "chair"
    assert sorted(cleaned) == sorted([*texts, " chair  "])  # each text once, negatives too


@pytest.mark.numeric
def test_query_cli_2d_heatmaps_masks_and_points(lang_world, tmp_path):
    import cv2

    w = lang_world
    cam = w.test_cams[1]
    texts = list(w.names)
    proc = run_genls(
        "query",
        w.lang_ply,
        *texts,
        "--ae",
        w.ae_path,
        *CLIP,
        "--compete",
        "--scene",
        w.scene_dir,
        "--views",
        cam.stem,
        "--out-dir",
        tmp_path / "q",
        "--json",
        env=ENV,
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert json.loads((tmp_path / "q" / "query.json").read_text())["views"] == doc["views"]
    (view,) = doc["views"]
    assert view["view"] == cam.name and len(view["queries"]) == len(texts)
    maps = relevancy_maps(w.field(), cam, encode_queries(w.clip, texts, compete=True))
    ids = w.gt_ids(cam.stem)
    for qi, q in enumerate(view["queries"]):
        mask = cv2.imread(q["mask"], cv2.IMREAD_GRAYSCALE)
        heat = cv2.imread(q["heatmap"])
        assert heat.shape == (cam.height, cam.width, 3) and mask.shape == (cam.height, cam.width)
        expect = maps[q["level"]][..., qi].numpy() > 0.5
        assert ((mask > 127) != expect).sum() <= 2  # same map, up to float noise at the threshold
        # the rule, not the accident: the CLI renders in another process, so its maps differ from
        # these in the last bits; its point must be one the tie rule allows on these maps
        by_level = {lv: maps[lv][..., qi].numpy() for lv in maps}
        loc = localization_point(by_level)
        assert q["level"] == loc["level"]
        tol = 2 * tie_tolerance(LOCALIZATION_FILTER)  # each side's tolerance
        sm = mean_filter(torch.from_numpy(np.asarray(by_level[q["level"]], np.float32))[None], LOCALIZATION_FILTER)[0]
        x, y = (int(c) for c in q["point"])
        assert float(sm[y, x]) >= float(sm.max()) - tol
        tied = (sm >= sm.max() - tol).numpy()
        assert by_level[q["level"]][y, x] >= by_level[q["level"]][tied].max() - tol
    # the localization point of an object name lands on that object when it is visible
    for q in view["queries"]:
        if q["query"] in w.levels["m"]:
            e = w.levels["m"].index(q["query"])
            x, y = (int(c) for c in q["point"])
            visible = (ids[1] == e).sum()
            if visible >= 100:
                near = ids[1][max(0, y - 3) : y + 4, max(0, x - 3) : x + 4]
                assert (near == e).any(), (q["query"], q["point"])


def test_query_bad_inputs_fail_in_one_line(lang_world, tmp_path):
    from genls_cli.models.autoencoder import LanguageAutoencoder, save_autoencoder

    w = lang_world
    torch.manual_seed(5)
    small = tmp_path / "k8.safetensors"
    save_autoencoder(small, LanguageAutoencoder(latent_dim=8, encoder_dims=(32,), decoder_dims=(32,)))
    other = tmp_path / "other16.safetensors"
    save_autoencoder(other, LanguageAutoencoder(latent_dim=16, encoder_dims=(128, 64), decoder_dims=(64, 128)))
    base = [*CLIP]
    cases = [
        (["query", w.rgb_ply, "teapot", "--ae", w.ae_path], ["no language latents", "fit-lang"]),
        (["query", w.lang_ply, "teapot", "--ae", small], ["16-d", "8-d"]),
        (["query", w.lang_ply, "teapot", "--ae", other], ["sha256", "--force"]),
        (["query", w.lang_ply, "  ", "--ae", w.ae_path], ["query 1 is empty"]),
        (["query", w.lang_ply, "teapot", "--ae", w.ae_path, "--levels", "s,x"], ["--levels", "x"]),
        (["query", w.lang_ply, "teapot", "--ae", w.ae_path, "--views", "all"], ["--views needs --scene"]),
        (["query", w.lang_ply, "--ae", w.ae_path], ["no query text"]),
    ]
    for args, needles in cases:
        assert_one_line_error(run_genls(*args, *base, env=ENV), *needles)
    proc = run_genls("query", w.lang_ply, "white teapot", "--ae", other, *base, "--force", "--exact", env=ENV)
    assert proc.returncode == 0, proc.stderr
    assert "warning" in proc.stderr and "sha256" in proc.stderr and "--force" in proc.stderr
    assert json.loads(proc.stdout)["gaussians"][0]["query"] == "white teapot"


def test_fit_lang_records_a_low_fidelity_and_the_field_says_so_once(lang_world, tmp_path):
    """An autoencoder fitted on features unlike the scene's (a PCA of another cone of the space):
    fit-lang warns in one line and records it; query, and every command that opens the field
    (open_language_field), says so once."""
    from genls_cli.ae.linear import pca_autoencoder
    from genls_cli.models.autoencoder import save_autoencoder
    from genls_cli.models.feature_stats import FeatureStats, Moments
    from genls_cli.query.field import open_language_field

    w = lang_world
    rng = np.random.default_rng(0)
    basis = np.linalg.qr(rng.standard_normal((512, 24)))[0]
    x = 3 * basis[:, 0] + rng.standard_normal((2000, 24)) @ basis.T
    mom = Moments(512)
    mom.add(x / np.linalg.norm(x, axis=1, keepdims=True))
    ae = tmp_path / "other.safetensors"
    save_autoencoder(ae, pca_autoencoder(mom, 16)[0], {}, FeatureStats.from_moments(mom))
    out = tmp_path / "low.ply"
    proc = run_genls("fit-lang", w.scene_dir, w.rgb_ply, "--ae", ae, "-o", out, "--json", env=ENV)
    assert proc.returncode == 0, proc.stderr
    fid = json.loads(proc.stdout)["fidelity"]
    warnings = [line for line in proc.stderr.splitlines() if line.startswith("warning:")]
    assert not fid["ok"] and len(warnings) == 1 and fid["message"] in warnings[0]
    assert set(fid["levels"]) == {"s", "m", "l"} and fid["outside_excess"] > 0.5
    meta = read_ply(out).meta
    assert meta["ae_fidelity_ok"] == "0"
    assert float(meta["ae_fidelity_cosine"]) == pytest.approx(fid["cosine"], abs=1e-4)
    assert float(meta["ae_fidelity_neighbours"]) == pytest.approx(fid["neighbours_kept"], abs=1e-4)
    notes = []
    open_language_field(out, ae, warn=notes.append)
    assert len(notes) == 1 and "loses this scene's language" in notes[0]
    notes.clear()
    open_language_field(w.lang_ply, w.ae_path, warn=notes.append)  # a field with no low record: quiet
    assert not [n for n in notes if "language" in n and "loses" in n]
    env = {**ENV, "GENLS_QUERY_CACHE": str(tmp_path / "cache")}
    proc = run_genls("query", out, "white teapot", "--ae", ae, *CLIP, env=env)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.count("loses this scene's language") == 1
