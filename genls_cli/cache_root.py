"""Where genls keeps what it can rebuild: one root, one subfolder per kind.

The root is ``$GENLS_CACHE`` (default ``~/.cache/genls``). Each kind has a subfolder and may have
its own override variable: ``kernels`` (the op layer's compiled kernels), ``query``
(``$GENLS_QUERY_CACHE``: 3D feature caches, PLY sidecars, text embeddings) and ``points``
(``$GENLS_POINTS_CACHE``: triangulated start points). Standard library only, so every layer,
the op layer included, may import it.
"""

from __future__ import annotations

import os
from pathlib import Path


def cache_root() -> Path:
    """``$GENLS_CACHE``, else ``~/.cache/genls``."""
    return Path(os.environ.get("GENLS_CACHE") or Path.home() / ".cache" / "genls")


def cache_dir(kind: str, override: str | None = None) -> Path:
    """``$<override>`` when that variable is set and not empty, else ``cache_root() / kind``."""
    if override and os.environ.get(override):
        return Path(os.environ[override])
    return cache_root() / kind


def query_cache() -> Path:
    """genls query's folder: ``$GENLS_QUERY_CACHE``, else ``cache_root() / "query"``. It holds the
    3D feature caches (:mod:`genls_cli.query.cache`), :func:`sidecar_store` and :func:`text_store`."""
    return cache_dir("query", "GENLS_QUERY_CACHE")


def text_store() -> Path:
    """The text-embedding store (:mod:`genls_cli.query.textcache`) that genls query, pca-viz's
    query views and the viewer share, so that a text has one embedding everywhere."""
    return query_cache() / "text"


def sidecar_store() -> Path:
    """The memory-mapped PLY sidecars (:mod:`genls_cli.formats.sidecar`) of genls query's 3D path."""
    return query_cache() / "ply"
