"""Global stage: exact top-k inner products over a large store, ours vs faiss (same threads).

Ours is :func:`vimex_jax.recognition.topk.global_topk_arrays`: a ``lax.scan`` over chunks of
the device-resident database, one matmul and one ``lax.top_k`` per chunk merged into the
running top-k (never a sort over M). faiss is ``IndexFlatIP`` (float32) and, for float16
storage, ``IndexScalarQuantizer(QT_fp16, METRIC_INNER_PRODUCT)`` (exact on fp16 data). Both
use every core (faiss ``omp_set_num_threads(os.cpu_count())``; XLA's CPU client does the same).
Random unit vectors, D = 768. Prints a Markdown table (queries/s) and writes
benchmarks/results/global_search.json.

    python benchmarks/global_search.py                       # 10^5 and 10^6 rows
    python benchmarks/global_search.py --sizes 20000 --queries 16
"""

from __future__ import annotations

import argparse
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))

import faiss  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402

from _common import markdown_table, time_alternating, write_json  # noqa: E402
from vimex_jax.recognition.topk import global_topk_arrays  # noqa: E402


def random_db(rng, m, d, dtype, batch=65536):
    out = np.empty((m, d), dtype)
    for s in range(0, m, batch):
        x = rng.standard_normal((min(batch, m - s), d), dtype=np.float32)
        out[s : s + len(x)] = x / np.linalg.norm(x, axis=1, keepdims=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="100000,1000000")
    ap.add_argument("--dim", type=int, default=768)
    ap.add_argument("--queries", type=int, default=64, help="queries per batch (mask proposals)")
    ap.add_argument("-k", type=int, default=100)
    ap.add_argument("--chunk", type=int, default=16384)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)

    faiss.omp_set_num_threads(os.cpu_count())
    rng = np.random.default_rng(0)
    q = random_db(rng, args.queries, args.dim, np.float32)
    rows, records = [], []
    for m in [int(s) for s in args.sizes.split(",")]:
        db32 = random_db(rng, m, args.dim, np.float32)
        for name, dtype in (("float32", np.float32), ("float16", np.float16)):
            db = db32 if dtype is np.float32 else db32.astype(np.float16)
            dev = jax.device_put(db)
            if dtype is np.float32:
                index = faiss.IndexFlatIP(args.dim)
                index.add(db32)
                faiss_name = "IndexFlatIP"
            else:
                index = faiss.IndexScalarQuantizer(args.dim, faiss.ScalarQuantizer.QT_fp16,
                                                   faiss.METRIC_INNER_PRODUCT)
                index.train(db32[:1])
                index.add(db32)
                faiss_name = "IndexScalarQuantizer fp16"

            def ours():
                return global_topk_arrays(q, dev, k=args.k, chunk=args.chunk)

            def theirs():
                return index.search(q, args.k)

            times = time_alternating({"ours": ours, "faiss": theirs}, repeats=args.repeats)
            _, oi = ours()
            _, fi = theirs()
            agree = float(np.mean([len(np.intersect1d(a, b)) / args.k for a, b in zip(np.asarray(oi), fi)]))
            qps_o, qps_f = args.queries / times["ours"], args.queries / times["faiss"]
            rows.append([m, name, qps_o, f"{qps_f:.4g} ({faiss_name})", qps_o / qps_f, agree])
            records.append({"rows": m, "storage": name, "ours_qps": qps_o, "faiss_qps": qps_f,
                            "faiss_index": faiss_name, "ratio": qps_o / qps_f, "agreement": agree})
            del dev, index
        del db32
    print(f"D={args.dim}, k={args.k}, {args.queries} queries per batch, chunk {args.chunk}, "
          f"{os.cpu_count()} threads, {jax.devices()[0].platform}")
    print(markdown_table(["rows", "storage", "ours queries/s", "faiss queries/s", "ours / faiss",
                          "top-k agreement"], rows))
    print("goal: ours >= 1x faiss, agreement 1.0")
    print(f"wrote {write_json('global_search', {'args': vars(args), 'results': records})}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
