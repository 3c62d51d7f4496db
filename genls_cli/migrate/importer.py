"""``genls import``: LangSplat, LangSplatV2 and Occam's LGS checkpoints as one genls language field
(docs/design.md, "Importing LangSplat-family results").

* LangSplat: the three level runs share their geometry (checked bit for bit); their (N, 3)
  latents become ``lang_s/m/l`` as stored and LangSplat's autoencoder is converted into a genls
  autoencoder file, so genls decodes the latents exactly as LangSplat does.
* LangSplatV2 (shared geometry) and Occam's LGS (a pruned subset per level): each Gaussian's
  512-d feature is L2-normalised and encoded with a given genls autoencoder; its reconstruction
  cosine is reported. Occam's levels are merged into the union of their Gaussians, each
  matched across levels by its exact geometry; a Gaussian a level pruned has a zero latent
  there (genls's "no language").
* An RGB-only checkpoint or a 3DGS PLY becomes a plain genls scene.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path

import numpy as np

from genls_cli.choices import LEVELS
from genls_cli.errors import GenlsError, require_dir, require_file
from genls_cli.formats.ply import GaussianCloud, read_ply, vertex_table, write_ply
from genls_cli.migrate.captures import LevelCheckpoint, read_capture
from genls_cli.migrate.import_request import ImportRequest
from genls_cli.migrate.torch_ckpt import load_torch_file

BATCH = 65536  # feature rows encoded at a time
MIN_SHARED = 0.5  # each Occam level must share at least this share of its Gaussians with the others
_RUN = re.compile(r"^(.+)_([123])$")
_OCCAM = re.compile(r"^chkpnt(\d+)_langfeat_([123])\.pth$")
_CHKPNT = re.compile(r"^chkpnt(\d+)\.pth$")
_THEIR_NAMES = {
    "means": "xyz",
    "sh": "f_dc/f_rest",
    "opacity_logits": "opacity",
    "log_scales": "scaling",
    "quats": "rotation",
}


def run_import(req: ImportRequest, log: Callable[[str], None] = lambda m: None) -> dict:
    """Read, check and convert the checkpoints of ``req``; write the field (and LangSplat's
    autoencoder) atomically, both or neither; return the JSON report."""
    req.check()
    files, scene = resolve_checkpoints(req.checkpoints)
    if len(files) == 1:
        return _plain_scene(req, files[0], log)
    levels = [read_capture(f, load_torch_file(f), str(req.source), req.topk) for f in files]
    for lc in levels:
        if lc.kind == "rgb":
            raise GenlsError(f"{lc.path}: an RGB-only checkpoint (12 items) given as a language level")
    kinds = {lc.kind for lc in levels}
    if len(kinds) > 1:
        raise GenlsError(
            "the level checkpoints are of different kinds: " + ", ".join(f"{lc.path} ({lc.kind})" for lc in levels)
        )
    for lc, level in zip(levels, LEVELS):
        log(f"level {level}: {lc.path} ({lc.kind}, {lc.cloud.num} Gaussians, iteration {lc.iteration})")
    _say_active_sh(levels[0], log)
    if levels[0].kind == "langsplat":
        return _import_langsplat(req, levels, scene, log)
    return _import_features(req, levels, log)


# ----------------------------------------------------------------------------- finding the files


def resolve_checkpoints(paths: list[Path]) -> tuple[list[Path], str | None]:
    """(the level checkpoints s, m, l, or the one file of a plain scene; the scene name where the
    paths tell it): three files in level order, one file, one folder holding the three runs, or
    the runs' common prefix ``output/<scene>`` for ``output/<scene>_1/2/3``."""
    if len(paths) == 1 and Path(paths[0]).is_dir():
        return find_level_checkpoints(Path(paths[0]))
    prefix = Path(paths[0])
    runs = [prefix.with_name(f"{prefix.name}_{i}") for i in (1, 2, 3)]
    if len(paths) == 1 and not prefix.exists() and all(r.is_dir() for r in runs):
        return [_latest(r) for r in runs], prefix.name  # output/<scene>: the runs <scene>_1/2/3
    if len(paths) not in (1, 3):
        raise GenlsError(
            f"{len(paths)} checkpoints given: expected the three levels s, m, l (LangSplat's runs 1, 2, 3) "
            "in that order, their folder, or one RGB checkpoint or 3DGS PLY"
        )
    files = [require_file(p, "checkpoint") for p in paths]
    m = _RUN.match(files[0].parent.name)
    return files, m.group(1) if m else None


