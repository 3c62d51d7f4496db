"""The Gaussian tuples LangSplat, LangSplatV2 and Occam's LGS save (docs/design.md, "Importing
LangSplat-family results"), read into genls arrays with every shape checked first.

A checkpoint is ``(capture, iteration)``; the capture is the 3DGS tuple (sh degree, xyz (N, 3),
f_dc (N, 1, 3), f_rest (N, K-1, 3), log scales (N, 3), rotations (N, 4), opacity logits (N, 1),
..., max radii, gradient accumulators, optimizer state, spatial lr scale) with the language part
after the opacity: nothing (12 items: RGB only), one tensor (13: LangSplat's (N, 3) latents or
Occam's (N, 512) features) or two (14: LangSplatV2's logits and codebooks).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from genls_cli.errors import GenlsError
from genls_cli.formats.ply import GaussianCloud, check_cloud_values
from genls_cli.migrate.import_request import LATENT_MAX

LENGTHS = {12: "rgb", 13: "one language tensor", 14: "langsplatv2"}
_SH_COEFFS = (1, 4, 9, 16)


@dataclass
class Features:
    """A level's 512-d features, made a block of rows at a time (:meth:`rows`): Occam's stored
    tensor, or LangSplatV2's top-k softmax codes times its codebooks."""

    path: Path
    num: int
    dim: int
    stored: object = None  # torch (N, D) tensor (Occam)
    logits: object = None  # torch (N, L*C) (LangSplatV2)
    codebooks: object = None  # torch (L, C, D)
    topk: int = 4

    def rows(self, start: int, stop: int):
        """(stop - start, dim) float32 torch features; a non-finite value is a GenlsError."""
        return self.take(slice(start, stop), start)

    def take(self, index, first: int = 0):
        """The float32 torch features of the rows ``index`` (a slice from row ``first``, or an
        integer array), checked finite."""
        import torch

        if self.stored is not None:
            f = self.stored[index].detach().to(torch.float32)
        else:
            f = codebook_features(self.logits[index].detach(), self.codebooks.detach(), self.topk)
        bad = ~torch.isfinite(f).all(dim=1)
        if bad.any():
            i = int(bad.nonzero()[0, 0])
            row = first + i if isinstance(index, slice) else int(index[i])
            raise GenlsError(f"{self.path}: Gaussian {row}: its language feature is not finite")
        return f


def codebook_features(logits, codebooks, topk: int):
    """LangSplatV2's feature of each Gaussian (utils/vq_utils.py and gaussian_model.py there):
    per codebook layer i, the softmax of that layer's C logits, all but its ``topk`` largest set
    to zero and the rest divided by their sum (+ 1e-10); the feature is the sum over layers of
    those weights times the layer's (C, D) codebook. float32 in, (n, D) float32 out."""
    import torch

    layers, size, _ = codebooks.shape
    out = None
    for i in range(layers):
        p = torch.softmax(logits[:, i * size : (i + 1) * size].to(torch.float32), dim=1)
        keep = torch.zeros_like(p, dtype=torch.bool).scatter_(1, torch.topk(p, topk, dim=1).indices, True)
        w = torch.where(keep, p, torch.zeros_like(p))
        w = w / (w.sum(dim=1, keepdim=True) + 1e-10)
        part = w @ codebooks[i].to(torch.float32)
        out = part if out is None else out + part
    return out


@dataclass
class LevelCheckpoint:
    """One level's checkpoint: its geometry (a GaussianCloud without latents), what it is
    (``rgb``, ``langsplat``, ``occam``, ``langsplatv2``) and its language part."""

    path: Path
    kind: str
    iteration: int | None
    cloud: GaussianCloud
    active_sh: int | None = None  # the SH degree the project rendered with (item 0)
    latents: np.ndarray | None = None  # (N, k) LangSplat latents, as stored
    features: Features | None = None  # 512-d sources


