"""The on-disk negative store: round trips, integrity checks, appends (paper section 4)."""

import json
import os

import numpy as np
import pytest

from vimex_jax import datasets
from vimex_jax.errors import FileFormatError, InputError, MismatchError
from vimex_jax.features.classical import ClassicalFeaturizer
from vimex_jax.recognition import build, stats, store
from vimex_jax.recognition.source import ArraySource, DescriptorSource
from vimex_jax.recognition.store import NegativeStore

D, P = 6, 4
IDENT = {"name": "toy", "dim": D, "grid": [2, 2]}


def unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def make_raw_store(root, sizes=(3, 3, 2), dtype="float16", seed=0):
    """A store written chunk by chunk from random descriptors; returns the arrays it holds."""
    rng = np.random.default_rng(seed)
    m = sum(sizes)
    glb = unit(rng.normal(size=(m, D))).astype(np.float32)
    spatial = unit(rng.normal(size=(m, P, D))).astype(np.float32)
    ids = np.arange(100, 100 + m, dtype=np.int64)
    sources = [f"img{i}.png" for i in range(m)]
    plan = store.plan_manifest(
        featurizer_identity=IDENT, dim=D, grid=(2, 2), global_dtype=dtype, chunk_size=sizes[0],
        planned_count=m, source_fingerprint="x", source_description="random",
    )
    os.makedirs(root)
    store.write_json_atomic(os.path.join(root, store.MANIFEST), plan)
    start = 0
    for k, n in enumerate(sizes):
        sl = slice(start, start + n)
        st = stats.accumulate(stats.NegativeStats.empty(D), spatial[sl])
        store.write_chunk(root, k, start, glb[sl], spatial[sl], ids[sl], sources[sl], st, dtype)
        start += n
    store.finalize(root)
    return glb, spatial, ids, sources


def test_round_trip_and_protocol(tmp_path):
    root = str(tmp_path / "s")
    glb, spatial, ids, sources = make_raw_store(root)
    s = NegativeStore.open(root, verify=True)
    assert isinstance(s, DescriptorSource)
    assert (len(s), s.dim, s.num_patches) == (8, D, P)
    np.testing.assert_array_equal(s.global_chunk(0, 8), glb.astype(np.float16))
    # A range across the chunk border is one contiguous view of global.bin.
    np.testing.assert_array_equal(s.global_chunk(2, 7), glb[2:7].astype(np.float16))
    assert s.global_chunk(2, 7).dtype == np.float16 and s.global_chunk(0, 8).flags["C_CONTIGUOUS"]
    idx = np.array([7, 0, 3, 3, 5, 1])
    np.testing.assert_array_equal(s.spatial(idx), spatial[idx].astype(np.float16))
    np.testing.assert_array_equal(s.ids, ids)
    assert s.sources == sources
    assert s.featurizer_identity == IDENT
    # The stored sums give the brute-force mean over pairs of descriptors of different images.
    z = spatial.astype(np.float64)
    gram = np.einsum("apd,bqd->abpq", z, z).mean(axis=(2, 3))
    brute = (gram.sum() - np.trace(gram)) / (8 * 7)
    assert s.stats.count == 8
    np.testing.assert_allclose(s.c_mean, brute, rtol=1e-6)
    # Usable wherever a DescriptorSource is.
    sub = ArraySource.from_source(s, np.array([4, 6]))
    np.testing.assert_array_equal(sub.ids, ids[[4, 6]])


def test_float32_globals(tmp_path):
    root = str(tmp_path / "s")
    glb, *_ = make_raw_store(root, dtype="float32")
    s = NegativeStore.open(root)
    assert s.global_chunk(0, 8).dtype == np.float32
    np.testing.assert_array_equal(s.global_chunk(0, 8), glb)
    assert os.path.getsize(os.path.join(root, store.GLOBAL_FILE)) == 8 * D * 4


def test_bad_reads_raise_input_error(tmp_path):
    root = str(tmp_path / "s")
    make_raw_store(root)
    s = NegativeStore.open(root)
    with pytest.raises(InputError, match="outside"):
        s.global_chunk(5, 9)
    with pytest.raises(InputError, match=r"\[0, 8\)"):
        s.spatial(np.array([8]))
    with pytest.raises(InputError, match="integer"):
        s.spatial(np.array([0.5]))


