"""stderr as a cluster job sees it: a file, not a terminal (docs/design.md, "Errors, outputs and signals")."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys

from conftest import ROOT

from genls_cli.terminal import PROGRESS_LINE, progress_line


def _genls_to_file(tmp_path, *args: str, env: dict | None = None) -> tuple[int, list[str]]:
    """Run genls with stderr written to a file (COLUMNS=80, what rich assumes off a terminal)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), COLUMNS="80", **(env or {}))
    log = tmp_path / "stderr.log"
    with open(log, "w") as err:
        proc = subprocess.run([sys.executable, "-m", "genls_cli", *args], stdout=subprocess.PIPE, stderr=err, env=env)
    return proc.returncode, log.read_text().splitlines()


def test_progress_line_format():
    line = progress_line("fit-rgb", 120, 2000, "loss 0.0123  PSNR 23.10", 62.4, 910)
    assert line == "fit-rgb: 120/2000 (6%) loss 0.0123 PSNR 23.10 elapsed 0:01:02 remaining 0:15:10"
    assert PROGRESS_LINE.match(line) and not PROGRESS_LINE.match("fit-rgb: 24 training and 4 test views")


def test_fit_rgb_to_a_file_writes_progress_lines_and_never_wraps(tiny_scene, tmp_path):
    out = tmp_path / ("a_folder_name_long_enough_that_the_last_message_passes_eighty_columns" * 2) / "s.ply"
    out.parent.mkdir()
    rc, lines = _genls_to_file(tmp_path, "fit-rgb", str(tiny_scene), "-o", str(out), "--iterations", "40")
    assert rc == 0, lines
    steps = [int(re.match(r"fit-rgb: (\d+)/40 ", ln).group(1)) for ln in lines if PROGRESS_LINE.match(ln)]
    assert steps == [10, 20, 30, 40], lines  # fit-rgb reports every 10 iterations: each is >= 5%
    assert all("elapsed" in ln and "remaining" in ln and "Gaussians" in ln for ln in lines if PROGRESS_LINE.match(ln))
    assert any(ln.startswith(f"wrote {out} (") for ln in lines), lines  # the long line is one line
    assert not any("━" in ln for ln in lines), lines  # no bar drawn into the file


def test_quiet_keeps_only_warnings(tiny_scene, tmp_path):
    scene = tmp_path / "scene"
    shutil.copytree(tiny_scene, scene)
    first = sorted((scene / "images").iterdir())[0]
    shutil.copy(first, scene / "images" / "not_in_the_model.png")
    rc, lines = _genls_to_file(
        tmp_path, "fit-rgb", str(scene), "-o", str(tmp_path / "s.ply"), "--iterations", "3", "-q"
    )
    assert rc == 0, lines
    assert len(lines) == 1 and lines[0].startswith("genls: warning: ") and "not_in_the_model.png" in lines[0], lines


def test_a_long_single_step_still_writes_a_line_every_few_seconds(tmp_path, monkeypatch):
    """One step that does not advance (a triangulation's SIFT stage) must not silence a file log:
    the heartbeat writes the unfinished task's line each LINE_SECONDS, a finished task none."""
    import time

    from rich.console import Console

    from genls_cli import terminal

    monkeypatch.setattr(terminal, "LINE_SECONDS", 0.3)
    monkeypatch.setattr(terminal, "HEARTBEAT_SECONDS", 0.02)
    log = tmp_path / "stderr.log"
    with open(log, "w") as f:
        monkeypatch.setattr(terminal, "_CONSOLE", Console(file=f, soft_wrap=True, width=200))
        bar = terminal.progress()
        bar.start()
        done = bar.add_task("finished", total=2)
        bar.update(done, completed=2, status="")
        slow = bar.add_task("stage", total=4)
        bar.update(slow, completed=1, status="SIFT features")
        time.sleep(1.25)
        bar.stop()
    lines = log.read_text().splitlines()
    slow_lines = [ln for ln in lines if ln.startswith("stage: 1/4 (25%) SIFT features elapsed ")]
    assert len(slow_lines) >= 3 and len(slow_lines) == len([ln for ln in lines if ln.startswith("stage")]), lines
    elapsed = [re.search(r"elapsed (\S+)", ln).group(1) for ln in slow_lines]
    assert elapsed == sorted(elapsed), lines
    assert [ln for ln in lines if ln.startswith("finished")] == [lines[0]], lines  # one line, at its end


def test_a_triangulating_start_reports_its_stages_in_a_file_log(tmp_path):
    """fit-rgb on a scene without points: the triangulation's stages are progress lines, before
    the iterations' (each stage is one COLMAP call: the heartbeat covers a long one)."""
    from genls_cli.synth import generate

    generate(tmp_path / "bl", preset="tiny", seed=1, format="blender")
    env_cache = tmp_path / "points-cache"  # this test's own: a cached start has no stages
    rc, lines = _genls_to_file(
        tmp_path,
        "fit-rgb",
        str(tmp_path / "bl"),
        "-o",
        str(tmp_path / "s.ply"),
        "--iterations",
        "2",
        env={"GENLS_POINTS_CACHE": str(env_cache)},
    )
    assert rc == 0, lines
    ours = [ln for ln in lines if PROGRESS_LINE.match(ln)]
    stages = [int(re.match(r"fit-rgb start: (\d)/4 ", ln).group(1)) for ln in ours if ln.startswith("fit-rgb start:")]
    assert stages == [1, 2, 3, 4], lines
    first_fit = next(i for i, ln in enumerate(ours) if ln.startswith("fit-rgb: "))
    assert all(ln.startswith("fit-rgb start:") for ln in ours[:first_fit]) and first_fit == 4, lines
    assert re.search(r"^fit-rgb start: 4/4 \(100%\) [\d,]+ points elapsed ", ours[3]), lines
