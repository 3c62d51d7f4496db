"""A small language world with known answers, shared by the fit-lang, query and eval tests.

``build_lang_world(root)`` makes, in about a minute on two CPU cores:

* ``scene_dir``: the held-out synthetic scene (:data:`HELD_OUT`: tiny's 3-object layout for
  seed 0 rendered at 160x120 with 24 views, so 3 test views), with planted features: every mask's
  feature is the tiny random CLIP text embedding of its ground-truth name;
* ``ae_path``: an autoencoder (k = 16, small widths) pretrained on OTHER tiny scenes only. Their
  seeds are picked (deterministically, from the layouts alone) so that every name of the
  held-out scene occurs in at least one of them: the autoencoder never sees the held-out scene's
  features, but has seen its concepts elsewhere, as ScanNet's breadth gives the real one
  (a random text tower is not compositional, so unseen names would not decode);
* ``rgb_ply``: ``fit-rgb`` of the held-out scene on its training views (1000 iterations);
* ``lang_ply``: its language field, ``fit-lang --method lift`` on the training views.

Why not the ``tiny`` preset as is: at 64x48 its objects cover 7-14 pixels and its parts 2-11, so
a pixel IoU of 0.8 is out of reach for any field: the images are anti-aliased, the ground truth
is pixel-centre membership, and the resulting ±½-pixel boundary ambiguity alone caps the IoU of a
w-pixel-wide region near w / (w + 1). The same layout at 160x120 makes entities 2.5x wider.
"""

from __future__ import annotations

import contextlib
import json
import time
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

HELD_OUT = {"preset": "quick", "seed": 0}  # tiny's layout for seed 0 at 160x120, 24 views
RGB_ITERATIONS = 1000
AE = {
    "latent_dim": 16,
    "encoder_dims": (128, 64),
    "decoder_dims": (64, 128),
    "epochs": 60,
    "batch_size": 128,
    "lr": 2e-3,
}


@dataclass
class LangWorld:
    """Paths and handles of the world; see the module docstring.

    Convenience: ``names`` (every entity name of the held-out scene, levels s, m, l, in order,
    deduplicated), ``levels`` (scene.json's {level: [names]}), ``gt_ids(stem)`` ((3, H, W) ids per
    level s, m, l; -1 = table or background), ``embed(texts)`` (the tiny CLIP text encoder the
    features were planted with), ``clip`` (that encoder), ``scene`` (genls Scene), ``train_cams``
    and ``test_cams``, ``field()`` (the loaded LangField), ``gaussian_labels(means)`` (ground-truth
    entity ids of 3D points from the ray caster's maps), ``timings`` (seconds per build step).
    """

    root: Path
    scene_dir: Path
    ae_path: Path
    ae_scenes: list[Path]
    rgb_ply: Path
    lang_ply: Path
    fit_report: dict
    timings: dict = field(default_factory=dict)

    @cached_property
    def manifest(self) -> dict:
        return json.loads((self.scene_dir / "scene.json").read_text())

    @property
    def levels(self) -> dict[str, list[str]]:
        return self.manifest["levels"]

    @property
    def names(self) -> list[str]:
        return list(dict.fromkeys(n for lv in ("s", "m", "l") for n in self.levels[lv]))

    @cached_property
    def clip(self):
        from genls_cli.models.clip import load_clip

        return load_clip("genls-tiny", None)

    def embed(self, texts) -> np.ndarray:
        return self.clip.encode_text(list(texts))

    @cached_property
    def scene(self):
        from genls_cli.scenes import load_scene

        return load_scene(self.scene_dir)

    @property
    def train_cams(self):
        return self.scene.split(eval=True)[0]

    @property
    def test_cams(self):
        return self.scene.split(eval=True)[1]

    def gt_ids(self, stem: str) -> np.ndarray:
        with np.load(self.scene_dir / "gt" / f"{stem}.npz") as z:
            return z["ids"]

    def gaussian_labels(self, means: np.ndarray, tol: float = 0.03) -> np.ndarray:
        """(N, 3) ground-truth entity ids (levels s, m, l) of each Gaussian centre from the ray
        caster's maps: in every view where the centre projects inside the image within ``tol`` of
        the surface depth there (so it is on the visible surface), the id at that pixel votes; the
        majority wins. -2: never on a visible surface (unknown); -1: table or background."""
        n_ids = max(len(self.levels[lv]) for lv in ("s", "m", "l"))
        votes = np.zeros((len(means), 3, n_ids + 1), np.int32)  # last bin: id -1
        X = np.concatenate([means.astype(np.float64), np.ones((len(means), 1))], 1)
        for cam in self.scene.cameras:
            with np.load(self.scene_dir / "gt" / f"{cam.stem}.npz") as z:
                ids, depth = z["ids"], z["depth"]
            pc = X @ cam.viewmat.T
            zc = pc[:, 2]
            u = cam.K[0, 0] * pc[:, 0] / zc + cam.K[0, 2]
            v = cam.K[1, 1] * pc[:, 1] / zc + cam.K[1, 2]
            j, i = np.floor(u).astype(int), np.floor(v).astype(int)
            ok = (zc > 0) & (j >= 0) & (j < cam.width) & (i >= 0) & (i < cam.height)
            ok[ok] &= np.abs(depth[i[ok], j[ok]] - zc[ok]) < tol
            rows = np.flatnonzero(ok)
            for li in range(3):
                votes[rows, li, ids[li, i[rows], j[rows]]] += 1  # id -1 lands in the last bin
        lab = votes.argmax(2)
        lab[lab == n_ids] = -1
        lab[votes.sum(2) == 0] = -2
        return lab

    def field(self):
        from genls_cli.query import load_field

        if not hasattr(self, "_field"):
            self._field = load_field(self.lang_ply, self.ae_path)
        return self._field


