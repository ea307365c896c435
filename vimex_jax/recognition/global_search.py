"""Global stage of recognition: inner products of query global descriptors against a store.

Three entry points, all exact (no approximate index):

- :func:`appearance_scores`: every score ``g_q · g_m`` (Q, M) on the host, chunk by chunk
  (what :func:`vimex_jax.recognition.topk.classify` needs: it visits candidates by decreasing
  score and bounds them by ``-max(0, s)``).
- :func:`global_topk`: the exact top-k rows per query on the host (BLAS matmul per block).
- :func:`global_topk_arrays`: the same top-k under ``jit`` for a device-resident database.

Both top-k forms are a blocked matmul with a running top-k: the first block gives every
query its k-th best score, and later blocks only pass on the (few) scores strictly above the
running k-th best, compacted into a small buffer and merged. A block whose candidates would
overflow the buffer falls back to a full top-k of that block, so the result never depends on
the buffer size. No sort over M is ever done.

Ties: neighbours are ordered by decreasing score, equal scores by increasing row index, so the
top-k is a deterministic set, equal to ``np.lexsort((index, -score))[:k]`` over all rows. A row
past the database (k > M) has score -inf and index -1.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from vimex_jax.errors import InputError


def _check(q, m: int, d: int, k) -> np.ndarray:
    q = np.asarray(q, np.float32)
    if q.ndim != 2 or q.shape[1] != d:
        raise InputError(f"query_glb must be (Q, {d}), got shape {q.shape}")
    if not np.isfinite(q).all():
        raise InputError("query_glb contains NaN or inf")
    if not isinstance(k, (int, np.integer)) or k < 1:
        raise InputError(f"k must be a positive integer, got {k!r}")
    return q


def _rows(db, start: int, stop: int) -> np.ndarray:
    if hasattr(db, "global_chunk"):
        return np.asarray(db.global_chunk(start, stop), np.float32)
    return np.asarray(db[start:stop], np.float32)


def appearance_scores(
    query_glb: Float[np.ndarray, "Q D"], source, chunk: int = 16384
) -> Float[np.ndarray, "Q M"]:
    """``g_q · g_m`` for every query and every image of ``source`` (float32, on the host).

    ``source`` is a DescriptorSource or an (M, D) array; rows are read ``chunk`` at a time
    (float16 storage is widened per chunk) and multiplied by BLAS.
    """
    q = np.asarray(query_glb, np.float32)
    m = len(source)
    out = np.empty((q.shape[0], m), np.float32)
    for start in range(0, m, chunk):
        stop = min(start + chunk, m)
        np.matmul(q, _rows(source, start, stop).T, out=out[:, start:stop])
    return out


def _merge(best_s, best_i, s, offset, k):
    """Running top-k (Q, k), best first, merged with block scores ``s`` laid out (n, Q).

    Only scores strictly above a query's running k-th best can enter (a later row loses every
    tie); when more than k do, only those at or above the block's own k-th best are kept.
    """
    mask = s > best_s[:, -1]
    counts = mask.sum(0)
    if counts.max() == 0:
        return best_s, best_i
    if counts.max() > k:
        kk = min(k, s.shape[0])
        mask &= s >= -np.partition(-s, kk - 1, axis=0)[kk - 1]
        counts = mask.sum(0)
    c, r = np.divmod(np.flatnonzero(mask), s.shape[1])  # ordered by block row, then query
    order = np.argsort(r, kind="stable")  # by query, then block row
    r, c = r[order], c[order]
    width = int(counts.max())
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(len(r)) - starts[r]
    cand_s = np.full((s.shape[1], width), -np.inf, np.float32)
    cand_i = np.full((s.shape[1], width), np.iinfo(np.int64).max, np.int64)
    cand_s[r, slot] = s[c, r]
    cand_i[r, slot] = offset + c
    all_s = np.concatenate([best_s, cand_s], axis=1)
    all_i = np.concatenate([best_i, cand_i], axis=1)
    # Best entries are ordered (score, index) and hold lower indices than the block's, which
    # are in increasing order: a stable sort on the score alone orders ties by index.
    order = np.argsort(-all_s, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(all_s, order, 1), np.take_along_axis(all_i, order, 1)


def global_topk(
    query_glb: Float[np.ndarray, "Q D"], db, k: int, chunk: int = 4096
) -> tuple[Float[np.ndarray, "Q k"], Int[np.ndarray, "Q k"]]:
    """Exact top-k inner products on the host: (scores float32, row indices int64), best first.

    ``db`` is an (M, D) array (float32/float16) or a DescriptorSource. Each block of ``chunk``
    rows costs one BLAS matmul (Q, D) x (D, chunk) and a comparison with the running k-th best.
    Raises InputError on a bad query shape, NaN or k < 1.
    """
    m = len(db)
    d = db.dim if hasattr(db, "global_chunk") else np.shape(db)[1]
    q = _check(query_glb, m, d, k)
    if chunk < 1:
        raise InputError(f"chunk must be >= 1, got {chunk}")
    best_s = np.full((q.shape[0], k), -np.inf, np.float32)
    best_i = np.full((q.shape[0], k), -1, np.int64)
    for start in range(0, m, chunk):
        # (rows, Q) keeps the large dimension first, which BLAS splits across threads.
        s = _rows(db, start, min(start + chunk, m)) @ q.T
        best_s, best_i = _merge(best_s, best_i, s, start, k)
    best_i[~np.isfinite(best_s)] = -1
    return best_s, best_i


@functools.partial(jax.jit, static_argnames=("k", "chunk", "buffer"))
def global_topk_arrays(
    query_glb: Float[Array, "Q D"], db: Float[Array, "M D"], k: int, chunk: int = 4096,
    buffer: int | None = None,
) -> tuple[Float[Array, "Q k"], Int[Array, "Q k"]]:
    """:func:`global_topk` under ``jit`` for a device-resident database (float32/16, bfloat16).

    A ``lax.scan`` over blocks of ``chunk`` rows: one matmul (float32 accumulation), then the
    scores above each query's running k-th best are compacted into ``buffer`` slots (default
    k) and merged by a top-k over k + buffer values; a block with more candidates than that
    (the first one, always) takes a full ``lax.top_k`` of the block instead. Returns (scores,
    int32 indices), best first, ties by index; -inf and -1 past the database.
    """
    m, d = db.shape
    chunk = min(chunk, m)
    buffer = min(buffer or k, chunk)
    nchunks = -(-m // chunk)
    dbp = jnp.pad(db, ((0, nchunks * chunk - m), (0, 0))).reshape(nchunks, chunk, d)
    q = query_glb.astype(jnp.float32)
    nq = q.shape[0]
    neg = -jnp.inf

    def merge(best_s, best_i, cs, ci):
        # Best entries hold lower indices than the block's and top_k keeps equal values in
        # position order, so ties stay ordered by index.
        ts, ti = jax.lax.top_k(jnp.concatenate([best_s, cs], 1), k)
        return ts, jnp.take_along_axis(jnp.concatenate([best_i, ci], 1), ti, 1)

    def full(best_s, best_i, s, idx):
        cs, ci = jax.lax.top_k(s, min(k, chunk))
        return merge(best_s, best_i, cs, idx[ci])

    def sparse(best_s, best_i, s, idx):
        mask = s > best_s[:, -1:]
        pos = jnp.where(mask, jnp.cumsum(mask, axis=1) - 1, buffer)
        rows = jnp.broadcast_to(jnp.arange(nq)[:, None], s.shape)
        cs = jnp.full((nq, buffer + 1), neg).at[rows, pos].set(s)[:, :buffer]
        ci = jnp.full((nq, buffer + 1), -1, jnp.int32).at[rows, pos].set(
            jnp.broadcast_to(idx, s.shape))[:, :buffer]
        return merge(best_s, best_i, cs, ci)

    def step(carry, inp):
        best_s, best_i = carry
        c, rows = inp
        s = jnp.matmul(q, rows.astype(jnp.float32).T)
        idx = c * chunk + jnp.arange(chunk, dtype=jnp.int32)
        s = jnp.where(idx[None, :] < m, s, neg)
        many = jnp.max(jnp.sum(s > best_s[:, -1:], axis=1)) > buffer
        return jax.lax.cond(many, full, sparse, best_s, best_i, s, idx), None

    init = (jnp.full((nq, k), neg), jnp.full((nq, k), -1, jnp.int32))
    (s, i), _ = jax.lax.scan(step, init, (jnp.arange(nchunks), dbp))
    return s, jnp.where(jnp.isfinite(s), i, -1)
