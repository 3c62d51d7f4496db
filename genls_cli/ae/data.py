"""Feature rows of many scenes, streamed for autoencoder training.

A scene is a directory of per-image feature files: genls ``<stem>.npz`` (``features`` (M, D)
float16) or LangSplat ``<stem>_f.npy`` (M, D) float32, given as the scene root or its
``language_features/`` folder. Scanning reads only the array headers (checked against the files'
sizes before anything is allocated: :mod:`genls_cli.formats.arrays`); rows are read file by file
when needed, so any number of scenes can be used without holding them in memory.

Every row is used as stored: nothing is de-duplicated (LangSplat's ``default`` level repeats the
masks of s/m/l, and it trains on all four levels, as genls does). Rows are re-normalised to unit
length on reading (they are unit vectors already up to float16 rounding). A NaN/inf row, an
all-zero row, a width other than the expected one, an unreadable file or a scene without feature
files is an error naming the file, never skipped.

Held-out scenes (:func:`split_scenes`) cannot leak into training: ``--val-scenes`` takes several
scenes after one flag (a comma list, or a quoted glob that genls expands), a training scene that
is a held-out one or lies in the same parent folder as one is refused unless asked for (that is
what ``train/* --val-scenes val/*`` unquoted looks like once the shell has expanded it: every
held-out scene but the first becomes a training scene), and every scene is named in reports by
the shortest suffix of its path that no other scene of the run shares (:func:`label_scenes`).

Memory bound of :func:`shuffled_batches`: the shuffle pool holds at most ``buffer_rows`` rows plus
one file (float16, so 1 KiB per 512-d row) and a shuffled copy of it while it is being drawn from.
"""

from __future__ import annotations

import glob
import os
import zlib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from genls_cli.errors import GenlsError, require_dir
from genls_cli.formats.arrays import load_npy, load_npz, npy_file_header, npz_headers
from genls_cli.formats.features import FEATURE_DIR, FILE_ARRAYS


@dataclass(frozen=True)
class FeatureFile:
    path: Path
    kind: str  # "npz" (genls) or "langsplat" (<stem>_f.npy)
    rows: int
    width: int


@dataclass
class Scene:
    name: str
    path: Path
    files: list[FeatureFile] = field(default_factory=list)

    @property
    def rows(self) -> int:
        return sum(f.rows for f in self.files)

    @property
    def root(self) -> Path:
        """The scene folder (``path`` without a trailing language_features/), resolved."""
        p = self.path.resolve()
        return p.parent if p.name == FEATURE_DIR else p

    def summary(self) -> dict:
        kinds = sorted({f.kind for f in self.files})
        return {
            "name": self.name,
            "path": str(self.path),
            "files": len(self.files),
            "features": self.rows,
            "format": kinds[0] if len(kinds) == 1 else kinds,
        }


def scan_scene(path: str | Path, feature_dim: int = 512) -> Scene:
    """Index one scene's feature files from their headers; checks width and readability."""
    root = require_dir(path, "feature directory")
    d = root / FEATURE_DIR if (root / FEATURE_DIR).is_dir() else root
    name = d.parent.name if d.name == FEATURE_DIR else d.name
    npz = sorted(d.glob("*.npz"))
    npy = sorted(d.glob("*_f.npy"))
    if npz and npy:
        raise GenlsError(
            f"{d}: holds both genls .npz and LangSplat _f.npy feature files; "
            "keep one kind per scene (nothing is de-duplicated)"
        )
    if not npz and not npy:
        nested = sum(1 for c in d.iterdir() if c.is_dir() and (c / FEATURE_DIR).is_dir())
        hint = f"; it holds {nested} scene folders: pass each scene, e.g. {d}/*/" if nested else ""
        raise GenlsError(f"{d}: no feature files (expected genls <stem>.npz or LangSplat <stem>_f.npy){hint}")
    files = [_scan_npz(p) for p in npz] if npz else [_scan_npy(p) for p in npy]
    for f in files:
        if f.width != feature_dim:
            raise GenlsError(
                f"{f.path}: features have width {f.width}, expected {feature_dim} (CLIP ViT-B/16; see --feature-dim)"
            )
    scene = Scene(name=name or str(d), path=d, files=[f for f in files if f.rows > 0])
    if scene.rows == 0:
        raise GenlsError(
            f"{d}: feature files hold no feature rows (preprocess kept no SAM masks in any "
            "image: see its per-level mask counts)"
        )
    return scene


def _scan_npz(p: Path) -> FeatureFile:
    heads = npz_headers(p, FILE_ARRAYS)
    return FeatureFile(p, "npz", *heads["features"].shape)


def _scan_npy(p: Path) -> FeatureFile:
    return FeatureFile(p, "langsplat", *npy_file_header(p, FILE_ARRAYS["features"], "features").shape)


def scan_scenes(paths: Sequence[str | Path], feature_dim: int = 512, what: str = "training") -> list[Scene]:
    """Scan every scene; a scene given twice is an error. Scenes are labelled (:func:`label_scenes`)."""
    scenes, seen = [], {}
    for p in paths:
        scene = scan_scene(p, feature_dim)
        key = scene.path.resolve()
        if key in seen:
            raise GenlsError(
                f"{p}: {what} scene given twice (also as {seen[key]}); genls does not de-duplicate silently"
            )
        seen[key] = p
        scenes.append(scene)
    label_scenes(scenes)
    return scenes