def _flip_byte(path, offset_from_end=3):
    with open(path, "r+b") as f:
        f.seek(-offset_from_end, os.SEEK_END)
        b = f.read(1)
        f.seek(-offset_from_end, os.SEEK_END)
        f.write(bytes([b[0] ^ 0xFF]))


def test_damaged_spatial_chunk_found_lazily_or_by_verify(tmp_path):
    root = str(tmp_path / "s")
    make_raw_store(root)
    path = os.path.join(root, "chunks", "000001", "spatial.npy")
    _flip_byte(path)
    s = NegativeStore.open(root)  # sizes are intact: open stays cheap
    s.spatial(np.array([0, 7]))  # chunks 0 and 2 are fine
    with pytest.raises(FileFormatError, match="chunks/000001/spatial.npy.*checksum"):
        s.spatial(np.array([4]))
    with pytest.raises(FileFormatError, match="chunks/000001/spatial.npy"):
        NegativeStore.open(root, verify=True)
    # Trusted stores can skip hashing entirely.
    NegativeStore.open(root, lazy_verify=False).spatial(np.array([4]))


def test_damaged_global_rows_name_the_chunk(tmp_path):
    root = str(tmp_path / "s")
    make_raw_store(root)
    _flip_byte(os.path.join(root, store.GLOBAL_FILE))  # last row: chunk 2
    s = NegativeStore.open(root)
    s.global_chunk(0, 6)
    with pytest.raises(FileFormatError, match=r"rows 6:8 \(chunk 2"):
        s.global_chunk(5, 8)


def test_truncated_or_missing_files_refused_on_open(tmp_path):
    root = str(tmp_path / "s")
    make_raw_store(root)
    ids = os.path.join(root, "chunks", "000002", "ids.npy")
    with open(ids, "r+b") as f:
        f.truncate(10)
    with pytest.raises(FileFormatError, match="000002/ids.npy.*10 bytes"):
        NegativeStore.open(root)
    os.remove(ids)
    with pytest.raises(FileFormatError, match="000002/ids.npy.*missing"):
        NegativeStore.open(root)
    with open(os.path.join(root, store.GLOBAL_FILE), "r+b") as f:
        f.truncate(5)
    with pytest.raises(FileFormatError, match="global.bin"):
        NegativeStore.open(root)


def test_manifest_problems(tmp_path):
    with pytest.raises(FileFormatError, match="does not exist"):
        NegativeStore.open(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileFormatError, match="manifest.json is missing"):
        NegativeStore.open(tmp_path / "empty")
    root = str(tmp_path / "s")
    make_raw_store(root)
    man_path = os.path.join(root, store.MANIFEST)
    man = json.load(open(man_path))
    json.dump(dict(man, version=99), open(man_path, "w"))
    with pytest.raises(FileFormatError, match="version 99"):
        NegativeStore.open(root)
    # Any other edit by hand is caught by the manifest's own checksum...
    json.dump(dict(man, count=7), open(man_path, "w"))
    with pytest.raises(FileFormatError, match="manifest.json: checksum mismatch"):
        NegativeStore.open(root)
    # ... and a consistent manifest of an interrupted build asks to resume it.
    store.write_manifest(root, dict(man, status="building"))
    with pytest.raises(FileFormatError, match="incomplete.*resume"):
        NegativeStore.open(root)


def test_finalize_refuses_missing_chunk(tmp_path):
    root = str(tmp_path / "s")
    plan = store.plan_manifest(
        featurizer_identity=IDENT, dim=D, grid=(2, 2), global_dtype="float16", chunk_size=2,
        planned_count=4, source_fingerprint="x", source_description="",
    )
    os.makedirs(root)
    store.write_json_atomic(os.path.join(root, store.MANIFEST), plan)
    z = unit(np.ones((2, P, D)))
    store.write_chunk(root, 0, 0, unit(np.ones((2, D))), z, np.arange(2), ["a", "b"],
                      stats.accumulate(stats.NegativeStats.empty(D), z), "float16")
    with pytest.raises(FileFormatError, match="chunk 1 of 2"):
        store.finalize(root)


