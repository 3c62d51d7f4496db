"""Text queries of a language field (``genls query``) and the pieces eval and pca-viz reuse.

Library API::

    from genls_cli.query import load_field, encode_queries, relevancy_maps, render_field, decode_map
    field = load_field("scene_lang.ply", "ae.safetensors")          # sha256 and latent-size checks
    queries = encode_queries(clip, ["red teapot", "brown cup"])       # LERF relevancy (+ options)
    maps = relevancy_maps(field, camera, queries)                     # {level: (H, W, Q)}, 2D
    rel = gaussian_relevancy(field, queries)                          # {level: (N, Q)}, 3D
    doc = run_query(QueryRequest(ply, ae, ["red teapot"]))           # all of `genls query`

(``run_query`` and ``QueryRequest`` are in :mod:`genls_cli.query.request`; ``gaussian_relevancy`` in
:mod:`genls_cli.query.selection`.) See :mod:`genls_cli.query.relevancy` (the rule), :mod:`genls_cli.query.maps` (2D),
:mod:`genls_cli.query.selection` (3D, exact or through the cached low-rank features of
:mod:`genls_cli.query.cache`).
"""

from genls_cli.query.field import LangField, load_field, open_language_field
from genls_cli.query.relevancy import MIN_SUPPORT, Queries, clean_queries, encode_queries, queries_from_embeddings

_MAPS = ("RenderedField", "decode_map", "relevancy_maps", "render_field")


def __getattr__(name: str):
    """The 2D pieces (:mod:`genls_cli.query.maps`) import torch: loaded when first asked for, so
    that the 3D path (numpy) does not."""
    if name in _MAPS:
        from genls_cli.query import maps

        return getattr(maps, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "LangField",
    "load_field",
    "open_language_field",
    "MIN_SUPPORT",
    "RenderedField",
    "decode_map",
    "relevancy_maps",
    "render_field",
    "Queries",
    "clean_queries",
    "encode_queries",
    "queries_from_embeddings",
]
