"""Random damage to a store's files: every read either answers as the intact store does or
raises FileFormatError, never a wrong answer and never a crash (SIGBUS, a bare traceback)."""

import os
import shutil

import numpy as np
import pytest

from vimex_jax.errors import FileFormatError
from vimex_jax.recognition import topk
from vimex_jax.recognition.source import ArraySource
from vimex_jax.recognition.store import NegativeStore

D, P, M = 6, 4, 9
IDENT = {"name": "toy", "dim": D, "grid": [2, 2]}
TRIALS = 100


def unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def everything(s: NegativeStore, query, positives):
    """What a user can get out of a store: a decision against it and every stored value."""
    dec = topk.classify(query[0], query[1], positives, s, k=3)
    return {
        "label": dec.label, "ids": np.asarray(dec.ids), "distances": np.asarray(dec.distances),
        "global": s.global_chunk(0, len(s)), "spatial": s.spatial(np.arange(len(s))),
        "store_ids": s.ids, "sources": s.sources, "count": s.stats.count,
        "sum_mean": s.stats.sum_mean, "sum_sq": s.stats.sum_sq, "featurizer": s.featurizer_identity,
    }


def assert_same(got, want):
    assert got.keys() == want.keys()
    for k, v in want.items():
        if isinstance(v, np.ndarray):
            np.testing.assert_array_equal(got[k], v, err_msg=k)
        else:
            assert got[k] == v, k


@pytest.fixture(scope="module")
def intact(tmp_path_factory):
    rng = np.random.default_rng(0)
    root = tmp_path_factory.mktemp("fuzz") / "store"
    NegativeStore.from_arrays(root, unit(rng.normal(size=(M, D))), unit(rng.normal(size=(M, P, D))),
                              featurizer=IDENT, chunk_size=4, sources=[f"neg{i}.png" for i in range(M)])
    positives = ArraySource(unit(rng.normal(size=(3, D))), unit(rng.normal(size=(3, P, D))), np.arange(3))
    query = unit(rng.normal(size=D)), unit(rng.normal(size=(P, D)))
    want = everything(NegativeStore.open(root, verify=True), query, positives)
    files = sorted(os.path.relpath(os.path.join(d, f), root) for d, _, fs in os.walk(root) for f in fs
                   if os.path.getsize(os.path.join(d, f)) > 0)
    return root, files, query, positives, want


def damage(path, rng):
    size = os.path.getsize(path)
    offset = int(rng.integers(0, size))
    if rng.random() < 0.5:
        with open(path, "r+b") as f:
            f.truncate(offset)
        return "truncate"
    with open(path, "r+b") as f:
        f.seek(offset)
        b = f.read(1)[0]
        f.seek(offset)
        f.write(bytes([b ^ int(rng.integers(1, 256))]))
    return "flip"


def test_random_damage_is_found_or_harmless(intact, tmp_path):
    root, files, query, positives, want = intact
    rng = np.random.default_rng(20240601)
    outcomes = {"error": 0, "correct": 0}
    for trial in range(TRIALS):
        copy = tmp_path / f"t{trial}"
        shutil.copytree(root, copy)
        rel = files[int(rng.integers(len(files)))]
        damage(copy / rel, rng)
        try:
            got = everything(NegativeStore.open(copy), query, positives)
        except FileFormatError:
            outcomes["error"] += 1
        else:
            assert_same(got, want)  # damage that was not found must not have changed anything
            outcomes["correct"] += 1
        shutil.rmtree(copy)
    # Most single-byte damage hits checked bytes; some (record.json, global.bin's unused tail,
    # a manifest's whitespace) changes nothing the store reads.
    assert outcomes["error"] > TRIALS // 2 and outcomes["correct"] > 0, outcomes


def test_truncation_after_open_is_an_error(intact, tmp_path):
    """Truncating any file under a store that has been read once: the next reads answer as
    before (from what is still there or cached) or raise FileFormatError."""
    root, files, query, positives, want = intact
    rng = np.random.default_rng(7)
    for trial in range(20):
        copy = tmp_path / f"t{trial}"
        shutil.copytree(root, copy)
        s = NegativeStore.open(copy, lazy_verify=bool(trial % 2))
        assert_same(everything(s, query, positives), want)
        path = copy / files[int(rng.integers(len(files)))]
        with open(path, "r+b") as f:
            f.truncate(int(rng.integers(0, os.path.getsize(path))))
        try:
            got = everything(s, query, positives)
        except FileFormatError:
            pass
        else:
            assert_same(got, want)
        shutil.rmtree(copy)
