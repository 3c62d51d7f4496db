"""read_query_arrays, the 3D query's own PLY reader (no plyfile), against read_ply (plyfile):
the same arrays bit for bit, the same one-line GenlsError for every bad file, and the PLY
sidecar and the query's field built from it serving the same arrays.

Files are written the way the real tools write them: genls (write_ply), 3DGS (plyfile with
3DGS's property order), other tools (plyfile with doubles, extra properties, ASCII, big
endian); hostile ones are edited by hand (bytes and header lines).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from plyfile import PlyData, PlyElement

from genls_cli.errors import GenlsError
from genls_cli.formats import ply as ply_module
from genls_cli.formats.ply import GaussianCloud, read_ply, read_query_arrays, write_ply
from genls_cli.formats.sidecar import load_sidecar


def random_cloud(n=60, degree=3, levels=("s", "m", "l"), k=16, seed=0) -> GaussianCloud:
    rng = np.random.default_rng(seed)
    f = lambda *s: rng.standard_normal(s).astype(np.float32)  # noqa: E731
    return GaussianCloud(
        means=f(n, 3),
        sh=f(n, (degree + 1) ** 2, 3),
        opacity_logits=f(n),
        log_scales=f(n, 3),
        quats=f(n, 4),
        lang={lv: f(n, k) for lv in levels},
        meta={"ae_sha256": "ab" * 32, "query": "théière rouge"} if levels else {},
    )


def threedgs_names(degree: int) -> list[str]:
    """The property order of 3DGS's GaussianModel.construct_list_of_attributes, written out by hand."""
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(3 * ((degree + 1) ** 2 - 1))]
    return names + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]


def plyfile_write(
    path: Path,
    columns: dict[str, np.ndarray],
    text: bool = False,
    byte_order: str = "<",
    comments: tuple[str, ...] = (),
) -> Path:
    """A vertex element of these columns (their dtypes kept), written by plyfile."""
    data = np.empty(len(next(iter(columns.values()))), [(name, c.dtype) for name, c in columns.items()])
    for name, c in columns.items():
        data[name] = c
    PlyData([PlyElement.describe(data, "vertex")], text=text, byte_order=byte_order, comments=list(comments)).write(
        str(path)
    )
    return path


def gaussian_columns(n: int, degree: int, seed: int, dtype="f4") -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    cols = {name: rng.standard_normal(n).astype(dtype) for name in threedgs_names(degree)}
    cols["nx"][:] = cols["ny"][:] = cols["nz"][:] = 0
    return cols


def assert_same(path: Path) -> None:
    """read_query_arrays(path) is read_ply(path)'s means, latents and metadata, bit for bit."""
    ref = read_ply(path)
    got = read_query_arrays(path)
    assert got.num == ref.num
    assert got.means.dtype == np.float32 and got.means.tobytes() == ref.means.tobytes()
    assert list(got.lang) == list(ref.lang)
    for lv, v in ref.lang.items():
        assert got.lang[lv].dtype == np.float32 and got.lang[lv].shape == v.shape
        assert got.lang[lv].tobytes() == v.tobytes()
    assert got.meta == ref.meta


@pytest.fixture
def no_fallback(monkeypatch):
    """read_query_arrays must read the file itself (the fast path), not through read_ply."""
    reference = read_ply

    def refuse(*a, **k):
        raise AssertionError("read_query_arrays fell back to read_ply")

    monkeypatch.setattr(ply_module, "read_ply", refuse)
    return reference


def assert_same_fast(path: Path, reference) -> None:
    ref = reference(path)
    got = read_query_arrays(path)
    assert got.num == ref.num and got.means.tobytes() == ref.means.tobytes() and got.meta == ref.meta
    assert list(got.lang) == list(ref.lang)
    assert all(got.lang[lv].tobytes() == v.tobytes() for lv, v in ref.lang.items())


# ---------------------------------------------------------------------------- same arrays


