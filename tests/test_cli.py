"""The root CLI: fast help without torch, version, up-to-date completions, one-line errors."""

from __future__ import annotations

import subprocess
import sys
import time

from conftest import ROOT, assert_one_line_error, run_genls

from genls_cli import __version__
from genls_cli.app import COMMANDS


def test_version():
    proc = run_genls("--version")
    assert proc.returncode == 0 and proc.stdout.strip() == f"genls {__version__}"


def test_help_lists_every_registered_command():
    proc = run_genls("--help")
    assert proc.returncode == 0
    for name, _, _ in COMMANDS:
        assert name in proc.stdout


def test_help_is_fast_and_does_not_import_torch():
    code = (
        "import sys, time; t = time.perf_counter(); sys.argv = ['genls', '--help']\n"
        "from genls_cli.app import main\n"
        "try:\n    main()\nexcept SystemExit:\n    pass\n"
        "heavy = [m for m in ('torch', 'cv2', 'open_clip', 'segment_anything', 'matplotlib') if m in sys.modules]\n"
        "sys.stderr.write(f'HEAVY={heavy} T={time.perf_counter() - t}\\n')"
    )
    best = None
    for _ in range(5):
        start = time.perf_counter()
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
        wall = time.perf_counter() - start
        assert "HEAVY=[]" in proc.stderr, proc.stderr
        best = wall if best is None else min(best, wall)
    assert best < 0.5, best  # the whole process, interpreter start included (best of 5 on a shared box)


def test_each_command_help_mentions_an_example():
    for name, _, _ in COMMANDS:
        proc = run_genls(name, "--help")
        assert proc.returncode == 0, proc.stderr
        assert "Example" in proc.stdout or "example" in proc.stdout, name


def test_completions_are_up_to_date():
    from genls_cli.completions import render_all

    for name, text in render_all().items():
        path = ROOT / "completions" / name
        assert path.exists(), f"run `python -m genls_cli.completions` ({name} missing)"
        assert path.read_text() == text, f"completions/{name} is stale: run `python -m genls_cli.completions`"


def test_bash_completion_script_is_valid_bash():
    proc = subprocess.run(["bash", "-n", str(ROOT / "completions" / "genls.bash")], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def _bash_complete(*words: str) -> list[str]:
    """What the committed bash script offers for ``genls WORDS`` (the last word is being typed)."""
    line = " ".join(["genls", *words])
    script = (
        f"source {ROOT / 'completions' / 'genls.bash'}\n"
        f"COMP_WORDS=(genls {' '.join(repr(w) for w in words)}); COMP_CWORD={len(words)}\n"
        "_genls; printf '%s\\n' \"${COMPREPLY[@]}\"\n"
    )
    proc = subprocess.run(["bash", "-c", script], capture_output=True, text=True)
    assert proc.returncode == 0, (line, proc.stderr)
    return proc.stdout.split()


def _help_options(command: str) -> set[str]:
    """The long options a command's own --help lists: the independent reference for the scripts."""
    import re

    text = run_genls(command, "--help", env={"COLUMNS": "250"}).stdout
    rows = re.findall(r"^[│|]\s+\*?\s*(--[a-z][a-z0-9-]*)", text, flags=re.MULTILINE)  # the options tables
    return set(rows) - {"--help"}


def test_bash_completion_completes_options_and_commands():
    assert "--iterations" in _bash_complete("fit-rgb", "--i")
    assert _bash_complete("fit-r") == ["fit-rgb"]
    assert "--threshold" in _bash_complete("query", "--thr")


def test_completion_scripts_list_every_option_of_every_command():
    zsh = (ROOT / "completions" / "_genls").read_text()
    fish = (ROOT / "completions" / "genls.fish").read_text()
    for name, _, _ in COMMANDS:
        listed = _help_options(name)
        assert listed, name
        offered = set(_bash_complete(name, "--"))
        assert listed <= offered, (name, sorted(listed - offered))
        fish_cmd = [line for line in fish.splitlines() if f"__fish_seen_subcommand_from {name}'" in line]
        for opt in listed:
            assert any(f" -l {opt[2:]} " in line for line in fish_cmd), (name, opt, "fish")
            assert opt in zsh, (name, opt, "zsh")


def test_unknown_command_and_flag_fail_cleanly():
    proc = run_genls("no-such-command")
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    proc = run_genls("--no-such-flag")
    assert proc.returncode != 0 and "Traceback" not in proc.stderr


def test_library_errors_are_one_line(tmp_path):
    # the main() wrapper turns GenlsError into one line; exercise it through a tiny entry script
    code = (
        "import sys; from genls_cli import app\n"
        "from genls_cli.errors import GenlsError\n"
        "@app.app.command('boom')\n"
        "def boom():\n    raise GenlsError('scene.ply: the PLY contains\\nno Gaussians')\n"
        "sys.argv = ['genls', 'boom']; app.main()"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert_one_line_error(proc, "scene.ply: the PLY contains no Gaussians")
    assert proc.returncode == 2


def test_shared_options_have_the_same_names_on_every_command():
    import typer.main

    from genls_cli.app import app

    group = typer.main.get_command(app)
    expected = {"device": ["--device"], "seed": ["--seed"], "json_out": ["--json"], "output": ["--output", "-o"]}
    seen = {k: 0 for k in expected}
    for name, cmd in group.commands.items():
        for p in cmd.params:
            if p.name in expected:
                assert sorted(p.opts) == sorted(expected[p.name]), (name, p.name, p.opts)
                seen[p.name] += 1
        assert any(p.name == "json_out" for p in cmd.params), f"{name} has no --json"
    assert all(seen.values()), seen
