"""The engine's view of a task: padded sizes (:class:`TaskCapacity`) and the fixed-shape pytree
(:class:`TaskArrays`) a compiled engine takes as an input, built by :func:`task_arrays`."""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, NamedTuple

import jax
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from vimex_jax.errors import InputError
from vimex_jax.fields import PartSet
from vimex_jax.geometry.register import INSIDE_NODES, InsideGrid, scan_inside_grid
from vimex_jax.geometry.starts import REST_SIDES, RestSides, scan_rest_sides
from vimex_jax.grasp.carried import CarriedGrasps
from vimex_jax.memory import Memory
from vimex_jax.scan import Scan

if TYPE_CHECKING:
    from vimex_jax.task.description import TaskDescription
    from vimex_jax.task.objects import ObjectDescription


@dataclasses.dataclass(frozen=True)
class TaskCapacity:
    """Padded sizes of :class:`TaskArrays` (static: they fix the engine's shapes).

    ``None`` means the largest count in this task (at least 1). A count above a capacity raises
    InputError, except for ``grasps``: a scan with more grasp candidates than that keeps its
    first ``grasps`` (they are in random order, so these are a sample of all of them).
    """

    objects: int | None = None
    positives: int | None = None
    negatives: int | None = None
    excluded: int | None = None
    parts: int | None = None
    memory: int | None = None
    metadata_dim: int | None = None
    shape: int | None = None
    grasps: int | None = None


class TaskArrays(NamedTuple):
    """The arrays a compiled engine needs, padded to fixed sizes, with validity masks.

    O objects, Np positives, Nn user-added negatives, E excluded store indices, N parts,
    M memory records with R metadata values, S scan samples; P patches, D descriptor size.
    """

    c_mean: Float[Array, ""]
    object_valid: Bool[Array, "O"]
    k: Int[Array, "O"]
    pos_glb: Float[Array, "O Np D"]
    pos_spatial: Float[Array, "O Np P D"]
    pos_valid: Bool[Array, "O Np"]
    neg_glb: Float[Array, "O Nn D"]
    neg_spatial: Float[Array, "O Nn P D"]
    neg_valid: Bool[Array, "O Nn"]
    excluded: Int[Array, "O E"]
    excluded_valid: Bool[Array, "O E"]
    parts: PartSet  # means (O, N, D), c_A (O, N), valid (O, N)
    memory: Memory  # descriptors (O, M, D), metadata (O, M, R), valid (O, M)
    # points/normals (O, S, 3), areas/valid/seen (O, S), descriptors (O, S, D) zero where unseen,
    # parts (O, N, S) labelled part probabilities in the parts' order, labelled (O,), metadata
    # (O, S, R) zero rows where none; grasps (O, G, ...) the scan's grasp candidates; inside
    # (O, G³) its winding-number grid; rests (O, R, 3), (O, R) the sides it stands on; an object
    # without a scan has every sample, candidate and side invalid and a zero grid.
    scan: Scan


def _pad(rows, n: int, dtype=np.float32) -> np.ndarray:
    rows = np.asarray(rows)
    out = np.zeros((n,) + rows.shape[1:], dtype)
    out[: len(rows)] = rows
    return out


def _valid(count: int, n: int) -> np.ndarray:
    return np.arange(n) < count


def _metadata_dims(objs: list[ObjectDescription]) -> set[int]:
    """The one metadata size R the memories and the scans share (empty: none has any)."""
    rs = {int(o.memory.metadata.shape[1]) for o in objs if o.memory is not None}
    if len(rs) > 1:
        raise InputError(f"objects' memories have different metadata sizes {sorted(rs)}; they must agree")
    scan_rs = {o.name: int(o.scan.metadata.shape[1]) for o in objs if o.scan is not None and o.scan.metadata is not None}
    for name, r in scan_rs.items():
        if rs and r not in rs:
            raise InputError(f"object {name!r}: its scan's metadata has {r} value(s) per "
                             f"sample but the memories have {next(iter(rs))}; they must agree")
    rs |= set(scan_rs.values())
    if len(rs) > 1:
        raise InputError(f"objects' scans have different metadata sizes {sorted(rs)}; they must agree")
    return rs


def _padded_scan(o: ObjectDescription | None, s_n: int, n_n: int, d: int, r_n: int, g_n: int) -> Scan:
    """One object's scan padded to S = ``s_n`` samples, N = ``n_n`` parts and G = ``g_n`` grasp
    candidates (all invalid: none)."""
    scan = None if o is None else o.scan
    if scan is None:
        return Scan(np.zeros((s_n, 3), np.float32), np.zeros((s_n, 3), np.float32), np.zeros(s_n, np.float32),
                    np.zeros(s_n, bool), np.zeros((s_n, d), np.float32), np.zeros(s_n, bool),
                    np.zeros((n_n, s_n), np.float32), np.asarray(False), np.zeros((s_n, r_n), np.float32),
                    CarriedGrasps.empty(g_n), _no_inside(),
                    RestSides(np.zeros((REST_SIDES, 3), np.float32), np.zeros(REST_SIDES, bool)))
    count = len(scan.valid)
    labels = np.zeros((n_n, s_n), np.float32)
    if scan.parts is not None:
        for j, part in enumerate(o.parts):
            if part not in scan.parts:
                raise InputError(f"object {o.name!r}: its scan's part labels have no row for part {part!r} "
                                 f"(added after set_shape_parts); set them again")
            labels[j, :count] = scan.parts[part]
    return Scan(
        points=_pad(scan.points, s_n), normals=_pad(scan.normals, s_n), areas=_pad(scan.areas, s_n),
        valid=_pad(scan.valid, s_n, bool),
        descriptors=_pad(np.zeros((0, d), np.float32) if scan.descriptors is None else scan.descriptors, s_n),
        seen=_pad(np.zeros(0, bool) if scan.seen is None else scan.seen, s_n, bool),
        parts=labels, labelled=np.asarray(scan.parts is not None),
        metadata=_pad(np.zeros((0, r_n), np.float32) if scan.metadata is None else scan.metadata, s_n),
        grasps=(CarriedGrasps.empty(0) if scan.grasps is None else scan.grasps).padded(g_n),
        inside=_inside_of(scan),
        rests=scan_rest_sides(scan.model),
    )


