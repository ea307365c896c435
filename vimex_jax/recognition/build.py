"""Building a negative store from an image collection: resumable, sharded, one pass (section 4).

A build plans ``ceil(M / chunk)`` chunks from the collection's item list, then featurizes the
chunks it does not find finished. Each chunk lands atomically (``store.write_chunk``); its
statistics (Σ m_a, Σ |m_a|² over the images' mean spatial descriptors, in float64 from the
float32 descriptors) are computed in the same pass. When all chunks exist, ``store.finalize``
merges them. Killing a build at any point and rerunning the same call redoes only the chunk in
flight, and the result equals an uninterrupted build: chunk contents depend only on the item
list, and the statistics are merged in chunk order.

With ``jax.distributed`` running, each process builds its own chunk range on its local devices
(``sharding.process_chunks``) and process 0 finalises after a barrier.
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Callable, NamedTuple

import numpy as np

from vimex_jax import datasets
from vimex_jax.errors import InputError, MismatchError
from vimex_jax.features.base import Featurizer
from vimex_jax.recognition import sharding, store
from vimex_jax.recognition import stats as stats_lib
from vimex_jax.recognition.stats import NegativeStats


@dataclasses.dataclass(frozen=True)
class BuildConfig:
    """How a store is built. All fields are static.

    chunk: images per chunk file (the unit of atomic writes, resumption and lazy hashing).
    batch: images per featurizer call (padded to a multiple of the device count).
    dtype: storage dtype of the global descriptors, "float16" or "float32" (spatial: float16).
    canvas: side of the square canvas images are batched on; 0 means 2 × image_size.
    workers: image-decoding threads.
    """

    chunk: int = 1024
    batch: int = 32
    dtype: str = "float16"
    canvas: int = 0
    workers: int = 4

    def validate(self) -> None:
        for name in ("chunk", "batch", "workers"):
            if getattr(self, name) < 1:
                raise InputError(f"--{name} must be >= 1, got {getattr(self, name)}")
        if self.canvas < 0:
            raise InputError(f"canvas must be >= 0, got {self.canvas}")
        if self.dtype not in store.GLOBAL_DTYPES:
            raise InputError(f"--dtype must be one of {', '.join(store.GLOBAL_DTYPES)}, got {self.dtype!r}")

    def canvas_for(self, featurizer: Featurizer) -> int:
        return self.canvas or 2 * featurizer.image_size


class BuildResult(NamedTuple):
    """What this build call (this process) did.

    count: images in the store; chunks_written / chunks_skipped: of this process's share of
    the chunks, those it featurized and those it found finished; images_per_second counts the
    images this call featurized.
    """

    path: str
    count: int
    chunks_written: int
    chunks_skipped: int
    images_written: int
    seconds: float
    images_per_second: float


def featurize_items(
    describer: sharding.ShardedDescriber,
    items: datasets.ImageCollection,
    indices: range,
    config: BuildConfig,
    on_batch: Callable[[int], None] | None = None,
) -> tuple[np.ndarray, np.ndarray, NegativeStats]:
    """Global (n, D) float32, spatial (n, P, D) float16 and stats of ``items[indices]``.

    The statistics come from the float32 spatial descriptors, in the same pass.

    Raises InputError naming an item whose mask is empty (it has no crop to describe).
    """
    canvas = config.canvas_for(describer.featurizer)
    glbs, spats = [], []
    stats = NegativeStats.empty(describer.featurizer.dim)
    for batch in datasets.iter_batches(items, indices, config.batch, canvas, config.workers):
        out = describer(batch.images, batch.masks)
        bad = batch.valid & ~out.valid
        if bad.any():
            raise InputError(f"image {batch.sources[int(np.argmax(bad))]!r} has an empty mask")
        keep = batch.valid
        glbs.append(out.glb[keep])
        stats = stats_lib.accumulate(stats, out.spatial[keep])
        # Stored as float16 anyway; converting per batch halves a chunk's peak memory.
        spats.append(out.spatial[keep].astype(store.SPATIAL_DTYPE))
        if on_batch is not None:
            on_batch(int(keep.sum()))
    return np.concatenate(glbs), np.concatenate(spats), stats


def _difference(key: str, old, new) -> str:
    if isinstance(old, dict) and isinstance(new, dict):
        sub = [k for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]
        return "; ".join(f"{key}.{k}: store has {old.get(k)!r}, this build {new.get(k)!r}" for k in sub)
    if key == "source_fingerprint":
        return "the image list differs (other files, masks, annotations or --limit)"
    return f"{key}: store has {old!r}, this build {new!r}"


def _check_plan(root: str, plan: dict) -> dict | None:
    """The existing manifest if it was planned like ``plan``; None if there is none yet."""
    if not os.path.exists(os.path.join(root, store.MANIFEST)):
        if os.path.isdir(root) and any(not n.startswith(".") for n in os.listdir(root)):
            raise InputError(f"output {root!r} exists and is not a negative store; choose a new --out")
        return None
    man = store.read_manifest(root)
    keys = [k for k in plan if k != "status" and man.get(k) != plan[k]]
    if keys:
        detail = "; ".join(_difference(k, man.get(k), plan[k]) for k in keys)
        raise MismatchError(
            f"negative store {root!r} was started with different settings ({detail}); rerun with "
            "the original ones to resume, or choose a new --out"
        )
    return man


def build_store(
    items: datasets.ImageCollection,
    featurizer: Featurizer,
    out: str | os.PathLike,
    config: BuildConfig = BuildConfig(),
    *,
    devices=None,
    progress: bool = True,
    on_chunk: Callable[[int, dict], None] | None = None,
) -> BuildResult:
    """Build (or resume building) the negative store at ``out`` from ``items``.

    Featurizes with ``featurizer`` sharded over ``devices`` (default: all local devices) and,
    under ``jax.distributed``, over processes. ``on_chunk(index, record)`` runs after each chunk
    lands. Raises MismatchError when ``out`` holds a store started with other settings or
    items, InputError for bad settings or an empty mask, FileFormatError for unreadable images.
    """
    config.validate()
    root = os.fspath(out)
    info = sharding.process_info()
    n = len(items)
    if n == 0:
        raise InputError("no images to build a store from")
    plan = store.plan_manifest(
        featurizer_identity=featurizer.identity(),
        dim=featurizer.dim,
        grid=featurizer.grid,
        global_dtype=config.dtype,
        chunk_size=config.chunk,
        planned_count=n,
        source_fingerprint=datasets.fingerprint(items),
        source_description=items.description,
    )
    if info.index == 0:
        if _check_plan(root, plan) is None:
            os.makedirs(root, exist_ok=True)
            store.write_json_atomic(os.path.join(root, store.MANIFEST), plan)
    sharding.barrier("vimex-store-plan")
    man = _check_plan(root, plan)
    n_chunks = -(-n // config.chunk)
    t0 = time.perf_counter()
    written = images = 0
    mine = sharding.process_chunks(n_chunks, info)
    todo = [] if man["status"] == "complete" else [k for k in mine if store.read_chunk_record(root, k) is None]
    if todo:
        from tqdm import tqdm

        describer = sharding.ShardedDescriber(featurizer, devices)
        sizes = {k: min(n, (k + 1) * config.chunk) - k * config.chunk for k in todo}
        desc = "featurizing" if info.count == 1 else f"featurizing (process {info.index}/{info.count})"
        with tqdm(total=sum(sizes.values()), unit="img", desc=desc, disable=not progress, smoothing=0.1) as bar:
            for k in todo:
                store.remove_stale_chunk(root, k)
                lo = k * config.chunk
                glb, spatial, stats = featurize_items(
                    describer, items, range(lo, lo + sizes[k]), config, on_batch=bar.update
                )
                ids = items.ids[lo : lo + sizes[k]]
                sources = items.sources[lo : lo + sizes[k]]
                record = store.write_chunk(root, k, lo, glb, spatial, ids, sources, stats, config.dtype)
                written += 1
                images += sizes[k]
                if on_chunk is not None:
                    on_chunk(k, record)
    sharding.barrier("vimex-store-chunks")
    if info.index == 0:
        man = store.finalize(root)
    sharding.barrier("vimex-store-final")
    seconds = time.perf_counter() - t0
    return BuildResult(root, n, written, len(mine) - written, images, seconds, images / seconds if seconds > 0 else 0.0)


def append_images(
    path: str | os.PathLike,
    items: datasets.ImageCollection,
    featurizer: Featurizer,
    config: BuildConfig = BuildConfig(),
    *,
    devices=None,
) -> store.NegativeStore:
    """Add user negatives (e.g. photos of other cups) to a complete store without rebuilding it.

    One new chunk per ``config.chunk`` images, each appended atomically; new ids continue after
    the store's largest id. Raises MismatchError for another featurizer or dtype.
    """
    config.validate()
    root = os.fspath(path)
    man = store.read_manifest(root)
    if featurizer.identity() != man["featurizer"]:
        raise MismatchError(
            f"negative store {root!r} was built with featurizer {man['featurizer'].get('name')!r} "
            f"({man['featurizer']}); cannot append descriptors of {featurizer.identity()}"
        )
    describer = sharding.ShardedDescriber(featurizer, devices)
    for lo in range(0, len(items), config.chunk):
        idx = range(lo, min(len(items), lo + config.chunk))
        glb, spatial, stats = featurize_items(describer, items, idx, config)
        glb = glb.astype(man["global_dtype"])
        store.append_chunk(root, glb, spatial, [items.sources[i] for i in idx], stats, featurizer.identity())
    return store.NegativeStore.open(root)
