"""OT distance: equal to POT, vmap equal to a loop, zero weights ignored, bounds hold, early
stopping gives the fixed-iteration answers."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import ot
import pytest

from vimex_jax.errors import InputError
from vimex_jax.recognition import distance as dist


def unit(x):
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def clustered_set(rng, n, d, centres, noise=0.5):
    c = centres[rng.integers(0, len(centres), n)]
    return unit(c + noise * rng.normal(size=(n, d)) / np.sqrt(d))


@pytest.fixture(scope="module")
def sets():
    rng = np.random.default_rng(0)
    centres = unit(rng.normal(size=(6, 32)))
    return [clustered_set(rng, n, 32, centres) for n in (24, 17, 24, 30)]


TIGHT = dist.SinkhornConfig(epsilon=0.02, iterations=600, tolerance=0.0)  # the reference solve
# Pure functions are jitted by their caller; eager ott would retrace every call.
d_ot = jax.jit(dist.d_ot, static_argnames="config")
distance = jax.jit(dist.distance, static_argnames="config")


def pot_cost(z1, z2, eps, a=None, b=None):
    c = -(z1.astype(np.float64) @ z2.astype(np.float64).T)
    a = np.full(len(z1), 1 / len(z1)) if a is None else a / a.sum()
    b = np.full(len(z2), 1 / len(z2)) if b is None else b / b.sum()
    p = ot.sinkhorn(a, b, c, eps, method="sinkhorn_log", numItermax=100000, stopThr=1e-12)
    return float(np.sum(p * c))


@pytest.mark.parametrize("eps", [0.02, 0.05])
def test_transport_cost_equals_pot(sets, eps):
    z1, z2 = sets[0], sets[1]
    cfg = dist.SinkhornConfig(epsilon=eps, iterations=600)
    r = d_ot(jnp.asarray(z1), jnp.asarray(z2), config=cfg)
    ref = pot_cost(z1, z2, eps)
    assert abs(float(r.cost) - ref) <= 1e-4 * abs(ref)
    assert bool(r.converged)
    assert float(r.marginal_error) < 1e-4


def test_weighted_cost_equals_pot(sets):
    rng = np.random.default_rng(1)
    z1, z2 = sets[0], sets[2]
    a = rng.uniform(0.2, 1.0, len(z1)).astype(np.float32)
    b = rng.uniform(0.2, 1.0, len(z2)).astype(np.float32)
    r = d_ot(jnp.asarray(z1), jnp.asarray(z2), a, b, config=TIGHT)
    ref = pot_cost(z1, z2, 0.02, a.astype(np.float64), b.astype(np.float64))
    assert abs(float(r.cost) - ref) <= 1e-4 * abs(ref)


def test_zero_weight_rows_change_nothing(sets):
    rng = np.random.default_rng(2)
    z1, z2 = sets[0], sets[1]
    base = d_ot(jnp.asarray(z1), jnp.asarray(z2), config=TIGHT)
    garbage = unit(rng.normal(size=(9, 32)))
    z2p = np.concatenate([z2[:5], garbage, z2[5:]])
    w2 = np.concatenate([np.ones(5), np.zeros(9), np.ones(len(z2) - 5)]).astype(np.float32)
    padded = d_ot(jnp.asarray(z1), jnp.asarray(z2p), None, w2, config=TIGHT)
    np.testing.assert_allclose(float(padded.cost), float(base.cost), rtol=1e-5)
    z1p = np.concatenate([z1, -garbage])
    w1 = np.concatenate([np.ones(len(z1)), np.zeros(9)]).astype(np.float32)
    both = d_ot(jnp.asarray(z1p), jnp.asarray(z2p), w1, w2, config=TIGHT)
    np.testing.assert_allclose(float(both.cost), float(base.cost), rtol=1e-5)
    assert np.isfinite(float(both.marginal_error))


def test_distance_combines_appearance_and_transport(sets):
    rng = np.random.default_rng(3)
    g1, g2 = unit(rng.normal(size=(2, 32)))
    g2 = unit(g2 + 2 * g1)  # positive cosine
    r = distance(g1, sets[0], g2, sets[1], config=TIGHT)
    cos = float(g1 @ g2)
    assert cos > 0
    np.testing.assert_allclose(float(r.d_ac), -cos, rtol=1e-6)
    np.testing.assert_allclose(float(r.d), cos * pot_cost(sets[0], sets[1], 0.02), rtol=1e-4)
    opposite = distance(g1, sets[0], -g2, sets[1], config=TIGHT)
    assert float(opposite.d) == 0.0


def test_one_to_many_equals_loop(sets):
    rng = np.random.default_rng(4)
    cfg = dist.SinkhornConfig(iterations=150)
    g = unit(rng.normal(size=(4, 32)))
    z2 = np.stack([sets[0], sets[2], sets[0][::-1], sets[2][::2].repeat(2, 0)])
    w2 = np.ones((4, 24), np.float32)
    w2[1, 3:7] = 0
    w1 = np.ones(len(sets[1]), np.float32)
    batched = dist.distance_one_to_many(g[0], sets[1], w1, g, z2, w2, config=cfg)
    for c in range(4):
        one = distance(g[0], sets[1], g[c], z2[c], w1, w2[c], config=cfg)
        np.testing.assert_allclose(float(batched.d[c]), float(one.d), rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(float(batched.d_ot[c]), float(one.d_ot), rtol=1e-5)


def test_pairwise_distances_symmetric_and_equal_to_single(sets):
    rng = np.random.default_rng(5)
    cfg = dist.SinkhornConfig(iterations=150)
    z = np.stack([sets[0], sets[2], sets[3][:24]])
    g = unit(rng.normal(size=(3, 32)) + 1.0)
    d = dist.pairwise_distances(g, z, config=cfg, chunk=4)
    np.testing.assert_allclose(d, d.T)
    one = distance(g[0], z[0], g[2], z[2], config=cfg)
    np.testing.assert_allclose(d[0, 2], float(one.d), rtol=1e-5)


def test_bounds_hold_and_row_bound_matches_formula(sets):
    z1, z2 = sets[0], sets[3]
    r = d_ot(jnp.asarray(z1), jnp.asarray(z2), config=TIGHT)
    lb = float(dist.transport_bound(z1, z2))
    sim = z1.astype(np.float64) @ z2.T
    row = -sim.max(1).mean()
    col = -sim.max(0).mean()
    np.testing.assert_allclose(lb, max(row, col), rtol=1e-6)
    assert -1.0 <= lb <= float(r.cost) + 1e-6
    # Exact (unregularised) OT is also bounded, and entropic cost is above it.
    emd = ot.emd2(np.full(len(z1), 1 / len(z1)), np.full(len(z2), 1 / len(z2)), -sim)
    assert lb <= emd + 1e-9 <= float(r.cost) + 1e-6


def test_bad_inputs_raise_input_error():
    with pytest.raises(InputError, match="epsilon"):
        dist.SinkhornConfig(epsilon=0.0)
    with pytest.raises(InputError, match="backend"):
        dist.SinkhornConfig(backend="pot")
    with pytest.raises(InputError, match="tolerance"):
        dist.SinkhornConfig(tolerance=1e-2)  # above the converged threshold
    with pytest.raises(InputError, match="tolerance"):
        dist.SinkhornConfig(tolerance=-1.0)
    with pytest.raises(InputError, match="check_every"):
        dist.SinkhornConfig(check_every=0)
    with pytest.raises(InputError, match="spatial"):
        dist.check_descriptors("positives", np.ones((2, 4)), np.ones((2, 4)))
    with pytest.raises(InputError, match="NaN"):
        dist.check_descriptors("positives", np.full((1, 4), np.nan), np.ones((1, 3, 4)))
    with pytest.raises(InputError, match="all-zero"):
        dist.check_descriptors("negatives", np.ones((1, 4)), np.ones((1, 3, 4)), np.zeros((1, 3)))


@pytest.mark.slow
def test_defaults_converge_on_high_contrast_sets():
    """Tight clusters (within-cluster cosine ~0.9) in unequal proportions, half of them unshared:
    plain Sinkhorn at 200 iterations stays above the 1e-3 search slack here; the defaults
    (momentum 1.7, early stop under a cap of 300) must reach it and POT's cost, each pair
    stopping on its own."""
    rng = np.random.default_rng(7)
    centres = unit(rng.normal(size=(8, 64)))
    z1 = clustered_set(rng, 256, 64, centres[:4], noise=0.3)
    z2 = np.stack([clustered_set(rng, 256, 64, centres[rng.choice(8, 4, replace=False)], noise=0.3)
                   for _ in range(4)])
    w1, w2 = np.ones(256, np.float32), np.ones((4, 256), np.float32)
    r = dist.transport_one_to_many(z1, w1, z2, w2)
    plain_cfg = dist.SinkhornConfig(momentum=1.0, iterations=200)
    plain = dist.transport_one_to_many(z1, w1, z2, w2, config=plain_cfg)
    assert float(np.max(plain.marginal_error)) > 1e-3  # the case is hard
    assert float(np.max(r.marginal_error)) <= 1e-3 and bool(np.all(r.converged))
    runs = np.asarray(r.iterations)
    assert runs.min() < runs.max() <= 300
    for c in range(4):
        ref = pot_cost(z1, z2[c], 0.02)
        assert abs(float(r.cost[c]) - ref) <= 1e-3 * abs(ref)


def test_kernel_backend_equals_ott_backend(sets):
    z1, z2 = jnp.asarray(sets[0]), jnp.asarray(sets[3])
    w1 = np.ones(len(sets[0]), np.float32)
    w1[:3] = 0
    ours = d_ot(z1, z2, w1, config=TIGHT)
    # ott from its zero start with momentum 1.7 stalls near 5e-5 here; plain is its reference.
    ott_cfg = dist.SinkhornConfig(iterations=3000, momentum=1.0, backend="ott", tolerance=0.0)
    ref = d_ot(z1, z2, w1, config=ott_cfg)
    np.testing.assert_allclose(float(ours.cost), float(ref.cost), rtol=1e-5)
    assert bool(ours.converged) and bool(ref.converged)


def test_pairs_at_once_does_not_change_results(sets):
    rng = np.random.default_rng(8)
    z2 = np.stack([sets[0], sets[2], sets[0][::-1]])
    w2 = rng.uniform(0.1, 1.0, (3, 24)).astype(np.float32)
    w1 = np.ones(len(sets[1]), np.float32)
    one = dist.transport_one_to_many(sets[1], w1, z2, w2, config=TIGHT)
    three = dist.transport_one_to_many(sets[1], w1, z2, w2,
                                       config=dataclasses.replace(TIGHT, pairs_at_once=3))
    np.testing.assert_allclose(np.asarray(three.cost), np.asarray(one.cost), rtol=1e-5)
    # A vmapped chunk iterates until its slowest pair stops; the others keep their own stop.
    np.testing.assert_array_equal(np.asarray(three.iterations), np.asarray(one.iterations))


def test_early_stop_gives_the_fixed_iteration_answers():
    """Default early stop vs the same solver run to its cap: the costs (hence distances and
    rankings) agree within the stopping tolerance, with fewer iterations."""
    rng = np.random.default_rng(9)
    centres = unit(rng.normal(size=(8, 64)))
    z1 = clustered_set(rng, 64, 64, centres[:4], noise=0.3)
    z2 = np.stack([clustered_set(rng, 64, 64, centres[rng.choice(8, 4, replace=False)], 0.3)
                   for _ in range(3)] + [unit(rng.normal(size=(64, 64)))])
    w1, w2 = np.ones(64, np.float32), np.ones((4, 64), np.float32)
    early_cfg = dist.SinkhornConfig()
    fixed_cfg = dataclasses.replace(early_cfg, tolerance=0.0)
    early = dist.transport_one_to_many(z1, w1, z2, w2, config=early_cfg)
    fixed = dist.transport_one_to_many(z1, w1, z2, w2, config=fixed_cfg)
    assert np.all(np.asarray(fixed.iterations) == fixed_cfg.iterations)
    assert np.all(np.asarray(early.iterations) < fixed_cfg.iterations)
    assert np.all(np.asarray(early.marginal_error) <= early_cfg.tolerance)
    np.testing.assert_allclose(np.asarray(early.cost), np.asarray(fixed.cost),
                               rtol=0, atol=early_cfg.tolerance)
    assert np.all(np.asarray(early.converged))


def test_ott_backend_stops_on_the_tolerance(sets):
    z1, z2 = jnp.asarray(sets[0]), jnp.asarray(sets[3])
    cfg = dist.SinkhornConfig(iterations=3000, momentum=1.0, backend="ott", tolerance=1e-5)
    r = d_ot(z1, z2, config=cfg)
    fixed = d_ot(z1, z2, config=dataclasses.replace(cfg, tolerance=0.0))
    assert int(fixed.iterations) == 3000
    assert 0 < int(r.iterations) < 3000 and int(r.iterations) % cfg.check_every == 0
    assert bool(r.converged)
    assert abs(float(r.cost) - float(fixed.cost)) <= cfg.tolerance