def find_level_checkpoints(root: Path) -> tuple[list[Path], str | None]:
    """The three level checkpoints in ``root``: Occam's ``chkpnt<it>_langfeat_1/2/3.pth`` (the
    latest iteration all three have), or the latest ``chkpnt<it>.pth`` of each of the run folders
    ``<scene>_1/2/3`` (LangSplat's ``output/``; LangSplatV2 names them ``<scene>_<index>_1/2/3``)."""
    root = require_dir(root, "checkpoint folder")
    occam: dict[int, dict[int, Path]] = {}
    runs: dict[str, dict[int, Path]] = {}
    for entry in root.iterdir():
        if (m := _OCCAM.match(entry.name)) and entry.is_file():
            occam.setdefault(int(m.group(1)), {})[int(m.group(2))] = entry
        elif (m := _RUN.match(entry.name)) and entry.is_dir():
            runs.setdefault(m.group(1), {})[int(m.group(2))] = entry
    complete = sorted(it for it, d in occam.items() if len(d) == 3)
    scenes = sorted(s for s, d in runs.items() if len(d) == 3)
    if complete and scenes:
        raise GenlsError(
            f"{root}: holds both Occam's LGS level files and run folders {scenes[0]}_1/2/3: pass the files"
        )
    if complete:
        return [occam[complete[-1]][i] for i in (1, 2, 3)], root.name
    if len(scenes) > 1:
        raise GenlsError(
            f"{root}: holds the runs of several scenes ({', '.join(scenes[:4])}): pass one, "
            f"e.g. {root / scenes[0]} for {scenes[0]}_1/2/3"
        )
    if not scenes:
        raise GenlsError(
            f"{root}: no level checkpoints: neither run folders <scene>_1, _2, _3 (LangSplat, LangSplatV2) "
            "nor chkpnt<iteration>_langfeat_1/2/3.pth (Occam's LGS)"
        )
    return [_latest(runs[scenes[0]][i]) for i in (1, 2, 3)], scenes[0]


def _latest(run: Path) -> Path:
    found = [(int(m.group(1)), f) for f in run.iterdir() if (m := _CHKPNT.match(f.name)) and f.is_file()]
    if not found:
        raise GenlsError(f"{run}: no chkpnt<iteration>.pth in the run folder")
    return max(found)[1]


# ----------------------------------------------------------------------------- the three sources


def _plain_scene(req: ImportRequest, p: Path, log) -> dict:
    """An RGB-only checkpoint or a 3DGS PLY as a genls scene PLY (no latents, no comments)."""
    from genls_cli.output_guard import check_outputs

    if p.suffix.lower() == ".ply":
        src, source, iteration = read_ply(p), "3dgs-ply", None
        if src.lang:
            raise GenlsError(f"{p}: already a genls language field; nothing to import")
    else:
        lc = read_capture(p, load_torch_file(p), str(req.source), req.topk)
        if lc.kind != "rgb":
            raise GenlsError(
                f"{p}: a {lc.kind} checkpoint of one level; give the three levels s, m, l (runs 1, 2, 3) "
                "or their folder"
            )
        src, source, iteration = lc.cloud, "rgb-checkpoint", lc.iteration
        _say_active_sh(lc, log)
    _refuse_language_flags(req, "a plain scene")
    check_outputs(files=[req.output], reads=[p])
    cloud = GaussianCloud(src.means, src.sh, src.opacity_logits, src.log_scales, src.quats)
    write_ply(req.output, cloud)
    log(f"wrote {req.output}: {cloud.num} Gaussians, SH degree {cloud.sh_degree}, no language")
    return {"source": source, "output": str(req.output), "gaussians": cloud.num, "levels": [], "iteration": iteration}


