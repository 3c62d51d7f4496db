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
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from genls_cli.errors import GenlsError
from genls_cli.models.clip import DEFAULT_CLIP_MODEL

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
    clip_model: str = DEFAULT_CLIP_MODEL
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


def check_config(cfg: DemoConfig, overwrite: bool = False) -> None:
    """The flags and the output folder, before any work."""
    from genls_cli.output_guard import check_outputs

    out, sam = Path(cfg.out_dir), cfg.sam_checkpoint
    check_outputs(dirs=[out], reads=[sam])
    if overwrite and sam is not None and out.resolve() in Path(sam).resolve().parents:
        raise GenlsError(f"{out}: holds --sam-checkpoint {sam}; --overwrite would delete it")
    if cfg.sam_checkpoint is not None and not cfg.clip_pretrained:
        raise GenlsError("--sam-checkpoint needs --clip-pretrained too (the real preprocess uses SAM and CLIP weights)")
    if cfg.clip_pretrained and cfg.sam_checkpoint is None:
        raise GenlsError("--clip-pretrained needs --sam-checkpoint too (the real preprocess uses SAM and CLIP weights)")
    if cfg.sam_checkpoint is not None and not Path(cfg.sam_checkpoint).is_file():
        raise GenlsError(f"{cfg.sam_checkpoint}: SAM checkpoint not found")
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
    """Runs genls commands in subprocesses, records them, reports their JSON. The children's
    progress lines (genls_cli.terminal: their stderr is a pipe) go to ``on_progress`` as they come."""

    def __init__(
        self, cfg: DemoConfig, on_start: Callable[[str], None], on_progress: Callable[[str], None] | None = None
    ):
        self.cfg = cfg
        self.on_start = on_start
        self.on_progress = on_progress
        self.env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[1])
        self.env["PYTHONPATH"] = root + os.pathsep + self.env.get("PYTHONPATH", "")

    def genls(self, stage: Stage, *args, json_out: bool = True) -> dict:
        args = [str(a) for a in args]
        stage.commands.append("genls " + " ".join(_quote(a) for a in args))
        self.on_start(f"{stage.name}: genls {args[0]}")
        proc = self._run(args)
        if proc.returncode != 0:
            tail = (proc.stderr or "").strip().splitlines()
            why = next((ln for ln in reversed(tail) if ln.startswith("genls: error:")), tail[-1] if tail else "")
            if proc.returncode == 130:
                from genls_cli.errors import Interrupted

                raise Interrupted(f"demo interrupted during {stage.name}; rerun with --overwrite")
            raise GenlsError(
                f"demo stage {stage.name} failed ({' '.join(args[:2])}): {why.replace('genls: error: ', '')}"
            )
        if not json_out:
            return {}
        out = proc.stdout.strip()
        return json.loads(out) if out else {}

    def _run(self, args: list[str]) -> subprocess.CompletedProcess:
        """The child with stdout captured; its stderr read line by line (progress lines passed on)
        unless --verbose shows it as it is."""
        import threading

        from genls_cli.terminal import PROGRESS_LINE

        cmd = [sys.executable, "-m", "genls_cli", *args]
        if self.cfg.verbose:
            return subprocess.run(cmd, env=self.env, text=True, stdout=subprocess.PIPE)
        with subprocess.Popen(cmd, env=self.env, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE) as child:
            out: list[str] = []
            reader = threading.Thread(target=lambda: out.append(child.stdout.read()), daemon=True)
            reader.start()
            err = []
            for line in child.stderr:
                err.append(line)
                if self.on_progress is not None and PROGRESS_LINE.match(line):
                    self.on_progress(line.rstrip("\n"))
            reader.join()
            child.wait()
        return subprocess.CompletedProcess(cmd, child.returncode, "".join(out), "".join(err))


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


@dataclass
class DemoRun:
    """What the stages share: the settings, the subprocess runner, the paths, earlier results."""

    cfg: DemoConfig
    run: Runner
    out: Path
    manifest: dict = field(default_factory=dict)
    train_dirs: list[Path] = field(default_factory=list)
    results: dict[str, dict] = field(default_factory=dict)

    @property
    def unseen(self) -> Path:
        return self.out / "unseen"

    @property
    def ae(self) -> Path:
        return self.out / "ae.safetensors"

    @property
    def rgb(self) -> Path:
        return self.unseen / "scene.ply"

    @property
    def lang(self) -> Path:
        return self.unseen / "scene_lang.ply"

    @property
    def view(self) -> str:
        return self.manifest["test_views"][0]

    @property
    def compete(self) -> list[str]:
        return [] if self.cfg.real_features else ["--compete"]


