"""Gaussian PLY: exact round trips, 3DGS compatibility both ways, and corrupt files."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from plyfile import PlyData, PlyElement

from genls_cli.errors import GenlsError
from genls_cli.formats.ply import GaussianCloud, property_names, read_ply, write_ply


def random_cloud(n=50, degree=3, levels=(), k=0, seed=0) -> GaussianCloud:
    rng = np.random.default_rng(seed)
    f = lambda *s: rng.standard_normal(s).astype(np.float32)  # noqa: E731
    return GaussianCloud(
        means=f(n, 3),
        sh=f(n, (degree + 1) ** 2, 3),
        opacity_logits=f(n),
        log_scales=f(n, 3),
        quats=f(n, 4),
        lang={lv: f(n, k) for lv in levels},
        meta={"ae_sha256": "ab" * 32} if levels else {},
    )


def threedgs_names(degree: int) -> list[str]:
    """The property order of 3DGS's GaussianModel.construct_list_of_attributes, written out by hand."""
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(3 * ((degree + 1) ** 2 - 1))]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    return names


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
@pytest.mark.parametrize("levels,k", [((), 0), (("s", "m", "l"), 16), (("m",), 3)])
def test_round_trip_is_exact(tmp_path, degree, levels, k):
    cloud = random_cloud(degree=degree, levels=levels, k=k)
    path = tmp_path / "scene.ply"
    write_ply(path, cloud)
    back = read_ply(path)
    for name in ("means", "sh", "opacity_logits", "log_scales", "quats"):
        np.testing.assert_array_equal(getattr(back, name), getattr(cloud, name))
    assert back.levels == levels
    for lv in levels:
        np.testing.assert_array_equal(back.lang[lv], cloud.lang[lv])
    if levels:
        assert back.meta["ae_sha256"] == "ab" * 32
        assert back.meta["lang_dim"] == str(k)


def test_plyfile_sees_3dgs_order_and_channel_major_rest(tmp_path):
    cloud = random_cloud(degree=3, levels=("s", "m", "l"), k=4)
    path = tmp_path / "scene.ply"
    write_ply(path, cloud)
    ply = PlyData.read(str(path))
    names = [p.name for p in ply["vertex"].properties]
    assert names[: len(threedgs_names(3))] == threedgs_names(3)
    assert names[len(threedgs_names(3)) :] == [f"lang_{lv}_{i}" for lv in "sml" for i in range(4)]
    assert all(p.val_dtype in ("f4", "float32", "float") for p in ply["vertex"].properties)
    v = ply["vertex"].data
    # f_rest is channel-major: f_rest_0..14 are the red coefficients 1..15.
    np.testing.assert_array_equal(v["f_rest_0"], cloud.sh[:, 1, 0])
    np.testing.assert_array_equal(v["f_rest_14"], cloud.sh[:, 15, 0])
    np.testing.assert_array_equal(v["f_rest_15"], cloud.sh[:, 1, 1])
    np.testing.assert_array_equal(v["f_rest_44"], cloud.sh[:, 15, 2])
    with open(path, "rb") as fh:
        head = fh.read(10_000)
    assert b"end_header" in head  # viewers that read only the first 10 KB still see the header


def test_file_without_latents_has_no_comments(tmp_path):
    path = tmp_path / "plain.ply"
    write_ply(path, random_cloud(degree=0))
    header = path.read_bytes().split(b"end_header")[0]
    assert b"comment" not in header  # SIBR rejects header comments
    assert PlyData.read(str(path)).comments == []


def test_reads_a_3dgs_written_file(tmp_path):
    """Build a file the way 3DGS's save_ply does (plyfile, f4 attributes, zero normals)."""
    rng = np.random.default_rng(1)
    n, degree = 30, 3
    names = threedgs_names(degree)
    attrs = rng.standard_normal((n, len(names))).astype(np.float32)
    attrs[:, 3:6] = 0
    elements = np.empty(n, dtype=[(name, "f4") for name in names])
    elements[:] = list(map(tuple, attrs))
    path = tmp_path / "point_cloud.ply"
    PlyData([PlyElement.describe(elements, "vertex")]).write(str(path))

    cloud = read_ply(path)
    col = {name: attrs[:, i] for i, name in enumerate(names)}
    np.testing.assert_array_equal(cloud.means[:, 1], col["y"])
    np.testing.assert_array_equal(cloud.sh[:, 0, 2], col["f_dc_2"])
    # coefficient j of channel c is f_rest_{c*15 + j-1}
    np.testing.assert_array_equal(cloud.sh[:, 7, 1], col[f"f_rest_{15 + 6}"])
    np.testing.assert_array_equal(cloud.opacity_logits, col["opacity"])
    np.testing.assert_array_equal(cloud.quats[:, 0], col["rot_0"])
    assert cloud.sh_degree == 3 and cloud.lang == {}


