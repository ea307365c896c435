"""Any-top-K search: equal to a NumPy brute force, prunes on clustered data, honours edits."""

import dataclasses

import jax
import numpy as np
import pytest

from vimex_jax.errors import InputError, MismatchError
from vimex_jax.recognition import distance as dist
from vimex_jax.recognition import topk
from vimex_jax.recognition.source import ArraySource

D, P = 16, 9
# Small sets at epsilon 0.05 with momentum converge to < 2e-3 marginal error in 200 iterations,
# so every decision below must report exact=True.
CFG = topk.SearchConfig(
    sinkhorn=dist.SinkhornConfig(epsilon=0.05, iterations=200, momentum=1.5),
    chunk=8, block=32, global_chunk=256, slack=2e-3,
)


def unit(x):
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def make_images(rng, centres, labels, spread=0.4):
    base = centres[labels]
    g = unit(base + spread * rng.normal(size=base.shape) / np.sqrt(D))
    z = unit(base[:, None, :] + 1.5 * spread * rng.normal(size=(len(labels), P, D)) / np.sqrt(D))
    return g, z


@pytest.fixture(scope="module")
def clustered():
    rng = np.random.default_rng(0)
    centres = unit(rng.normal(size=(12, D)))
    gn, zn = make_images(rng, centres, rng.integers(1, 12, 400))
    gp, zp = make_images(rng, centres, np.zeros(6, int))
    # Exact duplicates make exact ties in distance.
    gn[10:13], zn[10:13] = gp[0], zp[0]
    gn[20:22], zn[20:22] = gn[30], zn[30]
    queries = [make_images(rng, centres, np.array([c])) for c in (0, 0, 3, 7)]
    queries.append((gp[:1], zp[:1]))
    return ArraySource(gp, zp, ids=np.arange(100, 106)), ArraySource(gn, zn, ids=1000 + np.arange(400)), queries


@pytest.fixture(scope="module")
def random_sets():
    rng = np.random.default_rng(1)
    gn, zn = unit(rng.normal(size=(150, D))), unit(rng.normal(size=(150, P, D)))
    gp, zp = unit(rng.normal(size=(4, D))), unit(rng.normal(size=(4, P, D)))
    queries = [(unit(rng.normal(size=(1, D))), unit(rng.normal(size=(1, P, D)))) for _ in range(3)]
    return ArraySource(gp, zp), ArraySource(gn, zn, ids=5000 + np.arange(150)), queries


_distance = jax.jit(jax.vmap(dist.distance, in_axes=(None, None, 0, 0, None, None, None)),
                    static_argnames="config")


def numpy_reference(qg, qz, pos, neg, k, config, exclude=()):
    """All distances from distance.distance, then a lexsort on (d, positives first, index)."""
    g = np.concatenate([pos.global_chunk(0, len(pos)), neg.global_chunk(0, len(neg))])
    z = np.concatenate([pos.spatial(np.arange(len(pos))), neg.spatial(np.arange(len(neg)))])
    d = np.asarray(_distance(qg, qz, g, z, None, None, config.sinkhorn).d, np.float64)
    keys = np.setdiff1d(np.arange(len(g)), len(pos) + np.asarray(exclude, int))
    order = keys[np.lexsort((keys, d[keys]))][:k]
    is_pos = order < len(pos)
    ids = np.where(is_pos, pos.ids[np.minimum(order, len(pos) - 1)],
                   neg.ids[np.maximum(order - len(pos), 0)])
    return bool(is_pos.any()), ids, d[order]


def check_equal(dec, ref, k):
    label, ids, d = ref
    assert dec.label == label
    np.testing.assert_array_equal(dec.ids[: len(ids)], ids)
    np.testing.assert_allclose(dec.distances[: len(ids)], d, rtol=1e-5, atol=1e-6)
    assert dec.exact


@pytest.mark.parametrize("k", [1, 3, 10])
def test_equal_to_numpy_brute_force_clustered(clustered, k):
    pos, neg, queries = clustered
    for qg, qz in queries:
        dec = topk.classify(qg[0], qz[0], pos, neg, k, CFG)
        check_equal(dec, numpy_reference(qg[0], qz[0], pos, neg, k, CFG), k)
        bf = topk.brute_force(qg[0], qz[0], pos, neg, k, CFG)
        np.testing.assert_array_equal(dec.ids, bf.ids)
        np.testing.assert_array_equal(dec.distances, bf.distances)


