"""kernels/sinkhorn.py equals ott-jax: iterate by iterate from one start, and at convergence;
early stopping returns the fixed-count solve of the same length, alone and under vmap."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import ot
import pytest
from ott.geometry import geometry
from ott.problems.linear import linear_problem
from ott.solvers.linear import acceleration, sinkhorn

from vimex_jax.errors import InputError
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


kernel = jax.jit(sinkhorn_kernel, static_argnums=(3, 4, 5, 6, 7))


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


def assert_same_solve(x, y):
    np.testing.assert_array_equal(np.asarray(x.iterations), np.asarray(y.iterations))
    np.testing.assert_allclose(np.asarray(x.cost), np.asarray(y.cost), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(x.marginal_error), np.asarray(y.marginal_error),
                               rtol=1e-3, atol=1e-9)
    np.testing.assert_allclose(np.asarray(x.g), np.asarray(y.g), atol=1e-6)


@pytest.mark.parametrize("momentum", [1.0, 1.7])
def test_early_stop_is_the_fixed_solve_at_the_first_test_point_meeting_the_tolerance(
        problem, momentum):
    c, a, b = problem
    tol, every, cap = 1e-4, 5, 2000
    out = kernel(c, a, b, EPS, cap, momentum, tol, every)
    n = int(out.iterations)
    assert n < cap and (cap - n) % every == 0
    assert float(out.marginal_error) <= tol
    assert_same_solve(out, kernel(c, a, b, EPS, n, momentum, 0.0, every))
    # The test point before did not meet the tolerance, so the stop was the first possible.
    assert float(kernel(c, a, b, EPS, n - every, momentum, 0.0, every).marginal_error) > tol


def test_check_every_one_finds_the_fewest_iterations(problem):
    c, a, b = problem
    tol = 1e-4
    n = int(kernel(c, a, b, EPS, 2000, 1.7, tol, 1).iterations)
    assert float(kernel(c, a, b, EPS, n, 1.7, 0.0, 1).marginal_error) <= tol
    assert float(kernel(c, a, b, EPS, n - 1, 1.7, 0.0, 1).marginal_error) > tol


@pytest.mark.parametrize("cap", [23, 40])
def test_unreachable_tolerance_runs_exactly_the_cap(problem, cap):
    """The cap (here also one that is not a multiple of check_every) is always a test point."""
    c, a, b = problem
    out = kernel(c, a, b, EPS, cap, 1.7, 1e-12, 5)
    assert int(out.iterations) == cap
    assert_same_solve(out, kernel(c, a, b, EPS, cap, 1.7, 0.0, 5))


def test_vmapped_early_stop_leaves_stopped_pairs_unchanged(problem):
    """A batch runs until its slowest pair stops; the others must keep their own results."""
    c, a, b = problem
    flat = np.zeros_like(c)  # plain Sinkhorn solves a constant cost in one iteration
    cs, aa, bb = np.stack([c, flat, c[::-1]]), np.stack([a, a, a[::-1]]), np.stack([b, b, b])
    solve = functools.partial(sinkhorn_kernel, epsilon=EPS, iterations=400, momentum=1.0,
                              tolerance=1e-4, check_every=5)
    batched = jax.jit(jax.vmap(solve))(cs, aa, bb)
    alone = [jax.jit(solve)(cs[i], aa[i], bb[i]) for i in range(3)]
    runs = np.asarray(batched.iterations)
    assert runs[1] == 5 < runs[0]  # the flat pair stopped at the first test, then waited
    for i in range(3):
        assert_same_solve(jax.tree.map(lambda x: x[i], batched), alone[i])


def test_bad_loop_arguments_raise_input_error(problem):
    c, a, b = problem
    with pytest.raises(InputError, match="check_every"):
        sinkhorn_kernel(c, a, b, EPS, 10, 1.0, 1e-3, 0)
    with pytest.raises(InputError, match="tolerance"):
        sinkhorn_kernel(c, a, b, EPS, 10, 1.0, -1.0, 5)
