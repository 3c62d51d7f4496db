"""Hostile inputs to the readers: files whose headers lie about their sizes, values the float32
pipeline cannot use, checkpoints with tensors missing, queries in any script.

Each hostile file is made by hand from a valid one of the language world (tests/lang_world.py):
raw bytes and edited headers, nothing written through the code under test. Each runs through
the real CLI under the 2 GiB data cap of conftest.MEMORY_LIMIT and must end in exactly one
`genls: error:` line naming the file and the field, no traceback, nothing created on the output
side and the input unchanged. The cases a forged size could make allocate run in their own
process (run_genls); the others share one process (tests/bad_input_driver.py), capped too.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import struct
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from conftest import MEMORY_LIMIT, ROOT, _limit_memory, assert_one_line_error, run_genls

TINY_CLIP = ["--clip-model", "genls-tiny", "--clip-pretrained", "none"]


# ---------------------------------------------------------------------------- crafting by hand


def ply_parts(path: Path) -> tuple[bytes, list[str], np.ndarray]:
    """(header bytes, property names, (N, P) float32 rows) of a binary little-endian float PLY."""
    raw = path.read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    header = raw[:end]
    names = [ln.split()[-1] for ln in header.decode("ascii").splitlines() if ln.startswith("property float ")]
    assert len(names) == header.count(b"property "), "the crafting expects float properties only"
    rows = np.frombuffer(raw[end:], "<f4").reshape(-1, len(names)).copy()
    return header, names, rows


def ply_with_value(src: Path, dst: Path, row: int, prop: str, value: float) -> None:
    header, names, rows = ply_parts(src)
    rows[row, names.index(prop)] = value
    dst.write_bytes(header + rows.astype("<f4").tobytes())


def ply_with_count(src: Path, dst: Path, count: int) -> None:
    raw = src.read_bytes()
    n = ply_parts(src)[2].shape[0]
    dst.write_bytes(raw.replace(f"element vertex {n}\n".encode(), f"element vertex {count}\n".encode(), 1))


def npy_bytes(header: dict, data: bytes) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, header)
    return buf.getvalue() + data


def npy_parts(raw: bytes) -> tuple[dict, bytes]:
    fh = io.BytesIO(raw)
    np.lib.format.read_magic(fh)
    shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
    return {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": fortran, "shape": shape}, raw[fh.tell() :]


def npz_with_shape(src: Path, dst: Path, member: str, shape: tuple[int, ...]) -> None:
    """Copy an .npz, rewriting one member's .npy header to declare ``shape`` (data unchanged)."""
    with zipfile.ZipFile(src) as z:
        members = {n: z.read(n) for n in z.namelist()}
    header, data = npy_parts(members[f"{member}.npy"])
    members[f"{member}.npy"] = npy_bytes({**header, "shape": shape}, data)
    with zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED) as z:
        for n, b in members.items():
            z.writestr(n, b)


def safetensors_parts(path: Path) -> tuple[dict, bytes]:
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    return json.loads(raw[8 : 8 + n]), raw[8 + n :]


def safetensors_with_header(src: Path, dst: Path, edit) -> None:
    """Copy a safetensors file with its JSON header passed through ``edit`` (data unchanged)."""
    header, data = safetensors_parts(src)
    edit(header)
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    dst.write_bytes(struct.pack("<Q", len(text)) + text + data)


def claim_encoder_width(width: int):
    def edit(header: dict) -> None:
        doc = json.loads(header["__metadata__"]["genls"])
        doc["architecture"]["encoder_dims"][0] = width
        header["__metadata__"]["genls"] = json.dumps(doc)

    return edit


def claim_tensor_shape(name: str, shape: list[int]):
    def edit(header: dict) -> None:
        begin = header[name]["data_offsets"][0]
        header[name]["shape"] = shape
        header[name]["data_offsets"] = [begin, begin + int(np.prod(shape)) * 4]

    return edit


