"""Latent-dimension ablation (``genls ae-ablate``): one autoencoder per k, held-out MSE/cosine vs k.

Beside every MLP the closed-form PCA autoencoder of the same k (:mod:`genls_cli.ae.linear`, from the
training moments computed once) is measured the same way: the linear baseline the MLP has to
beat. Both also get the label-free neighbours kept of :mod:`genls_cli.ae.fidelity` on a sample of
the held-out features.

Every k is trained on the same training scenes with the same settings and seed and measured on the
same held-out scenes (the best epoch's held-out metrics). Hidden layers narrower than k are
widened to k for that run (the default encoder ends in a 32-wide layer, which would otherwise cap
k = 64 and k = 128 at 32); the widths actually used are reported.

Knee rule: the knee is the smallest k whose held-out cosine is within ``eps`` (default 0.01) of
the best held-out cosine over all k, i.e. the point where more latent dimensions stop buying more
than ``eps`` of cosine. It is a saturation point, not a curvature estimate: it does not depend on
how the tested k are spaced.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from genls_cli.ae.config import TrainConfig
from genls_cli.ae.data import Scene
from genls_cli.errors import GenlsError
from genls_cli.formats.atomic import write_text_atomic
from genls_cli.formats.images import figure_pixels, write_png

if TYPE_CHECKING:
    from genls_cli.ae.distributed import Dist

CSV_FIELDS = (
    "latent_dim",
    "heldout_mse",
    "heldout_cosine",
    "heldout_loss",
    "heldout_neighbours_kept",
    "pca_heldout_mse",
    "pca_heldout_cosine",
    "pca_heldout_neighbours_kept",
    "train_mse",
    "train_cosine",
    "best_epoch",
    "epochs_run",
    "parameters",
    "encoder_dims",
    "decoder_dims",
    "knee",
    "checkpoint",
    "weights_sha256",
    "pca_checkpoint",
)


def knee(dims: Sequence[int], cosines: Sequence[float], eps: float = 0.01) -> int:
    """Smallest k whose cosine is within ``eps`` of the best cosine (see the module docstring)."""
    if not dims or len(dims) != len(cosines):
        raise ValueError("knee needs one cosine per dim")
    best = max(cosines)
    return min(k for k, c in zip(dims, cosines) if c >= best - eps)


def widen(widths: Sequence[int], k: int) -> tuple[int, ...]:
    return tuple(max(int(w), k) for w in widths)


def run_ablation(
    train: Sequence[Scene],
    val: Sequence[Scene],
    cfg: TrainConfig,
    dims: Sequence[int],
    out_dir: str | Path,
    dist: Dist | None = None,
    eps: float = 0.01,
    on_event: Callable[..., None] | None = None,
) -> dict[str, Any]:
    if not val:
        raise GenlsError("ae-ablate measures on held-out scenes: give at least one --val-scenes")
    if len(set(dims)) != len(dims):
        raise GenlsError(f"--dims {','.join(map(str, dims))}: a latent dim is listed twice")
    from genls_cli.ae.distributed import Dist
    from genls_cli.ae.linear import fit_pca, scene_moments
    from genls_cli.ae.train import train_autoencoder

    dist = dist or Dist()
    out = Path(out_dir)
    rows = []
    moments = scene_moments(train, cfg.feature_dim, dist)  # once for the PCA of every k
    held = heldout_sample(val, cfg.feature_dim)
    for k in sorted(dims):
        run_cfg = TrainConfig(
            **{
                **cfg.__dict__,
                "latent_dim": k,
                "encoder_dims": widen(cfg.encoder_dims, k),
                "decoder_dims": widen(cfg.decoder_dims, k),
            }
        )
        if on_event:
            on_event("ablation_dim", latent_dim=k)
        ckpt = out / f"ae_k{k}.safetensors"
        res = train_autoencoder(train, val, run_cfg, ckpt, dist=dist, on_event=on_event)
        pca_ckpt = out / f"pca_k{k}.safetensors"
        pca = fit_pca(train, val, run_cfg, pca_ckpt, dist=dist, moments=moments)
        from genls_cli.models.autoencoder import LanguageAutoencoder, load_autoencoder

        params = LanguageAutoencoder(
            run_cfg.feature_dim, k, run_cfg.encoder_dims, run_cfg.decoder_dims, run_cfg.norm, run_cfg.residual
        ).num_parameters()
        rows.append(
            {
                "latent_dim": k,
                "heldout_mse": res.heldout["mse"],
                "heldout_cosine": res.heldout["cosine"],
                "heldout_loss": res.heldout["loss"],
                "heldout_neighbours_kept": _kept(load_autoencoder(ckpt, dist.device)[0], held),
                "pca_heldout_mse": pca.heldout["mse"],
                "pca_heldout_cosine": pca.heldout["cosine"],
                "pca_heldout_neighbours_kept": _kept(load_autoencoder(pca_ckpt, dist.device)[0], held),
                "train_mse": res.train["mse"],
                "train_cosine": res.train["cosine"],
                "best_epoch": res.best_epoch,
                "epochs_run": res.epochs_run,
                "parameters": params,
                "encoder_dims": list(run_cfg.encoder_dims),
                "decoder_dims": list(run_cfg.decoder_dims),
                "checkpoint": str(ckpt),
                "weights_sha256": res.weights_sha256,
                "pca_checkpoint": str(pca_ckpt),
            }
        )
    k_knee = knee([r["latent_dim"] for r in rows], [r["heldout_cosine"] for r in rows], eps)
    for r in rows:
        r["knee"] = r["latent_dim"] == k_knee
    doc = {
        "knee": k_knee,
        "knee_rule": f"smallest k with held-out cosine >= best - {eps}",
        "knee_eps": eps,
        "heldout_scenes": [s.name for s in val],
        "training_scenes": [s.name for s in train],
        "heldout_paths": [str(s.root) for s in val],
        "training_paths": [str(s.root) for s in train],
        "training_features": sum(s.rows for s in train),
        "heldout_features": sum(s.rows for s in val),
        "rows": rows,
        "csv": str(out / "ablation.csv"),
        "plot": str(out / "ablation.png"),
        "json": str(out / "ablation.json"),
    }
    if dist.is_main:
        write_csv(rows, out / "ablation.csv")
        plot_ablation(rows, k_knee, out / "ablation.png", eps)
        write_text_atomic(out / "ablation.json", json.dumps(doc, indent=2) + "\n")
    dist.barrier()
    return doc


def heldout_sample(val: Sequence[Scene], feature_dim: int):
    """A seeded sample of at most fidelity.MAX_ROWS held-out rows (what neighbours kept is measured on)."""
    import numpy as np

    from genls_cli.ae.data import read_rows
    from genls_cli.ae.fidelity import MAX_ROWS

    x = np.concatenate([read_rows(f, feature_dim) for s in val for f in s.files]).astype(np.float32)
    if len(x) > MAX_ROWS:
        x = x[np.sort(np.random.default_rng(0).choice(len(x), MAX_ROWS, replace=False))]
    return x


def _kept(model, x) -> float | None:
    from genls_cli.ae.fidelity import measure_fidelity

    return measure_fidelity(model, {"all": x})["neighbours_kept"]


def write_csv(rows: Sequence[dict[str, Any]], path: str | Path) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_FIELDS, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (" ".join(map(str, r[k])) if isinstance(r[k], list) else r[k]) for k in CSV_FIELDS})
    write_text_atomic(path, buf.getvalue())


def plot_ablation(rows: Sequence[dict[str, Any]], k_knee: int, path: str | Path, eps: float) -> None:
    """Held-out MSE (log scale) and cosine against k (log2 axis), the knee marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ks = [r["latent_dim"] for r in rows]
    fig, (a_mse, a_cos) = plt.subplots(1, 2, figsize=(9, 3.6), constrained_layout=True)
    a_mse.plot(ks, [r["heldout_mse"] for r in rows], "o-", color="tab:red", label="MLP")
    a_mse.plot(ks, [r["pca_heldout_mse"] for r in rows], "s--", color="tab:gray", label="PCA (linear)")
    a_mse.set_yscale("log")
    a_mse.set_ylabel("held-out MSE")
    a_mse.legend(loc="upper right")
    a_cos.plot(ks, [r["heldout_cosine"] for r in rows], "o-", color="tab:blue", label="MLP")
    a_cos.plot(ks, [r["pca_heldout_cosine"] for r in rows], "s--", color="tab:gray", label="PCA (linear)")
    a_cos.set_ylabel("held-out cosine")
    for ax in (a_mse, a_cos):
        ax.set_xscale("log", base=2)
        ax.set_xticks(ks, [str(k) for k in ks])
        ax.set_xlabel("latent dim k")
        ax.axvline(k_knee, color="gray", ls="--", lw=1)
        ax.grid(alpha=0.3)
    kr = next(r for r in rows if r["latent_dim"] == k_knee)
    a_cos.plot(
        [k_knee], [kr["heldout_cosine"]], "*", ms=14, color="black", label=f"knee k={k_knee} (within {eps} of best)"
    )
    a_mse.plot([k_knee], [kr["heldout_mse"]], "*", ms=14, color="black")
    a_cos.legend(loc="lower right")
    fig.suptitle("Autoencoder latent-dimension ablation (held-out scenes)")
    write_png(path, figure_pixels(fig, 120))
    plt.close(fig)