def test_reads_ascii_ply(tmp_path):
    names = threedgs_names(0)
    elements = np.zeros(3, dtype=[(name, "f4") for name in names])
    elements["x"] = [1, 2, 3]
    elements["rot_0"] = 1  # a valid rotation: the reader refuses zero quaternions
    path = tmp_path / "ascii.ply"
    PlyData([PlyElement.describe(elements, "vertex")], text=True).write(str(path))
    np.testing.assert_array_equal(read_ply(path).means[:, 0], [1, 2, 3])


def _write_with(tmp_path, names, dtype="f4", n=4):
    elements = np.zeros(n, dtype=[(name, dtype) for name in names])
    path = tmp_path / "bad.ply"
    PlyData([PlyElement.describe(elements, "vertex")]).write(str(path))
    return path


@pytest.mark.parametrize(
    "case,needle",
    [
        ("missing", "missing properties"),
        ("rest", "f_rest"),
        ("type", "expected float"),
        ("level", "unknown level"),
        ("gap", "not numbered"),
    ],
)
def test_bad_properties_are_named(tmp_path, case, needle):
    names = threedgs_names(0)
    dtype = "f4"
    if case == "missing":
        names = [n for n in names if n != "opacity"]
    elif case == "rest":
        names = names + [f"f_rest_{i}" for i in range(12)]
    elif case == "type":
        dtype = "u1"
    elif case == "level":
        names = names + ["lang_x_0"]
    elif case == "gap":
        names = names + ["lang_s_0", "lang_s_2"]
    path = _write_with(tmp_path, names, dtype)
    with pytest.raises(GenlsError, match=needle):
        read_ply(path)


def test_truncated_and_empty_and_missing(tmp_path):
    path = tmp_path / "s.ply"
    write_ply(path, random_cloud(n=20))
    data = path.read_bytes()
    (tmp_path / "t.ply").write_bytes(data[:-37])
    with pytest.raises(GenlsError, match="t.ply"):
        read_ply(tmp_path / "t.ply")
    (tmp_path / "e.ply").write_bytes(b"")
    with pytest.raises(GenlsError, match="e.ply"):
        read_ply(tmp_path / "e.ply")
    with pytest.raises(GenlsError, match="not found"):
        read_ply(tmp_path / "nope.ply")
    with pytest.raises(GenlsError, match="directory"):
        read_ply(tmp_path)
    write_ply(tmp_path / "zero.ply", random_cloud(n=0))
    with pytest.raises(GenlsError, match="no Gaussians"):
        read_ply(tmp_path / "zero.ply")
    assert read_ply(tmp_path / "zero.ply", allow_empty=True).num == 0


def test_nan_values_are_rejected(tmp_path):
    cloud = random_cloud(n=5)
    cloud.means[2, 1] = np.nan
    write_ply(tmp_path / "nan.ply", cloud)
    with pytest.raises(GenlsError, match="NaN"):
        read_ply(tmp_path / "nan.ply")


def test_failed_write_leaves_old_file(tmp_path):
    path = tmp_path / "s.ply"
    write_ply(path, random_cloud(n=5))
    before = path.read_bytes()
    bad = random_cloud(n=5, levels=("s",), k=2)
    bad.meta["bad key"] = "x"
    with pytest.raises(ValueError):
        write_ply(path, bad)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.ply"]


_GOOD: dict[str, bytes] = {}


def _good_bytes(tmp_path_factory) -> bytes:
    if "b" not in _GOOD:
        path = tmp_path_factory.mktemp("ply") / "g.ply"
        write_ply(path, random_cloud(n=8, degree=1, levels=("s", "m"), k=2))
        _GOOD["b"] = path.read_bytes()
    return _GOOD["b"]


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_corrupted_files_load_or_fail_cleanly(tmp_path_factory, data):
    """Any corruption either loads a consistent cloud or raises GenlsError, never another error."""
    good = bytearray(_good_bytes(tmp_path_factory))
    header_end = good.index(b"end_header") + len("end_header\n")
    op = data.draw(st.sampled_from(["truncate", "flip_header", "flip_body", "insert"]))
    if op == "truncate":
        good = good[: data.draw(st.integers(0, len(good) - 1))]
    elif op == "flip_header":
        i = data.draw(st.integers(0, header_end - 1))
        good[i] = data.draw(st.integers(0, 255))
    elif op == "flip_body":
        for _ in range(data.draw(st.integers(1, 8))):
            good[data.draw(st.integers(header_end, len(good) - 1))] = data.draw(st.integers(0, 255))
    else:
        i = data.draw(st.integers(0, len(good)))
        good[i:i] = data.draw(st.binary(min_size=1, max_size=20))
    path = tmp_path_factory.mktemp("bad") / "c.ply"
    path.write_bytes(bytes(good))
    try:
        cloud = read_ply(path)
    except GenlsError as e:
        assert str(path) in str(e)
        return
    assert cloud.means.shape == (cloud.num, 3) and np.isfinite(cloud.means).all()
    assert set(property_names(cloud.sh_degree)) <= set(property_names(3))
