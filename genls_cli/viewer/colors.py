"""The colour modes of the viewer, per displayed Gaussian, float32 RGB in [0, 1].

* ``rgb``: the PLY's SH DC colour;
* ``relevancy``: the current query's relevancy at its level, through the turbo colormap of
  ``genls query``'s heatmap PNGs (:func:`genls_cli.query.outputs.heatmap_rgb`, absolute scale:
  0 blue, 1 dark red); a Gaussian without a latent at that level has relevancy 0;
* ``selection``: the current query's selected Gaussians in their own colour, the others faded
  towards light grey (``FADE``: the share of grey) so the selection stands out on viser's white
  background while the scene stays recognisable;
* ``pca``: the language field's first three principal components as RGB
  (:func:`genls_cli.viz.pca.pca_colors`, decoded features, fitted on the displayed Gaussians).
"""

from __future__ import annotations

import numpy as np

MODES = ("rgb", "relevancy", "selection", "pca")
LABELS = {"rgb": "RGB", "relevancy": "Relevancy", "selection": "Selection", "pca": "PCA"}
FADE = 0.75
FADE_GREY = 0.8


def relevancy_colors(rel: np.ndarray) -> np.ndarray:
    """(n,) relevancy in [0, 1] -> (n, 3) the heatmap PNGs' colours."""
    from genls_cli.query.outputs import heatmap_rgb

    rel = np.asarray(rel, np.float32).reshape(1, -1)
    return heatmap_rgb(rel)[0].astype(np.float32) / 255.0


def selection_colors(rgb: np.ndarray, selected: np.ndarray) -> np.ndarray:
    """(n, 3) colours, (n,) bool -> the selected in their colour, the rest faded to grey."""
    rgb = np.asarray(rgb, np.float32)
    faded = (1.0 - FADE) * rgb + FADE * FADE_GREY
    return np.where(np.asarray(selected, bool)[:, None], rgb, faded).astype(np.float32)


def pca_colors(latents, ae, seed: int = 0) -> np.ndarray:
    """(n, k) latents of the displayed Gaussians -> (n, 3) PCA colours of their decoded features."""
    import torch

    from genls_cli.viz.pca import pca_colors as fit_and_color

    with torch.no_grad():
        col, _, _ = fit_and_color(latents, "decoded", ae, sample=max(int(latents.shape[0]), 2), seed=seed)
    return col.cpu().numpy().astype(np.float32)
