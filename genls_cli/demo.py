"""``genls demo``: the Gen-LangSplat idea end to end on synthetic scenes, with no weights and no GPU.

Stages, each a real genls command (run as a subprocess and listed, so every step can be rerun):

1. ``synth``        the unseen scene and the autoencoder's training scenes; together the training
                    scenes name every concept of the unseen one (a random text tower is not
                    compositional), but the unseen scene itself is never among them;
2. features         planted (each mask's feature is the CLIP text embedding of its ground-truth
                    name, from a random-weight tiny CLIP) unless SAM and CLIP weights are given,
                    in which case ``genls preprocess`` computes them;
3. ``ae-pretrain``  ONE autoencoder on the training scenes only;
4. ``ae-eval``      how well it compresses the unseen scene's features, which it never saw;
5. ``fit-rgb``      3D Gaussian Splatting of the unseen scene;
6. ``fit-lang``     its language field (lift: no per-scene training of anything but geometry);
7. ``query``        a part, an object and a group: the Gaussians selected in 3D, masks in 2D;
8. ``eval``         LERF-OVS localization and IoU on the held-out views;
9. ``pca-viz``      a picture of the language field.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from genls_cli.errors import GenlsError

MARKER = "demo.json"
TINY_CLIP = ["--clip-model", "genls-tiny", "--clip-pretrained", "none"]
# 30x30 and 7x7 filters are LangSplat's for ~1000-px views; these scenes are 160x120.
SCALED_FILTERS = ["--mean-filter", "5", "--smooth-filter", "3"]


@dataclass
class DemoConfig:
    out_dir: Path
    quick: bool = False
    seed: int = 0
    device: str = "auto"
    sam_checkpoint: Path | None = None
    sam_model: str = "vit_h"
    clip_model: str = "ViT-B-16"
    clip_pretrained: str | None = None
    verbose: bool = False

    @property
    def real_features(self) -> bool:
        return self.sam_checkpoint is not None

    @property
    def preset(self) -> str:
        return "quick" if self.quick else "demo"

    @property
    def rgb_iterations(self) -> int:
        return 1000 if self.quick else 3000

    @property
    def clip_args(self) -> list[str]:
        if not self.real_features:
            return list(TINY_CLIP)
        return ["--clip-model", self.clip_model, "--clip-pretrained", str(self.clip_pretrained)]


@dataclass
class Stage:
    name: str
    seconds: float
    metric: str
    commands: list[str] = field(default_factory=list)
    result: dict = field(default_factory=dict)


def check_config(cfg: DemoConfig) -> None:
    if cfg.sam_checkpoint is not None and not cfg.clip_pretrained:
        raise GenlsError("--sam-checkpoint needs --clip-pretrained too (the real preprocess uses SAM and CLIP weights)")
    if cfg.clip_pretrained and cfg.sam_checkpoint is None:
        raise GenlsError("--clip-pretrained needs --sam-checkpoint too (the real preprocess uses SAM and CLIP weights)")
    if cfg.sam_checkpoint is not None and not Path(cfg.sam_checkpoint).is_file():
        raise GenlsError(f"{cfg.sam_checkpoint}: SAM checkpoint not found")
    out = Path(cfg.out_dir)
    if out.exists() and not out.is_dir():
        raise GenlsError(f"{out}: exists and is not a directory")


def prepare_out_dir(out: Path, overwrite: bool) -> None:
    """A fresh folder; an earlier demo's folder (it holds demo.json) is replaced with --overwrite,
    anything else that is not empty is refused."""
    import shutil

    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise GenlsError(f"{out}: not empty; pass --overwrite to replace an earlier demo there")
        if not (out / MARKER).is_file() and not (out / (MARKER + ".partial")).is_file():
            raise GenlsError(f"{out}: not empty and not an earlier genls demo folder; refusing to replace it")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / (MARKER + ".partial")).write_text("{}\n")


class Runner:
    """Runs genls commands in subprocesses, records them, reports their JSON."""

    def __init__(self, cfg: DemoConfig, on_start: Callable[[str], None]):
        self.cfg = cfg
        self.on_start = on_start
        self.env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[1])
        self.env["PYTHONPATH"] = root + os.pathsep + self.env.get("PYTHONPATH", "")

    def genls(self, stage: Stage, *args, json_out: bool = True) -> dict:
        args = [str(a) for a in args]
        stage.commands.append("genls " + " ".join(_quote(a) for a in args))
        self.on_start(f"{stage.name}: genls {args[0]}")
        proc = subprocess.run([sys.executable, "-m", "genls_cli", *args], env=self.env, text=True,
                              stdout=subprocess.PIPE, stderr=None if self.cfg.verbose else subprocess.PIPE)
        if proc.returncode != 0:
            tail = (proc.stderr or "").strip().splitlines()
            why = next((ln for ln in reversed(tail) if ln.startswith("genls: error:")), tail[-1] if tail else "")
            if proc.returncode == 130:
                from genls_cli.errors import Interrupted

                raise Interrupted(f"demo interrupted during {stage.name}; rerun with --overwrite")
            raise GenlsError(f"demo stage {stage.name} failed ({' '.join(args[:2])}): {why.replace('genls: error: ', '')}")
        if not json_out:
            return {}
        out = proc.stdout.strip()
        return json.loads(out) if out else {}


def _quote(a: str) -> str:
    return f"'{a}'" if (" " in a or not a) else a


def pick_queries(manifest: dict) -> list[tuple[str, str]]:
    """(text, level) for a part, the object it belongs to, and a group: the three hierarchy levels."""
    levels = manifest["levels"]
    out: list[tuple[str, str]] = []
    obj = next((o for o in manifest["objects"] if o.get("parts")), None)
    if obj is not None:
        part = obj["parts"][0]
        out += [(part if isinstance(part, str) else part["name"], "s"), (obj["name"], "m")]
    elif levels["m"]:
        out.append((levels["m"][0], "m"))
    if manifest.get("groups"):
        out.append((manifest["groups"][0]["name"], "l"))
    return out


def run_demo(cfg: DemoConfig, overwrite: bool, on_start: Callable[[str], None],
             on_done: Callable[[Stage], None]) -> dict:
    from genls_cli.synth import generate
    from genls_cli.synth.covering import covering_seeds, scene_names
    from genls_cli.synth.planted import plant_features

    check_config(cfg)
    out = Path(cfg.out_dir)
    prepare_out_dir(out, overwrite)
    run = Runner(cfg, on_start)
    t_start = time.perf_counter()
    stages: list[Stage] = []

    def finish(stage: Stage, t0: float) -> Stage:
        stage.seconds = round(time.perf_counter() - t0, 1)
        stages.append(stage)
        on_done(stage)
        return stage

    # 1-2. scenes and their features
    t0 = time.perf_counter()
    st = Stage("scenes", 0.0, "")
    unseen = out / "unseen"
    on_start(f"scenes: the unseen scene ({cfg.preset}, seed {cfg.seed}) and the autoencoder's training scenes")
    manifest = generate(unseen, preset=cfg.preset, seed=cfg.seed)
    st.commands.append(f"genls synth {unseen} --preset {cfg.preset} --seed {cfg.seed}")
    names = scene_names(cfg.preset, cfg.seed)
    train_seeds = covering_seeds(names, "tiny", skip=cfg.seed)
    train_dirs = []
    for s in train_seeds:
        d = out / "train" / f"tiny_{s:03d}"
        generate(d, preset="tiny", seed=s)
        st.commands.append(f"genls synth {d} --preset tiny --seed {s}")
        train_dirs.append(d)
    if cfg.real_features:
        for d in [unseen, *train_dirs]:
            run.genls(st, "preprocess", d, "--sam-checkpoint", cfg.sam_checkpoint, "--sam-model", cfg.sam_model,
                      *cfg.clip_args, "--device", cfg.device, "--json")
        st.result["features"] = "real (SAM + CLIP preprocess)"
    else:
        from genls_cli.models.clip import load_clip

        embed = load_clip("genls-tiny", None).encode_text
        for d in [unseen, *train_dirs]:
            plant_features(d, embed)
        st.commands = [c + " --plant-features " + " ".join(TINY_CLIP) for c in st.commands]
        st.result["features"] = "planted (CLIP text embeddings of the ground-truth names, random-weight tiny CLIP)"
    st.result.update({"unseen": str(unseen), "training_scenes": [str(d) for d in train_dirs],
                      "unseen_names": len(names)})
    st.metric = f"1 unseen + {len(train_dirs)} training scenes, {len(names)} names to learn"
    finish(st, t0)

    # 3. one autoencoder across the training scenes
    t0 = time.perf_counter()
    st = Stage("ae-pretrain", 0.0, "")
    ae = out / "ae.safetensors"
    dims = ["--encoder-dims", "128,64", "--decoder-dims", "64,128"] if not cfg.real_features else []
    epochs = "60" if cfg.quick else "80"
    doc = run.genls(st, "ae-pretrain", *train_dirs, "-o", ae, "--latent-dim", "16", *dims, "--epochs", epochs,
                    "--batch-size", "128", "--lr", "2e-3", "--seed", str(cfg.seed), "--device", cfg.device, "--json")
    st.result = doc
    rows = sum(sc.get("features", 0) for sc in doc.get("training_scenes", []))
    st.metric = f"latent 16, {rows} features from {len(train_dirs)} scenes, cosine {doc['train']['cosine']:.3f}"
    finish(st, t0)

    # 4. on the unseen scene
    t0 = time.perf_counter()
    st = Stage("ae-eval", 0.0, "")
    doc = run.genls(st, "ae-eval", ae, unseen, "--json")
    st.result = doc
    cos = _find_number(doc, "cosine")
    st.metric = f"unseen-scene cosine {cos:.3f}" if cos is not None else "done"
    finish(st, t0)

    # 5. geometry
    t0 = time.perf_counter()
    st = Stage("fit-rgb", 0.0, "")
    rgb = unseen / "scene.ply"
    doc = run.genls(st, "fit-rgb", unseen, "-o", rgb, "--iterations", cfg.rgb_iterations, "--sh-degree", "1",
                    "--densify-from", "100", "--densify-until", str(int(cfg.rgb_iterations * 0.8)),
                    "--eval", "--save-renders", out / "renders", "--seed", cfg.seed, "--device", cfg.device, "--json")
    st.result = doc
    st.metric = f"test PSNR {doc['test']['psnr']:.2f} dB, {doc['gaussians']} Gaussians"
    finish(st, t0)

    # 6. language field
    t0 = time.perf_counter()
    st = Stage("fit-lang", 0.0, "")
    lang = unseen / "scene_lang.ply"
    doc = run.genls(st, "fit-lang", unseen, rgb, "--ae", ae, "-o", lang, "--method", "lift", "--device", cfg.device,
                    "--json")
    st.result = doc
    st.metric = f"lift, {doc.get('seconds', '?')} s"
    finish(st, t0)

    # 7. queries
    t0 = time.perf_counter()
    st = Stage("query", 0.0, "")
    queries = pick_queries(manifest)
    texts = [q for q, _ in queries]
    view = manifest["test_views"][0]
    compete = [] if cfg.real_features else ["--compete"]
    # the random tiny CLIP needs the scene's other names as negatives besides the canonical phrases
    # (eval's --compete does the same with each frame's labels); real CLIP does not
    others = [n for n in dict.fromkeys(n for lv in ("s", "m", "l") for n in manifest["levels"][lv]) if n not in texts]
    negatives = [] if cfg.real_features else [a for n in others for a in ("--negative", n)]
    q3 = run.genls(st, "query", lang, *texts, "--ae", ae, *cfg.clip_args, *compete, *negatives,
                   "-o", out / "query" / "selected.ply",
                   "--device", cfg.device)
    q2 = run.genls(st, "query", lang, *texts, "--ae", ae, *cfg.clip_args, *compete, *negatives, "--scene", unseen,
                   "--views", view,
                   "--out-dir", out / "query", "--device", cfg.device, "--json")
    st.result = {"3d": q3, "2d": q2, "queries": queries}
    found = [f"{g['query']!r} {g['count']} ({g['best_level']})" for g in q3.get("gaussians", [])]
    st.metric = "; ".join(found)
    finish(st, t0)

    # 8. benchmark protocol
    t0 = time.perf_counter()
    st = Stage("eval", 0.0, "")
    doc = run.genls(st, "eval", lang, "--scene", unseen, "--ae", ae, *cfg.clip_args, *SCALED_FILTERS, *compete,
                    "--csv", out / "eval" / "pairs.csv", "--save-vis", out / "eval", "--device", cfg.device, "--json")
    st.result = doc
    s = doc["summary"]
    st.metric = f"LERF-OVS localization {100 * s['localization']:.1f}%, IoU {100 * s['iou']:.1f}% ({s['pairs']} pairs)"
    finish(st, t0)

    # 9. the picture
    t0 = time.perf_counter()
    st = Stage("pca-viz", 0.0, "")
    doc = run.genls(st, "pca-viz", lang, "--ae", ae, "--scene", unseen, "--views", view, "--level", "m",
                    "-o", out / "pca", "--device", cfg.device, "--json")
    st.result = doc
    st.metric = f"{out / 'pca'}"
    finish(st, t0)

    overview = out / "overview.png"
    write_overview(overview, view, [
        ("ground truth", unseen / "images" / view),
        ("fit-rgb render", out / "renders" / view),
        ("language field (PCA, level m)", out / "pca" / "m" / view),
        *[(f"relevancy of {q['query']!r}", Path(q["heatmap"])) for q in q2["views"][0]["queries"]],
    ], blend_from=3)

    total = round(time.perf_counter() - t_start, 1)
    files = {
        "overview picture": str(overview),
        "unseen scene": str(unseen),
        "autoencoder": str(ae),
        "3DGS scene (loads in 3DGS viewers)": str(rgb),
        "language field": str(lang),
        "query selections (PLY per query)": str(out / "query"),
        "query heatmaps and masks": str(out / "query" / Path(view).stem),
        "eval table (CSV) and pictures": str(out / "eval"),
        "PCA pictures and coloured PLY": str(out / "pca"),
    }
    res = {x.name: x.result for x in stages}
    result = {
        "out_dir": str(out), "mode": "quick" if cfg.quick else "full", "seed": cfg.seed,
        "features": res["scenes"]["features"], "total_seconds": total,
        "stages": [{"name": x.name, "seconds": x.seconds, "metric": x.metric, "commands": x.commands} for x in stages],
        "summary": {
            "unseen_scene_cosine": _find_number(res["ae-eval"], "cosine"),
            "test_psnr": res["fit-rgb"]["test"]["psnr"],
            "gaussians": res["fit-rgb"]["gaussians"],
            "queries": [{"text": g["query"], "count": g["count"], "level": g["best_level"]}
                        for g in res["query"]["3d"].get("gaussians", [])],
            "localization": res["eval"]["summary"]["localization"],
            "iou": res["eval"]["summary"]["iou"],
        },
        "files": files,
    }
    (out / (MARKER + ".partial")).unlink(missing_ok=True)
    (out / MARKER).write_text(json.dumps(result, indent=2) + "\n")
    return result


def write_overview(path: Path, view: str, tiles: list[tuple[str, Path]], blend_from: int, scale: int = 2) -> None:
    """One picture of the demo: the view, its render, the field's PCA and the query heatmaps
    (tiles from ``blend_from`` on, laid over the first tile's image), captioned, three per row."""
    import cv2
    import numpy as np

    imgs = []
    base = cv2.imread(str(tiles[0][1]), cv2.IMREAD_COLOR)
    for k, (caption, p) in enumerate(tiles):
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            continue
        if k >= blend_from and base is not None and base.shape == img.shape:
            img = cv2.addWeighted(img, 0.65, base, 0.35, 0.0)
        img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
        bar = np.full((22, img.shape[1], 3), 255, np.uint8)
        cv2.putText(bar, caption, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        imgs.append(np.vstack([bar, img]))
    if not imgs:
        return
    h, w = max(i.shape[0] for i in imgs), max(i.shape[1] for i in imgs)
    imgs = [cv2.copyMakeBorder(i, 0, h - i.shape[0], 0, w - i.shape[1], cv2.BORDER_CONSTANT, value=(255, 255, 255))
            for i in imgs]
    cols = 3
    imgs += [np.full_like(imgs[0], 255)] * (-len(imgs) % cols)
    rows = [np.hstack(imgs[r:r + cols]) for r in range(0, len(imgs), cols)]
    title = np.full((28, rows[0].shape[1], 3), 255, np.uint8)
    cv2.putText(title, f"genls demo: unseen scene, test view {view}", (4, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55,
                (0, 0, 0), 1, cv2.LINE_AA)
    cv2.imwrite(str(path), np.vstack([title, *rows]))


def _find_number(doc, key: str):
    """The first number under ``key`` anywhere in a JSON document (ae-eval nests it per scene)."""
    if isinstance(doc, dict):
        if isinstance(doc.get(key), (int, float)):
            return float(doc[key])
        for v in doc.values():
            r = _find_number(v, key)
            if r is not None:
                return r
    elif isinstance(doc, list):
        for v in doc:
            r = _find_number(v, key)
            if r is not None:
                return r
    return None
