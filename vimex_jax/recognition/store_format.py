"""The on-disk negative store: descriptors of up to ~10⁶ negative crops (paper sections 4 and 7).

Format: raw arrays plus a JSON manifest, in one directory::

    STORE/
      manifest.json          format, version, featurizer identity, dims, dtypes, chunk records,
                             the running sums of the statistics (count, Σ m_a, Σ |m_a|²), and
                             the sha256 of the manifest's own content
      global.bin             (M, D) global descriptors, C order, float16 or float32, no header
      chunks/000000/         one directory per chunk of ``chunk_size`` images
        spatial.npy          (n, P, D) float16 spatial descriptors
        ids.npy              (n,) int64 per-image ids
        sources.json         [n] source strings (file path, COCO annotation)
        stats.npy            (D + 2,) float64 [count, Σ |m_a|², Σ m_a ...] of this chunk
        record.json          sizes and sha256 of the files above (written last: commit marker)

Why this format rather than tensorstore/zarr: the two access patterns are (1) one matmul over
all global descriptors and (2) gathering the spatial descriptors of a candidate set. One raw
C-order file gives (1) as a single bounded read per block of rows, and appending user negatives
is appending bytes, which never moves existing rows. Per-chunk ``.npy`` files give (2) with one
read per run of consecutive rows, and a chunk is the unit that is written atomically (temporary
directory + rename), hashed, resumed and appended. Zarr/tensorstore would add a chunk layout we
do not control (its chunk files are rewritten in place), for no gain here; ``.npy`` and raw
arrays are readable by any NumPy without this package.

Integrity, and what opening costs: ``open`` always reads the manifest (its own checksum is
checked) and stats every file (presence and exact byte size: a few thousand ``stat`` calls for
10⁶ images, milliseconds). Content hashes (sha256 per chunk file, and per chunk's byte range of
``global.bin``) are checked in full with ``verify=True`` (reads everything: ~0.8 GB per 10⁶
fp16 globals of D = 384, plus the spatial files), and otherwise lazily: the first read that
touches a chunk hashes the bytes it reads, once per open store (``lazy_verify=False`` turns
this off for trusted local stores). A mismatch raises :class:`FileFormatError` naming the file.
Reads are bounded ``pread`` calls whose length is checked, never memory maps: a file truncated
while the store is open gives FileFormatError on the next read instead of killing the process
(a memory map faults with SIGBUS past the end of a shrunk file). Bytes rewritten in place after
their chunk was verified are not re-hashed by the same open store (the store is append-only;
reopen it, or ``verify``, to check again).

Atomicity: chunks land as whole directories (rename); the manifest is replaced by rename;
``global.bin`` only grows, and readers trust only the first ``count`` rows that the manifest
names, so a crash at any point leaves the previous store intact. Writers take an advisory
lock (``STORE/.lock``); concurrent readers need none.

This module holds the layout and the manifest; ``store`` writes stores, ``store_reader``
reads them.
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import os
from typing import Iterable

import numpy as np

from vimex_jax import storage
from vimex_jax.recognition import stats as stats_lib
from vimex_jax.recognition.stats import NegativeStats

FORMAT = "vimex-negative-store"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
GLOBAL_FILE = "global.bin"
CHUNK_DIR = "chunks"
CHUNK_FILES = ("spatial.npy", "ids.npy", "sources.json", "stats.npy")
RECORD = "record.json"
GLOBAL_DTYPES = ("float16", "float32")
SPATIAL_DTYPE = "float16"
_KIND = storage.ManifestKind(file=MANIFEST, noun="negative store", format_key="format", format=FORMAT,
                             version_key="version", version=FORMAT_VERSION)


def write_json_atomic(path: str, obj) -> None:
    """Write JSON to ``path`` through a unique temporary file and a rename (no self checksum)."""
    storage.write_json_atomic(path, obj)


def write_manifest(root: str, manifest: dict) -> None:
    """Replace the store's manifest atomically, with its own checksum."""
    storage.write_manifest(os.path.join(root, MANIFEST), manifest)


def read_manifest(root: str | os.PathLike) -> dict:
    """The manifest of the store at ``root``; FileFormatError when missing, altered or of another format."""
    return storage.read_manifest(os.fspath(root), _KIND)


@contextlib.contextmanager
def writer_lock(root: str):
    """Advisory exclusive lock on a store directory (appends and finalisation)."""
    os.makedirs(root, exist_ok=True)
    with open(os.path.join(root, ".lock"), "a+") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def chunk_dir(root: str, index: int) -> str:
    return os.path.join(root, CHUNK_DIR, f"{index:06d}")


# -- stats ---------------------------------------------------------------------------------------


def stats_to_array(stats: NegativeStats) -> np.ndarray:
    return np.concatenate([[float(stats.count), float(stats.sum_sq)], stats.sum_mean]).astype(np.float64)


def stats_from_array(arr: np.ndarray) -> NegativeStats:
    return NegativeStats(int(arr[0]), np.asarray(arr[2:], np.float64), float(arr[1]))


def stats_json(stats: NegativeStats) -> dict:
    return {"count": int(stats.count), "sum_sq": float(stats.sum_sq), "sum_mean": [float(v) for v in stats.sum_mean]}


def stats_from_json(obj: dict) -> NegativeStats:
    return NegativeStats(int(obj["count"]), np.asarray(obj["sum_mean"], np.float64), float(obj["sum_sq"]))


def merge_all(parts: Iterable[NegativeStats], dim: int) -> NegativeStats:
    """Sum of per-chunk statistics, in the order given (chunk order keeps builds reproducible)."""
    return functools.reduce(stats_lib.merge, parts, NegativeStats.empty(dim))
