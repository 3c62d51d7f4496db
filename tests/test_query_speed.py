"""Fast 3D queries: the numpy decoder against the torch module, the grouped evaluation's bound
and selections against exact decoding, the careless shortcut it avoids, and the PLY sidecar's
invalidation and repair."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from genls_cli.formats.ply import GaussianCloud, write_ply
from genls_cli.formats.sidecar import load_sidecar
from genls_cli.models.autoencoder import LanguageAutoencoder
from genls_cli.models.numpy_decoder import NumpyDecoder, load_numpy_decoder
from genls_cli.query.groups import TOLERANCE, group_latents, grouped_scores, linearise
from genls_cli.query.maps import decode_map
from genls_cli.query.relevancy import queries_from_embeddings


def tiny_decoder(seed: int = 0) -> NumpyDecoder:
    torch.manual_seed(seed)
    ae = LanguageAutoencoder(in_dim=64, latent_dim=8, encoder_dims=[32, 16], decoder_dims=[16, 32, 64])
    return NumpyDecoder.from_module(ae.eval())


def unit_rows(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def clustered_latents(n_centres: int, per: int, spread: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    c = unit_rows(rng.standard_normal((n_centres, 8)))
    return unit_rows(np.repeat(c, per, 0) + spread * rng.standard_normal((n_centres * per, 8)))


def exact_margins(dec, z, q):
    f = dec(z)
    return q.margins_from_dots(f @ q.positives.T, f @ q.negatives.T)


def exact_relevancy(dec, z, q, threshold):
    """What --exact reports: every latent decoded, every decision and maximum settled."""
    from genls_cli.query.exactness import finish

    n, Q = len(z), q.num
    inf = np.full((n, Q), np.inf)
    rel, _, span = finish(dec, z, q, -inf, inf, np.zeros((n, Q), np.float32), np.zeros(n, bool), threshold, True)
    return rel


def real_margins(dec, z, q, qi):
    """Each latent's margin for query qi in 60-digit decimal arithmetic from the decoder's exact
    integers (an independent evaluation of the real-arithmetic decoder)."""
    from decimal import Decimal, localcontext

    mask = q.negative_mask()[qi]
    out = []
    with localcontext() as ctx:
        ctx.prec = 60
        for row in z:
            N, S, e = dec.exact_ints(row, q.texts_matrix())
            s = [Decimal(v) / (Decimal(2) ** e) / Decimal(S).sqrt() for v in N]
            out.append(s[qi] - max(x for x, on in zip(s, mask) if on))
    return out


def queries(seed: int, compete: bool = False):
    rng = np.random.default_rng(seed)
    return queries_from_embeddings(
        ["a", "b", "c"], rng.standard_normal((3, 64)), rng.standard_normal((4, 64)), compete=compete
    )


def test_numpy_decoder_gives_the_torch_modules_features(tmp_path):
    """The 3D engine's decoder (numpy, loaded without torch) against the torch module through
    decode_map, on a checkpoint file; and the same one-line refusal of a modified file."""
    from genls_cli.errors import GenlsError
    from genls_cli.models.autoencoder import load_autoencoder, save_autoencoder

    torch.manual_seed(0)
    path = tmp_path / "ae.safetensors"
    sha = save_autoencoder(path, LanguageAutoencoder(in_dim=64, latent_dim=8, encoder_dims=[32], decoder_dims=[16, 32]))
    dec, meta = load_numpy_decoder(path)
    ae, _ = load_autoencoder(path)
    z = np.random.default_rng(1).standard_normal((5000, 8)).astype(np.float32)
    z[:3] = 0.0  # zero latents stay zero before decoding, as in decode(normalize=True)
    ref = decode_map(ae, torch.from_numpy(z)).numpy()
    got = dec(z)
    assert meta["weights_sha256"] == sha and got.dtype == np.float32 and got.shape == (5000, 64)
    assert float(np.abs(got - ref).max()) < 1e-6
    raw = bytearray(path.read_bytes())
    raw[-5] ^= 0xFF  # one weight byte: the digest no longer matches
    path.write_bytes(bytes(raw))
    for load in (load_numpy_decoder, load_autoencoder):
        with pytest.raises(GenlsError, match="does not match the recorded"):
            load(path)


@pytest.mark.parametrize("widths", [[16, 32, 64], [16, 128], [16]], ids=["span-smaller", "span-whole", "one-layer"])
def test_decoding_in_the_output_span_equals_the_features(widths):
    """Features and dot products through the last layer's output span (k = min(D, H + 1)
    coordinates) against the full decode, for a decoder whose last layer's span is smaller than
    its output (64 of 512-like), one where it is not, and a one-layer decoder."""
    torch.manual_seed(3)
    dec = NumpyDecoder.from_module(
        LanguageAutoencoder(
            in_dim=64, latent_dim=8, encoder_dims=[32], decoder_dims=widths[:-1] if len(widths) > 1 else []
        ).eval()
    )
    z = np.random.default_rng(2).standard_normal((3000, 8)).astype(np.float32)
    z[:2] = 0.0
    U, A = dec.span
    H = dec.layers[-1][0].shape[1]
    assert U.shape == (64, min(64, H + 1)) and A.shape == (H + 1, U.shape[1])
    np.testing.assert_allclose(U.T @ U, np.eye(U.shape[1]), atol=1e-5)
    full = dec(z)
    np.testing.assert_allclose(dec.span_features(z) @ U.T, full, atol=2e-6)
    texts = unit_rows(np.random.default_rng(4).standard_normal((7, 64)))
    np.testing.assert_allclose(dec.dots(z, texts), full @ texts.T, atol=2e-6)


def test_remainder_bound_holds_against_the_decoder():
    """|t·f(u) − (t·f(v) + y_0·δ)| ≤ E_t and |f(u)| within E_f of the linear norm, for members
    anywhere in the ball, including its rim, where neurons switch."""
    dec = tiny_decoder()
    rng = np.random.default_rng(3)
    centres = unit_rows(rng.standard_normal((40, 8)))
    T = unit_rows(rng.standard_normal((5, 64)))
    for rho in (1e-3, 1e-2, 5e-2):
        radii = np.full(40, rho, np.float32)
        lin = linearise(dec.layers, centres, radii, T)
        for _ in range(5):
            d = rng.standard_normal((40, 8))
            d = (d / np.linalg.norm(d, axis=1, keepdims=True) * rho * np.sqrt(rng.random((40, 1)))).astype(np.float32)
            f = dec.raw(centres + d).astype(np.float64)
            pred = lin["base"] + np.einsum("ck,ckt->ct", d, lin["grad"])
            err = np.abs(f @ T.T.astype(np.float64) - pred)
            assert (err <= lin["err"] + 1e-5).all(), float((err - lin["err"]).max())
            sq = lin["sq"] + 2 * (lin["lin"] * d).sum(1).astype(np.float64)
            sq_hi = sq + lin["quad"] * (d * d).sum(1)
            fn = np.linalg.norm(f, axis=1)
            assert (fn >= np.sqrt(np.maximum(sq, 0)) - lin["norm_err"] - 1e-5).all()
            assert (fn <= np.sqrt(sq_hi) + lin["norm_err"] + 1e-5).all()


@pytest.mark.numeric
@pytest.mark.parametrize("compete", [False, True])
def test_grouped_selection_equals_exact_and_scores_within_tolerance(compete):
    """Selections equal --exact's for thresholds far from, between, and equal to (a reported
    score) the scores; maxima are the same float32 numbers; other scores within the tolerance."""
    dec = tiny_decoder(1)
    z = np.concatenate([clustered_latents(30, 40, 3e-5, 1), clustered_latents(200, 1, 0.0, 2)])  # grouped + alone
    q = queries(4, compete)
    base = exact_relevancy(dec, z, q, None)
    srt = np.sort(base.ravel())
    mid = len(srt) // 2
    for t in (0.5, 0.3, 0.7, float(srt[mid] + srt[mid + 1]) / 2, float(srt[mid]), float(base[5, 0])):
        exact = exact_relevancy(dec, z, q, t)
        rel, info, (mlo, mhi) = grouped_scores(dec, z, q, t)
        assert info["grouped"] >= 1000 and 0 < info["decoded_exactly"] < len(z)
        assert np.array_equal(rel > t, exact > t)
        assert float(np.abs(rel - exact).max()) <= TOLERANCE + 1e-6
        mx = exact.max(0)
        assert (mlo <= mx).all() and (mx <= mhi).all()
        rel, info, (mlo, mhi) = grouped_scores(dec, z, q, t, exact_max=True)
        assert np.array_equal(rel.max(0), mx) and np.array_equal(mlo, mx)
        assert np.array_equal(rel > t, exact > t)


@pytest.mark.numeric
def test_decisions_are_the_real_arithmetic_ones_even_on_a_constructed_tie():
    """The float64 decode's bound holds against 60-digit arithmetic; a threshold whose cut lies
    inside a latent's decode interval (a constructed tie) is decided exactly, the same way alone
    and in any batch, and as the 60-digit margin says."""
    from decimal import Decimal

    from genls_cli.query.exactness import cut_of, decode

    dec = tiny_decoder(3)
    z = clustered_latents(40, 1, 0.0, 5)
    q = queries(6)
    m, err = decode(dec, z, q)
    real = real_margins(dec, z, q, 0)
    assert all(abs(Decimal(float(a)) - b) <= Decimal(float(e)) for a, b, e in zip(m[:, 0], real, err[:, 0]))
    i = 7
    t = float(0.5 * np.tanh(0.5 * q.temperature * m[i, 0]) + 0.5)  # the threshold whose cut is row i's margin
    c = cut_of(t, q)
    assert abs(c - m[i, 0]) <= err[i, 0]  # the float64 interval cannot decide: exact arithmetic must
    want = real[i] > Decimal(c)
    for rows in (np.arange(len(z)), np.array([i]), np.array([3, i, 1])):
        rel = exact_relevancy(dec, z[rows], q, t)
        k = int(np.flatnonzero(rows == i)[0])
        assert bool(rel[k, 0] > t) == want
    rel, _, _ = grouped_scores(dec, z, q, t)
    assert bool(rel[i, 0] > t) == want


def test_grouping_measures_its_radii():
    z = clustered_latents(5, 50, 1e-4, 9)
    assign, centres, radii = group_latents(z)
    keep = assign >= 0
    d = np.linalg.norm(z[keep] - centres[assign[keep]], axis=1)
    assert int(keep.sum()) > 100
    assert (d <= radii[assign[keep]] + 1e-7).all()


def test_grouping_gives_up_early_only_where_the_plan_would_not_group():
    """With ``min_coverage``, a level whose grid cells cannot hold that share of the latents
    gets no groups without its radii being measured; one that can gets the same groups."""
    from genls_cli.query.groups import MIN_COVERAGE, plan

    rng = np.random.default_rng(5)
    noisy = unit_rows(rng.standard_normal((4000, 8)))
    clustered = clustered_latents(20, 100, 1e-5, 6)
    for z in (noisy, clustered, np.concatenate([noisy[:1000], clustered])):
        u, *planned = plan(z)
        plain = group_latents(u)
        early = group_latents(u, min_coverage=MIN_COVERAGE)
        covered = int((plain[0] >= 0).sum()) >= MIN_COVERAGE * len(z)
        for a, b in zip(early, planned):
            np.testing.assert_array_equal(a, b)
        if covered:
            for a, b in zip(plain, early):
                np.testing.assert_array_equal(a, b)
        else:
            assert (early[0] == -1).all() and len(early[1]) == 0
    assert (group_latents(noisy, min_coverage=MIN_COVERAGE)[0] == -1).all()
    assert (group_latents(clustered, min_coverage=MIN_COVERAGE)[0] >= 0).mean() > 0.9


# ---------------------------------------------------------------------------- sidecar


def small_cloud(n: int, seed: int) -> GaussianCloud:
    rng = np.random.default_rng(seed)
    lat = rng.standard_normal((n, 4)).astype(np.float32)
    return GaussianCloud(
        means=rng.standard_normal((n, 3)).astype(np.float32),
        sh=np.zeros((n, 1, 3), np.float32),
        opacity_logits=np.zeros(n, np.float32),
        log_scales=np.zeros((n, 3), np.float32),
        quats=np.tile(np.float32([1, 0, 0, 0]), (n, 1)),
        lang={"s": lat, "m": -lat},
        meta={"ae_sha256": "x" * 64},
    )


def tiny_field(tmp_path, n: int, seed: int, latent_dim: int = 4, lang: dict | None = None):
    """A small language field (``small_cloud``, or its latents replaced by ``lang``) with a tiny
    random autoencoder, written as PLY and safetensors and opened as genls query opens one."""
    from genls_cli.models.autoencoder import save_autoencoder
    from genls_cli.query import load_field

    torch.manual_seed(seed)
    ae_path = tmp_path / "ae.safetensors"
    ae = LanguageAutoencoder(in_dim=32, latent_dim=latent_dim, encoder_dims=[8], decoder_dims=[8])
    cloud = small_cloud(n, seed)
    cloud.lang = lang if lang is not None else cloud.lang
    cloud.meta = {"ae_sha256": save_autoencoder(ae_path, ae, {})}
    write_ply(tmp_path / "f.ply", cloud)
    return load_field(tmp_path / "f.ply", ae_path)


def test_sidecar_serves_the_ply_arrays_and_is_rebuilt_when_content_changes(tmp_path):
    ply, folder = tmp_path / "f.ply", tmp_path / "cache"
    a = small_cloud(500, 0)
    write_ply(ply, a)
    first = load_sidecar(ply, folder)
    again = load_sidecar(ply, folder)
    assert not first.cached and again.cached
    np.testing.assert_array_equal(again.means, a.means)
    np.testing.assert_array_equal(again.lang["m"], a.lang["m"])
    assert again.meta["ae_sha256"] == "x" * 64 and again.levels == ("s", "m")
    # same size, one latent changed in place, mtime restored: must not serve the old latents
    st = os.stat(ply)
    b = small_cloud(500, 0)
    b.lang["s"][123, 2] += 1.0
    write_ply(tmp_path / "g.ply", b)
    data = (tmp_path / "g.ply").read_bytes()
    assert len(data) == st.st_size
    with open(ply, "r+b") as f:  # in place: same inode
        f.write(data)
    os.utime(ply, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert os.stat(ply).st_mtime_ns == st.st_mtime_ns and os.stat(ply).st_ino == st.st_ino
    fresh = load_sidecar(ply, folder)
    assert not fresh.cached
    np.testing.assert_array_equal(fresh.lang["s"], b.lang["s"])


@pytest.mark.parametrize("damage", ["manifest", "array", "truncate"])
def test_corrupt_sidecar_is_ignored_and_rebuilt(tmp_path, damage):
    ply, folder = tmp_path / "f.ply", tmp_path / "cache"
    a = small_cloud(300, 1)
    write_ply(ply, a)
    car = load_sidecar(ply, folder)
    if damage == "manifest":
        (car.folder / "manifest.json").write_text("{not json")
    elif damage == "array":
        (car.folder / "lang_s.npy").write_bytes(b"garbage")
    else:
        p = car.folder / "means.npy"
        p.write_bytes(p.read_bytes()[:200])
    again = load_sidecar(ply, folder)
    assert not again.cached
    np.testing.assert_array_equal(again.lang["s"], a.lang["s"])
    assert load_sidecar(ply, folder).cached  # and stored whole again


def test_field_from_sidecar_equals_field_from_ply(tmp_path):
    from genls_cli.models.autoencoder import save_autoencoder
    from genls_cli.query import load_field

    ae = LanguageAutoencoder(in_dim=32, latent_dim=4, encoder_dims=[8], decoder_dims=[8])
    ae_path = tmp_path / "ae.safetensors"
    sha = save_autoencoder(ae_path, ae, {})
    cloud = small_cloud(200, 2)
    cloud.meta = {"ae_sha256": sha}
    write_ply(tmp_path / "f.ply", cloud)
    plain = load_field(tmp_path / "f.ply", ae_path)
    fast = load_field(tmp_path / "f.ply", ae_path, sidecar=tmp_path / "cache")
    assert fast._cloud is None and fast.levels == plain.levels and fast.num == plain.num
    for lv in plain.levels:
        np.testing.assert_array_equal(fast.latents(lv), plain.latents(lv))
        np.testing.assert_array_equal(fast.has_language(lv), plain.has_language(lv))
    np.testing.assert_array_equal(fast.means, plain.cloud.means)
    assert fast.cloud.num == 200  # the full PLY on demand


def test_query_selects_what_exact_decoding_selects_with_tied_levels(tmp_path, monkeypatch):
    """Whole 3D path (gaussian_relevancy + select): levels s and m carry the same latents, so
    their maxima tie and the count decides; l is poorly grouped (the rank-r cache serves it)."""
    from genls_cli.models.autoencoder import save_autoencoder
    from genls_cli.query import load_field
    from genls_cli.query.selection import gaussian_relevancy, select

    monkeypatch.setenv("GENLS_QUERY_CACHE", str(tmp_path / "cache"))
    torch.manual_seed(0)
    ae = LanguageAutoencoder(in_dim=32, latent_dim=8, encoder_dims=[16], decoder_dims=[16, 32])
    ae_path = tmp_path / "ae.safetensors"
    sha = save_autoencoder(ae_path, ae, {})
    n = 3000
    grouped = clustered_latents(60, 50, 1e-5, 11)
    spread = clustered_latents(n, 1, 0.0, 12)
    cloud = small_cloud(n, 3)
    cloud.lang = {"s": grouped, "m": grouped.copy(), "l": spread}
    cloud.lang["m"][:500] = 0.0  # m selects fewer: the tie goes to s
    cloud.meta = {"ae_sha256": sha}
    write_ply(tmp_path / "f.ply", cloud)
    field = load_field(tmp_path / "f.ply", ae_path, sidecar=tmp_path / "cache" / "ply")
    rng = np.random.default_rng(13)
    for compete in (False, True):
        q = queries_from_embeddings(
            ["a", "b", "c"], rng.standard_normal((3, 32)), rng.standard_normal((4, 32)), compete=compete
        )
        exact = gaussian_relevancy(field, q, exact=True)
        for thr in (0.5, 0.35, float(exact["s"][7, 0]), float(exact["l"][11, 1])):  # the last two: a score
            ex = select(gaussian_relevancy(field, q, exact=True, threshold=thr), q.texts, thr)
            info: dict = {}
            fast = select(gaussian_relevancy(field, q, threshold=thr, info=info), q.texts, thr)
            assert info["s"]["method"] == "groups" and info["l"]["method"] == "cache"
            for a, b in zip(ex, fast):
                assert a.level == b.level and np.array_equal(a.index, b.index)
                assert abs(a.max_score - b.max_score) <= TOLERANCE


@pytest.mark.parametrize("damage", ["manifest", "coeffs", "truncate"])
def test_a_damaged_feature_cache_is_rebuilt(tmp_path, monkeypatch, damage):
    """The rank-r feature cache is a folder of memory-mapped arrays: one that does not load whole
    (bad manifest, a garbage or truncated array) is built again, never served."""
    from genls_cli.cache_root import query_cache
    from genls_cli.query.cache import cache_key, get_cache

    monkeypatch.setenv("GENLS_QUERY_CACHE", str(tmp_path / "cache"))
    field = tiny_field(tmp_path, 300, 4)
    first = get_cache(field)
    expected = np.array(first.coeffs)  # a copy: first's arrays map the files damaged in place below
    folder = query_cache() / cache_key(field, field.levels, 128)
    assert not first.stats.get("cached") and get_cache(field).stats.get("cached")
    if damage == "manifest":
        (folder / "manifest.json").write_text("{not json")
    elif damage == "coeffs":
        (folder / "coeffs.npy").write_bytes(b"garbage")
    else:
        p = folder / "resid.npy"
        p.write_bytes(p.read_bytes()[:100])
    again = get_cache(field)
    assert not again.stats.get("cached")
    np.testing.assert_array_equal(np.asarray(again.coeffs), expected)
    assert get_cache(field).stats.get("cached")  # and stored whole again


@pytest.mark.parametrize("damage", ["garbage", "scalar-index", "assign-past-centres", "radii-zeroed"])
def test_a_damaged_stored_grouping_costs_speed_never_correctness(tmp_path, monkeypatch, damage):
    """A stored grouping that does not fit the field is rebuilt; one whose radii were made too
    small has them measured again, so every member still lies within its group's radius."""
    from genls_cli.cache_root import query_cache
    from genls_cli.query.cache import cache_key, get_plan

    monkeypatch.setenv("GENLS_QUERY_CACHE", str(tmp_path / "cache"))
    field = tiny_field(tmp_path, 600, 5, latent_dim=8, lang={"s": clustered_latents(20, 30, 1e-4, 6)})
    idx, zl, (u, assign, centres, radii), cached = get_plan(field, "s")
    assert not cached and get_plan(field, "s")[3]
    path = query_cache() / f"{cache_key(field, ('s',), 0)}.groups.npz"
    with np.load(path) as f:
        saved = dict(f)
    if damage == "garbage":
        path.write_bytes(b"garbage")
    else:
        if damage == "scalar-index":
            saved["index"] = np.array(3, np.int32)
        elif damage == "assign-past-centres":
            saved["assign"] = saved["assign"] + len(saved["centres"])
        else:
            saved["radii"] = np.zeros_like(saved["radii"])
        np.savez(path, **saved)
    idx2, zl2, (u2, assign2, centres2, radii2), _ = get_plan(field, "s")
    np.testing.assert_array_equal(idx2, idx)
    np.testing.assert_array_equal(zl2, zl)
    keep = assign2 >= 0
    d = np.linalg.norm(u2[keep] - centres2[assign2[keep]], axis=1)
    assert keep.sum() > 300 and (d <= radii2[assign2[keep]] + 1e-7).all()