@pytest.mark.parametrize("degree,levels,k", [(3, ("s", "m", "l"), 16), (0, ("m",), 3), (1, ("s", "l"), 1)])
def test_genls_written_ply(tmp_path, no_fallback, degree, levels, k):
    path = tmp_path / "g.ply"
    write_ply(path, random_cloud(degree=degree, levels=levels, k=k))
    assert_same_fast(path, no_fallback)
    assert read_query_arrays(path).meta["query"] == "théière rouge"  # decoded as read_ply decodes it


def test_3dgs_written_ply(tmp_path, no_fallback):
    path = plyfile_write(tmp_path / "3dgs.ply", gaussian_columns(40, 3, 1))
    assert_same_fast(path, no_fallback)
    got = read_query_arrays(path)
    assert got.lang == {} and got.meta == {}


def test_3dgs_written_ply_has_no_latents_either_way(tmp_path):
    from genls_cli.query.field import open_language_field

    path = plyfile_write(tmp_path / "3dgs.ply", gaussian_columns(40, 3, 1))
    with pytest.raises(GenlsError) as plain:
        open_language_field(path)
    with pytest.raises(GenlsError) as fast:
        open_language_field(path, sidecar=tmp_path / "cache")
    assert str(fast.value) == str(plain.value) and "no language latents" in str(plain.value)


def test_doubles_and_unrelated_properties(tmp_path, no_fallback):
    """Doubles (cast to float32 as read_ply casts them, unaligned in the row), extra properties
    between and inside the runs, latents out of order in the file, comments after the element."""
    n, rng = 30, np.random.default_rng(2)
    cols = gaussian_columns(n, 1, 3)
    cols["x"] = rng.standard_normal(n) * 1e3  # float64, not representable in float32
    cols["density"] = rng.standard_normal(n).astype("f4")
    for i in (2, 0, 1):
        cols[f"lang_s_{i}"] = rng.standard_normal(n).astype("f4")
    cols["lang_m_0"] = rng.standard_normal(n)  # float64
    cols["confidence"] = rng.standard_normal(n)
    cols["lang_m_1"] = rng.standard_normal(n).astype("f4")
    cols["lang_m_2"] = rng.standard_normal(n).astype("f4")
    path = plyfile_write(tmp_path / "d.ply", cols, comments=("genls lang_dim=3", "made by hand", "genls a = b "))
    raw = path.read_bytes().replace(b"property float y\n", b"comment genls on_the_element=1\nproperty float y\n", 1)
    path.write_bytes(raw)
    assert_same_fast(path, no_fallback)
    got = read_query_arrays(path)
    assert got.meta == {"lang_dim": "3", "a": "b"}
    np.testing.assert_array_equal(got.means[:, 0], cols["x"].astype(np.float32))
    np.testing.assert_array_equal(got.lang["s"], np.stack([cols[f"lang_s_{i}"] for i in range(3)], 1))
    np.testing.assert_array_equal(got.lang["m"][:, 0], cols["lang_m_0"].astype(np.float32))


@pytest.mark.parametrize("how", ["ascii", "big-endian", "int-property", "second-element"])
def test_other_plys_go_through_read_ply(tmp_path, monkeypatch, how):
    cols = gaussian_columns(12, 0, 4)
    cols["lang_l_0"] = np.linspace(-1, 1, 12).astype("f4")
    path = tmp_path / "o.ply"
    if how == "ascii":
        plyfile_write(path, cols, text=True, comments=("genls lang_dim=1",))
    elif how == "big-endian":
        plyfile_write(path, cols, byte_order=">", comments=("genls lang_dim=1",))
    elif how == "int-property":
        cols["label"] = np.arange(12, dtype="i4")
        plyfile_write(path, cols)
    else:
        data = np.empty(12, [(name, c.dtype) for name, c in cols.items()])
        for name, c in cols.items():
            data[name] = c
        faces = np.array([([0, 1, 2],)], [("vertex_indices", "i4", (3,))])
        PlyData([PlyElement.describe(data, "vertex"), PlyElement.describe(faces, "face")]).write(str(path))
    calls = []
    real = ply_module.read_ply
    monkeypatch.setattr(ply_module, "read_ply", lambda *a, **k: calls.append(a) or real(*a, **k))
    if how == "int-property":
        with pytest.raises(GenlsError) as plain:
            real(path)
        with pytest.raises(GenlsError) as fast:
            read_query_arrays(path)
        assert str(fast.value) == str(plain.value) and "expected float" in str(plain.value)
    else:
        assert_same(path)
    assert calls, "fell back to read_ply"


