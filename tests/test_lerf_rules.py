"""LangSplat's LERF-OVS rules where genls used to differ: short label polygons, labels that cannot be
scored, the map rules of ``--maps langsplat`` and the per-scene / pooled summaries.

References are transcriptions of LangSplat's code written here with numpy and cv2
(``polygon_to_mask``, ``Autoencoder.decode``, ``OpenCLIPNetwork.get_relevancy``), or hand counts."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from genls_cli.evaluation.lerf import lerf_iou
from genls_cli.evaluation.paper import aggregate, render_markdown, write_csv
from genls_cli.evaluation.run import evaluate_lerf
from genls_cli.formats.labels import LabelFrame, LabelObject, read_lerf_labels
from genls_cli.query.relevancy import CANONICAL_PHRASES, MAP_RULES, MapRules, Maps, embed_texts
from genls_cli.scenes import Camera

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def polygon_to_mask(img_shape, points_list):
    """LangSplat eval/utils.py, transcribed."""
    points = np.asarray(points_list, dtype=np.int32)
    mask = np.zeros(img_shape, dtype=np.uint8)
    cv2.fillPoly(mask, [points], 1)
    return mask


def write_label(path: Path, objects: list[dict], w: int = 16, h: int = 12, name: str = "frame_00001.jpg") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    # json.dumps writes float("nan") as NaN, which json.loads (and LangSplat's json.load) reads back
    path.write_text(json.dumps({"info": {"name": name, "width": w, "height": h}, "objects": objects}))
    return path


# ---------------------------------------------------------------------------- short polygons


@pytest.mark.parametrize(
    "points",
    [
        [[3.7, 2.2]],  # one vertex: its pixel
        [[1.2, 1.9], [13.8, 9.4]],  # two vertices: the segment between them
        [[14.9, 0.5], [2.1, 10.99]],  # a segment the other way
        [[5.5, 5.5], [5.9, 5.1]],  # two vertices on the same pixel
        [[1, 1], [10, 2], [6, 9]],  # a triangle (unchanged rule)
    ],
)
def test_short_polygons_are_drawn_as_langsplat_draws_them(tmp_path, points):
    f = read_lerf_labels(
        write_label(
            tmp_path / "label" / "frame_00001.json",
            [{"category": "cup", "bbox": [0, 0, 15, 11], "segmentation": points}],
        ).parent
    )[0]
    ref = polygon_to_mask((12, 16), points).astype(bool)
    got = f.mask("cup")
    assert got.any() and np.array_equal(got, ref)
    if len(points) == 1:  # closed form: exactly the truncated vertex
        assert got.sum() == 1 and got[int(points[0][1]), int(points[0][0])]


def test_a_category_mask_is_the_union_of_short_and_long_polygons():
    objs = [
        LabelObject("cup", (0, 0, 9, 9), np.array([[2.5, 3.5]])),
        LabelObject("cup", (0, 0, 9, 9), np.array([[0.0, 8.0], [9.0, 8.0]])),
        LabelObject("cup", (0, 0, 9, 9), np.array([[5.0, 0.0], [9.0, 0.0], [9.0, 4.0]])),
        LabelObject("cup", (0, 0, 9, 9), np.zeros((0, 2))),
    ]  # no vertex: draws nothing
    f = LabelFrame("frame_00001.jpg", 10, 10, objs)
    ref = np.zeros((10, 10), np.uint8)
    for o in objs[:3]:
        ref[polygon_to_mask((10, 10), o.polygon.tolist()) != 0] = 1  # LangSplat's stack_mask
    assert np.array_equal(f.mask("cup"), ref.astype(bool))


# ---------------------------------------------------------------------------- unscorable labels


class MapScorer:
    """Hand-made relevancy maps per label text, in place of a rendered field (the input of the
    scoring code under test)."""

    levels = ("s",)

    def __init__(self, maps: dict[str, np.ndarray]) -> None:
        self.maps = maps

    def relevancy(self, cam, queries):
        return torch.stack([torch.from_numpy(self.maps[q]) for q in queries])[None]  # (1, Q, H, W)


def blob(h, w, y0, y1, x0, x1) -> np.ndarray:
    m = np.full((h, w), 0.3, np.float32)
    m[y0:y1, x0:x1] = 0.9
    m[y0 + 1 : y1 - 1, x0 + 1 : x1 - 1] = 0.95
    return m


def test_labels_with_a_nan_box_or_vertex_are_skipped_and_named(tmp_path):
    h, w = 24, 32
    cup = {"category": "cup", "bbox": [4, 4, 12, 12], "segmentation": [[4, 4], [12, 4], [12, 12], [4, 12]]}
    # the same object twice, once with a NaN vertex: before, the NaN became INT32_MIN and moved the mask
    plate = [
        {"category": "plate", "bbox": [16, 10, 28, 20], "segmentation": [[16, 10], [28, 10], [28, 20], [16, 20]]},
        {"category": "plate", "bbox": [16, 10, 28, 20], "segmentation": [[16, 10], [float("nan"), 10], [28, 20]]},
    ]
    lamp = {"category": "lamp", "bbox": [1, float("nan"), 6, 6], "segmentation": [[1, 1], [6, 1], [6, 6]]}
    path = write_label(tmp_path / "label" / "frame_00001.json", [cup, *plate, lamp], w, h)
    frames = read_lerf_labels(path.parent)
    cams = [Camera("frame_00001.jpg", Path("frame_00001.jpg"), np.eye(4), np.eye(3), w, h)]
    scorer = MapScorer(
        {"cup": blob(h, w, 5, 12, 5, 12), "plate": blob(h, w, 10, 20, 16, 28), "lamp": blob(h, w, 1, 6, 1, 6)}
    )
    doc = evaluate_lerf(scorer, frames, cams, skip_missing=False)
    assert [p["label"] for p in doc["pairs"]] == ["cup"]
    skipped = {s["label"]: s for s in doc["skipped"]}
    assert set(skipped) == {"plate", "lamp"}
    assert all(s["file"] == str(path) and s["frame"] == "frame_00001.jpg" for s in skipped.values())
    assert (
        "object 2 of 2: polygon vertex 2" in skipped["plate"]["reason"] and "not finite" in skipped["plate"]["reason"]
    )
    assert "bbox" in skipped["lamp"]["reason"] and "not finite" in skipped["lamp"]["reason"]
    # the scored pair is exactly what it is alone
    gt = torch.from_numpy(polygon_to_mask((h, w), cup["segmentation"]).astype(bool))
    alone = lerf_iou(torch.from_numpy(scorer.maps["cup"])[None], gt)
    assert doc["pairs"][0]["iou"] == pytest.approx(alone.iou, abs=1e-6)
    s = doc["summary"]
    assert (s["pairs"], s["iou_pairs"], s["skipped"]) == (1, 1, 2)
    # the mask of a non-finite polygon is refused, never cast
    with pytest.raises(ValueError, match="non-finite"):
        frames[0].mask("plate")


# ---------------------------------------------------------------------------- --maps rules


def _numpy_decoder(ae: torch.nn.Module, z: np.ndarray) -> np.ndarray:
    """The decoder MLP (Linear / ReLU) in float32 numpy, output L2-normalised as LangSplat does."""
    x = z.astype(np.float32)
    for m in ae.decoder:
        if isinstance(m, torch.nn.Linear):
            x = x @ m.weight.detach().numpy().T + m.bias.detach().numpy()
        elif isinstance(m, torch.nn.ReLU):
            x = np.maximum(x, 0)
        else:
            raise AssertionError(f"unexpected decoder layer {m}")
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _langsplat_text(clip16, texts) -> np.ndarray:
    """OpenCLIPNetwork: fp16 text embeddings, normalised in fp16, then cast to float32."""
    with torch.inference_mode():
        raw = clip16.model.encode_text(clip16.tokenizer(list(texts))).numpy()
    assert raw.dtype == np.float16
    norm = np.sqrt((raw.astype(np.float32) ** 2).sum(-1, keepdims=True)).astype(np.float16)
    return (raw / norm).astype(np.float32)


def _langsplat_relevancy(embed: np.ndarray, pos: np.ndarray, neg: np.ndarray) -> np.ndarray:
    """get_relevancy: softmax(10 [φ·q, φ·n]) per negative, the negative with the smallest positive
    probability; (P, Q) float32."""
    out = []
    for q in range(len(pos)):
        p = np.concatenate([pos[q : q + 1], neg])
        dots = embed @ p.T  # (P, 1 + M)
        sims = np.stack([np.repeat(dots[:, :1], len(neg), 1), dots[:, 1:]], -1) * 10.0
        e = np.exp(sims - sims.max(-1, keepdims=True))
        soft = e / e.sum(-1, keepdims=True)
        best = soft[..., 0].argmin(1)
        out.append(soft[np.arange(len(embed)), best, 0])
    return np.stack(out, -1).astype(np.float32)


@pytest.fixture(scope="module")
def tiny_field(tmp_path_factory):
    from genls_cli.formats.ply import GaussianCloud, write_ply
    from genls_cli.models.autoencoder import LanguageAutoencoder, save_autoencoder
    from genls_cli.query.field import load_field

    root = tmp_path_factory.mktemp("maps")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(3)
        ae = LanguageAutoencoder(latent_dim=4, encoder_dims=(32,), decoder_dims=(32, 64))
    sha = save_autoencoder(root / "ae.safetensors", ae)
    rng = np.random.default_rng(7)
    n = 60
    xy = rng.uniform(-0.9, 0.9, (n, 2)) * np.array([0.5, 0.4])  # part of a 24x18 view stays empty
    z = rng.uniform(2.0, 4.0, n)
    means = np.stack([xy[:, 0] * z, xy[:, 1] * z, z], 1).astype(np.float32)
    op = np.where(np.arange(n) % 3 == 0, 0.25, 0.9)  # thin Gaussians: support between 0 and 0.5
    lang = {lv: rng.normal(size=(n, 4)).astype(np.float32) for lv in ("s", "m")}
    lang["s"][::4] = 0  # no language at s for every fourth Gaussian
    quats = np.zeros((n, 4), np.float32)
    quats[:, 0] = 1
    cloud = GaussianCloud(
        means=means,
        sh=np.zeros((n, 1, 3), np.float32),
        opacity_logits=np.log(op / (1 - op)).astype(np.float32),
        log_scales=np.full((n, 3), np.log(0.12), np.float32),
        quats=quats,
        lang=lang,
        meta={"ae_sha256": sha},
    )
    write_ply(root / "f.ply", cloud)
    field = load_field(root / "f.ply", root / "ae.safetensors")
    K = np.array([[14.0, 0, 12], [0, 14.0, 9], [0, 0, 1]])
    cam = Camera("v.png", root / "v.png", np.eye(4), K, 24, 18)
    return field, cam


def test_maps_langsplat_is_langsplats_formula_and_genls_its_own(tiny_field):
    from genls_cli.evaluation.scorer import FieldScorer
    from genls_cli.models.clip import load_clip
    from genls_cli.query.maps import render_field

    field, cam = tiny_field
    texts = ["red teapot", "lamp shade"]
    levels = ("s", "m")
    r = render_field(field, cam, levels, backend="torch")
    ls_rules, gl_rules = MapRules.of("langsplat"), MapRules.of(Maps.genls)
    assert (ls_rules.min_support, ls_rules.normalize_latents, ls_rules.text_dtype) == (0.0, False, "float16")

    clip16 = load_clip("genls-tiny", None, precision=ls_rules.clip_precision)
    got = FieldScorer(field, clip16, levels, backend="torch", rules=ls_rules).relevancy(cam, texts).numpy()
    pos = _langsplat_text(clip16, texts)
    neg = _langsplat_text(clip16, CANONICAL_PHRASES)
    for li, lv in enumerate(levels):
        lat = r.latents[lv].numpy().reshape(-1, 4)  # as rendered: no normalisation, no support mask
        ref = _langsplat_relevancy(_numpy_decoder(field.ae, lat), pos, neg).reshape(18, 24, 2)
        np.testing.assert_allclose(got[li].transpose(1, 2, 0), ref, rtol=0, atol=2e-6)

    # genls's rules, transcribed the same way: support mask, unit latents, float32 text normalisation
    clip32 = load_clip("genls-tiny", None)
    got32 = FieldScorer(field, clip32, levels, backend="torch", rules=gl_rules).relevancy(cam, texts).numpy()
    with torch.inference_mode():
        raw = clip32.model.encode_text(clip32.tokenizer(texts + list(CANONICAL_PHRASES))).numpy().astype(np.float32)
    t = raw / np.linalg.norm(raw, axis=1, keepdims=True)
    low = 0
    for li, lv in enumerate(levels):
        lat = r.latents[lv].numpy().reshape(-1, 4)
        unit = lat / np.maximum(np.linalg.norm(lat, axis=1, keepdims=True), 1e-9)
        ref = _langsplat_relevancy(_numpy_decoder(field.ae, unit), t[:2], t[2:])
        keep = r.support[lv].numpy().reshape(-1) >= 0.5
        ref[~keep] = 0
        low += int((~keep).sum())
        np.testing.assert_allclose(got32[li].transpose(1, 2, 0).reshape(-1, 2), ref, rtol=0, atol=2e-6)
        # the two rules really give different maps: zeros where LangSplat scores, other values elsewhere
        assert (got[li].transpose(1, 2, 0).reshape(-1, 2)[~keep] > 0).all()
        assert np.abs(got[li] - got32[li]).max() > 1e-3
    assert low > 0  # the case holds pixels below the support bar at some level


def test_langsplat_text_embeddings_are_normalised_in_fp16():
    from genls_cli.models.clip import load_clip

    clip16 = load_clip("genls-tiny", None, precision="fp16")
    texts = ["red teapot", "object", "a very long query about a chair"]
    e16 = embed_texts(clip16, texts, "float16")
    ref = _langsplat_text(clip16, texts)
    np.testing.assert_allclose(e16, ref, rtol=2.0**-10, atol=0)  # at most one fp16 ulp (norm rounding)
    assert np.array_equal(e16, e16.astype(np.float16).astype(np.float32))  # fp16 values, widened
    e32 = embed_texts(clip16, texts, "float32")
    assert np.allclose(np.linalg.norm(e32, axis=1), 1, atol=1e-6) and not np.array_equal(e16, e32)


def test_map_rules_table_names_every_choice():
    assert set(MAP_RULES) == set(Maps) and all(MAP_RULES[m].name == m.value for m in Maps)
    assert MapRules.of("genls").describe()["min_support"] == 0.5


# ---------------------------------------------------------------------------- per scene and pooled


def test_localization_is_reported_per_scene_and_pooled(tmp_path):
    # scene a: 3 hits of 4 queries, IoU 0.5 over 4; scene b: 9 hits of 10, IoU 0.8 over 8 (two unscored)
    docs = [
        {
            "scene": "a",
            "protocol": "lerf",
            "summary": {"localization": 3 / 4, "hits": 3, "pairs": 4, "iou": 0.5, "iou_pairs": 4},
        },
        {
            "scene": "b",
            "protocol": "lerf",
            "summary": {"localization": 9 / 10, "hits": 9, "pairs": 10, "iou": 0.8, "iou_pairs": 8},
        },
    ]
    agg = aggregate(docs)
    loc = {r["scene"]: r for r in agg["lerf"]["tables"]["localization"]}
    assert loc["a"]["queries"] == 4 and loc["b"]["queries"] == 10
    assert loc["mean"]["genls"] == pytest.approx((75.0 + 90.0) / 2)  # 82.5
    assert loc["pooled"]["genls"] == pytest.approx(100.0 * 12 / 14)  # 85.71
    assert loc["pooled"]["queries"] == 14 and loc["pooled"]["LangSplat"] is None
    iou = {r["scene"]: r for r in agg["lerf"]["tables"]["iou"]}
    assert iou["mean"]["genls"] == pytest.approx(65.0)
    assert iou["pooled"]["genls"] == pytest.approx(100.0 * (4 * 0.5 + 8 * 0.8) / 12)  # 70.0
    md = render_markdown(agg)
    assert "| mean | 82.5 | 84.3 | 84.4 |" in md and "| pooled (14 queries) | 85.7 | - | - |" in md
    assert "| pooled (12 queries) | 70.0 | - | - |" in md
    write_csv(agg, tmp_path / "t.csv")
    rows = list(csv.DictReader((tmp_path / "t.csv").open()))
    pooled = [r for r in rows if r["metric"] == "localization" and r["scene"] == "pooled"][0]
    assert pooled["queries"] == "14" and math.isclose(float(pooled["genls"]), 85.7143, abs_tol=1e-4)
