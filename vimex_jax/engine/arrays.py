"""The device arrays of a task: padded task sizes, the store's global rows, the working sets.

Built once per :class:`~vimex_jax.engine.Engine` (and by :meth:`Engine.refresh` after edits),
on the host with NumPy, then moved to the device. Each object's *working set* is the store
negatives nearest to its positives by appearance; their spatial descriptors are on the device,
every other store negative contributes its appearance bound only
(:mod:`vimex_jax.recognition.device`).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from vimex_jax.engine.config import EngineConfig
from vimex_jax.errors import FileFormatError, InputError, MismatchError
from vimex_jax.fields import scan_sample_parts
from vimex_jax.recognition.device import Candidates, ObjectCandidates


class EngineArrays(NamedTuple):
    """Everything of the task the compiled path reads (a pytree; O objects, P patches, D dims).

    task:          the padded :class:`~vimex_jax.task.TaskArrays` (positives, user negatives,
                   K, parts, memory, scans, c_mean).
    store_glb:     (S, D) global descriptors of every store negative of every object (stores
                   concatenated; at least one row, padding marked in ``off_device``).
    working_set:   (O, W, ...) each object's working-set negatives (spatial descriptors on the
                   device); working_index (O, W) their rows of ``store_glb``.
    off_device:    (O, S) store rows that are negatives of object o and NOT in its working set
                   (excluded rows removed): only their appearance bound is known on the device.
    shape_parts:   (O, N, M) each scan sample's part probabilities: the task's labels where it
                   has them (``TaskDescription.set_shape_parts``), else read from the samples'
                   descriptors (:func:`~vimex_jax.fields.scan_sample_parts`; uniform where an
                   object has no scan).
    shape_parts_read: (O, N, M) the descriptors' reading alone, for a fit stretched past
                   ``ShapeCompletion.label_stretch``.
    """

    task: Any
    store_glb: Float[Array, "S D"]
    working_set: Candidates
    working_index: Int[Array, "O W"]
    off_device: Bool[Array, "O S"]
    shape_parts: Float[Array, "O N M"]
    shape_parts_read: Float[Array, "O N M"]

    def candidates(self) -> ObjectCandidates:
        """Every object's candidates for the on-device search (leading (O,) axis)."""
        t = self.task
        return ObjectCandidates(
            positives=Candidates(t.pos_glb, t.pos_spatial, t.pos_valid),
            user_negatives=Candidates(t.neg_glb, t.neg_spatial, t.neg_valid),
            working_set=self.working_set, working_index=self.working_index, off_device=self.off_device,
            k=t.k, valid=t.object_valid)


def _open_store(path: str):
    from vimex_jax.recognition.store import NegativeStore

    return NegativeStore.open(path)


