"""Recognition: OT distance, exact any-top-K against a large negative set, negative mining and
negative-set statistics (paper sections 3, 4 and 5.1; docs/design.md, "The math").

- ``distance``: ``d_ac``, ``d_ot`` (ott-jax Sinkhorn), ``distance.distance`` (d), lower bounds,
  batched forms. (The function ``distance`` is not re-exported here: it would shadow the module.)
- ``source``: the :class:`DescriptorSource` protocol and the in-memory :class:`ArraySource`.
- ``topk``: :func:`classify`, :func:`classify_batch`, :func:`brute_force`, :func:`choose_k`,
  the chunked global top-k.
- ``mining``: negatives nearer to the positives than their median pairwise distance.
- ``stats``: running sums giving ``c_mean`` and ``c_A`` exactly.
- ``store``: the on-disk negative store (implements ``DescriptorSource``).
"""

from vimex_jax.recognition.distance import (
    DistanceResult,
    OTResult,
    SinkhornConfig,
    d_ac,
    d_ot,
    distance_bound,
    pairwise_distances,
    transport_bound,
)
from vimex_jax.recognition.mining import MinedNegatives, mine_negatives, positive_threshold
from vimex_jax.recognition.source import ArraySource, DescriptorSource
from vimex_jax.recognition.stats import NegativeStats, accumulate, c_mean, c_part, m_bar, merge
from vimex_jax.recognition.topk import (
    BatchDecision,
    Decision,
    KCurve,
    SearchConfig,
    appearance_scores,
    brute_force,
    choose_k,
    classify,
    classify_batch,
    global_topk_arrays,
)

__all__ = [
    "ArraySource", "BatchDecision", "Decision", "DescriptorSource", "DistanceResult", "KCurve",
    "MinedNegatives", "NegativeStats", "OTResult", "SearchConfig", "SinkhornConfig", "accumulate",
    "appearance_scores", "brute_force", "c_mean", "c_part", "choose_k", "classify",
    "classify_batch", "d_ac", "d_ot", "distance_bound", "global_topk_arrays",
    "m_bar", "merge", "mine_negatives", "pairwise_distances", "positive_threshold",
    "transport_bound",
]
