"""The state behind the viewer's GUI, usable without a browser (the tests drive it directly).

A query runs over ALL Gaussians of the field with ``genls query``'s 3D path (the query package's
feature cache, relevancy and selection: docs/design.md "Relevancy and queries"); only the
colours are computed for the displayed subsample. An export writes exactly what
``genls query PLY TEXTS... --threshold T --levels L -o OUT.ply --json`` writes.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from dataclasses import field as dc_field
from pathlib import Path

import numpy as np

from genls_cli.errors import GenlsError
from genls_cli.formats.ply import GaussianCloud
from genls_cli.lang_options import clean_text
from genls_cli.models.clip import DEFAULT_CLIP_MODEL, DEFAULT_CLIP_PRETRAINED
from genls_cli.viewer import colors as col
from genls_cli.viewer.display import DEFAULT_MAX_SPLATS, Splats, splats

AUTO = "auto"


def parse_texts(text: str) -> list[str]:
    """'red teapot, brown cup' -> ['red teapot', 'brown cup'] (white space collapsed, empty
    items dropped)."""
    return [clean_text(t) for t in str(text).split(",") if t.strip()]


@dataclass
class QueryResult:
    queries: object  # genls_cli.query.Queries
    levels: tuple[str, ...]  # the levels queried (all of the field's for "auto")
    threshold: float
    rel: dict  # {level: (N, Q) float32 array}, every Gaussian
    selections: list  # genls_cli.query.selection.Selection per query
    seconds: float

    @property
    def texts(self) -> list[str]:
        return list(self.queries.texts)


@dataclass
class ViewSession:
    ply: Path
    cloud: GaussianCloud
    field: object | None = None  # LangField, when --ae was given
    clip: object | None = None  # the text-embedding store in front of CLIP, with the field
    max_splats: int = DEFAULT_MAX_SPLATS
    seed: int = 0
    compete: bool = False
    negatives: tuple[str, ...] = ()
    result: QueryResult | None = None
    _splats: Splats | None = None
    _cache: object | None = None
    _pca: dict = dc_field(default_factory=dict)

    @property
    def splats(self) -> Splats:
        if self._splats is None:
            self._splats = splats(self.cloud, self.max_splats, self.seed)
        return self._splats

    @property
    def can_query(self) -> bool:
        return self.field is not None and self.clip is not None

    @property
    def levels(self) -> tuple[str, ...]:
        return self.field.levels if self.field is not None else ()

    def cache_ready(self) -> bool:
        return self._cache is not None

    def ensure_cache(self):
        """The field's 3D feature cache over all its levels: built (minutes at 1M Gaussians on a
        CPU) or loaded the first time, then kept."""
        if self._cache is None:
            from genls_cli.query.cache import get_cache

            self._cache = get_cache(self.field, self.field.levels)
        return self._cache

    def query_levels(self, level: str) -> tuple[str, ...]:
        if level == AUTO:
            return self.field.levels
        return self.field.check_levels((level,))

    def query(self, text: str, level: str = AUTO, threshold: float = 0.5) -> QueryResult | None:
        """Run the comma-separated queries of ``text``; None (and no result kept) when it is empty."""
        from genls_cli.query import encode_queries
        from genls_cli.query.selection import gaussian_relevancy, select

        if not self.can_query:
            raise GenlsError("queries need a language field and its autoencoder: start genls view with --ae")
        if not 0.0 <= threshold <= 1.0:
            raise GenlsError(f"threshold {threshold}: expected a number in [0, 1]")
        texts = parse_texts(text)
        if not texts:
            self.result = None
            return None
        levels = self.query_levels(level)
        cache = self.ensure_cache()
        t = time.perf_counter()
        queries = encode_queries(self.clip, texts, negatives=self.negatives, compete=self.compete)
        rel = gaussian_relevancy(self.field, queries, levels, cache=cache, threshold=threshold)
        sels = select(rel, queries.texts, threshold)
        self.result = QueryResult(queries, levels, threshold, rel, sels, time.perf_counter() - t)
        return self.result

    # ------------------------------------------------------------------------------- colours

    def pca_level(self, current: int = 0) -> str:
        """PCA of the current query's level; with no query, the middle level of the field."""
        if self.result is not None and self.result.selections:
            return self.result.selections[min(current, len(self.result.selections) - 1)].level
        return self.levels[len(self.levels) // 2]

    def colors(self, mode: str, current: int = 0) -> np.ndarray:
        """(displayed, 3) float32 colours of ``mode`` (see :mod:`genls_cli.viewer.colors`) for the
        ``current``-th query; modes that need a query (or a field) fall back to RGB without one."""
        if mode not in col.MODES:
            raise GenlsError(f"colour mode {mode!r}: expected one of {', '.join(col.MODES)}")
        sp = self.splats
        if mode == "pca" and self.field is not None:
            lv = self.pca_level(current)
            if lv not in self._pca:
                import torch

                z = torch.from_numpy(np.array(self.field.latents(lv)[sp.index], np.float32)).to(self.field.device)
                self._pca[lv] = col.pca_colors(z, self.field.ae, self.seed)
            return self._pca[lv]
        if mode in ("relevancy", "selection") and self.result is not None and self.result.selections:
            qi = min(max(current, 0), len(self.result.selections) - 1)
            sel = self.result.selections[qi]
            if mode == "relevancy":
                return col.relevancy_colors(self.result.rel[sel.level][:, qi][sp.index])
            chosen = np.zeros(self.cloud.num, bool)
            chosen[sel.index] = True
            return col.selection_colors(sp.rgbs, chosen[sp.index])
        return sp.rgbs

    # ------------------------------------------------------------------------------- export

    def export(self, out_dir: Path) -> dict:
        """Write the current selection as ``genls query -o`` does (one PLY per query, named after
        the queries) and the query's JSON document beside it; returns {"json", "plys", "doc"}."""
        from genls_cli.formats.atomic import write_text_atomic
        from genls_cli.query.outputs import slug
        from genls_cli.query.selection import query_doc, write_selections

        r = self.result
        if r is None:
            raise GenlsError("nothing to export: type a query first")
        out_dir = Path(out_dir)
        if out_dir.exists() and not out_dir.is_dir():
            raise GenlsError(f"{out_dir}: exists and is not a directory")
        out_dir.mkdir(parents=True, exist_ok=True)
        base = slug(", ".join(r.texts))
        doc = query_doc(self.ply, r.queries, r.threshold, r.levels)
        doc["gaussians"] = write_selections(self.field, r.selections, out_dir / f"{base}.ply")
        path = out_dir / f"{base}.json"
        write_text_atomic(path, json.dumps(doc, indent=2) + "\n")
        return {"json": str(path), "plys": [g["output"] for g in doc["gaussians"] if g["output"]], "doc": doc}


def open_session(
    ply: Path,
    ae: Path | None = None,
    clip_model: str = DEFAULT_CLIP_MODEL,
    clip_pretrained: str | None = DEFAULT_CLIP_PRETRAINED,
    device: str = "cpu",
    max_splats: int = DEFAULT_MAX_SPLATS,
    seed: int = 0,
    compete: bool = False,
    negatives=(),
    force: bool = False,
    warn: Callable[[str], None] | None = None,
) -> ViewSession:
    """Load the PLY (any 3DGS PLY) and, with ``ae``, the language field (the query package's
    checks: latents present, latent size, autoencoder sha256) and the CLIP text tower."""
    from genls_cli.errors import require_file
    from genls_cli.formats.ply import read_ply

    require_file(ply, "PLY file")
    if ae is None:
        return ViewSession(Path(ply), read_ply(ply), max_splats=max_splats, seed=seed)
    require_file(ae, "autoencoder")
    from genls_cli.cache_root import text_store
    from genls_cli.models.clip import load_clip
    from genls_cli.query.field import open_language_field
    from genls_cli.query.relevancy import MapRules, text_encoder

    field = open_language_field(ply, ae, device=device, force=force, warn=warn)
    # the texts through genls query's text-embedding store: the same embedding of a text, so an
    # export is what genls query writes, bit for bit (docs/design.md, "Viewer")
    clip = text_encoder(
        clip_model,
        clip_pretrained,
        device,
        MapRules.of("genls"),
        text_store(),
        load_clip(clip_model, clip_pretrained, device=device),
    )
    return ViewSession(Path(ply), field.cloud, field, clip, max_splats, seed, compete, tuple(negatives or ()))