def test_feature_cache_is_built_in_its_folder_or_in_memory_when_the_disk_is_full(tmp_path, monkeypatch):
    """The cache's coefficients are written straight into their memory-mapped files and the
    folder appears whole; where the disk has no room (a full disk would kill the process through
    a mapped page) the cache is built in memory, works the same, and nothing is stored."""
    from genls_cli.cache_root import query_cache
    from genls_cli.formats.atomic import ArrayFolder
    from genls_cli.query.cache import build_cache, cache_key, get_cache

    monkeypatch.setenv("GENLS_QUERY_CACHE", str(tmp_path / "cache"))
    field = tiny_field(tmp_path, 400, 7)
    reference = build_cache(field, field.levels)  # in memory
    folder = query_cache() / cache_key(field, field.levels, 128)

    monkeypatch.setattr(ArrayFolder, "has_room", lambda self, nbytes: False)
    full_disk = get_cache(field)
    assert isinstance(full_disk.coeffs, np.ndarray) and not isinstance(full_disk.coeffs, np.memmap)
    assert not folder.exists() and not list(folder.parent.glob(".tmp-*"))
    monkeypatch.undo()
    monkeypatch.setenv("GENLS_QUERY_CACHE", str(tmp_path / "cache"))

    built = get_cache(field)
    assert isinstance(built.coeffs, np.memmap) and (folder / "manifest.json").is_file()
    assert not list(folder.parent.glob(".tmp-*"))
    loaded = get_cache(field)
    assert loaded.stats.get("cached")
    for c in (full_disk, built, loaded):
        np.testing.assert_array_equal(np.asarray(c.coeffs), reference.coeffs)
        np.testing.assert_array_equal(np.asarray(c.resid), reference.resid)
        np.testing.assert_array_equal(c.span, reference.span)


