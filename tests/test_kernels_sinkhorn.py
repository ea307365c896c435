"""kernels/sinkhorn.py equals ott-jax: iterate by iterate from one start, and at convergence."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import ot
import pytest
from ott.geometry import geometry
from ott.problems.linear import linear_problem
from ott.solvers.linear import acceleration, sinkhorn

from vimex_jax.kernels.sinkhorn import c_transform_init, sinkhorn_kernel

EPS = 0.02


def unit(x):
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def clustered(rng, n, centres, noise):
    d = centres.shape[1]
    lab = rng.choice(len(centres), n, p=rng.dirichlet(np.ones(len(centres))))
    return unit(centres[lab] + noise * rng.normal(size=(n, d)) / np.sqrt(d))


@pytest.fixture(scope="module")
def problem():
    """A high-contrast pair (tight clusters, half of them unshared) with zero-weight rows/cols."""
    rng = np.random.default_rng(0)
    centres = unit(rng.normal(size=(8, 64)))
    z1 = clustered(rng, 120, centres[:4], 0.3)
    z2 = clustered(rng, 100, centres[2:6], 0.3)
    a = rng.uniform(0.5, 1.0, 120).astype(np.float32)
    b = rng.uniform(0.5, 1.0, 100).astype(np.float32)
    a[[3, 50]] = 0
    b[[0, 77, 99]] = 0
    return -(z1 @ z2.T), a / a.sum(), b / b.sum()


@functools.partial(jax.jit, static_argnums=(3, 4))
def ott_from(c, a, b, iterations, momentum=1.0):
    """ott-jax's log-domain Sinkhorn started from the c-transform potentials."""
    solver = sinkhorn.Sinkhorn(
        min_iterations=iterations, max_iterations=iterations, inner_iterations=iterations,
        momentum=None if momentum == 1.0 else acceleration.Momentum(start=0, value=momentum))
    prob = linear_problem.LinearProblem(geometry.Geometry(cost_matrix=c, epsilon=EPS), a, b)
    out = solver(prob, init=c_transform_init(c, a, b))
    return out.f, out.g, jnp.sum(out.matrix * c)


kernel = jax.jit(sinkhorn_kernel, static_argnums=(3, 4, 5))


@pytest.mark.parametrize("momentum", [1.0, 1.7])
def test_iterates_equal_ott_from_the_same_start(problem, momentum):
    c, a, b = problem
    iterations = 12  # far from converged, so any difference in the updates would show
    f, g, cost = ott_from(c, a, b, iterations, momentum)
    out = kernel(c, a, b, EPS, iterations, momentum)
    va, vb = a > 0, b > 0
    # g comes from the same (relaxed) update in both; ott also relaxes the very last f update,
    # ours makes it plain (exact rows), so f and the cost agree only without momentum.
    np.testing.assert_allclose(np.asarray(out.g)[vb], np.asarray(g)[vb], atol=3e-5)
    if momentum == 1.0:
        np.testing.assert_allclose(np.asarray(out.f)[va], np.asarray(f)[va], atol=3e-5)
        np.testing.assert_allclose(float(out.cost), float(cost), rtol=1e-5)
    assert np.all(np.asarray(out.f)[~va] == -np.inf) and np.all(np.asarray(out.g)[~vb] == -np.inf)


def pot_cost(c, a, b):
    va, vb = a > 0, b > 0
    c64 = np.asarray(c, np.float64)[va][:, vb]
    a64, b64 = np.asarray(a[va], np.float64), np.asarray(b[vb], np.float64)
    p = ot.sinkhorn(a64 / a64.sum(), b64 / b64.sum(), c64, EPS, numItermax=50000, stopThr=1e-12)
    return float(np.sum(p * c64))


def test_converged_equals_ott_and_pot_on_a_high_contrast_pair(problem):
    """Tight, partly unshared clusters: the scalings pass the absorption limit (re-stabilised)."""
    c, a, b = problem
    out = kernel(c, a, b, EPS, 400, 1.7)
    _, _, ott_cost = ott_from(c, a, b, 3000)
    ref = pot_cost(c, a, b)
    assert float(out.marginal_error) < 1e-5
    np.testing.assert_allclose(float(out.cost), ref, rtol=1e-5)
    np.testing.assert_allclose(float(ott_cost), ref, rtol=1e-5)


def test_zero_weight_entries_change_nothing(problem):
    c, a, b = problem
    va, vb = a > 0, b > 0
    full = kernel(c, a, b, EPS, 200, 1.7)
    sub = kernel(c[va][:, vb], a[va], b[vb], EPS, 200, 1.7)
    np.testing.assert_allclose(float(full.cost), float(sub.cost), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(full.g)[vb], np.asarray(sub.g), atol=1e-6)


def test_non_finite_solve_reports_infinite_error(problem):
    c, a, b = problem
    bad = np.array(c)
    bad[5, 5] = np.nan
    out = kernel(bad, a, b, EPS, 20, 1.0)
    assert float(out.marginal_error) == np.inf