def read_capture(p: Path, obj, source: str = "auto", topk: int = 4) -> LevelCheckpoint:
    """The checkpoint object ``obj`` loaded from ``p`` (:func:`~genls_cli.migrate.torch_ckpt.
    load_torch_file`) as a :class:`LevelCheckpoint`; ``source`` (one of import_request.SOURCES) says what the
    13- and 14-item tuples are, ``auto`` tells LangSplat from Occam by the language width."""
    cap, iteration = _unwrap(p, obj)
    n_items = len(cap)
    if n_items not in LENGTHS:
        raise GenlsError(
            f"{p}: a capture tuple of {n_items} items; LangSplat-family checkpoints hold 12 (RGB only), "
            "13 (LangSplat, Occam's LGS) or 14 (LangSplatV2)"
        )
    if source == "langsplatv2" and n_items == 13 or source in ("langsplat", "occam") and n_items == 14:
        raise GenlsError(f"{p}: a {n_items}-item capture tuple, not a {source} language checkpoint (--from {source})")
    cloud = _geometry(p, cap)
    n = cloud.num
    active = cap[0] if isinstance(cap[0], int) and not isinstance(cap[0], bool) else None
    if n_items == 12:
        return LevelCheckpoint(p, "rgb", iteration, cloud, active)
    if n_items == 14:
        logits, books = _tensor(p, cap, 7, "language logits"), _tensor(p, cap, 8, "codebooks")
        if logits.ndim != 2 or logits.shape[0] != n or books.ndim != 3:
            raise GenlsError(
                f"{p}: LangSplatV2 logits {tuple(logits.shape)} and codebooks {tuple(books.shape)}: expected "
                f"({n}, layers x codebook size) and (layers, codebook size, feature width)"
            )
        layers, size, dim = books.shape
        if layers * size != logits.shape[1] or size < 1 or dim < 1:
            raise GenlsError(
                f"{p}: {logits.shape[1]} logits per Gaussian do not fit codebooks of {layers} layers x {size} entries"
            )
        if not 1 <= topk <= size:
            raise GenlsError(f"--topk {topk}: must be between 1 and the codebook size {size} of {p}")
        feats = Features(p, n, int(dim), logits=logits, codebooks=books, topk=topk)
        return LevelCheckpoint(p, "langsplatv2", iteration, cloud, active, features=feats)
    lang = _tensor(p, cap, 7, "language feature")
    if lang.ndim != 2 or lang.shape[0] != n or lang.shape[1] < 1:
        raise GenlsError(f"{p}: language feature of shape {tuple(lang.shape)}; expected ({n}, width)")
    width = int(lang.shape[1])
    kind = source if source != "auto" else ("langsplat" if width <= LATENT_MAX else "occam")
    if kind == "langsplat":
        z = np.array(lang.detach().float().numpy(), np.float32)
        if not np.isfinite(z).all():
            row = int(np.flatnonzero(~np.isfinite(z).all(1))[0])
            raise GenlsError(f"{p}: Gaussian {row}: its language latent is not finite")
        return LevelCheckpoint(p, "langsplat", iteration, cloud, active, latents=z)
    return LevelCheckpoint(p, "occam", iteration, cloud, active, features=Features(p, n, width, stored=lang))


def _unwrap(p: Path, obj) -> tuple[tuple, int | None]:
    """(capture, iteration) of a ``torch.save((capture, iteration))`` object."""
    if isinstance(obj, (tuple, list)) and len(obj) == 2 and isinstance(obj[0], (tuple, list)):
        it = obj[1]
        return tuple(obj[0]), int(it) if isinstance(it, int) and not isinstance(it, bool) else None
    what = f"a {type(obj).__name__}" + (f" of {len(obj)} items" if isinstance(obj, (tuple, list, dict)) else "")
    raise GenlsError(
        f"{p}: {what}, not a LangSplat-family checkpoint ((capture tuple, iteration), as their train.py saves it)"
    )


def _tensor(p: Path, cap: tuple, i: int, name: str):
    import torch

    t = cap[i]
    if not isinstance(t, torch.Tensor) or not t.is_floating_point():
        kind = f"a {t.dtype} tensor" if isinstance(t, torch.Tensor) else f"a {type(t).__name__}"
        raise GenlsError(f"{p}: item {i} of the capture tuple ({name}) is {kind}, expected a float tensor")
    return t


def _geometry(p: Path, cap: tuple) -> GaussianCloud:
    """Items 1-6 as a GaussianCloud (float32 copies, values as stored), shapes checked first."""
    names = ("xyz", "f_dc", "f_rest", "log scales", "rotations", "opacity logits")
    xyz, dc, rest, scales, rots, opac = (_tensor(p, cap, i + 1, names[i]) for i in range(6))
    n = int(xyz.shape[0]) if xyz.ndim == 2 else -1
    want = {
        "xyz": (xyz, xyz.ndim == 2 and xyz.shape[1] == 3, "(N, 3)"),
        "f_dc": (dc, tuple(dc.shape) == (n, 1, 3), f"({n}, 1, 3)"),
        "f_rest": (
            rest,
            rest.ndim == 3 and rest.shape[0] == n and rest.shape[2] == 3 and rest.shape[1] + 1 in _SH_COEFFS,
            f"({n}, 0/3/8/15, 3)",
        ),
        "log scales": (scales, tuple(scales.shape) == (n, 3), f"({n}, 3)"),
        "rotations": (rots, tuple(rots.shape) == (n, 4), f"({n}, 4)"),
        "opacity logits": (opac, tuple(opac.shape) in ((n, 1), (n,)), f"({n}, 1)"),
    }
    for name, (t, ok, shape) in want.items():
        if not ok:
            raise GenlsError(f"{p}: {name} of shape {tuple(t.shape)}; expected {shape}")
    if n < 1:
        raise GenlsError(f"{p}: the checkpoint holds no Gaussians")

    def arr(t) -> np.ndarray:
        return np.array(t.detach().float().numpy(), np.float32)

    cloud = GaussianCloud(
        means=arr(xyz),
        sh=np.concatenate([arr(dc), arr(rest)], axis=1),
        opacity_logits=arr(opac).reshape(n),
        log_scales=arr(scales),
        quats=arr(rots),
    )
    check_cloud_values(p, cloud)
    return cloud
