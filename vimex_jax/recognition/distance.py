"""Nearest-neighbour distance between two images (paper section 3; docs/design.md, "Distance").

- appearance ``d_ac = -max(0, g1·g2)``,
- transport ``d_ot = <P, C>`` with ``C_ij = -z1_i·z2_j`` and ``P`` the entropic Sinkhorn coupling
  between the marginal weights of the two descriptor sets (uniform over all patches by default),
- combined ``d = -d_ac * d_ot = max(0, g1·g2) * d_ot`` in [-1, 1].

Sinkhorn runs in kernels/sinkhorn.py by default (held equal to ott-jax there; ott-jax stays
selectable with ``SinkhornConfig(backend="ott")``). Every function here is written for one pair;
the batched versions at the bottom map it over pairs (``SinkhornConfig.pairs_at_once``), jitted
once per (config, shapes).

Padding and foreground-only matching enter as zero marginal weights: a row of weight 0 receives
no mass, so garbage in padded rows changes nothing.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int
from ott.geometry import geometry
from ott.problems.linear import linear_problem
from ott.solvers.linear import acceleration, sinkhorn

from vimex_jax.errors import InputError
from vimex_jax.kernels.sinkhorn import sinkhorn_kernel  # kernels/, installed as vimex_jax.kernels


@dataclasses.dataclass(frozen=True)
class SinkhornConfig:
    """How the entropic transport is solved.

    epsilon:    absolute entropic regularisation. Costs are cosines in [-1, 1], so an absolute
                value has the same meaning for every pair; ott's default *relative* epsilon
                (a fraction of the mean cost) would be ill-defined here because the mean cosine
                can be ~0 or negative. 0.02 is 1 % of the cost range, so the plan is close to
                the unregularised one.
    iterations: the most Sinkhorn iterations a solve runs (static, so shapes and compiled loops
                never depend on the data). With ``tolerance`` 0 every solve runs exactly this
                many.
    tolerance:  a solve stops as soon as its marginal error (L1, rows + columns; the masses
                sum to 1, so absolute and relative are the same) is <= this, tested every
                ``check_every`` iterations. 0 turns early stopping off. The default, a tenth of
                the search slack (``SearchConfig.slack`` 1e-3), keeps the transport cost
                within ~1e-5 of the fully converged one on unit-descriptor sets, far below the
                slack, while easy pairs stop after a few tens of iterations.
    check_every: iterations between two tests of the tolerance. A test costs about half an
                iteration; a solve overshoots the first iteration that meets the tolerance by
                fewer than ``check_every``. Tests fall on iterations ``iterations - j *
                check_every``, so a stopped solve equals a fixed-count solve of that length.
    threshold:  marginal error at or below which a solve is reported ``converged`` (the search
                slack by default). Must be >= ``tolerance``: a solve the tolerance stops is
                then always reported converged.
    momentum:   over-relaxation of the dual updates (ott ``acceleration.Momentum``); 1.0 is
                plain Sinkhorn-Knopp as in the paper and POT. 1.7 needs several times fewer
                iterations than plain Sinkhorn on clustered sets; 1.8 and above diverge on
                low-contrast sets.
    backend:    "kernel" (default): kernels/sinkhorn.py, kernel-mode scaling in float32 started
                from the c-transform potentials and re-stabilised on the fly, held equal to
                ott-jax by tests/test_kernels_sinkhorn.py; "ott": ott-jax's ``Sinkhorn`` (the
                reference), which stops on its own error (column marginals only) every
                ``check_every`` iterations and may run up to ``check_every - 1`` past the cap.
    pairs_at_once: pairs solved together by the batched entry points (``lax.map`` with this
                batch size; 1 = one pair after the other). 1 suits CPUs (one kernel stays in
                cache for all its iterations, and each pair stops on its own); on a GPU set it
                to the chunk size to run the chunk as one vmap, which then iterates until the
                chunk's slowest pair stops (stopped pairs are left unchanged).
    lse_mode:   ott backend only: log-domain updates (stable for any epsilon); ``False`` is
                ott's kernel mode, which rebuilds exp(-C/eps) in every matvec and overflows
                float32 for epsilon below 1/88 ~ 0.0114 on costs in [-1, 1].

    A solve that still misses ``threshold`` at the cap is reported (``converged`` False, and
    the search's ``Decision.exact``), never silently accepted. benchmarks/ot.md has the
    iteration counts and timings behind these defaults.
    """

    epsilon: float = 0.02
    iterations: int = 300
    threshold: float = 1e-3
    lse_mode: bool = True
    momentum: float = 1.7
    backend: str = "kernel"
    pairs_at_once: int = 1
    tolerance: float = 1e-4
    check_every: int = 5

    def __post_init__(self):
        if not self.epsilon > 0:
            raise InputError(f"SinkhornConfig.epsilon must be > 0, got {self.epsilon}")
        if self.iterations < 1:
            raise InputError(f"SinkhornConfig.iterations must be >= 1, got {self.iterations}")
        if not 0.0 < self.momentum < 2.0:
            raise InputError(f"SinkhornConfig.momentum must be in (0, 2), got {self.momentum}")
        if self.backend not in ("kernel", "ott"):
            raise InputError(
                f"SinkhornConfig.backend must be 'kernel' or 'ott', got {self.backend!r}")
        if self.pairs_at_once < 1:
            raise InputError(f"SinkhornConfig.pairs_at_once must be >= 1, got {self.pairs_at_once}")
        if self.check_every < 1:
            raise InputError(f"SinkhornConfig.check_every must be >= 1, got {self.check_every}")
        if not 0.0 <= self.tolerance <= self.threshold:
            raise InputError(
                f"SinkhornConfig.tolerance must be in [0, threshold={self.threshold}], got "
                f"{self.tolerance} (a solve stopped above the threshold would be reported "
                "unconverged)")

    def solver(self) -> sinkhorn.Sinkhorn:
        """The ott-jax solver for this config (stops on ``tolerance`` like the kernel backend)."""
        stops = self.tolerance > 0
        return sinkhorn.Sinkhorn(
            lse_mode=self.lse_mode,
            threshold=self.tolerance if stops else self.threshold,
            min_iterations=0 if stops else self.iterations,
            max_iterations=self.iterations,
            inner_iterations=self.check_every if stops else self.iterations,
            momentum=None
            if self.momentum == 1.0
            else acceleration.Momentum(start=0, value=self.momentum),
        )


class OTResult(NamedTuple):
    """Result of one entropic transport solve.

    cost:            <P, C>, the transport cost without the entropy term.
    converged:       final marginal error below ``config.threshold`` and the cost finite.
    marginal_error:  |P1 - a|_1 + |P^T1 - b|_1 of the returned plan; +inf when the solve
                     produced a non-finite value, so a maximum over solves never hides it.
    iterations:      Sinkhorn iterations run (int32; below ``config.iterations`` when the
                     tolerance stopped the solve).
    """

    cost: Float[Array, ""]
    converged: Bool[Array, ""]
    marginal_error: Float[Array, ""]
    iterations: Int[Array, ""]


class DistanceResult(NamedTuple):
    """d = max(0, g1·g2) · d_ot, with its parts.  ``d`` is exactly 0 when g1·g2 <= 0."""

    d: Float[Array, ""]
    d_ac: Float[Array, ""]
    d_ot: Float[Array, ""]
    converged: Bool[Array, ""]
    marginal_error: Float[Array, ""]
    iterations: Int[Array, ""]


def _weights(w: Array | None, n: int, dtype) -> Array:
    if w is None:
        return jnp.full((n,), 1.0 / n, dtype)
    w = jnp.asarray(w, dtype)
    return w / jnp.sum(w)


def cost_matrix(z1: Float[Array, "N1 D"], z2: Float[Array, "N2 D"]) -> Float[Array, "N1 N2"]:
    """C_ij = -z1_i·z2_j in float32 (inputs may be stored in float16/bfloat16)."""
    return -jnp.matmul(z1.astype(jnp.float32), z2.astype(jnp.float32).T)


def d_ac(g1: Float[Array, " D"], g2: Float[Array, " D"]) -> Float[Array, ""]:
    """Appearance distance ``-max(0, g1·g2)`` of two unit global descriptors (section 3)."""
    return -jnp.maximum(0.0, jnp.dot(g1.astype(jnp.float32), g2.astype(jnp.float32)))


def d_ot(
    z1: Float[Array, "N1 D"],
    z2: Float[Array, "N2 D"],
    w1: Float[Array, " N1"] | None = None,
    w2: Float[Array, " N2"] | None = None,
    config: SinkhornConfig = SinkhornConfig(),
) -> OTResult:
    """Entropic OT cost <P, C> between two descriptor sets (section 3).

    w1, w2: non-negative marginal weights (normalised here; default uniform). Zero-weight rows
    are ignored (padding, background). At least one weight of each set must be positive, else
    the result is NaN (checked by the host-side callers, not here, to stay traceable).
    """
    c = cost_matrix(z1, z2)
    a = _weights(w1, z1.shape[0], c.dtype)
    b = _weights(w2, z2.shape[0], c.dtype)
    if config.backend == "kernel":
        out = sinkhorn_kernel(c, a, b, config.epsilon, config.iterations, config.momentum,
                              config.tolerance, config.check_every)
        cost, err, runs = out.cost, out.marginal_error, out.iterations
    else:
        geom = geometry.Geometry(cost_matrix=c, epsilon=config.epsilon)
        out = config.solver()(linear_problem.LinearProblem(geom, a=a, b=b))
        p, runs = out.matrix, jnp.asarray(out.n_iters, jnp.int32)
        cost = jnp.sum(p * c)
        err = jnp.sum(jnp.abs(p.sum(1) - a)) + jnp.sum(jnp.abs(p.sum(0) - b))
        err = jnp.where(jnp.isfinite(err) & jnp.isfinite(cost), err, jnp.inf)
    return OTResult(cost, err <= config.threshold, err, runs)


def distance(
    g1: Float[Array, " D"],
    z1: Float[Array, "N1 D"],
    g2: Float[Array, " D"],
    z2: Float[Array, "N2 D"],
    w1: Float[Array, " N1"] | None = None,
    w2: Float[Array, " N2"] | None = None,
    config: SinkhornConfig = SinkhornConfig(),
) -> DistanceResult:
    """Vimex distance ``d = max(0, g1·g2) · d_ot`` between two images (section 3)."""
    ac = d_ac(g1, g2)
    ot = d_ot(z1, z2, w1, w2, config)
    return DistanceResult(-ac * ot.cost, ac, ot.cost, ot.converged, ot.marginal_error,
                          ot.iterations)


def transport_bound(
    z1: Float[Array, "N1 D"],
    z2: Float[Array, "N2 D"],
    w1: Float[Array, " N1"] | None = None,
    w2: Float[Array, " N2"] | None = None,
) -> Float[Array, ""]:
    """Lower bound on <P, C> over all couplings P of (w1, w2), no Sinkhorn (docs/design.md, "Lower bounds and the exact search").

    Row i carries mass a_i, so <P,C> >= Σ_i a_i min_j C_ij (minimum over j with b_j > 0);
    likewise over columns; the larger of the two is returned. With uniform weights this is
    ``-(1/N1) Σ_i max_j z1_i·z2_j``. It is >= -1 for unit descriptors.
    """
    c = cost_matrix(z1, z2)
    a = _weights(w1, z1.shape[0], c.dtype)
    b = _weights(w2, z2.shape[0], c.dtype)
    big = jnp.finfo(c.dtype).max
    rows = jnp.min(jnp.where(b[None, :] > 0, c, big), axis=1)
    cols = jnp.min(jnp.where(a[:, None] > 0, c, big), axis=0)
    row_bound = jnp.sum(jnp.where(a > 0, a * rows, 0.0))
    col_bound = jnp.sum(jnp.where(b > 0, b * cols, 0.0))
    return jnp.maximum(row_bound, col_bound)


def distance_bound(
    g1: Float[Array, " D"],
    z1: Float[Array, "N1 D"],
    g2: Float[Array, " D"],
    z2: Float[Array, "N2 D"],
    w1: Float[Array, " N1"] | None = None,
    w2: Float[Array, " N2"] | None = None,
) -> Float[Array, ""]:
    """Lower bound on d: ``max(0, g1·g2) * transport_bound`` (tighter than ``-max(0, g1·g2)``)."""
    return -d_ac(g1, g2) * transport_bound(z1, z2, w1, w2)


# -- batched entry points ----------------------------------------------------------------------


def _map_pairs(fn, config: SinkhornConfig, *xs):
    """``fn`` over the leading axis of ``xs``, ``config.pairs_at_once`` pairs at a time."""
    batch = None if config.pairs_at_once == 1 else config.pairs_at_once
    return jax.lax.map(lambda x: fn(*x), xs, batch_size=batch)


@functools.partial(jax.jit, static_argnames=("config",))
def distance_one_to_many(
    g1: Float[Array, " D"],
    z1: Float[Array, "N1 D"],
    w1: Float[Array, " N1"],
    g2: Float[Array, "C D"],
    z2: Float[Array, "C N2 D"],
    w2: Float[Array, "C N2"],
    config: SinkhornConfig = SinkhornConfig(),
) -> DistanceResult:
    """One query against a chunk of C candidates; every field of the result has shape (C,)."""
    fn = lambda g, z, w: distance(g1, z1, g, z, w1, w, config)  # noqa: E731
    return _map_pairs(fn, config, g2, z2, w2)


@functools.partial(jax.jit, static_argnames=("config",))
def distance_pairs(
    g1: Float[Array, "C D"],
    z1: Float[Array, "C N1 D"],
    w1: Float[Array, "C N1"],
    g2: Float[Array, "C D"],
    z2: Float[Array, "C N2 D"],
    w2: Float[Array, "C N2"],
    config: SinkhornConfig = SinkhornConfig(),
) -> DistanceResult:
    """C independent pairs (query c against candidate c); fields of shape (C,)."""
    return _map_pairs(functools.partial(distance, config=config), config, g1, z1, g2, z2, w1, w2)


@jax.jit
def bound_pairs(
    g1: Float[Array, "C D"],
    z1: Float[Array, "C N1 D"],
    w1: Float[Array, "C N1"],
    g2: Float[Array, "C D"],
    z2: Float[Array, "C N2 D"],
    w2: Float[Array, "C N2"],
) -> Float[Array, " C"]:
    """:func:`distance_bound` for C independent pairs."""
    return jax.vmap(distance_bound)(g1, z1, g2, z2, w1, w2)


def pairwise_distances(
    glb: Float[np.ndarray, "M D"],
    spatial: Float[np.ndarray, "M P D"],
    weights: Float[np.ndarray, "M P"] | None = None,
    config: SinkhornConfig = SinkhornConfig(),
    chunk: int = 64,
) -> Float[np.ndarray, "M M"]:
    """All-pairs d within one small set (e.g. the positives), float64 on the host.

    The diagonal is d(I, I) (not 0: an entropic plan is not the identity). Pairs are solved in
    fixed-size chunks, so a set of any size compiles once per chunk size.
    """
    glb, spatial, weights = check_descriptors("set", glb, spatial, weights)
    m = glb.shape[0]
    ii, jj = np.triu_indices(m)
    out = np.zeros((m, m))
    d = solve_index_pairs(glb, spatial, weights, glb, spatial, weights, ii, jj, config, chunk)
    out[ii, jj] = d
    out[jj, ii] = d
    return out


def solve_index_pairs(g1, z1, w1, g2, z2, w2, i1, i2, config, chunk) -> np.ndarray:
    """d between rows i1[k] of set 1 and rows i2[k] of set 2, in padded chunks; float64 (n,)."""
    n = len(i1)
    out = np.empty(n)
    for s in range(0, n, chunk):
        a = _pad_index(i1[s : s + chunk], chunk)
        b = _pad_index(i2[s : s + chunk], chunk)
        r = distance_pairs(g1[a], z1[a], w1[a], g2[b], z2[b], w2[b], config=config)
        out[s : s + chunk] = np.asarray(r.d, np.float64)[: min(chunk, n - s)]
    return out


def _pad_index(idx: np.ndarray, size: int) -> np.ndarray:
    """Pad an index vector to ``size`` by repeating its last entry (real data, never NaN)."""
    idx = np.asarray(idx)
    return np.concatenate([idx, np.full(size - len(idx), idx[-1], idx.dtype)])


def check_descriptors(name: str, glb, spatial, weights=None):
    """Validate (M, D) global, (M, P, D) spatial and optional (M, P) weights; return numpy arrays.

    Raises InputError naming ``name`` on a wrong rank, a dimension mismatch, non-finite values,
    negative weights or an image whose weights are all zero.
    """
    glb = np.asarray(glb)
    spatial = np.asarray(spatial)
    if glb.ndim != 2:
        raise InputError(f"{name}: global descriptors must be (M, D), got shape {glb.shape}")
    if spatial.ndim != 3:
        raise InputError(f"{name}: spatial descriptors must be (M, P, D), got shape {spatial.shape}")
    if spatial.shape[0] != glb.shape[0] or spatial.shape[2] != glb.shape[1]:
        raise InputError(
            f"{name}: global {glb.shape} and spatial {spatial.shape} descriptors disagree "
            "on the number of images or the descriptor size"
        )
    if not (np.isfinite(glb).all() and np.isfinite(spatial).all()):
        raise InputError(f"{name}: descriptors contain NaN or inf")
    if weights is None:
        weights = np.ones(spatial.shape[:2], np.float32)
    else:
        weights = np.asarray(weights, np.float32)
        if weights.shape != spatial.shape[:2]:
            raise InputError(
                f"{name}: weights must be (M, P) = {spatial.shape[:2]}, got {weights.shape}"
            )
        if (weights < 0).any() or not np.isfinite(weights).all():
            raise InputError(f"{name}: weights must be finite and non-negative")
        empty = np.flatnonzero(weights.sum(1) <= 0)
        if len(empty):
            raise InputError(f"{name}: images {empty[:5].tolist()} have all-zero weights")
    return glb, spatial, weights


@jax.jit
def bound_one_to_many(
    z1: Float[Array, "N1 D"],
    w1: Float[Array, " N1"],
    z2: Float[Array, "C N2 D"],
    w2: Float[Array, "C N2"],
) -> Float[Array, " C"]:
    """:func:`transport_bound` of one query set against C candidate sets."""
    return jax.vmap(transport_bound, in_axes=(None, 0, None, 0))(z1, z2, w1, w2)


@functools.partial(jax.jit, static_argnames=("config",))
def transport_one_to_many(
    z1: Float[Array, "N1 D"],
    w1: Float[Array, " N1"],
    z2: Float[Array, "C N2 D"],
    w2: Float[Array, "C N2"],
    config: SinkhornConfig = SinkhornConfig(),
) -> OTResult:
    """:func:`d_ot` of one query set against C candidate sets (fields of shape (C,))."""
    return _map_pairs(lambda z, w: d_ot(z1, z, w1, w, config), config, z2, w2)
