"""Runs many genls command lines through the real entry point (genls_cli.app.main) in ONE
process, so a sweep of bad inputs costs one torch import instead of one per case.

    python tests/bad_input_driver.py CASES.json RESULTS.json

CASES.json: [{"id": str, "argv": [str, ...]}, ...]. RESULTS.json: per id, the exit code
(null when main() let an exception escape, which a user would see as a traceback), stdout and
stderr (with the traceback appended in that case).
"""

from __future__ import annotations

import contextlib
import io
import json
import sys
import traceback

import genls_cli  # noqa: F401  (first: its OpenMP settings)
from genls_cli.app import main


def run_case(argv: list[str]) -> dict:
    out, err = io.StringIO(), io.StringIO()
    code = 0
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            main(argv)
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        except BaseException:  # noqa: BLE001  (what would be a traceback for the user)
            code = None
            err.write(traceback.format_exc())
    return {"code": code, "stdout": out.getvalue(), "stderr": err.getvalue()}


def run(cases_path: str, results_path: str) -> None:
    with open(cases_path) as f:
        cases = json.load(f)
    results = {c["id"]: run_case(c["argv"]) for c in cases}
    with open(results_path, "w") as f:
        json.dump(results, f, indent=1)


if __name__ == "__main__":
    run(sys.argv[1], sys.argv[2])
