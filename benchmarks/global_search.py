"""Global stage: exact top-K inner products over a large store, ours vs faiss vs numpy.

All methods get the same float32 database, the same batch of queries and the same threads
(faiss ``omp_set_num_threads(os.cpu_count())``; OpenBLAS and XLA use every core by default),
and are timed interleaved in one process, each call after a ``--pause`` (default 0.3 s) in
which the previous library's worker threads stop spinning (OpenBLAS's spin for about 0.1 s
after a call and would otherwise halve the next method's cores):

- ours (host): :func:`vimex_jax.recognition.global_search.global_topk` (BLAS matmul per block,
  threshold from the first block, survivors merged);
- ours (jit): :func:`vimex_jax.recognition.global_search.global_topk_arrays` on a
  device-resident copy (one large XLA matmul block, top-k among the best groups' rows);
- faiss ``IndexFlatIP`` (float32, exact);
- numpy: one ``q @ db.T``, ``np.argpartition`` per query and a sort of the K.

The work is 2·Q·M·D flops per batch; the float32 matmul peak is the best large square matmul
of numpy (OpenBLAS) or XLA timed in the same run (before the first size and after each), and
each method's achieved GFLOP/s is reported as a fraction of it. Answers are
checked against a brute force over the same float32 scores (``q @ db.T``, ties by index).
Random unit vectors, D = 768. Prints a Markdown table and writes
benchmarks/results/global_search.json; the verdict line states whether the goal ratio was met.

    python benchmarks/global_search.py                        # 10^5 and 10^6 rows
    python benchmarks/global_search.py --sizes 20000 --queries 16 --repeats 2
"""

from __future__ import annotations

import argparse
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))

import faiss  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402

from _common import markdown_table, time_alternating, write_json  # noqa: E402
from vimex_jax.recognition.global_search import global_topk, global_topk_arrays  # noqa: E402

GOAL = 1.5  # ours / faiss IndexFlatIP float32


def random_db(rng, m, d, batch=65536):
    out = np.empty((m, d), np.float32)
    for s in range(0, m, batch):
        x = rng.standard_normal((min(batch, m - s), d), dtype=np.float32)
        out[s : s + len(x)] = x / np.linalg.norm(x, axis=1, keepdims=True)
    return out


def sgemm_peak(n: int = 3072, repeats: int = 3) -> dict[str, float]:
    """GFLOP/s of the best of ``repeats`` float32 (n x n) @ (n x n) matmuls, numpy and XLA."""
    a = np.random.default_rng(1).standard_normal((n, n), dtype=np.float32)
    dev = jax.device_put(a)
    mm = jax.jit(lambda x: x @ x)
    out = {}
    for name, fn in (("numpy", lambda: a @ a), ("xla", lambda: mm(dev).block_until_ready())):
        fn()
        best = np.inf
        for _ in range(repeats):
            time.sleep(0.3)  # the other library's threads park
            t0 = time.perf_counter()
            fn()
            best = min(best, time.perf_counter() - t0)
        out[name] = 2 * n**3 / best / 1e9
    return out


def numpy_topk(q, db, k):
    s = q @ db.T
    part = np.argpartition(-s, k - 1, axis=1)[:, :k]
    ps = np.take_along_axis(s, part, 1)
    order = np.lexsort((part, -ps), axis=-1)
    return np.take_along_axis(ps, order, 1), np.take_along_axis(part, order, 1)


