"""Negative mining: median threshold and marked negatives equal to brute force."""

import numpy as np
import pytest

from vimex_jax.errors import InputError
from vimex_jax.recognition import distance as dist
from vimex_jax.recognition import mining, topk
from vimex_jax.recognition.source import ArraySource

D, P = 16, 9
CFG = topk.SearchConfig(
    sinkhorn=dist.SinkhornConfig(epsilon=0.05, iterations=200, momentum=1.5),
    chunk=8, block=32, global_chunk=256, slack=2e-3,
)


def unit(x):
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


@pytest.fixture(scope="module")
def sets():
    rng = np.random.default_rng(0)
    centres = unit(rng.normal(size=(8, D)))

    def images(labels, spread):
        base = centres[labels]
        g = unit(base + spread * rng.normal(size=base.shape) / np.sqrt(D))
        z = unit(base[:, None] + 1.5 * spread * rng.normal(size=(len(labels), P, D)) / np.sqrt(D))
        return g, z

    gp, zp = images(np.zeros(5, int), 0.6)
    # Mostly other clusters, a few look-alikes of the positives' cluster.
    labels = rng.integers(1, 8, 200)
    labels[:12] = 0
    gn, zn = images(labels, 0.6)
    return ArraySource(gp, zp, ids=np.arange(5)), ArraySource(gn, zn, ids=700 + np.arange(200))


def brute(pos, neg):
    gp, zp = pos.global_chunk(0, len(pos)), pos.spatial(np.arange(len(pos)))
    gn, zn = neg.global_chunk(0, len(neg)), neg.spatial(np.arange(len(neg)))
    thr = np.median(dist.pairwise_distances(gp, zp, config=CFG.sinkhorn)[np.triu_indices(5, 1)])
    ones_p, ones_n = np.ones(zp.shape[:2], np.float32), np.ones(zn.shape[:2], np.float32)
    ineg, ipos = (x.ravel() for x in np.meshgrid(np.arange(len(neg)), np.arange(5), indexing="ij"))
    d = dist.solve_index_pairs(gn, zn, ones_n, gp, zp, ones_p, ineg, ipos, CFG.sinkhorn, 64)
    to_pos = d.reshape(len(neg), 5)
    return thr, to_pos.min(1), to_pos.argmin(1)


def test_mined_set_equals_brute_force(sets):
    pos, neg = sets
    mined = mining.mine_negatives(pos, neg, CFG)
    thr, nearest, which = brute(pos, neg)
    np.testing.assert_allclose(mined.threshold, thr, rtol=1e-5)
    expected = np.flatnonzero(nearest < thr)
    assert len(expected) > 0
    np.testing.assert_array_equal(np.sort(mined.index), expected)
    np.testing.assert_allclose(mined.distance, nearest[mined.index], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(mined.nearest_positive, which[mined.index])
    np.testing.assert_array_equal(mined.ids, 700 + mined.index)
    assert np.all(np.diff(mined.distance) >= 0)
    # Bounds skip most of the 5 x 200 positive-negative transports.
    assert mined.num_solves < len(pos) * len(neg) / 3


def test_review_decisions_feed_classify(sets):
    pos, neg = sets
    mined = mining.mine_negatives(pos, neg, CFG)
    removed = mined.index[:2]
    again = mining.mine_negatives(pos, neg, CFG, exclude=removed)
    np.testing.assert_array_equal(again.index, mined.index[2:])
    j = int(mined.index[2])
    grown = pos.append(neg.global_chunk(j, j + 1), neg.spatial([j]), ids=[neg.ids[j]])
    dec = topk.classify(neg.global_chunk(j, j + 1)[0], neg.spatial([j])[0], grown, neg, 1, CFG,
                        exclude=np.concatenate([removed, [j]]))
    assert dec.label and dec.ids[0] == neg.ids[j]


def test_needs_two_positives(sets):
    pos, neg = sets
    one = ArraySource(pos.global_chunk(0, 1), pos.spatial([0]))
    with pytest.raises(InputError, match="two positives"):
        mining.mine_negatives(one, neg, CFG)
