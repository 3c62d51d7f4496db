"""The bad-input sweep: every command, given a missing file, a directory instead of a file (or a
file instead of a directory), an empty file, a corrupt PLY or a wrong flag, exits non-zero with
one clear `genls: error:` line that names the problem, no traceback, and writes no output.

All cases run through the real entry point in one process (tests/bad_input_driver.py). The
valid inputs beside the bad one come from the language world (tests/lang_world.py).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TINY_CLIP = ["--clip-model", "genls-tiny", "--clip-pretrained", "none"]


def _bad_paths(d: Path, lang_ply: Path) -> dict[str, Path]:
    d.mkdir(parents=True, exist_ok=True)
    p = {
        "missing": d / "no_such.ply",
        "missing_dir": d / "no_such_dir",
        "dir": d / "a_dir",
        "empty": d / "empty.ply",
        "corrupt_ply": d / "corrupt.ply",
        "garbage_ply": d / "garbage.ply",
        "garbage_ae": d / "garbage.safetensors",
        "empty_scene": d / "empty_scene",
        "corrupt_scene": d / "corrupt_scene",
        "corrupt_features": d / "corrupt_features",
        "no_lang_ply": d / "no_lang.ply",
    }
    p["dir"].mkdir(exist_ok=True)
    p["empty"].write_bytes(b"")
    data = lang_ply.read_bytes()
    p["corrupt_ply"].write_bytes(data[: len(data) // 2])  # header intact, body truncated
    p["garbage_ply"].write_bytes(
        b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nend_header\n" + os.urandom(64)
    )
    p["garbage_ae"].write_bytes(os.urandom(256))
    p["empty_scene"].mkdir(exist_ok=True)
    p["corrupt_scene"].mkdir(exist_ok=True)
    (p["corrupt_scene"] / "transforms.json").write_text("{ not json")
    (p["corrupt_features"] / "language_features").mkdir(parents=True, exist_ok=True)
    (p["corrupt_features"] / "language_features" / "frame_00000.npz").write_bytes(os.urandom(100))
    from genls_cli.formats.ply import read_ply, write_ply

    cloud = read_ply(lang_ply)
    cloud.lang = {}
    write_ply(p["no_lang_ply"], cloud)
    return p


def _cases(w, p: dict[str, Path], out: Path) -> list[dict]:
    """(id, argv, output that must not appear, words the error must contain)."""
    S, A, L, R = str(w.scene_dir), str(w.ae_path), str(w.lang_ply), str(w.rgb_ply)
    F = str(w.ae_scenes[0])
    o = lambda name: str(out / name)  # noqa: E731
    c = []

    def case(cid, argv, *needles, output=None):
        c.append({"id": cid, "argv": [str(a) for a in argv], "needles": [str(n) for n in needles], "output": output})

    # synth
    case("synth-out-is-a-file", ["synth", p["empty"]], p["empty"])
    case("synth-bad-preset", ["synth", o("s1"), "--preset", "huge"], "huge", output=o("s1"))
    case("synth-bad-seed", ["synth", o("s2"), "--seed", "x"], "--seed", output=o("s2"))
    # preprocess
    case(
        "preprocess-missing-scene",
        ["preprocess", p["missing_dir"], "--sam-checkpoint", p["garbage_ae"]],
        p["missing_dir"],
    )
    case("preprocess-scene-is-a-file", ["preprocess", p["empty"], "--sam-checkpoint", p["garbage_ae"]], p["empty"])
    case(
        "preprocess-empty-scene",
        ["preprocess", p["empty_scene"], "--sam-checkpoint", p["garbage_ae"]],
        p["empty_scene"],
    )
    case(
        "preprocess-corrupt-scene",
        ["preprocess", p["corrupt_scene"], "--sam-checkpoint", p["garbage_ae"]],
        "transforms.json",
    )
    case("preprocess-missing-checkpoint", ["preprocess", S, "--sam-checkpoint", p["missing"], *TINY_CLIP], p["missing"])
    case("preprocess-checkpoint-is-a-dir", ["preprocess", S, "--sam-checkpoint", p["dir"], *TINY_CLIP], p["dir"])
    case("preprocess-empty-checkpoint", ["preprocess", S, "--sam-checkpoint", p["empty"], *TINY_CLIP], p["empty"])
    case("preprocess-bad-flag", ["preprocess", S, "--levels", "x"], "preprocess")
    # ae-pretrain / ae-ablate / ae-info / ae-eval
    for cmd, val, flag in (("ae-pretrain", [], "--latent-dim"), ("ae-ablate", ["--val-scenes", F], "--dims")):
        case(f"{cmd}-missing-dir", [cmd, p["missing_dir"], *val, "-o", o(cmd)], p["missing_dir"], output=o(cmd))
        case(f"{cmd}-file-not-dir", [cmd, p["empty"], *val, "-o", o(cmd)], p["empty"], output=o(cmd))
        case(f"{cmd}-empty-dir", [cmd, p["dir"], *val, "-o", o(cmd)], p["dir"], output=o(cmd))
        case(
            f"{cmd}-corrupt-features",
            [cmd, p["corrupt_features"], *val, "-o", o(cmd)],
            "frame_00000.npz",
            output=o(cmd),
        )
        case(f"{cmd}-bad-flag", [cmd, F, *val, "-o", o(cmd), flag, "4,zero"], flag, output=o(cmd))
    case(
        "ae-ablate-val-missing",
        ["ae-ablate", F, "--val-scenes", p["missing_dir"], "-o", o("abl")],
        p["missing_dir"],
        output=o("abl"),
    )
    case("ae-pretrain-latent-0", ["ae-pretrain", F, "-o", o("ae0"), "--latent-dim", "0"], "latent", output=o("ae0"))
    for cmd, extra in (("ae-info", []), ("ae-eval", [F])):
        case(f"{cmd}-missing", [cmd, p["missing"], *extra], p["missing"])
        case(f"{cmd}-dir", [cmd, p["dir"], *extra], p["dir"])
        case(f"{cmd}-empty", [cmd, p["empty"], *extra], p["empty"])
        case(f"{cmd}-garbage", [cmd, p["garbage_ae"], *extra], p["garbage_ae"])
        case(f"{cmd}-a-ply", [cmd, L, *extra], L)
    case("ae-eval-corrupt-features", ["ae-eval", A, p["corrupt_features"]], "frame_00000.npz")
    case("ae-eval-bad-flag", ["ae-eval", A, F, "--batch-size", "-3"], "--batch-size")
    # fit-rgb
    case("fit-rgb-missing", ["fit-rgb", p["missing_dir"], "-o", o("r1.ply")], p["missing_dir"], output=o("r1.ply"))
    case("fit-rgb-file-not-dir", ["fit-rgb", p["empty"], "-o", o("r2.ply")], p["empty"], output=o("r2.ply"))
    case("fit-rgb-empty-scene", ["fit-rgb", p["empty_scene"], "-o", o("r3.ply")], p["empty_scene"], output=o("r3.ply"))
    case(
        "fit-rgb-corrupt-scene",
        ["fit-rgb", p["corrupt_scene"], "-o", o("r4.ply")],
        "transforms.json",
        output=o("r4.ply"),
    )
    case(
        "fit-rgb-bad-flag", ["fit-rgb", S, "-o", o("r5.ply"), "--iterations", "-1"], "--iterations", output=o("r5.ply")
    )
    case(
        "fit-rgb-bad-resume",
        ["fit-rgb", S, "-o", o("r6.ply"), "--resume", "--checkpoint", p["garbage_ae"]],
        p["garbage_ae"],
        output=o("r6.ply"),
    )
    # fit-lang
    fl = lambda scene, ply, ae, name: ["fit-lang", scene, ply, "--ae", ae, "-o", o(name)]  # noqa: E731
    for kind in ("missing", "dir", "empty", "corrupt_ply", "garbage_ply"):
        case(f"fit-lang-ply-{kind}", fl(S, p[kind], A, f"l_{kind}.ply"), p[kind], output=o(f"l_{kind}.ply"))
    for kind in ("missing", "dir", "empty", "garbage_ae"):
        case(f"fit-lang-ae-{kind}", fl(S, R, p[kind], f"la_{kind}.ply"), p[kind], output=o(f"la_{kind}.ply"))
    case("fit-lang-scene-missing", fl(p["missing_dir"], R, A, "ls.ply"), p["missing_dir"], output=o("ls.ply"))
    case("fit-lang-scene-without-features", fl(p["empty_scene"], R, A, "le.ply"), p["empty_scene"], output=o("le.ply"))
    case("fit-lang-bad-method", [*fl(S, R, A, "lm.ply"), "--method", "magic"], "--method", output=o("lm.ply"))
    # query, eval, pca-viz: the language field and the autoencoder
    users = {
        "query": lambda ply, ae: ["query", ply, "red teapot", "--ae", ae, *TINY_CLIP, "-o", o("q.ply")],
        "eval": lambda ply, ae: ["eval", ply, "--scene", S, "--ae", ae, *TINY_CLIP, "--csv", o("e.csv")],
        "pca-viz": lambda ply, ae: ["pca-viz", ply, "--ae", ae, "-o", o("pca")],
    }
    written = {"query": o("q.ply"), "eval": o("e.csv"), "pca-viz": o("pca")}
    for cmd, argv in users.items():
        for kind in ("missing", "dir", "empty", "corrupt_ply", "garbage_ply"):
            case(f"{cmd}-ply-{kind}", argv(p[kind], A), p[kind], output=written[cmd])
        case(f"{cmd}-ply-without-latents", argv(p["no_lang_ply"], A), p["no_lang_ply"], output=written[cmd])
        for kind in ("missing", "dir", "empty", "garbage_ae"):
            case(f"{cmd}-ae-{kind}", argv(L, p[kind]), p[kind], output=written[cmd])
        case(f"{cmd}-bad-flag", [*argv(L, A), "--no-such-flag"], "--no-such-flag", output=written[cmd])
    case("query-no-text", ["query", L, "--ae", A, *TINY_CLIP], "query")
    case("query-bad-level", ["query", L, "red teapot", "--ae", A, *TINY_CLIP, "--level", "q"], "level")
    case(
        "query-scene-missing",
        ["query", L, "red teapot", "--ae", A, *TINY_CLIP, "--scene", p["missing_dir"]],
        p["missing_dir"],
    )
    case(
        "query-unknown-view",
        ["query", L, "red teapot", "--ae", A, *TINY_CLIP, "--scene", S, "--views", "nope.png", "--out-dir", o("qv")],
        "nope.png",
        output=o("qv"),
    )
    case("eval-scene-missing", ["eval", L, "--scene", p["missing_dir"], "--ae", A, *TINY_CLIP], p["missing_dir"])
    case(
        "eval-labels-missing",
        ["eval", L, "--scene", S, "--ae", A, *TINY_CLIP, "--labels", p["missing_dir"]],
        p["missing_dir"],
    )
    case("pca-viz-bad-level", ["pca-viz", L, "--ae", A, "-o", o("pv"), "--level", "z"], "level", output=o("pv"))
    # demo
    case("demo-out-is-a-file", ["demo", p["empty"]], p["empty"])
    case(
        "demo-missing-sam",
        ["demo", o("d"), "--sam-checkpoint", p["missing"], "--clip-pretrained", "openai"],
        p["missing"],
        output=o("d"),
    )
    case("demo-bad-flag", ["demo", o("d2"), "--quick=maybe"], "--quick", output=o("d2"))
    # import
    case("import-missing", ["import", p["missing"], "-o", o("i1.ply")], p["missing"], output=o("i1.ply"))
    case("import-empty", ["import", p["empty"], "-o", o("i2.ply")], p["empty"], "empty", output=o("i2.ply"))
    case("import-garbage", ["import", p["garbage_ae"], "-o", o("i3.ply")], p["garbage_ae"], output=o("i3.ply"))
    case("import-corrupt-ply", ["import", p["corrupt_ply"], "-o", o("i4.ply")], p["corrupt_ply"], output=o("i4.ply"))
    case("import-no-checkpoints", ["import", p["dir"], "-o", o("i5.ply")], "no level checkpoints", output=o("i5.ply"))
    case("import-bad-from", ["import", p["empty"], "--from", "nerf", "-o", o("i6.ply")], "--from", output=o("i6.ply"))
    # the root
    case("root-unknown-command", ["fit-everything"], "fit-everything")
    case("root-unknown-flag", ["--no-such-flag"], "--no-such-flag")
    return c


@pytest.fixture(scope="module")
def sweep(lang_world, tmp_path_factory):
    d = tmp_path_factory.mktemp("bad_inputs")
    p = _bad_paths(d / "in", lang_world.lang_ply)
    out = d / "out"
    out.mkdir()
    cases = _cases(lang_world, p, out)
    (d / "cases.json").write_text(json.dumps(cases))
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""), COLUMNS="200")
    proc = subprocess.run(
        [sys.executable, str(ROOT / "tests" / "bad_input_driver.py"), str(d / "cases.json"), str(d / "results.json")],
        capture_output=True,
        text=True,
        env=env,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads((d / "results.json").read_text())
    return {c["id"]: (c, results[c["id"]]) for c in cases}


def _ids():
    # the case list needs the world's paths, so ids are listed from a dry build with placeholders
    class W:
        scene_dir = ae_path = lang_ply = rgb_ply = Path("x")
        ae_scenes = [Path("x")]

    fake = {
        k: Path(k)
        for k in (
            "missing",
            "missing_dir",
            "dir",
            "empty",
            "corrupt_ply",
            "garbage_ply",
            "garbage_ae",
            "empty_scene",
            "corrupt_scene",
            "corrupt_features",
            "no_lang_ply",
        )
    }
    return [c["id"] for c in _cases(W, fake, Path("out"))]


@pytest.mark.parametrize("case_id", _ids())
def test_bad_input_fails_with_one_clear_line(sweep, case_id):
    case, res = sweep[case_id]
    err = res["stderr"]
    assert res["code"] is not None, f"{case['argv']}: exception escaped:\n{err}"
    assert res["code"] != 0, f"{case['argv']}: exit 0\n{err}"
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("genls: error:")]
    assert len(errors) == 1 and lines[-1] == errors[0], f"{case['argv']}:\n{err}"
    for needle in case["needles"]:
        assert needle in errors[0], f"{case['argv']}: {errors[0]!r} does not name {needle!r}"
    assert res["stdout"].strip() == "", f"{case['argv']}: wrote to stdout:\n{res['stdout']}"
    if case["output"]:
        assert not Path(case["output"]).exists(), f"{case['argv']}: left {case['output']} behind"
