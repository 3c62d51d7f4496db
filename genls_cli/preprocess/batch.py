"""Which images a preprocess run handles, and the run over them: glob, shard, resume, summary.

* ``--images GLOB`` keeps cameras whose image name (relative to the image folder) or stem matches.
* ``--shard I/N`` (0 <= I < N) keeps every N-th of the selected images, starting at the I-th, in
  name order: the N shards of one selection cover each image exactly once, whatever is already
  done, so a cluster array job can run ``--shard $TASK_ID/$N``.
* Resume: an image whose ``language_features/<stem>.npz`` exists and reads back as a valid feature
  file is skipped unless ``overwrite``; an unreadable or truncated one is redone.

:func:`run_preprocess` is the whole of ``genls preprocess`` (computing, or the LangSplat import
and export of genls_cli/preprocess/langsplat_io.py).
"""

from __future__ import annotations

import fnmatch
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from genls_cli.errors import GenlsError
from genls_cli.formats.features import feature_path, is_valid_feature_file, write_features
from genls_cli.preprocess.pipeline import STAGES, ImageResult, Preprocessor
from genls_cli.preprocess.run_config import PreprocessSettings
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
        cams = [
            c
            for c in cams
            if fnmatch.fnmatchcase(c.name, images)
            or fnmatch.fnmatchcase(c.stem, images)
            or fnmatch.fnmatchcase(Path(c.name).name, images)
        ]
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
        self.done.append(
            {
                "image": name,
                "masks": dict(r.masks_per_level),
                "sam_masks": dict(r.sam_masks_per_level),
                "size": list(r.features.size),
                "seconds": seconds,
            }
        )

    @property
    def masks_done(self) -> int:
        return sum(sum(d["masks"].values()) for d in self.done)

    def to_json(self, **extra) -> dict:
        n = len(self.done)
        per_image = {s: (sum(d["seconds"][s] for d in self.done) / n if n else 0.0) for s in STAGES}
        return {
            **extra,
            "images": {"selected": self.selected, "done": n, "skipped": len(self.skipped), "failed": len(self.failed)},
            "masks": {lv: sum(d["masks"][lv] for d in self.done) for lv in LEVELS},
            "seconds_per_image": per_image,
            "seconds_total": time.perf_counter() - self.started,
            "done": self.done,
            "skipped": self.skipped,
            "failed": self.failed,
        }


# --------------------------------------------------------------------------- genls preprocess


def run_preprocess(
    settings: PreprocessSettings,
    log: Callable[[str], None] = lambda m: None,
    progress: Callable[[int, int, str], None] | None = None,
) -> dict:
    """``genls preprocess``: the result document (:meth:`Summary.to_json`, or the import's or the
    export's). ``progress`` (done, total, rate) is called once per image computed. Failed images
    are in the document (see :func:`raise_if_failed`); an interrupt is an Interrupted error that
    says how far the run got (the finished images' files are complete)."""
    from genls_cli.errors import require_dir
    from genls_cli.formats.features import FEATURE_DIR
    from genls_cli.preprocess.langsplat_io import export_features, import_features

    s = settings
    root = require_dir(s.scene, "scene directory")
    if s.from_langsplat is not None and s.to_langsplat is not None:
        raise GenlsError("--from-langsplat and --to-langsplat: give one of them")
    if s.to_langsplat is not None:
        return export_features(root, s.to_langsplat, s.images)
    shard = parse_shard(s.shard)
    if s.from_langsplat is not None:
        return import_features(root, s.from_langsplat, s.resolution, s.images, s.overwrite, log)
    todo, summary = _plan(s, root, shard, log)
    info = {"scene": str(root), "output": str(root / FEATURE_DIR), "shard": s.shard}
    if todo:
        pre, described = _preprocessor(s)
        info.update(described)
        if progress:
            progress(0, len(todo), "")
        try:
            for n, event in enumerate(run_images(root, todo, pre)):
                summary.add(event)
                if event.error:
                    log(f"failed: {event.error}")
                elif not sum(summary.done[-1]["masks"].values()):
                    log(f"warning: {event.camera.name}: SAM found no mask; its feature file is empty")
                if progress:
                    elapsed = max(1e-9, sum(sum(d["seconds"].values()) for d in summary.done))
                    progress(n + 1, len(todo), f"{summary.masks_done / elapsed:.1f} masks/s")
        except KeyboardInterrupt:  # Ctrl-C or SIGTERM: the finished images' files are complete
            from genls_cli import signals
            from genls_cli.errors import Interrupted

            raise Interrupted(
                f"{signals.stopped_by()} after {len(summary.done)} of {len(todo)} images: their "
                f"features are in {root / FEATURE_DIR}; run the same command again to do the rest"
            ) from None
        _refuse_if_maskless(root, summary)
    return summary.to_json(**info)


