"""The on-disk negative store: descriptors of up to ~10⁶ negative crops (paper sections 4 and 7).

Format: memory-mapped NumPy arrays plus a JSON manifest, in one directory::

    STORE/
      manifest.json          format, version, featurizer identity, dims, dtypes, chunk records,
                             the running sums of the statistics (count, Σ m_a, Σ |m_a|²)
      global.bin             (M, D) global descriptors, C order, float16 or float32, no header
      chunks/000000/         one directory per chunk of ``chunk_size`` images
        spatial.npy          (n, P, D) float16 spatial descriptors
        ids.npy              (n,) int64 per-image ids
        sources.json         [n] source strings (file path, COCO annotation)
        stats.npy            (D + 2,) float64 [count, Σ |m_a|², Σ m_a ...] of this chunk
        record.json          sizes and sha256 of the files above (written last: commit marker)

Why this format rather than tensorstore/zarr: the two access patterns are (1) one matmul over
all global descriptors and (2) gathering the spatial descriptors of a candidate set. A single
raw C-order file opened with ``np.memmap`` gives (1) as a zero-copy ``(M, D)`` view, and
appending user negatives is appending bytes, which never moves existing rows. Per-chunk ``.npy``
files give (2) with one memmap per chunk, and a chunk is the unit that is written atomically
(temporary directory + rename), hashed, resumed and appended. Zarr/tensorstore would add a
dependency and a chunk layout we do not control (its chunk files are rewritten in place), for
no gain here; ``.npy`` and raw memmaps are readable by any NumPy without this package.

Integrity, and what opening costs: ``open`` always reads the manifest and stats every file
(presence and exact byte size: a few thousand ``stat`` calls for 10⁶ images, milliseconds).
Content hashes (sha256 per chunk file, and per chunk's byte range of ``global.bin``) are
checked in full with ``verify=True`` (reads everything: ~2 GB per 10⁶ fp16 globals plus the
spatial files), and otherwise lazily: the first read that touches a chunk hashes that chunk's
file once per open store (``lazy_verify=False`` turns this off for trusted local stores). A
mismatch raises :class:`FileFormatError` naming the chunk file.

Atomicity: chunks land as whole directories (rename); the manifest is replaced by rename;
``global.bin`` only grows, and readers trust only the first ``count`` rows that the manifest
names, so a crash at any point leaves the previous store intact. Writers take an advisory
lock (``STORE/.lock``); concurrent readers need none.
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import hashlib
import io
import json
import os
import shutil
import threading
import uuid
from typing import Any, Iterable

import numpy as np
from jaxtyping import Float, Int

from vimex_jax.errors import FileFormatError, InputError, MismatchError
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
_HASH_BLOCK = 1 << 24


# -- small file helpers ------------------------------------------------------------------------


def _fsync_dir(path: str) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_bytes(path: str, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def write_json_atomic(path: str, obj: Any) -> None:
    """Write JSON to ``path`` through a unique temporary file and a rename."""
    tmp = f"{path}.tmp-{uuid.uuid4().hex}"
    _write_bytes(tmp, json.dumps(obj, indent=1, sort_keys=True).encode())
    os.replace(tmp, path)
    _fsync_dir(os.path.dirname(os.path.abspath(path)))


def _npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(arr), allow_pickle=False)
    return buf.getvalue()


def _sha256_file(path: str, offset: int = 0, length: int | None = None) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        f.seek(offset)
        left = os.path.getsize(path) - offset if length is None else length
        while left > 0:
            block = f.read(min(_HASH_BLOCK, left))
            if not block:
                break
            h.update(block)
            left -= len(block)
    return h.hexdigest()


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


def read_manifest(root: str) -> dict:
    """The manifest of the store at ``root``; FileFormatError when missing or of another format."""
    path = os.path.join(root, MANIFEST)
    if not os.path.isdir(root):
        raise FileFormatError(f"negative store {root!r} does not exist")
    if not os.path.isfile(path):
        raise FileFormatError(f"{root!r} is not a negative store: {MANIFEST} is missing")
    try:
        with open(path, "rb") as f:
            man = json.loads(f.read())
    except (OSError, ValueError) as err:
        raise FileFormatError(f"{path}: unreadable manifest ({err})") from None
    if not isinstance(man, dict) or man.get("format") != FORMAT:
        raise FileFormatError(f"{path}: not a {FORMAT} manifest")
    if man.get("version") != FORMAT_VERSION:
        raise FileFormatError(
            f"{path}: store format version {man.get('version')}, this vimex_jax reads version "
            f"{FORMAT_VERSION}"
        )
    return man


# -- stats ---------------------------------------------------------------------------------------


def stats_to_array(stats: NegativeStats) -> np.ndarray:
    return np.concatenate([[float(stats.count), float(stats.sum_sq)], stats.sum_mean]).astype(np.float64)


def stats_from_array(arr: np.ndarray) -> NegativeStats:
    return NegativeStats(int(arr[0]), np.asarray(arr[2:], np.float64), float(arr[1]))


def _stats_json(stats: NegativeStats) -> dict:
    return {"count": int(stats.count), "sum_sq": float(stats.sum_sq), "sum_mean": [float(v) for v in stats.sum_mean]}


def _stats_from_json(obj: dict) -> NegativeStats:
    return NegativeStats(int(obj["count"]), np.asarray(obj["sum_mean"], np.float64), float(obj["sum_sq"]))


def merge_all(parts: Iterable[NegativeStats], dim: int) -> NegativeStats:
    """Sum of per-chunk statistics, in the order given (chunk order keeps builds reproducible)."""
    return functools.reduce(stats_lib.merge, parts, NegativeStats.empty(dim))


# -- writing -------------------------------------------------------------------------------------


def plan_manifest(
    *,
    featurizer_identity: dict,
    dim: int,
    grid: tuple[int, int],
    global_dtype: str,
    chunk_size: int,
    planned_count: int,
    source_fingerprint: str,
    source_description: str,
) -> dict:
    """The manifest of a store being built (``status = "building"``), before any chunk lands."""
    if global_dtype not in GLOBAL_DTYPES:
        raise InputError(f"global descriptor dtype must be one of {GLOBAL_DTYPES}, got {global_dtype!r}")
    if chunk_size < 1:
        raise InputError(f"chunk size must be >= 1, got {chunk_size}")
    return {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "status": "building",
        "featurizer": featurizer_identity,
        "dim": int(dim),
        "grid": [int(grid[0]), int(grid[1])],
        "num_patches": int(grid[0] * grid[1]),
        "global_dtype": global_dtype,
        "spatial_dtype": SPATIAL_DTYPE,
        "chunk_size": int(chunk_size),
        "planned_count": int(planned_count),
        "source_fingerprint": source_fingerprint,
        "source": source_description,
    }


def write_chunk(
    root: str,
    index: int,
    start: int,
    glb: Float[np.ndarray, "n D"],
    spatial: Float[np.ndarray, "n P D"],
    ids: Int[np.ndarray, " n"],
    sources: list[str],
    stats: NegativeStats,
    global_dtype: str,
) -> dict:
    """Write one chunk directory atomically; returns its record.

    The chunk's global rows go to ``global.npy`` inside the chunk until the store is finalised
    (or the append completes), when they move into ``global.bin``.
    """
    n = len(ids)
    if glb.shape[0] != n or spatial.shape[0] != n or len(sources) != n:
        raise InputError(
            f"chunk {index}: {glb.shape[0]} global, {spatial.shape[0]} spatial, {n} ids and "
            f"{len(sources)} sources must agree"
        )
    glb = np.ascontiguousarray(glb, dtype=global_dtype)
    payload = {
        "global.npy": _npy_bytes(glb),
        "spatial.npy": _npy_bytes(np.asarray(spatial, SPATIAL_DTYPE)),
        "ids.npy": _npy_bytes(np.asarray(ids, np.int64)),
        "sources.json": json.dumps(list(sources)).encode(),
        "stats.npy": _npy_bytes(stats_to_array(stats)),
    }
    record = {
        "index": int(index),
        "start": int(start),
        "count": int(n),
        "global_sha256": hashlib.sha256(glb.tobytes()).hexdigest(),
        "files": {
            name: {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
            for name, data in payload.items()
            if name != "global.npy"
        },
    }
    base = os.path.join(root, CHUNK_DIR)
    os.makedirs(base, exist_ok=True)
    final = chunk_dir(root, index)
    tmp = os.path.join(base, f".{index:06d}.tmp-{uuid.uuid4().hex}")
    os.makedirs(tmp)
    for name, data in payload.items():
        _write_bytes(os.path.join(tmp, name), data)
    _write_bytes(os.path.join(tmp, RECORD), json.dumps(record, indent=1).encode())
    _fsync_dir(tmp)
    try:
        os.rename(tmp, final)
    except OSError:
        # Another process finished the same chunk first; a valid one stays, ours goes.
        shutil.rmtree(tmp, ignore_errors=True)
        if read_chunk_record(root, index) is None:
            raise
    _fsync_dir(base)
    return record


def read_chunk_record(root: str, index: int) -> dict | None:
    """The record of a completed chunk, or None if the chunk is missing, partial or damaged.

    Checks presence and sizes only (a resume must stay cheap); hashes are checked on open.
    """
    d = chunk_dir(root, index)
    try:
        with open(os.path.join(d, RECORD), "rb") as f:
            record = json.loads(f.read())
        for name, meta in record["files"].items():
            if os.path.getsize(os.path.join(d, name)) != meta["bytes"]:
                return None
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return record


def remove_stale_chunk(root: str, index: int) -> None:
    """Remove a damaged or uncommitted chunk directory and temporaries of ``index``."""
    base = os.path.join(root, CHUNK_DIR)
    if not os.path.isdir(base):
        return
    shutil.rmtree(chunk_dir(root, index), ignore_errors=True)
    prefix = f".{index:06d}.tmp-"
    for name in os.listdir(base):
        if name.startswith(prefix):
            shutil.rmtree(os.path.join(base, name), ignore_errors=True)


def _append_global_rows(root: str, records: list[dict], row_bytes: int, first_row: int) -> None:
    """Append the chunks' ``global.npy`` rows to ``global.bin`` after row ``first_row``.

    Bytes past ``first_row`` (left by an interrupted append) are overwritten, never trusted.
    """
    path = os.path.join(root, GLOBAL_FILE)
    mode = "r+b" if os.path.exists(path) else "w+b"
    with open(path, mode) as f:
        f.truncate(first_row * row_bytes)
        f.seek(first_row * row_bytes)
        for rec in records:
            src = os.path.join(chunk_dir(root, rec["index"]), "global.npy")
            arr = np.load(src, mmap_mode="r")
            data = np.ascontiguousarray(arr).tobytes()
            if hashlib.sha256(data).hexdigest() != rec["global_sha256"]:
                raise FileFormatError(f"{src}: checksum mismatch (chunk {rec['index']} is damaged)")
            f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _drop_chunk_globals(root: str, records: list[dict]) -> None:
    for rec in records:
        with contextlib.suppress(FileNotFoundError):
            os.remove(os.path.join(chunk_dir(root, rec["index"]), "global.npy"))


def _public_record(rec: dict) -> dict:
    return {k: rec[k] for k in ("index", "start", "count", "global_sha256", "files")}


def finalize(root: str) -> dict:
    """Turn a store whose planned chunks have all landed into a complete store.

    Concatenates the chunks' global rows into ``global.bin``, merges the per-chunk statistics in
    chunk order and replaces the manifest. Idempotent; raises FileFormatError naming the first
    missing chunk when the build is not finished.
    """
    with writer_lock(root):
        man = read_manifest(root)
        if man["status"] == "complete":
            # A crash right after the manifest landed can leave the staged rows behind.
            _drop_chunk_globals(root, man["chunks"])
            return man
        size = man["chunk_size"]
        n_chunks = -(-man["planned_count"] // size)
        records = []
        for k in range(n_chunks):
            rec = read_chunk_record(root, k)
            if rec is None:
                raise FileFormatError(
                    f"{chunk_dir(root, k)}: chunk {k} of {n_chunks} is missing or incomplete; "
                    "rerun the build to finish it"
                )
            records.append(rec)
        row_bytes = man["dim"] * np.dtype(man["global_dtype"]).itemsize
        _append_global_rows(root, records, row_bytes, first_row=0)
        parts = [stats_from_array(np.load(os.path.join(chunk_dir(root, r["index"]), "stats.npy"))) for r in records]
        man = dict(man)
        man.update(
            status="complete",
            count=int(sum(r["count"] for r in records)),
            chunks=[_public_record(r) for r in records],
            stats=_stats_json(merge_all(parts, man["dim"])),
        )
        write_json_atomic(os.path.join(root, MANIFEST), man)
        _drop_chunk_globals(root, records)
        return man


def append_chunk(
    root: str,
    glb: Float[np.ndarray, "n D"],
    spatial: Float[np.ndarray, "n P D"],
    sources: list[str],
    stats: NegativeStats,
    featurizer_identity: dict,
    ids: Int[np.ndarray, " n"] | None = None,
) -> dict:
    """Add descriptors to a complete store as one new chunk, without touching existing ones.

    ``ids`` default to ``max(existing ids) + 1, ...``. Raises MismatchError when the featurizer
    identity or the descriptor shape differs from the store's, InputError on duplicate ids.
    Atomic: until the manifest is replaced the store reads as before. Returns the new manifest.
    """
    with writer_lock(root):
        man = read_manifest(root)
        if man["status"] != "complete":
            raise FileFormatError(f"negative store {root!r} is still being built; finish the build before appending")
        if featurizer_identity != man["featurizer"]:
            raise MismatchError(
                f"negative store {root!r} was built with featurizer {man['featurizer']}, "
                f"not {featurizer_identity}: descriptors of different featurizers cannot be mixed"
            )
        n = len(sources)
        want = (man["num_patches"], man["dim"])
        if glb.shape != (n, man["dim"]) or spatial.shape[1:] != want or spatial.shape[0] != n:
            raise MismatchError(
                f"appended descriptors have shapes {glb.shape} and {spatial.shape}; store {root!r} "
                f"holds ({n}, {man['dim']}) and ({n}, {want[0]}, {want[1]})"
            )
        if n == 0:
            raise InputError("nothing to append: no images")
        store = NegativeStore.open(root, lazy_verify=False)
        old_ids = store.ids
        if ids is None:
            first = int(old_ids.max()) + 1 if len(old_ids) else 0
            ids = np.arange(first, first + n, dtype=np.int64)
        ids = np.asarray(ids, np.int64)
        clash = np.intersect1d(ids, old_ids)
        if len(np.unique(ids)) != n or len(clash):
            raise InputError(f"appended ids must be new and unique; already in the store: {clash[:5].tolist()}")
        index = len(man["chunks"])
        # A directory here is the leftover of an append that crashed before its manifest landed.
        remove_stale_chunk(root, index)
        rec = write_chunk(root, index, man["count"], glb, spatial, ids, sources, stats, man["global_dtype"])
        row_bytes = man["dim"] * np.dtype(man["global_dtype"]).itemsize
        _append_global_rows(root, [rec], row_bytes, first_row=man["count"])
        man = dict(man)
        man["chunks"] = man["chunks"] + [_public_record(rec)]
        man["count"] = man["count"] + n
        man["stats"] = _stats_json(merge_all([_stats_from_json(man["stats"]), stats], man["dim"]))
        man["appended"] = man.get("appended", 0) + n
        write_json_atomic(os.path.join(root, MANIFEST), man)
        _drop_chunk_globals(root, [rec])
        return man


# -- reading -------------------------------------------------------------------------------------


class NegativeStore:
    """A complete negative store opened for reading; implements ``DescriptorSource``.

    Use :meth:`open`. ``global_chunk`` returns zero-copy views into ``global.bin``; ``spatial``
    gathers rows chunk by chunk. Thread-safe for reading.
    """

    def __init__(self, root: str, manifest: dict, lazy_verify: bool):
        self.root = root
        self.manifest = manifest
        self.dim: int = manifest["dim"]
        self.num_patches: int = manifest["num_patches"]
        self.grid: tuple[int, int] = tuple(manifest["grid"])
        self.global_dtype = np.dtype(manifest["global_dtype"])
        self.featurizer_identity: dict = manifest["featurizer"]
        self.stats: NegativeStats = _stats_from_json(manifest["stats"])
        self._chunks: list[dict] = manifest["chunks"]
        self._starts = np.asarray([c["start"] for c in self._chunks], np.int64)
        self._count = int(manifest["count"])
        self._lazy = lazy_verify
        self._checked: set[tuple[int, str]] = set()
        self._lock = threading.Lock()
        self._spatial_maps: dict[int, np.ndarray] = {}
        self._ids: np.ndarray | None = None
        self._sources: list[str] | None = None
        path = os.path.join(root, GLOBAL_FILE)
        self._global = (
            np.memmap(path, dtype=self.global_dtype, mode="r", shape=(self._count, self.dim))
            if self._count
            else np.zeros((0, self.dim), self.global_dtype)
        )

    @classmethod
    def open(cls, path: str | os.PathLike, verify: bool = False, lazy_verify: bool = True) -> "NegativeStore":
        """Open the store at ``path``.

        Always checks the manifest, and that every chunk file exists with its recorded size.
        ``verify=True`` also checks every sha256 now; otherwise, with ``lazy_verify``, each chunk
        file is hashed on the first read that touches it. Raises FileFormatError naming the
        missing, truncated or damaged file, or an unfinished build.
        """
        root = os.fspath(path)
        man = read_manifest(root)
        if man.get("status") != "complete":
            raise FileFormatError(
                f"negative store {root!r} is incomplete (the build was interrupted); rerun the same "
                "`vimex negatives build` command to resume it"
            )
        row_bytes = man["dim"] * np.dtype(man["global_dtype"]).itemsize
        gpath = os.path.join(root, GLOBAL_FILE)
        have = os.path.getsize(gpath) if os.path.isfile(gpath) else -1
        if have < man["count"] * row_bytes:
            raise FileFormatError(
                f"{gpath}: {'missing' if have < 0 else f'{have} bytes'}, the manifest needs "
                f"{man['count'] * row_bytes} bytes for {man['count']} global descriptors"
            )
        for rec in man["chunks"]:
            d = chunk_dir(root, rec["index"])
            for name, meta in rec["files"].items():
                p = os.path.join(d, name)
                if not os.path.isfile(p):
                    raise FileFormatError(f"{p}: chunk {rec['index']} file is missing")
                if os.path.getsize(p) != meta["bytes"]:
                    raise FileFormatError(
                        f"{p}: chunk {rec['index']} file has {os.path.getsize(p)} bytes, the manifest "
                        f"records {meta['bytes']} (truncated or damaged)"
                    )
        store = cls(root, man, lazy_verify)
        if verify:
            store.verify()
        return store

    # -- DescriptorSource ------------------------------------------------------------------------
    def __len__(self) -> int:
        return self._count

    @property
    def ids(self) -> Int[np.ndarray, " M"]:
        """(M,) int64 per-image ids, in store order."""
        if self._ids is None:
            parts = [np.load(io.BytesIO(self._read_checked(c, "ids.npy"))) for c in self._chunks]
            self._ids = np.concatenate(parts) if parts else np.zeros(0, np.int64)
        return self._ids

    @property
    def sources(self) -> list[str]:
        """Source strings (file path, COCO annotation) of every image, in store order."""
        if self._sources is None:
            out: list[str] = []
            for c in self._chunks:
                out.extend(json.loads(self._read_checked(c, "sources.json")))
            self._sources = out
        return self._sources

    def global_chunk(self, start: int, stop: int) -> Float[np.ndarray, "n D"]:
        """Global descriptors of images ``start:stop`` as a zero-copy (n, D) view, unit norm."""
        if not 0 <= start <= stop <= self._count:
            raise InputError(f"global_chunk({start}, {stop}) is outside the store's {self._count} images")
        if self._lazy and stop > start:
            k0, k1 = self._chunk_of(np.asarray([start, stop - 1]))
            for k in range(int(k0), int(k1) + 1):
                self._check_global(k)
        return np.asarray(self._global[start:stop])

    def spatial(self, idx: Int[np.ndarray, " n"]) -> Float[np.ndarray, "n P D"]:
        """Spatial descriptors (len(idx), P, D) float16 of images ``idx`` (any order, repeats ok)."""
        idx = np.asarray(idx)
        if idx.ndim != 1 or not np.issubdtype(idx.dtype, np.integer):
            raise InputError(f"spatial() takes a 1-D integer index array, got {idx.dtype} {idx.shape}")
        if idx.size and (idx.min() < 0 or idx.max() >= self._count):
            raise InputError(f"spatial(): indices must lie in [0, {self._count}), got {idx.min()}..{idx.max()}")
        out = np.empty((idx.size, self.num_patches, self.dim), np.float16)
        # Group by chunk, rows ascending inside each, so every memmap is read front to back once.
        chunk = self._chunk_of(idx)
        order = np.lexsort((idx, chunk))
        bounds = np.flatnonzero(np.diff(chunk[order])) + 1
        for sel in np.split(order, bounds) if idx.size else ():
            k = int(chunk[sel[0]])
            out[sel] = self._spatial_map(k)[idx[sel] - self._starts[k]]
        return out

    # -- integrity -------------------------------------------------------------------------------
    def verify(self) -> None:
        """Check every sha256 in the manifest; FileFormatError naming the first damaged file."""
        for k in range(len(self._chunks)):
            self._check_global(k)
            for name in self._chunks[k]["files"]:
                self._check_file(k, name)

    def _chunk_of(self, idx: np.ndarray) -> np.ndarray:
        return np.searchsorted(self._starts, idx, side="right") - 1

    def _check_global(self, k: int) -> None:
        key = (k, GLOBAL_FILE)
        if key in self._checked:
            return
        rec = self._chunks[k]
        row_bytes = self.dim * self.global_dtype.itemsize
        got = _sha256_file(os.path.join(self.root, GLOBAL_FILE), rec["start"] * row_bytes, rec["count"] * row_bytes)
        if got != rec["global_sha256"]:
            raise FileFormatError(
                f"{os.path.join(self.root, GLOBAL_FILE)}: checksum mismatch in rows "
                f"{rec['start']}:{rec['start'] + rec['count']} (chunk {k} is damaged)"
            )
        with self._lock:
            self._checked.add(key)

    def _check_file(self, k: int, name: str, data: bytes | None = None) -> None:
        key = (k, name)
        if key in self._checked:
            return
        rec = self._chunks[k]
        path = os.path.join(chunk_dir(self.root, rec["index"]), name)
        got = hashlib.sha256(data).hexdigest() if data is not None else _sha256_file(path)
        if got != rec["files"][name]["sha256"]:
            raise FileFormatError(f"{path}: checksum mismatch (chunk {k} is damaged)")
        with self._lock:
            self._checked.add(key)

    def _read_checked(self, rec: dict, name: str) -> bytes:
        path = os.path.join(chunk_dir(self.root, rec["index"]), name)
        with open(path, "rb") as f:
            data = f.read()
        # The bytes are in memory anyway, so hashing them costs nothing extra.
        self._check_file(rec["index"], name, data)
        return data

    def _spatial_map(self, k: int) -> np.ndarray:
        mm = self._spatial_maps.get(k)
        if mm is None:
            if self._lazy:
                self._check_file(k, "spatial.npy")
            path = os.path.join(chunk_dir(self.root, self._chunks[k]["index"]), "spatial.npy")
            try:
                mm = np.load(path, mmap_mode="r")
            except ValueError as err:
                raise FileFormatError(f"{path}: not a .npy array ({err})") from None
            want = (self._chunks[k]["count"], self.num_patches, self.dim)
            if mm.shape != want:
                raise FileFormatError(f"{path}: shape {mm.shape}, the manifest says {want}")
            with self._lock:
                self._spatial_maps[k] = mm
        return mm

    # -- summaries -------------------------------------------------------------------------------
    @property
    def c_mean(self) -> float:
        """Mean descriptor inner product between two different negative images (exact, M >= 2)."""
        return stats_lib.c_mean(self.stats)

    def size_on_disk(self) -> int:
        """Bytes of all files in the store directory."""
        total = 0
        for dirpath, _, files in os.walk(self.root):
            total += sum(os.path.getsize(os.path.join(dirpath, f)) for f in files)
        return total

    def __repr__(self) -> str:
        return (
            f"NegativeStore({self.root!r}, {self._count} images, D={self.dim}, P={self.num_patches}, "
            f"featurizer={self.featurizer_identity.get('name')!r})"
        )
