"""The GPU self-check (python -m genls_cli.selfcheck) where there is no GPU: its CPU part end to end,
its agreement checks run on the host build of the CUDA sources (and shown to catch a wrong
kernel), its gsplat input conversion against gsplat's own pure-torch projection, its generated
garden against gsplat's real one, and that nothing in the package reads files outside it."""

from __future__ import annotations

import ast
import json
import os
import re
import subprocess
import sys

import pytest
import torch
from conftest import ROOT

from genls_cli.ops import torch_backend
from genls_cli.ops.build import load_cpu_kernels
from genls_cli.selfcheck import checks, cli, gsplat_compare
from genls_cli.selfcheck.table import Report
from genls_cli.selfcheck.workloads import GARDEN_POINTS, garden_like, garden_npz, random_gaussians, random_scene
from genls_cli.selfcheck.workloads import test_camera as camera

CPU = load_cpu_kernels()
needs_cpu = pytest.mark.skipif(CPU is None, reason="the C++ CPU kernel could not be built (no compiler)")
HAS_GSPLAT = gsplat_compare.gsplat_version() is not None
needs_gsplat = pytest.mark.skipif(not HAS_GSPLAT, reason="gsplat not installed (pip install genls[gpu-compare])")
SMALL = [
    "--garden-points",
    "3000",
    "--garden-scale",
    "0.125",
    "--garden-channels",
    "3",
    "--random-gaussians",
    "1500",
    "--random-size",
    "48x32",
    "--random-channels",
    "3",
    "--reps",
    "1",
]