def test_append_chunk_is_atomic_and_merges_stats(tmp_path):
    root = str(tmp_path / "s")
    glb, spatial, ids, sources = make_raw_store(root)
    rng = np.random.default_rng(5)
    g2 = unit(rng.normal(size=(3, D))).astype(np.float16)
    z2 = unit(rng.normal(size=(3, P, D))).astype(np.float32)
    st2 = stats.accumulate(stats.NegativeStats.empty(D), z2)

    # Leftovers of an append that crashed before its manifest landed: an orphan chunk directory
    # and garbage after the last trusted row of global.bin. The store still reads as before.
    os.makedirs(os.path.join(root, "chunks", "000003"))
    with open(os.path.join(root, store.GLOBAL_FILE), "ab") as f:
        f.write(b"\x7f" * 40)
    before = NegativeStore.open(root, verify=True)
    assert len(before) == 8

    store.append_chunk(root, g2, z2, ["cupA", "cupB", "cupC"], st2, IDENT)
    s = NegativeStore.open(root, verify=True)
    assert len(s) == 11 and s.manifest["appended"] == 3
    np.testing.assert_array_equal(s.global_chunk(0, 11), np.concatenate([glb.astype(np.float16), g2]))
    np.testing.assert_array_equal(s.spatial(np.array([9, 2])), np.stack([z2[1], spatial[2]]).astype(np.float16))
    np.testing.assert_array_equal(s.ids[-3:], [108, 109, 110])
    assert s.sources[-3:] == ["cupA", "cupB", "cupC"]
    full = stats.accumulate(stats.NegativeStats.empty(D), np.concatenate([spatial, z2]))
    assert s.stats.count == 11
    np.testing.assert_allclose(s.stats.sum_mean, full.sum_mean, rtol=1e-12)
    np.testing.assert_allclose(s.stats.sum_sq, full.sum_sq, rtol=1e-12)
    # The reader opened before the append still sees the old 8 images, intact.
    np.testing.assert_array_equal(before.global_chunk(0, 8), glb.astype(np.float16))

    with pytest.raises(MismatchError, match="cannot be mixed"):
        store.append_chunk(root, g2, z2, ["a", "b", "c"], st2, dict(IDENT, name="other"))
    with pytest.raises(InputError, match="already in the store"):
        store.append_chunk(root, g2, z2, ["a", "b", "c"], st2, IDENT, ids=np.array([1, 2, 100]))
    with pytest.raises(MismatchError, match="shapes"):
        store.append_chunk(root, g2[:, :4], z2, ["a", "b", "c"], st2, IDENT)
    assert len(NegativeStore.open(root, verify=True)) == 11


def test_append_images_with_featurizer(tmp_path):
    """User negatives featurized and appended equal featurizing them directly (section 4)."""
    f = ClassicalFeaturizer(image_size=28)
    rng = np.random.default_rng(1)
    base = datasets.ArrayImages([rng.integers(0, 256, (30, 40, 3), dtype=np.uint8) for _ in range(5)])
    root = str(tmp_path / "s")
    build.build_store(base, f, root, build.BuildConfig(chunk=4, batch=4, dtype="float32"), progress=False)
    cups = [rng.integers(0, 256, (36, 30, 3), dtype=np.uint8) for _ in range(3)]
    masks = [np.zeros((36, 30), bool) for _ in range(3)]
    for m, (y, x) in zip(masks, [(3, 4), (10, 2), (5, 9)]):
        m[y : y + 20, x : x + 15] = True
    s = build.append_images(root, datasets.ArrayImages(cups, masks, ["cup1", "cup2", "cup3"]), f,
                            build.BuildConfig(chunk=4, batch=4, dtype="float32"))
    ref, _ = f.describe(np.stack(cups), np.stack(masks))
    np.testing.assert_allclose(s.global_chunk(5, 8), np.asarray(ref.glb), atol=1e-5)
    np.testing.assert_allclose(s.spatial(np.arange(5, 8)), np.asarray(ref.spatial).reshape(3, -1, f.dim), atol=2e-3)
    assert s.sources[5:] == ["cup1", "cup2", "cup3"] and list(s.ids[5:]) == [5, 6, 7]
    other = ClassicalFeaturizer(image_size=42)
    with pytest.raises(MismatchError, match="featurizer"):
        build.append_images(root, datasets.ArrayImages(cups), other)


