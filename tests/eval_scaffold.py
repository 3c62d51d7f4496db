"""An oracle language field for the eval and pca-viz tests: planted latents on Gaussians built
from a synthetic scene's ground truth. It isolates the evaluation protocol from fitting: the
fitted field (fit-rgb + fit-lang) is scored by `test_lerf_acceptance_on_the_fit_lang_field`.

* Planted features. With the random-weight ``genls-tiny`` CLIP, raw text embeddings of object
  names are too alike for LERF's relevancy (a "lamp shade" feature scores 0.98 for the query
  "red teapot"). The planted "image feature" of an entity is therefore its **dual vector** over
  the scene vocabulary: the unit vector f_e in the span of the vocabulary's text embeddings
  (entity names, "table", "wall" and the four canonical phrases) with f_e·t_j = 0 for every other
  phrase j and f_e·t_e > 0. Against the real CLIP text embeddings of the queries, its relevancy is
  exactly 0.5 for every other name and 0.83..0.99 for its own: a perfectly discriminative,
  anisotropy-free stand-in for a well-trained field. It is a function of the same CLIP text
  tower that `genls eval` queries, so a wrong CLIP would still fail.
* The autoencoder is a real ``LanguageAutoencoder`` trained here for a few hundred Adam steps on
  those features and saved with ``save_autoencoder``.
* Geometry: one tiny Gaussian per pixel centre of the chosen views, unprojected with the
  ground-truth z-depth, latent = the AE encoding of the planted feature of the entity the pixel
  shows at each level (table pixels: "table"), plus a far sphere of "wall" Gaussians so no pixel
  renders empty. Each Gaussian's scale is ``scale`` x its pixel footprint; the rasterizer's
  0.3 px² low-pass then sets the splat size. Fields built from several views spill about half a
  pixel across the other views' silhouettes, which costs IoU on the synthetic scenes' 10-30 px
  parts; the acceptance test builds the field from the view it scores.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from genls_cli.formats.ply import GaussianCloud, write_ply
from genls_cli.models.autoencoder import LanguageAutoencoder, encode, save_autoencoder
from genls_cli.query.relevancy import CANONICAL_PHRASES
from genls_cli.scenes import load_scene
from genls_cli.synth.manifest import read_manifest

EXTRA = ("table", "wall")


def vocabulary(scene_dir: Path) -> list[str]:
    m = read_manifest(scene_dir)
    return list(dict.fromkeys(n for lv in ("s", "m", "l") for n in m["levels"][lv])) + list(EXTRA)


def dual_features(clip, names: Sequence[str], canonical: float = 0.0) -> np.ndarray:
    """(len(names), D) unit dual vectors of ``names`` over names + canonical phrases: before the
    normalisation f_e·t_e = 1, f_e·t_j = 0 for every other name j and f_e·c = ``canonical`` for
    each canonical phrase c. At 0 every other name's relevancy is exactly 0.5 in real arithmetic
    (the module docstring), so a 3D selection at threshold 0.5 is decided there by the text
    embeddings' last bits; 0 < ``canonical`` < 1 puts every other name strictly below 0.5 and
    its own name above it."""
    t = np.asarray(clip.encode_text(list(names)), np.float64)
    c = np.asarray(clip.encode_text(list(CANONICAL_PHRASES)), np.float64)
    V = np.concatenate([t, c])
    w = np.linalg.solve(V @ V.T, V)  # row k: the vector whose dot products with V are e_k
    dual = w[: len(names)] + canonical * w[len(names) :].sum(0)
    return (dual / np.linalg.norm(dual, axis=1, keepdims=True)).astype(np.float32)


def train_ae(features: np.ndarray, path: Path, seed: int, steps: int = 300) -> str:
    """A small real autoencoder fitted to ``features``; returns its weights sha256."""
    gen = torch.Generator().manual_seed(seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = LanguageAutoencoder(latent_dim=16, encoder_dims=(128, 64), decoder_dims=(64, 128))
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    x = torch.from_numpy(features)
    for _ in range(steps):
        idx = torch.randperm(len(x), generator=gen)
        recon, _ = model(x[idx])
        loss = (recon - x[idx]).abs().mean() + 0.1 * (1 - torch.nn.functional.cosine_similarity(recon, x[idx])).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    return save_autoencoder(path, model, {"note": "test scaffolding: fitted to planted features"})


def planted_cloud(
    scene_dir: Path,
    views: Sequence[str],
    names: Sequence[str],
    latents: np.ndarray,
    ae_sha: str | None,
    scale: float = 0.1,
    shell: int = 3000,
) -> GaussianCloud:
    """Gaussians at the pixel centres of ``views`` with planted latents (module docstring)."""
    m = read_manifest(scene_dir)
    scene = load_scene(scene_dir)
    row = {n: i for i, n in enumerate(names)}
    pts, ids, foot = [], [], []
    for v in views:
        cam = scene.camera(v)
        with np.load(scene_dir / "gt" / f"{cam.stem}.npz") as z:
            depth, gid = z["depth"], z["ids"]
        ii, jj = np.nonzero(np.isfinite(depth))
        d = depth[ii, jj].astype(np.float64)
        K = cam.K
        pc = np.stack([(jj + 0.5 - K[0, 2]) / K[0, 0] * d, (ii + 0.5 - K[1, 2]) / K[1, 1] * d, d], 1)
        R, t = cam.viewmat[:3, :3], cam.viewmat[:3, 3]
        pts.append((pc - t) @ R)
        ids.append(gid[:, ii, jj].T)
        foot.append(d / K[0, 0])
    xyz, gids, fp = np.concatenate(pts), np.concatenate(ids), np.concatenate(foot)
    centers = np.stack([c.center for c in scene.cameras])
    ctr = xyz.mean(0)
    radius = 2.5 * float(np.linalg.norm(centers - ctr, axis=1).max())
    k = np.arange(shell) + 0.5
    phi, th = np.arccos(1 - 2 * k / shell), np.pi * (1 + 5**0.5) * k
    sphere = ctr + radius * np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], 1)
    n = len(xyz) + shell
    log_scale = np.concatenate([np.log(scale * fp), np.full(shell, np.log(radius * np.sqrt(4 * np.pi / shell)))])
    lang = {}
    for li, lv in enumerate(("s", "m", "l")):
        rows = [row[m["levels"][lv][e]] if e >= 0 else row["table"] for e in gids[:, li]] + [row["wall"]] * shell
        lang[lv] = latents[np.asarray(rows)].astype(np.float32)
    quats = np.zeros((n, 4), np.float32)
    quats[:, 0] = 1.0
    meta = {"ae_sha256": ae_sha} if ae_sha else {}
    return GaussianCloud(
        means=np.concatenate([xyz, sphere]).astype(np.float32),
        sh=np.zeros((n, 1, 3), np.float32),
        opacity_logits=np.full(n, np.log(0.95 / 0.05), np.float32),
        log_scales=np.repeat(log_scale[:, None], 3, 1).astype(np.float32),
        quats=quats,
        lang=lang,
        meta=meta,
    )


def build(scene_dir: Path, clip, out: Path, views: Sequence[str], seed: int = 0) -> dict:
    """AE + planted PLY under ``out``; returns paths and the wrong AE (another seed)."""
    out.mkdir(parents=True, exist_ok=True)
    names = vocabulary(scene_dir)
    feats = dual_features(clip, names)
    ae = out / "ae.safetensors"
    sha = train_ae(feats, ae, seed)
    from genls_cli.models.autoencoder import load_autoencoder

    model, _ = load_autoencoder(ae)
    latents = encode(model, feats)
    ply = out / "planted_lang.ply"
    write_ply(ply, planted_cloud(scene_dir, views, names, latents, sha))
    wrong = out / "wrong_ae.safetensors"
    train_ae(feats, wrong, seed + 1)
    return {"ae": ae, "wrong_ae": wrong, "ply": ply, "names": names, "features": feats}
