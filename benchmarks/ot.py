"""Entropic OT throughput: ours (kernels/sinkhorn.py) vs POT vs ott-jax (chunked and per pair).

One query set against ``--pairs`` candidate sets of the same size (256 = 16x16 and 961 = 31x31
patches), unit descriptors of size ``--dim``: ``random`` (near-zero cosines) and/or
``clustered`` (8 tight centres, within-cluster cosine ~0.9, unequal proportions, half of the
centres not shared by query and candidate: the hard case for Sinkhorn). Every method is run at
*equal accuracy*:
for each, the smallest iteration count (from a doubling sweep) whose cost <P,C> is within
``--tol`` relative of a tightly converged float64 POT reference on every pair. Timings are the
median of alternating runs (benchmarks/_common.py). Prints a Markdown table and writes
benchmarks/results/ot.json.

    python benchmarks/ot.py                              # 256 and 961 patches, D=768, 32 pairs
    python benchmarks/ot.py --kinds random,clustered     # also the hard, clustered sets
    python benchmarks/ot.py --dim 128 --pairs 8          # quick

On random sets Sinkhorn converges in a few iterations and the cost-matrix matmul dominates; on
clustered sets the iteration count matters (ours uses the default momentum of SinkhornConfig,
POT and the ott-jax loop run plain Sinkhorn-Knopp as in the paper).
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

from _common import markdown_table, time_alternating, write_json  # noqa: E402
from vimex_jax.recognition import distance as dist  # noqa: E402

SWEEP = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024)


def unit(x):
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def reference(z1, z2s, eps):
    out = []
    for z2 in z2s:
        c = -(z1.astype(np.float64) @ z2.astype(np.float64).T)
        a, b = np.full(len(z1), 1 / len(z1)), np.full(len(z2), 1 / len(z2))
        # float64 kernel scaling is safe here: |C| <= 1, so exp(-C/eps) stays within range.
        p = pot.sinkhorn(a, b, c, eps, numItermax=20000, stopThr=1e-12)
        out.append(float(np.sum(p * c)))
    return np.array(out)


def make_sets(rng, kind, n, dim, pairs):
    """Query (n, dim) and candidates (pairs, n, dim), unit rows."""
    if kind == "random":
        return unit(rng.normal(size=(n, dim))), unit(rng.normal(size=(pairs, n, dim)))
    centres = unit(rng.normal(size=(8, dim)))

    def one(sub):
        lab = rng.choice(len(sub), n, p=rng.dirichlet(np.ones(len(sub))))
        return unit(sub[lab] + 0.3 * rng.normal(size=(n, dim)) / np.sqrt(dim))

    z2s = np.stack([one(centres[rng.choice(8, 4, replace=False)]) for _ in range(pairs)])
    return one(centres[:4]), z2s


def ours(z1, z2s, chunk, config):
    w1 = np.ones(len(z1), np.float32)
    w2 = np.ones((chunk, z2s.shape[1]), np.float32)
    zj = jax.device_put(z1)
    parts = [jax.device_put(z2s[s : s + chunk]) for s in range(0, len(z2s), chunk)]

    def run():
        return [dist.transport_one_to_many(zj, w1, p, w2, config=config).cost for p in parts]

    return run, lambda: np.concatenate([np.asarray(c) for c in run()])


def pot_method(z1, z2s, eps, iterations):
    a, b = np.full(len(z1), 1 / len(z1)), np.full(z2s.shape[1], 1 / z2s.shape[1])

    def run():
        costs = []
        for z2 in z2s:
            c = -(z1 @ z2.T).astype(np.float64)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                p = pot.sinkhorn(a, b, c, eps, numItermax=iterations, stopThr=0.0)
            costs.append(float(np.sum(p * c)))
        return np.array(costs)

    return run, run


def loop(z1, z2s, config):
    fn = jax.jit(dist.d_ot, static_argnames="config")
    zj = jax.device_put(z1)
    zs = [jax.device_put(z) for z in z2s]

    def run():
        return [fn(zj, z, config=config).cost for z in zs]

    return run, lambda: np.array([float(c) for c in run()])


def calibrate(make, ref, tol):
    """Smallest sweep iteration count whose costs are all within tol of the reference."""
    for it in SWEEP:
        run, values = make(it)
        err = np.max(np.abs(values() - ref) / np.abs(ref))
        if err <= tol:
            return it, run, float(err)
    raise RuntimeError(f"no iteration count in {SWEEP} reaches relative error {tol}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="256,961", help="patches per set, comma-separated")
    ap.add_argument("--kinds", default="random", help="random and/or clustered, comma-separated")
    ap.add_argument("--dim", type=int, default=768, help="descriptor size D")
    ap.add_argument("--pairs", type=int, default=32, help="candidate sets per size")
    ap.add_argument("--chunk", type=int, default=16, help="pairs per vmapped call (ours)")
    ap.add_argument("--epsilon", type=float, default=0.02)
    ap.add_argument("--tol", type=float, default=1e-3, help="relative cost error every method meets")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)

    rng = np.random.default_rng(0)
    rows, records = [], []
    for kind, n in [(k, int(s)) for k in args.kinds.split(",") for s in args.sizes.split(",")]:
        pairs = max(args.chunk, args.pairs // args.chunk * args.chunk)
        z1, z2s = make_sets(rng, kind, n, args.dim, pairs)
        ref = reference(z1, z2s, args.epsilon)
        cfg = lambda it: dist.SinkhornConfig(epsilon=args.epsilon, iterations=it)  # noqa: E731
        ott = lambda it: dist.SinkhornConfig(  # noqa: E731
            epsilon=args.epsilon, iterations=it, backend="ott", momentum=1.0)
        methods = {
            "ours (kernels/sinkhorn.py)": lambda it: ours(z1, z2s, args.chunk, cfg(it)),
            "POT ot.sinkhorn (numpy f64)": lambda it: pot_method(z1, z2s, args.epsilon, it),
            "per-pair ott-jax loop": lambda it: loop(z1, z2s, ott(it)),
        }
        if kind == "random":  # ott-jax's log-domain chunk needs minutes per call on clustered sets
            methods["chunked ott-jax (vmap, lse)"] = lambda it: ours(
                z1, z2s, args.chunk, dataclasses.replace(ott(it), pairs_at_once=args.chunk))
        calibrated = {name: calibrate(make, ref, args.tol) for name, make in methods.items()}
        times = time_alternating({k: v[1] for k, v in calibrated.items()}, repeats=args.repeats)
        pot_rate = pairs / times["POT ot.sinkhorn (numpy f64)"]
        for name, (it, _, err) in calibrated.items():
            rate = pairs / times[name]
            rows.append([kind, f"{n}x{n}", name, it, err, rate, rate / pot_rate])
            records.append({"kind": kind, "size": n, "method": name, "iterations": it, "max_rel_error": err,
                            "pairs_per_s": rate, "speedup_vs_pot": rate / pot_rate})
    print(f"D={args.dim}, epsilon={args.epsilon}, tolerance {args.tol} relative, "
          f"{jax.devices()[0].platform}")
    print(markdown_table(["kind", "sets", "method", "iterations", "max rel. error", "pairs/s", "vs POT"], rows))
    print("goal: ours >= 3x POT")
    path = write_json("ot", {"args": vars(args), "results": records})
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