def test_a_cache_folder_left_by_a_killed_process_is_removed_by_the_next_one(tmp_path):
    """ArrayFolder's staging folders are named by host and pid: the next folder made beside them
    removes those of dead processes on this host (a killed text-tower write is 243 MB) and leaves
    those of live ones."""
    import subprocess
    import sys

    from genls_cli.formats.atomic import ArrayFolder, _host

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".tmp-{_host()}-{dead.pid}-abc"
    live = tmp_path / f".tmp-{_host()}-1-def"  # init: alive
    for d in (stale, live):
        d.mkdir()
        (d / "coeffs.npy").write_bytes(b"partial")
    with ArrayFolder(tmp_path / "entry") as folder:
        folder.save("a", np.arange(3))
        folder.commit({"ok": True})
    assert not stale.exists() and live.exists()
    assert (tmp_path / "entry" / "a.npy").is_file() and (tmp_path / "entry" / "manifest.json").is_file()


@pytest.mark.numeric
def test_the_maximum_rounding_rule_is_monotone_and_within_a_float32_step():
    from genls_cli.query.exactness import rounded, sigmoid64

    dec, q = tiny_decoder(1), queries(4)
    m = np.sort(np.concatenate([np.linspace(-6, 6, 401), [-40.0, 40.0, 0.0]]))
    z = np.zeros((len(m), 8), np.float32)  # never read: every interval is decided by its ends
    r = rounded(dec, z, q, 0, m, np.full(len(m), 1e-13))
    exact = sigmoid64(q, m)
    assert (np.diff(r.astype(np.float64)) >= 0).all()
    assert (np.abs(r - exact) <= np.spacing(r.astype(np.float32)).astype(np.float64)).all()
    assert r[-1] == 1.0 and 0 <= r[0] < 1e-30 and r[m == 0.0][0] == 0.5
