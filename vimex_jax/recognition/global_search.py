"""Global stage of recognition: inner products of query global descriptors against a store.

Three entry points, all exact (no approximate index):

- :func:`appearance_scores`: every score ``g_q · g_m`` (Q, M) on the host, chunk by chunk
  (what :func:`vimex_jax.recognition.topk.classify` needs: it visits candidates by decreasing
  score and bounds them by ``-max(0, s)``).
- :func:`global_topk`: the exact top-k rows per query on the host (BLAS matmul per block).
- :func:`global_topk_arrays`: the same top-k under ``jit`` for a device-resident database.

Both top-k forms are blocked matmuls that never sort over M. The host form keeps a running
top-k: the first block gives every query its k-th best score, and later blocks only pass on
the (few) scores strictly above it. The jit form takes each block's top-k among the rows of
its k best groups of consecutive rows (one cheap reduction, then ``lax.top_k`` over k·group
scores instead of the block) and merges the blocks' lists once; its default block is as
large as 256 MiB of scores allow, since XLA:CPU runs one large matmul faster than a loop of
small ones.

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


# -- device path -------------------------------------------------------------------------------
#
# Blocks of ``chunk`` rows: one matmul gives a block's (chunk, Q) scores, their maxima over
# groups of ``group`` consecutive rows are taken, and the block's top-k rows are found among
# the rows of its k best groups. Only k·group scores per query reach ``lax.top_k``, whose
# XLA:CPU form costs tens of nanoseconds per element at k = 100 (more than the matmul does
# per score), not the whole block.


def _block_top(s, base, c, group, skip=0):
    """The c best of block scores ``s`` (n, Q), n a multiple of ``group``, leaving out the
    block's first ``skip`` rows (fewer than ``group``): (values, row indices ``base + j``) as
    (Q, c), best first, equal values in row order.

    Groups are runs of ``group`` rows; a row outside the c groups of largest maximum has c
    rows before it (larger, or equal and in an earlier group), so the c best lie among those
    groups' rows. The group maxima are taken in the matmul's own (rows, queries) layout, so
    only they are transposed, not the block. Only group 0 and the gathered scores are masked
    for ``skip`` (masking the whole block costs as much as its matmul on XLA:CPU).
    """
    n, nq = s.shape
    ng = n // group
    sg = s.reshape(ng, group, nq)
    gmax = sg.max(1).T  # (Q, groups)
    if skip:
        first = jnp.where(jnp.arange(group)[:, None] >= skip, sg[0], -jnp.inf).max(0)
        gmax = gmax.at[:, 0].set(first)
    _, gi = jax.lax.top_k(gmax, min(c, ng))
    gi = jnp.sort(gi, axis=1)  # the gathered scores then lie in row order, so ties keep it
    cs = sg[gi, :, jnp.arange(nq)[:, None]].reshape(nq, -1)  # (Q, c·group)
    rows = (gi[:, :, None] * group + jnp.arange(group, dtype=jnp.int32)).reshape(nq, -1)
    if skip:
        cs = jnp.where(rows >= skip, cs, -jnp.inf)
    vs, vi = jax.lax.top_k(cs, c)
    return vs, base + jnp.take_along_axis(rows, vi, 1)


def _block_scores(q, blk):
    """(n, Q) float32 scores of a block: XLA:CPU multiplies (n, D) x (D, Q) faster than the
    transposed form, and transposing the block's scores would cost a quarter of the matmul."""
    blk = blk.astype(jnp.float32)
    return jax.lax.dot_general(blk, q, (((1,), (1,)), ((), ())), preferred_element_type=jnp.float32)