def checkpoint_without(src: Path, dst: Path, drop: str = "", zero: str = "") -> None:
    """A fit-rgb checkpoint as the safetensors library writes one, with tensor ``drop`` left out
    or tensor ``zero`` zeroed (the library's own reader and writer, not genls')."""
    from safetensors import safe_open
    from safetensors.torch import save_file

    with safe_open(str(src), framework="pt") as f:
        meta = f.metadata()
        tensors = {k: f.get_tensor(k) for k in f.keys() if k != drop}
    if zero:
        tensors[zero] = tensors[zero] * 0
    save_file(tensors, str(dst), metadata=meta)


def sha_tree(*paths: Path) -> dict[str, str]:
    out = {}
    for p in paths:
        for f in sorted([p] if p.is_file() else p.rglob("*")):
            if f.is_file():
                out[str(f)] = hashlib.sha256(f.read_bytes()).hexdigest()
    return out


# ---------------------------------------------------------------------------- the cases


def _build(w, d: Path) -> tuple[list[dict], list[dict]]:
    """(capped cases run one process each, cases run in one shared process)."""
    S, A, L, R = w.scene_dir, w.ae_path, w.lang_ply, w.rgb_ply
    inp, out = d / "in", d / "out"
    inp.mkdir()
    own, shared = [], []

    def case(group, cid, argv, inputs, *needles):
        o = out / cid
        o.mkdir(parents=True)
        argv = [str(a).replace("{out}", str(o)) for a in argv]
        group.append(
            {
                "id": cid,
                "argv": argv,
                "inputs": [str(i) for i in inputs],
                "out": str(o),
                "needles": [str(n) for n in needles],
            }
        )

    def fit_lang(scene, ply, ae=A):
        return ["fit-lang", scene, ply, "--ae", ae, "-o", "{out}/lang.ply"]

    def query(ply, ae=A):
        return ["query", ply, "red teapot", "--ae", ae, *TINY_CLIP, "-o", "{out}/sel.ply"]

    # PLY: a vertex count of 10^12 with the body of 13k vertices
    p = inp / "count.ply"
    ply_with_count(R, p, 10**12)
    case(own, "ply-count", fit_lang(S, p), [p, S, A], p, "1000000000000 vertex")
    # PLY values: a log scale whose exp overflows; a NaN latent; a NaN opacity; a zero quaternion
    p = inp / "huge_scale.ply"
    ply_with_value(R, p, 7, "scale_1", 100.0)
    case(shared, "ply-huge-scale", fit_lang(S, p), [p, S, A], p, "vertex 7", "scale_1", "88.72")
    p = inp / "nan_latent.ply"
    ply_with_value(L, p, 11, "lang_m_3", float("nan"))
    case(shared, "ply-nan-latent", query(p), [p, A], p, "vertex 11", "lang_m_3", "NaN")
    p = inp / "nan_opacity.ply"
    ply_with_value(R, p, 5, "opacity", float("nan"))
    case(shared, "ply-nan-opacity", fit_lang(S, p), [p, S, A], p, "vertex 5", "opacity")
    p = inp / "zero_quat.ply"
    header, names, rows = ply_parts(L)
    rows[3, [names.index(f"rot_{i}") for i in range(4)]] = 0.0
    p.write_bytes(header + rows.tobytes())
    case(shared, "ply-zero-quaternion", query(p), [p, A], p, "vertex 3", "quaternion")

    # the autoencoder: claimed widths of 1e9 and 2e6, a width the tensors do not have, a tensor
    # shape whose bytes the file does not hold
    for width in (10**9, 2 * 10**6):
        p = inp / f"ae_width_{width}.safetensors"
        safetensors_with_header(A, p, claim_encoder_width(width))
        case(own, f"ae-width-{width}", query(L, p), [p, L], p, str(width))
    p = inp / "ae_width_4096.safetensors"
    safetensors_with_header(A, p, claim_encoder_width(4096))
    case(shared, "ae-width-4096", query(L, p), [p, L], p, "encoder.0.weight", "4096")
    p = inp / "ae_tensor_1e9.safetensors"
    safetensors_with_header(A, p, claim_tensor_shape("encoder.0.weight", [10**9, 512]))
    case(own, "ae-tensor-beyond-file", query(L, p), [p, L], p, "encoder.0.weight", "outside")

    # feature NPZs: 10^12 rows declared (fit-lang, ae-pretrain); integer and non-unit features
    frame = f"{w.train_cams[0].stem}.npz"  # a training view (read before anything is written)

    def scene_with(name: str, make) -> Path:
        sd = inp / name
        shutil.copytree(S, sd)
        make(S / "language_features" / frame, sd / "language_features" / frame)
        return sd

    rows_1e12 = lambda src, dst: npz_with_shape(src, dst, "features", (10**12, 512))  # noqa: E731
    sd = scene_with("scene_rows", rows_1e12)
    case(
        own,
        "npz-rows-fit-lang",
        fit_lang(sd, R),
        [sd, R, A],
        sd / "language_features" / frame,
        "features",
        "1000000000000",
    )
    fd = inp / "ae_rows" / "language_features"
    shutil.copytree(w.ae_scenes[0] / "language_features", fd)
    first = sorted(fd.glob("*.npz"))[0]
    rows_1e12(w.ae_scenes[0] / "language_features" / first.name, first)
    case(
        own,
        "npz-rows-ae-pretrain",
        ["ae-pretrain", fd.parent, "-o", "{out}/ae.safetensors"],
        [fd],
        first,
        "features",
        "1000000000000",
    )
    ld = inp / "ae_langsplat"
    ld.mkdir()
    with np.load(sorted(fd.glob("*.npz"))[1]) as z:
        feats = z["features"].astype(np.float32)
    for i in range(2):
        np.save(ld / f"frame_{i:05d}_f.npy", feats)
    forged = ld / "frame_00001_f.npy"
    header, data = npy_parts(forged.read_bytes())
    forged.write_bytes(npy_bytes({**header, "shape": (10**12, 512)}, data))
    case(
        own,
        "npy-rows-ae-pretrain",
        ["ae-pretrain", ld, "-o", "{out}/ae.safetensors"],
        [ld],
        forged,
        "features",
        "1000000000000",
    )

    def int_features(src, dst):
        with np.load(src) as z:
            seg, m = z["seg_maps"], len(z["features"])
        np.savez_compressed(dst, features=np.eye(m, 512, dtype=np.int64), seg_maps=seg)  # unit rows, as ints

    def scaled_features(src, dst):
        with np.load(src) as z:
            np.savez_compressed(dst, features=z["features"] * np.float16(3), seg_maps=z["seg_maps"])

    sd = scene_with("scene_int", int_features)
    case(
        shared,
        "npz-int-features",
        fit_lang(sd, R),
        [sd, R, A],
        sd / "language_features" / frame,
        "features",
        "int64",
        "floats",
    )
    sd = scene_with("scene_scaled", scaled_features)
    case(
        shared,
        "npz-non-unit-features",
        fit_lang(sd, R),
        [sd, R, A],
        sd / "language_features" / frame,
        "features row 0",
        "L2 norm",
        "0.01",
    )

    # the fit-rgb checkpoint: made by fit-rgb itself, then a tensor dropped or zeroed
    good = d / "made" / "good.ckpt.safetensors"
    proc = run_genls(
        "fit-rgb",
        S,
        "-o",
        d / "made" / "r.ply",
        "--iterations",
        "2",
        "--sh-degree",
        "1",
        "--save-every",
        "2",
        "--checkpoint",
        good,
        memory_limit=MEMORY_LIMIT,
    )
    assert proc.returncode == 0 and good.is_file(), proc.stderr

    def resume(ck, sh_degree=1):
        return [
            "fit-rgb",
            S,
            "-o",
            "{out}/r.ply",
            "--sh-degree",
            sh_degree,
            "--iterations",
            "4",
            "--resume",
            "--checkpoint",
            ck,
        ]

    p = inp / "no_sh_dc.ckpt.safetensors"
    checkpoint_without(good, p, drop="param.sh_dc")
    case(shared, "ckpt-missing-tensor", resume(p), [p, S], p, "param.sh_dc")
    p = inp / "zero_quats.ckpt.safetensors"
    checkpoint_without(good, p, zero="param.quats")
    case(shared, "ckpt-zero-quaternions", resume(p), [p, S], p, "Gaussian 0", "quaternion")
    p = inp / "sh3.ckpt.safetensors"
    shutil.copy(good, p)
    case(shared, "ckpt-other-sh-degree", resume(p, sh_degree=3), [p, S], p, "param.sh_rest", "--sh-degree")
    return own, shared


