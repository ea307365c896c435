"""Featurization scaled out over local devices (``jax.sharding``) and processes (``jax.distributed``).

Devices: :class:`ShardedDescriber` places each batch on a 1-D :class:`~jax.sharding.Mesh` of
this process's devices, split along the batch axis by a ``NamedSharding`` (parameters are
replicated), after padding the batch to a multiple of the device count. Each device runs the
same per-example code, so results equal the one-device run up to float reassociation.

Processes: every process of a ``jax.distributed`` job takes a contiguous range of the store's
chunks (:func:`process_chunks`), featurizes it with its local devices and writes its own chunk
directories; after a barrier process 0 merges them into the manifest (``store.finalize``). On
one host all processes share the store directory; across hosts it must be on a shared file
system, or the chunk directories are copied together and the build rerun, which finds every
chunk done and only merges.
"""

from __future__ import annotations

import functools
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from jaxtyping import Bool, Float, UInt8

from vimex_jax.errors import InputError
from vimex_jax.features import preprocess
from vimex_jax.features.base import Featurizer

BATCH_AXIS = "batch"


class HostDescriptors(NamedTuple):
    """Descriptors fetched to the host, float32.

    glb: (B, D); spatial: (B, P, D) with P = h*w; valid: (B,) False for empty masks.
    """

    glb: Float[np.ndarray, "B D"]
    spatial: Float[np.ndarray, "B P D"]
    valid: Bool[np.ndarray, " B"]


def _describe(featurizer: Featurizer, params, images, masks):
    """Section 4 crop then descriptors, for a batch; the function ``Featurizer.describe`` jits.

    Jitted with the featurizer static (:func:`_jitted_describe`), so every describer of the same
    featurizer shares compiled code; the output follows the inputs' batch sharding.
    """
    out, transforms = featurizer.describe_apply(params, images, masks)
    b, h, w, d = out.spatial.shape
    return out.glb.astype(jnp.float32), out.spatial.reshape(b, h * w, d).astype(jnp.float32), transforms.valid


@functools.cache
def _jitted_describe(options: tuple):
    """:func:`_describe` jitted with the featurizer static, one jit per set of compiler options."""
    return jax.jit(_describe, static_argnums=0, compiler_options=dict(options) or None)


class ShardedDescriber:
    """``featurizer.describe`` with the batch split over ``devices`` (default: all local ones).

    Call with (B, C, C, 3) uint8 images and (B, C, C) bool masks; any B works (it is padded to a
    multiple of the device count, which compiles once per padded size).
    """

    def __init__(self, featurizer: Featurizer, devices: Sequence[jax.Device] | None = None):
        devices = list(jax.local_devices() if devices is None else devices)
        if not devices:
            raise InputError("no devices to shard over")
        self.featurizer = featurizer
        self.devices = devices
        self.mesh = Mesh(np.asarray(devices), (BATCH_AXIS,))
        self.batch_sharding = NamedSharding(self.mesh, PartitionSpec(BATCH_AXIS))
        replicated = NamedSharding(self.mesh, PartitionSpec())
        self.params = jax.device_put(featurizer.params, replicated)
        self._describe = _jitted_describe(tuple(sorted((featurizer.compiler_options or {}).items())))

    @property
    def num_devices(self) -> int:
        return len(self.devices)

    def padded_size(self, batch: int) -> int:
        n = self.num_devices
        return -(-batch // n) * n

    def __call__(self, images: UInt8[np.ndarray, "B C C 3"], masks: Bool[np.ndarray, "B C C"]) -> HostDescriptors:
        images = preprocess.check_images(images)
        masks = preprocess.check_masks(masks, images.shape)
        b = images.shape[0]
        pad = self.padded_size(b) - b
        if pad:
            images = np.concatenate([images, np.zeros((pad,) + images.shape[1:], images.dtype)])
            masks = np.concatenate([masks, np.zeros((pad,) + masks.shape[1:], bool)])
        images = jax.device_put(images, self.batch_sharding)
        masks = jax.device_put(masks, self.batch_sharding)
        glb, spatial, valid = self._describe(self.featurizer, self.params, images, masks)
        return HostDescriptors(np.asarray(glb)[:b], np.asarray(spatial)[:b], np.asarray(valid)[:b])


class ProcessInfo(NamedTuple):
    """This process's place in a (possibly single-process) job."""

    index: int
    count: int


def process_info() -> ProcessInfo:
    """``jax.process_index()`` and ``jax.process_count()`` (1 process unless jax.distributed runs)."""
    return ProcessInfo(jax.process_index(), jax.process_count())


def process_chunks(num_chunks: int, info: ProcessInfo) -> range:
    """The contiguous chunk range of process ``info.index`` out of ``info.count``.

    Ranges differ in length by at most one chunk and cover 0..num_chunks-1 in order.
    """
    if not 0 <= info.index < info.count:
        raise InputError(f"process index {info.index} is outside 0..{info.count - 1}")
    base, extra = divmod(num_chunks, info.count)
    start = info.index * base + min(info.index, extra)
    return range(start, start + base + (info.index < extra))


def barrier(name: str) -> None:
    """Wait for every process of a ``jax.distributed`` job (no-op for one process)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def initialize_distributed(coordinator: str, num_processes: int, process_id: int) -> None:
    """``jax.distributed.initialize`` with arguments checked first (one line on bad input)."""
    if num_processes < 1 or not 0 <= process_id < num_processes:
        raise InputError(f"process id {process_id} must lie in 0..{num_processes - 1}")
    if ":" not in coordinator:
        raise InputError(f"coordinator address must be HOST:PORT, got {coordinator!r}")
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id)