def _scan_top(q, rows, k, chunk, group):
    """Exact top-k of ``q @ rows.T`` (values, int32 indices), best first, ties by index.

    Whole blocks need no mask (masking a block's scores before the selection costs as much as
    its matmul on XLA:CPU); the rows past the last whole block form a block that ends at the
    last row and overlaps its predecessor by fewer than ``group`` rows, which are skipped.
    """
    nq = q.shape[0]
    m = rows.shape[0]
    full, tail = divmod(m, chunk)
    vs, vi = [], []
    if full:
        def step(_, b):
            blk = jax.lax.dynamic_slice_in_dim(rows, b * chunk, chunk)
            return None, _block_top(_block_scores(q, blk), b * chunk, min(k, chunk), group)

        _, (s, i) = jax.lax.scan(step, None, jnp.arange(full, dtype=jnp.int32))
        vs += [s.transpose(1, 0, 2).reshape(nq, -1)]
        vi += [i.transpose(1, 0, 2).reshape(nq, -1)]
    if tail:
        n = -(-tail // group) * group
        start = max(m - n, 0)
        blk = rows[start:]
        if blk.shape[0] < n:
            blk = jnp.pad(blk, ((0, n - blk.shape[0]), (0, 0)))
        sc = _block_scores(q, blk)
        if start + n > m:  # zero rows padding a database under `group` rows would score 0
            sc = jnp.where(jnp.arange(n)[:, None] < m, sc, -jnp.inf)
        s, i = _block_top(sc, start, min(k, n), group, skip=full * chunk - start)
        vs += [s]
        vi += [i]
    # Blocks in row order, each best first with ties by row: top_k keeps equal values in
    # position order, which is then row order.
    vs, vi = jnp.concatenate(vs, 1), jnp.concatenate(vi, 1)
    s, t = jax.lax.top_k(vs, min(k, vs.shape[1]))
    i = jnp.take_along_axis(vi, t, 1)
    if s.shape[1] < k:  # k > M
        s = jnp.pad(s, ((0, 0), (0, k - s.shape[1])), constant_values=-jnp.inf)
        i = jnp.pad(i, ((0, 0), (0, k - i.shape[1])))
    return s, jnp.where(jnp.isfinite(s), i, -1)


_SCORE_BLOCK = 1 << 26  # float32 scores per block by default (256 MiB)


def _layout(m: int, nq: int, chunk: int | None, group: int) -> int:
    """Rows per block: a multiple of ``group``, at most m (rounded down, so that the rows left
    over form a tail of fewer than ``group`` rows, not a padded block). XLA:CPU runs one large
    matmul faster than a loop of small ones, so the default block is large."""
    chunk = chunk or _SCORE_BLOCK // max(nq, 1)
    return max(group, min(chunk, m) // group * group)


@functools.partial(jax.jit, static_argnames=("k", "chunk", "group"))
def global_topk_arrays(
    query_glb: Float[Array, "Q D"], db: Float[Array, "M D"], k: int, chunk: int | None = None,
    group: int = 16,
) -> tuple[Float[Array, "Q k"], Int[Array, "Q k"]]:
    """:func:`global_topk` under ``jit`` for a device-resident (M, D) database (float32,
    float16 or bfloat16; scored in float32).

    ``chunk`` rows per block (default: as many as keep the (Q, chunk) float32 scores within
    256 MiB, the whole database for 64 queries and up to 10⁶ rows), ``group`` rows per group
    maximum. Returns (scores, int32 indices), best first, ties by index; -inf and -1 past the
    database.
    """
    q = jnp.asarray(query_glb, jnp.float32)
    if q.ndim != 2 or db.ndim != 2 or q.shape[1] != db.shape[1]:
        raise InputError(f"query_glb must be (Q, D) and db (M, D), got {q.shape} and {db.shape}")
    for name, v in (("k", k), ("group", group), ("chunk", 1 if chunk is None else chunk)):
        if not isinstance(v, (int, np.integer)) or v < 1:
            raise InputError(f"{name} must be a positive integer, got {v!r}")
    m = db.shape[0]
    chunk = _layout(m, q.shape[0], chunk, group)
    return _scan_top(q, db, k, chunk, group)
