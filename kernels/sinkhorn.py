"""Kernel-mode Sinkhorn-Knopp for one small dense problem, stopping on its marginal error.

Why a second Sinkhorn beside ott-jax's (the reference): for the recognition workload (dense
256x256 to 961x961 cosine costs, vmapped over candidates) ott's solvers are the bottleneck.
``lse_mode=True`` spends two ``exp`` passes over the N x M matrix per iteration, and
``lse_mode=False`` rebuilds ``exp(-C/eps) ** (eps/eps)`` inside every matvec
(``Geometry.apply_kernel``); this function builds the kernel once per stabilisation
(``benchmarks/ot.md`` has the measurements). tests/test_kernels_sinkhorn.py holds it equal to
ott-jax iterate by iterate and at convergence.

Stabilisation: the kernel is built around the c-transform potentials ``f0_i = min_j C_ij`` and
``g0_j = min_i (C_ij - f0_i)`` (minima over positive weights only):
``K_ij = exp((f0_i + g0_j - C_ij) / eps)``. Every exponent is <= 0, so no entry overflows for any
epsilon (plain ``exp(-C/eps)`` would overflow float32 below eps = 1/88 ~ 0.0114 on costs in
[-1, 1]), and every column holds an entry 1. The scalings ``u, v`` carry only the correction
``(f - f0) / eps``; whenever one leaves ``exp(±ABSORB_LOG_SCALING)`` it is folded into the
potentials and the kernel rebuilt. Without that, over-relaxed iterates on tight, partly
unshared clusters overflowed within 6 iterations (the columns of an unshared cluster need
potentials ~1.2 below the start, 60 in log-scaling units at eps 0.02), where ott's log-domain
solver went on to converge. The iterates are exactly ott-jax's Sinkhorn started from
``init=(f0, g0)`` (same update order: g from f, then f from g); the start is already the
unregularised nearest-neighbour solution, which is part of why few iterations suffice.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from vimex_jax.errors import InputError


class KernelSinkhornOutput(NamedTuple):
    """Result of :func:`sinkhorn_kernel`; the plan is ``exp((f_i + g_j - C_ij) / eps)``.

    f, g:            dual potentials (ott's convention; -inf where the weight is 0).
    cost:            <P, C>, the transport cost without the entropy term.
    marginal_error:  |P1 - a|_1 + |P^T1 - b|_1 of the returned plan; +inf if any value is not
                     finite (scaling overflow), so a caller taking a maximum never misses it.
    iterations:      (g, f) update pairs run (int32; below the cap when the tolerance stopped it).
    """

    f: Float[Array, " N"]
    g: Float[Array, " M"]
    cost: Float[Array, ""]
    marginal_error: Float[Array, ""]
    iterations: Int[Array, ""]


def c_transform_init(
    cost: Float[Array, "N M"], a: Float[Array, " N"], b: Float[Array, " M"]
) -> tuple[Float[Array, " N"], Float[Array, " M"]]:
    """``f0_i = min_{j: b_j>0} C_ij``, ``g0_j = min_{i: a_i>0} (C_ij - f0_i)``; f0_i + g0_j <= C_ij.

    Zero-weight rows and columns get potential -inf (hence kernel entries exactly 0).
    """
    big = jnp.finfo(cost.dtype).max
    f0 = jnp.min(jnp.where(b[None, :] > 0, cost, big), axis=1)
    g0 = jnp.min(jnp.where(a[:, None] > 0, cost - f0[:, None], big), axis=0)
    return jnp.where(a > 0, f0, -jnp.inf), jnp.where(b > 0, g0, -jnp.inf)


def _relax(old: Array, new: Array, weight: float) -> Array:
    """Over-relaxed scaling ``old^(1-w) new^w`` (ott ``Momentum`` in kernel mode), 0 stays 0."""
    if weight == 1.0:
        return new
    safe_old = jnp.where(new > 0, old, 1.0)
    safe_new = jnp.where(new > 0, new, 1.0)
    return jnp.where(new > 0, safe_old ** (1.0 - weight) * safe_new**weight, 0.0)


# |log u|, |log v| beyond which the scalings are folded into the potentials and the kernel is
# rebuilt. One (over-relaxed) iteration moved them by at most ~15 on clustered cosine sets at
# eps 0.02, so 30 keeps them well inside float32's exp range (88) and denormals never occur.
ABSORB_LOG_SCALING = 30.0


def sinkhorn_kernel(
    cost: Float[Array, "N M"],
    a: Float[Array, " N"],
    b: Float[Array, " M"],
    epsilon: float,
    iterations: int,
    momentum: float = 1.0,
    tolerance: float = 0.0,
    check_every: int = 5,
) -> KernelSinkhornOutput:
    """Entropic OT between marginals ``a`` and ``b`` (each summing to 1) by Sinkhorn-Knopp.

    cost:        (N, M) float32, any finite values (the kernel is built stabilised, see module).
    a, b:        non-negative weights summing to 1; zero entries receive no mass (padding).
    epsilon:     absolute entropic regularisation (static Python float).
    iterations:  the most (g, f) update pairs run (static). With ``tolerance`` 0 exactly this
                 many run (a ``fori_loop``).
    momentum:    over-relaxation weight in (0, 2) applied to both scalings (ott ``Momentum``);
                 1.0 is plain Sinkhorn-Knopp. The last f update is always plain, so the rows of
                 the returned plan match ``a`` exactly and the error left is in the columns.
    tolerance:   stop once ``marginal_error`` (L1, rows + columns; the masses sum to 1, so this
                 is also the relative error) is <= this, tested every ``check_every``
                 iterations; 0 never stops early. The test is on the very plan that would be
                 returned, so a solve stopped at iteration n returns exactly the fixed-n result.
    check_every: iterations between two tests (static). A test costs one extra matvec (half an
                 iteration); stops fall on iterations ``iterations - j * check_every``, so the
                 cap itself is always a test point and shapes never depend on the data.

    Early stopping is one ``lax.while_loop`` over blocks of ``check_every`` iterations. Under
    ``vmap`` JAX runs such a loop until every pair of the batch has stopped and keeps the state
    of a stopped pair unchanged (its batching rule selects the old carry where the predicate is
    false), so each pair's result and ``iterations`` are the same as when solved alone.

    Whenever a scaling leaves ``exp(±ABSORB_LOG_SCALING)`` it is folded into the potentials and
    the kernel rebuilt (one exp pass, a ``lax.cond``: a real branch per pair under ``lax.map``,
    both sides evaluated under ``vmap``, which is correct but slower). Over-relaxed iterates
    swing widely early on, and columns with no close row need potentials far from the start.
    """
    if iterations < 1 or check_every < 1:
        raise InputError(
            f"sinkhorn_kernel: iterations ({iterations}) and check_every ({check_every}) must be >= 1")
    if not tolerance >= 0:
        raise InputError(f"sinkhorn_kernel: tolerance must be >= 0, got {tolerance}")
    f0, g0 = c_transform_init(cost, a, b)

    def kernel_of(f, g):
        # Exponents are eps * log P_ij of the current plan, <= 0 at the c-transform start and
        # near log a_i later, so no overflow; -inf potentials give exact zeros, never NaN.
        return jnp.exp((f[:, None] + g[None, :] - cost) / epsilon)

    def scale(marginal, applied):
        return marginal / jnp.where(applied > 0, applied, 1.0)

    def log_range(x):
        return jnp.max(jnp.abs(jnp.where(x > 0, jnp.log(jnp.where(x > 0, x, 1.0)), 0.0)))

    def absorb(pot):
        f, g, _, u, v = pot
        f = f + epsilon * jnp.log(u)
        g = g + epsilon * jnp.log(v)
        return f, g, kernel_of(f, g), jnp.ones_like(u), jnp.ones_like(v)

    def restabilise(pot, allowed):
        far = allowed & (jnp.maximum(log_range(pot[3]), log_range(pot[4])) > ABSORB_LOG_SCALING)
        return jax.lax.cond(far, absorb, lambda s: s, pot)

    def body(_, pot):
        f, g, kernel, u, v = pot
        v = _relax(v, scale(b, u @ kernel), momentum)
        u = _relax(u, scale(a, kernel @ v), momentum)
        return restabilise((f, g, kernel, u, v), True)

    def block(state, size):
        """``size - 1`` plain iterations, then one whose f update is also tried plain: its
        plan's marginal error decides whether to stop (keep the plain f) or go on (relaxed f)."""
        pot, done, _, count = state
        f, g, kernel, u, v = jax.lax.fori_loop(0, size - 1, body, pot)
        v = _relax(v, scale(b, u @ kernel), momentum)
        kv = kernel @ v
        u_plain = scale(a, kv)
        error = jnp.sum(jnp.abs(u_plain * kv - a)) + jnp.sum(jnp.abs(v * (u_plain @ kernel) - b))
        error = jnp.where(jnp.isfinite(error), error, jnp.inf)
        count = count + size
        stop = (error <= tolerance) | (count >= iterations)
        u = jnp.where(stop, u_plain, _relax(u, u_plain, momentum))
        return restabilise((f, g, kernel, u, v), ~stop), stop, error, count

    ones_a, ones_b = jnp.ones_like(a), jnp.ones_like(b)
    pot = (f0, g0, kernel_of(f0, g0), ones_a, ones_b)
    every = check_every if tolerance > 0 else iterations
    blocks = -(-iterations // every)
    state = (pot, jnp.array(False), jnp.array(jnp.inf, cost.dtype), jnp.array(0, jnp.int32))
    state = block(state, iterations - every * (blocks - 1))  # the cap stays a test point
    if blocks > 1:
        state = jax.lax.while_loop(lambda s: ~s[1], lambda s: block(s, every), state)
    (f, g, kernel, u, v), _, error, count = state
    total = jnp.sum(u[:, None] * kernel * v[None, :] * cost)
    error = jnp.where(jnp.isfinite(total), error, jnp.inf)
    return KernelSinkhornOutput(
        f + epsilon * jnp.log(u), g + epsilon * jnp.log(v), total, error, count)
