"""The 3D `genls query` path from the command function to the decoder, measured: a real query
runs in-process under ``sys.setprofile`` and the genls_cli files it passes through are recorded.

What counts as the path (docs/design.md, "Relevancy and queries"):

* the *chain*: the frames on the stack when the decoder is entered
  (``genls_cli/models/numpy_decoder.py: NumpyDecoder.__call__``), from the command function down;
* the *steps*: every call a chain frame makes into another genls_cli file before the decoder is
  reached, in time order; what a step does inside (e.g. open_language_field reading the sidecar
  and loading the autoencoder) is its own business and is listed, not counted;
* not counted: module bodies (imports), method and property calls on genls objects (reading the
  LangField / Queries / MapRules the path carries), and the shared helpers errors.py (raising),
  choices.py, lang_options.py (flag values), cache_root.py (the cache root from environment variables)
  and output_guard.py (the output guard every command runs).

The path must pass through at most 8 files, and never come back to a file it left.
"""

from __future__ import annotations

import inspect
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import genls_cli
from genls_cli.formats.ply import GaussianCloud, write_ply
from genls_cli.models.autoencoder import LanguageAutoencoder, save_autoencoder

ROOT = str(Path(genls_cli.__file__).resolve().parent) + os.sep
NOT_COUNTED = {"errors.py", "choices.py", "lang_options.py", "cache_root.py", "output_guard.py"}
DECODER = ("models/numpy_decoder.py", "hidden")  # every decode (features, dots, the cache) runs it
TEXTS = ["red teapot", "brown cup"]


def _rel(code) -> str | None:
    f = code.co_filename
    return f[len(ROOT) :] if f.startswith(ROOT) else None


def _genls_caller(frame):
    f = frame.f_back
    while f is not None and _rel(f.f_code) is None:
        f = f.f_back
    return f


def _is_method_call(frame) -> bool:
    code = frame.f_code
    if code.co_argcount < 1 or code.co_varnames[0] not in ("self", "cls"):
        return False
    obj = frame.f_locals.get(code.co_varnames[0])
    cls = obj if isinstance(obj, type) else type(obj)
    return cls.__module__.startswith("genls_cli")


def trace_path(call) -> dict:
    """Run ``call()`` (it calls the command function) and return {"path": [files], "side": {file:
    files its steps entered}, "raw": [every genls file entered, consecutive repeats collapsed]}."""
    events, chain = [], []

    def prof(frame, event, arg):
        if event != "call":
            return
        rel = _rel(frame.f_code)
        if rel is None or not frame.f_code.co_flags & inspect.CO_OPTIMIZED:
            return  # not genls_cli, or a module or class body (an import)
        events.append((_genls_caller(frame), frame, rel))
        if (rel, frame.f_code.co_name) == DECODER:
            f = frame
            while f is not None:
                if _rel(f.f_code) is not None:
                    chain.append(f)
                f = f.f_back
            sys.setprofile(None)

    sys.setprofile(prof)
    try:
        call()
    finally:
        sys.setprofile(None)
    assert chain, "the decoder was never entered"
    command = chain[-1]
    while command.f_code.co_name != "query" or not _rel(command.f_code).startswith("commands/"):
        chain.pop()
        command = chain[-1]
    on_chain = set(map(id, chain))
    path, side = [_rel(command.f_code)], {}
    for caller, frame, rel in events:
        if caller is None or id(caller) not in on_chain:  # inside a step: note which file it entered
            step = caller
            while step is not None and (step.f_back is None or id(_genls_caller(step)) not in on_chain):
                step = _genls_caller(step)
            if step is not None and rel != _rel(step.f_code):
                side.setdefault(_rel(step.f_code), set()).add(rel)
            continue
        if rel == _rel(caller.f_code):
            continue  # a call within the file the path is in
        if id(frame) not in on_chain and (rel in NOT_COUNTED or _is_method_call(frame)):
            continue
        if path[-1] != rel:
            path.append(rel)
    raw = []
    for _, _, rel in events:
        if not raw or raw[-1] != rel:
            raw.append(rel)
    return {"path": path, "side": {k: sorted(v) for k, v in side.items()}, "raw": raw}