def stage_scenes(d: DemoRun, st: Stage) -> None:
    """1-2. The unseen scene, the autoencoder's training scenes, and their features."""
    from genls_cli.synth import generate
    from genls_cli.synth.covering import covering_seeds, scene_names
    from genls_cli.synth.planted import plant_features

    cfg = d.cfg
    d.run.on_start(f"scenes: the unseen scene ({cfg.preset}, seed {cfg.seed}) and the autoencoder's training scenes")
    d.manifest = generate(d.unseen, preset=cfg.preset, seed=cfg.seed)
    st.commands.append(f"genls synth {d.unseen} --preset {cfg.preset} --seed {cfg.seed}")
    names = scene_names(cfg.preset, cfg.seed)
    for s in covering_seeds(names, "tiny", skip=cfg.seed):
        sd = d.out / "train" / f"tiny_{s:03d}"
        generate(sd, preset="tiny", seed=s)
        st.commands.append(f"genls synth {sd} --preset tiny --seed {s}")
        d.train_dirs.append(sd)
    if cfg.real_features:
        for sd in [d.unseen, *d.train_dirs]:
            d.run.genls(
                st,
                "preprocess",
                sd,
                "--sam-checkpoint",
                cfg.sam_checkpoint,
                "--sam-model",
                cfg.sam_model,
                *cfg.clip_args,
                "--device",
                cfg.device,
                "--json",
            )
        st.result["features"] = "real (SAM + CLIP preprocess)"
    else:
        from genls_cli.models.clip import load_clip

        embed = load_clip("genls-tiny", None).encode_text
        for sd in [d.unseen, *d.train_dirs]:
            plant_features(sd, embed)
        st.commands = [c + " --plant-features " + " ".join(TINY_CLIP) for c in st.commands]
        st.result["features"] = "planted (CLIP text embeddings of the ground-truth names, random-weight tiny CLIP)"
    st.result.update(
        {"unseen": str(d.unseen), "training_scenes": [str(x) for x in d.train_dirs], "unseen_names": len(names)}
    )
    st.metric = f"1 unseen + {len(d.train_dirs)} training scenes, {len(names)} names to learn"


def stage_ae_pretrain(d: DemoRun, st: Stage) -> None:
    """3. ONE autoencoder across the training scenes."""
    dims = ["--encoder-dims", "128,64", "--decoder-dims", "64,128"] if not d.cfg.real_features else []
    epochs = "60" if d.cfg.quick else "80"
    doc = st.result = d.run.genls(
        st,
        "ae-pretrain",
        *d.train_dirs,
        "-o",
        d.ae,
        "--latent-dim",
        "16",
        *dims,
        "--epochs",
        epochs,
        "--batch-size",
        "128",
        "--lr",
        "2e-3",
        "--seed",
        str(d.cfg.seed),
        "--device",
        d.cfg.device,
        "--json",
    )
    rows = sum(sc.get("features", 0) for sc in doc.get("training_scenes", []))
    st.metric = f"latent 16, {rows} features from {len(d.train_dirs)} scenes, cosine {doc['train']['cosine']:.3f}"


def stage_ae_eval(d: DemoRun, st: Stage) -> None:
    """4. How well it compresses the unseen scene's features."""
    st.result = d.run.genls(st, "ae-eval", d.ae, d.unseen, "--json")
    cos = _find_number(st.result, "cosine")
    st.metric = f"unseen-scene cosine {cos:.3f}" if cos is not None else "done"


def stage_fit_rgb(d: DemoRun, st: Stage) -> None:
    """5. Geometry."""
    it = d.cfg.rgb_iterations
    doc = st.result = d.run.genls(
        st,
        "fit-rgb",
        d.unseen,
        "-o",
        d.rgb,
        "--iterations",
        it,
        "--sh-degree",
        "1",
        "--densify-from",
        "100",
        "--densify-until",
        str(int(it * 0.8)),
        "--eval",
        "--save-renders",
        d.out / "renders",
        "--seed",
        d.cfg.seed,
        "--device",
        d.cfg.device,
        "--json",
    )
    st.metric = f"test PSNR {doc['test']['psnr']:.2f} dB, {doc['gaussians']} Gaussians"