def _import_langsplat(req: ImportRequest, levels: list[LevelCheckpoint], scene: str | None, log) -> dict:
    from genls_cli.formats.atomic import StagedFiles
    from genls_cli.migrate.langsplat_ae import convert_langsplat_autoencoder, find_langsplat_autoencoder
    from genls_cli.models.autoencoder import save_autoencoder
    from genls_cli.output_guard import check_outputs

    if req.autoencoder is None:
        raise GenlsError(
            f"{levels[0].path}: LangSplat's 3-d latents decode only with its own autoencoder: pass "
            "--autoencoder autoencoder/ckpt/<scene>/best_ckpt.pth"
        )
    if req.ae is not None:
        raise GenlsError("--ae: a LangSplat field is decoded by its own autoencoder (--autoencoder), not a genls one")
    _same_geometry(levels)
    ae_file = find_langsplat_autoencoder(Path(req.autoencoder), scene)
    model = convert_langsplat_autoencoder(ae_file, load_torch_file(ae_file, "LangSplat autoencoder"))
    k = levels[0].latents.shape[1]
    if model.latent_dim != k:
        raise GenlsError(f"{ae_file}: a {model.latent_dim}-d latent, but {levels[0].path} holds {k}-d latents")
    ae_out = req.default_ae_out()
    check_outputs(files=[req.output, ae_out], reads=[lc.path for lc in levels] + [ae_file])
    base = levels[0].cloud
    meta_ae = {"source": "langsplat", "imported_from": ae_file.name, "note": "LangSplat's autoencoder, converted"}
    with StagedFiles() as staged:
        sha = save_autoencoder(staged.path(ae_out, ".safetensors"), model, meta_ae)
        lang = {lv: lc.latents for lv, lc in zip(LEVELS, levels)}
        cloud = GaussianCloud(
            base.means, base.sh, base.opacity_logits, base.log_scales, base.quats, lang, _meta("langsplat", sha, levels)
        )
        write_ply(staged.path(req.output), cloud)
        staged.commit()
    log(f"wrote {req.output} ({cloud.num} Gaussians, {k}-d latents) and its autoencoder {ae_out}")
    return _report("langsplat", req, cloud, levels, ae_out, sha, None)


def _import_features(req: ImportRequest, levels: list[LevelCheckpoint], log) -> dict:
    from genls_cli.ae.fidelity import MAX_ROWS, measure_fidelity
    from genls_cli.models.ae_file import read_feature_stats
    from genls_cli.models.autoencoder import load_autoencoder
    from genls_cli.output_guard import check_outputs

    kind, first = levels[0].kind, levels[0]
    if req.ae is None:
        raise GenlsError(
            f"{first.path}: holds {first.features.dim}-d features ({kind}); a genls field stores k-d latents: "
            "pass --ae AE.safetensors (from genls ae-pretrain) to compress them (512-d latents would make "
            "6 KB rows and a 40 KB PLY header, past the 10 KB 3DGS viewers read)"
        )
    _refuse_language_flags(req, f"a {kind} import", ae_ok=True)
    check_outputs(files=[req.output], reads=[lc.path for lc in levels] + [req.ae])
    model, meta = load_autoencoder(req.ae, device=req.device)
    for lc in levels:
        if lc.features.dim != model.in_dim:
            raise GenlsError(
                f"{req.ae}: encodes {model.in_dim}-d features but {lc.path} holds {lc.features.dim}-d ones"
            )
    if kind == "langsplatv2":
        _same_geometry(levels)
        base, index = levels[0].cloud, [np.arange(first.cloud.num)] * 3
    else:
        base, index = union_of_levels(levels)
    fidelity = measure_fidelity(
        model,
        {lv: fidelity_sample(lc.features, MAX_ROWS) for lv, lc in zip(LEVELS, levels)},
        read_feature_stats(req.ae),
    )
    for level, f in fidelity["levels"].items():
        kept = "" if f["neighbours_kept"] is None else f", {f['neighbours_kept']:.0%} of nearest neighbours kept"
        log(f"level {level}: the autoencoder's reconstruction cosine {f['cosine']:.3f}{kept}")
    if fidelity["message"]:
        log(f"warning: {fidelity['message']}")
    lang = {}
    for level, lc, idx in zip(LEVELS, levels, index):
        lang[level] = np.zeros((base.num, model.latent_dim), np.float32)
        lang[level][idx] = compress(model, lc.features, req.device)
    sha = meta["weights_sha256"]
    cloud = GaussianCloud(
        base.means, base.sh, base.opacity_logits, base.log_scales, base.quats, lang, _meta(kind, sha, levels, fidelity)
    )
    write_ply(req.output, cloud)
    log(f"wrote {req.output}: {cloud.num} Gaussians, {model.latent_dim}-d latents of {req.ae}")
    return _report(kind, req, cloud, levels, Path(req.ae), sha, fidelity)


