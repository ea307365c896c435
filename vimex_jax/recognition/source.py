"""Where exemplar descriptors come from: the protocol every descriptor set implements.

Recognition (paper section 5.1) reads a descriptor set in two ways: all global descriptors, in
chunks, for the appearance stage; and the spatial descriptors of a few chosen images for the
transport stage. :class:`DescriptorSource` is that contract. :class:`ArraySource` holds a set
in memory (the positives, tests, small negative sets); the on-disk negative store
(``recognition/store.py``) implements the same protocol and fetches chunks from disk.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
from jaxtyping import Float, Int

from vimex_jax.errors import InputError, MismatchError
from vimex_jax.recognition.distance import check_descriptors


@runtime_checkable
class DescriptorSource(Protocol):
    """M images' descriptors: D-dim unit global vectors and P unit spatial vectors per image.

    ``global_chunk(start, stop)`` returns rows [start, stop) as (n, D) float16/float32;
    ``spatial(idx)`` returns (len(idx), P, D) float16/float32 for store indices ``idx`` (any
    order, repeats allowed); ``ids`` are stable int64 image ids, unique within a source;
    ``weights(idx)`` is optional: (len(idx), P) non-negative marginal weights (e.g. foreground
    only); sources without it use uniform weights over all P patches.
    """

    dim: int
    num_patches: int
    ids: np.ndarray

    def __len__(self) -> int: ...

    def global_chunk(self, start: int, stop: int) -> np.ndarray: ...

    def spatial(self, idx: np.ndarray) -> np.ndarray: ...


def source_weights(source: DescriptorSource, idx: np.ndarray) -> Float[np.ndarray, "n P"]:
    """Marginal weights of images ``idx`` of ``source``: its ``weights`` method or uniform."""
    fn = getattr(source, "weights", None)
    if fn is None:
        return np.ones((len(idx), source.num_patches), np.float32)
    return np.asarray(fn(idx), np.float32)


class ArraySource:
    """An in-memory descriptor set (positives, tests, small negative sets).

    glb: (M, D), spatial: (M, P, D) unit descriptors; weights: optional (M, P) non-negative
    marginal weights (zero = ignored patch); ids: optional (M,) unique int64 ids, default
    0..M-1. Raises InputError on inconsistent shapes, NaN, duplicate ids or all-zero weights.
    """

    def __init__(
        self,
        glb: Float[np.ndarray, "M D"],
        spatial: Float[np.ndarray, "M P D"],
        ids: Int[np.ndarray, " M"] | None = None,
        weights: Float[np.ndarray, "M P"] | None = None,
        name: str = "descriptor set",
    ):
        has_weights = weights is not None
        glb, spatial, weights = check_descriptors(name, glb, spatial, weights)
        m = glb.shape[0]
        ids = np.arange(m, dtype=np.int64) if ids is None else np.asarray(ids, np.int64)
        if ids.shape != (m,):
            raise InputError(f"{name}: ids must have shape ({m},), got {ids.shape}")
        if len(np.unique(ids)) != m:
            raise InputError(f"{name}: ids must be unique")
        self.name = name
        self._glb = glb
        self._spatial = spatial
        self._weights = weights if has_weights else None
        self.ids = ids

    @property
    def dim(self) -> int:
        return int(self._glb.shape[1])

    @property
    def num_patches(self) -> int:
        return int(self._spatial.shape[1])

    def __len__(self) -> int:
        return int(self._glb.shape[0])

    def __repr__(self) -> str:
        return f"ArraySource({self.name!r}, M={len(self)}, P={self.num_patches}, D={self.dim})"

    def global_chunk(self, start: int, stop: int) -> np.ndarray:
        return self._glb[start:stop]

    def spatial(self, idx: np.ndarray) -> np.ndarray:
        return self._spatial[np.asarray(idx)]

    def weights(self, idx: np.ndarray) -> np.ndarray:
        idx = np.asarray(idx)
        if self._weights is None:
            return np.ones((len(idx), self.num_patches), np.float32)
        return self._weights[idx]

    def append(self, glb, spatial, ids=None, weights=None) -> ArraySource:
        """A new source with more images (e.g. negatives the user moved to the positives).

        ``ids`` default to max(ids)+1, ...; raises MismatchError on a different D or P.
        """
        glb = np.asarray(glb)
        spatial = np.asarray(spatial)
        if glb.ndim == 1:
            glb, spatial = glb[None], spatial[None]
            weights = None if weights is None else np.asarray(weights)[None]
        if spatial.ndim != 3 or spatial.shape[1:] != (self.num_patches, self.dim):
            raise MismatchError(
                f"{self.name}: appended spatial descriptors {spatial.shape} do not match "
                f"(n, {self.num_patches}, {self.dim})"
            )
        n = glb.shape[0]
        if ids is None:
            start = int(self.ids.max()) + 1 if len(self) else 0
            ids = np.arange(start, start + n, dtype=np.int64)
        new_w = None
        if weights is not None or self._weights is not None:
            old = self.weights(np.arange(len(self)))
            add = np.ones((n, self.num_patches), np.float32) if weights is None else weights
            new_w = np.concatenate([old, np.asarray(add, np.float32)])
        return ArraySource(
            np.concatenate([self._glb, glb.astype(self._glb.dtype)]),
            np.concatenate([self._spatial, spatial.astype(self._spatial.dtype)]),
            np.concatenate([self.ids, np.asarray(ids, np.int64).reshape(-1)]),
            new_w,
            self.name,
        )

    @classmethod
    def from_source(cls, source: DescriptorSource, idx: np.ndarray, name: str = "subset"):
        """Copy images ``idx`` of any source into memory (e.g. mined negatives to review)."""
        idx = np.asarray(idx, np.int64)
        glb = np.stack([source.global_chunk(int(i), int(i) + 1)[0] for i in idx]) if len(idx) else (
            np.zeros((0, source.dim), np.float32)
        )
        return cls(glb, source.spatial(idx), source.ids[idx], source_weights(source, idx), name)


def check_compatible(a: DescriptorSource, b: DescriptorSource, what: str) -> None:
    """Raise MismatchError unless two sources share the descriptor size (and patch count)."""
    if a.dim != b.dim:
        raise MismatchError(f"{what}: descriptor sizes differ ({a.dim} vs {b.dim})")
