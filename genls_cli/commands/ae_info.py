"""genls ae-info and ae-eval: what a genls autoencoder is, and how well it does on given scenes."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from genls_cli.commands._ae import DirsArg, quiet_on_other_ranks
from genls_cli.commands._common import DeviceOpt, JsonOpt, console, emit_json, log

AeArg = Annotated[Path, typer.Argument(help="A genls autoencoder (.safetensors).", show_default=False)]


def ae_info(checkpoint: AeArg, json_out: JsonOpt = False) -> None:
    """Print a genls autoencoder's metadata: architecture, loss, training scenes, held-out metrics.

    The weights are checked against the recorded sha256.

    Example:
      genls ae-info ae.safetensors --json
    """
    from genls_cli.models.autoencoder import load_autoencoder

    model, meta = load_autoencoder(checkpoint)
    meta = {**meta, "parameters": model.num_parameters()}
    _print_info(checkpoint, meta)
    if json_out:
        emit_json(meta)


def ae_eval(
    checkpoint: AeArg,
    feature_dirs: DirsArg,
    batch_size: Annotated[int, typer.Option("--batch-size", help="Rows per forward pass.")] = 65536,
    device: DeviceOpt = "auto",
    json_out: JsonOpt = False,
) -> None:
    """Reconstruction MSE and cosine of a genls autoencoder on the features of the given scenes, and its
    fidelity on each (neighbours kept, share outside its training data; a warning when low).

    Example:
      genls ae-eval ae.safetensors lerf/ramen lerf/teatime --json
    """
    from genls_cli.ae.data import scan_scenes
    from genls_cli.ae.distributed import init_distributed
    from genls_cli.ae.fidelity import scenes_fidelity
    from genls_cli.ae.train import evaluate_scenes
    from genls_cli.errors import GenlsError
    from genls_cli.models.ae_file import read_feature_stats
    from genls_cli.models.autoencoder import load_autoencoder

    with quiet_on_other_ranks():
        if batch_size < 1:
            raise GenlsError(f"--batch-size {batch_size}: expected >= 1")
        dist = init_distributed(device)
        try:
            model, meta = load_autoencoder(checkpoint, dist.device)
            scenes = scan_scenes(feature_dirs, model.in_dim, "evaluation")
            loss = meta.get("loss", {})
            rec, cos_weight = loss.get("reconstruction", "l1"), float(loss.get("cos_weight", 0.0))
            res = evaluate_scenes(model, scenes, rec, cos_weight, batch_size, dist, model.in_dim)
            if dist.is_main:
                fid = scenes_fidelity(model, scenes, read_feature_stats(checkpoint))
                _eval_table(checkpoint, model.latent_dim, res, fid)
                if fid["message"]:
                    log(f"warning: {fid['message']}")
                if json_out:
                    emit_json(
                        {
                            "checkpoint": str(checkpoint),
                            "weights_sha256": meta["weights_sha256"],
                            "latent_dim": model.latent_dim,
                            **res,
                            "fidelity": fid,
                        }
                    )
        finally:
            dist.close()


def _eval_table(checkpoint: Path, k: int, res: dict, fid: dict) -> None:
    from rich.table import Table

    t = Table(title=f"{checkpoint} (k={k})")
    for col in ("scene", "features", "MSE", "cosine", "neighbours kept", "outside share", "fidelity"):
        t.add_column(col, justify="right")
    for r in res["scenes"] + [{"name": "all", **res["overall"]}]:
        f = fid["scenes"].get(r["name"])
        t.add_row(
            r["name"],
            str(r["features"]),
            f"{r['mse']:.3e}",
            f"{r['cosine']:.4f}",
            "-" if f is None or f["neighbours_kept"] is None else f"{f['neighbours_kept']:.3f}",
            "-" if f is None or f["outside_share"] is None else f"{f['outside_share']:.3f}",
            "" if f is None else "ok" if f["ok"] else "LOW",
        )
    console().print(t)


def _print_info(path: Path, meta: dict) -> None:
    from rich.table import Table

    arch, tr, metrics = meta["architecture"], meta.get("training", {}), meta.get("metrics") or {}
    t = Table(title=f"{path}", show_header=False)
    t.add_column(justify="right")
    t.add_column()
    enc = "-".join(map(str, [arch["in_dim"], *arch["encoder_dims"], arch["latent_dim"]]))
    dec = "-".join(map(str, [arch["latent_dim"], *arch["decoder_dims"], arch["in_dim"]]))
    t.add_row("latent dim", str(arch["latent_dim"]))
    kind = ", residual on a linear map" if arch.get("residual") else ""
    t.add_row(
        "encoder / decoder", f"{enc} / {dec}  ({arch['norm']} norm{kind}, {meta.get('parameters', '?')} parameters)"
    )
    t.add_row("normalisation", ", ".join(f"{k} {v}" for k, v in meta.get("normalisation", {}).items()))
    if "loss" in meta:
        t.add_row("loss", str(meta["loss"].get("formula", meta["loss"])))
    if tr:
        scenes = tr.get("scenes", [])
        t.add_row(
            "training",
            f"{len(scenes)} scene(s), {tr.get('features', '?')} features; best epoch "
            f"{tr.get('best_epoch', '?')} of {tr.get('epochs_run', tr.get('epochs', '?'))}"
            + (", stopped early" if tr.get("stopped_early") else "")
            + ("" if tr.get("finished", True) else " (training not finished)"),
        )
        held = tr.get("heldout_scenes", [])
        t.add_row("held-out scenes", ", ".join(s["name"] for s in held) or "none")
    for name in ("train", "heldout", "validation"):
        m = metrics.get(name)
        if m:
            t.add_row(f"{name} metrics", f"MSE {m['mse']:.3e}  cosine {m['cosine']:.4f}  ({m['features']} features)")
    t.add_row("weights sha256", meta["weights_sha256"])
    t.add_row("genls version", str(meta.get("genls_version")))
    console().print(t)
