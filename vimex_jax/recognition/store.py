"""Writing negative stores: planned builds chunk by chunk, appends, and stores made from arrays.

The layout and its guarantees are in :mod:`vimex_jax.recognition.store_format`; reading is
:class:`~vimex_jax.recognition.store_reader.NegativeStore` (re-exported here, with the layout's
names, so ``store.NegativeStore``, ``store.MANIFEST``, ``store.read_manifest`` keep working).

Every chunk is validated before it is written: global and spatial descriptors must agree with
the store's D and P, be finite and be unit vectors (within :data:`UNIT_TOLERANCE`); a NaN row
would silently drop out of every search and a non-unit one would give distances outside
[0, 2], so both are refused with InputError naming the chunk and the row.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import shutil

import numpy as np
from jaxtyping import Float, Int

from vimex_jax import storage
from vimex_jax.errors import FileFormatError, InputError, MismatchError
from vimex_jax.recognition import stats as stats_lib
from vimex_jax.recognition.stats import NegativeStats
from vimex_jax.recognition.store_format import (  # noqa: F401  (re-exported)
    CHUNK_DIR,
    CHUNK_FILES,
    FORMAT,
    FORMAT_VERSION,
    GLOBAL_DTYPES,
    GLOBAL_FILE,
    MANIFEST,
    RECORD,
    SPATIAL_DTYPE,
    chunk_dir,
    merge_all,
    read_manifest,
    stats_from_array,
    stats_from_json,
    stats_json,
    stats_to_array,
    write_json_atomic,
    write_manifest,
    writer_lock,
)
from vimex_jax.recognition.store_reader import NegativeStore  # noqa: F401  (re-exported)

# |‖x‖ - 1| above this is refused: float16 rounding of a unit vector stays well below 1e-2.
UNIT_TOLERANCE = 1e-2
ZERO_NORM = 1e-6  # below this a descriptor counts as the zero vector
_CHECK_ROWS = 64  # rows per block when validating (bounds the float32 temporaries)


def _npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(arr), allow_pickle=False)
    return buf.getvalue()


def _first_bad_row(x: np.ndarray) -> tuple[int, str] | None:
    """(row, what is wrong) of the first row of ``x`` (n, ..., D) with a non-finite vector, or one
    neither unit nor zero."""
    for lo in range(0, len(x), _CHECK_ROWS):
        block = np.asarray(x[lo : lo + _CHECK_ROWS], np.float32)
        finite = np.isfinite(block).reshape(len(block), -1).all(axis=1)
        if not finite.all():
            return lo + int(np.argmin(finite)), "NaN or inf values"
        norm = np.sqrt(np.square(block).sum(axis=-1)).reshape(len(block), -1)
        # A zero vector is what L2 normalisation makes of an empty patch (no colour, no
        # gradient): it carries no similarity either way, so it is allowed beside unit vectors.
        off = np.where(norm < ZERO_NORM, 0.0, np.abs(norm - 1.0)).max(axis=1)
        if (off > UNIT_TOLERANCE).any():
            r = int(np.argmax(off > UNIT_TOLERANCE))
            worst = norm[r][np.argmax(np.abs(norm[r] - 1.0))]
            return lo + r, f"a descriptor of norm {worst:.4g} (descriptors must be unit vectors, or zero: L2-normalise them)"
    return None


def check_chunk_arrays(where: str, glb, spatial, dim: int, num_patches: int) -> None:
    """Raise InputError naming ``where`` unless (n, D) ``glb`` and (n, P, D) ``spatial`` fit
    the store's D = ``dim`` and P = ``num_patches`` and hold finite unit vectors."""
    glb, spatial = np.asarray(glb), np.asarray(spatial)
    if glb.ndim != 2 or spatial.ndim != 3 or glb.shape[0] != spatial.shape[0]:
        raise InputError(f"{where}: global descriptors must be (n, D) and spatial (n, P, D), got {glb.shape} and {spatial.shape}")
    if glb.shape[1] != dim or spatial.shape[1:] != (num_patches, dim):
        raise InputError(
            f"{where}: global descriptors {glb.shape} and spatial {spatial.shape} do not fit the store's "
            f"D = {dim}, P = {num_patches} (global and spatial must have the same descriptor size)"
        )
    for name, x in (("global", glb), ("spatial", spatial)):
        bad = _first_bad_row(x)
        if bad is not None:
            raise InputError(f"{where}: image {bad[0]} has {name} {bad[1]}")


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
    (or the append completes), when they move into ``global.bin``. Raises InputError when the
    arrays do not fit the store's manifest or hold NaN or non-unit descriptors (module
    docstring), before anything is written.
    """
    n = len(ids)
    if len(glb) != n or len(spatial) != n or len(sources) != n:
        raise InputError(
            f"chunk {index}: {len(glb)} global, {len(spatial)} spatial, {n} ids and "
            f"{len(sources)} sources must agree"
        )
    man = read_manifest(root)
    glb = np.ascontiguousarray(glb, dtype=global_dtype)
    spatial = np.ascontiguousarray(spatial, dtype=SPATIAL_DTYPE)
    check_chunk_arrays(f"chunk {index} of negative store {root!r}", glb, spatial, man["dim"], man["num_patches"])
    payload = {
        "global.npy": _npy_bytes(glb),
        "spatial.npy": _npy_bytes(spatial),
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
    try:
        with storage.atomic_directory(chunk_dir(root, index), replace=False) as tmp:
            for name, data in payload.items():
                storage.write_synced(tmp / name, data)
            storage.write_synced(tmp / RECORD, json.dumps(record, indent=1).encode())
    except FileExistsError:
        # Another process finished the same chunk first; a valid one stays, ours goes.
        if read_chunk_record(root, index) is None:
            raise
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
            try:  # one chunk's rows: read, not memory-mapped (a damaged file is an error, not SIGBUS)
                data = np.ascontiguousarray(np.load(src, allow_pickle=False)).tobytes()
            except (OSError, ValueError, EOFError) as err:
                raise FileFormatError(f"{src}: unreadable staged rows of chunk {rec['index']} ({err})") from None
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
            stats=stats_json(merge_all(parts, man["dim"])),
        )
        write_manifest(root, man)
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
        man["stats"] = stats_json(merge_all([stats_from_json(man["stats"]), stats], man["dim"]))
        man["appended"] = man.get("appended", 0) + n
        write_manifest(root, man)
        _drop_chunk_globals(root, [rec])
        return man




def write_arrays(
    path: str | os.PathLike,
    glb: Float[np.ndarray, "M D"],
    spatial: Float[np.ndarray, "M P D"],
    *,
    featurizer: dict,
    grid: tuple[int, int] | None = None,
    ids: Int[np.ndarray, " M"] | None = None,
    sources: list[str] | None = None,
    dtype: str = "float16",
    chunk_size: int = 1024,
) -> NegativeStore:
    """Make a complete store at ``path`` from descriptors computed elsewhere; returns it opened.

    ``glb`` (M, D) and ``spatial`` (M, P, D) or (M, h, w, D) unit descriptors; ``featurizer``
    the identity dict of what made them (``Featurizer.identity()``: tasks and appends compare
    it); ``grid`` (h, w) with h·w = P (default: from a 4-D ``spatial``, the identity's
    ``grid``, or the square root of P); ``ids`` default 0..M-1; ``sources`` default
    ``"array:i"``. Raises InputError for an existing non-empty ``path``, inconsistent shapes,
    duplicate ids or NaN / non-unit descriptors.
    """
    root = os.fspath(path)
    if os.path.exists(root) and (not os.path.isdir(root) or os.listdir(root)):
        raise InputError(f"{root!r} exists and is not empty; choose a new store path")
    if not isinstance(featurizer, dict):
        raise InputError(f"featurizer must be an identity dict (Featurizer.identity()), got {type(featurizer).__name__}")
    glb, spatial = np.asarray(glb), np.asarray(spatial)
    if spatial.ndim == 4:
        grid = grid or spatial.shape[1:3]
        spatial = spatial.reshape(spatial.shape[0], -1, spatial.shape[-1])
    if glb.ndim != 2 or spatial.ndim != 3 or len(glb) != len(spatial) or glb.shape[1] != spatial.shape[2]:
        raise InputError(f"global descriptors {glb.shape} and spatial {spatial.shape} must be (M, D) and (M, P, D)")
    m, p, d = spatial.shape
    if m == 0:
        raise InputError("no descriptors: a store needs at least one image")
    if grid is None:
        grid = featurizer.get("grid") or ((int(round(p**0.5)),) * 2 if round(p**0.5) ** 2 == p else None)
    if grid is None or len(grid) != 2 or int(grid[0]) * int(grid[1]) != p:
        raise InputError(f"grid {grid} does not give the P = {p} spatial descriptors per image; pass grid=(h, w)")
    ids = np.arange(m, dtype=np.int64) if ids is None else np.asarray(ids)
    if ids.shape != (m,) or not np.issubdtype(ids.dtype, np.integer) or len(np.unique(ids)) != m:
        raise InputError(f"ids must be {m} unique integers, got {ids.dtype} {ids.shape}")
    sources = [f"array:{i}" for i in range(m)] if sources is None else [str(x) for x in sources]
    if len(sources) != m:
        raise InputError(f"sources must name all {m} images, got {len(sources)}")
    check_chunk_arrays("descriptors", glb, spatial, d, p)
    fingerprint = hashlib.sha256()
    for a in (glb, spatial, ids):
        fingerprint.update(np.ascontiguousarray(a).tobytes())
    plan = plan_manifest(
        featurizer_identity=featurizer, dim=d, grid=(int(grid[0]), int(grid[1])), global_dtype=dtype,
        chunk_size=chunk_size, planned_count=m, source_fingerprint=fingerprint.hexdigest(),
        source_description=f"{m} descriptor arrays",
    )
    os.makedirs(root, exist_ok=True)
    write_manifest(root, plan)
    for k, lo in enumerate(range(0, m, chunk_size)):
        sl = slice(lo, min(m, lo + chunk_size))
        st = stats_lib.accumulate(NegativeStats.empty(d), np.asarray(spatial[sl], np.float32))
        write_chunk(root, k, lo, glb[sl], spatial[sl], ids[sl], sources[sl], st, dtype)
    finalize(root)
    return NegativeStore.open(root)
