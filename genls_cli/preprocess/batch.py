"""Which images a preprocess run handles, and the run over them: glob, shard, resume, summary.

* ``--images GLOB`` keeps cameras whose image name (relative to the image folder) or stem matches.
* ``--shard I/N`` (0 <= I < N) keeps every N-th of the selected images, starting at the I-th, in
  name order: the N shards of one selection cover each image exactly once, whatever is already
  done, so a cluster array job can run ``--shard $TASK_ID/$N``.
* Resume: an image whose ``language_features/<stem>.npz`` exists and reads back as a valid feature
  file is skipped unless ``overwrite``; an unreadable or truncated one is redone.
"""

from __future__ import annotations

import fnmatch
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

from genls_cli.errors import GenlsError
from genls_cli.formats.features import feature_path, is_valid_feature_file, write_features
from genls_cli.preprocess.pipeline import STAGES, ImageResult, Preprocessor
from genls_cli.preprocess.sam_levels import LEVELS


def parse_shard(text: str | None) -> tuple[int, int] | None:
    if text is None or text == "":
        return None
    try:
        i_text, n_text = text.split("/")
        i, n = int(i_text), int(n_text)
    except ValueError:
        raise GenlsError(f"--shard {text}: expected I/N, e.g. 0/4") from None
    if n < 1 or not 0 <= i < n:
        raise GenlsError(f"--shard {text}: expected 0 <= I < N")
    return i, n


def select_cameras(cameras: list, images: str | None = None, shard: tuple[int, int] | None = None) -> list:
    cams = sorted(cameras, key=lambda c: c.name)
    if images:
        cams = [c for c in cams if fnmatch.fnmatchcase(c.name, images) or fnmatch.fnmatchcase(c.stem, images)
                or fnmatch.fnmatchcase(Path(c.name).name, images)]
        if not cams:
            raise GenlsError(f"--images {images}: matches no image of the scene")
    stems = {}
    for c in cams:
        if c.stem in stems:
            raise GenlsError(f"images {stems[c.stem]} and {c.name} would both write language_features/{c.stem}.npz")
        stems[c.stem] = c.name
    if shard is not None:
        i, n = shard
        cams = cams[i::n]
    return cams


def split_done(scene_dir: str | Path, cameras: list, overwrite: bool = False) -> tuple[list, list]:
    """(cameras to process, cameras skipped because a valid output exists)."""
    todo, skipped = [], []
    for cam in cameras:
        out = feature_path(scene_dir, cam.stem)
        if not overwrite and out.exists() and is_valid_feature_file(out):
            skipped.append(cam)
        else:
            todo.append(cam)
    return todo, skipped


@dataclass
class ImageEvent:
    camera: object
    result: ImageResult | None = None
    error: str | None = None
    write_seconds: float = 0.0


def run_images(scene_dir: str | Path, cameras: list, preprocessor: Preprocessor) -> Iterator[ImageEvent]:
    """Process each camera's image and write its feature file atomically; yield one event each.

    An image that cannot be read (corrupt, wrong size for its camera) is reported in its event and
    the run goes on; anything else propagates. An interrupt leaves no partial file behind.
    """
    for cam in cameras:
        try:
            image = cam.load_image()
        except GenlsError as e:
            yield ImageEvent(cam, error=str(e))
            continue
        result = preprocessor.process(image)
        t = time.perf_counter()
        write_features(feature_path(scene_dir, cam.stem), result.features)
        yield ImageEvent(cam, result=result, write_seconds=time.perf_counter() - t)


@dataclass
class Summary:
    selected: int = 0
    skipped: list[str] = field(default_factory=list)
    done: list[dict] = field(default_factory=list)
    failed: list[dict] = field(default_factory=list)
    started: float = field(default_factory=time.perf_counter)

    def add(self, event: ImageEvent) -> None:
        name = event.camera.name
        if event.error is not None:
            self.failed.append({"image": name, "error": event.error})
            return
        r = event.result
        seconds = dict(r.seconds, write=event.write_seconds)
        self.done.append({"image": name, "masks": dict(r.masks_per_level), "sam_masks": dict(r.sam_masks_per_level),
                          "size": list(r.features.size), "seconds": seconds})

    @property
    def masks_done(self) -> int:
        return sum(sum(d["masks"].values()) for d in self.done)

    def to_json(self, **extra) -> dict:
        n = len(self.done)
        per_image = {s: (sum(d["seconds"][s] for d in self.done) / n if n else 0.0) for s in STAGES}
        return {
            **extra,
            "images": {"selected": self.selected, "done": n, "skipped": len(self.skipped),
                       "failed": len(self.failed)},
            "masks": {lv: sum(d["masks"][lv] for d in self.done) for lv in LEVELS},
            "seconds_per_image": per_image,
            "seconds_total": time.perf_counter() - self.started,
            "done": self.done,
            "skipped": self.skipped,
            "failed": self.failed,
        }
