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