def _say_active_sh(lc: LevelCheckpoint, log) -> None:
    if lc.active_sh is not None and lc.active_sh < lc.cloud.sh_degree:
        log(
            f"warning: {lc.path}: rendered with SH degree {lc.active_sh} of the {lc.cloud.sh_degree} stored; genls "
            "renders every stored coefficient (a checkpoint from before 3DGS raised the degree to its maximum)"
        )


def _refuse_language_flags(req: ImportRequest, what: str, ae_ok: bool = False) -> None:
    if req.autoencoder is not None:
        raise GenlsError(f"--autoencoder: LangSplat's autoencoder belongs to a LangSplat import, not {what}")
    if req.ae is not None and not ae_ok:
        raise GenlsError(f"--ae: {what} has no language to encode")
    if req.ae_out is not None:
        raise GenlsError(f"--ae-out: only a LangSplat import writes an autoencoder (its own, converted), not {what}")


# ----------------------------------------------------------------------------- levels into one field


def _same_geometry(levels: list[LevelCheckpoint]) -> None:
    """Refuse levels whose Gaussians are not bit-identical to level s's."""
    ref = levels[0]
    for level, lc in zip(LEVELS[1:], levels[1:]):
        if lc.cloud.num != ref.cloud.num or lc.cloud.sh.shape != ref.cloud.sh.shape:
            raise GenlsError(
                f"{lc.path}: level {level} holds {lc.cloud.num} Gaussians of {lc.cloud.sh.shape[1]} SH coefficients, "
                f"level s ({ref.path}) {ref.cloud.num} of {ref.cloud.sh.shape[1]}: the levels must be trained "
                "from one RGB checkpoint"
            )
        for name, theirs in _THEIR_NAMES.items():
            a, b = getattr(ref.cloud, name), getattr(lc.cloud, name)
            if a.tobytes() != b.tobytes():
                row = int(np.flatnonzero((a.view(np.uint32) != b.view(np.uint32)).reshape(len(a), -1).any(1))[0])
                raise GenlsError(
                    f"{lc.path}: level {level}'s geometry differs from level s's ({ref.path}) at Gaussian {row} "
                    f"({theirs}): the levels must be trained from one RGB checkpoint"
                )


def row_keys(cloud: GaussianCloud) -> np.ndarray:
    """(N,) byte strings identifying each Gaussian by its exact parameters and, among identical
    copies, by its rank (the k-th copy in one level matches the k-th in another)."""
    _, data = vertex_table(cloud)
    bits = np.ascontiguousarray(data).view(np.uint32)
    keys = bits.view(np.dtype((np.void, bits.shape[1] * 4))).ravel()
    _, inv = np.unique(keys, return_inverse=True)
    order = np.argsort(inv, kind="stable")
    starts = np.r_[0, np.flatnonzero(np.diff(inv[order])) + 1]
    rank = np.empty(len(inv), np.uint32)
    rank[order] = np.arange(len(inv)) - np.repeat(starts, np.diff(np.r_[starts, len(inv)]))
    full = np.ascontiguousarray(np.concatenate([bits, rank[:, None]], 1))
    return full.view(np.dtype((np.void, full.shape[1] * 4))).ravel()


