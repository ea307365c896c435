"""Sinkhorn early stopping: iterations and time per pair, ours vs the fewest, fixed-300 and POT.

One query set against ``--pairs`` candidate sets of the same size (256 = 16x16 and 961 = 31x31
patches), unit descriptors of size ``--dim``: ``random`` (near-zero cosines, easy) and
``clustered`` (8 tight centres, within-cluster cosine ~0.9, Dirichlet proportions, half of the
centres not shared by query and candidate) and ``balanced`` (the same with near-equal cluster
proportions, so the few rows of surplus per cluster must spread over unshared clusters: the
hard case, up to ~10x the iterations of the others). For every case it reports

- ``fewest``: per pair, the first iteration whose plan meets ``--tol`` (L1 marginal error, rows
  + columns); found by solving once with the tolerance tested after every iteration (a solve
  stopped at n equals the fixed-n solve, tests/test_kernels_sinkhorn.py);
- ``ran``: iterations our early stop ran with the default ``check_every`` and cap, and the
  largest ratio ran / fewest over the pairs;
- time per pair: ours with early stopping; ours with a fixed count equal to each pair's
  ``fewest`` (the oracle the goal is measured against: ours / oracle <= 1.2); ours with the old
  fixed 300 iterations, and the same with the tolerance tested but never met (the price of the
  tests); POT's ``ot.sinkhorn`` (``--pot-methods``, float64 numpy) with
  ``stopThr`` = ``--tol`` and a generous ``numItermax``, with the iterations it ran and the
  L1 marginal error it reached (POT tests the L2 norm of the column error every 10
  iterations, a looser test than ours at the same number);
- ``max |d <P,C>|``: largest cost difference between our early-stopped and fixed-300 solves.

Every timed call computes its own cost matrices (float32 matmul). Timings are the median of
alternating runs (benchmarks/_common.py). Prints Markdown tables and writes
benchmarks/results/ot.json.

    python benchmarks/ot.py                                  # 256 and 961, D=768, 4 pairs
    python benchmarks/ot.py --kinds balanced --dim 64        # the hard sets
    python benchmarks/ot.py --dim 128 --pairs 2 --sizes 256  # quick
    python benchmarks/ot.py --pot-methods sinkhorn,sinkhorn_log
    python benchmarks/ot.py --pot-methods "" --kinds random --sizes 961   # ours only
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import warnings

# This file is named ot.py, so its own folder must not shadow POT's ``ot`` package.
HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != HERE]
import ot as pot  # noqa: E402

sys.path.append(HERE)
sys.path.insert(0, os.path.dirname(HERE))
import jax  # noqa: E402
import numpy as np  # noqa: E402

from _common import environment, markdown_table, time_alternating, write_json  # noqa: E402
from vimex_jax.kernels.sinkhorn import sinkhorn_kernel  # noqa: E402
from vimex_jax.recognition import distance as dist  # noqa: E402


def unit(x):
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def make_sets(rng, kind, n, dim, pairs):
    """Query (n, dim) and candidates (pairs, n, dim), unit rows."""
    if kind == "random":
        return unit(rng.normal(size=(n, dim))), unit(rng.normal(size=(pairs, n, dim)))
    centres = unit(rng.normal(size=(8, dim)))

    def one(sub):
        if kind == "balanced":  # near-equal proportions: small surpluses travel far, slowly
            lab = rng.integers(0, len(sub), n)
        else:
            lab = rng.choice(len(sub), n, p=rng.dirichlet(np.ones(len(sub))))
        return unit(sub[lab] + 0.3 * rng.normal(size=(n, dim)) / np.sqrt(dim))

    z2s = np.stack([one(centres[rng.choice(8, 4, replace=False)]) for _ in range(pairs)])
    return one(centres[:4]), z2s


def fewest(z1, z2s, config, tol, cap):
    """Per pair, the first iteration (<= cap) whose plan's marginal error is <= tol."""
    solve = jax.jit(lambda c, a, b: sinkhorn_kernel(
        c, a, b, config.epsilon, cap, config.momentum, tol, 1).iterations)
    a = np.full(z1.shape[0], 1 / z1.shape[0], np.float32)
    b = np.full(z2s.shape[1], 1 / z2s.shape[1], np.float32)
    return np.array([int(solve(-(z1 @ z2.T), a, b)) for z2 in z2s])


def ours(z1, z2s, config):
    """Batched solve of one query against all candidates (the search's entry point)."""
    w1 = np.ones(len(z1), np.float32)
    w2 = np.ones(z2s.shape[:2], np.float32)
    zj, zs = jax.device_put(z1), jax.device_put(z2s)
    return lambda: dist.transport_one_to_many(zj, w1, zs, w2, config=config)


def oracle(z1, z2s, config, counts):
    """Each pair alone at a fixed count equal to its own ``fewest`` (no tests at all)."""
    w1 = np.ones(len(z1), np.float32)
    w2 = np.ones((1, z2s.shape[1]), np.float32)
    zj = jax.device_put(z1)
    zs = [jax.device_put(z2s[i : i + 1]) for i in range(len(z2s))]
    cfgs = [dataclasses.replace(config, iterations=int(n), tolerance=0.0) for n in counts]
    return lambda: [dist.transport_one_to_many(zj, w1, z, w2, config=c).cost
                    for z, c in zip(zs, cfgs)]