def build_arrays(task, config: EngineConfig, negatives=None) -> tuple[EngineArrays, list]:
    """Pad ``task`` to ``config`` and choose each object's working set (host side, NumPy).

    negatives: None (open each object's referenced store), one ``DescriptorSource`` for every
    object, or a dict {object name: source or None}. Returns the arrays and a list of
    ``(source, start)``, one per concatenated store, to map rows of ``store_glb`` back to ids.
    Raises InputError when the task does not fit the config, FileFormatError when a store is
    missing, MismatchError when a store's descriptors do not match the task's.
    """
    from vimex_jax.recognition.topk import appearance_scores

    ta = task.arrays(config.capacity)
    names = task.object_names()
    for name in names:
        if task.objects[name].k > config.recognition.max_k:
            raise InputError(f"object {name!r} has K = {task.objects[name].k} but EngineConfig.max_k is "
                             f"{config.recognition.max_k}; raise EngineConfig.recognition.max_k")
    sources: list = []  # (source, start)
    keyed: dict = {}
    per_object = []
    for name in names:
        obj = task.objects[name]
        if isinstance(negatives, dict):
            src = negatives.get(name)
        elif negatives is not None:
            src = negatives
        elif obj.negatives is not None:
            src = obj.negatives.path
        else:
            src = None
        if isinstance(src, str):
            ident = ("path", src)
            if ident not in keyed:
                try:
                    keyed[ident] = _open_store(src)
                except FileNotFoundError as err:
                    raise FileFormatError(f"object {name!r}: negative store {src} is missing ({err})") from None
            src = keyed[ident]
        per_object.append(src)
        if src is not None and all(s is not src for s, _ in sources):
            if src.dim != task.dim or src.num_patches != task.num_patches:
                raise MismatchError(
                    f"object {name!r}: negatives have D={src.dim}, P={src.num_patches}; the task has "
                    f"D={task.dim}, P={task.num_patches} (another featurizer)")
            start = sum(len(s) for s, _ in sources)
            sources.append((src, start))
    total = sum(len(s) for s, _ in sources)
    s_rows = max(total, 1)
    dtype = jnp.dtype(config.recognition.negatives_dtype)
    d, p = task.dim, task.num_patches
    neg_glb = np.zeros((s_rows, d), np.float32)
    for src, start in sources:
        for c in range(0, len(src), 65536):
            stop = min(c + 65536, len(src))
            neg_glb[start + c: start + stop] = np.asarray(src.global_chunk(c, stop), np.float32)
    o_n, w = ta.object_valid.shape[0], config.recognition.working_set
    candidate = np.zeros((o_n, s_rows), bool)
    ws_index = np.zeros((o_n, w), np.int32)
    ws_valid = np.zeros((o_n, w), bool)
    ws_spatial = np.zeros((o_n, w, p, d), np.float32)
    for i, (name, src) in enumerate(zip(names, per_object)):
        if src is None:
            continue
        start = next(st for s, st in sources if s is src)
        obj = task.objects[name]
        allowed = np.ones(len(src), bool)
        excluded = np.asarray(obj.excluded, np.int64)
        allowed[excluded[excluded < len(src)]] = False
        npos = len(obj.image_names)
        if npos:
            score = appearance_scores(obj.glb, src).max(axis=0)
        else:
            score = np.zeros(len(src), np.float32)
        score = np.where(allowed, score, -np.inf)
        n = min(w, int(allowed.sum()))
        pick = np.argpartition(-score, n - 1)[:n] if 0 < n < len(score) else np.flatnonzero(allowed)[:n]
        pick = pick[np.lexsort((pick, -score[pick]))]
        ws_index[i, :n] = start + pick
        ws_valid[i, :n] = True
        if n:
            ws_spatial[i, :n] = np.asarray(src.spatial(np.sort(pick)), np.float32)[np.argsort(np.argsort(pick))]
        mask = allowed.copy()
        mask[pick] = False
        candidate[i, start: start + len(src)] = mask
    ws_glb = neg_glb[ws_index] * ws_valid[..., None]
    task_arrays = jax.tree.map(jnp.asarray, ta)
    # Per object, once: the scan samples' parts, as labelled (TaskDescription.set_shape_parts)
    # or read from their descriptors (a nearest-neighbour fill over the scan).
    read = jax.jit(jax.vmap(lambda m, d, seen, parts: scan_sample_parts(m, d, seen, parts, task_arrays.c_mean)))(
        task_arrays.scan.model, task_arrays.scan.descriptors, task_arrays.scan.seen, task_arrays.parts)
    shape_parts = jnp.where(task_arrays.scan.labelled[:, None, None], task_arrays.scan.parts, read)
    arrays = EngineArrays(
        task=task_arrays,
        store_glb=jnp.asarray(neg_glb, dtype),
        working_set=Candidates(jnp.asarray(ws_glb, dtype), jnp.asarray(ws_spatial, dtype), jnp.asarray(ws_valid)),
        working_index=jnp.asarray(ws_index),
        off_device=jnp.asarray(candidate),
        shape_parts=shape_parts,
        shape_parts_read=read,
    )
    return arrays, sources
