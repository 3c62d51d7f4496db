"""SIGTERM is Ctrl-C: a real running genls gets SIGTERM, saves its state, exits 143 with one line.

Each end-to-end case starts the CLI as a user would, waits for a progress marker (a line on
stderr, or the first output file), sends SIGTERM, then checks: exit code 143, one
``genls: error:`` line, no traceback and no native stack dump (glog's failure handler, installed by
pycolmap, prints ``*** SIGTERM received``), and a saved state that a rerun continues from. The
in-process cases check the deferral: the stop happens at an iteration boundary and the resumed run
reaches the same state as an uninterrupted one.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest
import torch
from conftest import ROOT, assert_one_line_error, run_genls

from genls_cli import signals

ENV = {"OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}


def start_genls(*args, cwd=None) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""), COLUMNS="200", **ENV)
    return subprocess.Popen(
        [sys.executable, "-m", "genls_cli", *map(str, args)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        cwd=cwd,
    )


def wait_for_line(proc: subprocess.Popen, marker: str, timeout: float = 120) -> list[str]:
    """stderr lines up to and including the first one containing ``marker``."""
    lines, t0 = [], time.time()
    while time.time() - t0 < timeout:
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line)
        if marker in line:
            return lines
    proc.kill()
    raise AssertionError(f"no {marker!r} on stderr: {''.join(lines)}")


def terminate(proc: subprocess.Popen, seen: list[str] = ()) -> subprocess.CompletedProcess:
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    done = subprocess.CompletedProcess(proc.args, proc.returncode, out, "".join(seen) + err)
    assert done.returncode == 143, done.stderr
    assert_one_line_error(done, "SIGTERM")
    assert "*** " not in done.stderr and "received at time" not in done.stderr, done.stderr  # no glog dump
    return done


# ---------------------------------------------------------------------------- in process: the deferral


def test_pycolmap_import_leaves_the_signal_handlers(tiny_scene):
    code = (
        "import signal, ctypes\n"
        "from genls_cli.signals import preserved_handlers, import_pycolmap\n"
        "libc = ctypes.CDLL(None)\n"
        "def h(s):\n"
        "    b = ctypes.create_string_buffer(512); libc.sigaction(int(s), None, b)\n"
        "    return b.raw[:8]\n"
        "before = {s: h(s) for s in signal.Signals}\n"
        "import_pycolmap()\n"
        "from genls_cli.scenes import load_scene\n"
        f"load_scene({str(tiny_scene)!r})\n"
        "print(sorted(s.name for s in signal.Signals if h(s) != before[s]))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"
    # and a plain `import pycolmap` does take SIGTERM over (what the restore is for)
    plain = code.replace("import_pycolmap()\n", "import pycolmap\n")
    proc = subprocess.run(
        [sys.executable, "-c", plain],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
    )
    assert "SIGTERM" in proc.stdout


def test_sigterm_in_fit_rgb_stops_at_an_iteration_boundary(tiny_scene, one_torch_thread):
    from genls_cli.fitting.rgb import RGBConfig, RGBTrainer, train
    from genls_cli.scenes import load_scene

    cfg = RGBConfig(iterations=40, sh_degree=1, sh_interval=10, densify_from=5, densify_interval=5, seed=0)
    ref = RGBTrainer(load_scene(tiny_scene), cfg)
    train(ref, 12)

    tr = RGBTrainer(load_scene(tiny_scene), cfg)
    previous = signals.install()
    try:

        def on_step(it, info):
            if it == 7:
                os.kill(os.getpid(), signal.SIGTERM)  # arrives inside the loop, acted on after iteration 7

        with pytest.raises(KeyboardInterrupt):
            train(tr, 40, on_step)
    finally:
        signals.restore(previous)
    assert tr.iteration == 7 and signals.exit_code() == 143
    train(tr, 12)
    for k, v in ref.gaussians.params().items():
        torch.testing.assert_close(tr.gaussians.params()[k], v, rtol=0, atol=0)


def test_sigterm_mid_epoch_in_ae_training_resumes_to_the_same_weights(tmp_path, one_torch_thread):
    from genls_cli.ae.config import TrainConfig
    from genls_cli.ae.data import scan_scenes
    from genls_cli.ae.synthetic import write_synthetic_scenes
    from genls_cli.ae.train import resume_path, train_autoencoder
    from genls_cli.errors import Interrupted

    train = scan_scenes(write_synthetic_scenes(tmp_path / "s", 2, intrinsic_dim=4, images=2, masks_per_image=64))
    cfg = TrainConfig(
        latent_dim=4, encoder_dims=(32,), decoder_dims=(32,), epochs=3, batch_size=32, patience=0, buffer_rows=96
    )
    ref = train_autoencoder(train, [], cfg, tmp_path / "ref.safetensors")

    out = tmp_path / "ae.safetensors"
    previous = signals.install()
    try:

        def on_event(event, **kw):
            if event == "step" and kw["epoch"] == 1 and kw["step"] == 2:
                os.kill(os.getpid(), signal.SIGTERM)

        with pytest.raises(Interrupted, match=r"epoch 2 step 3"):
            train_autoencoder(train, [], cfg, out, on_event=on_event)
    finally:
        signals.restore(previous)
    assert out.is_file() and resume_path(out).is_file()
    res = train_autoencoder(train, [], cfg, out, resume=True)
    assert res.resumed_from_epoch == 1 and res.weights_sha256 == ref.weights_sha256
    assert not resume_path(out).exists()


# ---------------------------------------------------------------------------- real runs


@pytest.mark.slow
def test_sigterm_during_fit_rgb(tiny_scene, tmp_path):
    from genls_cli.formats.ply import read_ply

    out = tmp_path / "scene.ply"
    proc = start_genls("fit-rgb", tiny_scene, "-o", out, "--iterations", "100000", "--sh-degree", "1")
    seen = wait_for_line(proc, "fit-rgb:")  # the loop starts right after this line
    time.sleep(2)  # some iterations in
    done = terminate(proc, seen)
    it = int(re.search(r"at iteration (\d+)", done.stderr).group(1))
    assert "--resume" in done.stderr and read_ply(out).num > 0
    again = run_genls(
        "fit-rgb", tiny_scene, "-o", out, "--iterations", it + 3, "--sh-degree", "1", "--resume", "--json", env=ENV
    )
    assert again.returncode == 0, again.stderr
    doc = json.loads(again.stdout)
    assert doc["resumed_from"] == it and doc["iterations"] == it + 3


@pytest.mark.slow
def test_sigterm_during_ae_pretrain(tmp_path):
    from genls_cli.ae.synthetic import write_synthetic_scenes
    from genls_cli.models.autoencoder import load_autoencoder

    scenes = write_synthetic_scenes(tmp_path / "s", 2, intrinsic_dim=4, images=2, masks_per_image=200)
    out = tmp_path / "ae.safetensors"
    args = [
        "ae-pretrain",
        *scenes,
        "-o",
        out,
        "--latent-dim",
        "4",
        "--encoder-dims",
        "32",
        "--decoder-dims",
        "32",
        "--batch-size",
        "16",
        "--buffer-rows",
        "64",
        "--device",
        "cpu",
    ]
    proc = start_genls(*args, "--epochs", "100000")
    seen = wait_for_line(proc, "steps per epoch")
    time.sleep(1)
    done = terminate(proc, seen)
    assert "--resume" in done.stderr
    load_autoencoder(out)  # a valid checkpoint
    m = re.search(r"at epoch (\d+) step (\d+)|at the end of epoch (\d+)", done.stderr)
    epochs = int(m.group(1) or m.group(3)) + 1
    again = run_genls(*args, "--epochs", epochs, "--resume", "--json", env=ENV)
    assert again.returncode == 0, again.stderr
    assert "resuming" in again.stderr
    assert json.loads(again.stdout)["epochs_run"] == epochs


@pytest.mark.slow
def test_sigterm_during_preprocess(tmp_path):
    from test_preprocess import TINY, make_scene

    from genls_cli.formats.features import read_features

    scene = make_scene(tmp_path / "scene", n=4)
    proc = start_genls("preprocess", scene, *TINY)
    lf = scene / "language_features"
    t0 = time.time()
    while not (lf.is_dir() and any(p.suffix == ".npz" for p in lf.iterdir())):
        assert proc.poll() is None and time.time() - t0 < 120, proc.stderr.read() if proc.poll() is not None else ""
        time.sleep(0.05)
    done = terminate(proc)
    assert "run the same command again" in done.stderr
    files = sorted(lf.iterdir())
    assert files and all(p.suffix == ".npz" for p in files), files  # no temp file left
    for p in files:
        read_features(p)
    if len(files) == 4:
        pytest.skip("the run finished before SIGTERM arrived")
    again = run_genls("preprocess", scene, *TINY, "--json", env=ENV)
    assert again.returncode == 0, again.stderr
    doc = json.loads(again.stdout)
    assert doc["images"]["skipped"] == len(files) and doc["images"]["done"] == 4 - len(files)