@contextlib.contextmanager
def torch_threads(n: int):
    """Small models run faster on one thread on a shared two-core machine."""
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def build_lang_world(root: Path) -> LangWorld:
    from genls_cli.ae.config import TrainConfig
    from genls_cli.ae.data import scan_scenes
    from genls_cli.ae.train import train_autoencoder
    from genls_cli.fitting.lang import LangConfig, fit_lang_files
    from genls_cli.fitting.rgb import RGBConfig, RGBTrainer, train
    from genls_cli.formats.ply import write_ply
    from genls_cli.models.clip import load_clip
    from genls_cli.scenes import load_scene
    from genls_cli.synth import generate
    from genls_cli.synth.covering import covering_seeds
    from genls_cli.synth.planted import plant_features

    timings = {}
    t = time.perf_counter()
    clip = load_clip("genls-tiny", None)
    embed = clip.encode_text
    scene_dir = root / "heldout"
    manifest = generate(scene_dir, preset=HELD_OUT["preset"], seed=HELD_OUT["seed"])
    plant_features(scene_dir, embed)
    held_names = {n for lv in ("s", "m", "l") for n in manifest["levels"][lv]}
    ae_scenes = []
    for seed in covering_seeds(held_names, skip=HELD_OUT["seed"]):
        d = root / f"ae_scene_{seed}"
        generate(d, preset="tiny", seed=seed)
        plant_features(d, embed)
        ae_scenes.append(d)
    timings["scenes"] = time.perf_counter() - t

    t = time.perf_counter()
    ae_path = root / "ae.safetensors"
    cfg = TrainConfig(
        latent_dim=AE["latent_dim"],
        encoder_dims=AE["encoder_dims"],
        decoder_dims=AE["decoder_dims"],
        epochs=AE["epochs"],
        batch_size=AE["batch_size"],
        lr=AE["lr"],
        patience=0,
        seed=0,
    )
    with torch_threads(1):
        train_autoencoder(scan_scenes(ae_scenes), [], cfg, ae_path)
    timings["autoencoder"] = time.perf_counter() - t

    t = time.perf_counter()
    scene = load_scene(scene_dir)
    rgb_cfg = RGBConfig(
        iterations=RGB_ITERATIONS,
        sh_degree=1,
        sh_interval=100,
        densify_from=100,
        densify_until=800,
        densify_interval=100,
        seed=0,
    )
    trainer = RGBTrainer(scene, rgb_cfg, eval=True)
    with torch_threads(1):
        train(trainer, RGB_ITERATIONS)
    rgb_ply = root / "scene.ply"
    write_ply(rgb_ply, trainer.cloud())
    timings["fit_rgb"] = time.perf_counter() - t
    timings["rgb_test_psnr"] = trainer.evaluate()["psnr"]

    t = time.perf_counter()
    lang_ply = root / "scene_lang.ply"
    with torch_threads(1):
        report = fit_lang_files(scene_dir, rgb_ply, ae_path, lang_ply, LangConfig(method="lift"), eval=True)
    timings["fit_lang"] = time.perf_counter() - t
    return LangWorld(root, scene_dir, ae_path, ae_scenes, rgb_ply, lang_ply, report, timings)


# ---------------------------------------------------------------------------- scoring against the ground truth


def mask_width(mask: np.ndarray) -> float:
    """Mean width of a pixel region: 2 x area / perimeter (perimeter = 4-neighbour edges to the
    outside); a w x L strip gives about w."""
    m = np.pad(mask.astype(bool), 1)
    edges = (m[1:, :] != m[:-1, :]).sum() + (m[:, 1:] != m[:, :-1]).sum()
    return 2.0 * float(mask.sum()) / max(int(edges), 1)


@dataclass
class EntityScore:
    name: str
    level: str
    iou: float
    pixels: int  # ground-truth pixels over the views
    width: float  # mean width (px) of its ground-truth masks, weighted by area


def entity_ious(world: LangWorld, field, queries, cams=None, threshold: float = 0.5) -> list[EntityScore]:
    """IoU of ``relevancy > threshold`` against the ground-truth mask of every entity at every
    level where it exists, pooled over ``cams`` (default: the test views): intersections and
    unions are summed over the views, so a view where the entity is 10 pixels weighs 10 pixels."""
    from genls_cli.query import relevancy_maps

    cams = world.test_cams if cams is None else cams
    col = {t: i for i, t in enumerate(queries.texts)}
    acc: dict[tuple[str, str], list[float]] = {}
    for cam in cams:
        ids = world.gt_ids(cam.stem)
        maps = relevancy_maps(field, cam, queries)
        for li, lv in enumerate(("s", "m", "l")):
            if lv not in maps:
                continue
            rel = maps[lv].cpu().numpy()
            for e, name in enumerate(world.levels[lv]):
                gt = ids[li] == e
                if not gt.any() or name not in col:
                    continue
                pred = rel[..., col[name]] > threshold
                a = acc.setdefault((name, lv), [0.0, 0.0, 0.0, 0.0])
                a[0] += float((gt & pred).sum())
                a[1] += float((gt | pred).sum())
                a[2] += float(gt.sum())
                a[3] += mask_width(gt) * float(gt.sum())
    return [EntityScore(n, lv, a[0] / a[1], int(a[2]), a[3] / a[2]) for (n, lv), a in acc.items()]
