"""The 3D language field (``genls fit-lang``): a k-d latent per Gaussian and level s, m, l.

Geometry and colour of the Gaussians are frozen; only the latents are computed. The target of a
pixel at a level is the frozen autoencoder's latent of the feature of the mask that covers it
there (``language_features/<stem>.npz``); pixels without a mask at a level take no part in that
level. All levels are rendered together: one rasterization pass with L·k channels.

Methods
-------
``gradient`` (LangSplat / Gen-LangSplat): each Gaussian's latent is L2-normalised per level
before blending, Adam (lr 0.0025) on L1 + γ·(1 − cos) between rendered and target latents over
mask-covered pixels, one random training view per iteration. LangSplat starts from zeros; genls
from short random latents (see :class:`genls_cli.fitting.lang_gradient.GradientFitter` for why).

``lift`` (training-free, after Occam's LGS): every Gaussian's latent is the rendering-weight
(α·T) weighted mean of the target latents of the pixels it contributes to, over all training
views, then normalised. The sums come from the op layer's backward in one forward + backward
per view: with ``features`` zero, d(Σ_p g_p·image_p)/d features_i = Σ_p w_ip g_p, so the
gradient for ``g = [targets·mask, mask, 1]`` is, per Gaussian, Σ w·target, Σ w over covered
pixels and Σ w over all pixels, for every level at once.

``lift+gradient``: lift, then a few (default 200) gradient iterations from the lifted latents.

The parts: the targets, the frozen geometry and the fit error in ``fitting/lang_targets.py``,
the lift and coverage sums in ``fitting/lift.py``, the gradient fit in ``fitting/lang_gradient.py``;
this module is the entry (settings, the whole fit, files in and out).

Language support (genls' rule, the same for every method)
--------------------------------------------------------
A Gaussian carries language at a level only where at least ``min_coverage`` (default ½) of its
rendering weight over the training views falls on pixels that a mask of that level covers;
otherwise its latent there is zero. Without the rule, Gaussians of unsegmented surfaces (a
table) that overlap an object's border inherit the object's latent and halo it, and Gaussians no
mask ever touches keep meaningless values. A zero latent renders as "no language" (query gives
such pixels relevancy 0). Gaussians with no rendering weight at all in any training view are
*unseen*: zero latents everywhere, and removed by ``prune_unseen``. ``min_coverage = 0`` keeps
every latent the method produced (LangSplat's behaviour for gradient fitting).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch

from genls_cli.errors import GenlsError
from genls_cli.fitting.lang_config import LangConfig
from genls_cli.fitting.lang_gradient import fit_gradient
from genls_cli.fitting.lang_targets import (
    FrozenGeometry,
    Progress,
    ViewTargets,
    fit_error,
    load_targets,
    missing_feature_files,
    missing_features_message,
)
from genls_cli.fitting.lift import lift_sums
from genls_cli.splats import Gaussians


@dataclass
class LangResult:
    gaussians: Gaussians  # with .lang filled (and pruned when asked)
    method: str
    levels: tuple[str, ...]
    latent_dim: int
    seconds: float
    lift_seconds: float = 0.0
    gradient_seconds: float = 0.0
    iterations: int = 0
    unseen: int = 0
    pruned: int = 0
    without_language: dict[str, int] = field(default_factory=dict)
    final_loss: float | None = None


def fit_language(
    g: Gaussians, train_views: Sequence[ViewTargets], cfg: LangConfig, progress: Progress | None = None
) -> LangResult:
    """Compute the latents of ``g`` (geometry frozen) with ``cfg.method``; returns a LangResult
    whose Gaussians carry ``lang`` = {level: (N, k)}."""
    cfg.check()
    if not train_views:
        raise GenlsError("no training views with language features")
    L = len(cfg.levels)
    if train_views[0].seg.shape[0] != L:
        raise ValueError("targets were loaded for other levels than cfg.levels")
    k = train_views[0].k
    torch.manual_seed(cfg.seed)
    geom = FrozenGeometry(g, cfg.backend)
    start = time.perf_counter()

    # the coverage sums decide support for every method; lift also takes its latents from them
    sums = lift_sums(geom, train_views, progress)
    lift_seconds = time.perf_counter() - start
    support = sums.support(cfg.min_coverage)
    latents = sums.latents(cfg.min_coverage) if cfg.method != "gradient" else None

    iterations = cfg.gradient_iterations
    grad_seconds, final_loss = 0.0, None
    if cfg.method in ("gradient", "lift+gradient"):
        t0 = time.perf_counter()
        latents, final_loss = fit_gradient(geom, train_views, cfg, iterations, latents, progress)
        latents = latents * support[..., None]
        grad_seconds = time.perf_counter() - t0
    assert latents is not None
    seen = sums.seen
    latents = latents * seen[:, None, None]

    out = g.detached()
    out.lang = {lv: latents[:, i].contiguous() for i, lv in enumerate(cfg.levels)}
    unseen = int((~seen).sum())
    without = {lv: int((~support[:, i] & seen).sum()) for i, lv in enumerate(cfg.levels)}
    pruned = 0
    if cfg.prune_unseen and unseen:
        out.keep(seen)
        pruned = unseen
    return LangResult(
        gaussians=out,
        method=cfg.method,
        levels=tuple(cfg.levels),
        latent_dim=k,
        seconds=time.perf_counter() - start,
        lift_seconds=lift_seconds,
        gradient_seconds=grad_seconds,
        iterations=iterations,
        unseen=unseen,
        pruned=pruned,
        without_language=without,
        final_loss=final_loss,
    )


def _read_inputs(
    root: Path, scene_ply: str | Path, ae_path: str | Path, eval: bool, resolution: int | None, device: str
):
    """The scene PLY, the autoencoder (and its sha256) and the training and held-out cameras, every
    training view with its feature file."""
    from genls_cli.formats.ply import read_ply
    from genls_cli.models.autoencoder import autoencoder_sha256, load_autoencoder
    from genls_cli.scenes import load_scene

    cloud = read_ply(scene_ply)
    model, _ = load_autoencoder(ae_path, device=device)
    sha = autoencoder_sha256(ae_path, verify=False)  # load_autoencoder verified it
    train, test = load_scene(root, resolution).split(eval=eval)
    if not train:
        raise GenlsError(f"{root}: no training views")
    missing = missing_feature_files(root, train)
    if missing:
        raise GenlsError(missing_features_message(root, missing, len(train)))
    return cloud, model, sha, train, test


def scene_fidelity(model, ae_path: str | Path, root: Path, cameras, levels: Sequence[str]) -> dict:
    """The autoencoder's fidelity on the per-mask features of the training views ``cameras``
    (:func:`genls_cli.ae.fidelity.measure_fidelity`, with the file's training statistics)."""
    from genls_cli.ae.fidelity import level_features, measure_fidelity
    from genls_cli.formats.features import feature_path
    from genls_cli.models.ae_file import read_feature_stats

    feats = level_features([feature_path(root, c.stem) for c in cameras], levels)
    return measure_fidelity(model, feats, read_feature_stats(ae_path))


def _fit_error(result: LangResult, cfg: LangConfig, views: Sequence[ViewTargets]):
    """fit_error of the fitted latents on ``views`` (None without views)."""
    if not views:
        return None
    latents = torch.stack([result.gaussians.lang[lv] for lv in cfg.levels], 1)
    return fit_error(FrozenGeometry(result.gaussians, cfg.backend), latents, views, cfg.levels)


def lang_meta(
    result: LangResult,
    cfg: LangConfig,
    ae_sha256: str,
    base: dict[str, str] | None = None,
    fidelity: dict | None = None,
) -> dict[str, str]:
    """The ``comment genls`` header entries of a language PLY (write_ply adds lang_dim and levels),
    with the autoencoder's fidelity on the scene (:func:`genls_cli.ae.fidelity.measure_fidelity`)
    when given: ``ae_fidelity_ok`` (1 or 0) and the worst level's cosine and neighbours kept."""
    from genls_cli import __version__

    meta = dict(base or {})
    if fidelity is not None:
        from genls_cli.ae.fidelity import fidelity_meta

        meta.update(fidelity_meta(fidelity))
    meta.update(
        {
            "genls_version": __version__,
            "ae_sha256": ae_sha256,
            "lang_method": cfg.method,
            "lang_iterations": str(result.iterations),
            "lang_min_coverage": f"{cfg.min_coverage:g}",
            "lang_unseen": str(result.unseen - result.pruned),
        }
    )
    return meta


def fit_lang_files(
    scene_dir: str | Path,
    scene_ply: str | Path,
    ae_path: str | Path,
    output: str | Path,
    cfg: LangConfig,
    eval: bool = True,
    resolution: int | None = None,
    device: str = "cpu",
    progress: Progress | None = None,
    log: Callable[[str], None] | None = None,
) -> dict:
    """``genls fit-lang`` as a function: read the scene, PLY, features and autoencoder, fit, write
    ``output`` atomically and return the JSON report (time, counts, fit error per level on the
    held-out views, or on the training views when ``eval`` is False)."""
    from genls_cli.errors import require_dir
    from genls_cli.formats.atomic import check_writable
    from genls_cli.formats.ply import write_ply

    say = log or (lambda m: None)
    cfg.check()
    root = require_dir(scene_dir, "scene directory")
    check_writable(output)
    cloud, model, sha, train, test = _read_inputs(root, scene_ply, ae_path, eval, resolution, device)
    fidelity = scene_fidelity(model, ae_path, root, train, cfg.levels)
    if fidelity["message"]:
        say(f"warning: {fidelity['message']}")
    t0 = time.perf_counter()
    train_views = load_targets(root, train, model, cfg.levels, device)
    load_seconds = time.perf_counter() - t0
    base_meta = {k: v for k, v in cloud.meta.items() if not k.startswith(("lang_", "ae_", "query"))}
    cloud.lang = {}
    g = Gaussians.from_cloud(cloud, device=device)
    say(
        f"fit-lang: {cfg.method}, {g.num} Gaussians, {len(train_views)} training views, levels "
        f"{','.join(cfg.levels)}, {model.latent_dim}-d latents, device {device}"
    )
    result = fit_language(g, train_views, cfg, progress)
    write_ply(output, result.gaussians.to_cloud(lang_meta(result, cfg, sha, base_meta, fidelity)))

    no_features = {c.name for c in missing_feature_files(root, test)}
    err_views = (
        load_targets(root, [c for c in test if c.name not in no_features], model, cfg.levels, device)
        if eval
        else train_views
    )
    error = _fit_error(result, cfg, err_views)
    doc = {
        "output": str(output),
        "method": cfg.method,
        "levels": list(cfg.levels),
        "latent_dim": result.latent_dim,
        "gaussians": result.gaussians.num,
        "unseen": result.unseen,
        "pruned": result.pruned,
        "without_language": result.without_language,
        "iterations": result.iterations,
        "seconds": round(result.seconds, 3),
        "lift_seconds": round(result.lift_seconds, 3),
        "gradient_seconds": round(result.gradient_seconds, 3),
        "target_seconds": round(load_seconds, 3),
        "final_loss": result.final_loss,
        "train_views": len(train_views),
        "ae_sha256": sha,
        "fidelity": fidelity,
        "device": str(device),
        "fit_error": {"views": "heldout" if eval else "train", "count": len(err_views), "levels": error}
        if error
        else None,
    }
    if eval and no_features:
        doc["fit_error_note"] = f"{len(no_features)} held-out views have no feature files"
    if error:
        parts = ", ".join(f"{lv} cos {e['cosine']:.3f}" for lv, e in error.items() if e["cosine"] is not None)
        say(f"fit error on {doc['fit_error']['views']} views: {parts}")
    say(f"wrote {output} ({result.gaussians.num} Gaussians, {result.unseen} unseen, {result.seconds:.1f} s)")
    return doc