# ---------------------------------------------------------------------------- same errors


def _genls_file(tmp_path: Path) -> tuple[Path, bytes, int]:
    path = tmp_path / "good.ply"
    write_ply(path, random_cloud(n=25, degree=1, levels=("s", "m"), k=4, seed=5))
    raw = path.read_bytes()
    return path, raw, raw.index(b"end_header\n") + len(b"end_header\n")


def _edit_value(raw: bytes, body: int, names: list[str], row: int, prop: str, value: float) -> bytes:
    rows = np.frombuffer(raw[body:], "<f4").reshape(-1, len(names)).copy()
    rows[row, names.index(prop)] = value
    return raw[:body] + rows.tobytes()


HOSTILE = {
    "truncated body": (lambda raw, body, names: raw[:-37], "the header declares"),
    "forged vertex count": (
        lambda raw, body, names: raw.replace(b"element vertex 25\n", b"element vertex 2500000\n"),
        "2500000 vertex elements",
    ),
    "NaN in a latent": (
        lambda raw, body, names: _edit_value(raw, body, names, 11, "lang_m_3", np.nan),
        "vertex 11: lang_m_3 = nan is not finite",
    ),
    "inf in a mean": (lambda raw, body, names: _edit_value(raw, body, names, 4, "y", -np.inf), "vertex 4: y = -inf"),
    "NaN before another NaN": (
        lambda raw, body, names: _edit_value(
            _edit_value(raw, body, names, 9, "lang_s_0", np.nan), body, names, 3, "z", np.nan
        ),
        "vertex 3: z = nan",
    ),
    "missing lang index": (
        lambda raw, body, names: raw.replace(b"property float lang_s_1\n", b"property float lang_s_9\n"),
        "lang_s_* properties are not numbered 0..3",
    ),
    "unknown level": (
        lambda raw, body, names: raw.replace(b"property float lang_m_0\n", b"property float lang_q_0\n"),
        "unknown level 'q'",
    ),
    "latent sizes differ": (
        lambda raw, body, names: raw.replace(b"property float lang_m_3\n", b"property float nz2\n"),
        "different latent sizes [3, 4]",
    ),
    "header lang_dim": (
        lambda raw, body, names: raw.replace(b"genls lang_dim=4", b"genls lang_dim=8"),
        "header says lang_dim=8",
    ),
    "missing required": (
        lambda raw, body, names: raw.replace(b"property float opacity\n", b"property float opacityx\n"),
        "missing properties opacity",
    ),
    "f_rest count": (
        lambda raw, body, names: raw.replace(b"property float f_rest_8\n", b"property float g_rest_8\n"),
        "8 f_rest properties",
    ),
    "f_rest numbering": (
        lambda raw, body, names: raw.replace(b"property float f_rest_0\n", b"property float f_rest_9\n"),
        "f_rest properties are not numbered 0..8",
    ),
    "no vertices": (
        lambda raw, body, names: raw[:body].replace(b"element vertex 25\n", b"element vertex 0\n"),
        "no Gaussians",
    ),
    "not a PLY": (lambda raw, body, names: b"plx\n" + raw[4:], "not a valid PLY file"),
    "bad format": (
        lambda raw, body, names: raw.replace(b"binary_little_endian 1.0", b"binary_little_endian 2.0"),
        "not a valid PLY file",
    ),
}


@pytest.mark.parametrize("case", list(HOSTILE))
def test_bad_files_give_read_plys_one_line_error(tmp_path, case):
    path, raw, body = _genls_file(tmp_path)
    names = [ln.split()[-1] for ln in raw[:body].decode().splitlines() if ln.startswith("property ")]
    edit, needle = HOSTILE[case]
    bad = tmp_path / "bad.ply"
    bad.write_bytes(edit(raw, body, names))
    with pytest.raises(GenlsError) as plain:
        read_ply(bad)
    with pytest.raises(GenlsError) as fast:
        read_query_arrays(bad)
    msg = str(fast.value)
    assert msg == str(plain.value), (msg, str(plain.value))
    assert needle in msg and str(bad) in msg and "\n" not in msg


