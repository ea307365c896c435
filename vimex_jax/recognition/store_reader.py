"""Reading a negative store (layout: :mod:`vimex_jax.recognition.store_format`).

:class:`NegativeStore` implements ``DescriptorSource`` over a complete store. Every read is a
bounded ``os.preadv`` into a fresh buffer whose length is checked, so a file damaged or
truncated under an open store raises :class:`FileFormatError` rather than faulting a memory
map. Each chunk's bytes are hashed on the first read that touches them (``lazy_verify``), so a
flipped byte is found before it can change an answer.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import threading

import numpy as np
from jaxtyping import Float, Int

from vimex_jax import storage
from vimex_jax.errors import FileFormatError, InputError
from vimex_jax.recognition import stats as stats_lib
from vimex_jax.recognition.stats import NegativeStats
from vimex_jax.recognition.store_format import GLOBAL_FILE, SPATIAL_DTYPE, chunk_dir, read_manifest, stats_from_json

_HEADER_BYTES = 4096  # .npy headers written by NumPy are 128 bytes (a few KB at most)


def read_exact(path: str, offset: int, nbytes: int) -> np.ndarray:
    """``nbytes`` bytes of ``path`` from ``offset`` as a uint8 array; FileFormatError if fewer exist."""
    buf = np.empty(nbytes, np.uint8)
    view = memoryview(buf)
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        raise FileFormatError(f"{path}: missing (the negative store is damaged)") from None
    try:
        done = 0
        while done < nbytes:
            got = os.preadv(fd, [view[done:]], offset + done)
            if got == 0:
                raise FileFormatError(
                    f"{path}: truncated ({offset + done} bytes, reading needs {offset + nbytes}); the store is damaged"
                )
            done += got
    finally:
        os.close(fd)
    return buf


def _npy_header(path: str, head: bytes) -> tuple[tuple[int, ...], np.dtype, int]:
    """(shape, dtype, data offset) of a C-order .npy file from its first bytes."""
    f = io.BytesIO(head)
    try:
        version = np.lib.format.read_magic(f)
        read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, fortran, dtype = read(f)
    except Exception as err:  # NumPy raises ValueError/OSError/SyntaxError for a bad header
        raise FileFormatError(f"{path}: not a .npy array ({err})") from None
    if fortran:
        raise FileFormatError(f"{path}: Fortran-order array, the store writes C order")
    return tuple(shape), dtype, f.tell()


class NegativeStore:
    """A complete negative store opened for reading; implements ``DescriptorSource``.

    Use :meth:`open` (or :meth:`from_arrays` to make one). ``global_chunk`` returns rows of
    ``global.bin``; ``spatial`` gathers rows chunk by chunk. Thread-safe for reading.
    """

    def __init__(self, root: str, manifest: dict, lazy_verify: bool):
        self.root = root
        self.manifest = manifest
        try:
            self.dim: int = int(manifest["dim"])
            self.num_patches: int = int(manifest["num_patches"])
            self.grid: tuple[int, int] = (int(manifest["grid"][0]), int(manifest["grid"][1]))
            self.global_dtype = np.dtype(manifest["global_dtype"])
            self.featurizer_identity: dict = manifest["featurizer"]
            self.stats: NegativeStats = stats_from_json(manifest["stats"])
            self._chunks: list[dict] = manifest["chunks"]
            self._starts = np.asarray([int(c["start"]) for c in self._chunks], np.int64)
            counts = np.asarray([int(c["count"]) for c in self._chunks], np.int64)
            in_order = [int(c["index"]) for c in self._chunks] == list(range(len(self._chunks)))
            self._count = int(manifest["count"])
        except (KeyError, TypeError, ValueError, IndexError) as err:
            raise FileFormatError(f"{os.path.join(root, 'manifest.json')}: incomplete manifest ({type(err).__name__}: {err})") from None
        ends = np.cumsum(counts)
        if (self.grid[0] * self.grid[1] != self.num_patches or self.global_dtype.name not in ("float16", "float32")
                or self.stats.sum_mean.shape != (self.dim,) or (ends[-1] if len(ends) else 0) != self._count
                or not np.array_equal(self._starts, ends - counts) or (counts < 1).any() or not in_order):
            raise FileFormatError(f"{os.path.join(root, 'manifest.json')}: inconsistent manifest (dims, dtype or chunk rows)")
        self._row_bytes = self.dim * self.global_dtype.itemsize
        self._lazy = lazy_verify
        self._checked: set[tuple[int, str]] = set()
        self._lock = threading.Lock()
        self._spatial_offsets: dict[int, int] = {}
        self._ids: np.ndarray | None = None
        self._sources: list[str] | None = None

    @classmethod
    def open(cls, path: str | os.PathLike, verify: bool = False, lazy_verify: bool = True) -> "NegativeStore":
        """Open the store at ``path``.

        Always checks the manifest, and that every chunk file exists with its recorded size.
        ``verify=True`` also checks every sha256 now; otherwise, with ``lazy_verify``, each chunk
        is hashed on the first read that touches it. Raises FileFormatError naming the
        missing, truncated or damaged file, or an unfinished build.
        """
        root = os.fspath(path)
        man = read_manifest(root)
        if man.get("status") != "complete":
            raise FileFormatError(
                f"negative store {root!r} is incomplete (the build was interrupted); rerun the same "
                "`vimex negatives build` command to resume it"
            )
        store = cls(root, man, lazy_verify)
        gpath = os.path.join(root, GLOBAL_FILE)
        have = os.path.getsize(gpath) if os.path.isfile(gpath) else -1
        if have < store._count * store._row_bytes:
            raise FileFormatError(
                f"{gpath}: {'missing' if have < 0 else f'{have} bytes'}, the manifest needs "
                f"{store._count * store._row_bytes} bytes for {store._count} global descriptors"
            )
        for rec in store._chunks:
            try:
                table = {name: (int(meta["bytes"]), None) for name, meta in rec["files"].items()}
            except (KeyError, TypeError, ValueError, AttributeError) as err:
                raise FileFormatError(f"{os.path.join(root, 'manifest.json')}: incomplete chunk record ({err})") from None
            storage.check_files(chunk_dir(root, int(rec["index"])), table, f"negative store's chunk {rec['index']}")
        if verify:
            store.verify()
        return store

    @classmethod
    def from_arrays(cls, path: str | os.PathLike, glb, spatial, **kwargs) -> "NegativeStore":
        """Make a store at ``path`` from descriptors computed elsewhere: see
        :func:`vimex_jax.recognition.store.write_arrays` for the arguments and checks."""
        from vimex_jax.recognition import store

        return store.write_arrays(path, glb, spatial, **kwargs)

    # -- DescriptorSource ------------------------------------------------------------------------
    def __len__(self) -> int:
        return self._count

    @property
    def ids(self) -> Int[np.ndarray, " M"]:
        """(M,) int64 per-image ids, in store order."""
        if self._ids is None:
            parts = []
            for c in self._chunks:
                path = self._path(c, "ids.npy")
                try:
                    arr = np.load(io.BytesIO(self._read_checked(c, "ids.npy")), allow_pickle=False)
                except (ValueError, OSError, EOFError) as err:
                    raise FileFormatError(f"{path}: not a .npy array ({err})") from None
                if arr.shape != (c["count"],) or arr.dtype != np.int64:
                    raise FileFormatError(f"{path}: {arr.dtype} {arr.shape}, the manifest says int64 ({c['count']},)")
                parts.append(arr)
            self._ids = np.concatenate(parts) if parts else np.zeros(0, np.int64)
        return self._ids

    @property
    def sources(self) -> list[str]:
        """Source strings (file path, COCO annotation) of every image, in store order."""
        if self._sources is None:
            out: list[str] = []
            for c in self._chunks:
                try:
                    got = json.loads(self._read_checked(c, "sources.json"))
                except ValueError as err:
                    raise FileFormatError(f"{self._path(c, 'sources.json')}: not readable JSON ({err})") from None
                if not isinstance(got, list) or len(got) != c["count"]:
                    raise FileFormatError(f"{self._path(c, 'sources.json')}: not a list of {c['count']} sources")
                out.extend(got)
            self._sources = out
        return self._sources

    def global_chunk(self, start: int, stop: int) -> Float[np.ndarray, "n D"]:
        """Global descriptors of images ``start:stop`` as a C-contiguous (n, D) array, unit norm.

        One bounded read; with ``lazy_verify`` a chunk not yet hashed is read whole (the range
        grows to its borders) and hashed from that buffer, so verifying costs no extra read.
        """
        if not 0 <= start <= stop <= self._count:
            raise InputError(f"global_chunk({start}, {stop}) is outside the store's {self._count} images")
        lo, hi = start, stop
        todo: list[int] = []
        if self._lazy and stop > start:
            k0, k1 = self._chunk_of(np.asarray([start, stop - 1]))
            todo = [k for k in range(int(k0), int(k1) + 1) if (k, GLOBAL_FILE) not in self._checked]
            if todo:
                lo = min(lo, int(self._starts[todo[0]]))
                last = self._chunks[todo[-1]]
                hi = max(hi, int(last["start"]) + int(last["count"]))
        path = os.path.join(self.root, GLOBAL_FILE)
        buf = read_exact(path, lo * self._row_bytes, (hi - lo) * self._row_bytes)
        for k in todo:
            rec = self._chunks[k]
            a = (int(rec["start"]) - lo) * self._row_bytes
            self._check_global(k, buf[a : a + int(rec["count"]) * self._row_bytes])
        rows = buf.view(self.global_dtype).reshape(hi - lo, self.dim)
        return rows[start - lo : stop - lo]

    def spatial(self, idx: Int[np.ndarray, " n"]) -> Float[np.ndarray, "n P D"]:
        """Spatial descriptors (len(idx), P, D) float16 of images ``idx`` (any order, repeats ok)."""
        idx = np.asarray(idx)
        if idx.ndim != 1 or not np.issubdtype(idx.dtype, np.integer):
            raise InputError(f"spatial() takes a 1-D integer index array, got {idx.dtype} {idx.shape}")
        if idx.size and (idx.min() < 0 or idx.max() >= self._count):
            raise InputError(f"spatial(): indices must lie in [0, {self._count}), got {idx.min()}..{idx.max()}")
        out = np.empty((idx.size, self.num_patches, self.dim), np.float16)
        # Group by chunk, rows ascending inside each, so every file is read front to back once.
        chunk = self._chunk_of(idx)
        order = np.lexsort((idx, chunk))
        bounds = np.flatnonzero(np.diff(chunk[order])) + 1
        for sel in np.split(order, bounds) if idx.size else ():
            k = int(chunk[sel[0]])
            out[sel] = self._spatial_rows(k, idx[sel] - self._starts[k])
        return out

    # -- integrity -------------------------------------------------------------------------------
    def verify(self) -> None:
        """Check every sha256 in the manifest; FileFormatError naming the first damaged file."""
        for k, rec in enumerate(self._chunks):
            self._check_global(k)
            for name in rec["files"]:
                self._check_file(k, name)

    def _path(self, rec: dict, name: str) -> str:
        return os.path.join(chunk_dir(self.root, int(rec["index"])), name)

    def _chunk_of(self, idx: np.ndarray) -> np.ndarray:
        return np.searchsorted(self._starts, idx, side="right") - 1

    def _mark(self, key: tuple[int, str]) -> None:
        with self._lock:
            self._checked.add(key)

    def _check_global(self, k: int, data: np.ndarray | None = None) -> None:
        """Hash chunk ``k``'s rows of global.bin (``data``: those bytes, already read)."""
        key = (k, GLOBAL_FILE)
        if key in self._checked:
            return
        rec = self._chunks[k]
        path = os.path.join(self.root, GLOBAL_FILE)
        if data is None:
            data = read_exact(path, int(rec["start"]) * self._row_bytes, int(rec["count"]) * self._row_bytes)
        if hashlib.sha256(data).hexdigest() != rec["global_sha256"]:
            raise FileFormatError(
                f"{path}: checksum mismatch in rows {rec['start']}:{rec['start'] + rec['count']} (chunk {k} is damaged)"
            )
        self._mark(key)

    def _check_file(self, k: int, name: str, data: bytes | np.ndarray | None = None) -> None:
        key = (k, name)
        if key in self._checked:
            return
        rec = self._chunks[k]
        path = self._path(rec, name)
        got = hashlib.sha256(data).hexdigest() if data is not None else storage.sha256_file(path)
        if got != rec["files"][name]["sha256"]:
            raise FileFormatError(f"{path}: checksum mismatch (chunk {k} is damaged)")
        self._mark(key)

    def _read_checked(self, rec: dict, name: str) -> bytes:
        data = read_exact(self._path(rec, name), 0, int(rec["files"][name]["bytes"])).tobytes()
        # The bytes are in memory anyway, so hashing them costs nothing extra.
        self._check_file(int(rec["index"]), name, data)
        return data

    def _spatial_rows(self, k: int, rows: np.ndarray) -> np.ndarray:
        """Rows ``rows`` (ascending, repeats ok) of chunk ``k``'s spatial.npy, (n, P, D) float16."""
        rec = self._chunks[k]
        path = self._path(rec, "spatial.npy")
        size = int(rec["files"]["spatial.npy"]["bytes"])
        whole = None
        if self._lazy and (k, "spatial.npy") not in self._checked:
            whole = read_exact(path, 0, size)
            self._check_file(k, "spatial.npy", whole)
        offset = self._spatial_offsets.get(k)
        if offset is None:
            head = whole[:_HEADER_BYTES] if whole is not None else read_exact(path, 0, min(size, _HEADER_BYTES))
            shape, dtype, offset = _npy_header(path, head.tobytes())
            want = (int(rec["count"]), self.num_patches, self.dim)
            if shape != want or dtype != np.dtype(SPATIAL_DTYPE) or offset + int(np.prod(want)) * 2 != size:
                raise FileFormatError(f"{path}: {dtype} {shape}, the manifest says {SPATIAL_DTYPE} {want}")
            with self._lock:
                self._spatial_offsets[k] = offset
        row_bytes = self.num_patches * self.dim * 2
        if whole is not None:
            return whole[offset:].view(np.float16).reshape(-1, self.num_patches, self.dim)[rows]
        # One read per run of consecutive rows.
        uniq, inverse = np.unique(rows, return_inverse=True)
        got = np.empty((len(uniq), self.num_patches, self.dim), np.float16)
        breaks = np.flatnonzero(np.diff(uniq) != 1) + 1
        for run, pos in zip(np.split(uniq, breaks), np.split(np.arange(len(uniq)), breaks)):
            data = read_exact(path, offset + int(run[0]) * row_bytes, len(run) * row_bytes)
            got[pos] = data.view(np.float16).reshape(len(run), self.num_patches, self.dim)
        return got[inverse]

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