def union_of_levels(levels: list[LevelCheckpoint]) -> tuple[GaussianCloud, list[np.ndarray]]:
    """(the union of the levels' Gaussians, in order of first appearance; for each level the union
    row of each of its Gaussians). Occam's LGS prunes the Gaussians no view activates at a level
    from that level's checkpoint, so each level is a subset of one RGB model."""
    ref = levels[0]
    for lc in levels[1:]:
        if lc.cloud.sh.shape[1] != ref.cloud.sh.shape[1]:
            raise GenlsError(f"{lc.path}: SH degree {lc.cloud.sh_degree}, level s ({ref.path}) {ref.cloud.sh_degree}")
    keys = [row_keys(lc.cloud) for lc in levels]
    uniq, first, inv = np.unique(np.concatenate(keys), return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    pos = np.empty(len(uniq), np.int64)
    pos[order] = np.arange(len(uniq))
    index = np.split(pos[inv], np.cumsum([len(k) for k in keys])[:-1])
    counts = np.bincount(np.concatenate([np.unique(ix) for ix in index]), minlength=len(uniq))
    for level, lc, ix in zip(LEVELS, levels, index):
        shared = float((counts[ix] > 1).mean())
        if shared < MIN_SHARED:
            raise GenlsError(
                f"{lc.path}: only {shared:.0%} of level {level}'s Gaussians occur in another level: the levels "
                "must be pruned from one RGB model"
            )
    src = first[order]

    def take(name: str) -> np.ndarray:
        return np.concatenate([getattr(lc.cloud, name) for lc in levels])[src]

    cloud = GaussianCloud(take("means"), take("sh"), take("opacity_logits"), take("log_scales"), take("quats"))
    return cloud, index


def compress(model, features, device: str = "cpu") -> np.ndarray:
    """Latents (N, k) of the L2-normalised features; zero for a zero feature (no language)."""
    from genls_cli.models.autoencoder import encode

    n = features.num
    z = np.zeros((n, model.latent_dim), np.float32)
    for s in range(0, n, BATCH):
        e = min(n, s + BATCH)
        f = features.rows(s, e)
        norm = f.norm(dim=1)
        has = (norm > 0).numpy()
        if has.any():
            z[s:e][has] = encode(model, f[has] / norm[has, None], device=device, half=False).cpu().numpy()
    return z


def fidelity_sample(features, max_rows: int, seed: int = 0) -> np.ndarray:
    """(n, D) float32: the non-zero features of a seeded sample of at most ``max_rows`` rows
    (what :func:`genls_cli.ae.fidelity.measure_fidelity` measures the autoencoder on)."""
    n = features.num
    index = np.arange(n) if n <= max_rows else np.sort(np.random.default_rng(seed).choice(n, max_rows, replace=False))
    f = features.take(index).numpy()
    return f[np.any(f != 0, axis=1)]


def _meta(kind: str, sha: str, levels: list[LevelCheckpoint], fidelity: dict | None = None) -> dict[str, str]:
    """The field's ``comment genls`` entries, with ``fidelity``'s ones as fit-lang records them."""
    from genls_cli import __version__
    from genls_cli.ae.fidelity import fidelity_meta

    meta = fidelity_meta(fidelity) if fidelity is not None else {}
    return {
        **meta,
        "genls_version": __version__,
        "ae_sha256": sha,
        "imported_from": kind,
        "import_iterations": ",".join(str(lc.iteration) for lc in levels),
    }


def _report(kind, req, cloud: GaussianCloud, levels, ae_path: Path, sha: str, fidelity) -> dict:
    return {
        "source": kind,
        "output": str(req.output),
        "autoencoder": str(ae_path),
        "ae_sha256": sha,
        "gaussians": cloud.num,
        "levels": list(cloud.levels),
        "latent_dim": cloud.lang_dim,
        "with_language": {lv: int(np.any(cloud.lang[lv] != 0, axis=1).sum()) for lv in cloud.levels},
        "checkpoints": [
            {"level": lv, "path": str(lc.path), "iteration": lc.iteration, "gaussians": lc.cloud.num}
            for lv, lc in zip(LEVELS, levels)
        ],
        "fidelity": fidelity,
    }