def test_equal_to_numpy_brute_force_random_and_k_above_num_positives(random_sets):
    pos, neg, queries = random_sets
    for qg, qz in queries:
        for k in (2, 7):
            dec = topk.classify(qg[0], qz[0], pos, neg, k, CFG)
            check_equal(dec, numpy_reference(qg[0], qz[0], pos, neg, k, CFG), k)
            # Random 16-d vectors: about half the candidates have g·g' <= 0, so d = 0 exactly.
            assert dec.num_solves < len(pos) + len(neg)


@pytest.fixture(scope="module")
def large_classes():
    # Three classes in 300 negatives: a query's own class holds ~100 near candidates.
    rng = np.random.default_rng(6)
    centres = unit(rng.normal(size=(3, D)))
    gn, zn = make_images(rng, centres, rng.integers(0, 3, 300), spread=0.3)
    gp, zp = make_images(rng, centres, np.zeros(4, int), spread=0.3)
    queries = [make_images(rng, centres, np.array([c]), spread=0.3) for c in (0, 1, 2)]
    return ArraySource(gp, zp), ArraySource(gn, zn, ids=2000 + np.arange(300)), queries


@pytest.mark.parametrize("iterations", [0, 5])
def test_equal_to_numpy_brute_force_large_classes(large_classes, iterations):
    pos, neg, queries = large_classes
    cfg = dataclasses.replace(CFG, bound_iterations=iterations)
    for qg, qz in queries:
        for k in (1, 10):
            dec = topk.classify(qg[0], qz[0], pos, neg, k, cfg)
            check_equal(dec, numpy_reference(qg[0], qz[0], pos, neg, k, cfg), k)
            assert dec.num_solves < (len(pos) + len(neg)) / 2


def test_ties_broken_positives_first_then_index(clustered):
    pos, neg, _ = clustered
    # Query = positive 0, duplicated as negatives 10, 11, 12: four candidates tie.
    qg, qz = pos.global_chunk(0, 1)[0], pos.spatial([0])[0]
    dec = topk.classify(qg, qz, pos, neg, 4, CFG)
    assert dec.ids[0] == 100 and dec.is_positive[0]
    np.testing.assert_array_equal(dec.ids[1:4], [1010, 1011, 1012])
    assert len(set(dec.distances[:4])) == 1
    # K = 2 cuts inside the tie: the lower index wins.
    dec2 = topk.classify(qg, qz, pos, neg, 2, CFG, exclude=[10])
    np.testing.assert_array_equal(dec2.ids, [100, 1011])


def test_pruned_search_solves_several_times_fewer(clustered):
    pos, neg, queries = clustered
    qg, qz = queries[0]
    dec = topk.classify(qg[0], qz[0], pos, neg, 5, CFG)
    bf = topk.brute_force(qg[0], qz[0], pos, neg, 5, CFG)
    assert bf.num_solves == len(pos) + len(neg)
    assert dec.num_solves * 4 <= bf.num_solves, (dec.num_solves, bf.num_solves)


def test_shortcut_gives_the_same_label_with_fewer_solves(clustered):
    pos, neg, queries = clustered
    short = dataclasses.replace(CFG, shortcut=True)
    for qg, qz in queries:
        for k in (1, 4):
            full = topk.classify(qg[0], qz[0], pos, neg, k, CFG)
            fast = topk.classify(qg[0], qz[0], pos, neg, k, short)
            assert fast.label == full.label and fast.rank == full.rank
            assert fast.num_solves <= full.num_solves + len(pos)
            # The neighbours up to the nearest positive are exact.
            n = fast.rank + 1 if fast.label else k
            np.testing.assert_array_equal(fast.ids[:n], full.ids[:n])


