"""Pretraining the generalized autoencoder on the features of many scenes (``genls ae-pretrain``).

Loss per sample: ``L1(f, f_hat)`` (mean absolute error over the D dims; ``l2``: mean squared
error) ``+ cos_weight * (1 - cos(f, f_hat))``, averaged over the batch. Adam, constant learning
rate. Metrics: MSE = mean over samples and dims of (f - f_hat)^2 (the paper's MSE ~ 3e-4 at
k = 16), cosine = mean cos(f, f_hat).

Data: training scenes are split by file into one shard per rank (nearly equal row counts,
:func:`genls_cli.ae.data.partition`); each rank streams its shard through a shuffle pool of
``buffer_rows`` rows (the shard stays in memory if it fits, else it is re-read each epoch).
``batch_size`` is the global batch: every step each of the N ranks takes ``batch_size / N`` rows
of its own shard and DDP averages the gradients, so one step sees ``batch_size`` rows whatever N.
Every rank runs the same number of steps per epoch, ``min over ranks of rows // local batch``;
leftover rows of an epoch are different each epoch (the order is reshuffled with the seed and the
epoch number). Held-out scenes are whole scenes, sharded the same way and evaluated after every
epoch (sums all-reduced).

Checkpoints: whenever the held-out loss improves (every epoch when there are no held-out scenes)
rank 0 writes the checkpoint atomically, so an interrupted run leaves the last good one intact.
After every epoch it also writes ``<output>.resume`` (model, Adam state, counters; safetensors)
that ``resume=True`` continues from; it is removed when training finishes. Early stopping: after
``patience`` epochs without a held-out improvement. At the end the best weights are written once
more with the final summary (epochs run, early stop, history) in their metadata.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from genls_cli import __version__, signals
from genls_cli.ae.config import TrainConfig
from genls_cli.ae.data import RowSource, Scene, Share, partition, shuffled_batches
from genls_cli.ae.distributed import Dist
from genls_cli.errors import GenlsError, Interrupted
from genls_cli.models.autoencoder import LanguageAutoencoder, load_autoencoder, save_autoencoder
from genls_cli.models.feature_stats import FeatureStats, Moments, principal_basis

RESUME_FORMAT = "genls-autoencoder-resume"
RESUME_EVERY_S = 10.0  # the resume state is written after an epoch at most this often (and after the last)
Event = Callable[..., None]


def loss_terms(recon: torch.Tensor, x: torch.Tensor, loss: str, cos_weight: float):
    """Per-sample (loss, mse, cosine)."""
    diff = recon - x
    mse = diff.pow(2).mean(dim=1)
    cos = F.cosine_similarity(recon, x, dim=1)
    base = diff.abs().mean(dim=1) if loss == "l1" else mse
    return base + cos_weight * (1.0 - cos), mse, cos


def metrics_from_sums(s: torch.Tensor | Sequence[float]) -> dict[str, float] | None:
    loss, mse, cos, n = (float(v) for v in s)
    if n <= 0:
        return None
    return {"loss": loss / n, "mse": mse / n, "cosine": cos / n, "features": int(round(n))}


@torch.no_grad()
def eval_sums(
    model: LanguageAutoencoder,
    source: RowSource,
    indices: Sequence[int],
    groups: Sequence[int],
    n_groups: int,
    loss: str,
    cos_weight: float,
    batch: int,
    device: torch.device,
) -> torch.Tensor:
    """(n_groups, 4) float64 sums of loss, mse, cosine and count over the files ``indices``
    (file ``indices[j]`` counted in group ``groups[j]``); eval mode, float32."""
    was = model.training
    model.eval()
    sums = torch.zeros((n_groups, 4), dtype=torch.float64, device=device)
    try:
        for i, g in zip(indices, groups):
            rows = source.load(i)
            for start in range(0, len(rows), batch):
                x = torch.from_numpy(rows[start : start + batch]).to(device).float()
                recon, _ = model(x)
                per, mse, cos = loss_terms(recon, x, loss, cos_weight)
                n_rows = torch.tensor(float(len(x)), device=device)
                sums[g] += torch.stack([per.sum(), mse.sum(), cos.sum(), n_rows]).double()
    finally:
        model.train(was)
    return sums


def evaluate_scenes(
    model: LanguageAutoencoder,
    scenes: Sequence[Scene],
    loss: str = "l1",
    cos_weight: float = 0.1,
    batch: int = 65536,
    dist: Dist | None = None,
    feature_dim: int = 512,
) -> dict[str, Any]:
    """Metrics of ``model`` on ``scenes``: overall and per scene (files sharded over ranks)."""
    dist = dist or Dist(device=next(model.parameters()).device)
    files, groups = [], []
    for g, s in enumerate(scenes):
        files += s.files
        groups += [g] * len(s.files)
    source = RowSource(files, feature_dim, cache_rows=0)
    mine = partition(files, dist.world, 0)[dist.rank]
    sums = dist.all_reduce_sum(
        eval_sums(model, source, mine, [groups[i] for i in mine], len(scenes), loss, cos_weight, batch, dist.device)
    ).cpu()
    per = [{"name": s.name, "path": str(s.path), **metrics_from_sums(sums[g])} for g, s in enumerate(scenes)]
    return {"overall": metrics_from_sums(sums.sum(dim=0)), "scenes": per}


@dataclass
class TrainResult:
    output: Path
    weights_sha256: str
    best_epoch: int
    epochs_run: int
    stopped_early: bool
    train: dict[str, float] | None
    heldout: dict[str, float] | None  # on the held-out scenes
    history: list[dict[str, Any]] = field(default_factory=list)
    samples_per_s: float = 0.0
    world_size: int = 1
    resumed_from_epoch: int = 0
    meta: dict[str, Any] = field(default_factory=dict)
    latent_dim: int = 0
    validation: dict[str, float] | None = None  # on the validation share of the training features
    start_kept: bool = False  # no epoch beat the start point (PCA start, --init parent): it is the result

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["output"] = str(self.output)
        d.pop("meta")
        return d


def resume_path(output: str | Path) -> Path:
    return Path(str(output) + ".resume")


def train_autoencoder(
    train_scenes: Sequence[Scene],
    val_scenes: Sequence[Scene],
    cfg: TrainConfig,
    output: str | Path,
    dist: Dist | None = None,
    resume: bool = False,
    on_event: Event | None = None,
) -> TrainResult:
    """Train one autoencoder; see the module docstring. Only rank 0 writes files."""
    dist = dist or Dist()
    cfg, parent = with_init(cfg)
    cfg.check(dist.world)
    data = _load_data(train_scenes, val_scenes, cfg, dist)
    run = _build_run(data, cfg, dist, Path(output), resume, on_event or (lambda *a, **k: None), parent)
    if data.local_batch * dist.world < cfg.batch_size:
        run.emit("batch_shrunk", requested=cfg.batch_size, batch=data.local_batch * dist.world, steps=data.steps)
    run.emit(
        "start",
        epochs=run.epochs,
        steps=data.steps,
        start_epoch=run.state["epoch"],
        start_step=run.start_step,
        params=run.model.num_parameters(),
        train_rows=data.train_rows,
        val_rows=data.val_rows,
        cached=data.train_src.cached,
        world=dist.world,
    )
    stopped_early = False
    _start_point(run)
    with signals.deferred() as stop:
        for epoch in range(run.state["epoch"], run.epochs):
            sums, first, t0 = _train_epoch(run, epoch, stop)
            _end_epoch(run, epoch, sums, first, t0)
            if data.val_rows and run.patience > 0 and run.state["bad_epochs"] >= _patience_now(run):
                stopped_early = True
                break
            if run.state["epoch"] < run.epochs and _stop_requested(stop, dist):
                raise _interrupted(run, run.state["epoch"], 0, None)
        stop.pending = None  # a signal during the last epoch: the run is complete, finish it
    return _finish(run, stopped_early)


@dataclass
class _Data:
    """The features of one run, sharded by file over the processes and validated."""

    train_scenes: Sequence[Scene]
    val_scenes: Sequence[Scene]
    val_files: list
    mine: list[int]  # this process's training files (indices into its RowSource's files)
    val_mine: list[int]  # this process's held-out files
    train_src: RowSource
    val_src: RowSource
    steps: int  # per epoch, the same on every process
    local_batch: int
    train_rows: int
    stats: FeatureStats  # of the training features (all processes), pooled with the init parent's
    moments: Moments  # of the training features (all processes; the validation share's rows too)
    val_rows: int  # held-out rows: of the held-out scenes or the validation share (0: none)
    val_share: bool  # True: the held-out rows are a share of the training files


def _load_data(train_scenes: Sequence[Scene], val_scenes: Sequence[Scene], cfg: TrainConfig, dist: Dist) -> _Data:
    """Shard by file and validate every row before the first step (an error names the first problem
    of any process). Without held-out scenes, ``cfg.val_share`` of every training file's rows is
    held out instead (:class:`genls_cli.ae.data.Share`)."""
    train_files = [f for s in train_scenes for f in s.files]
    val_files = [f for s in val_scenes for f in s.files]
    share = Share(cfg.val_share, cfg.seed) if not val_files and cfg.val_share > 0 else None
    train_shards = partition(train_files, dist.world, cfg.seed)
    val_shards = partition(val_files, dist.world, cfg.seed)
    kept = [f.rows - (int(share.mask(f).sum()) if share else 0) for f in train_files]
    shard_rows = [sum(kept[i] for i in sh) for sh in train_shards]
    local_batch = fitted_batch(cfg.batch_size // dist.world, min(shard_rows))
    if local_batch < 1:
        raise GenlsError(
            f"too few training features for one step: {sum(shard_rows)} rows in "
            f"{len(train_files)} file(s) over {dist.world} process(es)"
        )
    steps = min(shard_rows) // local_batch
    mine = train_shards[dist.rank]
    train_src = RowSource([train_files[i] for i in mine], cfg.feature_dim, cfg.buffer_rows, share)
    if share is not None:  # the held-out share of this process's own training files
        val_src, val_mine = train_src.other_part(), list(range(len(mine)))
        val_rows = sum(f.rows for f in train_files) - sum(shard_rows)
    else:
        val_src, val_mine = RowSource(val_files, cfg.feature_dim, cfg.buffer_rows), val_shards[dist.rank]
        val_rows = sum(f.rows for f in val_files)
    problems = []
    moments = Moments(cfg.feature_dim)
    try:
        train_src.validate(moments.add)
        for i in val_mine:
            val_src.load(i)
    except GenlsError as e:
        problems.append(str(e))
    problems = [p for ps in dist.gather_objects(problems) for p in ps]
    if problems:
        raise GenlsError(problems[0])
    moments = reduce_moments(moments, dist)
    return _Data(
        train_scenes,
        val_scenes,
        val_files,
        mine,
        val_mine,
        train_src,
        val_src,
        steps,
        local_batch,
        sum(shard_rows),
        seen_stats(moments, cfg.init),
        moments,
        val_rows,
        share is not None,
    )


def seen_stats(moments: Moments, init: str | None) -> FeatureStats:
    """The statistics of every feature the model will have seen: the training features', pooled
    with those its ``init`` parent records (:meth:`FeatureStats.pooled`; a parent that records
    none adds nothing)."""
    from genls_cli.models.ae_file import read_feature_stats

    parent = read_feature_stats(init) if init is not None else None
    return FeatureStats.pooled(parent, moments) if parent is not None else FeatureStats.from_moments(moments)


MIN_STEPS_PER_EPOCH = 16  # the batch shrinks below the requested one to give an epoch this many steps


def fitted_batch(requested: int, rows: int) -> int:
    """The per-process batch for ``rows`` training rows per process: the requested one, or
    smaller so that an epoch has at least MIN_STEPS_PER_EPOCH steps (docs/design.md, "Autoencoder
    training at any corpus size"); 0 when there are fewer rows than that many steps."""
    return min(requested, rows // MIN_STEPS_PER_EPOCH)


AUTO_STEPS = 8000  # what the default (auto) epochs give a small corpus at least ...
AUTO_EPOCHS = (100, 500)  # ... within these many epochs


def auto_epochs(cfg: TrainConfig, steps: int) -> tuple[int, int]:
    """(epochs, patience) of a run with ``steps`` steps per epoch: as configured, or for
    ``epochs=None`` (auto) enough epochs for AUTO_STEPS steps within AUTO_EPOCHS, from scratch and
    with ``--init`` alike, the patience raised to a tenth of them from scratch. An ``--init`` run
    keeps the patience given: its parent is a solution already, and :func:`start_patience` covers
    the steps it takes to beat it."""
    if cfg.epochs is not None:
        return cfg.epochs, cfg.patience
    lo, hi = AUTO_EPOCHS
    epochs = min(hi, max(lo, -(-AUTO_STEPS // steps)))
    if cfg.init is not None or cfg.patience == 0:
        return epochs, cfg.patience
    return epochs, max(cfg.patience, epochs // 10)


START_GRACE_STEPS = 800  # a run from a start point waits this many steps for an epoch to beat it


def start_patience(patience: int, steps: int) -> int:
    """The early-stopping patience of a run from a start point (a residual model's PCA start, an
    --init parent) until an epoch first beats it: ``patience`` epochs, but at least enough for
    START_GRACE_STEPS steps, since Adam's first steps move such a model away from its start before
    it improves on it (docs/design.md, "The residual autoencoder"); 0 (never stop) stays 0."""
    return max(patience, -(-START_GRACE_STEPS // steps)) if patience > 0 else 0


def _patience_now(run: _Run) -> int:
    """The patience that applies after the epochs so far: the start point's until one beats it."""
    return run.start_patience if run.state["best_epoch"] == 0 and run.state.get("start_point") else run.patience


def reduce_moments(m: Moments, dist: Dist) -> Moments:
    """The moments summed over the processes (each holds those of its own shard)."""
    if not dist.active:
        return m
    t = dist.all_reduce_sum(
        torch.from_numpy(np.concatenate([[float(m.n)], m.s1, m.s2.ravel()])).to(dist.device, torch.float64)
    ).cpu()
    out = Moments(len(m.s1))
    out.n, out.s1, out.s2 = int(round(float(t[0]))), t[1 : 1 + len(m.s1)].numpy(), t[1 + len(m.s1) :].numpy()
    out.s2 = out.s2.reshape(len(m.s1), len(m.s1))
    return out


@dataclass
class _Run:
    """One training run in progress: data, model, optimiser, the resumable state, where it writes."""

    data: _Data
    cfg: TrainConfig
    dist: Dist
    output: Path
    emit: Event
    model: LanguageAutoencoder
    ddp: torch.nn.Module  # the model, wrapped in DistributedDataParallel under torchrun
    opt: torch.optim.Optimizer
    state: dict[str, Any]  # epoch, best loss/epoch/metrics, bad epochs, history (+ step, sums mid-epoch)
    fingerprint: dict[str, Any]  # what a resume file must match
    base_meta: dict[str, Any]
    resumed_from: int
    start_step: int  # > 0: resumed inside an interrupted epoch
    epochs: int  # cfg.epochs, or auto_epochs' choice
    patience: int
    start_patience: int  # the patience until an epoch beats the start point (start_patience())
    train_time: float = 0.0
    samples: int = 0
    last_resume_write: float = 0.0

    @property
    def rpath(self) -> Path:
        return resume_path(self.output)


def with_init(cfg: TrainConfig) -> tuple[TrainConfig, dict[str, Any] | None]:
    """``cfg`` with the architecture of the autoencoder ``cfg.init`` continues from (its latent
    size, widths, norm and feature width replace the configured ones), and that file's lineage
    record: path, weights sha256 and its own lineage (None without ``init``)."""
    if cfg.init is None:
        return cfg, None
    from genls_cli.models.ae_file import architecture_args, checkpoint_header

    p, _, meta = checkpoint_header(cfg.init)
    a = architecture_args(meta["architecture"])
    cfg = replace(
        cfg,
        latent_dim=a["latent_dim"],
        encoder_dims=tuple(a["encoder_dims"]),
        decoder_dims=tuple(a["decoder_dims"]),
        norm=a["norm"],
        residual=a["residual"],
        feature_dim=a["in_dim"],
    )
    lineage = {
        "init": str(p),
        "parent_sha256": meta.get("weights_sha256"),
        "parent_features": (meta.get("feature_stats") or {}).get("rows"),
        "parent_lineage": meta.get("lineage"),
    }
    return cfg, lineage


def _build_run(
    data: _Data, cfg: TrainConfig, dist: Dist, output: Path, resume: bool, emit: Event, parent: dict | None = None
) -> _Run:
    """The model, its optimiser and the state: from scratch, from the weights of ``cfg.init``
    (``parent``: its lineage record), or from ``<output>.resume``."""
    device = dist.device
    torch.manual_seed(cfg.seed)
    if cfg.init is not None:
        model, _ = load_autoencoder(cfg.init)
        model.train()
    else:
        model = LanguageAutoencoder(
            cfg.feature_dim, cfg.latent_dim, cfg.encoder_dims, cfg.decoder_dims, cfg.norm, cfg.residual
        )
        if cfg.residual:  # start at the PCA autoencoder of all the training features
            model.start_at_linear(principal_basis(data.moments, cfg.latent_dim)[0])
    model.to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    fingerprint = {
        "config": cfg.fingerprint(),
        "train": [[str(s.path), s.rows] for s in data.train_scenes],
        "val": [[str(s.path), s.rows] for s in data.val_scenes],
        "parent_sha256": parent["parent_sha256"] if parent else None,
    }
    state = {
        "epoch": 0,
        "best_loss": None,
        "best_epoch": 0,
        "bad_epochs": 0,
        "history": [],
        "best_metrics": {"train": None, "heldout": None},
    }
    rpath = resume_path(output)
    if resume and rpath.exists():
        state = _load_resume(rpath, model, opt, fingerprint, device)
    ddp = model
    if dist.active:
        from torch.nn.parallel import DistributedDataParallel

        ddp = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    epochs, patience = auto_epochs(cfg, data.steps)
    return _Run(
        data,
        cfg,
        dist,
        output,
        emit,
        model,
        ddp,
        opt,
        state,
        fingerprint,
        _base_meta(data, cfg, dist, epochs, patience, parent),
        resumed_from=state["epoch"],
        start_step=int(state.get("step", 0)),
        epochs=epochs,
        patience=patience,
        start_patience=start_patience(patience, data.steps),
    )


def _base_meta(
    data: _Data, cfg: TrainConfig, dist: Dist, epochs: int, patience: int, parent: dict | None
) -> dict[str, Any]:
    """The checkpoint metadata every write of this run shares."""
    tr, va = data.train_scenes, data.val_scenes
    return {
        "method": "mlp",
        "lineage": parent,
        "kind": "genls generalized language autoencoder (Gen-LangSplat)",
        "loss": {
            "reconstruction": cfg.loss,
            "cos_weight": cfg.cos_weight,
            "formula": f"{cfg.loss.upper()}(f, f_hat) + {cfg.cos_weight} * (1 - cos(f, f_hat))",
        },
        "training": {
            "scenes": [s.summary() for s in tr],
            "features": sum(s.rows for s in tr),
            "features_seen": data.stats.rows,  # with those of the --init parent(s)
            "heldout_scenes": [s.summary() for s in va],
            "heldout_features": sum(s.rows for s in va),
            "validation_share": cfg.val_share if data.val_share else None,
            "validation_features": data.val_rows if data.val_share else None,
            "optimizer": "adam",
            "lr": cfg.lr,
            "batch_size": data.local_batch * dist.world,
            "batch_size_requested": cfg.batch_size,
            "epochs": epochs,
            "epochs_requested": cfg.epochs,
            "patience": patience,
            "start_patience": start_patience(patience, data.steps),
            "seed": cfg.seed,
            "buffer_rows": cfg.buffer_rows,
            "steps_per_epoch": data.steps,
            "world_size": dist.world,
            "device": dist.device.type,
            "feature_dim": cfg.feature_dim,
        },
    }


def _train_epoch(run: _Run, epoch: int, stop: signals.Stop) -> tuple[torch.Tensor, int, float]:
    """One pass over this process's training files: (loss sums, first step, start time). A stop
    request of any process between steps raises Interrupted after saving the position."""
    cfg, data, device = run.cfg, run.data, run.dist.device
    run.ddp.train()
    rng = np.random.default_rng([cfg.seed, epoch, run.dist.rank])
    order = rng.permutation(len(data.mine)).tolist()
    sums = torch.zeros(4, dtype=torch.float64, device=device)
    first = 0
    if run.start_step and epoch == run.state["epoch"]:
        first, run.start_step = run.start_step, 0
        sums += torch.tensor(run.state.pop("sums"), dtype=torch.float64, device=device)
    t0 = time.perf_counter()
    run.emit("epoch_start", epoch=epoch, steps=data.steps)
    for step, batch in enumerate(
        shuffled_batches(data.train_src.load, order, data.local_batch, data.steps, cfg.buffer_rows, rng)
    ):
        if step < first:  # replay the epoch's batch order up to where it was interrupted
            continue
        x = torch.from_numpy(batch).to(device, non_blocking=True).float()
        recon, _ = run.ddp(x)
        per, mse, cos = loss_terms(recon, x, cfg.loss, cfg.cos_weight)
        loss = per.mean()
        run.opt.zero_grad(set_to_none=True)
        loss.backward()
        run.opt.step()
        with torch.no_grad():
            sums += torch.stack([per.sum(), mse.sum(), cos.sum(), per.new_tensor(float(len(x)))]).double()
        run.emit("step", epoch=epoch, step=step, steps=data.steps, loss=loss.detach())
        if step + 1 < data.steps and _stop_requested(stop, run.dist):
            raise _interrupted(run, epoch, step + 1, sums)
    return sums, first, t0


def _end_epoch(run: _Run, epoch: int, sums: torch.Tensor, first: int, t0: float) -> dict[str, Any]:
    """Held-out metrics, best-epoch bookkeeping and the writes after an epoch; its history record."""
    data, dist, state = run.data, run.dist, run.state
    if dist.device.type == "cuda":
        torch.cuda.synchronize(dist.device)
    run.train_time += time.perf_counter() - t0
    run.samples += (data.steps - first) * data.local_batch * dist.world
    train_m = metrics_from_sums(dist.all_reduce_sum(sums).cpu())
    held_m = _held_metrics(run)
    improved = _consider(run, epoch + 1, train_m, held_m)
    record = {
        "epoch": epoch + 1,
        "train": train_m,
        _held_key(data): held_m,
        "improved": improved,
        "seconds": round(time.perf_counter() - t0, 3),
    }
    state["history"].append(record)
    state["epoch"] = epoch + 1
    state["step"] = 0
    if dist.is_main:
        if improved:
            save_autoencoder(run.output, run.model, _meta(run.base_meta, state, finished=False), data.stats)
        if time.perf_counter() - run.last_resume_write >= RESUME_EVERY_S or state["epoch"] == run.epochs:
            _save_resume(run.rpath, run.model, run.opt, state, run.fingerprint)
            run.last_resume_write = time.perf_counter()
    dist.barrier()
    run.emit("epoch", **record, best_epoch=state["best_epoch"])
    return record


def _held_key(data: _Data) -> str:
    """Where the held-out metrics go: "heldout" (held-out scenes) or "validation" (a share of the
    training features: not held-out scenes, so not reported as such)."""
    return "validation" if data.val_share else "heldout"


def _held_metrics(run: _Run) -> dict[str, Any] | None:
    """The model's metrics on the held-out rows (None without any)."""
    data, cfg, dist = run.data, run.cfg, run.dist
    if not data.val_rows:
        return None
    held = eval_sums(
        run.model, data.val_src, data.val_mine, [0] * len(data.val_mine), 1, cfg.loss, cfg.cos_weight, cfg.eval_batch,
        dist.device,
    )[0]  # fmt: skip
    held_m = metrics_from_sums(dist.all_reduce_sum(held).cpu())
    held_m["scenes"] = [s.name for s in data.val_scenes]
    return held_m


def _consider(run: _Run, epoch: int, train_m: dict | None, held_m: dict | None) -> bool:
    """Best-epoch bookkeeping after ``epoch`` (0: the starting point): whether it is the best
    so far (by the held-out loss; every epoch is, without held-out rows)."""
    state = run.state
    score = held_m["loss"] if held_m else (train_m or {}).get("loss")
    improved = held_m is None or state["best_loss"] is None or score < state["best_loss"]
    if improved:
        metrics = {"train": train_m, "heldout": None, "validation": None, _held_key(run.data): held_m}
        state.update(best_loss=score, best_epoch=epoch, bad_epochs=0, best_metrics=metrics)
    else:
        state["bad_epochs"] += 1
    return improved


@torch.no_grad()
def _start_point(run: _Run) -> None:
    """A run that starts from a solution (a residual model at its PCA start, or an --init parent)
    keeps it unless an epoch beats it on the held-out rows: it is measured and written as epoch 0,
    so training can never end with a held-out loss above its start (docs/design.md, "The residual
    autoencoder")."""
    if run.state["epoch"] or run.start_step or not run.data.val_rows:
        return
    if not (run.model.residual or run.cfg.init is not None):
        return
    data, cfg, dist = run.data, run.cfg, run.dist
    train = eval_sums(
        run.model, data.train_src, range(len(data.mine)), [0] * len(data.mine), 1, cfg.loss, cfg.cos_weight,
        cfg.eval_batch, dist.device,
    )[0]  # fmt: skip
    held = _held_metrics(run)
    _consider(run, 0, metrics_from_sums(dist.all_reduce_sum(train).cpu()), held)
    run.state["start_point"] = True
    if dist.is_main:
        save_autoencoder(run.output, run.model, _meta(run.base_meta, run.state, finished=False), data.stats)
    dist.barrier()
    run.emit("start_point", start=_start_name(run), where=_held_key(data), cosine=held["cosine"], loss=held["loss"])


def _start_name(run: _Run) -> str:
    return "the --init autoencoder" if run.cfg.init is not None else "the PCA autoencoder"


def _interrupted(run: _Run, epoch: int, step: int, sums: torch.Tensor | None) -> Interrupted:
    """Save what resumes the run at (epoch, step) and the output if none exists yet."""
    where = f"epoch {epoch + 1} step {step}" if step else f"the end of epoch {epoch}"
    wrote = [str(run.rpath)]
    if run.dist.is_main:
        if step:  # inside an epoch: the resume state carries the position and the running sums
            _save_resume(
                run.rpath, run.model, run.opt, {**run.state, "step": step, "sums": sums.cpu().tolist()}, run.fingerprint
            )
        else:  # between epochs (the per-epoch write is throttled: RESUME_EVERY_S)
            _save_resume(run.rpath, run.model, run.opt, run.state, run.fingerprint)
        if not run.output.exists():  # no epoch finished yet: the current weights, marked unfinished
            save_autoencoder(
                run.output,
                run.model,
                {**_meta(run.base_meta, run.state, finished=False), "interrupted": {"epoch": epoch, "step": step}},
                run.data.stats,
            )
            wrote.append(str(run.output))
    run.dist.barrier()
    return Interrupted(f"{signals.stopped_by()} at {where}: wrote {' and '.join(wrote)}; continue with --resume")


def _finish(run: _Run, stopped_early: bool) -> TrainResult:
    """Rewrite the best weights with the final summary, drop the resume file, report."""
    state, dist = run.state, run.dist
    epochs_run = state["epoch"]
    start_kept = bool(state.get("start_point")) and state["best_epoch"] == 0 and epochs_run > 0
    if start_kept:
        where = "validation share" if run.data.val_share else "held-out scenes"
        run.emit("start_kept", start=_start_name(run), where=where, epochs=epochs_run)
    meta: dict[str, Any] = {}
    sha = ""
    if dist.is_main:
        best_model, _ = load_autoencoder(run.output)
        meta = _meta(run.base_meta, state, finished=True)
        meta["training"].update(
            epochs_run=epochs_run,
            stopped_early=stopped_early,
            start_kept=start_kept,
            resumed_from_epoch=run.resumed_from,
            samples_per_s=round(run.samples / run.train_time, 1) if run.train_time else None,
        )
        meta["history"] = state["history"]
        sha = save_autoencoder(run.output, best_model, meta, run.data.stats)
        run.rpath.unlink(missing_ok=True)
    dist.barrier()
    sha = dist.gather_objects(sha)[0]
    return TrainResult(
        output=run.output,
        weights_sha256=sha,
        best_epoch=state["best_epoch"],
        epochs_run=epochs_run,
        stopped_early=stopped_early,
        train=state["best_metrics"]["train"],
        heldout=state["best_metrics"]["heldout"],
        history=state["history"],
        samples_per_s=run.samples / run.train_time if run.train_time else 0.0,
        world_size=dist.world,
        resumed_from_epoch=run.resumed_from,
        meta=meta,
        latent_dim=run.model.latent_dim,
        validation=state["best_metrics"].get("validation"),
        start_kept=start_kept,
    )


def _stop_requested(stop: signals.Stop, dist: Dist) -> bool:
    """Whether any rank received a stop signal (all ranks must stop at the same step)."""
    flag = stop.pending is not None
    if dist.active:
        flag = bool(dist.all_reduce_sum(torch.tensor([float(flag)], device=dist.device)).item() > 0)
    return flag


def _meta(base: dict[str, Any], state: dict[str, Any], finished: bool) -> dict[str, Any]:
    meta = json.loads(json.dumps(base))
    meta["training"].update(best_epoch=state["best_epoch"], finished=finished)
    meta["metrics"] = state["best_metrics"]
    return meta


# --------------------------------------------------------------------------- resume state


def _save_resume(
    path: Path,
    model: LanguageAutoencoder,
    opt: torch.optim.Optimizer,
    state: dict[str, Any],
    fingerprint: dict[str, Any],
) -> None:
    from safetensors.torch import save_file

    from genls_cli.formats.atomic import atomic_path

    tensors = {f"model.{k}": v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()}
    osd = opt.state_dict()
    for pid, st in osd["state"].items():
        for name, t in st.items():
            tensors[f"optim.{pid}.{name}"] = torch.as_tensor(t).detach().cpu().contiguous().clone()
    doc = {
        "state": state,
        "fingerprint": fingerprint,
        "param_groups": osd["param_groups"],
        "genls_version": __version__,
    }
    with atomic_path(path, suffix=".resume") as tmp:
        save_file(tensors, str(tmp), metadata={"format": RESUME_FORMAT, "genls": json.dumps(doc)})


def _load_resume(
    path: Path,
    model: LanguageAutoencoder,
    opt: torch.optim.Optimizer,
    fingerprint: dict[str, Any],
    device: torch.device,
) -> dict[str, Any]:
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            header = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
        if header.get("format") != RESUME_FORMAT:
            raise ValueError("not a genls resume state")
        doc = json.loads(header["genls"])
    except Exception as e:
        raise GenlsError(
            f"{path}: unreadable resume state ({str(e).splitlines()[0] if str(e) else e!r}); delete it to start afresh"
        ) from None
    old = doc.get("fingerprint", {})
    differs = [k for k in ("config", "train", "val") if old.get(k) != fingerprint[k]]
    if differs:
        detail = []
        if "config" in differs:
            detail = [k for k in fingerprint["config"] if old.get("config", {}).get(k) != fingerprint["config"][k]]
        raise GenlsError(
            f"{path}: the resume state belongs to a different run (differs in "
            f"{', '.join(detail + [d for d in differs if d != 'config'])}); "
            "delete it or run without --resume"
        )
    model.load_state_dict({k[len("model.") :]: v for k, v in tensors.items() if k.startswith("model.")})
    model.to(device)
    ostate: dict[int, dict[str, torch.Tensor]] = {}
    for k, v in tensors.items():
        if k.startswith("optim."):
            _, pid, name = k.split(".", 2)
            ostate.setdefault(int(pid), {})[name] = v
    opt.load_state_dict({"state": ostate, "param_groups": doc["param_groups"]})
    return doc["state"]