@needs_cpu
@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the CPU-only behaviour")
def test_command_runs_its_cpu_part_and_marks_the_gpu_part_skipped(tmp_path):
    out = tmp_path / "r" / "selfcheck.json"
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run(
        [sys.executable, "-m", "genls_cli.selfcheck", "--json", str(out), *SMALL],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    doc = json.loads(out.read_text())
    by_name = {c["name"]: c for c in doc["checks"]}
    assert doc["ok"] and doc["summary"]["FAIL"] == 0
    assert doc["gpu_part"].startswith("skipped: no CUDA device")
    assert by_name["cuda checks"]["status"] == "SKIP" and "CUDA" in by_name["cuda checks"]["detail"]
    assert by_name["gsplat comparison"]["status"] == "SKIP" and by_name["gsplat comparison"]["detail"]
    cpu_checks = [c for c in doc["checks"] if c["name"].startswith("cpu vs torch")]
    assert len(cpu_checks) == 2 and all(c["status"] == "PASS" for c in cpu_checks)
    if HAS_GSPLAT:
        assert by_name["gsplat torch projection, garden 1/4"]["status"] == "PASS"
    # one row per case: the CPU kernel beside the torch reference, timed, with the same image
    rows = {(r["case"], r["channels"]): r for r in doc["bench"]}
    assert set(rows) == {("garden", 3), ("random", 3)}
    assert rows[("garden", 3)]["gaussians"] == 3000 and rows[("random", 3)]["size"] == "48x32"
    for r in rows.values():
        assert r["genls"]["impl"] == "genls cpu" and r["baseline"]["impl"] == "genls torch"
        assert r["genls"]["fwd_ms"] > 0 and r["baseline"]["fwd_bwd_ms"] > 0 and r["ratio_fwd"] > 0
        assert r["agreement"]["image_max_abs_diff"] < 1e-5 and r["agreement"]["pixels_within_tolerance"] == 1.0
    assert "genls cpu" in proc.stdout and "genls torch" in proc.stdout  # the table
    assert "PASS cpu vs torch" in proc.stderr


def test_without_gsplat_the_comparison_says_how_to_install_it(tmp_path, monkeypatch):
    monkeypatch.setattr(gsplat_compare, "gsplat_version", lambda: None)
    out = tmp_path / "r.json"
    assert cli.main(["--json", str(out), "--skip-bench", "--garden-points", "2000", "--garden-channels", ""]) == 0
    doc = json.loads(out.read_text())
    assert doc["gsplat"] == "skipped: gsplat not installed: pip install genls[gpu-compare]"
    by_name = {c["name"]: c for c in doc["checks"]}
    assert by_name["gsplat torch projection"]["status"] == "SKIP"
    assert by_name["gsplat torch projection"]["detail"] == gsplat_compare.INSTALL_HINT


def test_unwritable_json_path_is_one_clean_error(tmp_path, capsys):
    (tmp_path / "f").write_text("")
    assert cli.main(["--json", str(tmp_path / "f" / "x.json")]) == 2
    assert capsys.readouterr().err.startswith("genls: error: ")


# ---------------------------------------------------------------------------- the checks themselves


def emulated_cuda():
    from test_ops import load_emulated_cuda

    if CPU is None:
        pytest.skip("no C++ compiler")
    return load_emulated_cuda()


class Perturbed:
    """A kernel module whose forward image is off by 1e-3 at one pixel: every check must notice."""

    def __init__(self, mod):
        self._mod = mod

    def __getattr__(self, name):
        return getattr(self._mod, name)

    def rasterize_forward(self, *args):
        image, t_final, last = self._mod.rasterize_forward(*args)
        image = image.clone()
        image.view(-1)[image.numel() // 2] += 1e-3
        return image, t_final, last


@needs_cpu
def test_agreement_checks_pass_on_the_host_build_of_the_cuda_sources_and_catch_a_wrong_kernel():
    mod = emulated_cuda()
    report = Report()
    cli.run_cuda_checks(
        report,
        checks.Kernels(mod, "cpu", via_rasterize=False),
        CPU,
        channels=(3,),
        sizes=((17, 9),),
        backgrounds=(True,),
        garden_channels=(3,),
        garden=lambda c: garden_like(c, 0.0625, n=400),
    )
    status = {c["name"]: c["status"] for c in report.checks}
    assert status.pop("bad inputs") == "SKIP"  # it checks rasterize(backend='cuda') refusals
    assert set(status.values()) == {"PASS"}, [c for c in report.checks if c["status"] != "PASS"]
    assert len(status) == 2 + 2 + 2 + 1

    bad = Report()
    viewmat, K = camera(17, 9)
    scene = random_scene(channels=3, seed=3)
    kern = checks.Kernels(Perturbed(mod), "cpu", via_rasterize=False)
    bad.check("stagewise", checks.check_stagewise, kern, CPU, scene, viewmat, K, 17, 9, None)
    bad.check("end-to-end", checks.check_end_to_end, kern, scene, viewmat, K, 17, 9, None)
    assert [c["status"] for c in bad.checks] == ["FAIL", "FAIL"], bad.checks


@needs_gsplat
@pytest.mark.parametrize("wrong", [None, "xyzw quaternions", "log scales"])
def test_gsplat_inputs_match_gsplats_own_torch_projection(wrong, monkeypatch):
    """genls's projection against gsplat's pure-torch reference on the converted inputs; a wrong
    convention in the conversion fails it."""
    viewmat, K = camera(67, 45)
    scene = random_scene(n=500, seed=3)
    if wrong is None:
        assert "393 Gaussians" in checks.check_gsplat_projection(scene, viewmat, K, 67, 45)
        checks.check_gsplat_projection(*garden_like(3, 0.25, n=20_000))
        return
    original = gsplat_compare.to_gsplat

    def converted(s, viewmat_, K_, background=None):
        s = [s[0], s[1].roll(1, 1), *s[2:]] if wrong == "xyzw quaternions" else [s[0], s[1], s[2].log(), *s[3:]]
        return original(s, viewmat_, K_, background)

    monkeypatch.setattr(gsplat_compare, "to_gsplat", converted)
    with pytest.raises(AssertionError):
        checks.check_gsplat_projection(scene, viewmat, K, 67, 45)


def test_gsplat_inputs_are_batched_views_of_genls_inputs():
    scene, viewmat, K, w, h = random_gaussians(100, channels=5, width=32, height=24)
    bg = torch.rand(5)
    g = gsplat_compare.to_gsplat(scene, viewmat, K, bg)
    assert g["viewmats"].shape == (1, 4, 4) and g["Ks"].shape == (1, 3, 3) and g["backgrounds"].shape == (1, 5)
    assert g["colors"] is scene[4] and g["opacities"] is scene[3]  # raw [0, 1] opacities, features as colours
    back = gsplat_compare.from_gsplat(g)
    assert torch.equal(back[1], viewmat) and torch.equal(back[2], K) and torch.equal(back[3], bg)


# ---------------------------------------------------------------------------- scenes


def test_scenes_are_seeded_and_in_genls_conventions():
    a, b = garden_like(3, n=5000), garden_like(3, n=5000)
    assert all(torch.equal(x, y) for x, y in zip(a[0], b[0])) and torch.equal(a[1], b[1])
    (means, quats, scales, opac, feats), viewmat, K, w, h = garden_like(16)
    assert means.shape == (GARDEN_POINTS, 3) and feats.shape == (GARDEN_POINTS, 16) and (w, h) == (648, 420)
    assert means.abs().max() <= 2 and torch.allclose(quats.norm(dim=1), torch.ones(GARDEN_POINTS))
    assert 1e-4 <= scales.min() and scales.max() <= 0.02 and 0 <= opac.min() and opac.max() <= 1
    R = viewmat[:3, :3]
    torch.testing.assert_close(R @ R.T, torch.eye(3), atol=1e-6, rtol=0)
    scene, viewmat, K, w, h = random_gaussians(20_000, 3, 192, 108)
    p = torch_backend.project(*scene[:4], viewmat, K, w, h)
    assert (p.radii[:, 0] > 0).float().mean() > 0.95  # the random Gaussians fill the view


@needs_cpu
def test_generated_garden_is_like_gsplats(garden_path):
    """The generated garden loads the rasterizer as gsplat's real one does: the same share of points
    in view and tile lists of similar length (within 30%)."""

    def load(scene, viewmat, K, w, h):
        p = torch_backend.project(*scene[:4], viewmat, K, w, h)
        offsets = CPU.bin_tiles(p.means2d.detach().contiguous(), p.radii, p.depths.detach().contiguous(), w, h)[0]
        counts = (offsets[1:] - offsets[:-1]).float()
        return (p.radii[:, 0] > 0).float().mean().item(), counts.sum().item(), counts.median().item()

    real, ours = load(*garden_npz(garden_path)), load(*garden_like())
    assert abs(real[0] - ours[0]) < 0.05, (real, ours)
    for r, o in zip(real[1:], ours[1:]):
        assert 0.7 < o / r < 1.3, (real, ours)


# ---------------------------------------------------------------------------- the package stays self-contained

FORBIDDEN = re.compile(r"(^|[/\\])(tests|benchmarks|shared|cuda_emu)([/\\]|$)|test_garden")


def escapes(source: str, depth: int) -> list[str]:
    """What in ``source`` (a module ``depth`` folders below the repository root) names a folder of the
    repository outside the package or climbs above the repository: string constants naming tests/,
    benchmarks/, shared/ or cuda_emu (docstrings aside), and ``Path(__file__)`` chains of ``.parent``
    / ``.parents[k]`` that go higher than the repository root."""
    tree = ast.parse(source)
    docstrings = {
        id(n.body[0].value)
        for n in ast.walk(tree)
        if isinstance(n, (ast.Module, ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))
        and n.body
        and isinstance(n.body[0], ast.Expr)
        and isinstance(n.body[0].value, ast.Constant)
    }
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings:
            if FORBIDDEN.search(node.value):
                found.append(f"line {node.lineno}: {node.value!r}")
        up = _levels_up(node)
        if up is not None and up > depth + 1:  # parents[depth] is the repository root
            found.append(f"line {node.lineno}: climbs {up} folders from __file__")
    return found


def _levels_up(node) -> int | None:
    """Folders climbed by a ``...(__file__)...parent...parents[k]`` chain ending at ``node``."""
    levels = 0
    while True:
        if isinstance(node, ast.Attribute) and node.attr == "parent":
            levels, node = levels + 1, node.value
        elif (
            isinstance(node, ast.Subscript)
            and isinstance(node.value, ast.Attribute)
            and node.value.attr == "parents"
            and isinstance(node.slice, ast.Constant)
        ):
            levels, node = levels + node.slice.value + 1, node.value.value
        elif isinstance(node, ast.Attribute) and node.attr in ("resolve", "absolute"):
            node = node.value
        elif isinstance(node, ast.Call):
            node = node.func if isinstance(node.func, ast.Attribute) else (node.args[0] if node.args else None)
        else:
            break
    return levels if levels and isinstance(node, ast.Name) and node.id == "__file__" else None


def test_the_checker_finds_what_the_old_selftest_did():
    old = (
        "from pathlib import Path\nPACKAGE_PARENT = Path(__file__).resolve().parents[2]\n"
        'G = [PACKAGE_PARENT / "tests" / "data" / "test_garden.npz", Path(__file__).resolve().parents[3] / "x"]\n'
        'spec = PACKAGE_PARENT / "tests" / "cuda_emu" / "build_emu.py"\n'
    )
    found = escapes(old, depth=2)
    assert len(found) == 5, found  # "tests" twice, test_garden.npz, cuda_emu, parents[3] (4 levels)
    assert escapes('"""Reads tests/data."""\nfrom pathlib import Path\nR = Path(__file__).parents[1]\n', 2) == []


def test_nothing_under_genls_cli_reads_tests_benchmarks_or_outside_the_repository():
    package = ROOT / "genls_cli"
    bad = {}
    for path in sorted(package.rglob("*.py")):
        rel = path.relative_to(ROOT)
        found = escapes(path.read_text(), depth=len(rel.parts) - 1)
        if found:
            bad[str(rel)] = found
    assert not bad, bad