def test_exclude_and_new_positive_take_effect_at_once(clustered):
    pos, neg, queries = clustered
    qg, qz = queries[2]  # a query from cluster 3: negative
    k = 3
    before = topk.classify(qg[0], qz[0], pos, neg, k, CFG)
    assert not before.label
    removed = before.index[:2]
    after = topk.classify(qg[0], qz[0], pos, neg, k, CFG, exclude=removed)
    check_equal(after, numpy_reference(qg[0], qz[0], pos, neg, k, CFG, exclude=removed), k)
    assert not set(after.ids) & set(before.ids[:2])
    # Moving the nearest negative to the positives flips the decision immediately.
    j = int(before.index[0])
    grown = pos.append(neg.global_chunk(j, j + 1), neg.spatial([j]), ids=[neg.ids[j]])
    flipped = topk.classify(qg[0], qz[0], grown, neg, k, CFG, exclude=[j])
    assert flipped.label and flipped.is_positive[0] and flipped.ids[0] == neg.ids[j]


def test_majority_rule_is_plain_knn(clustered):
    pos, neg, queries = clustered
    knn = dataclasses.replace(CFG, rule="majority")
    for qg, qz in queries:
        for k in (1, 5):
            label, ids, _ = numpy_reference(qg[0], qz[0], pos, neg, k, CFG)
            dec = topk.classify(qg[0], qz[0], pos, neg, k, knn)
            assert dec.label == (np.isin(ids, pos.ids).sum() * 2 > k)


def test_classify_batch_equals_single_and_skips_padding(clustered):
    pos, neg, queries = clustered
    qg = np.concatenate([q[0] for q in queries[:3]])
    qz = np.concatenate([q[1] for q in queries[:3]])
    valid = np.array([True, False, True])
    batch = topk.classify_batch(qg, qz, pos, neg, 3, CFG, query_valid=valid)
    for i in (0, 2):
        one = topk.classify(qg[i], qz[i], pos, neg, 3, CFG)
        assert batch.label[i] == one.label
        np.testing.assert_array_equal(batch.ids[i], one.ids)
    assert not batch.label[1] and batch.num_solves[1] == 0 and not batch.valid[1].any()


def test_fewer_candidates_than_k_pads(random_sets):
    pos, _, queries = random_sets
    tiny = ArraySource(pos.global_chunk(0, 2), pos.spatial([0, 1]))
    qg, qz = queries[0]
    dec = topk.classify(qg[0], qz[0], pos, tiny, 10, CFG)
    assert dec.valid.sum() == 6 and (dec.ids[6:] == -1).all() and np.isinf(dec.distances[6:]).all()
    assert dec.label


def lexsort_topk(q, db, k):
    """Brute force: every score, then (score descending, index ascending); -inf/-1 past M."""
    full = q.astype(np.float64) @ db.astype(np.float64).T
    order = np.lexsort((np.broadcast_to(np.arange(len(db)), full.shape), -full), axis=-1)[:, :k]
    pad = k - order.shape[1]
    idx = np.pad(order, ((0, 0), (0, pad)), constant_values=-1)
    s = np.pad(np.take_along_axis(full, order, 1), ((0, 0), (0, pad)), constant_values=-np.inf)
    return s, idx


@pytest.mark.parametrize("dtype", [np.float32, np.float16])
def test_global_topk_equals_brute_force_with_ties(dtype):
    rng = np.random.default_rng(3)
    # Multiples of 1/4 with 24 terms: every score is exact in float32 whatever the summation
    # order, and many scores tie, so the index order of ties is checked exactly.
    db = (rng.integers(-2, 3, size=(1000, 24)) / 4).astype(dtype)
    db[500:520] = db[3]  # duplicated rows: exact ties across blocks
    q = (rng.integers(-2, 3, size=(5, 24)) / 4).astype(np.float32)
    q[0] = db[3]
    for k, chunk in [(7, 128), (100, 64), (1000, 256), (1003, 300), (1, 1000)]:
        ref_s, ref_i = lexsort_topk(q, db, k)
        for s, i in (topk.global_topk(q, db, k=k, chunk=chunk),
                     topk.global_topk_arrays(q, db, k=k, chunk=chunk)):
            np.testing.assert_array_equal(np.asarray(i), ref_i, err_msg=f"k={k} chunk={chunk}")
            np.testing.assert_array_equal(np.asarray(s), ref_s.astype(np.float32))


