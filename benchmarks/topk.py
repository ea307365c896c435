"""Exact any-top-K search vs brute force: Sinkhorn solves and wall time.

Synthetic clustered descriptors (``--clusters`` visual classes; an image's global and spatial
descriptors scatter around its class centre), stored as float16 in memory like the on-disk
store. Spatial sets are small (``--patches``, default 16) so 10^5 negatives fit in memory; the
pruning does not depend on P, the per-solve time does. Positives come from class 0; half of
the queries are new images of class 0, the other half of random other classes.

Brute force solves every candidate. Above ``--brute-max`` negatives it is not run: its time is
estimated as (measured seconds per solve at the largest size that was run) x candidates, and
the table says "estimated"; answers are then checked only where brute force ran.

    python benchmarks/topk.py                          # 10^4 and 10^5 negatives
    python benchmarks/topk.py --sizes 2000 --queries 2 # quick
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
from vimex_jax.recognition import topk  # noqa: E402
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="10000,100000", help="numbers of negatives")
    ap.add_argument("--dim", type=int, default=64)
    ap.add_argument("--patches", type=int, default=16)
    ap.add_argument("--clusters", type=int, default=1000)
    ap.add_argument("--positives", type=int, default=10)
    ap.add_argument("--queries", type=int, default=8)
    ap.add_argument("-k", type=int, default=10)
    ap.add_argument("--chunk", type=int, default=64)
    ap.add_argument("--iterations", type=int, default=200)
    ap.add_argument("--brute-max", type=int, default=20000, help="largest M brute force runs at")
    args = ap.parse_args(argv)

    rng = np.random.default_rng(0)
    centres = unit(rng.normal(size=(args.clusters, args.dim)))
    pg, pz = images(rng, centres, np.zeros(args.positives, int), args.patches)
    positives = ArraySource(pg, pz, name="positives")
    qlabels = np.where(np.arange(args.queries) % 2 == 0, 0, rng.integers(1, args.clusters, args.queries))
    qg, qz = images(rng, centres, qlabels, args.patches)
    config = topk.SearchConfig(sinkhorn=SinkhornConfig(iterations=args.iterations), chunk=args.chunk)
    shortcut = topk.SearchConfig(sinkhorn=config.sinkhorn, chunk=args.chunk, shortcut=True)

    # Compile every shape once outside the timings.
    warm = negative_set(rng, centres, 2 * args.chunk, args.patches)
    topk.classify(qg[0], qz[0], positives, warm, args.k, config)
    topk.brute_force(qg[0], qz[0], positives, warm, args.k, config)

    rows, records = [], []
    per_solve = None
    for m in [int(s) for s in args.sizes.split(",")]:
        negatives = negative_set(rng, centres, m, args.patches)
        cand = m + args.positives
        rec = {"negatives": m, "candidates": cand}
        t0 = time.perf_counter()
        fast = [topk.classify(qg[i], qz[i], positives, negatives, args.k, config) for i in range(args.queries)]
        rec["search_s"] = (time.perf_counter() - t0) / args.queries
        t0 = time.perf_counter()
        short = [topk.classify(qg[i], qz[i], positives, negatives, args.k, shortcut) for i in range(args.queries)]
        rec["shortcut_s"] = (time.perf_counter() - t0) / args.queries
        rec["search_solves"] = float(np.mean([d.num_solves for d in fast]))
        rec["shortcut_solves"] = float(np.mean([d.num_solves for d in short]))
        rec["labels"] = [bool(d.label) for d in fast]
        rec["exact"] = all(d.exact for d in fast)
        assert [d.label for d in short] == rec["labels"], "shortcut changed a label"
        if m <= args.brute_max:
            t0 = time.perf_counter()
            brute = [topk.brute_force(qg[i], qz[i], positives, negatives, args.k, config) for i in range(args.queries)]
            rec["brute_s"] = (time.perf_counter() - t0) / args.queries
            per_solve = rec["brute_s"] / cand
            rec["brute_estimated"] = False
            rec["identical"] = all(
                (b.ids == f.ids).all() and b.label == f.label for b, f in zip(brute, fast)
            )
        else:
            if per_solve is None:
                t0 = time.perf_counter()
                topk.brute_force(qg[0], qz[0], positives, negative_set(rng, centres, 4096, args.patches), args.k, config)
                per_solve = (time.perf_counter() - t0) / (4096 + args.positives)
            rec["brute_s"] = per_solve * cand
            rec["brute_estimated"] = True
            rec["identical"] = None
        records.append(rec)
        rows.append([
            m, cand, rec["search_solves"], rec["shortcut_solves"],
            cand / rec["search_solves"], rec["search_s"], rec["shortcut_s"],
            f"{rec['brute_s']:.4g}" + (" (estimated)" if rec["brute_estimated"] else ""),
            rec["brute_s"] / rec["search_s"],
            "not run" if rec["identical"] is None else ("yes" if rec["identical"] else "NO"),
            "yes" if rec["exact"] else "no",
        ])
    print(f"D={args.dim}, P={args.patches} patches, {args.clusters} classes, K={args.k}, "
          f"{args.queries} queries (half positive), Sinkhorn {args.iterations} iterations, chunk {args.chunk}")
    print(markdown_table(
        ["negatives", "candidates", "solves (search)", "solves (shortcut)", "fewer solves",
         "search s/query", "shortcut s/query", "brute force s/query", "speed-up",
         "identical to brute force", "exact flag"], rows))
    print("goal: >= 50x fewer solves with identical answers")
    print(f"wrote {write_json('topk', {'args': vars(args), 'results': records})}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