def _field(tmp: Path, grouped: bool) -> tuple[Path, Path]:
    torch.manual_seed(0)
    ae = LanguageAutoencoder(in_dim=512, latent_dim=8, encoder_dims=[32], decoder_dims=[32, 512]).eval()
    ae_path = tmp / "ae.safetensors"
    sha = save_autoencoder(ae_path, ae, {})
    rng = np.random.default_rng(1)
    n = 400
    if grouped:  # 15 tight clusters of 20 and 100 loners: grouped evaluation, the loners decoded
        lat = np.repeat(rng.standard_normal((15, 8)), 20, axis=0) + 1e-6 * rng.standard_normal((300, 8))
        lat = np.concatenate([lat, rng.standard_normal((n - 300, 8))])
    else:  # scattered: the rank-128 feature cache serves them
        lat = rng.standard_normal((n, 8))
    lat = (lat / np.linalg.norm(lat, axis=1, keepdims=True)).astype(np.float32)
    cloud = GaussianCloud(
        means=rng.standard_normal((n, 3)).astype(np.float32),
        sh=np.zeros((n, 1, 3), np.float32),
        opacity_logits=np.zeros(n, np.float32),
        log_scales=np.zeros((n, 3), np.float32),
        quats=np.tile(np.float32([1, 0, 0, 0]), (n, 1)),
        lang={"s": lat, "m": -lat},
        meta={"ae_sha256": sha},
    )
    write_ply(tmp / "f.ply", cloud)
    return tmp / "f.ply", ae_path


def _reference_counts(ply: Path, ae_path: Path, threshold: float) -> dict:
    """Per query, the best level's count by hand: decoder on unit latents, LERF relevancy."""
    from genls_cli.formats.ply import read_ply
    from genls_cli.models.autoencoder import load_autoencoder
    from genls_cli.models.clip import load_clip

    clip = load_clip("genls-tiny", None)
    t = np.asarray(clip.encode_text(TEXTS + ["object", "things", "stuff", "texture"]), np.float64)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    ae, _ = load_autoencoder(ae_path)
    cloud = read_ply(ply)
    feats = {}
    for lv, z in cloud.lang.items():
        with torch.no_grad():
            f = ae.decoder(torch.from_numpy(z / np.linalg.norm(z, axis=1, keepdims=True))).double().numpy()
        feats[lv] = f / np.linalg.norm(f, axis=1, keepdims=True)
    out = {}
    for qi, text in enumerate(TEXTS):
        per = {}
        for lv, f in feats.items():
            rel = 1 / (1 + np.exp(-10 * (f @ t[qi] - (f @ t[len(TEXTS) :].T).max(1))))
            per[lv] = (rel.max(), int((rel > threshold).sum()))
        top = max(m for m, _ in per.values())
        tied = [lv for lv in feats if per[lv][0] >= top - 1e-4]  # ties go to the larger selection
        out[text] = per[max(tied, key=lambda lv: per[lv][1])][1]
    return out