def stage_fit_lang(d: DemoRun, st: Stage) -> None:
    """6. The language field, by lift: nothing trained per scene but the geometry."""
    doc = st.result = d.run.genls(
        st,
        "fit-lang",
        d.unseen,
        d.rgb,
        "--ae",
        d.ae,
        "-o",
        d.lang,
        "--method",
        "lift",
        "--device",
        d.cfg.device,
        "--json",
    )
    st.metric = f"lift, {doc.get('seconds', '?')} s"


def stage_query(d: DemoRun, st: Stage) -> None:
    """7. A part, an object and a group: Gaussians in 3D, heatmaps and masks in 2D."""
    queries = pick_queries(d.manifest)
    texts = [q for q, _ in queries]
    # the random tiny CLIP needs the scene's other names as negatives besides the canonical phrases
    # (eval's --compete does the same with each frame's labels); real CLIP does not
    names = dict.fromkeys(n for lv in ("s", "m", "l") for n in d.manifest["levels"][lv])
    negatives = [] if d.cfg.real_features else [a for n in names if n not in texts for a in ("--negative", n)]
    common = [d.lang, *texts, "--ae", d.ae, *d.cfg.clip_args, *d.compete, *negatives]
    q3 = d.run.genls(st, "query", *common, "-o", d.out / "query" / "selected.ply", "--device", d.cfg.device)
    q2 = d.run.genls(
        st,
        "query",
        *common,
        "--scene",
        d.unseen,
        "--views",
        d.view,
        "--out-dir",
        d.out / "query",
        "--device",
        d.cfg.device,
        "--json",
    )
    st.result = {"3d": q3, "2d": q2, "queries": queries}
    st.metric = "; ".join(f"{g['query']!r} {g['count']} ({g['best_level']})" for g in q3.get("gaussians", []))


def stage_eval(d: DemoRun, st: Stage) -> None:
    """8. The LERF-OVS protocol on the held-out views."""
    doc = st.result = d.run.genls(
        st,
        "eval",
        d.lang,
        "--scene",
        d.unseen,
        "--ae",
        d.ae,
        *d.cfg.clip_args,
        *SCALED_FILTERS,
        *d.compete,
        "--csv",
        d.out / "eval" / "pairs.csv",
        "--save-vis",
        d.out / "eval",
        "--device",
        d.cfg.device,
        "--json",
    )
    s = doc["summary"]
    st.metric = f"LERF-OVS localization {100 * s['localization']:.1f}%, IoU {100 * s['iou']:.1f}% ({s['pairs']} pairs)"


def stage_pca_viz(d: DemoRun, st: Stage) -> None:
    """9. A picture of the language field."""
    st.result = d.run.genls(
        st,
        "pca-viz",
        d.lang,
        "--ae",
        d.ae,
        "--scene",
        d.unseen,
        "--views",
        d.view,
        "--level",
        "m",
        "-o",
        d.out / "pca",
        "--device",
        d.cfg.device,
        "--json",
    )
    st.metric = f"{d.out / 'pca'}"


STAGES: list[tuple[str, Callable[[DemoRun, Stage], None]]] = [
    ("scenes", stage_scenes),
    ("ae-pretrain", stage_ae_pretrain),
    ("ae-eval", stage_ae_eval),
    ("fit-rgb", stage_fit_rgb),
    ("fit-lang", stage_fit_lang),
    ("query", stage_query),
    ("eval", stage_eval),
    ("pca-viz", stage_pca_viz),
]


def run_demo(
    cfg: DemoConfig,
    overwrite: bool,
    on_start: Callable[[str], None],
    on_done: Callable[[Stage], None],
    on_progress: Callable[[str], None] | None = None,
) -> dict:
    """Every stage of :data:`STAGES` in order, then the overview picture and ``demo.json``.
    ``on_progress`` gets the stages' progress lines as they come."""
    check_config(cfg, overwrite)
    out = Path(cfg.out_dir)
    prepare_out_dir(out, overwrite)
    d = DemoRun(cfg, Runner(cfg, on_start, on_progress), out)
    t_start = time.perf_counter()
    stages: list[Stage] = []
    for name, step in STAGES:
        t0 = time.perf_counter()
        st = Stage(name, 0.0, "")
        step(d, st)
        st.seconds = round(time.perf_counter() - t0, 1)
        d.results[name] = st.result
        stages.append(st)
        on_done(st)
    overview = out / "overview.png"
    write_overview(
        overview,
        d.view,
        [
            ("ground truth", d.unseen / "images" / d.view),
            ("fit-rgb render", out / "renders" / d.view),
            ("language field (PCA, level m)", out / "pca" / "m" / d.view),
            *[
                (f"relevancy of {q['query']!r}", Path(q["heatmap"]))
                for q in d.results["query"]["2d"]["views"][0]["queries"]
            ],
        ],
        blend_from=3,
    )
    result = summarize(d, stages, overview, round(time.perf_counter() - t_start, 1))
    (out / (MARKER + ".partial")).unlink(missing_ok=True)
    (out / MARKER).write_text(json.dumps(result, indent=2) + "\n")
    return result


