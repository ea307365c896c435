"""Global-stage scan throughput of a negative store: bounded reads against a memory map.

The appearance stage reads every global descriptor once per query batch. The store reads
``global.bin`` with length-checked ``os.preadv`` calls (a truncated file is an error, not a
SIGBUS); a ``np.memmap`` view is zero-copy but faults when the file shrinks under it. This
script writes one store of ``--rows`` global descriptors (D = ``--dim``, float16, P = 1
spatial descriptor per image to keep the spatial files small), then times, interleaved, full
scans with ``topk.appearance_scores`` (what ``classify`` runs) over:

  memmap        a view of the same global.bin (the reading this replaces)
  pread         NegativeStore, chunks already verified (every scan after the first)
  pread+hash    NegativeStore freshly opened: the first scan also hashes every chunk
  pread, trusted  NegativeStore with lazy_verify=False

and the read alone (no matmul) for memmap (copying the view) and pread. Reports GB/s of
descriptor bytes and the ratio to memmap; writes ``benchmarks/results/store_scan.json``.

    python benchmarks/store_scan.py                  # 10^6 rows, D = 384
    python benchmarks/store_scan.py --rows 200000
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import environment, markdown_table, time_alternating, write_json  # noqa: E402


def make_store(root: str, rows: int, dim: int, chunk: int) -> None:
    from vimex_jax.recognition import stats, store

    rng = np.random.default_rng(0)
    plan = store.plan_manifest(featurizer_identity={"name": "bench", "dim": dim, "grid": [1, 1]}, dim=dim,
                               grid=(1, 1), global_dtype="float16", chunk_size=chunk, planned_count=rows,
                               source_fingerprint="bench", source_description="random unit vectors")
    os.makedirs(root)
    store.write_manifest(root, plan)
    for k, lo in enumerate(range(0, rows, chunk)):
        n = min(rows, lo + chunk) - lo
        g = rng.standard_normal((n, dim), dtype=np.float32)
        g /= np.linalg.norm(g, axis=1, keepdims=True)
        z = g[:, None, :]
        st = stats.accumulate(stats.NegativeStats.empty(dim), z)
        store.write_chunk(root, k, lo, g, z, np.arange(lo, lo + n), [""] * n, st, "float16")
    store.finalize(root)


class MemmapGlobals:
    """The previous reading: a zero-copy memmap view per chunk of rows."""

    def __init__(self, path: str, rows: int, dim: int):
        self._mm = np.memmap(path, dtype=np.float16, mode="r", shape=(rows, dim))
        self.dim, self.num_patches = dim, 1

    def __len__(self) -> int:
        return self._mm.shape[0]

    def global_chunk(self, start: int, stop: int) -> np.ndarray:
        return np.asarray(self._mm[start:stop])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rows", type=int, default=1_000_000)
    ap.add_argument("--dim", type=int, default=384)
    ap.add_argument("--chunk", type=int, default=16384, help="images per store chunk")
    ap.add_argument("--queries", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    from vimex_jax.recognition import topk
    from vimex_jax.recognition.store import GLOBAL_FILE, NegativeStore

    with tempfile.TemporaryDirectory() as tmp:
        root = os.path.join(tmp, "store")
        make_store(root, args.rows, args.dim, args.chunk)
        q = np.random.default_rng(1).standard_normal((args.queries, args.dim)).astype(np.float32)
        mm = MemmapGlobals(os.path.join(root, GLOBAL_FILE), args.rows, args.dim)
        verified = NegativeStore.open(root)
        verified.verify()
        trusted = NegativeStore.open(root, lazy_verify=False)
        step = topk.SearchConfig().global_chunk

        def read_all(src, copy: bool):  # a memmap view is copied so that its pages are read
            for s in range(0, len(src), step):
                rows = src.global_chunk(s, min(len(src), s + step))
                if copy:
                    np.array(rows, copy=True)

        scans = {
            "memmap": lambda: topk.appearance_scores(q, mm, step),
            "pread": lambda: topk.appearance_scores(q, verified, step),
            "pread+hash": lambda: topk.appearance_scores(q, NegativeStore.open(root), step),
            "pread, trusted": lambda: topk.appearance_scores(q, trusted, step),
            "read only: memmap": lambda: read_all(mm, True),
            "read only: pread": lambda: read_all(verified, False),
        }
        np.testing.assert_array_equal(scans["memmap"](), scans["pread"]())
        times = time_alternating(scans, repeats=args.repeats, warmup=1)
    gb = args.rows * args.dim * 2 / 1e9
    rows = []
    for name, t in times.items():
        base = times["read only: memmap"] if name.startswith("read only") else times["memmap"]
        rows.append([name, f"{t:.3f}", f"{gb / t:.2f}", f"{t / base:.2f}"])
    print(f"{args.rows} rows x D={args.dim} float16 ({gb:.2f} GB), {args.queries} queries, "
          f"{args.repeats} interleaved repeats (median)")
    print(markdown_table(["scan", "seconds", "GB/s", "time / memmap"], rows))
    write_json("store_scan.json", {"args": vars(args), "seconds": times, "environment": environment()})


if __name__ == "__main__":
    main()