def label_scenes(scenes: Sequence[Scene]) -> None:
    """Name each scene by the shortest suffix of its resolved folder path that no other scene's
    path ends in (``scene000``; ``a/scene000`` and ``b/scene000`` when two folders share a name).
    Distinct paths give distinct labels: two equal labels would be equal suffixes of one length."""
    parts = [s.root.parts for s in scenes]
    for s, mine in zip(scenes, parts):
        others = [p for p in parts if p is not mine]
        for n in range(1, len(mine) + 1):
            if all(p[-n:] != mine[-n:] for p in others):
                break
        s.name = "/".join(mine[-n:]).replace("//", "/")


GLOB_CHARS = "*?["


def expand_scene_args(values: Sequence[str | Path], flag: str = "--val-scenes") -> list[Path]:
    """Scene folders from flag values: each value a folder, a comma list of folders, or a glob
    (quoted, so the shell leaves it to genls), expanded to the folders it matches, sorted. An
    existing path is taken as it is, commas or glob characters in its name included."""
    out: list[Path] = []
    for value in values:
        value = str(value)
        items = [value] if Path(value).exists() else [v.strip() for v in value.split(",")]
        for item in items:
            if not item:
                raise GenlsError(f"{flag} {value!r}: an empty entry in the comma list")
            if any(c in item for c in GLOB_CHARS) and not Path(item).exists():
                hits = [Path(h) for h in sorted(glob.glob(os.path.expanduser(item))) if Path(h).is_dir()]
                if not hits:
                    raise GenlsError(f"{flag} {item}: the pattern matches no folder")
                out.extend(hits)
            else:
                out.append(Path(item))
    return out


def check_disjoint(train: Sequence[Scene], val: Sequence[Scene], allow_shared_parent: bool = False) -> None:
    """Held-out scenes are whole scenes that training never sees: no scene is both, and (unless
    ``allow_shared_parent``) no training scene lies in the folder that holds a held-out one."""
    train_paths = {s.root: s for s in train}
    for s in val:
        if s.root in train_paths:
            raise GenlsError(
                f"{s.path}: is both a training and a validation scene; held-out scenes must be left out of FEATURE_DIRS"
            )
    if allow_shared_parent:
        return
    val_parents = {s.root.parent: s for s in val}
    for t in train:
        v = val_parents.get(t.root.parent)
        if v is not None:
            given = t.path.parent if t.path.name == FEATURE_DIR else t.path
            raise GenlsError(
                f"{given}: training scene in {t.root.parent}, the folder of held-out scene {v.root.name} "
                f"(an unquoted --val-scenes glob trains on all held-out scenes but the first: quote it, "
                f"--val-scenes '{t.root.parent}/*', or give a comma list); if the scenes are separate, "
                "pass --allow-shared-parent"
            )


def split_scenes(
    train_paths: Sequence[str | Path],
    val_values: Sequence[str | Path],
    feature_dim: int = 512,
    allow_shared_parent: bool = False,
) -> tuple[list[Scene], list[Scene]]:
    """(training scenes, held-out scenes), scanned, checked and labelled across both lists."""
    val_paths = expand_scene_args(val_values)
    train = scan_scenes(train_paths, feature_dim, "training")
    val = scan_scenes(val_paths, feature_dim, "held-out")
    check_disjoint(train, val, allow_shared_parent)
    label_scenes([*train, *val])
    return train, val


def describe_split(train: Sequence[Scene], val: Sequence[Scene], limit: int = 20) -> list[str]:
    """Two stderr lines: the training and the held-out scene folders."""

    def listing(scenes: Sequence[Scene]) -> str:
        shown = ", ".join(str(s.root) for s in scenes[:limit])
        return shown + (f" … and {len(scenes) - limit} more" if len(scenes) > limit else "")

    lines = [f"training scenes ({len(train)}): {listing(train)}"]
    lines.append(f"held-out scenes ({len(val)}): {listing(val)}" if val else "held-out scenes: none")
    return lines


def read_rows(f: FeatureFile, feature_dim: int = 512) -> np.ndarray:
    """All rows of one file: (rows, D) float16, unit length. Bad rows are an error."""
    if f.kind == "npz":
        arr = load_npz(f.path, {"features": FILE_ARRAYS["features"]})["features"]
    else:
        arr = load_npy(f.path, FILE_ARRAYS["features"], "features")
    if arr.ndim != 2 or arr.shape != (f.rows, feature_dim):
        raise GenlsError(
            f"{f.path}: features have shape {arr.shape}, expected ({f.rows}, {feature_dim}) "
            "(file changed since it was scanned?)"
        )
    x = arr.astype(np.float32)
    finite = np.isfinite(x).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise GenlsError(f"{f.path}: {bad.size} feature row(s) contain NaN or inf (first: row {bad[0]})")
    norm = np.linalg.norm(x, axis=1)
    if (norm < 1e-6).any():
        bad = np.flatnonzero(norm < 1e-6)
        raise GenlsError(f"{f.path}: {bad.size} feature row(s) are all zeros (first: row {bad[0]})")
    return (x / norm[:, None]).astype(np.float16)


