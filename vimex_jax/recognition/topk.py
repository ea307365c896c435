"""Exact any-top-K recognition against a large negative set (paper section 5.1).

A crop is positive iff at least one positive exemplar is among its K nearest neighbours in
D_pos ∪ D_neg under ``d = max(0, g·g') · d_ot``. The search is exact (equal to solving every
candidate) but solves few transports:

1. Global stage: one matmul of the query's global descriptor against all candidates gives
   ``s = g·g'`` and the free bound ``d >= -max(0, s)``; candidates are visited in decreasing s,
   selected block by block (``np.argpartition`` on the host, never one full sort).
2. For a block, the spatial descriptors are fetched and a dual bound
   ``d >= max(0, s) · (<a, f> + <b, g>)`` is computed from the row and column minima of C and
   their c-transforms (one matmul per candidate, no Sinkhorn; :mod:`.bounds`).
3. Candidates whose bound can still beat the current K-th best distance are tightened, just
   before they would be solved, by the dual of ``bound_iterations`` cheap Sinkhorn updates;
   those still live are solved in fixed-size chunks (one jitted call per chunk, padded by
   repetition), in increasing order of bound.
4. The search stops as soon as the next block's appearance bound cannot beat the K-th best.

Candidates with ``s <= 0`` have ``d = 0`` exactly and are never solved.

Ties are broken by a fixed candidate order — positives before negatives, then by index — so
the K neighbours are a deterministic set, equal to :func:`brute_force`'s.

Slack: a candidate is skipped only when ``bound - slack > threshold``. Sinkhorn's plan violates
its marginals by ``marginal_error``; the dual bounds are computed for plans within ``slack`` of
the marginals (:func:`.bounds.dual_value`), so the search equals brute force whenever every
solve's marginal error is below ``slack``. ``Decision.exact`` reports exactly that condition for the solves done.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Sequence

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from vimex_jax.errors import InputError, MismatchError
from vimex_jax.recognition.bounds import bound_one_to_many, could_beat
from vimex_jax.recognition.distance import SinkhornConfig, transport_one_to_many
from vimex_jax.recognition.global_search import (  # noqa: F401  (re-exported)
    appearance_scores,
    global_topk,
    global_topk_arrays,
)
from vimex_jax.recognition.source import ArraySource, DescriptorSource, source_weights


@dataclasses.dataclass(frozen=True)
class SearchConfig:
    """How the exact any-top-K search runs.

    sinkhorn:     the transport solver (its shapes and iterations are static).
    chunk:        transports per compiled call; every call has exactly this many (padded).
    block:        candidates fetched (spatial descriptors) and bounded per step.
    global_chunk: rows of global descriptors per matmul in the appearance stage.
    slack:        margin for Sinkhorn's marginal error when pruning (see module docstring).
    bound_iterations: Sinkhorn updates (at ``bound_epsilon``) whose dual tightens the bound
                  of a candidate that the c-transform bound cannot prune; 0 turns this off.
    shortcut:     stop as soon as the label is known (positive iff fewer than K negatives are
                  nearer than the nearest positive); neighbours are then the nearest among the
                  candidates solved, exact up to and including the nearest positive.
    rule:         "any" (any-top-K, the paper's rule) or "majority" (plain K-NN vote, the
                  contrast of the paper's Table 1; positive iff more than K/2 of the K
                  neighbours are positives).
    """

    sinkhorn: SinkhornConfig = SinkhornConfig()
    chunk: int = 32
    block: int = 256
    global_chunk: int = 16384
    slack: float = 1e-3
    bound_iterations: int = 5
    bound_epsilon: float = 0.05
    shortcut: bool = False
    rule: str = "any"

    def __post_init__(self):
        if self.chunk < 1 or self.block < 1 or self.global_chunk < 1:
            raise InputError("SearchConfig: chunk, block and global_chunk must be >= 1")
        if self.slack < 0:
            raise InputError(f"SearchConfig.slack must be >= 0, got {self.slack}")
        if self.bound_iterations < 0 or not self.bound_epsilon > 0:
            raise InputError("SearchConfig: bound_iterations must be >= 0, bound_epsilon > 0")
        if self.rule not in ("any", "majority"):
            raise InputError(f"SearchConfig.rule must be 'any' or 'majority', got {self.rule!r}")
        if self.shortcut and self.rule != "any":
            raise InputError("SearchConfig.shortcut only applies to the 'any' rule")


class Decision(NamedTuple):
    """One crop's decision with its explanation.

    label:        positive or not.
    rank:         number of negatives nearer than the nearest positive, capped at K
                  (any-top-K label is ``rank < K``).
    ids:          (K,) stable ids of the neighbours, nearest first (-1 where invalid).
    index:        (K,) index of each neighbour within its own set (positives or store).
    is_positive:  (K,) whether each neighbour is a positive exemplar.
    distances:    (K,) d of each neighbour (+inf where invalid), float64.
    valid:        (K,) False when fewer than K candidates exist (or, in shortcut mode, were
                  solved).
    num_solves:   Sinkhorn solves done (padding excluded).
    exact:        every solve's marginal error was within the search slack, so the answer
                  equals brute force.
    """

    label: bool
    rank: int
    ids: np.ndarray
    index: np.ndarray
    is_positive: np.ndarray
    distances: np.ndarray
    valid: np.ndarray
    num_solves: int
    exact: bool


# -- the search --------------------------------------------------------------------------------


class _Pool:
    """Positives and negatives seen as one candidate list: keys 0..Np-1, then Np..Np+M-1."""

    def __init__(self, positives: ArraySource, negatives: DescriptorSource):
        self.pos, self.neg = positives, negatives
        self.np = len(positives)
        self.size = self.np + len(negatives)

    def spatial(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        is_pos = keys < self.np
        z = np.empty((len(keys), self.neg.num_patches, self.neg.dim), np.float32)
        w = np.empty((len(keys), self.neg.num_patches), np.float32)
        if is_pos.any():
            z[is_pos] = self.pos.spatial(keys[is_pos])
            w[is_pos] = self.pos.weights(keys[is_pos])
        if (~is_pos).any():
            nk = keys[~is_pos] - self.np
            z[~is_pos] = self.neg.spatial(nk)
            w[~is_pos] = source_weights(self.neg, nk)
        return z, w

    def ids(self, keys: np.ndarray) -> np.ndarray:
        out = np.full(len(keys), -1, np.int64)
        ok = keys >= 0
        pos = ok & (keys < self.np)
        out[pos] = self.pos.ids[keys[pos]]
        negk = ok & ~pos
        out[negk] = np.asarray(self.neg.ids)[keys[negk] - self.np]
        return out


class _TopK:
    """The K best (distance, key) pairs so far, ordered by distance then key."""

    def __init__(self, k: int):
        self.k = k
        self.d = np.zeros(0)
        self.key = np.zeros(0, np.int64)

    def add(self, d: np.ndarray, key: np.ndarray) -> None:
        d = np.concatenate([self.d, d])
        key = np.concatenate([self.key, key])
        order = np.lexsort((key, d))[: self.k]
        self.d, self.key = d[order], key[order]

    @property
    def threshold(self) -> float:
        return float(self.d[-1]) if len(self.d) == self.k else np.inf


class ChunkSolver:
    """Fixed-size chunked transports of one query against candidate sets; counts solves."""

    def __init__(self, qz, qw, config: SearchConfig):
        self.config = config
        self.qz = jnp.asarray(qz, jnp.float32)
        self.qw = jnp.asarray(qw, jnp.float32)
        self.solves = 0
        self.max_error = 0.0

    @staticmethod
    def _pad(z, w, size):
        pad = (-len(z)) % size
        if pad:
            z = np.concatenate([z, np.repeat(z[-1:], pad, 0)])
            w = np.concatenate([w, np.repeat(w[-1:], pad, 0)])
        return z, w

    def bounds(self, z, w, iterations: int = 0) -> np.ndarray:
        """Lower bounds B on d_ot such that ``B - slack`` bounds every plan within ``slack``
        marginal error (float64). ``iterations`` > 0 adds the Sinkhorn dual (padded to
        ``config.chunk``); 0 the c-transform bounds only (padded to ``config.block``)."""
        n, c = len(z), (self.config.chunk if iterations else self.config.block)
        z, w = self._pad(z, w, c)
        slack = self.config.slack
        out = [np.asarray(bound_one_to_many(self.qz, self.qw, z[s : s + c], w[s : s + c], slack,
                                            iterations, self.config.bound_epsilon))
               for s in range(0, len(z), c)]
        return np.concatenate(out)[:n].astype(np.float64) + slack

    def solve(self, z, w) -> np.ndarray:
        """d_ot for up to ``config.chunk`` candidates (one compiled call)."""
        n = len(z)
        z, w = self._pad(z, w, self.config.chunk)
        r = transport_one_to_many(self.qz, self.qw, z, w, config=self.config.sinkhorn)
        self.solves += n
        self.max_error = max(self.max_error, float(np.max(np.asarray(r.marginal_error)[:n])))
        return np.asarray(r.cost, np.float64)[:n]


def _check_query(qg, qz, qw, pool: _Pool, k: int):
    qg = np.asarray(qg, np.float32)
    qz = np.asarray(qz, np.float32)
    d = pool.neg.dim
    if qg.shape != (d,):
        raise InputError(f"query global descriptor must have shape ({d},), got {qg.shape}")
    if qz.ndim != 2 or qz.shape[1] != d:
        raise InputError(f"query spatial descriptors must be (P, {d}), got {qz.shape}")
    if not (np.isfinite(qg).all() and np.isfinite(qz).all()):
        raise InputError("query descriptors contain NaN or inf")
    qw = np.ones(qz.shape[0], np.float32) if qw is None else np.asarray(qw, np.float32)
    if qw.shape != qz.shape[:1] or (qw < 0).any() or not qw.sum() > 0:
        raise InputError(
            f"query weights must be ({qz.shape[0]},), non-negative, not all zero; got {qw.shape}"
        )
    if not isinstance(k, (int, np.integer)) or k < 1:
        raise InputError(f"K must be a positive integer, got {k!r}")
    return qg, qz, qw


def _check_sets(positives, negatives) -> _Pool:
    if not isinstance(positives, ArraySource):
        raise InputError(f"positives must be an ArraySource, got {type(positives).__name__}")
    if positives.dim != negatives.dim or (
        len(positives) and positives.num_patches != negatives.num_patches
    ):
        raise MismatchError(
            f"positives (D={positives.dim}, P={positives.num_patches}) and negatives "
            f"(D={negatives.dim}, P={negatives.num_patches}) come from different featurizers"
        )
    return _Pool(positives, negatives)


def _exclusion_mask(pool: _Pool, exclude) -> np.ndarray:
    """True for pool keys that are not candidates (store indices the user removed)."""
    mask = np.zeros(pool.size, bool)
    if exclude is not None:
        ex = np.asarray(exclude, np.int64).reshape(-1)
        if len(ex) and (ex.min() < 0 or ex.max() >= len(pool.neg)):
            raise InputError(f"exclude holds store indices outside [0, {len(pool.neg)})")
        mask[pool.np + ex] = True
    return mask


def _decision(pool: _Pool, top: _TopK, k: int, rule: str, solver: ChunkSolver, slack: float,
              rank: int | None = None) -> Decision:
    n = len(top.d)
    key = np.full(k, -1, np.int64)
    key[:n] = top.key
    dist = np.full(k, np.inf)
    dist[:n] = top.d
    valid = np.arange(k) < n
    is_pos = valid & (key < pool.np)
    index = np.where(is_pos, key, key - pool.np)
    index[~valid] = -1
    if rank is None:
        first = np.flatnonzero(is_pos)
        rank = int(first[0]) if len(first) else k
    label = rank < k if rule == "any" else bool(is_pos.sum() * 2 > k)
    return Decision(bool(label), int(min(rank, k)), pool.ids(key), index, is_pos, dist, valid,
                    int(solver.solves), bool(solver.max_error <= slack))


def _run(pool, s, excluded, allowed, top: _TopK, solver: ChunkSolver, config: SearchConfig,
         stop, threshold=None):
    """Visit candidates by decreasing s, prune by bounds, solve in chunks.

    ``threshold()`` gives the distance a candidate must reach (default: the K-th best);
    ``stop()`` ends the search early (shortcut). Candidates with s <= 0 have d = 0 exactly: the
    k lowest keys among them enter ``top`` without a solve.
    """
    threshold = threshold or (lambda: top.threshold)
    cand = ~excluded if allowed is None else (~excluded & allowed)
    positive_s = cand & (s > 0)
    pool_s = np.where(positive_s, s, -np.inf)
    remaining = int(positive_s.sum())
    take = config.block * 4
    slack = config.slack
    while remaining > 0 and not (stop and stop()):
        n = min(take, remaining)
        sel = np.argpartition(-pool_s, n - 1)[:n] if n < len(pool_s) else np.arange(len(pool_s))
        sel = sel[np.isfinite(pool_s[sel])]
        sel = sel[np.lexsort((sel, -pool_s[sel]))]
        pool_s[sel] = -np.inf
        remaining -= len(sel)
        take *= 4
        finished = False
        for b in range(0, len(sel), config.block):
            keys = sel[b : b + config.block]
            sk = s[keys].astype(np.float64)
            if not could_beat(-sk[0], threshold(), slack) or (stop and stop()):
                finished = True
                break
            keep = could_beat(-sk, threshold(), slack)
            keys, sk = keys[keep], sk[keep]
            z, w = pool.spatial(keys)
            bound = sk * solver.bounds(z, w)
            tight = np.full(len(keys), config.bound_iterations == 0)
            c = 0
            while c < len(keys) and not (stop and stop()):
                # Sorted by bound, so the candidates that can still win are a prefix.
                order = c + np.lexsort((keys[c:], bound[c:]))
                for x in (keys, sk, bound, z, w, tight):
                    x[c:] = x[order]
                live = int(np.count_nonzero(could_beat(bound[c:], threshold(), slack)))  # a sorted prefix
                if live == 0:
                    break
                head = c + np.flatnonzero(~tight[c : c + min(live, config.chunk)])
                if len(head):  # tighten before solving, then re-sort
                    more = sk[head] * solver.bounds(z[head], w[head], config.bound_iterations)
                    bound[head] = np.maximum(bound[head], more)
                    tight[head] = True
                    continue
                stop_at = c + min(live, config.chunk)
                cost = solver.solve(z[c:stop_at], w[c:stop_at])
                top.add(sk[c:stop_at] * cost, keys[c:stop_at])
                c = stop_at
        if finished:
            break
    zero = np.flatnonzero(cand & (s <= 0))
    if len(zero) and 0.0 <= threshold() and not (stop and stop()):
        top.add(np.zeros(min(len(zero), top.k)), zero[: top.k])


def _classify_one(qg, qz, qw, s, pool, excluded, k, config: SearchConfig) -> Decision:
    if not config.shortcut:
        top, solver = _TopK(k), ChunkSolver(qz, qw, config)
        _run(pool, s, excluded, None, top, solver, config, stop=None)
        return _decision(pool, top, k, config.rule, solver, config.slack)
    is_pos = np.arange(pool.size) < pool.np
    # Nearest positive first (exact), then count negatives strictly nearer than it.
    top = _TopK(1)
    solver = ChunkSolver(qz, qw, config)
    _run(pool, s, excluded, is_pos, top, solver, config, stop=None)
    best_pos = top.threshold
    nearer = _TopK(k)
    _run(pool, s, excluded, ~is_pos, nearer, solver, config,
         stop=lambda: len(nearer.d) >= k and nearer.d[-1] < best_pos,
         threshold=lambda: min(best_pos, nearer.threshold))
    rank = int(np.sum(nearer.d < best_pos))
    merged = _TopK(k)
    merged.add(nearer.d, nearer.key)
    merged.add(top.d, top.key)
    return _decision(pool, merged, k, "any", solver, config.slack, rank=rank)


def classify(
    query_glb: Float[np.ndarray, " D"],
    query_spatial: Float[np.ndarray, "P D"],
    positives: ArraySource,
    negatives: DescriptorSource,
    k: int,
    config: SearchConfig = SearchConfig(),
    query_weights: Float[np.ndarray, " P"] | None = None,
    exclude: Int[np.ndarray, " n"] | None = None,
) -> Decision:
    """Any-top-K decision for one crop, exact over all positives and negatives (section 5.1).

    positives: in-memory exemplars (appending to them takes effect on the next call).
    negatives: any DescriptorSource (in memory or the on-disk store), same D and P.
    exclude:   store indices of negatives the user removed; honoured without rebuilding.
    Raises InputError on bad shapes, NaN, K < 1; MismatchError when the sets disagree.
    """
    pool = _check_sets(positives, negatives)
    qg, qz, qw = _check_query(query_glb, query_spatial, query_weights, pool, k)
    s = _pool_scores(qg[None], pool, config)[0]
    return _classify_one(qg, qz, qw, s, pool, _exclusion_mask(pool, exclude), k, config)


def _pool_scores(qg, pool: _Pool, config: SearchConfig) -> np.ndarray:
    sp = appearance_scores(qg, pool.pos, config.global_chunk) if pool.np else np.zeros((len(qg), 0))
    sn = appearance_scores(qg, pool.neg, config.global_chunk)
    return np.concatenate([sp, sn], axis=1).astype(np.float32)


class BatchDecision(NamedTuple):
    """Decisions of Q crops, stacked: the fields of :class:`Decision` with a leading Q axis.

    Rows whose ``query_valid`` was False are negative with no neighbours and no solves.
    """

    label: np.ndarray
    rank: np.ndarray
    ids: np.ndarray
    index: np.ndarray
    is_positive: np.ndarray
    distances: np.ndarray
    valid: np.ndarray
    num_solves: np.ndarray
    exact: np.ndarray


def classify_batch(
    query_glb: Float[np.ndarray, "Q D"],
    query_spatial: Float[np.ndarray, "Q P D"],
    positives: ArraySource,
    negatives: DescriptorSource,
    k: int,
    config: SearchConfig = SearchConfig(),
    query_weights: Float[np.ndarray, "Q P"] | None = None,
    query_valid: Bool[np.ndarray, " Q"] | None = None,
    exclude: Int[np.ndarray, " n"] | None = None,
) -> BatchDecision:
    """:func:`classify` for Q crops (mask proposals), sharing one global-stage pass.

    query_valid marks padded proposals (skipped). Each query's search is exact on its own.
    """
    pool = _check_sets(positives, negatives)
    qg_all = np.asarray(query_glb, np.float32)
    qz_all = np.asarray(query_spatial, np.float32)
    if qg_all.ndim != 2 or qz_all.ndim != 3 or qz_all.shape[0] != qg_all.shape[0]:
        raise InputError(
            f"queries must be (Q, D) global and (Q, P, D) spatial, got {qg_all.shape} and "
            f"{qz_all.shape}"
        )
    q = qg_all.shape[0]
    valid = np.ones(q, bool) if query_valid is None else np.asarray(query_valid, bool)
    excluded = _exclusion_mask(pool, exclude)
    checked = [
        _check_query(qg_all[i], qz_all[i], None if query_weights is None else query_weights[i],
                     pool, k) for i in range(q) if valid[i]
    ]
    s_all = _pool_scores(qg_all[valid], pool, config) if valid.any() else None
    empty = Decision(False, k, np.full(k, -1, np.int64), np.full(k, -1, np.int64),
                     np.zeros(k, bool), np.full(k, np.inf), np.zeros(k, bool), 0, True)
    out, j = [], 0
    for i in range(q):
        if not valid[i]:
            out.append(empty)
            continue
        qg, qz, qw = checked[j]
        out.append(_classify_one(qg, qz, qw, s_all[j], pool, excluded, k, config))
        j += 1
    return BatchDecision(*(np.stack([np.asarray(getattr(d, f)) for d in out])
                           for f in Decision._fields))


def brute_force(
    query_glb, query_spatial, positives: ArraySource, negatives: DescriptorSource, k: int,
    config: SearchConfig = SearchConfig(), query_weights=None, exclude=None,
) -> Decision:
    """Reference decision: every candidate is solved (same solver, same chunk size).

    ``d = max(0, g·g') · d_ot`` exactly as the search computes it. Same arguments and result as
    :func:`classify`; ``num_solves`` is the number of candidates.
    """
    pool = _check_sets(positives, negatives)
    qg, qz, qw = _check_query(query_glb, query_spatial, query_weights, pool, k)
    s = _pool_scores(qg[None], pool, config)[0].astype(np.float64)
    excluded = _exclusion_mask(pool, exclude)
    solver = ChunkSolver(qz, qw, config)
    keys = np.flatnonzero(~excluded)
    d = np.zeros(len(keys))
    for c in range(0, len(keys), config.chunk):
        part = keys[c : c + config.chunk]
        z, w = pool.spatial(part)
        d[c : c + config.chunk] = np.maximum(s[part], 0.0) * solver.solve(z, w)
    top = _TopK(k)
    top.add(d, keys)
    return _decision(pool, top, k, config.rule, solver, config.slack)


# -- choosing K --------------------------------------------------------------------------------


class KCurve(NamedTuple):
    """Cross-validated any-top-K accuracy over candidate Ks.

    best_k:            the K of highest balanced accuracy (smallest such K on ties).
    ks:                (n,) the Ks tried.
    accuracy:          (n,) balanced accuracy (mean of the two below).
    positive_accuracy: (n,) leave-one-out recall on the positives.
    negative_accuracy: (n,) specificity on the held-out negatives.
    """

    best_k: int
    ks: np.ndarray
    accuracy: np.ndarray
    positive_accuracy: np.ndarray
    negative_accuracy: np.ndarray


def choose_k(
    positives: ArraySource,
    negatives: DescriptorSource,
    ks: Sequence[int],
    config: SearchConfig = SearchConfig(),
    num_negatives: int = 100,
    seed: int = 0,
    exclude=None,
) -> KCurve:
    """K by cross-validation inside (D_pos, D_neg) (paper section 5.1).

    Each positive is classified against the other positives and all negatives
    (leave-one-out); ``num_negatives`` negatives drawn with ``seed`` are classified against all
    positives and the other negatives. One shortcut search at K = max(ks) per held-out image
    gives its rank (negatives nearer than its nearest positive), which decides every K at once.
    Needs at least two positives.
    """
    ks = np.asarray(sorted(set(int(x) for x in ks)), np.int64)
    if len(ks) == 0 or ks[0] < 1:
        raise InputError(f"ks must be positive integers, got {list(ks)}")
    if len(positives) < 2:
        raise InputError("choose_k needs at least two positives for leave-one-out")
    kmax = int(ks[-1])
    cfg = dataclasses.replace(config, shortcut=True, rule="any")
    excluded = set(np.asarray(exclude, np.int64).reshape(-1).tolist()) if exclude is not None else set()
    pos_ranks = []
    all_pos = np.arange(len(positives))
    for i in range(len(positives)):
        rest = all_pos[all_pos != i]
        others = ArraySource(positives.global_chunk(0, len(positives))[rest],
                             positives.spatial(rest), positives.ids[rest], positives.weights(rest))
        dec = classify(positives.global_chunk(i, i + 1)[0], positives.spatial([i])[0], others,
                       negatives, kmax, cfg, positives.weights([i])[0],
                       exclude=np.asarray(sorted(excluded), np.int64))
        pos_ranks.append(dec.rank)
    candidates = np.setdiff1d(np.arange(len(negatives)), np.fromiter(excluded, np.int64))
    rng = np.random.default_rng(seed)
    held = rng.choice(candidates, size=min(num_negatives, len(candidates)), replace=False)
    neg_ranks = []
    for i in held:
        i = int(i)
        dec = classify(negatives.global_chunk(i, i + 1)[0], negatives.spatial(np.array([i]))[0],
                       positives, negatives, kmax, cfg,
                       source_weights(negatives, np.array([i]))[0],
                       exclude=np.asarray(sorted(excluded | {i}), np.int64))
        neg_ranks.append(dec.rank)
    pos_ranks, neg_ranks = np.asarray(pos_ranks), np.asarray(neg_ranks)
    tpr = (pos_ranks[None, :] < ks[:, None]).mean(1)
    tnr = (neg_ranks[None, :] >= ks[:, None]).mean(1) if len(neg_ranks) else np.ones(len(ks))
    acc = (tpr + tnr) / 2
    return KCurve(int(ks[int(np.argmax(acc))]), ks, acc, tpr, tnr)
