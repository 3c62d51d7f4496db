"""`genls demo --quick` end to end, as a newcomer runs it: one command, no weights, no GPU."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from conftest import assert_one_line_error, run_genls

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "run"
    proc = run_genls("demo", out, "--quick", "--json", timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, proc


def test_quick_demo_runs_every_stage_in_under_two_minutes(demo):
    out, proc = demo
    doc = json.loads(proc.stdout)
    assert doc == json.loads((out / "demo.json").read_text())
    assert not (out / "demo.json.partial").exists()
    assert [s["name"] for s in doc["stages"]] == [
        "scenes",
        "ae-pretrain",
        "ae-eval",
        "fit-rgb",
        "fit-lang",
        "query",
        "eval",
        "pca-viz",
    ]
    # two minutes on an idle 2-core machine; beside other pytest-xdist workers the cores are shared
    budget = 120 if os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1") == "1" else 240
    assert doc["mode"] == "quick" and doc["total_seconds"] < budget, doc["total_seconds"]
    for st in doc["stages"]:
        assert st["commands"] and all(c.startswith("genls ") for c in st["commands"]), st
    # it says plainly where its features came from, in the JSON and in the human output
    assert doc["features"].startswith("planted") and "planted" in proc.stderr
    # stderr is a pipe here, as in a cluster's log file: the stages' progress comes through as lines
    from genls_cli.terminal import PROGRESS_LINE

    fit = [ln for ln in proc.stderr.splitlines() if PROGRESS_LINE.match(ln) and ln.startswith("fit-rgb: ")]
    assert len(fit) >= 10 and fit[-1].split()[1].split("/")[0] == fit[-1].split()[1].split("/")[1], fit
    for f in doc["files"].values():
        assert Path(f).exists(), f


def test_quick_demo_results_are_those_of_a_working_pipeline(demo):
    out, proc = demo
    s = json.loads(proc.stdout)["summary"]
    assert s["unseen_scene_cosine"] > 0.95  # the pretrained AE compresses a scene it never saw
    assert s["test_psnr"] > 30.0 and s["gaussians"] > 2000  # densification happened
    assert s["localization"] >= 0.9 and s["iou"] >= 0.7, s
    levels = [q["level"] for q in s["queries"]]
    assert levels == ["s", "m", "l"] and all(q["count"] > 0 for q in s["queries"]), s["queries"]
    # the ae-pretrain stage trained on other scenes only
    stages = {st["name"]: st for st in json.loads(proc.stdout)["stages"]}
    train_cmd = stages["ae-pretrain"]["commands"][0]
    assert str(out / "unseen") not in train_cmd and str(out / "train") in train_cmd


def test_demo_refuses_to_overwrite_without_asking(demo):
    out, _ = demo
    proc = run_genls("demo", out, "--quick")
    assert_one_line_error(proc, "--overwrite")
    assert (out / "demo.json").is_file()
