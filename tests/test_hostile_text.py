"""The last hostile inputs of issue 24: query texts that are not UTF-8 (argv, stdin) and a language
PLY whose opacities are NaN, queried in 3D."""

from __future__ import annotations

import io
import os
import subprocess
import sys

import numpy as np
import torch
from conftest import ROOT, assert_one_line_error

from genls_cli.formats.ply import GaussianCloud, write_ply

TINY_CLIP = ["--clip-model", "genls-tiny", "--clip-pretrained", "none"]


def _genls(args: list, tmp_path, stdin: bytes | None = None) -> subprocess.CompletedProcess:
    """genls with argv given as bytes where they are bytes (what a Latin-1 terminal passes)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), GENLS_QUERY_CACHE=str(tmp_path / "qcache"), COLUMNS="200")
    argv = [
        sys.executable.encode(),
        b"-m",
        b"genls_cli",
        *(a if isinstance(a, bytes) else str(a).encode() for a in args),
    ]
    proc = subprocess.run(argv, input=stdin, capture_output=True, env=env)
    return subprocess.CompletedProcess(proc.args, proc.returncode, proc.stdout.decode(), proc.stderr.decode())


def _field(tmp_path, nan_opacity: int = 0):
    from genls_cli.models.autoencoder import LanguageAutoencoder, save_autoencoder

    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    n = 300
    ae = LanguageAutoencoder(in_dim=512, latent_dim=4, encoder_dims=[8], decoder_dims=[8])
    opacity = np.zeros(n, np.float32)
    cloud = GaussianCloud(
        means=rng.standard_normal((n, 3)).astype(np.float32),
        sh=np.zeros((n, 1, 3), np.float32),
        opacity_logits=opacity,
        log_scales=np.zeros((n, 3), np.float32),
        quats=np.tile(np.float32([1, 0, 0, 0]), (n, 1)),
        lang={"m": rng.standard_normal((n, 4)).astype(np.float32)},
        meta={"ae_sha256": save_autoencoder(tmp_path / "ae.safetensors", ae, {})},
    )
    ply = tmp_path / "f.ply"
    write_ply(ply, cloud)
    if nan_opacity:  # damage the file as a broken writer would: plyfile, not genls's checked writer
        from plyfile import PlyData

        data = PlyData.read(io.BytesIO(ply.read_bytes()))
        data["vertex"].data["opacity"][:nan_opacity] = np.nan
        comments = data.comments
        PlyData([data["vertex"]], text=False, byte_order="<", comments=comments).write(str(ply))
    return ply, tmp_path / "ae.safetensors"


def test_query_text_that_is_not_utf8_is_one_line_on_argv_and_stdin(tmp_path):
    ply, ae = _field(tmp_path)
    latin1 = "théière".encode("latin-1")  # b'th\xe9i\xe8re': not UTF-8
    proc = _genls(["query", ply, b"red " + latin1, "--ae", ae, *TINY_CLIP], tmp_path)
    assert_one_line_error(proc, "query 1 is not valid UTF-8", "e9", "iconv")
    proc = _genls(["query", ply, "--stdin", "--ae", ae, *TINY_CLIP], tmp_path, stdin=b"teapot\n" + latin1 + b"\n")
    assert_one_line_error(proc, "query 2 is not valid UTF-8", "e9 e8")
    proc = _genls(["query", ply, "teapot", "--negative", latin1, "--ae", ae, *TINY_CLIP], tmp_path)
    assert_one_line_error(proc, "--negative 1 is not valid UTF-8")
    # the same text in UTF-8 is a query like any other
    proc = _genls(["query", ply, "théière".encode(), "--ae", ae, *TINY_CLIP, "--json"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert '"théière"' in proc.stdout or "th\\u00e9i\\u00e8re" in proc.stdout


def test_query_of_a_ply_with_nan_opacities_says_so_once(tmp_path):
    ply, ae = _field(tmp_path, nan_opacity=3)
    for _ in range(2):  # the first query builds the sidecar, the second reads it: both say so
        proc = _genls(["query", ply, "teapot", "--ae", ae, *TINY_CLIP], tmp_path)
        assert proc.returncode == 0, proc.stderr
        lines = [ln for ln in proc.stderr.splitlines() if "opacities are NaN or inf" in ln]
        assert len(lines) == 1 and "3 of 300" in lines[0] and lines[0].startswith("warning: "), proc.stderr
    (tmp_path / "clean").mkdir()
    clean, ae2 = _field(tmp_path / "clean")
    proc = _genls(["query", clean, "teapot", "--ae", ae2, *TINY_CLIP], tmp_path)
    assert proc.returncode == 0 and "NaN" not in proc.stderr, proc.stderr