def _result(code, stdout: str, stderr: str) -> subprocess.CompletedProcess:
    return subprocess.CompletedProcess([], code, stdout, stderr)


@pytest.fixture(scope="module")
def hostile(lang_world, tmp_path_factory):
    d = tmp_path_factory.mktemp("hostile")
    env = {"GENLS_QUERY_CACHE": str(d / "query_cache")}
    own, shared = _build(lang_world, d)
    before = {c["id"]: sha_tree(*map(Path, c["inputs"])) for c in own + shared}
    results = {}
    for c in own:
        p = run_genls(*c["argv"], memory_limit=MEMORY_LIMIT, env=env, timeout=300)
        results[c["id"]] = _result(p.returncode, p.stdout, p.stderr)
    (d / "cases.json").write_text(json.dumps(shared))
    full_env = dict(
        os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""), COLUMNS="200", **env
    )
    proc = subprocess.run(
        [sys.executable, str(ROOT / "tests" / "bad_input_driver.py"), str(d / "cases.json"), str(d / "results.json")],
        capture_output=True,
        text=True,
        env=full_env,
        timeout=600,
        preexec_fn=_limit_memory(MEMORY_LIMIT),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    for cid, r in json.loads((d / "results.json").read_text()).items():
        results[cid] = _result(r["code"], r["stdout"], r["stderr"])
    return {c["id"]: (c, results[c["id"]], before[c["id"]]) for c in own + shared}


CASES = [
    "ply-count",
    "ply-huge-scale",
    "ply-nan-latent",
    "ply-nan-opacity",
    "ply-zero-quaternion",
    f"ae-width-{10**9}",
    f"ae-width-{2 * 10**6}",
    "ae-width-4096",
    "ae-tensor-beyond-file",
    "npz-rows-fit-lang",
    "npz-rows-ae-pretrain",
    "npy-rows-ae-pretrain",
    "npz-int-features",
    "npz-non-unit-features",
    "ckpt-missing-tensor",
    "ckpt-zero-quaternions",
    "ckpt-other-sh-degree",
]


def test_every_case_is_listed(hostile):
    assert sorted(hostile) == sorted(CASES)


@pytest.mark.parametrize("case_id", CASES)
def test_hostile_input_is_one_clear_line(hostile, case_id):
    case, proc, before = hostile[case_id]
    assert_one_line_error(proc, *case["needles"])
    assert proc.stdout.strip() == "", proc.stdout
    assert os.listdir(case["out"]) == [], f"{case['argv']}: left {os.listdir(case['out'])}"
    assert sha_tree(*map(Path, case["inputs"])) == before, f"{case['argv']}: changed its input"


# ---------------------------------------------------------------------------- queries in any script


@pytest.mark.parametrize(
    "texts,names",
    [
        (["théière", "赤いティーポット"], ["sel_théière.ply", "sel_赤いティーポット.ply"]),
        (["Crème brûlée / 2"], ["sel.ply"]),
    ],
)
def test_non_ascii_queries_work(lang_world, tmp_path, texts, names):
    from genls_cli.formats.ply import read_ply

    env = {"GENLS_QUERY_CACHE": str(tmp_path / "cache")}
    w = lang_world
    proc = run_genls(
        "query",
        w.lang_ply,
        *texts,
        "--ae",
        w.ae_path,
        *TINY_CLIP,
        "-o",
        tmp_path / "sel.ply",
        "--threshold",
        "0",
        memory_limit=MEMORY_LIMIT,
        env=env,
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["queries"] == texts
    assert [Path(g["output"]).name for g in doc["gaussians"]] == names
    for text, name in zip(texts, names):
        path = tmp_path / name
        raw = path.read_bytes()
        header = raw[: raw.index(b"end_header\n")]
        header.decode("ascii")  # PLY headers are ASCII
        assert f"comment genls query={json.dumps(text)}".encode() in header  # JSON \u escapes
        assert read_ply(path).meta["query"] == text
        # genls query reads the selection back (its comment decoded) and writes the same text again
        again = run_genls(
            "query",
            path,
            text,
            "--ae",
            w.ae_path,
            *TINY_CLIP,
            "-o",
            tmp_path / f"again_{name}",
            "--threshold",
            "0",
            memory_limit=MEMORY_LIMIT,
            env=env,
        )
        assert again.returncode == 0, again.stderr
        assert json.loads(again.stdout)["queries"] == [text]
        assert read_ply(tmp_path / f"again_{name}").meta["query"] == text


def test_slug_keeps_letters_of_any_script():
    from genls_cli.query.outputs import slug

    assert slug("red teapot") == "red_teapot"
    assert slug("Théière") == "théière"
    assert slug("the\u0301ie\u0300re") == "théière"  # NFD input, NFC name
    assert slug("赤いティーポット") == "赤いティーポット"
    assert slug("हिन्दी") == "हिन्दी"  # combining vowel signs stay
    assert slug("a/b\\c:d\x00e") == "a_b_c_d_e"
    assert slug("...") == "query"
    assert len(slug("茶" * 200).encode()) <= 120
    taken: set[str] = set()
    assert [slug(t, taken) for t in ("Tea cup", "tea-cup", "tea cup")] == ["tea_cup", "tea_cup_2", "tea_cup_3"]


@pytest.mark.parametrize(
    "value", ["plain", "théière", "赤い", '"quoted"', " padded ", "tab\there", "", "a=b", "line\nbreak", "\\u00e9"]
)
def test_meta_values_round_trip(value):
    from genls_cli.formats.ply import decode_meta_value, encode_meta_value

    text = encode_meta_value(value)
    assert text.isascii() and "\n" not in text and text == text.strip()
    assert decode_meta_value(text) == value
    if value.isascii() and value.isprintable() and value == value.strip() and not value.startswith('"'):
        assert text == value  # plain values are written as they were (files stay readable as before)


# ---------------------------------------------------------------------------- the checks in process


def test_autoencoder_shapes_from_the_meta_device_match_a_real_module():
    import torch

    from genls_cli.models.autoencoder import build_autoencoder

    for norm in ("layer", "batch", "none"):
        cfg = {"in_dim": 512, "latent_dim": 8, "encoder_dims": [64, 32], "decoder_dims": [32, 64], "norm": norm}
        meta = build_autoencoder(cfg, device="meta").state_dict()
        real = build_autoencoder(cfg).state_dict()
        assert {k: (tuple(v.shape), v.dtype) for k, v in meta.items()} == {
            k: (tuple(v.shape), v.dtype) for k, v in real.items()
        }
        assert all(v.device.type == "meta" for v in meta.values()) and next(iter(real.values())).device.type == "cpu"
    assert torch.get_default_device().type == "cpu"  # the meta context did not leak


def test_safetensors_header_checks(tmp_path):
    import torch
    from safetensors.torch import save_file

    from genls_cli.formats.tensorfile import TensorInfo, read_header

    good = tmp_path / "t.safetensors"
    save_file({"a": torch.zeros(3, 2), "b": torch.arange(4)}, str(good), metadata={"k": "v"})
    infos, meta = read_header(good)
    assert infos == {"a": TensorInfo("F32", (3, 2)), "b": TensorInfo("I64", (4,))} and meta == {"k": "v"}
    raw = good.read_bytes()
    bad = tmp_path / "b.safetensors"
    cases = {
        "shorter than": raw[:5],
        "more than the file": struct.pack("<Q", 10**12) + raw[8:],
        "not JSON": raw[:8] + b"{" * (len(raw) - 8),
    }
    for needle, data in cases.items():
        bad.write_bytes(data)
        with pytest.raises(ValueError, match=needle):
            read_header(bad)
    safetensors_with_header(good, bad, claim_tensor_shape("a", [3, 4]))
    with pytest.raises(ValueError, match="outside"):
        read_header(bad)
    safetensors_with_header(good, bad, lambda h: h["a"].update(shape=[3, 3]))
    with pytest.raises(ValueError, match="is 36 bytes but its byte range holds 24"):
        read_header(bad)
    bad.write_bytes(raw + b"\0" * 8)
    with pytest.raises(ValueError, match="cover"):
        read_header(bad)


def test_npz_member_checks(tmp_path):
    from genls_cli.errors import GenlsError
    from genls_cli.formats.arrays import ArraySpec, load_npz, npz_headers

    src = tmp_path / "a.npz"
    np.savez_compressed(src, x=np.ones((4, 3), np.float32), y=np.zeros(2, np.int32))
    spec = {"x": ArraySpec("f", 2, (None, 8))}
    assert load_npz(src, spec)["x"].shape == (4, 3)
    dst = tmp_path / "b.npz"
    npz_with_shape(src, dst, "x", (5, 3))
    with pytest.raises(GenlsError, match="declares shape \\(5, 3\\)"):
        npz_headers(dst, spec)
    npz_with_shape(src, dst, "x", (4, 9))
    with pytest.raises(GenlsError, match="bound 8"):
        npz_headers(dst, spec)
    with pytest.raises(GenlsError, match="dtype int32, expected floats"):
        npz_headers(src, {"y": ArraySpec("f", 1)})
    with pytest.raises(GenlsError, match="has no array 'z'"):
        npz_headers(src, {"z": ArraySpec("f", 1)})
    # a zip directory promising more than its deflated bytes can hold (central entry of x.npy,
    # uncompressed size at offset 24; written without zip64 so the size is there)
    npz_with_shape(src, dst, "x", (4, 3))
    data = bytearray(dst.read_bytes())
    entry = data.index(b"PK\x01\x02")
    while data[entry + 46 : entry + 51] != b"x.npy":
        entry = data.index(b"PK\x01\x02", entry + 4)
    compressed = struct.unpack("<I", data[entry + 20 : entry + 24])[0]
    data[entry + 24 : entry + 28] = struct.pack("<I", compressed * 2000)
    dst.write_bytes(bytes(data))
    with pytest.raises(GenlsError, match="more than its"):
        npz_headers(dst, spec)


def test_ascii_ply_counts_are_checked(tmp_path):
    from genls_cli.errors import GenlsError
    from genls_cli.formats.ply import read_ply

    names = [
        "x",
        "y",
        "z",
        "f_dc_0",
        "f_dc_1",
        "f_dc_2",
        "opacity",
        "scale_0",
        "scale_1",
        "scale_2",
        "rot_0",
        "rot_1",
        "rot_2",
        "rot_3",
    ]
    body = "\n".join(" ".join(["0"] * 10 + ["1", "0", "0", "0"]) for _ in range(2)) + "\n"
    head = (
        "ply\nformat ascii 1.0\nelement vertex {}\n" + "".join(f"property float {n}\n" for n in names) + "end_header\n"
    )
    p = tmp_path / "a.ply"
    p.write_text(head.format(2) + body)
    assert read_ply(p).num == 2
    p.write_text(head.format(10**9) + body)
    with pytest.raises(GenlsError, match="1000000000 vertex elements"):
        read_ply(p)