def _no_inside() -> InsideGrid:
    """The inside grid of an object without a scan: zeros (nothing is inside; never read)."""
    n = INSIDE_NODES
    return InsideGrid(np.zeros(3, np.float32), np.ones(3, np.float32), np.zeros((n, n, n), np.float32))


def _inside_of(scan: Scan) -> InsideGrid:
    """The scan's inside grid (computed here for a scan built without ``set_shape``)."""
    grid = scan_inside_grid(scan.model) if scan.inside is None else scan.inside
    if grid.winding.shape != (INSIDE_NODES,) * 3:
        raise InputError(f"a scan's inside grid must have {INSIDE_NODES}^3 nodes, got {grid.winding.shape}")
    return InsideGrid(*(np.asarray(a, np.float32) for a in grid))


def task_arrays(task: TaskDescription, capacity: TaskCapacity = TaskCapacity()) -> TaskArrays:
    """``task``'s current state as padded fixed-size NumPy arrays (:class:`TaskArrays`).

    Objects appear in insertion order, parts in their order on the object. Raises InputError
    when a count exceeds ``capacity``, when the objects' memories and scans disagree on R, or
    when a part has no row in its object's scan labels.
    """
    objs = list(task.objects.values())
    mems = [o.memory for o in objs if o.memory is not None]
    rs = _metadata_dims(objs)

    def size(field: str, counts: list[int]) -> int:
        cap = getattr(capacity, field)
        need = max(counts, default=0)
        if cap is None:
            return max(need, 1)
        if need > cap:
            raise InputError(f"task needs {need} {field} but the capacity is {cap}")
        return cap

    o_n = size("objects", [len(objs)])
    np_n = size("positives", [len(o.image_names) for o in objs])
    nn_n = size("negatives", [len(o.negative_names) for o in objs])
    e_n = size("excluded", [len(o.excluded) for o in objs])
    n_n = size("parts", [len(o.parts) for o in objs])
    m_n = size("memory", [len(m.valid) for m in mems])
    r_n = size("metadata_dim", list(rs))
    s_n = size("shape", [len(o.scan.valid) for o in objs if o.scan is not None])
    g_n = capacity.grasps or max([len(o.scan.grasps.valid) for o in objs if o.scan is not None
                                  and o.scan.grasps is not None] + [1])
    d, p = task.dim, task.num_patches

    rows = []
    for i in range(o_n):
        o = objs[i] if i < len(objs) else None
        parts = [] if o is None else list(o.parts.values())
        mem = o.memory if o is not None and o.memory is not None else \
            Memory(np.zeros((0, d), np.float32), np.zeros((0, r_n), np.float32), np.zeros(0, bool))
        glb, spatial = (o.glb, o.spatial) if o is not None else (np.zeros((0, d)), np.zeros((0, p, d)))
        neg_glb, neg_spatial = (o.neg_glb, o.neg_spatial) if o is not None else (np.zeros((0, d)), np.zeros((0, p, d)))
        excluded = np.asarray([] if o is None else o.excluded, np.int32)
        rows.append(TaskArrays(
            c_mean=None,  # task-wide: set once below
            object_valid=np.asarray(o is not None), k=np.asarray(1 if o is None else o.k, np.int32),
            pos_glb=_pad(glb, np_n), pos_spatial=_pad(spatial, np_n),
            pos_valid=_valid(0 if o is None else len(o.image_names), np_n),
            neg_glb=_pad(neg_glb, nn_n), neg_spatial=_pad(neg_spatial, nn_n),
            neg_valid=_valid(0 if o is None else len(o.negative_names), nn_n),
            excluded=_pad(excluded, e_n, np.int32), excluded_valid=_valid(len(excluded), e_n),
            parts=PartSet(means=_pad(np.stack([pt.mean for pt in parts]) if parts else np.zeros((0, d)), n_n),
                          c_A=_pad(np.asarray([pt.c_A for pt in parts], np.float32), n_n),
                          valid=_valid(len(parts), n_n)),
            memory=Memory(descriptors=_pad(mem.descriptors, m_n), metadata=_pad(mem.metadata, m_n),
                          valid=_pad(mem.valid, m_n, bool)),
            scan=_padded_scan(o, s_n, n_n, d, r_n, g_n),
        ))
    stacked = jax.tree.map(lambda *xs: np.stack(xs), *rows)
    return stacked._replace(c_mean=np.float32(task.c_mean))
