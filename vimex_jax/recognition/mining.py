"""Negative mining: negatives too close to the positives, for the user to review (section 4).

The threshold is the median d over all pairs of distinct positives. Every negative whose
nearest-positive distance is below it is marked; the user keeps it, moves it to the positives
(``ArraySource.append``) or removes it (``exclude=`` of :func:`~vimex_jax.recognition.topk.classify`).

The nearest positive of each negative is found exactly with the same bounds as the any-top-K
search, run the other way round: each positive is a query, and a negative needs solving only
when its bound against that positive is below the threshold and below its best distance so far.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from jaxtyping import Float, Int

from vimex_jax.errors import InputError
from vimex_jax.recognition.distance import pairwise_distances
from vimex_jax.recognition.source import ArraySource, DescriptorSource, source_weights
from vimex_jax.recognition.topk import SearchConfig, ChunkSolver, appearance_scores


class MinedNegatives(NamedTuple):
    """Negatives marked for review, nearest first.

    threshold:        median d over pairs of distinct positives.
    index:            (n,) store indices.
    ids:              (n,) stable image ids.
    distance:         (n,) d to the nearest positive (< threshold), float64.
    nearest_positive: (n,) index of that positive within the positives.
    num_solves:       Sinkhorn solves spent (positive pairs excluded).
    """

    threshold: float
    index: Int[np.ndarray, " n"]
    ids: Int[np.ndarray, " n"]
    distance: Float[np.ndarray, " n"]
    nearest_positive: Int[np.ndarray, " n"]
    num_solves: int


def positive_threshold(positives: ArraySource, config: SearchConfig = SearchConfig()) -> float:
    """Median d over all pairs (i < j) of positives; needs at least two positives."""
    if len(positives) < 2:
        raise InputError("negative mining needs at least two positives")
    idx = np.arange(len(positives))
    d = pairwise_distances(positives.global_chunk(0, len(positives)), positives.spatial(idx),
                           positives.weights(idx), config.sinkhorn, config.chunk)
    iu = np.triu_indices(len(positives), 1)
    return float(np.median(d[iu]))


def mine_negatives(
    positives: ArraySource,
    negatives: DescriptorSource,
    config: SearchConfig = SearchConfig(),
    exclude: Int[np.ndarray, " n"] | None = None,
    threshold: float | None = None,
) -> MinedNegatives:
    """Negatives whose nearest-positive d is below the positives' median pairwise d.

    threshold overrides the median (e.g. to re-run with a stricter cut). Exact: a negative is
    skipped only when its bound against a positive exceeds both the threshold and its best
    distance so far by more than ``config.slack``.
    """
    thr = positive_threshold(positives, config) if threshold is None else float(threshold)
    m = len(negatives)
    excluded = np.zeros(m, bool)
    if exclude is not None and len(exclude):
        excluded[np.asarray(exclude, np.int64)] = True
    best = np.full(m, np.inf)
    best_pos = np.full(m, -1, np.int64)
    s_all = appearance_scores(positives.global_chunk(0, len(positives)), negatives,
                              config.global_chunk).astype(np.float64)
    solves = 0
    for p in range(len(positives)):
        s = s_all[p]
        # d = 0 exactly when s <= 0: no solve.
        zero = ~excluded & (s <= 0) & (best > 0)
        best[zero], best_pos[zero] = 0.0, p
        live = np.flatnonzero(~excluded & (s > 0) & (-s - config.slack < np.minimum(thr, best)))
        solver = ChunkSolver(positives.spatial([p])[0], positives.weights([p])[0], config)
        for b in range(0, len(live), config.block):
            keys = live[b : b + config.block]
            z = np.asarray(negatives.spatial(keys), np.float32)
            w = source_weights(negatives, keys)
            bound = s[keys] * solver.bounds(z, w)
            keep = bound - config.slack < np.minimum(thr, best[keys])
            keys, z, w = keys[keep], z[keep], w[keep]
            for c in range(0, len(keys), config.chunk):
                k = keys[c : c + config.chunk]
                d = s[k] * solver.solve(z[c : c + config.chunk], w[c : c + config.chunk])
                better = d < best[k]
                best[k[better]] = d[better]
                best_pos[k[better]] = p
        solves += solver.solves
    marked = np.flatnonzero(~excluded & (best < thr))
    marked = marked[np.lexsort((marked, best[marked]))]
    return MinedNegatives(thr, marked, np.asarray(negatives.ids)[marked], best[marked],
                          best_pos[marked], solves)