def pot_solver(z1, z2s, eps, method, tol, max_iter):
    """POT on every pair; returns (run, details) where details gives iterations and L1 error."""
    a = np.full(len(z1), 1 / len(z1))
    b = np.full(z2s.shape[1], 1 / z2s.shape[1])

    def one(z2):
        c = -(z1 @ z2.T).astype(np.float64)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            p, log = pot.sinkhorn(a, b, c, eps, method=method, numItermax=max_iter,
                                  stopThr=tol, log=True)
        return p, c, log

    def details():
        out = []
        for z2 in z2s:
            p, c, log = one(z2)
            err = np.abs(p.sum(1) - a).sum() + np.abs(p.sum(0) - b).sum()
            out.append((int(log["niter"]), float(err), float(np.sum(p * c))))
        return out

    return lambda: [one(z2)[0] for z2 in z2s], details


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="256,961", help="patches per set, comma-separated")
    ap.add_argument("--kinds", default="random,clustered", help="random, clustered, balanced")
    ap.add_argument("--dim", type=int, default=768, help="descriptor size D")
    ap.add_argument("--pairs", type=int, default=4, help="candidate sets per case")
    ap.add_argument("--tol", type=float, default=dist.SinkhornConfig().tolerance,
                    help="L1 marginal error every solver stops at (ours: SinkhornConfig.tolerance)")
    ap.add_argument("--check-every", type=int, default=dist.SinkhornConfig().check_every)
    ap.add_argument("--fixed", type=int, default=300, help="the fixed-count baseline")
    ap.add_argument("--pot-methods", default="sinkhorn", help="POT methods, comma-separated")
    ap.add_argument("--pot-max-iter", type=int, default=100000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)

    cfg = dist.SinkhornConfig(tolerance=args.tol, check_every=args.check_every,
                              threshold=max(args.tol, dist.SinkhornConfig().threshold))
    fixed = dataclasses.replace(cfg, iterations=args.fixed, tolerance=0.0)
    rng = np.random.default_rng(0)
    iter_rows, time_rows, records = [], [], []
    for kind, n in [(k, int(s)) for k in args.kinds.split(",") for s in args.sizes.split(",")]:
        z1, z2s = make_sets(rng, kind, n, args.dim, args.pairs)
        few = fewest(z1, z2s, cfg, args.tol, cap=4 * cfg.iterations)
        early_run, fixed_run = ours(z1, z2s, cfg), ours(z1, z2s, fixed)
        early, base = early_run(), fixed_run()
        ran = np.asarray(early.iterations)
        diff = float(np.max(np.abs(np.asarray(early.cost, np.float64) - np.asarray(base.cost))))
        fns = {"ours, early stop": early_run,
               "ours, fixed at fewest (oracle)": oracle(z1, z2s, cfg, np.minimum(few, cfg.iterations)),
               f"ours, fixed {args.fixed}": fixed_run,
               # Tests every check_every iterations but never stops: the price of the tests.
               f"ours, fixed {args.fixed} with tests": ours(z1, z2s, dataclasses.replace(
                   fixed, tolerance=1e-30))}
        pot_info = {}
        for method in filter(None, args.pot_methods.split(",")):
            run, details = pot_solver(z1, z2s, cfg.epsilon, method, args.tol, args.pot_max_iter)
            info = details()
            pot_info[f"POT {method}"] = info
            fns[f"POT {method}"] = run
        times = time_alternating(fns, repeats=args.repeats)
        case = f"{kind} {n}x{n}"
        iter_rows.append([case, " ".join(map(str, few)), " ".join(map(str, ran)),
                          float(np.max(ran / few)), float(np.max(np.asarray(early.marginal_error))),
                          diff])
        oracle_t = times["ours, fixed at fewest (oracle)"]
        for name, t in times.items():
            its, err = "", ""
            if name in pot_info:
                its = " ".join(str(i[0]) for i in pot_info[name])
                err = max(i[1] for i in pot_info[name])
            time_rows.append([case, name, its, err, 1e3 * t / args.pairs, t / oracle_t])
        records.append({
            "kind": kind, "size": n, "fewest": few.tolist(), "ran": ran.tolist(),
            "max_ratio": float(np.max(ran / few)),
            "marginal_error": np.asarray(early.marginal_error).tolist(),
            "max_cost_diff_vs_fixed": diff,
            "ms_per_pair": {k: 1e3 * v / args.pairs for k, v in times.items()},
            "pot": {k: [{"iterations": i, "l1_error": e, "cost": c} for i, e, c in v]
                    for k, v in pot_info.items()},
        })
    print(f"D={args.dim}, epsilon={cfg.epsilon}, momentum={cfg.momentum}, tolerance {args.tol} "
          f"(L1 marginal), check_every {args.check_every}, cap {cfg.iterations}, "
          f"{args.pairs} pairs per case, {jax.devices()[0].platform}")
    print(markdown_table(["case", "fewest (per pair)", "ran (per pair)", "max ran/fewest",
                          "max marginal error", f"max |d <P,C>| vs fixed {args.fixed}"], iter_rows))
    print()
    print(markdown_table(["case", "method", "POT iterations", "POT max L1 error", "ms/pair",
                          "vs oracle"], time_rows))
    path = write_json("ot", {"args": vars(args), "environment": environment(), "results": records})
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
