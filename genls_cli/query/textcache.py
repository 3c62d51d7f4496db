"""Text embeddings kept between ``genls query`` calls, so that a query whose texts were seen
before does not load CLIP at all.

Loading the text tower is most of a warm 3D query: ``import open_clip`` pulls in torchvision,
whose ops import ``torch._dynamo`` (about 1.5 s of a 2-core machine, more than the query), then
the weights. A shell pipeline runs the same text against many fields, so the embedding of each
text is stored as ``$GENLS_QUERY_CACHE/text/<key>.npy`` (see :func:`genls_cli.cache_root.text_store`),
keyed by sha256 of (text, CLIP model, weights identity, device type, precision, open_clip and
torch versions). The weights' identity is the OpenCLIP tag (immutable), or a local file's
resolved path, size, mtime and ctime, or "random" with the seed (random weights are seeded).
An entry that does not load as a finite float32 vector is ignored and rewritten.

A query with texts the store lacks encodes them with the stored numpy text tower of its CLIP
(:mod:`genls_cli.models.numpy_text`: no torch, a fraction of a second). Without one, it encodes
them in a child process (:meth:`CachedTextEncoder.prefetch`) while it opens its field: CLIP's
imports (torch, open_clip, torchvision) take about 3 s of one core, the field's sidecar and
grouping use the other. The child fills the store, says so on its stdout, and then writes the
text tower for the next queries (once per CLIP model; the query does not wait for that part);
the query reads the store, and if the child failed, loads CLIP itself, so errors are reported
as before.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import subprocess
import sys
from collections.abc import Callable, Iterator, Sequence
from importlib import metadata
from pathlib import Path

import numpy as np


def weights_identity(pretrained: str | None) -> str:
    if pretrained is None:
        return "random|seed0"
    if os.path.isfile(pretrained):
        st = os.stat(pretrained)
        return f"file|{Path(pretrained).resolve()}|{st.st_size}|{st.st_mtime_ns}|{st.st_ctime_ns}"
    return f"tag|{pretrained}"


def _version(name: str) -> str:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return "?"


class CachedTextEncoder:
    """``encode_text`` like :class:`genls_cli.models.clip.ClipEncoder`'s, from the store where
    every text is present, else through ``load()`` (called once, only on a miss)."""

    def __init__(
        self,
        load: Callable,
        model: str,
        pretrained: str | None,
        device: str,
        folder: Path | None,
        precision: str | None = None,
    ):
        self._load, self._clip = load, None
        self._args = {"model": model, "pretrained": pretrained, "device": str(device), "precision": precision}
        dev = str(device).split(":")[0]
        if precision in (None, "auto"):
            precision = "fp16" if dev == "cuda" else "fp32"  # load_clip's default
        self._ident = (
            f"{model}|{weights_identity(pretrained)}|{dev}|{precision}|"
            f"open_clip {_version('open_clip_torch')}|torch {_version('torch')}"
        )
        self.folder = folder
        self.loaded = False  # whether CLIP itself was loaded
        self._numpy_ok = dev == "cpu" and precision == "fp32"  # what the numpy text tower reproduces
        self._tower = None

    def _path(self, text: str, normalize_in: str) -> Path:
        key = f"{self._ident}|{normalize_in}|{text}"
        return self.folder / f"{hashlib.sha256(key.encode()).hexdigest()[:32]}.npy"

    def _get(self, text: str, normalize_in: str) -> np.ndarray | None:
        try:
            v = np.load(self._path(text, normalize_in), allow_pickle=False)
        except (OSError, ValueError, EOFError):
            return None
        return v if v.dtype == np.float32 and v.ndim == 1 and np.isfinite(v).all() else None

    def missing(self, texts: Sequence[str], normalize_in: str = "float32") -> list[str]:
        """The texts the store has no embedding of."""
        if self.folder is None:
            return list(texts)
        return [t for t in dict.fromkeys(texts) if self._get(t, normalize_in) is None]

    def encode_text(self, texts: Sequence[str], normalize_in: str = "float32") -> np.ndarray:
        rows = [self._get(t, normalize_in) for t in texts] if self.folder is not None else [None] * len(texts)
        miss = [i for i, r in enumerate(rows) if r is None]
        if miss:
            enc = self._encoder(normalize_in)
            new = np.asarray(enc.encode_text([texts[i] for i in miss], normalize_in), np.float32)
            for i, v in zip(miss, new):
                rows[i] = v
                self._put(texts[i], normalize_in, v)
        if len({len(r) for r in rows}) > 1:  # a stale entry of another width: start over
            self.folder, self._clip = None, self._clip or self._load()
            self.loaded = True
            return np.asarray(self._clip.encode_text(list(texts), normalize_in), np.float32)
        return np.stack(rows)

    def _encoder(self, normalize_in: str):
        """What encodes a missing text: CLIP once loaded, else the stored numpy text tower, else
        CLIP, loaded now (the child of :meth:`prefetch` then stores its text tower)."""
        if self._clip is None and self._tower_for(normalize_in) is not None:
            return self._tower
        if self._clip is None:
            self._clip, self.loaded = self._load(), True
        return self._clip

    def _tower_path(self) -> Path | None:
        if self.folder is None or not self._numpy_ok:
            return None
        return self.folder / "towers" / hashlib.sha256(self._ident.encode()).hexdigest()[:32]

    def _tower_for(self, normalize_in: str):
        """The stored numpy text tower where it can encode (it normalises in float32 only)."""
        return self.numpy_tower() if normalize_in == "float32" else None

    def numpy_tower(self):
        """The stored :class:`genls_cli.models.numpy_text.NumpyTextTower` of this CLIP, or None."""
        path = self._tower_path()
        if self._tower is None and path is not None and path.is_dir():
            from genls_cli.models.numpy_text import NumpyTextTower

            try:
                self._tower = NumpyTextTower.load(path)
            except (OSError, ValueError, KeyError, TypeError, ImportError):  # CLIP loads instead
                self._tower = None
        return self._tower

    def store_tower(self) -> None:
        """Write the loaded CLIP's text tower for the numpy encoder of later queries (where it is
        one that encoder reproduces: :func:`genls_cli.models.numpy_text.export_text_tower`)."""
        path = self._tower_path()
        if self._clip is None or path is None or self.numpy_tower() is not None:
            return  # (a damaged tower is written again)
        from genls_cli.models.numpy_text import export_text_tower

        try:
            export_text_tower(self._clip, path)
        except (OSError, ValueError, KeyError, TypeError, RuntimeError):
            pass  # an unwritable or unusual tower only costs loading CLIP next time

    @contextlib.contextmanager
    def prefetch(self, texts: Sequence[str], normalize_in: str = "float32") -> Iterator[None]:
        """Encode the ``texts`` the store lacks in a child process while the body runs; on exit
        wait until it has stored them (and stop it if the body raised), not for the text tower it
        goes on to write. Nothing runs when every text is stored,
        there is no store, or the stored numpy text tower encodes them (in a fraction of a
        second, in this process)."""
        todo = self.missing(texts, normalize_in)
        if not todo or self.folder is None or self._tower_for(normalize_in) is not None:
            yield
            return
        job = {**self._args, "folder": str(self.folder), "normalize_in": normalize_in, "texts": todo}
        root = str(Path(__file__).resolve().parents[2])  # the genls_cli package's parent, for the child's path
        env = {**os.environ, "PYTHONPATH": root + os.pathsep + os.environ.get("PYTHONPATH", "")}
        child = subprocess.Popen(
            [sys.executable, "-m", "genls_cli.query.textcache"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            env=env,
        )
        done = False
        try:
            child.stdin.write(json.dumps(job).encode())
            child.stdin.close()
            yield
            child.stdout.readline()  # "stored" once the embeddings are in the store (or EOF: it failed)
            child.stdout.close()
            done = True  # it may go on writing the text tower (once per CLIP model, atomic): not waited for
        finally:
            if not done and child.poll() is None:
                child.kill()
                child.wait()

    def _put(self, text: str, normalize_in: str, v: np.ndarray) -> None:
        if self.folder is None:
            return
        from genls_cli.formats.atomic import atomic_path

        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            with atomic_path(self._path(text, normalize_in), suffix=".npy") as tmp:
                np.save(tmp, np.ascontiguousarray(v, np.float32))
        except OSError:
            pass  # an unwritable cache only costs loading CLIP next time


def _encode_job() -> int:
    """The child of :meth:`CachedTextEncoder.prefetch`: a JSON job on stdin, the embeddings into the store."""
    job = json.load(sys.stdin)
    from genls_cli.models.clip import load_clip

    enc = CachedTextEncoder(
        lambda: load_clip(job["model"], job["pretrained"], device=job["device"], precision=job["precision"]),
        job["model"],
        job["pretrained"],
        job["device"],
        Path(job["folder"]),
        job["precision"],
    )
    enc.encode_text(job["texts"], job["normalize_in"])
    sys.stdout.write("stored\n")
    sys.stdout.flush()
    enc.store_tower()
    return 0


if __name__ == "__main__":
    sys.exit(_encode_job())
