"""Exact any-top-K search vs brute force: Sinkhorn solves per query and wall time.

Synthetic clustered descriptors (C visual classes; an image's global and spatial descriptors
scatter around its class centre), stored as float16 in memory like the on-disk store. Spatial
sets are small (``--patches``, default 16, D = 64) so the stores fit in memory and brute force
runs in minutes on two cores; the pruning does not depend on P, the per-solve time does.
Positives come from class 0, negatives from classes 1..C-1 (a negative query's own class is
1/(C-1) of the store); half of the queries are new images of class 0, half of other classes.

Each case ``M:C`` (M negatives, C classes) runs three bounds on the same data and queries:
"row/col" (the row/column bound ``distance.bound_one_to_many``, no c-transform), "c-transform"
(``SearchConfig(bound_iterations=0)``) and "default" (c-transform plus the Sinkhorn-dual
tightening of live candidates). Brute force (every candidate solved) runs for the cases in
``--brute``; there answers (labels, neighbour ids, distances) are compared with the search.

    python benchmarks/topk.py                                   # the default cases
    python benchmarks/topk.py --cases 2000:8 --brute 2000:8 --queries 2   # quick
"""

from __future__ import annotations

import argparse
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))

import numpy as np  # noqa: E402

from _common import markdown_table, write_json  # noqa: E402
import dataclasses  # noqa: E402

from vimex_jax.recognition import distance, topk  # noqa: E402
from vimex_jax.recognition.distance import SinkhornConfig  # noqa: E402
from vimex_jax.recognition.source import ArraySource  # noqa: E402


def unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def images(rng, centres, labels, patches, spread=0.5):
    d = centres.shape[1]
    base = centres[labels]
    g = unit(base + spread * rng.normal(size=base.shape) / np.sqrt(d))
    z = unit(base[:, None] + 2 * spread * rng.normal(size=(len(labels), patches, d)) / np.sqrt(d))
    return g.astype(np.float16), z.astype(np.float16)


def negative_set(rng, centres, m, patches, batch=8192):
    g, z = [], []
    for s in range(0, m, batch):
        labels = rng.integers(1, len(centres), min(batch, m - s))
        gi, zi = images(rng, centres, labels, patches)
        g.append(gi)
        z.append(zi)
    return ArraySource(np.concatenate(g), np.concatenate(z), name="negatives")


def row_column_bounds(self, z, w, iterations=0):
    """The row/column bound alone (for comparison): ``ChunkSolver.bounds`` without duals."""
    n, c = len(z), self.config.block
    z, w = self._pad(z, w, c)
    out = [np.asarray(distance.bound_one_to_many(self.qz, self.qw, z[s : s + c], w[s : s + c]))
           for s in range(0, len(z), c)]
    return np.concatenate(out)[:n].astype(np.float64)


def search(qg, qz, positives, negatives, k, config, bound):
    original = topk.ChunkSolver.bounds
    if bound == "row/col":
        topk.ChunkSolver.bounds = row_column_bounds
        config = dataclasses.replace(config, bound_iterations=0)
    elif bound == "c-transform":
        config = dataclasses.replace(config, bound_iterations=0)
    try:
        t0 = time.perf_counter()
        out = [topk.classify(qg[i], qz[i], positives, negatives, k, config) for i in range(len(qg))]
        return out, (time.perf_counter() - t0) / len(qg)
    finally:
        topk.ChunkSolver.bounds = original


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", default="20000:8,5000:8,50000:8,20000:3,20000:32,20000:1000",
                    help="M:C pairs: negatives and classes")
    ap.add_argument("--brute", default="20000:8", help="cases where brute force runs")
    ap.add_argument("--dim", type=int, default=64)
    ap.add_argument("--patches", type=int, default=16)
    ap.add_argument("--positives", type=int, default=10)
    ap.add_argument("--queries", type=int, default=4)
    ap.add_argument("-k", type=int, default=10)
    ap.add_argument("--chunk", type=int, default=64)
    ap.add_argument("--iterations", type=int, default=200)
    args = ap.parse_args(argv)

    config = topk.SearchConfig(sinkhorn=SinkhornConfig(iterations=args.iterations), chunk=args.chunk)
    bounds = ("row/col", "c-transform", "default")
    rows, records = [], []
    brute_cases = set(args.brute.split(",")) if args.brute else set()
    for case in args.cases.split(","):
        m, classes = (int(x) for x in case.split(":"))
        rng = np.random.default_rng(0)
        centres = unit(rng.normal(size=(classes, args.dim)))
        pg, pz = images(rng, centres, np.zeros(args.positives, int), args.patches)
        positives = ArraySource(pg, pz, name="positives")
        qlabels = np.where(np.arange(args.queries) % 2 == 0, 0,
                           rng.integers(1, classes, args.queries))
        qg, qz = images(rng, centres, qlabels, args.patches)
        negatives = negative_set(rng, centres, m, args.patches)
        warm = negative_set(rng, centres, 2 * args.chunk, args.patches)
        for bound in bounds:  # compile every shape outside the timings
            search(qg[:1], qz[:1], positives, warm, args.k, config, bound)
        cand = m + args.positives
        rec = {"negatives": m, "classes": classes, "candidates": cand, "query_labels": qlabels.tolist()}
        results = {}
        for bound in bounds:
            decs, secs = search(qg, qz, positives, negatives, args.k, config, bound)
            results[bound] = decs
            solves = np.array([d.num_solves for d in decs], float)
            rec[bound] = {"solves": solves.tolist(), "s_per_query": secs,
                          "exact": all(d.exact for d in decs)}
        ref = results["row/col"]
        agree = all((d.ids == r.ids).all() and d.label == r.label
                    for b in bounds for d, r in zip(results[b], ref))
        identical = None
        if case in brute_cases:
            t0 = time.perf_counter()
            brute = [topk.brute_force(qg[i], qz[i], positives, negatives, args.k, config)
                     for i in range(args.queries)]
            rec["brute_s_per_query"] = (time.perf_counter() - t0) / args.queries
            identical = all(
                (b.ids == d.ids).all() and b.label == d.label
                and np.allclose(b.distances, d.distances, rtol=0, atol=1e-6)
                for bnd in bounds for b, d in zip(brute, results[bnd]))
        rec["identical_to_brute_force"] = identical
        rec["bounds_agree"] = agree
        records.append(rec)
        for bound in bounds:
            solves = np.array(rec[bound]["solves"])
            pos_q = qlabels == 0
            rows.append([
                m, classes, f"{1 / (classes - 1):.3g}" if classes > 1 else "-", bound,
                solves.mean(), solves[pos_q].mean(), solves[~pos_q].mean(),
                cand / solves.mean(), rec[bound]["s_per_query"],
                "not run" if identical is None else ("yes" if identical else "NO"),
                "yes" if agree else "NO", "yes" if rec[bound]["exact"] else "no",
            ])
    print(f"D={args.dim}, P={args.patches} patches, K={args.k}, {args.queries} queries per case "
          f"(half positive), {args.positives} positives, Sinkhorn {args.iterations} iterations, "
          f"chunk {args.chunk}; candidates = negatives + positives")
    print(markdown_table(
        ["negatives", "classes", "own-class share", "bound", "solves/query", "positive q.",
         "negative q.", "fewer than brute force", "s/query", "identical to brute force",
         "same answers across bounds", "exact flag"], rows))
    print("goal: >= 100x fewer solves than brute force at 20000:8 with identical answers")
    print(f"wrote {write_json('topk', {'args': vars(args), 'results': records})}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
