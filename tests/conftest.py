"""Shared test helpers: run the CLI as a user would, against this working tree."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

import genls_cli  # noqa: F401  (first, so its OpenMP settings apply before torch loads)

ROOT = Path(__file__).resolve().parents[1]


# The memory bound of the hostile-input tests. RLIMIT_DATA, not RLIMIT_AS: the CUDA build of
# torch maps about 3.9 GB of shared libraries at import, so no address-space limit under that
# can even start genls; the data limit counts what the process allocates (heap and anonymous
# mappings, which is where a tensor or array a bad header asks for would live).
MEMORY_LIMIT = 2 << 30


def _limit_memory(limit: int):
    import resource

    def apply() -> None:
        resource.setrlimit(resource.RLIMIT_DATA, (limit, limit))

    return apply


def run_genls(
    *args: str,
    input: str | None = None,
    timeout: float = 600,
    env: dict | None = None,
    cwd: str | Path | None = None,
    memory_limit: int | None = None,
) -> subprocess.CompletedProcess:
    """Run ``python -m genls_cli ARGS`` in a subprocess; returns the CompletedProcess (text).

    ``memory_limit`` (bytes) caps what the process may allocate (see MEMORY_LIMIT): an input that
    makes genls allocate more fails with a MemoryError instead of swapping the machine."""
    full_env = dict(os.environ)
    full_env["PYTHONPATH"] = str(ROOT) + os.pathsep + full_env.get("PYTHONPATH", "")
    full_env["COLUMNS"] = "200"  # not the caller's: pytest-xdist's workers export COLUMNS=80
    if env:
        full_env.update(env)
    return subprocess.run(
        [sys.executable, "-m", "genls_cli", *map(str, args)],
        capture_output=True,
        text=True,
        input=input,
        timeout=timeout,
        env=full_env,
        cwd=cwd,
        preexec_fn=_limit_memory(memory_limit) if memory_limit else None,
    )


def assert_one_line_error(proc: subprocess.CompletedProcess, *needles: str) -> None:
    """A user error: non-zero exit, no traceback, one 'genls: error:' line naming the problem."""
    assert proc.returncode != 0, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.startswith("genls: error:")]
    assert len(lines) == 1, proc.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]


@pytest.fixture
def one_torch_thread():
    """Run the test on one torch thread (small models are faster so on a shared two-core machine)."""
    from lang_world import torch_threads

    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory):
    """A `genls synth --preset tiny --seed 1` scene (COLMAP model with points), one per module."""
    from genls_cli.synth import generate

    out = tmp_path_factory.mktemp("synth") / "tiny"
    generate(out, preset="tiny", seed=1)
    return out


@pytest.fixture(scope="session")
def garden_path() -> Path:
    p = ROOT / "tests" / "data" / "test_garden.npz"
    if not p.exists():
        pytest.skip("test_garden.npz not available")
    return p


@pytest.fixture(scope="session")
def lang_world(tmp_path_factory):
    """The language world of tests/lang_world.py (built once per session, about a minute):
    a held-out synthetic scene with planted features, an autoencoder pretrained on other scenes,
    a fit-rgb PLY and its lift language field. See :class:`lang_world.LangWorld` for the API."""
    from lang_world import build_lang_world

    return build_lang_world(tmp_path_factory.mktemp("lang_world"))