def summarize(d: DemoRun, stages: list[Stage], overview: Path, total: float) -> dict:
    """``demo.json``: the stages with their commands, the key figures, and where every file is."""
    out, res = d.out, d.results
    files = {
        "overview picture": str(overview),
        "unseen scene": str(d.unseen),
        "autoencoder": str(d.ae),
        "3DGS scene (loads in 3DGS viewers)": str(d.rgb),
        "language field": str(d.lang),
        "query selections (PLY per query)": str(out / "query"),
        # where genls query says it wrote them (it names a view's folder: Camera.output_name)
        "query heatmaps and masks": str(Path(res["query"]["2d"]["views"][0]["queries"][0]["heatmap"]).parent),
        "eval table (CSV) and pictures": str(out / "eval"),
        "PCA pictures and coloured PLY": str(out / "pca"),
    }
    return {
        "out_dir": str(out),
        "mode": "quick" if d.cfg.quick else "full",
        "seed": d.cfg.seed,
        "features": res["scenes"]["features"],
        "total_seconds": total,
        "stages": [{"name": x.name, "seconds": x.seconds, "metric": x.metric, "commands": x.commands} for x in stages],
        "summary": {
            "unseen_scene_cosine": _find_number(res["ae-eval"], "cosine"),
            "test_psnr": res["fit-rgb"]["test"]["psnr"],
            "gaussians": res["fit-rgb"]["gaussians"],
            "queries": [
                {"text": g["query"], "count": g["count"], "level": g["best_level"]}
                for g in res["query"]["3d"].get("gaussians", [])
            ],
            "localization": res["eval"]["summary"]["localization"],
            "iou": res["eval"]["summary"]["iou"],
        },
        "files": files,
    }


def write_overview(path: Path, view: str, tiles: list[tuple[str, Path]], blend_from: int, scale: int = 2) -> None:
    """One picture of the demo: the view, its render, the field's PCA and the query heatmaps
    (tiles from ``blend_from`` on, laid over the first tile's image), captioned, three per row."""
    import cv2
    import numpy as np

    from genls_cli.formats.images import write_png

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
    imgs = [
        cv2.copyMakeBorder(i, 0, h - i.shape[0], 0, w - i.shape[1], cv2.BORDER_CONSTANT, value=(255, 255, 255))
        for i in imgs
    ]
    cols = 3
    imgs += [np.full_like(imgs[0], 255)] * (-len(imgs) % cols)
    rows = [np.hstack(imgs[r : r + cols]) for r in range(0, len(imgs), cols)]
    title = np.full((28, rows[0].shape[1], 3), 255, np.uint8)
    cv2.putText(
        title,
        f"genls demo: unseen scene, test view {view}",
        (4, 20),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.55,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    write_png(path, np.vstack([title, *rows]), bgr=True)


def report(result: dict) -> list:
    """What ``genls demo`` shows at the end (rich renderables): the features used, the stages
    with their times and key figures, and where every file is."""
    from rich.table import Table
    from rich.text import Text

    table = Table(title=f"genls demo ({result['mode']}), {result['total_seconds']:.0f} s")
    for col in ("stage", "time (s)", "key metric"):
        table.add_column(col)
    for st in result["stages"]:
        table.add_row(st["name"], f"{st['seconds']:.1f}", st["metric"])
    files = Table(title="where everything is", show_header=False)
    for what, path in result["files"].items():
        files.add_row(what, path)
    return [
        Text.from_markup(f"\n[bold]Features:[/bold] {result['features']}."),
        table,
        files,
        Text(f"Every command the demo ran is in {Path(result['out_dir']) / MARKER} (stages[].commands)."),
    ]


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