@pytest.mark.parametrize("grouped", [False, True], ids=["feature-cache", "grouped"])
def test_3d_query_path_is_short_and_linear(tmp_path, monkeypatch, capsys, grouped):
    from genls_cli.commands.query import query

    monkeypatch.setenv("GENLS_QUERY_CACHE", str(tmp_path / "cache"))
    ply, ae = _field(tmp_path, grouped)
    threshold = 0.5

    def run():
        query(
            ply, list(TEXTS), ae=ae, clip_model="genls-tiny", clip_pretrained="none", threshold=threshold, device="cpu"
        )

    got = trace_path(run)
    doc = json.loads(capsys.readouterr().out)
    path = got["path"]
    sys.stderr.write(
        f"\npath ({len(path)} files): {' -> '.join(path)}\nside trips: {got['side']}\n"
        f"raw: {len(got['raw'])} segments, {len(set(got['raw']))} files\n"
    )
    assert path[0] == "commands/query.py" and path[-1] == "models/numpy_decoder.py"
    assert len(set(path)) == len(path), f"the path comes back to a file it left: {path}"
    assert len(path) <= 8, path
    assert ("query/groups.py" in path) == grouped  # the method the field's latents call for
    # the traced run is a real query: its selections are the hand-computed ones
    ref = _reference_counts(ply, ae, threshold)
    assert {g["query"]: g["count"] for g in doc["gaussians"]} == ref
    assert any(v > 0 for v in ref.values())


@pytest.mark.parametrize("grouped", [False, True], ids=["feature-cache", "grouped"])
def test_a_3d_query_process_never_imports_torch(tmp_path, grouped):
    """The 3D engine is numpy: a whole `genls query` process imports no torch (1.5 s of a 2-core
    machine). New texts are encoded by CLIP in a child process, which fills the text store while
    the field opens and then stores CLIP's text tower; the next query reads the store and starts
    no child, and one with a new text encodes it with that tower, in numpy."""
    from conftest import run_genls

    ply, ae = _field(tmp_path, grouped)
    store = tmp_path / "cache" / "text"
    env = {"GENLS_QUERY_CACHE": str(tmp_path / "cache"), "PYTHONPROFILEIMPORTTIME": "1"}
    args = ("query", ply, *TEXTS, "--ae", ae, "--clip-model", "genls-tiny", "--clip-pretrained", "none")

    def imported(proc) -> set[str]:
        assert proc.returncode == 0, proc.stderr[-2000:]
        return {line.rsplit("|", 1)[-1].strip() for line in proc.stderr.splitlines() if line.startswith("import time:")}

    first = run_genls(*args, env=env)
    stored = sorted(store.glob("*.npy"))
    again = run_genls(*args, env=env)
    assert "torch" not in imported(first) and "torch" not in imported(again)
    # the texts were encoded (the queries and the 4 canonical phrases), not by this process: by its child
    assert len(stored) == len(TEXTS) + 4
    assert sorted(store.glob("*.npy")) == stored
    assert json.loads(again.stdout)["gaussians"] == json.loads(first.stdout)["gaussians"]
    # the child went on to store CLIP's text tower: a query with a new text loads no CLIP either
    deadline = time.monotonic() + 120
    while not list(store.glob("towers/*/manifest.json")) and time.monotonic() < deadline:
        time.sleep(0.2)
    new = run_genls("query", ply, "green apple", *args[2:], env=env)
    assert "torch" not in imported(new) and "genls_cli.models.numpy_text" in imported(new)
    (added,) = set(store.glob("*.npy")) - set(stored)
    from genls_cli.models.clip import load_clip

    ref = load_clip("genls-tiny", "none").encode_text(["green apple"])[0]
    assert float(np.abs(np.load(added) - ref).max()) < 1e-5


def test_a_failing_text_encoder_child_leaves_the_error_to_the_query(tmp_path):
    """CLIP weights that do not load: the child fails silently, the query loads CLIP itself and
    says what is wrong in one line, and nothing is stored."""
    from conftest import assert_one_line_error, run_genls

    ply, ae = _field(tmp_path, True)
    missing = tmp_path / "nowhere" / "open_clip_pytorch_model.bin"
    proc = run_genls(
        "query",
        ply,
        *TEXTS,
        "--ae",
        ae,
        "--clip-model",
        "genls-tiny",
        "--clip-pretrained",
        missing,
        env={"GENLS_QUERY_CACHE": str(tmp_path / "cache")},
    )
    assert_one_line_error(proc, "--clip-pretrained", str(missing))
    assert not list((tmp_path / "cache").glob("text/*.npy"))
