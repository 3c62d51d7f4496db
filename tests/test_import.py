"""`genls import` of LangSplat, LangSplatV2 and Occam's LGS results.

The checkpoints are written here with plain torch in each project's own layout: the 3DGS capture
tuple (sh degree, xyz, f_dc, f_rest, log scales, unnormalised rotations, opacity logits, the
language part, max radii, gradient accumulators, an Adam state dict, spatial lr scale) saved as
``torch.save((capture, iteration))`` under the project's file names, and LangSplat's autoencoder
as the state dict of a transcription of its autoencoder/model.py. The references are
independent of genls: that transcription's decoder, a numpy transcription of LangSplatV2's
top-k softmax codes, and the bytes of the tuples themselves.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import MEMORY_LIMIT, ROOT
from torch import nn

TINY_CLIP = ["--clip-model", "genls-tiny", "--clip-pretrained", "none"]
NAMES = ("green apple", "yellow banana", "wooden chair")
CLUSTER = 60  # Gaussians per named cluster
BACKGROUND = 30
CENTRES = np.array([[-2.0, 0, 0], [0, 0, 0], [2.0, 0, 0]])


class LangSplatAE(nn.Module):
    """LangSplat's autoencoder (autoencoder/model.py there), transcribed: encoder Linear, then
    (BatchNorm1d, ReLU, Linear)*; decoder Linear, then (ReLU, Linear)*; x / |x| after each."""

    def __init__(self, enc=(256, 128, 64, 32, 3), dec=(16, 32, 64, 128, 256, 256, 512)):
        super().__init__()
        layers = [nn.Linear(512, enc[0])]
        for a, b in zip(enc[:-1], enc[1:]):
            layers += [nn.BatchNorm1d(a), nn.ReLU(), nn.Linear(a, b)]
        self.encoder = nn.ModuleList(layers)
        layers = [nn.Linear(enc[-1], dec[0])]
        for a, b in zip(dec[:-1], dec[1:]):
            layers += [nn.ReLU(), nn.Linear(a, b)]
        self.decoder = nn.ModuleList(layers)

    def encode(self, x):
        for m in self.encoder:
            x = m(x)
        return x / x.norm(dim=-1, keepdim=True)

    def decode(self, x):
        for m in self.decoder:
            x = m(x)
        return x / x.norm(dim=-1, keepdim=True)


def _geometry(rng, n: int):
    """Items 1-6 of a capture (frozen nn.Parameters, as LangSplat's language runs hold them)."""
    xyz = np.concatenate(
        [c + 0.2 * rng.normal(size=(CLUSTER, 3)) for c in CENTRES] + [rng.normal(size=(n - 3 * CLUSTER, 3)) + [0, 4, 0]]
    )

    def par(a):
        return nn.Parameter(torch.from_numpy(np.asarray(a, np.float32)), requires_grad=False)

    return [
        par(xyz),
        par(rng.normal(size=(n, 1, 3))),
        par(0.1 * rng.normal(size=(n, 15, 3))),
        par(rng.uniform(-4, -2, (n, 3))),
        par(rng.normal(size=(n, 4))),  # unnormalised, as 3DGS stores them
        par(rng.normal(size=(n, 1))),
    ]


def _capture(geometry, language: list, n: int):
    """The capture tuple of LangSplat's gaussian_model.py with ``language`` after the opacity."""
    lang = [nn.Parameter(t.clone()) for t in language]
    opt = torch.optim.Adam([{"params": lang, "lr": 0.0025, "name": "language_feature"}], lr=0.0, eps=1e-15)
    for t in lang:
        t.grad = torch.ones_like(t)
    opt.step()
    with torch.no_grad():
        for t, src in zip(lang, language):
            t.copy_(src)
    tail = [torch.zeros(n), torch.zeros(n, 1), torch.zeros(n, 1), opt.state_dict(), 4.25]
    return (3, *geometry, *lang, *tail)


def _dual(clip, names):
    from eval_scaffold import dual_features

    return dual_features(clip, list(names))


def _langsplat_ae(dual: np.ndarray, seed: int = 0) -> LangSplatAE:
    """LangSplat's default widths; a random encoder with random BatchNorm statistics and a decoder
    made to send the latent axes +e0, +e1, +e2 to the planted features of NAMES."""
    torch.manual_seed(seed)
    ae = LangSplatAE()
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in ae.encoder:
            if isinstance(m, nn.BatchNorm1d):
                m.running_mean.normal_(0, 0.2, generator=g)
                m.running_var.uniform_(0.5, 2.0, generator=g)
                m.weight.uniform_(0.5, 1.5, generator=g)
                m.bias.normal_(0, 0.1, generator=g)
                m.num_batches_tracked.fill_(1234)
        lin = [m for m in ae.decoder if isinstance(m, nn.Linear)]
        for i, m in enumerate(lin):
            m.weight.normal_(0, 0.002, generator=g)
            m.bias.normal_(0, 0.002, generator=g)
            if i == 0:
                m.weight[:3, :3] += torch.eye(3)
                m.weight[3:6, :3] -= torch.eye(3)
            elif i < len(lin) - 1:
                m.weight[:6, :6] += torch.eye(6)
            else:
                m.weight[:, :3] += torch.from_numpy(dual.T)
    return ae.eval()


def _linear_ae(path, basis: np.ndarray) -> np.ndarray:
    """A genls autoencoder 512 -> k -> 512 that projects onto the span of ``basis`` rows (a PCA
    autoencoder in genls's own format); returns its orthonormal (512, k) basis."""
    from genls_cli.models.autoencoder import LanguageAutoencoder, save_autoencoder

    q, _ = np.linalg.qr(basis.T.astype(np.float64))
    q = q.astype(np.float32)
    m = LanguageAutoencoder(latent_dim=q.shape[1], encoder_dims=(), decoder_dims=(), norm="none")
    with torch.no_grad():
        m.encoder[0].weight.copy_(torch.from_numpy(q.T))
        m.decoder[0].weight.copy_(torch.from_numpy(q))
        m.encoder[0].bias.zero_()
        m.decoder[0].bias.zero_()
    save_autoencoder(path, m, {"note": "test: a projection onto planted directions"})
    return q


def _unit(x):
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _v2_features(logits: np.ndarray, books: np.ndarray, k: int) -> np.ndarray:
    """LangSplatV2's feature (utils/vq_utils.py there) in numpy: per layer the softmax of its
    logits, all but the k largest zeroed, renormalised (+1e-10), times the codebook, summed."""
    layers, size, _ = books.shape
    out = 0
    for i in range(layers):
        lg = logits[:, i * size : (i + 1) * size].astype(np.float64)
        p = np.exp(lg - lg.max(1, keepdims=True))
        p /= p.sum(1, keepdims=True)
        keep = np.zeros_like(p, bool)
        np.put_along_axis(keep, np.argsort(-p, 1)[:, :k], True, 1)
        w = np.where(keep, p, 0)
        w /= w.sum(1, keepdims=True) + 1e-10
        out = out + w @ books[i]
    return out


def _cluster_of(means: np.ndarray) -> np.ndarray:
    d = np.linalg.norm(means[:, None, :] - CENTRES[None], axis=2)
    return np.where(d.min(1) < 1.0, d.argmin(1), -1)


def _bits(a) -> bytes:
    return np.ascontiguousarray(np.asarray(a, np.float32)).tobytes()


@pytest.fixture(scope="module")
def tiny_clip():
    from genls_cli.models.clip import load_clip

    return load_clip("genls-tiny", None)


@pytest.fixture(scope="module")
def world(tmp_path_factory, tiny_clip):
    """LangSplat, LangSplatV2 and Occam's LGS results of one small scene, in their folder layouts."""
    root = tmp_path_factory.mktemp("import")
    rng = np.random.default_rng(0)
    n = 3 * CLUSTER + BACKGROUND
    geometry = _geometry(rng, n)
    geometry[0].data[2] = geometry[0].data[1]  # an exact duplicate Gaussian: rows 1 and 2 are the same
    for t in geometry[1:]:
        t.data[2] = t.data[1]
    cluster = np.repeat([0, 1, 2, -1], [CLUSTER, CLUSTER, CLUSTER, BACKGROUND])
    dual = _dual(tiny_clip, NAMES)
    w = {"root": root, "geometry": geometry, "cluster": cluster, "dual": dual, "n": n}

    # LangSplat: output/<scene>_<level>/chkpnt30000.pth and autoencoder/ckpt/<scene>/best_ckpt.pth
    latents = []
    for level in (1, 2, 3):
        z = np.zeros((n, 3), np.float32)
        named = cluster >= 0
        z[named, cluster[named]] = rng.uniform(0.5, 2.0, named.sum())
        z[named] += 0.02 * rng.normal(size=(named.sum(), 3))  # the background, never seen, stays at zero
        latents.append(z)
        run = root / "output" / f"scene_{level}"
        run.mkdir(parents=True)
        _save_as_on_cuda((_capture(geometry, [torch.from_numpy(z)], n), 30000), run / "chkpnt30000.pth")
    torch.save((_capture(geometry, [torch.zeros(n, 3)], n), 7000), root / "output" / "scene_1" / "chkpnt7000.pth")
    ae = _langsplat_ae(dual)
    (root / "autoencoder" / "ckpt" / "scene").mkdir(parents=True)
    torch.save(ae.state_dict(), root / "autoencoder" / "ckpt" / "scene" / "best_ckpt.pth")
    w.update(latents=latents, langsplat_ae=ae)

    # LangSplatV2: output/<scene>_<index>_<level>/chkpnt10000.pth, 2 layers of 8 codes
    books = np.concatenate([dual, _unit(rng.normal(size=(13, 512)))]).reshape(2, 8, 512).astype(np.float32)
    books[1] *= 0.1
    v2 = []
    for level in (1, 2, 3):
        lg = rng.normal(size=(n, 16)).astype(np.float32)
        named = cluster >= 0
        lg[np.flatnonzero(named), cluster[named]] += 6.0
        lg[np.flatnonzero(~named), 3 + np.flatnonzero(~named) % 5] += 6.0  # the background: unnamed codes
        v2.append(lg)
        run = root / "v2" / f"scene_0_{level}"
        run.mkdir(parents=True)
        cap = _capture(geometry, [torch.from_numpy(lg), torch.from_numpy(books)], n)
        torch.save((cap, 10000), run / "chkpnt10000.pth")
    w.update(v2_logits=v2, books=books)
    w["v2_ae_basis"] = _linear_ae(root / "v2_ae.safetensors", books.reshape(16, 512))

    # Occam's LGS: chkpnt30000_langfeat_<level>.pth, each level pruned to the Gaussians it saw
    keep = [cluster != 2, ~((cluster == 2) & (np.arange(n) % 3 == 0)), cluster != -1]
    basis = np.concatenate([dual, _unit(rng.normal(size=(13, 512)))]).astype(np.float32)
    keep[0][[1, 2]] = True
    feats = []
    for level, k in zip((1, 2, 3), keep):
        idx = np.flatnonzero(k)
        f = 0.05 * rng.normal(size=(len(idx), 512))
        named = cluster[idx] >= 0
        f[named] += dual[cluster[idx][named]] * rng.uniform(0.5, 1.5, (named.sum(), 1))
        f[~named] += basis[3 + np.arange((~named).sum()) % 13]  # the background: other concepts
        f[-1] = 0  # a Gaussian whose feature weight stayed zero
        f = f.astype(np.float32)
        feats.append(f)
        pruned = [nn.Parameter(t.data[torch.from_numpy(idx)].clone(), requires_grad=False) for t in geometry]
        (root / "occam").mkdir(exist_ok=True)
        torch.save(
            (_capture(pruned, [torch.from_numpy(f)], len(idx)), 0), root / "occam" / f"chkpnt30000_langfeat_{level}.pth"
        )
    w.update(occam_keep=keep, occam_feats=feats, occam_ae_basis=_linear_ae(root / "occam_ae.safetensors", basis))
    w["clip"] = tiny_clip

    out = root / "imported"
    runs = [root / "v2" / f"scene_0_{lv}" / "chkpnt10000.pth" for lv in (1, 2, 3)]
    cases = {
        "langsplat": [
            *("import", root / "output" / "scene", "--autoencoder", root / "autoencoder" / "ckpt"),
            *("-o", out / "ls.ply"),
        ],
        "langsplatv2": ["import", *runs, "--ae", root / "v2_ae.safetensors", "-o", out / "v2.ply"],
        "occam": ["import", root / "occam", "--ae", root / "occam_ae.safetensors", "-o", out / "occam.ply"],
    }
    w["bad_cases"] = _bad_cases(root, n, geometry)
    cases = {k: [*v, "--json"] for k, v in cases.items()} | {k: v[0] for k, v in w["bad_cases"].items()}
    w["imports"] = _entry_point(cases, root, MEMORY_LIMIT)  # every import and refusal within 2 GB
    w["out"] = out
    return w


def _entry_point(cases: dict[str, list], folder, memory_limit: int | None = None) -> dict[str, dict]:
    """Run genls command lines through the real entry point, all in one process (one torch
    import: tests/bad_input_driver.py), allocating at most ``memory_limit`` bytes (conftest's
    MEMORY_LIMIT); {id: {"code", "stdout", "stderr"}}."""
    import resource

    spec = [{"id": k, "argv": [str(a) for a in v]} for k, v in cases.items()]
    (folder / "cases.json").write_text(json.dumps(spec))
    env = dict(os.environ, PYTHONPATH=str(ROOT), COLUMNS="200")
    driver = ROOT / "tests" / "bad_input_driver.py"
    proc = subprocess.run(
        [sys.executable, str(driver), str(folder / "cases.json"), str(folder / "results.json")],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
        preexec_fn=(lambda: resource.setrlimit(resource.RLIMIT_DATA, (memory_limit, memory_limit)))
        if memory_limit
        else None,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads((folder / "results.json").read_text())


def _imported(world, name: str) -> dict:
    res = world["imports"][name]
    assert res["code"] == 0, res["stderr"][-3000:]
    return json.loads(res["stdout"])


def _select(clip, ply, ae, text, threshold: float = 0.8, centres: bool = True) -> np.ndarray:
    """The centres (or indices) of the Gaussians a 3D query of ``text`` selects, decoded exactly
    and decided as genls query decides them (the threshold given, so margins at the cut are the
    real arithmetic's: docs/design.md, "Exactness under rounding")."""
    from genls_cli.query import load_field
    from genls_cli.query.relevancy import Queries
    from genls_cli.query.selection import gaussian_relevancy, select

    field = load_field(ply, ae)
    queries = Queries.encode(clip, [text])
    (sel,) = select(
        gaussian_relevancy(field, queries, field.levels, exact=True, threshold=threshold), [text], threshold
    )
    return field.means[sel.index] if centres else sel.index


def _assert_geometry(cloud, geometry, rows=None):
    rows = np.arange(geometry[0].shape[0]) if rows is None else rows
    t = [g.detach().numpy()[rows] for g in geometry]
    assert cloud.means.tobytes() == _bits(t[0])
    assert cloud.sh.tobytes() == _bits(np.concatenate([t[1], t[2]], 1))
    assert cloud.log_scales.tobytes() == _bits(t[3])
    assert cloud.quats.tobytes() == _bits(t[4])  # as stored, not normalised
    assert cloud.opacity_logits.tobytes() == _bits(t[5][:, 0])


def test_langsplat_import_decodes_as_langsplat_and_answers_a_query(world, tmp_path):
    from genls_cli.formats.ply import read_ply
    from genls_cli.models.autoencoder import load_autoencoder
    from genls_cli.models.numpy_decoder import load_numpy_decoder

    out = world["out"] / "ls.ply"
    doc = _imported(world, "langsplat")
    ae_out = world["out"] / "ls.ae.safetensors"
    assert doc["source"] == "langsplat" and doc["autoencoder"] == str(ae_out) and doc["latent_dim"] == 3
    assert [c["iteration"] for c in doc["checkpoints"]] == [30000] * 3  # the latest of each run
    cloud = read_ply(out)
    _assert_geometry(cloud, world["geometry"])
    for lv, z in zip("sml", world["latents"]):
        assert cloud.lang[lv].tobytes() == z.tobytes()
    assert cloud.meta["ae_sha256"] == doc["ae_sha256"]

    ref = world["langsplat_ae"]
    decoder, _ = load_numpy_decoder(ae_out)
    z = np.concatenate(world["latents"])
    z = z[np.any(z != 0, axis=1)]
    with torch.no_grad():  # LangSplat normalises each Gaussian's latent before rendering it
        want = ref.decode(torch.from_numpy(z / np.linalg.norm(z, axis=1, keepdims=True))).numpy()
    assert np.abs(decoder(z) - want).max() < 1e-6
    model, _ = load_autoencoder(ae_out)
    x = torch.from_numpy(_unit(np.random.default_rng(1).normal(size=(64, 512))).astype(np.float32))
    with torch.no_grad():  # the encoder: BatchNorm with LangSplat's running statistics (eval mode)
        assert (model.encode(x) - ref.encode(x)).abs().max() < 1e-6
        assert (model.decode(ref.encode(x)) - ref.decode(ref.encode(x))).abs().max() < 1e-6

    got = _cluster_of(_select(world["clip"], out, ae_out, "green apple"))
    assert (got == 0).all() and len(got) >= CLUSTER // 2, np.bincount(got + 1)


def test_langsplatv2_import_is_the_top_k_softmax_codebook_feature(world, tmp_path):
    from genls_cli.formats.ply import read_ply
    from genls_cli.models.numpy_decoder import load_numpy_decoder

    root, out = world["root"], world["out"] / "v2.ply"
    doc = _imported(world, "langsplatv2")
    assert doc["source"] == "langsplatv2" and doc["gaussians"] == world["n"]
    cloud = read_ply(out)
    _assert_geometry(cloud, world["geometry"])
    decoder, _ = load_numpy_decoder(root / "v2_ae.safetensors")
    for lv, lg in zip("sml", world["v2_logits"]):
        want = _unit(_v2_features(lg, world["books"], 4))  # in the autoencoder's span: reconstructed exactly
        assert np.abs(decoder(cloud.lang[lv]) - want).max() < 1e-5
        assert doc["fidelity"]["levels"][lv]["cosine"] > 0.9999
    # another top-k gives other features: the formula, not just the codebook, is checked
    other = _unit(_v2_features(world["v2_logits"][0], world["books"], 1))
    assert np.abs(decoder(cloud.lang["s"]) - other).max() > 1e-3

    got = _cluster_of(_select(world["clip"], out, root / "v2_ae.safetensors", "yellow banana"))
    assert (got == 1).all() and len(got) >= CLUSTER // 2, np.bincount(got + 1)


def test_occam_levels_merge_into_one_field_by_exact_geometry(world, tmp_path):
    from genls_cli.formats.ply import read_ply

    root, out = world["root"], world["out"] / "occam.ply"
    doc = _imported(world, "occam")
    assert doc["source"] == "occam"
    keep = world["occam_keep"]
    # the union in order of first appearance: level s's Gaussians, then m's new ones, then l's
    order = list(np.flatnonzero(keep[0]))
    for k in keep[1:]:
        order += [i for i in np.flatnonzero(k) if i not in set(order)]
    order = np.array(order)
    cloud = read_ply(out)
    assert cloud.num == len(order) == doc["gaussians"]
    _assert_geometry(cloud, world["geometry"], order)
    q = world["occam_ae_basis"]
    for lv, k, f in zip("sml", keep, world["occam_feats"]):
        has = np.any(cloud.lang[lv] != 0, axis=1)
        kept = k[order]
        row = np.cumsum(k) - 1  # the row of each kept Gaussian in that level's checkpoint
        nonzero = kept.copy()
        nonzero[kept] = np.any(f[row[order[kept]]] != 0, axis=1)
        assert np.array_equal(has, nonzero)  # zero where the level pruned it (or its feature was zero)
        u = _unit(f[row[order[has]]].astype(np.float64))
        proj = u @ q @ q.T
        z = cloud.lang[lv][has]
        assert np.abs(_unit(z @ q.T.astype(np.float64)) - _unit(proj)).max() < 1e-5
        # the reported fidelity: the cosine of a feature with its reconstruction
        cos = np.linalg.norm(proj, axis=1)
        assert doc["fidelity"]["levels"][lv]["cosine"] == pytest.approx(cos.mean(), abs=1e-5)
        assert doc["fidelity"]["levels"][lv]["measured"] == len(f) - 1  # the zero feature has no language
    got = _cluster_of(_select(world["clip"], out, root / "occam_ae.safetensors", "wooden chair"))
    assert (got == 2).all() and len(got) >= CLUSTER // 2, np.bincount(got + 1)


# ------------------------------------------------------------------------------------- refusals


def _save_as_on_cuda(obj, path) -> None:
    """torch.save as on a GPU: every storage tagged cuda:0 (what LangSplat's checkpoints hold)."""
    import struct
    import zipfile

    torch.save(obj, path.with_suffix(".src"))
    cpu, cuda = b"X" + struct.pack("<I", 3) + b"cpu", b"X" + struct.pack("<I", 6) + b"cuda:0"
    with zipfile.ZipFile(path.with_suffix(".src")) as src, zipfile.ZipFile(path, "w") as out:
        for info in src.infolist():
            data = src.read(info.filename)
            if info.filename.endswith("data.pkl"):
                assert cpu in data
                data = data.replace(cpu, cuda)
            out.writestr(info.filename, data)
    path.with_suffix(".src").unlink()


def _forged(path) -> None:
    """A checkpoint whose pickle claims a 4 GiB tensor over a 48 KiB storage record."""
    import struct
    import zipfile

    torch.save(((0, torch.zeros(12345)), 1), path.with_suffix(".src"))
    with zipfile.ZipFile(path.with_suffix(".src")) as src, zipfile.ZipFile(path, "w") as out:
        for info in src.infolist():
            data = src.read(info.filename)
            if info.filename.endswith("data.pkl"):
                data = data.replace(b"M" + struct.pack("<H", 12345), b"J" + struct.pack("<i", 1 << 30))
            out.writestr(info.filename, data)


class Arbitrary:
    """A class a checkpoint must not be able to make genls construct."""


def _bad_cases(root, n: int, g) -> dict[str, tuple]:
    """Bad inputs beside the valid ones (argv, words the one error line must hold) and two plain
    scenes (argv alone): an RGB-only checkpoint and a 3DGS PLY."""
    from genls_cli.formats.ply import GaussianCloud, write_ply

    tmp_path = root / "cases"
    run = [root / "output" / f"scene_{lv}" / "chkpnt30000.pth" for lv in (1, 2, 3)]
    ae = root / "autoencoder" / "ckpt" / "scene" / "best_ckpt.pth"
    bad = tmp_path / "bad"
    bad.mkdir(parents=True)
    data = run[1].read_bytes()
    (bad / "truncated.pth").write_bytes(data[: len(data) // 2])
    torch.save((_capture(g, [torch.zeros(n, 3)], n)[:11], 30000), bad / "eleven.pth")
    moved = [nn.Parameter(t.detach().clone(), requires_grad=False) for t in g]
    moved[0].data[17, 1] += 1e-3
    torch.save((_capture(moved, [torch.zeros(n, 3)], n), 30000), bad / "moved.pth")
    torch.save((Arbitrary(), 30000), bad / "class.pth")
    torch.save({"a": torch.zeros(2)}, bad / "legacy.pth", _use_new_zipfile_serialization=False)
    _forged(bad / "forged.pth")
    sd = dict(torch.load(ae, weights_only=True))
    sd["decoder.4.weight"] = torch.zeros(33, 32)
    torch.save(sd, bad / "ae_shape.pth")
    rgb = _capture(g, [], n)
    torch.save((rgb, 30000), bad / "rgb.pth")
    plain = GaussianCloud(
        *(
            np.asarray(a, np.float32)
            for a in (
                g[0].detach(),
                np.concatenate([g[1].detach(), g[2].detach()], 1),
                g[5].detach()[:, 0],
                g[3].detach(),
                g[4].detach(),
            )
        )
    )
    write_ply(bad / "3dgs.ply", plain)
    o = lambda name: str(tmp_path / "out" / name)  # noqa: E731
    cases = {
        "truncated": (
            ["import", run[0], bad / "truncated.pth", run[2], "--autoencoder", ae, "-o", o("t.ply")],
            "truncated.pth",
            "truncated or corrupt",
        ),
        "length": (
            ["import", run[0], run[1], bad / "eleven.pth", "--autoencoder", ae, "-o", o("l.ply")],
            "eleven.pth",
            "11 items",
        ),
        "mismatch": (
            ["import", run[0], bad / "moved.pth", run[2], "--autoencoder", ae, "-o", o("m.ply")],
            "moved.pth",
            "level m",
            "Gaussian 17",
        ),
        "class": (["import", bad / "class.pth", "-o", o("c.ply")], "class.pth", "Arbitrary", "never unpickles"),
        "legacy": (["import", bad / "legacy.pth", "-o", o("g.ply")], "legacy.pth", "legacy"),
        "forged": (["import", bad / "forged.pth", "-o", o("f.ply")], "forged.pth", "more data than the file holds"),
        "ae-shape": (
            ["import", root / "output", "--autoencoder", bad / "ae_shape.pth", "-o", o("a.ply")],
            "ae_shape.pth",
            "decoder.4.bias",
        ),
        "ae-not-a-state-dict": (
            ["import", root / "output", "--autoencoder", run[0], "-o", o("b.ply")],
            "not a LangSplat autoencoder",
        ),
        "no-autoencoder": (["import", root / "output", "-o", o("n.ply")], "--autoencoder"),
        "no-ae": (["import", root / "occam", "-o", o("x.ply")], "--ae", "512-d"),
        "two-files": (["import", run[0], run[1], "-o", o("2.ply")], "2 checkpoints"),
        "empty-folder": (["import", bad, "-o", o("e.ply")], "no level checkpoints"),
        "one-level": (["import", run[0], "--autoencoder", ae, "-o", o("1.ply")], "one level"),
        "rgb": (["import", bad / "rgb.pth", "-o", tmp_path / "ok" / "rgb.ply"],),
        "3dgs": (["import", bad / "3dgs.ply", "-o", tmp_path / "ok" / "3dgs.ply"],),
    }
    return cases


def test_refusals_and_plain_scenes_through_the_entry_point(world):
    from genls_cli.formats.ply import read_ply

    cases, results, tmp_path, g = world["bad_cases"], world["imports"], world["root"] / "cases", world["geometry"]
    for cid, (_argv, *needles) in cases.items():
        res = results[cid]
        if not needles:
            continue
        lines = [ln for ln in res["stderr"].splitlines() if ln.strip()]
        errors = [ln for ln in lines if ln.startswith("genls: error:")]
        assert res["code"] not in (0, None) and len(errors) == 1 and lines[-1] == errors[0], (cid, res)
        for needle in needles:
            assert str(needle) in errors[0], (cid, errors[0])
        assert not any((tmp_path / "out").glob("*")), cid
    for cid in ("rgb", "3dgs"):  # plain scenes: the geometry as stored, no latents, no header comments
        assert results[cid]["code"] == 0, results[cid]
        cloud = read_ply(tmp_path / "ok" / f"{cid}.ply")
        _assert_geometry(cloud, g)
        assert not cloud.lang and b"comment" not in (tmp_path / "ok" / f"{cid}.ply").read_bytes()[:4000]


# ------------------------------------------------------------------ an imported field in use


VIEW = "frame_00001.png"


@pytest.fixture(scope="module")
def planted(tiny_clip, tmp_path_factory):
    """The oracle field of tests/eval_scaffold.py exported as Occam's LGS would write it (each
    Gaussian's 512-d planted feature per level), then imported, evaluated, queried and coloured
    through the entry point in one process. Its features' dot product with each canonical phrase
    is 0.2 of their own name's, so every other name's relevancy is below 0.5 by a margin (0.418
    at most, 0.789 at least for their own) that no text tower's rounding moves: the planted
    entity is what a query at 0.5 selects, on every CPU and text path."""
    import shutil

    from eval_scaffold import dual_features, planted_cloud, vocabulary

    from genls_cli.formats.ply import write_ply
    from genls_cli.models.autoencoder import encode, load_autoencoder
    from genls_cli.synth import generate

    root = tmp_path_factory.mktemp("planted")
    scene = root / "demo"
    generate(scene, "demo", 0)
    labels = root / "label"
    labels.mkdir()
    shutil.copy(scene / "label" / "frame_00001.json", labels)
    # the oracle field, with a linear autoencoder onto the planted features' span (no training)
    names = vocabulary(scene)
    features = dual_features(tiny_clip, names, canonical=0.2)
    ae = root / "ae.safetensors"
    _linear_ae(ae, features)
    model, meta = load_autoencoder(ae)
    named = encode(model, features)
    src = planted_cloud(scene, [VIEW], names, named, meta["weights_sha256"])
    write_ply(root / "planted.ply", src)
    n = src.num
    geometry = [
        torch.from_numpy(a)
        for a in (src.means, src.sh[:, :1], src.sh[:, 1:], src.log_scales, src.quats, src.opacity_logits[:, None])
    ]
    (root / "occam").mkdir()
    for level, lv in zip((1, 2, 3), "sml"):
        who = np.argmin(((src.lang[lv][:, None, :] - named[None]) ** 2).sum(2), 1)
        feats = torch.from_numpy(features[who])
        torch.save((_capture(geometry, [feats], n), 0), root / "occam" / f"chkpnt30000_langfeat_{level}.pth")
    ply, pca = root / "imported.ply", root / "pca"
    eval_args = ["--labels", labels, "--mean-filter", "5", "--smooth-filter", "3"]
    cases = {
        "import": ["import", root / "occam", "--ae", ae, "-o", ply, "--json"],
        "eval": ["eval", ply, "--scene", scene, "--ae", ae, *TINY_CLIP, *eval_args, "--json"],
        "query": ["query", ply, "red teapot", "--ae", ae, *TINY_CLIP, "--json"],
        "pca-viz": ["pca-viz", ply, "--ae", ae, "--scene", scene, "--views", VIEW, "-o", pca, "--json"],
        "render": ["render", ply, "--scene", scene, "--views", VIEW, "-o", root / "render", "--json"],
        "render-original": [
            "render",
            root / "planted.ply",
            "--scene",
            scene,
            "--views",
            VIEW,
            "-o",
            root / "r0",
            "--json",
        ],
    }
    saved = os.environ.get("GENLS_QUERY_CACHE")
    os.environ.setdefault("GENLS_QUERY_CACHE", str(root / "cache"))
    try:
        results = _entry_point(cases, root)
    finally:  # the module's cache folder is not left to the tests that run after it
        if saved is None:
            del os.environ["GENLS_QUERY_CACHE"]
    for cid, res in results.items():
        assert res["code"] == 0, (cid, res["stderr"][-3000:])
    docs = {k: json.loads(v["stdout"]) for k, v in results.items()}
    teapot = named[names.index("red teapot")]  # the Gaussians planted with it, per level
    truth = {lv: np.flatnonzero((src.lang[lv] == teapot).all(1)) for lv in "sml"}
    return {"src": src, "src_ply": root / "planted.ply", "ply": ply, "ae": ae, "pca": pca, "root": root} | {
        "truth": truth,
        **docs,
    }


@pytest.mark.slow  # eval, query and pca-viz end to end: about 20 s on two idle cores
@pytest.mark.numeric
def test_the_imported_field_evaluates_queries_and_colours_as_the_original(planted, tiny_clip):
    from genls_cli.formats.ply import read_ply

    src, got = planted["src"], read_ply(planted["ply"])
    assert planted["import"]["gaussians"] == src.num and got.means.tobytes() == src.means.tobytes()
    assert got.sh.tobytes() == src.sh.tobytes() and got.quats.tobytes() == src.quats.tobytes()
    for lv in "sml":  # the planted feature re-encoded by the same autoencoder: the same latent
        assert np.abs(got.lang[lv] - src.lang[lv]).max() < 1e-5
    s = planted["eval"]["summary"]
    assert s["localization"] == 1.0 and s["iou"] >= 0.8, s  # the oracle field's acceptance (test_eval_cli)
    (q,) = planted["query"]["gaussians"]
    ref = _select(tiny_clip, planted["src_ply"], planted["ae"], "red teapot", 0.5, centres=False)
    assert np.array_equal(ref, planted["truth"][q["best_level"]]) and len(ref) > 100  # the planted teapot
    assert q["count"] == len(ref)
    assert planted["pca-viz"]["levels"] and (planted["pca"] / "pca_m.ply").is_file()
    # genls render (RGB): the same geometry renders the same pixels as the original field
    png = (planted["root"] / "render" / VIEW).read_bytes()
    assert png == (planted["root"] / "r0" / VIEW).read_bytes() and planted["render"]


@pytest.mark.slow
@pytest.mark.numeric
def test_the_viewer_opens_the_imported_field_and_selects_as_on_the_original(planted, tiny_clip):
    from genls_cli.ops.sh import SH_C0
    from genls_cli.viewer.session import open_session

    pytest.importorskip("viser")
    session = open_session(planted["ply"], planted["ae"], "genls-tiny", None, max_splats=2000)
    (sel,) = session.query("red teapot", "auto", 0.5).selections
    ref = _select(tiny_clip, planted["src_ply"], planted["ae"], "red teapot", 0.5, centres=False)
    assert np.array_equal(ref, planted["truth"][sel.level]) and len(ref) > 100  # the planted teapot
    assert np.array_equal(sel.index, ref)
    want = np.clip(SH_C0 * planted["src"].sh[session.splats.index, 0] + 0.5, 0, 1).astype(np.float32)
    assert np.array_equal(session.colors("rgb"), want)


def test_the_folder_layouts_users_keep_are_found(tmp_path):
    """LangSplat's autoencoder in ckpt/<scene>/ or <dir>/<scene>/ae_ckpt/; the runs of LangSplat
    (<scene>_1/2/3) and LangSplatV2 (<scene>_<index>_1/2/3), each its latest checkpoint; Occam's
    chkpnt<it>_langfeat_<level>.pth, the latest iteration all three levels have."""
    from genls_cli.errors import GenlsError
    from genls_cli.migrate.importer import find_level_checkpoints, resolve_checkpoints
    from genls_cli.migrate.langsplat_ae import find_langsplat_autoencoder

    def touch(*parts):
        p = tmp_path.joinpath(*parts)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"")
        return p

    a = touch("ckpt", "teatime", "best_ckpt.pth")
    b = touch("runs", "ramen", "ae_ckpt", "best_ckpt.pth")
    assert find_langsplat_autoencoder(tmp_path / "ckpt", "teatime") == a
    assert find_langsplat_autoencoder(tmp_path / "runs", "ramen") == b
    assert find_langsplat_autoencoder(tmp_path / "runs", None) == b  # the only one there
    with pytest.raises(GenlsError, match="no LangSplat autoencoder"):
        find_langsplat_autoencoder(tmp_path / "ckpt", "ramen")
    for lv in (1, 2, 3):
        touch("v2", f"teatime_0_{lv}", "chkpnt2000.pth")
        touch("v2", f"teatime_0_{lv}", "chkpnt10000.pth")
        touch("occam", f"chkpnt30000_langfeat_{lv}.pth")
    touch("occam", "chkpnt40000_langfeat_1.pth")  # an unfinished later run: one level only
    files, scene = find_level_checkpoints(tmp_path / "v2")
    assert scene == "teatime_0" and [f.relative_to(tmp_path / "v2").as_posix() for f in files] == [
        f"teatime_0_{lv}/chkpnt10000.pth" for lv in (1, 2, 3)
    ]
    files, _ = find_level_checkpoints(tmp_path / "occam")
    assert [f.name for f in files] == [f"chkpnt30000_langfeat_{lv}.pth" for lv in (1, 2, 3)]
    for lv in (1, 2, 3):
        touch("v2", f"ramen_0_{lv}", "chkpnt10000.pth")
    with pytest.raises(GenlsError, match="several scenes"):
        find_level_checkpoints(tmp_path / "v2")
    files, scene = resolve_checkpoints([tmp_path / "v2" / "ramen_0"])  # the runs' common prefix
    assert scene == "ramen_0" and [f.parent.name for f in files] == ["ramen_0_1", "ramen_0_2", "ramen_0_3"]
