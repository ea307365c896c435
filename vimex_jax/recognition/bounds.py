"""Lower bounds on the transport cost of one pair, without a full Sinkhorn solve.

For costs ``C_ij`` and marginals ``a``, ``b`` (non-negative, summing to 1), any dual-feasible
pair ``f_i + g_j <= C_ij`` (on the support ``a_i > 0``, ``b_j > 0``) gives, by weak duality,
``<P, C> >= <a, f> + <b, g>`` for every coupling ``P`` of ``a`` and ``b``. A plan whose
marginals are off by ``e = |P1 - a|_1 + |Pᵀ1 - b|_1`` (Sinkhorn stopped after finitely many
iterations) still satisfies ``<P, C> >= <a, f> + <b, g> - e · max(|f|_inf, |g|_inf)``, and the
pair is first shifted, ``(f + t, g - t)`` (same value, still feasible), to make that norm as
small as possible. The entropic plan's cost is at least the unregularised optimum, so every
bound here bounds ``d_ot`` of :mod:`vimex_jax.recognition.distance` from below.

Dual pairs tried, each made feasible and improved by c-transforms
(``g_j = min_i C_ij - f_i``, then ``f_i = min_j C_ij - g_j``, each at least as tight):

- from the row minima ``f_i = min_j C_ij`` (with ``g = 0`` this is the classical row bound);
- from the column minima ``g_j = min_i C_ij``;
- optionally from ``iterations`` log-domain Sinkhorn updates at ``epsilon`` (near-optimal
  duals, so the bound approaches the unregularised optimum).

Everything is written for one pair of padded, masked descriptor sets (weights zero on padding;
padded rows never enter a minimum, a dual or the norm) and traces under ``jit``/``vmap``;
:func:`bound_one_to_many` is the batched form used by the search.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from vimex_jax.recognition.distance import cost_matrix


def _normalise(w: Float[Array, " N"]) -> Float[Array, " N"]:
    w = jnp.asarray(w, jnp.float32)
    return w / jnp.sum(w)


def c_transform(c: Float[Array, "N1 N2"], f: Float[Array, " N1"], a, b) -> Float[Array, " N2"]:
    """``g_j = min_{i: a_i > 0} C_ij - f_i`` for ``b_j > 0`` (0 off the support)."""
    big = jnp.finfo(jnp.float32).max
    g = jnp.min(jnp.where(a[:, None] > 0, c - f[:, None], big), axis=0)
    return jnp.where(b > 0, g, 0.0)


def dual_value(
    f: Float[Array, " N1"], g: Float[Array, " N2"], a, b, margin: float | Array = 0.0
) -> Float[Array, ""]:
    """``<a, f> + <b, g> - margin · min_t max(|f + t|_inf, |g - t|_inf)`` over the support.

    The lower bound on ``<P, C>`` of every plan whose L1 marginal error is at most ``margin``,
    for a feasible pair ``(f, g)``.
    """
    big = jnp.finfo(jnp.float32).max
    value = jnp.sum(jnp.where(a > 0, a * f, 0.0)) + jnp.sum(jnp.where(b > 0, b * g, 0.0))
    f_hi, f_lo = jnp.max(jnp.where(a > 0, f, -big)), jnp.min(jnp.where(a > 0, f, big))
    g_hi, g_lo = jnp.max(jnp.where(b > 0, g, -big)), jnp.min(jnp.where(b > 0, g, big))
    norm = 0.5 * (jnp.maximum(-f_lo, g_hi) + jnp.maximum(f_hi, -g_lo))
    return value - margin * norm


def _improved(c, f, a, b, margin):
    """Value of (f, f^c) improved once more: (g^c, g) with g = f^c."""
    g = c_transform(c, f, a, b)
    f = c_transform(c.T, g, b, a)
    return dual_value(f, g, a, b, margin)


def _sinkhorn_duals(c, a, b, epsilon: float, iterations: int):
    """Log-domain Sinkhorn potentials (f, g) after ``iterations`` updates, from zero."""
    la = jnp.where(a > 0, jnp.log(jnp.where(a > 0, a, 1.0)), -jnp.inf)
    lb = jnp.where(b > 0, jnp.log(jnp.where(b > 0, b, 1.0)), -jnp.inf)

    def step(_, fg):
        f, g = fg
        f = -epsilon * jax.nn.logsumexp((g[None, :] - c) / epsilon + lb[None, :], axis=1)
        g = -epsilon * jax.nn.logsumexp((f[:, None] - c) / epsilon + la[:, None], axis=0)
        return f, g

    c = jnp.where((a[:, None] > 0) & (b[None, :] > 0), c, 0.0)  # padding may hold garbage
    f0 = jnp.zeros(c.shape[0], jnp.float32)
    g0 = jnp.zeros(c.shape[1], jnp.float32)
    return jax.lax.fori_loop(0, iterations, step, (f0, g0))


def transport_lower_bound(
    c: Float[Array, "N1 N2"],
    a: Float[Array, " N1"],
    b: Float[Array, " N2"],
    margin: float | Array = 0.0,
    iterations: int = 0,
    epsilon: float = 0.05,
) -> Float[Array, ""]:
    """Lower bound on ``<P, C>`` over plans within ``margin`` L1 marginal error of (a, b).

    c: (N1, N2) costs; a, b: non-negative weights (normalised here; zeros mark padding; each
    needs one positive entry). ``iterations`` > 0 adds the pair from that many Sinkhorn
    updates at ``epsilon`` (static; cost ~``iterations`` matrix passes). The result is the
    best of the pairs tried, never below the row/column bound of
    :func:`vimex_jax.recognition.distance.transport_bound` when ``margin`` is 0.
    """
    a, b = _normalise(a), _normalise(b)
    big = jnp.finfo(jnp.float32).max
    rows = jnp.where(a > 0, jnp.min(jnp.where(b[None, :] > 0, c, big), axis=1), 0.0)
    cols = jnp.where(b > 0, jnp.min(jnp.where(a[:, None] > 0, c, big), axis=0), 0.0)
    best = jnp.maximum(_improved(c, rows, a, b, margin), _improved(c.T, cols, b, a, margin))
    if iterations > 0:
        f, _ = _sinkhorn_duals(c, a, b, epsilon, iterations)
        best = jnp.maximum(best, _improved(c, jnp.where(a > 0, f, 0.0), a, b, margin))
    return best


def pair_lower_bound(
    z1: Float[Array, "N1 D"],
    w1: Float[Array, " N1"],
    z2: Float[Array, "N2 D"],
    w2: Float[Array, " N2"],
    margin: float | Array = 0.0,
    iterations: int = 0,
    epsilon: float = 0.05,
) -> Float[Array, ""]:
    """:func:`transport_lower_bound` of two descriptor sets, ``C_ij = -z1_i · z2_j``."""
    return transport_lower_bound(cost_matrix(z1, z2), w1, w2, margin, iterations, epsilon)


def could_beat(bound, threshold, slack):
    """The pruning rule of both searches, on the host (:mod:`~vimex_jax.recognition.topk`) and
    on the device (:mod:`~vimex_jax.recognition.device`): a candidate whose lower bound on
    ``d`` is ``bound`` may come out at or below ``threshold`` once solved (``slack`` covers the
    solver's marginal error). NumPy or JAX arrays."""
    return bound - slack <= threshold


def search_bound(qz: Float[Array, "N1 D"], z: Float[Array, "N2 D"], slack: float) -> Float[Array, ""]:
    """The bound both searches prune with, for uniform weights: ``B`` with ``B - slack`` below
    ``d_ot`` of every plan within ``slack`` marginal error (:func:`pair_lower_bound` + slack)."""
    ones1 = jnp.ones(qz.shape[0], jnp.float32)
    ones2 = jnp.ones(z.shape[0], jnp.float32)
    return pair_lower_bound(qz, ones1, z, ones2, slack) + slack


@functools.partial(jax.jit, static_argnames=("iterations", "epsilon"))
def bound_one_to_many(
    z1: Float[Array, "N1 D"],
    w1: Float[Array, " N1"],
    z2: Float[Array, "C N2 D"],
    w2: Float[Array, "C N2"],
    margin: float | Array = 0.0,
    iterations: int = 0,
    epsilon: float = 0.05,
) -> Float[Array, " C"]:
    """:func:`pair_lower_bound` of one query set against C candidate sets."""
    fn = lambda z, w: pair_lower_bound(z1, w1, z, w, margin, iterations, epsilon)  # noqa: E731
    return jax.vmap(fn)(z2, w2)