def partition(files: Sequence[FeatureFile], parts: int, seed: int) -> list[list[int]]:
    """Split file indices into ``parts`` shards of nearly equal row counts (largest file first,
    each to the lightest shard; ties in a seeded random order)."""
    rng = np.random.default_rng([seed, 4242])
    tie = rng.permutation(len(files))
    order = sorted(range(len(files)), key=lambda i: (-files[i].rows, tie[i]))
    shards: list[list[int]] = [[] for _ in range(parts)]
    load = [0] * parts
    for i in order:
        r = min(range(parts), key=lambda j: (load[j], j))
        shards[r].append(i)
        load[r] += files[i].rows
    return [sorted(s) for s in shards]


@dataclass(frozen=True)
class Share:
    """A validation share of a file's rows (``ae-pretrain`` without held-out scenes): each file
    holds out floor(rows * share + u) rows, u uniform in [0, 1) and the rows drawn at random, both
    seeded by ``seed``, the file's path and its row count, so every process and every epoch
    splits a file the same way and the held-out count is right on average (docs/design.md,
    "The residual autoencoder")."""

    share: float
    seed: int

    def mask(self, f: FeatureFile) -> np.ndarray:
        """(rows,) bool: True for the rows of ``f`` held out."""
        rng = np.random.default_rng([self.seed, 9191, f.rows, zlib.crc32(str(f.path).encode())])
        n = min(f.rows, int(f.rows * self.share + rng.random()))
        out = np.zeros(f.rows, bool)
        out[rng.permutation(f.rows)[:n]] = True
        return out


class RowSource:
    """Rows of a list of files, read on demand; held in memory when they fit in ``cache_rows``.
    With ``share``, only the rows it holds out (``held=True``) or only the others."""

    def __init__(
        self,
        files: Sequence[FeatureFile],
        feature_dim: int,
        cache_rows: int,
        share: Share | None = None,
        held: bool = False,
    ) -> None:
        self.files = list(files)
        self.feature_dim = feature_dim
        self.cached = sum(f.rows for f in self.files) <= cache_rows
        self._cache: dict[int, np.ndarray] = {}
        self.share, self.held = share, held
        self._masks = [share.mask(f) == held for f in self.files] if share is not None else None
        self.rows = sum(self.file_rows(i) for i in range(len(self.files)))

    def other_part(self) -> RowSource:
        """The rows of the same files this source leaves out (its share's complement), with the
        same cache (the files are read once for both)."""
        other = RowSource(self.files, self.feature_dim, 0, self.share, not self.held)
        other.cached, other._cache = self.cached, self._cache
        return other

    def file_rows(self, i: int) -> int:
        """How many rows :meth:`load` gives of file ``i``."""
        return self.files[i].rows if self._masks is None else int(self._masks[i].sum())

    def validate(self, each: Callable[[np.ndarray], None] | None = None) -> None:
        """Read every file once (keeping it when cached): surfaces bad rows before training.
        ``each`` is given every file's rows, all of them whatever the share (e.g. to accumulate
        their moments in the same pass)."""
        for i in range(len(self.files)):
            rows = self._read(i)
            if each is not None:
                each(rows)

    def load(self, i: int) -> np.ndarray:
        rows = self._read(i)
        return rows if self._masks is None else rows[self._masks[i]]

    def _read(self, i: int) -> np.ndarray:
        if i in self._cache:
            return self._cache[i]
        rows = read_rows(self.files[i], self.feature_dim)
        if self.cached:
            self._cache[i] = rows
        return rows


def shuffled_batches(
    load: Callable[[int], np.ndarray],
    order: Sequence[int],
    batch: int,
    steps: int,
    buffer_rows: int,
    rng: np.random.Generator,
) -> Iterator[np.ndarray]:
    """Yield ``steps`` batches of ``batch`` rows drawn from the files in ``order``.

    Files are read in order into a pool of about ``buffer_rows`` rows; the pool is shuffled and
    cut into batches; the remainder (< one batch) starts the next pool. Rows beyond
    ``steps * batch`` are left for this epoch (a different set each epoch, as the order changes).
    """
    carry = None
    it = iter(order)
    emitted = 0
    exhausted = False
    while emitted < steps:
        parts = [] if carry is None else [carry]
        n = 0 if carry is None else len(carry)
        while n < buffer_rows:
            try:
                i = next(it)
            except StopIteration:
                exhausted = True
                break
            a = load(i)
            parts.append(a)
            n += len(a)
        if n < batch:
            return
        pool = np.concatenate(parts) if len(parts) > 1 else parts[0]
        pool = pool[rng.permutation(len(pool))]
        full = len(pool) // batch
        for b in range(full):
            if emitted == steps:
                return
            yield pool[b * batch : (b + 1) * batch]
            emitted += 1
        carry = pool[full * batch :]
        if exhausted and len(carry) < batch:
            return
