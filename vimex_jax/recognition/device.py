"""Any-top-K recognition on the device, inside the compiled engine (paper section 5.1).

The host search (:mod:`vimex_jax.recognition.topk`) is exact over an on-disk store of any size.
Inside a compiled scene → grasps function the negatives must be on the device, so each object
carries: the global descriptors of *all* its store negatives, and the spatial descriptors of its
positives, its user-added negatives and a *working set* of hard store negatives (chosen when the
engine is built: the negatives nearest to the positives by appearance).

Both searches use the same bounds and the same pruning rule
(:mod:`~vimex_jax.recognition.bounds`): every candidate starts at its appearance bound
``d >= -max(0, g·g')``; the dual transport bound (:func:`~vimex_jax.recognition.bounds.
search_bound`) tightens it where it could matter; a candidate is solved with Sinkhorn only
while it :func:`~vimex_jax.recognition.bounds.could_beat` the threshold. Here the solves
are budgeted: positives first (lowest bound first, only while one could lower the best positive
distance), then negatives only while one could still change the decision (a crop is positive
iff fewer than K negatives are nearer than its nearest positive). ``exact`` says that no
negative whose bound could beat that threshold was left unsolved, so the label equals the
exhaustive search's; ``num_uncertain`` counts those left (grow the working set when > 0).

Shapes are fixed and padding is skipped with ``lax.cond`` inside ``lax.map``; under an outer
``vmap`` both sides of each ``cond`` run and the same values are selected.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from vimex_jax.errors import InputError
from vimex_jax.recognition.bounds import could_beat, search_bound
from vimex_jax.recognition.distance import SinkhornConfig, d_ot

# Kinds of neighbour in a decision's explanation.
POSITIVE = 0
USER_NEGATIVE = 1
STORE_NEGATIVE = 2
KIND_NAMES = {POSITIVE: "positive", USER_NEGATIVE: "user negative", STORE_NEGATIVE: "store negative"}


@dataclasses.dataclass(frozen=True)
class SearchBudget:
    """How much work one (crop, object) decision may do on the device (static).

    max_k:           neighbours reported per decision; every object's K must be <= it.
    working_set:     store negatives per object whose spatial descriptors live on the device.
    positive_solves, negative_solves: at most this many Sinkhorn solves per decision among the
                     positives and among the on-device negatives, lowest bound first; a solve
                     that cannot change the decision is skipped.
    bound_chunk:     candidates whose transport bound is computed together; chunks whose
                     appearance bound already rules them out are skipped.
    slack:           margin for Sinkhorn's marginal error in the pruning rule (``bounds.could_beat``).
    negatives_dtype: storage of the on-device negative descriptors ("float32", "bfloat16" or
                     "float16"); products accumulate in float32.
    sinkhorn:        the transport solver.
    """

    max_k: int = 8
    working_set: int = 32
    positive_solves: int = 4
    negative_solves: int = 4
    bound_chunk: int = 8
    slack: float = 1e-3
    negatives_dtype: str = "float32"
    sinkhorn: SinkhornConfig = SinkhornConfig(iterations=150, momentum=1.7)

    def __post_init__(self):
        for name in ("max_k", "working_set", "positive_solves", "negative_solves", "bound_chunk"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise InputError(f"SearchBudget.{name} must be a positive integer, got {value!r}")
        if self.negatives_dtype not in ("float32", "bfloat16", "float16"):
            raise InputError(f"SearchBudget.negatives_dtype must be float32, bfloat16 or float16, got "
                             f"{self.negatives_dtype!r}")
        if not self.slack >= 0:
            raise InputError(f"SearchBudget.slack must be >= 0, got {self.slack}")


class Candidates(NamedTuple):
    """A padded set of candidate images: glb (C, D), spatial (C, P, D), valid (C,)."""

    glb: Float[Array, "C D"]
    spatial: Float[Array, "C P D"]
    valid: Bool[Array, "C"]


class ObjectCandidates(NamedTuple):
    """What one object's decision reads (a pytree; add a leading (O,) axis for all objects).

    positives, user_negatives, working_set: the candidate sets with spatial descriptors.
    working_index: (W,) row in the concatenated store of each working-set negative.
    off_device:    (S,) store rows that are this object's negatives but not in its working set
                   (excluded rows removed): only their appearance bound is known.
    k:             the object's K; valid: the object exists (False for padding objects).
    """

    positives: Candidates
    user_negatives: Candidates
    working_set: Candidates
    working_index: Int[Array, "W"]
    off_device: Bool[Array, "S"]
    k: Int[Array, ""]
    valid: Bool[Array, ""]


class Recognition(NamedTuple):
    """Decisions of every (proposal, object) pair, (Q, O) unless stated (one pair: no axes).

    label:          any-top-K positive (False for padding slots and padding objects).
    rank:           negatives found nearer than the nearest positive, capped at K.
    best_positive:  d to the nearest positive (+inf when the object has none).
    exact:          no negative whose bound could beat ``best_positive`` was left unsolved
                    (neither off the device nor beyond the solve budget).
    num_uncertain:  how many such negatives there were (grow ``working_set`` when > 0); 0 when
                    the decision is settled anyway (K solved negatives beat every positive).
    marginal_error: the largest Sinkhorn marginal error of the pair's solves.
    solves:         Sinkhorn solves run for the pair (0 for padding; at most positive_solves +
                    negative_solves; those that could not change the decision are skipped).
    nn_distance:    (Q, O, Kmax) the nearest solved candidates' d, ascending (+inf padding).
    nn_kind:        (Q, O, Kmax) POSITIVE / USER_NEGATIVE / STORE_NEGATIVE.
    nn_index:       (Q, O, Kmax) index in its set (positive, user negative, or store row).
    nn_valid:       (Q, O, Kmax) a real neighbour among the object's first K.
    """

    label: Bool[Array, "Q O"]
    rank: Int[Array, "Q O"]
    best_positive: Float[Array, "Q O"]
    exact: Bool[Array, "Q O"]
    num_uncertain: Int[Array, "Q O"]
    marginal_error: Float[Array, "Q O"]
    solves: Int[Array, "Q O"]
    nn_distance: Float[Array, "Q O K"]
    nn_kind: Int[Array, "Q O K"]
    nn_index: Int[Array, "Q O K"]
    nn_valid: Bool[Array, "Q O K"]


def empty_decision(max_k: int) -> Recognition:
    """What a padding slot or padding object reports: no crop, nothing to explain."""
    return Recognition(jnp.zeros((), bool), jnp.int32(0), jnp.float32(jnp.inf), jnp.ones((), bool), jnp.int32(0),
                       jnp.float32(0.0), jnp.int32(0), jnp.full((max_k,), jnp.inf, jnp.float32),
                       jnp.full((max_k,), -1, jnp.int32), jnp.full((max_k,), -1, jnp.int32),
                       jnp.zeros((max_k,), bool))


class _Solved(NamedTuple):
    index: Int[Array, "n"]  # candidate solved (or skipped) at each step, lowest bound first
    distance: Float[Array, "n"]  # its d; +inf where skipped
    solved: Bool[Array, "C"]
    best: Float[Array, ""]
    marginal_error: Float[Array, ""]
    runs: Int[Array, ""]


def _tighten(budget: SearchBudget, qz, s, cands: Candidates, threshold) -> Float[Array, "C"]:
    """Bounds of the candidates against one crop (qz (P, D); s (C,) global products), tightened
    lazily: chunks of ``bound_chunk`` candidates, in order of their appearance bound, get the
    transport bound only while their lowest bound could beat ``threshold`` (the transport bound,
    one P x P x D matmul, costs about half a Sinkhorn solve). Invalid rows are +inf."""
    n = s.shape[0]
    c = min(budget.bound_chunk, n)
    chunks = -(-n // c)
    app = jnp.where(cands.valid, -jnp.maximum(s, 0.0), jnp.inf)
    order = jnp.argsort(app)
    # Pad the order to whole chunks by repeating the last (highest-bound) candidate.
    order = jnp.concatenate([order, jnp.full((chunks * c - n,), order[-1])])

    def chunk(i, bound):
        idx = jax.lax.dynamic_slice_in_dim(order, i * c, c)

        def tight(b):
            tb = jax.vmap(lambda zc: search_bound(qz, zc.astype(jnp.float32), budget.slack))(cands.spatial[idx])
            return b.at[idx].set(jnp.where(cands.valid[idx], jnp.maximum(s[idx], 0.0) * tb, jnp.inf))

        return jax.lax.cond(could_beat(app[idx[0]], threshold, budget.slack), tight, lambda b: b, bound)

    return jax.lax.fori_loop(0, chunks, chunk, app)


def _solve_in_order(budget: SearchBudget, qz, s, cands: Candidates, bound, n, best, k) -> _Solved:
    """Sinkhorn solves of the n lowest-bound candidates, skipping those that cannot matter.

    With ``k`` None (positives) a candidate is solved while it could beat the best distance so
    far (it could lower it); otherwise (negatives, ``best`` fixed) while it could beat ``best``
    and fewer than ``k`` solved negatives already do (then the label is settled). A skip is a
    real branch (``lax.cond``) unless an outer ``vmap`` batches it (then every budgeted solve
    runs and the skipped are masked).
    """
    neg_bound, idx = jax.lax.top_k(-bound, n)
    inf = jnp.float32(jnp.inf)

    def step(j, state):
        d, err, best_now, near, runs = state
        i = idx[j]
        need = jnp.isfinite(neg_bound[j]) & could_beat(-neg_bound[j], best_now, budget.slack)
        if k is not None:
            need &= near < k

        def solve(_):
            ot = d_ot(qz, cands.spatial[i].astype(jnp.float32), config=budget.sinkhorn)
            return jnp.maximum(s[i], 0.0) * ot.cost, ot.marginal_error

        dj, ej = jax.lax.cond(need, solve, lambda _: (inf, jnp.float32(0.0)), None)
        near = near + (dj < best).astype(jnp.int32)
        best_now = best_now if k is not None else jnp.minimum(best_now, dj)
        return d.at[j].set(dj), jnp.maximum(err, ej), best_now, near, runs + need.astype(jnp.int32)

    init = (jnp.full((n,), inf), jnp.float32(0.0), best, jnp.int32(0), jnp.int32(0))
    d, err, best_now, _, runs = jax.lax.fori_loop(0, n, step, init)
    solved = jnp.zeros(bound.shape, bool).at[idx].set(jnp.isfinite(d))
    return _Solved(idx, d, solved, best_now, err, runs)


def _concat(*sets: Candidates) -> Candidates:
    return Candidates(*(jnp.concatenate(parts) for parts in zip(*sets)))


def recognise_pair(budget: SearchBudget, qg, qz, s_store, obj: ObjectCandidates) -> Recognition:
    """Any-top-K decision of one crop against one object (section 5.1).

    qg (D,), qz (P, D): the crop's global and spatial descriptors; s_store (S,): its inner
    products with every store row; obj: the object's candidates. Returns one pair's
    :class:`Recognition` (no leading axes).
    """
    slack = budget.slack
    inf = jnp.float32(jnp.inf)
    k = obj.k

    pos = obj.positives
    s_pos = pos.glb.astype(jnp.float32) @ qg
    b_pos = _tighten(budget, qz, s_pos, pos, inf)
    n_pos = min(budget.positive_solves, b_pos.shape[0])
    p = _solve_in_order(budget, qz, s_pos, pos, b_pos, n_pos, inf, None)
    best = p.best
    has_pos = jnp.isfinite(best) & obj.valid

    neg = _concat(obj.user_negatives, obj.working_set)
    s_neg = neg.glb.astype(jnp.float32) @ qg
    # Without a positive the label is negative whatever the negatives: nothing to tighten or solve.
    threshold = jnp.where(has_pos, best, -inf)
    b_neg = _tighten(budget, qz, s_neg, neg, threshold)
    n_neg = min(budget.negative_solves, b_neg.shape[0])
    q = _solve_in_order(budget, qz, s_neg, neg, b_neg, n_neg, threshold, k)

    pos_unsure = jnp.sum(~p.solved & pos.valid & could_beat(b_pos, best, slack))
    near = jnp.sum(q.distance < best)
    neg_unsure = jnp.sum(~q.solved & neg.valid & could_beat(b_neg, best, slack))
    off_unsure = jnp.sum(obj.off_device & could_beat(-jnp.maximum(s_store, 0.0), best, slack))
    uncertain = (pos_unsure + neg_unsure + off_unsure).astype(jnp.int32)
    label = has_pos & (near < k)
    # K solved negatives nearer than the best positive settle the label whatever is unsolved
    # (unsolved positives could only lower `best`, i.e. make those negatives not nearer: the
    # positives count then matters too); so does having no positive at all.
    settled = ((near >= k) & (pos_unsure == 0)) | ~has_pos
    exact = settled | (uncertain == 0)
    uncertain = jnp.where(settled, 0, uncertain)

    kmax = budget.max_k
    n_un = obj.user_negatives.valid.shape[0]
    pad = max(0, kmax - n_pos - n_neg)
    cand_d = jnp.concatenate([p.distance, q.distance, jnp.full((pad,), inf)])
    cand_kind = jnp.concatenate([
        jnp.full((n_pos,), POSITIVE, jnp.int32),
        jnp.where(q.index < n_un, USER_NEGATIVE, STORE_NEGATIVE).astype(jnp.int32),
        jnp.full((pad,), -1, jnp.int32),
    ])
    ws_row = obj.working_index[jnp.clip(q.index - n_un, 0, obj.working_index.shape[0] - 1)]
    cand_index = jnp.concatenate([p.index, jnp.where(q.index < n_un, q.index, ws_row),
                                  jnp.full((pad,), -1, jnp.int32)])
    # Order by distance; ties: positives first, then by index (the host search's candidate order).
    order = jnp.lexsort((cand_index, cand_kind, cand_d))[:kmax]
    nn_d = cand_d[order]
    nn_valid = jnp.isfinite(nn_d) & (jnp.arange(kmax) < k)
    return Recognition(
        label=label, rank=jnp.minimum(near, k).astype(jnp.int32), best_positive=best, exact=exact,
        num_uncertain=uncertain, marginal_error=jnp.maximum(p.marginal_error, q.marginal_error),
        solves=p.runs + q.runs, nn_distance=jnp.where(nn_valid, nn_d, inf),
        nn_kind=jnp.where(nn_valid, cand_kind[order], -1), nn_index=jnp.where(nn_valid, cand_index[order], -1),
        nn_valid=nn_valid)


def recognise(budget: SearchBudget, objects: ObjectCandidates, store_glb, glb, spatial, valid) -> Recognition:
    """All (Q, O) decisions: glb (Q, D), spatial (Q, P, D), valid (Q,) the crops; objects with a
    leading (O,) axis; store_glb (S, D) every store row's global descriptor."""
    q_n, o_n = glb.shape[0], objects.valid.shape[0]
    s_store = glb @ store_glb.astype(jnp.float32).T  # (Q, S): the whole store in one matmul
    empty = empty_decision(budget.max_k)

    def one_pair(i):
        q, o = i // o_n, i % o_n
        obj = jax.tree.map(lambda x: x[o], objects)
        pair = functools.partial(recognise_pair, budget, glb[q], spatial[q], s_store[q], obj)
        return jax.lax.cond(valid[q] & objects.valid[o], pair, lambda: empty)

    # lax.map, not vmap, over the (proposal, object) pairs: each pair's skips stay real branches
    # (padding slots, settled decisions) and only one pair's cost tensors are alive at a time.
    out = jax.lax.map(one_pair, jnp.arange(q_n * o_n))
    return jax.tree.map(lambda x: x.reshape(q_n, o_n, *x.shape[1:]), out)