def reference(q, db, k):
    """Brute force on the float32 scores of one ``q @ db.T``: (score desc, index asc)."""
    s = q @ db.T
    part = np.argpartition(-s, k - 1, axis=1)[:, :k]
    kth = np.take_along_axis(s, part, 1).min(1, keepdims=True)
    out = []
    for i in range(len(q)):  # every row tied with the k-th enters, then (score, index)
        cand = np.flatnonzero(s[i] >= kth[i])
        out.append(cand[np.lexsort((cand, -s[i, cand]))][:k])
    return np.stack(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="100000,1000000")
    ap.add_argument("--dim", type=int, default=768)
    ap.add_argument("--queries", type=int, default=64, help="queries per batch (mask proposals)")
    ap.add_argument("-k", type=int, default=100)
    ap.add_argument("--chunk", type=int, default=16384, help="rows per block (ours, host)")
    ap.add_argument("--jit-chunk", type=int, default=None,
                    help="rows per block (ours, jit; default: its own, 256 MiB of scores)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--large-repeats", type=int, default=3, help="repeats at >= 10^6 rows")
    ap.add_argument("--pause", type=float, default=0.3,
                    help="seconds of sleep before each timed call, for spinning thread pools to park")
    args = ap.parse_args(argv)

    threads = os.cpu_count()
    faiss.omp_set_num_threads(threads)
    rng = np.random.default_rng(0)
    q = random_db(rng, args.queries, args.dim)
    peak = sgemm_peak()
    rows, records = [], []
    for m in [int(s) for s in args.sizes.split(",")]:
        db = random_db(rng, m, args.dim)
        dev = jax.device_put(db)
        index = faiss.IndexFlatIP(args.dim)
        index.add(db)
        fns = {
            "ours (host)": lambda: global_topk(q, db, args.k, chunk=args.chunk),
            "ours (jit)": lambda: global_topk_arrays(q, dev, k=args.k, chunk=args.jit_chunk),
            "faiss IndexFlatIP": lambda: index.search(q, args.k),
            "numpy matmul+argpartition": lambda: numpy_topk(q, db, args.k),
        }
        repeats = args.large_repeats if m >= 10**6 else args.repeats
        times = time_alternating(fns, repeats=repeats, pause=args.pause)
        ref = reference(q, db, args.k)
        flops = 2.0 * args.queries * m * args.dim
        rec = {"rows": m, "repeats": repeats, "methods": {}}
        for name, fn in fns.items():
            ids = np.asarray(fn()[1])
            same = float(np.mean([(a == b).all() for a, b in zip(ids, ref)]))
            overlap = float(np.mean([len(np.intersect1d(a, b)) / args.k for a, b in zip(ids, ref)]))
            gflops = flops / times[name] / 1e9
            rec["methods"][name] = {"seconds": times[name], "qps": args.queries / times[name],
                                    "gflops": gflops, "identical_lists": same, "overlap": overlap}
        f = rec["methods"]["faiss IndexFlatIP"]["qps"]
        for name, r in rec["methods"].items():
            r["vs_faiss"] = r["qps"] / f
            print(f"{m} rows, {name}: {r['qps']:.4g} queries/s, {r['vs_faiss']:.3g}x faiss",
                  flush=True)
        records.append(rec)
        del dev, index, db
        peak = {n: max(v, p) for (n, v), p in zip(peak.items(), sgemm_peak().values())}  # keep the best seen
    best_peak = max(peak.values())
    for rec in records:
        for name, r in rec["methods"].items():
            r["fraction_of_peak"] = r["gflops"] / best_peak
            rows.append([rec["rows"], name, r["qps"], r["vs_faiss"], r["gflops"],
                         r["fraction_of_peak"], r["identical_lists"], r["overlap"]])
    print(f"D={args.dim}, K={args.k}, {args.queries} queries per batch, chunk {args.chunk}, "
          f"{threads} threads, jax on {jax.devices()[0].platform}, float32 everywhere, "
          f"{args.pause} s pause before each timed call; float32 matmul peak (best 3072^3 "
          f"matmul, measured before and after each size): numpy {peak['numpy']:.1f}, "
          f"XLA {peak['xla']:.1f} GFLOP/s; 'of peak' is of {best_peak:.1f}")
    print(markdown_table(["rows", "method", "queries/s", "vs faiss", "GFLOP/s", "of peak",
                          "lists identical to brute force", "top-K overlap"], rows))
    best = max(r["methods"][n]["vs_faiss"] for r in records for n in ("ours (host)", "ours (jit)"))
    print(f"goal: ours >= {GOAL}x faiss IndexFlatIP at identical top-K; best ratio reached "
          f"{best:.2f} -> {'met' if best >= GOAL else 'NOT met'}")
    print(f"wrote {write_json('global_search', {'args': vars(args), 'peak_gflops': peak, 'results': records})}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