def _refuse_if_maskless(root: Path, summary: Summary) -> None:
    """No mask in any image: the SAM weights are wrong or damaged (or the thresholds refuse every
    mask). The empty files this run wrote are removed, so a rerun with good weights redoes them
    instead of skipping them as finished, and the run ends with one error."""
    if not summary.done or summary.skipped or summary.masks_done:
        return
    for d in summary.done:
        feature_path(root, Path(d["image"]).stem).unlink(missing_ok=True)
    raise GenlsError(
        f"SAM found no mask in any of the {len(summary.done)} images (first: {summary.done[0]['image']}); "
        "check --sam-checkpoint and --sam-model (a wrong or damaged checkpoint finds none) and the "
        "generator thresholds; their empty feature files were removed"
    )


def _plan(s: PreprocessSettings, root: Path, shard: tuple[int, int] | None, log) -> tuple[list, Summary]:
    """The cameras to compute (the selection less those done) and the run's Summary."""
    from genls_cli.formats.features import FEATURE_DIR
    from genls_cli.models.sam import check_checkpoint
    from genls_cli.output_guard import check_outputs
    from genls_cli.scenes import load_scene

    check_checkpoint(s.sam_model, s.sam_checkpoint)
    scene = load_scene(root, s.resolution)
    cameras = select_cameras(scene.cameras, s.images, shard)
    check_outputs(
        files=[feature_path(root, c.stem) for c in cameras],
        reads=[c.image_path for c in scene.cameras],
        own=[root / FEATURE_DIR],
    )
    todo, skipped = split_done(root, cameras, s.overwrite)
    if skipped:
        log(
            f"{len(skipped)} of {len(cameras)} images already have valid features; skipping them"
            " (--overwrite redoes them)"
        )
    return todo, Summary(selected=len(cameras), skipped=[c.name for c in skipped])


def _preprocessor(s: PreprocessSettings) -> tuple[Preprocessor, dict]:
    """The models of the run, and their description for the result document."""
    from genls_cli.device import resolve_device
    from genls_cli.models.clip import load_clip
    from genls_cli.models.sam import load_sam

    dev = resolve_device(s.device)
    clip = load_clip(
        s.clip_model, s.clip_pretrained, device=dev, precision=None if s.clip_precision == "auto" else s.clip_precision
    )
    sam = load_sam(s.sam_model, s.sam_checkpoint, device=dev)
    pre = Preprocessor(sam, clip, s.generator, s.filter, device=dev, clip_batch_size=s.clip_batch_size)
    return pre, {
        "device": dev,
        "sam": {"model": s.sam_model, "checkpoint": str(s.sam_checkpoint) if s.sam_checkpoint else None},
        "clip": clip.describe(),
        "generator": s.generator.as_dict(),
        "filter": s.filter.as_dict(),
    }


def summary_line(doc: dict) -> str:
    """The one line ``genls preprocess`` prints without --json, for any of its result documents."""
    if "exported" in doc:
        return f"exported {len(doc['exported'])} feature files to {doc['output']}"
    if "imported" in doc:
        return f"imported {len(doc['imported'])} images, {len(doc['skipped'])} already present"
    n = doc["images"]
    return f"{n['done']} images done, {n['skipped']} skipped, {n['failed']} failed; masks per level " + ", ".join(
        f"{k} {v}" for k, v in doc["masks"].items()
    )


def raise_if_failed(doc: dict) -> None:
    """A run whose images failed ends with an error (after its result document was shown)."""
    failed = doc.get("failed") or []
    if failed:
        attempted = doc["images"]["selected"] - doc["images"]["skipped"]
        raise GenlsError(f"{len(failed)} of {attempted} images failed (first: {failed[0]['error']})")