def test_global_topk_random_scores_blocks_and_groups():
    rng = np.random.default_rng(4)
    db = unit(rng.normal(size=(3000, 32)))
    q = unit(rng.normal(size=(9, 32)))
    ref_s, ref_i = lexsort_topk(q, db, 50)
    s, i = topk.global_topk(q, ArraySource(db, db[:, None, :]), k=50, chunk=700)
    np.testing.assert_array_equal(i, ref_i)
    np.testing.assert_allclose(s, ref_s, atol=1e-6)
    # Whole blocks, a tail that overlaps its predecessor (3000 = 14 * 208 + 88), one block,
    # groups of one row and of more rows than a block's top-k spans.
    for chunk, group in ((200, 8), (208, 16), (None, 16), (3000, 1), (256, 64)):
        sj, ij = topk.global_topk_arrays(q, db, k=50, chunk=chunk, group=group)
        np.testing.assert_array_equal(np.asarray(ij), ref_i, err_msg=f"chunk={chunk} group={group}")
        np.testing.assert_allclose(np.asarray(sj), ref_s, atol=1e-5)
    # Fewer rows than one group: the padding rows never enter.
    sj, ij = topk.global_topk_arrays(q, db[:5], k=7, group=16)
    np.testing.assert_array_equal(np.asarray(ij), lexsort_topk(q, db[:5], 7)[1])


def test_appearance_scores_and_global_topk_inputs():
    rng = np.random.default_rng(5)
    db = unit(rng.normal(size=(70, 8)))
    q = unit(rng.normal(size=(3, 8)))
    np.testing.assert_allclose(topk.appearance_scores(q, ArraySource(db, db[:, None]), chunk=32),
                               q @ db.T, atol=1e-6)
    with pytest.raises(InputError, match="query_glb"):
        topk.global_topk(q[:, :4], db, k=3)
    with pytest.raises(InputError, match="k must"):
        topk.global_topk(q, db, k=0)
    with pytest.raises(InputError, match="NaN"):
        topk.global_topk(np.full((1, 8), np.nan), db, k=3)
    for bad, what in (({"k": 0}, "k must"), ({"k": 3, "group": 0}, "group must"),
                      ({"k": 3, "chunk": 0}, "chunk must")):
        with pytest.raises(InputError, match=what):
            topk.global_topk_arrays(q, db, **bad)
    with pytest.raises(InputError, match="query_glb"):
        topk.global_topk_arrays(q[:, :4], db, k=3)


def test_choose_k_curve_matches_direct_evaluation(clustered):
    pos, neg, _ = clustered
    ks = [1, 2, 5, 20]
    curve = topk.choose_k(pos, neg, ks, CFG, num_negatives=12, seed=0)
    # Recompute one point of the curve directly: leave-one-out positive recall at K = 2.
    hits = 0
    for i in range(len(pos)):
        rest = np.setdiff1d(np.arange(len(pos)), [i])
        others = ArraySource(pos.global_chunk(0, len(pos))[rest], pos.spatial(rest), pos.ids[rest])
        dec = topk.classify(pos.global_chunk(i, i + 1)[0], pos.spatial([i])[0], others, neg, 2, CFG)
        hits += dec.label
    assert curve.positive_accuracy[1] == hits / len(pos)
    assert np.all(np.diff(curve.positive_accuracy) >= 0)  # recall grows with K
    assert np.all(np.diff(curve.negative_accuracy) <= 0)  # specificity shrinks with K
    assert curve.best_k == curve.ks[np.argmax(curve.accuracy)]


def test_bad_inputs_are_reported(clustered):
    pos, neg, queries = clustered
    qg, qz = queries[0]
    with pytest.raises(InputError, match="K must be"):
        topk.classify(qg[0], qz[0], pos, neg, 0, CFG)
    with pytest.raises(InputError, match="query spatial"):
        topk.classify(qg[0], qz[0][:, :4], pos, neg, 3, CFG)
    with pytest.raises(InputError, match="exclude"):
        topk.classify(qg[0], qz[0], pos, neg, 3, CFG, exclude=[400])
    other = ArraySource(unit(np.ones((2, 8))), unit(np.ones((2, P, 8))))
    with pytest.raises(MismatchError, match="featurizers"):
        topk.classify(qg[0], qz[0], pos, other, 3, CFG)
    with pytest.raises(InputError, match="rule"):
        topk.SearchConfig(rule="vote")
    with pytest.raises(InputError, match="bound_iterations"):
        topk.SearchConfig(bound_iterations=-1)
