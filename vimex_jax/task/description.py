"""TaskDescription: building and editing a task, and the readable summary of it.

Every method that takes descriptors checks them against the featurizer's descriptor size D and
grid (P = h·w patches) and raises InputError naming the object and what is wrong; a refused
call changes nothing. The padded arrays are built by :mod:`vimex_jax.task.arrays`, saving and
loading by :mod:`vimex_jax.task.persist`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from vimex_jax.errors import InputError, MismatchError
from vimex_jax.geometry.register import ShapeModel, scan_inside_grid
from vimex_jax.memory import Memory
from vimex_jax.grasp.carried import DEFAULT_CANDIDATES, antipodal_candidates
from vimex_jax.scan import Scan
from vimex_jax.scribbles import Part
from vimex_jax.task import persist
from vimex_jax.task.arrays import TaskArrays, TaskCapacity, task_arrays
from vimex_jax.task.objects import DECISIONS, DEFAULT_K, NegativeRef, ObjectDescription, describe_identity, identity_diff


def _candidate_count(scan: Scan) -> int:
    """How many grasp candidates to sample on ``scan`` again: as many as it holds (the default
    when it holds none)."""
    return len(scan.grasps.valid) if scan.grasps is not None and len(scan.grasps.valid) else DEFAULT_CANDIDATES


def _as_batch(x, trailing: int, what: str) -> np.ndarray:
    """Float32 array with ``trailing`` non-batch axes; a single example gains a batch axis."""
    arr = np.asarray(x, dtype=np.float32)
    if arr.ndim == trailing:
        arr = arr[None]
    if arr.ndim != trailing + 1:
        raise InputError(f"{what}: expected {trailing + 1} axes (batch first), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{what}: contains NaN or infinite values")
    return arr


class TaskDescription:
    """A task being described: objects, their positives, negatives, parts and memories.

    Build with ``TaskDescription(featurizer.identity())``, edit with the methods below, save with
    :meth:`save`, load with :meth:`load`. Every method that takes descriptors checks them against
    the featurizer's descriptor size D and grid (P = h·w patches) and raises InputError naming the
    object and what is wrong.
    """

    def __init__(self, featurizer: dict, c_mean: float = 0.0):
        try:
            self.featurizer = dict(featurizer)
            self.dim = int(featurizer["dim"])
            h, w = featurizer["grid"]
        except (KeyError, TypeError, ValueError) as err:
            raise InputError(f"featurizer identity must carry 'dim' and 'grid' (Featurizer.identity()): {err}") from None
        self.num_patches = int(h) * int(w)
        self.c_mean = float(c_mean)
        self.objects: dict[str, ObjectDescription] = {}
        self.format_version = persist.FORMAT_VERSION

    # -- editing -------------------------------------------------------------------------------
    def _object(self, name: str) -> ObjectDescription:
        if name not in self.objects:
            known = ", ".join(self.objects) or "none"
            raise InputError(f"no object {name!r} in the task (objects: {known})")
        return self.objects[name]

    def _check_descs(self, glb, spatial, names, what: str) -> tuple[np.ndarray, np.ndarray, list[str]]:
        single = np.ndim(glb) == 1
        glb = _as_batch(glb, 1, f"{what} global descriptors")
        spatial = np.asarray(spatial, dtype=np.float32)
        if single:
            spatial = spatial[None]
        if spatial.ndim == 4:  # (n, h, w, D) grids flatten to (n, P, D)
            spatial = spatial.reshape(spatial.shape[0], -1, spatial.shape[-1])
        spatial = _as_batch(spatial, 2, f"{what} spatial descriptors")
        if glb.shape[1] != self.dim or spatial.shape[2] != self.dim:
            raise InputError(
                f"{what}: descriptor size {glb.shape[1]}/{spatial.shape[2]} (global/spatial) but the "
                f"task's featurizer {self.featurizer.get('name')!r} has {self.dim}"
            )
        if spatial.shape[1] != self.num_patches:
            raise InputError(f"{what}: {spatial.shape[1]} spatial descriptors per image, the featurizer's grid has {self.num_patches}")
        if spatial.shape[0] != glb.shape[0]:
            raise InputError(f"{what}: {glb.shape[0]} global but {spatial.shape[0]} spatial descriptor sets")
        names = [names] if isinstance(names, str) else [str(n) for n in names]
        if len(names) != glb.shape[0]:
            raise InputError(f"{what}: {glb.shape[0]} descriptor sets but {len(names)} image names")
        return glb, spatial, names

    def add_object(self, name: str, negatives: NegativeRef | None = None, k: int = DEFAULT_K) -> ObjectDescription:
        """A new object without positives yet. Raises InputError if the name is taken or empty."""
        if not name or not isinstance(name, str):
            raise InputError(f"object name must be a non-empty string, got {name!r}")
        if name in self.objects:
            raise InputError(f"object {name!r} is already in the task")
        self._check_negatives(name, negatives)
        empty = np.zeros((0, self.dim), np.float32), np.zeros((0, self.num_patches, self.dim), np.float32)
        obj = ObjectDescription(name, [], *empty, negatives=negatives, neg_glb=empty[0].copy(), neg_spatial=empty[1].copy())
        self.objects[name] = obj
        self.set_k(name, k)
        return obj

    def remove_object(self, name: str) -> None:
        """Drop an object and everything attached to it."""
        del self.objects[self._object(name).name]

    def _check_negatives(self, name: str, ref: NegativeRef | None) -> None:
        if ref is not None and identity_diff(ref.featurizer, self.featurizer):
            raise MismatchError(
                f"object {name!r}: negative store {ref.path} was built with featurizer "
                f"{describe_identity(ref.featurizer)} but the task uses {describe_identity(self.featurizer)} "
                f"({identity_diff(ref.featurizer, self.featurizer)})"
            )

    def set_negatives(self, name: str, ref: NegativeRef | None) -> None:
        """Point an object at a negative store (refused if built with another featurizer)."""
        obj = self._object(name)
        self._check_negatives(name, ref)
        obj.negatives = ref

    def set_k(self, name: str, k: int, curve: list[tuple[int, float]] | None = None) -> None:
        """K of the any-top-K rule, and optionally the cross-validation curve [(k, accuracy)]."""
        obj = self._object(name)
        if int(k) != k or k < 1:
            raise InputError(f"object {name!r}: K must be a positive integer, got {k}")
        obj.k = int(k)
        obj.k_curve = None if curve is None else [(int(a), float(b)) for a, b in curve]

    def add_positive(self, name: str, glb, spatial, image_names) -> None:
        """Append positive exemplars: glb (D,) or (n, D); spatial (h, w, D), (P, D) or batched."""
        obj = self._object(name)
        glb, spatial, names = self._check_descs(glb, spatial, image_names, f"object {name!r} positives")
        obj.glb = np.concatenate([obj.glb, glb])
        obj.spatial = np.concatenate([obj.spatial, spatial])
        obj.image_names.extend(names)

    def remove_positive(self, name: str, image_name: str) -> None:
        """Drop the positive exemplar with that image name."""
        obj = self._object(name)
        if image_name not in obj.image_names:
            raise InputError(f"object {name!r} has no positive {image_name!r}")
        i = obj.image_names.index(image_name)
        obj.glb = np.delete(obj.glb, i, axis=0)
        obj.spatial = np.delete(obj.spatial, i, axis=0)
        del obj.image_names[i]

    def add_negative(self, name: str, glb, spatial, image_names) -> None:
        """User-captured negatives (section 4: e.g. the other cups), appended to the object's."""
        obj = self._object(name)
        glb, spatial, names = self._check_descs(glb, spatial, image_names, f"object {name!r} negatives")
        obj.neg_glb = np.concatenate([obj.neg_glb, glb])
        obj.neg_spatial = np.concatenate([obj.neg_spatial, spatial])
        obj.negative_names.extend(names)

    def set_decision(self, name: str, store_index: int, decision: str, *, glb=None, spatial=None, store=None) -> None:
        """The user's decision on a mined negative (section 4): keep, positive or remove.

        "positive" appends the negative's descriptors to the positives at once (image name
        ``store:<index>``); give them as ``glb``/``spatial`` or pass the open ``store``. Changing
        a "positive" decision back removes that positive again.
        """
        obj = self._object(name)
        if decision not in DECISIONS:
            raise InputError(f"decision for negative {store_index} must be one of {', '.join(DECISIONS)}, got {decision!r}")
        index = int(store_index)
        if index < 0 or (obj.negatives is not None and index >= obj.negatives.count):
            size = obj.negatives.count if obj.negatives is not None else "?"
            raise InputError(f"object {name!r}: negative index {index} is outside the store (size {size})")
        tag = f"store:{index}"
        if decision == "positive" and tag not in obj.image_names:
            if glb is None or spatial is None:
                if store is None:
                    raise InputError(f"moving negative {index} to the positives needs its descriptors (glb/spatial) or the store")
                idx = np.asarray([index])
                glb, spatial = store.global_chunk(index, index + 1), store.spatial(idx)
            self.add_positive(name, glb, spatial, [tag])
        elif decision != "positive" and tag in obj.image_names:
            self.remove_positive(name, tag)
        obj.decisions[index] = decision

    def add_part(self, name: str, part: Part) -> None:
        """Attach a part (``scribbles.make_part``) to an object."""
        obj = self._object(name)
        if part.name in obj.parts:
            raise InputError(f"object {name!r} already has a part {part.name!r}")
        descs = np.asarray(part.descriptors, dtype=np.float32)
        mean = np.asarray(part.mean, dtype=np.float32)
        if descs.ndim != 2 or descs.shape[1] != self.dim or mean.shape != (self.dim,):
            raise InputError(f"part {part.name!r}: descriptors must be (n, {self.dim}) and mean ({self.dim},), got {descs.shape}, {mean.shape}")
        obj.parts[part.name] = Part(part.name, descs, mean, float(part.c_A))

    def rename_part(self, name: str, old: str, new: str) -> None:
        """Rename a part, keeping its place in the part order."""
        obj = self._object(name)
        if old not in obj.parts:
            raise InputError(f"object {name!r} has no part {old!r} (parts: {', '.join(obj.parts) or 'none'})")
        if new in obj.parts and new != old:
            raise InputError(f"object {name!r} already has a part {new!r}")
        obj.parts = {(new if k == old else k): (p._replace(name=new) if k == old else p) for k, p in obj.parts.items()}
        scan = obj.scan
        if scan is not None and scan.parts is not None and old in scan.parts:
            obj.scan = scan._replace(parts={(new if k == old else k): v for k, v in scan.parts.items()})

    def remove_part(self, name: str, part: str) -> None:
        """Drop a part."""
        obj = self._object(name)
        if part not in obj.parts:
            raise InputError(f"object {name!r} has no part {part!r} (parts: {', '.join(obj.parts) or 'none'})")
        del obj.parts[part]
        scan = obj.scan
        if scan is not None and scan.parts is not None and part in scan.parts:
            obj.scan = scan._replace(parts={k: v for k, v in scan.parts.items() if k != part})

    def set_memory(self, name: str, memory: Memory | None) -> None:
        """The object's memory records (A.3.1): descriptors (M, D), metadata (M, R), valid (M,)."""
        obj = self._object(name)
        if memory is None:
            obj.memory = None
            return
        d = np.asarray(memory.descriptors, dtype=np.float32)
        m = np.asarray(memory.metadata, dtype=np.float32)
        v = np.asarray(memory.valid, dtype=bool)
        if d.ndim != 2 or d.shape[1] != self.dim or m.ndim != 2 or len(m) != len(d) or v.shape != (len(d),):
            raise InputError(
                f"object {name!r} memory: descriptors (M, {self.dim}), metadata (M, R), valid (M,) expected, "
                f"got {d.shape}, {m.shape}, {v.shape}"
            )
        obj.memory = Memory(d, m, v)

    def set_shape(self, name: str, shape: ShapeModel | None, descriptors=None, metadata=None,
                  grasp_candidates: int = DEFAULT_CANDIDATES) -> None:
        """The object's scanned surface (``memory.shape_model``): points (S, 3) and outward unit
        normals (S, 3) in the scan's frame, metres, the area each point stands for (S,) m², and
        valid (S,), kept as the object's :attr:`~vimex_jax.task.ObjectDescription.scan` (a
        :class:`~vimex_jax.scan.Scan`). The engine registers it to each detection to fill in
        the hidden side (``geometry.register``); None removes the scan and all it carries.

        ``descriptors`` (optional) are the samples' spatial descriptors from the scan's posed
        photos: a :class:`~vimex_jax.memory.VertexDescriptors` (``memory.vertex_descriptors(
        shape.points, views)``: descriptors (S, D) and which samples a photo saw) or a plain
        (S, D) array (all seen). With them the engine reads the object's parts on the fitted
        scan too (``fields.scan_parts``): the hidden side, and an instance coloured otherwise
        than the exemplars, take the parts the photos showed there.

        ``metadata`` (optional, (S, R)) are the samples' own metadata rows measured on the scan
        (``memory.shape_metadata``, laid out as the memory's records; a zero row: none). They
        travel with the scan into :attr:`TaskArrays.scan <vimex_jax.task.TaskArrays>` for tools
        that read the scanned instance's own antipodal distances.

        ``grasp_candidates`` antipodal grasps are sampled on the scan and kept with it
        (``grasp.antipodal_candidates``; :meth:`set_shape_parts` samples them again, a share per
        part): the engine grasps a fitted detection with them. So is the scan's winding number
        on a grid (``geometry.register.scan_inside_grid``), which completes a fitted field."""
        obj = self._object(name)
        if shape is None:
            obj.scan = None
            return
        pts = np.asarray(shape.points, dtype=np.float32)
        nrm = np.asarray(shape.normals, dtype=np.float32)
        areas = np.asarray(shape.areas, dtype=np.float32)
        ok = np.asarray(shape.valid, dtype=bool)
        if (pts.ndim != 2 or pts.shape[1] != 3 or nrm.shape != pts.shape or areas.shape != (len(pts),)
                or ok.shape != (len(pts),) or not len(pts)):
            raise InputError(
                f"object {name!r} shape: points (S, 3), normals (S, 3), areas (S,) and valid (S,) with S >= 1 "
                f"expected, got {pts.shape}, {nrm.shape}, {areas.shape}, {ok.shape}"
            )
        if not (np.all(np.isfinite(pts)) and np.all(np.isfinite(nrm)) and np.all(np.isfinite(areas))):
            raise InputError(f"object {name!r} shape: points, normals and areas must be finite")
        if np.any(areas[ok] <= 0):
            raise InputError(f"object {name!r} shape: areas must be positive")
        lengths = np.linalg.norm(nrm[ok], axis=1)
        if lengths.size and np.max(np.abs(lengths - 1.0)) > 1e-3:
            raise InputError(f"object {name!r} shape: normals must have unit length (one has {lengths[np.argmax(np.abs(lengths - 1))]:.4f})")
        desc = seen = None
        if descriptors is not None:
            desc, seen = self._shape_descriptors(name, descriptors, len(pts))
        meta = None if metadata is None else self._shape_metadata(name, metadata, len(pts))
        # Unlabelled: the previous scan's labels were of its own samples.
        grasps = antipodal_candidates(pts, nrm, ok, grasp_candidates)
        model = ShapeModel(pts, nrm, areas, ok)
        obj.scan = Scan.of(model, desc, seen, meta)._replace(grasps=grasps, inside=scan_inside_grid(model))

    def set_shape_parts(self, name: str, part_prob: dict[str, Any] | None) -> None:
        """Part labels of the object's scan samples (after :meth:`set_shape`): ``{part name:
        (S,) p[A = part]}`` for every part of the object, each in [0, 1], summing to at most 1
        over the parts at every sample (the remainder is "none of the parts"), e.g.
        ``memory.scribble_parts`` of the parts' scribbles back-projected onto the scan. The
        engine then reads the scan's parts from them instead of from the samples'
        descriptors (``fields.scan_sample_parts``). None removes them; a new
        :meth:`set_shape` drops them, renaming or removing a part carries its row along, and
        a part added later needs labels again (:meth:`arrays` names it). They are kept as the
        scan's ``parts`` ``{part name: (S,)}``, ``labelled`` True."""
        obj = self._object(name)
        if part_prob is None:
            if obj.scan is not None:
                scan = obj.scan
                obj.scan = scan._replace(parts=None, labelled=False, grasps=antipodal_candidates(
                    scan.points, scan.normals, scan.valid, _candidate_count(scan)))
            return
        if obj.scan is None:
            raise InputError(f"object {name!r} has no scan: call set_shape before set_shape_parts")
        if not isinstance(part_prob, dict):
            raise InputError(f"object {name!r} scan part labels must be a dict {{part name: (S,) array}}, "
                             f"got {type(part_prob).__name__}")
        unknown = sorted(set(part_prob) - set(obj.parts))
        missing = [p for p in obj.parts if p not in part_prob]
        if unknown or missing:
            raise InputError(f"object {name!r} scan part labels: one (S,) row per part of the object "
                             f"({', '.join(obj.parts) or 'none'}); unknown {unknown}, missing {missing}")
        count = len(obj.scan.valid)
        rows = {}
        for part, row in part_prob.items():
            try:
                r = np.asarray(row, dtype=np.float32)
            except (TypeError, ValueError) as err:
                raise InputError(f"object {name!r} scan part labels of {part!r} must be a float array ({err})") from None
            if r.shape != (count,):
                raise InputError(f"object {name!r} scan part labels of {part!r}: ({count},) expected "
                                 f"(one per shape point), got {r.shape}")
            if not np.all(np.isfinite(r)) or np.any(r < 0) or np.any(r > 1):
                raise InputError(f"object {name!r} scan part labels of {part!r} must be probabilities in [0, 1]")
            rows[part] = r
        total = np.sum(list(rows.values()), axis=0) if rows else np.zeros(count, np.float32)
        if np.any(total > 1 + 1e-4):
            i = int(np.argmax(total))
            raise InputError(f"object {name!r} scan part labels sum to {total[i]:.4f} > 1 over the parts at sample {i}")
        scan = obj.scan
        grasps = antipodal_candidates(scan.points, scan.normals, scan.valid, _candidate_count(scan),
                                      part_prob=np.stack([rows[p] for p in obj.parts]) if rows else None)
        obj.scan = scan._replace(parts=rows, labelled=True, grasps=grasps)

    @staticmethod
    def _shape_metadata(name: str, metadata, count: int) -> np.ndarray:
        try:
            meta = np.asarray(metadata, dtype=np.float32)
        except (TypeError, ValueError) as err:
            raise InputError(f"object {name!r} shape metadata must be an (S, R) float array ({err})") from None
        if meta.ndim != 2 or meta.shape[0] != count or meta.shape[1] < 1:
            raise InputError(f"object {name!r} shape metadata: ({count}, R) expected (one row per shape point), "
                             f"got {meta.shape}")
        if not np.all(np.isfinite(meta)) or np.any(meta[:, 0] < 0):
            raise InputError(f"object {name!r} shape metadata must be finite, with antipodal distances (column 0) >= 0")
        return meta

    def _shape_descriptors(self, name: str, descriptors, count: int) -> tuple[np.ndarray, np.ndarray]:
        try:
            if hasattr(descriptors, "descriptors") and hasattr(descriptors, "visible"):
                desc = np.asarray(descriptors.descriptors, dtype=np.float32)
                seen = np.asarray(descriptors.visible, dtype=bool)
            else:
                desc = np.asarray(descriptors, dtype=np.float32)
                seen = np.ones(desc.shape[:1], bool)
        except (TypeError, ValueError) as err:
            raise InputError(f"object {name!r} shape descriptors must be an (S, D) float array ({err})") from None
        if desc.shape != (count, self.dim) or seen.shape != (count,):
            raise InputError(
                f"object {name!r} shape descriptors: ({count}, {self.dim}) expected (one per shape point, "
                f"the task's descriptor size), got {desc.shape}"
            )
        if not np.all(np.isfinite(desc)):
            raise InputError(f"object {name!r} shape descriptors must be finite")
        return np.where(seen[:, None], desc, 0.0).astype(np.float32), seen

    # -- the engine's view ---------------------------------------------------------------------
    def arrays(self, capacity: TaskCapacity = TaskCapacity()) -> TaskArrays:
        """The current state as padded fixed-size arrays (:class:`TaskArrays`), NumPy-backed.

        Objects appear in insertion order, parts in their order on the object. Raises InputError
        when a count exceeds ``capacity`` or objects' memories disagree on R
        (:func:`vimex_jax.task.arrays.task_arrays`).
        """
        return task_arrays(self, capacity)

    def object_names(self) -> list[str]:
        """Object names in the order of :meth:`arrays`."""
        return list(self.objects)

    def summary(self) -> str:
        """A human-readable account of what the task holds (``vimex describe --show``)."""
        f = self.featurizer
        lines = [
            f"format version {self.format_version}",
            f"featurizer {describe_identity(f)}, descriptor size {self.dim}, grid {f['grid'][0]}x{f['grid'][1]}",
            f"c_mean {self.c_mean:.6f}",
            f"{len(self.objects)} object(s)",
        ]
        for o in self.objects.values():
            lines.append(f"object {o.name!r}: {len(o.image_names)} positive(s), K = {o.k}"
                         + (" (cross-validated)" if o.k_curve else ""))
            if o.k_curve:
                lines.append("  K curve: " + ", ".join(f"{k}:{a:.3f}" for k, a in o.k_curve))
            if o.negatives is not None:
                lines.append(f"  negatives: {o.negatives.path} ({o.negatives.count} images)")
            else:
                lines.append("  negatives: none (no store)")
            counts = {d: sum(1 for v in o.decisions.values() if v == d) for d in DECISIONS}
            if o.decisions:
                lines.append("  mining decisions: " + ", ".join(f"{n} {d}" for d, n in counts.items()))
            if o.negative_names:
                lines.append(f"  user-added negatives: {len(o.negative_names)}")
            for p in o.parts.values():
                lines.append(f"  part {p.name!r}: {len(p.descriptors)} descriptor(s), c_A {p.c_A:.6f}")
            if not o.parts:
                lines.append("  parts: none")
            if o.memory is not None:
                m = o.memory
                lines.append(f"  memory: {int(np.sum(m.valid))} record(s) of {m.metadata.shape[1]} metadata value(s)")
            else:
                lines.append("  memory: none")
            scan = o.scan
            if scan is not None:
                seen = "" if scan.seen is None else f", {int(np.sum(scan.seen))} with descriptors"
                if scan.metadata is not None:
                    seen += f", {int(np.sum(scan.metadata[:, 0] > 0))} with metadata"
                lines.append(f"  scanned shape: {int(np.sum(scan.valid))} surface point(s){seen}")
                if scan.parts is not None:
                    lines.append("  scan part labels (mean p): " + ", ".join(
                        f"{p} {float(np.mean(r)):.2f}" for p, r in scan.parts.items()))
        return "\n".join(lines)

    # -- saving and loading --------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Write the task atomically to the directory ``path`` (:mod:`vimex_jax.task`); returns it.

        Refuses (InputError) to replace a directory that is not a task description.
        """
        return persist.save(self, path)

    @classmethod
    def load(cls, path: str | Path, expect_featurizer: dict | None = None) -> "TaskDescription":
        """Read a saved task. Refuses another format version, or — given ``expect_featurizer``
        (``Featurizer.identity()``) — another featurizer or descriptor size (MismatchError); a
        missing, corrupt or truncated file raises FileFormatError naming it.
        """
        return persist.load(cls, path, expect_featurizer)