def test_any_topk_over_the_store_equals_in_memory(tmp_path):
    """classify() reads the store through DescriptorSource exactly as an in-memory set."""
    from vimex_jax.recognition import topk

    root = str(tmp_path / "s")
    glb, spatial, ids, _ = make_raw_store(root, sizes=(3, 3, 3, 3))
    s = NegativeStore.open(root)
    mem = ArraySource(glb.astype(np.float16), spatial.astype(np.float16), ids)
    rng = np.random.default_rng(9)
    pos = ArraySource(unit(rng.normal(size=(3, D))), unit(rng.normal(size=(3, P, D))), np.array([1, 2, 3]))
    for q in range(3):
        qg, qz = unit(rng.normal(size=D)), unit(rng.normal(size=(P, D)))
        a = topk.classify(qg, qz, pos, s, k=4)
        b = topk.classify(qg, qz, pos, mem, k=4)
        assert a.label == b.label
        np.testing.assert_array_equal(a.ids, b.ids)
        np.testing.assert_allclose(a.distances, b.distances, atol=1e-6)


def _planned_store(root, n=3):
    plan = store.plan_manifest(
        featurizer_identity=IDENT, dim=D, grid=(2, 2), global_dtype="float16", chunk_size=n,
        planned_count=n, source_fingerprint="x", source_description="",
    )
    os.makedirs(root)
    store.write_manifest(root, plan)


@pytest.mark.parametrize("damage, message", [
    (lambda g, z: g.__setitem__((1, 2), np.nan), "image 1 has global NaN"),
    (lambda g, z: z.__setitem__((2, 3, 0), np.nan), "image 2 has spatial NaN"),
    (lambda g, z: g.__setitem__(0, g[0] * 9.0), "image 0 has global a descriptor of norm 9"),
    (lambda g, z: z.__setitem__((1, 0), 0.5 * z[1, 0]), "image 1 has spatial a descriptor of norm 0.(5|4999)"),
])
def test_write_chunk_refuses_nan_and_non_unit_descriptors(tmp_path, damage, message):
    root = str(tmp_path / "s")
    _planned_store(root)
    rng = np.random.default_rng(2)
    g, z = unit(rng.normal(size=(3, D))), unit(rng.normal(size=(3, P, D)))
    damage(g, z)
    with pytest.raises(InputError, match=message):
        store.write_chunk(root, 0, 0, g, z, np.arange(3), ["a", "b", "c"], stats.NegativeStats.empty(D), "float16")
    assert not os.path.exists(store.chunk_dir(root, 0))  # nothing written


def test_write_chunk_takes_zero_descriptors(tmp_path):
    """A featurizer's empty patch normalises to the zero vector: stored as it is, not refused."""
    root = str(tmp_path / "s")
    _planned_store(root)
    rng = np.random.default_rng(3)
    g, z = unit(rng.normal(size=(3, D))), unit(rng.normal(size=(3, P, D)))
    z[1, 0] = 0.0
    store.write_chunk(root, 0, 0, g, z, np.arange(3), ["a", "b", "c"], stats.NegativeStats.empty(D), "float16")
    assert os.path.exists(store.chunk_dir(root, 0))


def test_write_chunk_refuses_sizes_that_disagree(tmp_path):
    root = str(tmp_path / "s")
    _planned_store(root)
    rng = np.random.default_rng(3)
    g, z = unit(rng.normal(size=(3, D))), unit(rng.normal(size=(3, P, D)))
    with pytest.raises(InputError, match="same descriptor size"):
        store.write_chunk(root, 0, 0, unit(g[:, :4]), unit(z[..., :5]), np.arange(3), list("abc"),
                          stats.NegativeStats.empty(D), "float16")
    with pytest.raises(InputError, match="same descriptor size"):
        store.write_chunk(root, 0, 0, g, unit(z[..., :4]), np.arange(3), list("abc"), stats.NegativeStats.empty(D), "float16")
    with pytest.raises(InputError, match="must agree"):
        store.write_chunk(root, 0, 0, g[:2], z, np.arange(3), list("abc"), stats.NegativeStats.empty(D), "float16")


