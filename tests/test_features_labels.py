"""Feature NPZ, LangSplat conversion, LERF-OVS and 3D-OVS labels."""

from __future__ import annotations

import json

import numpy as np
import pytest

from genls_cli.errors import GenlsError
from genls_cli.formats.features import (
    FEATURE_LEVELS,
    export_langsplat,
    import_langsplat,
    langsplat_stems,
    make_features,
    read_features,
    write_features,
)
from genls_cli.formats.labels import (
    LabelFrame,
    OvsLabels,
    mask_to_objects,
    read_3dovs,
    read_lerf_labels,
    write_3dovs,
    write_lerf_frame,
)


def sample_features(m=7, h=9, w=11, seed=0):
    rng = np.random.default_rng(seed)
    feats = rng.standard_normal((m, 512))
    seg = rng.integers(-1, m, size=(4, h, w))
    return make_features(feats, seg)


def test_feature_npz_round_trip(tmp_path):
    f = sample_features()
    assert f.features.dtype == np.float16 and f.seg_maps.dtype == np.int32
    np.testing.assert_allclose(np.linalg.norm(f.features.astype(np.float32), axis=1), 1.0, atol=1e-3)
    write_features(tmp_path / "a.npz", f)
    g = read_features(tmp_path / "a.npz")
    np.testing.assert_array_equal(g.features, f.features)
    np.testing.assert_array_equal(g.seg_maps, f.seg_maps)
    assert g.size == (9, 11)
    assert list(FEATURE_LEVELS) == ["default", "s", "m", "l"]
    np.testing.assert_array_equal(g.level_map("m"), f.seg_maps[2])


def test_zero_masks_is_valid(tmp_path):
    f = make_features(np.zeros((0, 512)), -np.ones((4, 5, 6)))
    write_features(tmp_path / "z.npz", f)
    assert read_features(tmp_path / "z.npz").num_masks == 0


@pytest.mark.parametrize("bad", ["range", "shape", "keys", "garbage"])
def test_bad_feature_files(tmp_path, bad):
    p = tmp_path / "b.npz"
    if bad == "range":
        np.savez(p, features=np.ones((2, 512), np.float16), seg_maps=np.full((4, 3, 3), 2, np.int32))
    elif bad == "shape":
        np.savez(p, features=np.ones((2, 512), np.float16), seg_maps=np.zeros((3, 3, 3), np.int32))
    elif bad == "keys":
        np.savez(p, x=np.ones(3))
    else:
        p.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(GenlsError, match="b.npz"):
        read_features(p)


def test_langsplat_round_trip(tmp_path):
    f = sample_features()
    f_path, s_path = export_langsplat(f, tmp_path, "frame_00001")
    assert np.load(f_path).dtype == np.float32 and np.load(s_path).dtype == np.float32
    assert np.load(s_path).shape == (4, 9, 11)
    assert langsplat_stems(tmp_path) == ["frame_00001"]
    g = import_langsplat(f_path, s_path)
    np.testing.assert_array_equal(g.seg_maps, f.seg_maps)
    np.testing.assert_array_equal(g.features, f.features)


def test_langsplat_non_integer_map(tmp_path):
    np.save(tmp_path / "x_f.npy", np.ones((2, 512), np.float32))
    np.save(tmp_path / "x_s.npy", np.full((4, 2, 2), 0.5, np.float32))
    with pytest.raises(GenlsError, match="non-integer"):
        import_langsplat(tmp_path / "x_f.npy", tmp_path / "x_s.npy")


def test_lerf_labels_round_trip_and_mask(tmp_path):
    mask = np.zeros((40, 50), bool)
    mask[5:15, 10:30] = True  # rectangle 20 wide, 10 tall
    mask[25:35, 35:45] = True  # a second blob: two polygons for one category
    objs = mask_to_objects("red mug", mask)
    assert len(objs) == 2
    frame = LabelFrame("frame_00003.jpg", 50, 40, objs)
    write_lerf_frame(tmp_path / "frame_00003.json", frame)
    doc = json.loads((tmp_path / "frame_00003.json").read_text())
    assert set(doc) == {"info", "objects"} and doc["info"]["name"] == "frame_00003.jpg"
    assert len(doc["objects"][0]["bbox"]) == 4
    (back,) = read_lerf_labels(tmp_path)
    assert back.categories() == ["red mug"] and back.stem == "frame_00003"
    assert sorted(back.boxes("red mug")) == sorted([(10.0, 5.0, 29.0, 14.0), (35.0, 25.0, 44.0, 34.0)])
    # fillPoly of the contour polygon covers the blob (the contour runs through boundary pixel centres)
    m = back.mask("red mug")
    assert m[5:15, 10:30].all() and m[25:35, 35:45].all() and m.sum() == mask.sum()


def test_lerf_bad_files(tmp_path):
    with pytest.raises(GenlsError, match="no LERF-OVS label files"):
        read_lerf_labels(tmp_path)
    (tmp_path / "f.json").write_text('{"info": {"name": "a"}}')
    with pytest.raises(GenlsError, match="f.json"):
        read_lerf_labels(tmp_path)


def test_3dovs_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    views = {
        "00": {"bed": rng.random((8, 9)) > 0.5, "lamp": rng.random((8, 9)) > 0.5},
        "05": {"bed": rng.random((8, 9)) > 0.5},
    }
    write_3dovs(tmp_path / "segmentations", OvsLabels(["bed", "lamp"], views))
    back = read_3dovs(tmp_path)  # the scene folder that contains segmentations/
    assert back.classes == ["bed", "lamp"]
    assert set(back.views) == {"00", "05"} and set(back.views["05"]) == {"bed"}
    np.testing.assert_array_equal(back.views["00"]["lamp"], views["00"]["lamp"])
    with pytest.raises(GenlsError, match="classes.txt"):
        read_3dovs(tmp_path / "segmentations" / "00")
