"""The tools a contributor runs are the ones CI runs: one ruff version for CI and pre-commit."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_pre_commit_runs_the_ruff_that_ci_runs():
    pin = re.findall(r'"ruff==([0-9.]+)"', (ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    rev = re.findall(r"ruff-pre-commit\s+rev:\s*v([0-9.]+)", (ROOT / ".pre-commit-config.yaml").read_text("utf-8"))
    assert len(pin) == 1 and rev == pin, f"pyproject.toml pins ruff {pin}, .pre-commit-config.yaml has {rev}"
    assert "ruff check ." in (ROOT / ".ci" / "run").read_text(encoding="utf-8")