def test_from_arrays_equals_a_chunked_build(tmp_path):
    glb, spatial, ids, sources = make_raw_store(str(tmp_path / "ref"), sizes=(3, 3, 2), dtype="float32")
    s = NegativeStore.from_arrays(tmp_path / "new", glb, spatial.reshape(8, 2, 2, D), featurizer=IDENT,
                                  ids=ids, sources=sources, dtype="float32", chunk_size=3)
    ref = NegativeStore.open(str(tmp_path / "ref"), verify=True)
    NegativeStore.open(s.root, verify=True)
    assert (len(s), s.grid, len(s.manifest["chunks"])) == (8, (2, 2), 3)
    np.testing.assert_array_equal(s.global_chunk(0, 8), ref.global_chunk(0, 8))
    np.testing.assert_array_equal(s.spatial(np.arange(8)), ref.spatial(np.arange(8)))
    assert list(s.ids) == list(ids) and s.sources == sources
    np.testing.assert_allclose(s.c_mean, ref.c_mean, rtol=1e-12)
    with pytest.raises(InputError, match="not empty"):
        NegativeStore.from_arrays(tmp_path / "new", glb, spatial, featurizer=IDENT)
    with pytest.raises(InputError, match="unique"):
        NegativeStore.from_arrays(tmp_path / "dup", glb, spatial, featurizer=IDENT, ids=np.zeros(8, int))
    with pytest.raises(InputError, match="grid"):
        NegativeStore.from_arrays(tmp_path / "g", glb, spatial, featurizer={"name": "x"}, grid=(3, 1))
    bad = glb.copy()
    bad[5] = np.nan
    with pytest.raises(InputError, match="image 5 has global NaN"):
        NegativeStore.from_arrays(tmp_path / "nan", bad, spatial, featurizer=IDENT)


def test_cli_builds_a_store_from_npz(tmp_path, capsys):
    from vimex_jax import cli

    rng = np.random.default_rng(4)
    glb, spatial = unit(rng.normal(size=(5, D))), unit(rng.normal(size=(5, P, D)))
    np.savez(tmp_path / "d.npz", **{"global": glb, "spatial": spatial, "featurizer": json.dumps(IDENT),
                                    "sources": np.array([f"x{i}" for i in range(5)])})
    assert cli.main(["negatives", "build", "--from-npz", str(tmp_path / "d.npz"), "--out", str(tmp_path / "s"),
                     "--chunk", "2"]) == 0
    s = NegativeStore.open(tmp_path / "s", verify=True)
    assert s.featurizer_identity == IDENT and s.sources[4] == "x4" and len(s.manifest["chunks"]) == 3
    np.testing.assert_array_equal(s.global_chunk(0, 5), glb.astype(np.float16))
    np.savez(tmp_path / "bad.npz", glb=glb, spatial=spatial)
    assert cli.main(["negatives", "build", "--from-npz", str(tmp_path / "bad.npz"), "--out", str(tmp_path / "t")]) != 0
    err = capsys.readouterr().err
    assert "missing key(s) ['global']" in err and "unknown key(s) ['glb']" in err


def test_truncation_under_an_open_store_is_an_error_not_a_crash(tmp_path):
    """A file cut short after the store was opened (and read) raises FileFormatError on the next
    read, with or without lazy verification, instead of faulting a memory map (SIGBUS)."""
    root = str(tmp_path / "s")
    glb, spatial, *_ = make_raw_store(root)
    opened = [NegativeStore.open(root, lazy_verify=lazy) for lazy in (True, False)]
    for s in opened:
        np.testing.assert_array_equal(s.global_chunk(0, 8), glb.astype(np.float16))
        np.testing.assert_array_equal(s.spatial(np.arange(8)), spatial.astype(np.float16))
    with open(os.path.join(root, store.GLOBAL_FILE), "r+b") as f:
        f.truncate(7 * D * 2)
    with open(os.path.join(root, "chunks", "000001", "spatial.npy"), "r+b") as f:
        f.truncate(200)
    for s in opened:
        np.testing.assert_array_equal(s.global_chunk(0, 6), glb[:6].astype(np.float16))  # still there
        with pytest.raises(FileFormatError, match="global.bin: truncated"):
            s.global_chunk(6, 8)
        with pytest.raises(FileFormatError, match="000001/spatial.npy: truncated"):
            s.spatial(np.array([4]))
