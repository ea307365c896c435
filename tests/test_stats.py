"""Negative-set statistics: closed forms against brute force and Monte-Carlo estimates."""

import numpy as np
import pytest

from vimex_jax.errors import InputError, MismatchError
from vimex_jax.recognition import stats


def unit(x):
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def biased_store(rng, m, p, d):
    # A shared direction makes c_mean clearly non-zero, as for real descriptors.
    return unit(rng.normal(size=(m, p, d)) + 0.8 * np.ones(d) / np.sqrt(d) * 3)


def test_c_mean_equals_all_pairs_brute_force():
    rng = np.random.default_rng(0)
    z = biased_store(rng, 7, 5, 6)
    s = stats.accumulate(stats.NegativeStats.empty(6), z[:3])
    s = stats.merge(s, stats.accumulate(stats.NegativeStats.empty(6), z[3:]))
    flat = z.reshape(-1, 6).astype(np.float64)
    image = np.repeat(np.arange(7), 5)
    dots = flat @ flat.T
    different = image[:, None] != image[None, :]
    assert s.count == 7
    np.testing.assert_allclose(stats.c_mean(s), dots[different].mean(), atol=1e-5)


def test_weighted_means_and_c_part_brute_force():
    rng = np.random.default_rng(1)
    z = biased_store(rng, 4, 6, 5)
    w = rng.uniform(0, 1, size=(4, 6)).astype(np.float32)
    w[0, :3] = 0
    s = stats.accumulate(stats.NegativeStats.empty(5), z, w)
    means = np.einsum("mp,mpd->md", w / w.sum(1, keepdims=True), z.astype(np.float64))
    np.testing.assert_allclose(stats.m_bar(s), means.mean(0), atol=1e-6)
    part = unit(rng.normal(size=(3, 5)))
    # c_A = mean over z in A and over negatives' (weighted) descriptors of z·z'.
    ref = np.mean([a @ means[m] for a in part.astype(np.float64) for m in range(4)])
    np.testing.assert_allclose(stats.c_part(s, part), ref, atol=1e-6)


def test_c_mean_and_c_part_match_monte_carlo():
    rng = np.random.default_rng(2)
    m, p, d = 60, 16, 8
    z = biased_store(rng, m, p, d)
    s = stats.NegativeStats.empty(d)
    for start in range(0, m, 16):
        s = stats.accumulate(s, z[start : start + 16])
    n = 20000
    a = rng.integers(0, m, n)
    b = (a + rng.integers(1, m, n)) % m  # a different image
    samples = np.einsum("nd,nd->n", z[a, rng.integers(0, p, n)], z[b, rng.integers(0, p, n)])
    se = samples.std() / np.sqrt(n)
    assert abs(stats.c_mean(s) - samples.mean()) < 4 * se
    part = unit(rng.normal(size=(5, d)) + 1.0)
    mc = np.einsum("nd,nd->n", part[rng.integers(0, 5, n)], z[rng.integers(0, m, n), rng.integers(0, p, n)])
    assert abs(stats.c_part(s, part) - mc.mean()) < 4 * mc.std() / np.sqrt(n)


def test_errors():
    s = stats.NegativeStats.empty(4)
    with pytest.raises(InputError, match="at least 2"):
        stats.c_mean(stats.accumulate(s, np.ones((1, 3, 4))))
    with pytest.raises(MismatchError, match="D=5"):
        stats.accumulate(s, np.ones((1, 3, 5)))
    with pytest.raises(MismatchError):
        stats.merge(s, stats.NegativeStats.empty(3))
    with pytest.raises(InputError, match="NaN"):
        stats.accumulate(s, np.full((1, 3, 4), np.nan))
    with pytest.raises(InputError, match="weights"):
        stats.accumulate(s, np.ones((1, 3, 4)), np.zeros((1, 3)))
