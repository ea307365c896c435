"""Dual lower bounds: below the exact OT optimum (POT), at least the row/column bound, valid
for plans off their marginals, and unchanged by padding."""

import jax
import numpy as np
import ot
import pytest

from vimex_jax.recognition import bounds
from vimex_jax.recognition import distance as dist


def unit(x):
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def pairs(seed, n=12, p1=7, p2=9, d=8):
    rng = np.random.default_rng(seed)
    centre = unit(rng.normal(size=(n, 1, d)))
    z1 = unit(centre + 0.6 * rng.normal(size=(n, p1, d)))
    z2 = unit(centre + 0.6 * rng.normal(size=(n, p2, d)))
    w1 = rng.uniform(0.2, 1.0, size=(n, p1)).astype(np.float32)
    w2 = rng.uniform(0.2, 1.0, size=(n, p2)).astype(np.float32)
    return z1, w1, z2, w2


def exact_ot(z1, w1, z2, w2):
    c = -(z1.astype(np.float64) @ z2.astype(np.float64).T)
    return ot.emd2(w1 / w1.sum(), w2 / w2.sum(), c)


@pytest.mark.parametrize("iterations", [0, 5, 30])
def test_bounds_below_exact_ot_and_above_row_column_bound(iterations):
    z1, w1, z2, w2 = pairs(0)
    lb = np.asarray(jax.vmap(lambda a, b, c, d: bounds.pair_lower_bound(
        a, b, c, d, iterations=iterations))(z1, w1, z2, w2))
    old = np.asarray(jax.vmap(dist.transport_bound)(z1, z2, w1, w2))
    exact = np.array([exact_ot(*x) for x in zip(z1, w1, z2, w2)])
    assert (lb <= exact + 1e-5).all(), (lb - exact).max()
    assert (lb >= old - 1e-6).all(), (old - lb).max()
    # The c-transforms gain over the row/column bound on these sets.
    assert np.mean(lb - old) > 1e-3


def test_more_sinkhorn_iterations_approach_the_optimum():
    z1, w1, z2, w2 = pairs(1)
    exact = np.array([exact_ot(*x) for x in zip(z1, w1, z2, w2)])
    fn = lambda it: np.asarray(jax.vmap(lambda a, b, c, d: bounds.pair_lower_bound(  # noqa: E731
        a, b, c, d, iterations=it, epsilon=0.01))(z1, w1, z2, w2))
    gap0, gap200 = exact - fn(0), exact - fn(200)
    assert gap200.max() < 5e-3 and gap200.mean() < gap0.mean() / 5, (gap0.mean(), gap200.max())


def test_margin_covers_plans_off_their_marginals():
    rng = np.random.default_rng(2)
    z1, w1, z2, w2 = pairs(3, n=1)
    c = -(z1[0] @ z2[0].T)
    a, b = w1[0] / w1[0].sum(), w2[0] / w2[0].sum()
    for iterations in (0, 10):
        for _ in range(20):
            # A random non-negative plan with total mass near 1: its marginal error e.
            p = rng.dirichlet(np.ones(c.size) * 0.3).reshape(c.shape) * rng.uniform(0.97, 1.03)
            p = 0.9 * np.outer(a, b) + 0.1 * p
            e = np.abs(p.sum(1) - a).sum() + np.abs(p.sum(0) - b).sum()
            lb = float(bounds.transport_lower_bound(c, a, b, margin=e, iterations=iterations))
            assert lb <= float((p * c).sum()) + 1e-6


def test_padding_and_zero_weights_change_nothing():
    z1, w1, z2, w2 = pairs(4, n=3)
    ref = np.asarray(bounds.bound_one_to_many(z1[0], w1[0], z2, w2, 1e-3, iterations=5))
    # Pad both sides with garbage rows of weight zero.
    z1p = np.concatenate([z1[0], np.full((4, z1.shape[2]), 7.0, np.float32)])
    w1p = np.concatenate([w1[0], np.zeros(4, np.float32)])
    z2p = np.concatenate([z2, np.full((3, 2, z2.shape[2]), -5.0, np.float32)], axis=1)
    w2p = np.concatenate([w2, np.zeros((3, 2), np.float32)], axis=1)
    out = np.asarray(bounds.bound_one_to_many(z1p, w1p, z2p, w2p, 1e-3, iterations=5))
    np.testing.assert_allclose(out, ref, atol=1e-6)


def test_dual_value_shift_minimises_the_norm():
    a = np.array([0.5, 0.5], np.float32)
    b = np.array([1.0], np.float32)
    f, g = np.array([3.0, 1.0], np.float32), np.array([-3.0], np.float32)
    # Value 0.5·3 + 0.5·1 - 3 = -1 for every shift; t = -2 gives f = (1, -1), g = -1, norm 1
    # (unshifted the norm would be 3).
    assert float(bounds.dual_value(f, g, a, b)) == pytest.approx(-1.0)
    assert float(bounds.dual_value(f, g, a, b, margin=0.5)) == pytest.approx(-1.5)