def test_double_overflowing_float32_is_refused_as_read_ply_refuses_it(tmp_path):
    cols = gaussian_columns(8, 0, 6)
    cols["lang_s_0"] = np.zeros(8)
    cols["lang_s_0"][5] = 1e300  # finite as a double, inf as the float32 the pipeline uses
    path = plyfile_write(tmp_path / "big.ply", cols)
    with pytest.raises(GenlsError) as plain:
        read_ply(path)
    with pytest.raises(GenlsError) as fast:
        read_query_arrays(path)
    assert str(fast.value) == str(plain.value) and "vertex 5: lang_s_0 = inf" in str(plain.value)


def test_columns_a_3d_query_does_not_read_are_left_to_read_ply(tmp_path):
    """A NaN colour or a zero quaternion does not stop a 3D query (it reads means and latents
    only); read_ply, which the full cloud comes from (`genls query -o`), refuses them."""
    path, raw, body = _genls_file(tmp_path)
    names = [ln.split()[-1] for ln in raw[:body].decode().splitlines() if ln.startswith("property ")]
    edited = _edit_value(raw, body, names, 6, "f_dc_1", np.nan)
    for i in range(4):
        edited = _edit_value(edited, body, names, 2, f"rot_{i}", 0.0)
    path.write_bytes(edited)
    got = read_query_arrays(path)
    assert got.num == 25 and np.isfinite(got.lang["s"]).all()
    with pytest.raises(GenlsError, match="vertex 6: f_dc_1"):
        read_ply(path)


# ---------------------------------------------------------------------------- the sidecar


def test_sidecar_and_query_field_serve_read_plys_arrays(tmp_path):
    from plyfile import PlyData

    from genls_cli.query.field import open_language_field

    path = tmp_path / "g.ply"
    cloud = random_cloud(n=300, degree=2, levels=("s", "m", "l"), k=8, seed=7)
    write_ply(path, cloud)
    ref = read_ply(path)
    ascii_ply = PlyData.read(str(path))  # read through read_ply, not into the sidecar's files in place
    ascii_ply.text = True
    ascii_ply.write(str(tmp_path / "ascii.ply"))
    for ply in (path, tmp_path / "ascii.ply"):
        for expect_cached in (False, True):
            car = load_sidecar(ply, tmp_path / "cache")
            assert car.cached is expect_cached and car.num == 300 and car.meta == ref.meta
            assert car.means.tobytes() == ref.means.tobytes()
            assert car.levels == ref.levels
            assert all(car.lang[lv].tobytes() == ref.lang[lv].tobytes() for lv in ref.levels)
            assert not car.means.flags.writeable and not car.lang["s"].flags.writeable
    field = open_language_field(path, sidecar=tmp_path / "other")
    plain = open_language_field(path)
    assert field.levels == plain.levels == ref.levels and field.num == plain.num == 300
    np.testing.assert_array_equal(field.means, plain.cloud.means)
    for lv in plain.levels:
        assert np.array_equal(field.latents(lv), ref.lang[lv])
        assert np.array_equal(field.latents(lv), plain.latents(lv))


def test_sidecar_build_refuses_a_bad_file_and_stores_nothing(tmp_path):
    path, raw, body = _genls_file(tmp_path)
    names = [ln.split()[-1] for ln in raw[:body].decode().splitlines() if ln.startswith("property ")]
    path.write_bytes(_edit_value(raw, body, names, 7, "lang_s_2", np.inf))
    with pytest.raises(GenlsError) as plain:
        read_ply(path)
    with pytest.raises(GenlsError) as fast:
        load_sidecar(path, tmp_path / "cache")
    assert str(fast.value) == str(plain.value)
    assert not (tmp_path / "cache").exists() or not any((tmp_path / "cache").iterdir())
