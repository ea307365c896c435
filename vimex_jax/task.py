"""TaskDescription: what a user tells the robot, built, edited, saved and loaded (paper section 4).

One :class:`TaskDescription` holds, for every object of the task: the positive exemplars' global
and spatial descriptors (with their image names), a reference to the negative store (path, its
featurizer identity and size), K of the any-top-K rule (and the cross-validation curve when it was
chosen that way), the user's decision on every negative that mining marked (keep / move to
positives / remove) and the negatives the user added; the parts annotated on the object
(section 4 / 5.2: annotation descriptors, mean, ``c_A``); its memory records (A.3.1) and, when
the object was scanned, its surface (for completing the hidden side at grasp time) with its
samples' descriptors, metadata and, where given, part labels. Task-wide:
``c_mean``, the featurizer identity and the descriptor size, and a format version.

Edits take effect at once: :meth:`TaskDescription.arrays` always reflects the current state, as
the fixed-shape pytree (:class:`TaskArrays`) a compiled engine takes as an input.

On disk a task is a directory::

    TASK/manifest.json   everything readable: names, decisions, K, c_mean, c_A, the featurizer,
                         the shape and dtype of every array, the sha256 of every array file
    TASK/arrays/         an orbax-checkpoint (StandardCheckpointer) of the non-empty arrays

Saving is atomic (:func:`vimex_jax.storage.atomic_directory`): everything is written into
``.TASK.tmp-*`` next to the target and fsynced; an existing task is renamed aside to
``.TASK.old-*``, the new one renamed into place, and the old one removed. A crash at any point
leaves the previous version loadable (a crash between the two renames is repaired by
:meth:`TaskDescription.load`, which moves the aside copy back).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from jaxtyping import Array, Bool, Float, Int

from vimex_jax import storage
from vimex_jax.errors import FileFormatError, InputError, MismatchError
from vimex_jax.fields import PartSet
from vimex_jax.geometry.register import ShapeModel
from vimex_jax.memory import Memory
from vimex_jax.scribbles import Part

FORMAT = "vimex-task"
FORMAT_VERSION = 1
# The paper's any-top-K needs K ≥ 1; with ~5 positive exemplars per instance (section 4) a
# positive among the 5 nearest of 10⁶ negatives is already a strong signal. --cross-validate
# replaces it with the value chosen on (D_pos, D_neg).
DEFAULT_K = 5
DECISIONS = ("keep", "positive", "remove")
MANIFEST = "manifest.json"
ARRAYS = "arrays"
_MANIFEST = storage.ManifestKind(file=MANIFEST, noun="task description", format_key="format", format=FORMAT,
                                 version_key="format_version", version=FORMAT_VERSION, version_error=MismatchError)


@dataclasses.dataclass(frozen=True)
class NegativeRef:
    """Where an object's negatives live: a store path, the store's featurizer identity and size."""

    path: str
    featurizer: dict
    count: int

    @classmethod
    def of(cls, store, path: str | Path) -> "NegativeRef":
        """Reference to an open ``NegativeStore``."""
        return cls(str(Path(path).resolve()), dict(store.featurizer_identity), int(len(store)))


@dataclasses.dataclass
class ObjectDescription:
    """One object of a task. Arrays are NumPy float32; P = h·w patches, D the descriptor size."""

    name: str
    image_names: list[str]
    glb: np.ndarray  # (n, D)
    spatial: np.ndarray  # (n, P, D)
    negatives: NegativeRef | None = None
    k: int = DEFAULT_K
    k_curve: list[tuple[int, float]] | None = None
    decisions: dict[int, str] = dataclasses.field(default_factory=dict)
    negative_names: list[str] = dataclasses.field(default_factory=list)
    neg_glb: np.ndarray | None = None  # (m, D) user-added negatives
    neg_spatial: np.ndarray | None = None  # (m, P, D)
    parts: dict[str, Part] = dataclasses.field(default_factory=dict)
    memory: Memory | None = None
    shape: ShapeModel | None = None
    shape_descriptors: np.ndarray | None = None  # (S, D), zero where no photo saw the sample
    shape_seen: np.ndarray | None = None  # (S,)
    shape_metadata: np.ndarray | None = None  # (S, R), zero rows where a sample has none
    shape_part_prob: dict[str, np.ndarray] | None = None  # part name -> (S,) p[A = part] of each sample

    @property
    def excluded(self) -> list[int]:
        """Store indices the engine must not count as negatives (removed, or moved to positives)."""
        return sorted(i for i, d in self.decisions.items() if d != "keep")


@dataclasses.dataclass(frozen=True)
class TaskCapacity:
    """Padded sizes of :class:`TaskArrays` (static: they fix the engine's shapes).

    ``None`` means the largest count in this task (at least 1). A count above a capacity raises
    InputError.
    """

    objects: int | None = None
    positives: int | None = None
    negatives: int | None = None
    excluded: int | None = None
    parts: int | None = None
    memory: int | None = None
    metadata_dim: int | None = None
    shape: int | None = None


class TaskArrays(NamedTuple):
    """The arrays a compiled engine needs, padded to fixed sizes, with validity masks.

    O objects, Np positives, Nn user-added negatives, E excluded store indices, N parts,
    M memory records with R metadata values, S shape points; P patches, D descriptor size.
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
    shape: ShapeModel  # points (O, S, 3), normals (O, S, 3), valid (O, S); all invalid: no scan
    shape_descriptors: Float[Array, "O S D"]  # each scan sample's descriptor (zero where unseen)
    shape_seen: Bool[Array, "O S"]  # a posed photo saw the sample: its descriptor says its part
    shape_metadata: Float[Array, "O S R"]  # each scan sample's own metadata (zero rows: none)
    shape_part_prob: Float[Array, "O N S"]  # each scan sample's labelled part probabilities
    shape_labelled: Bool[Array, "O"]  # the object's scan carries part labels (set_shape_parts)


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
        self.format_version = FORMAT_VERSION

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
        if obj.shape_part_prob is not None and old in obj.shape_part_prob:
            obj.shape_part_prob = {(new if k == old else k): v for k, v in obj.shape_part_prob.items()}

    def remove_part(self, name: str, part: str) -> None:
        """Drop a part."""
        obj = self._object(name)
        if part not in obj.parts:
            raise InputError(f"object {name!r} has no part {part!r} (parts: {', '.join(obj.parts) or 'none'})")
        del obj.parts[part]
        if obj.shape_part_prob is not None:
            obj.shape_part_prob.pop(part, None)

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

    def set_shape(self, name: str, shape: ShapeModel | None, descriptors=None, metadata=None) -> None:
        """The object's scanned surface (``memory.shape_model``): points (S, 3) and outward unit
        normals (S, 3) in the scan's frame, metres, the area each point stands for (S,) m², and
        valid (S,). The engine registers it to each
        detection to fill in the hidden side (``geometry.register``); None removes it.

        ``descriptors`` (optional) are the samples' spatial descriptors from the scan's posed
        photos: a :class:`~vimex_jax.memory.VertexDescriptors` (``memory.vertex_descriptors(
        shape.points, views)``: descriptors (S, D) and which samples a photo saw) or a plain
        (S, D) array (all seen). With them the engine reads the object's parts on the fitted
        scan too (``fields.scan_parts``): the hidden side, and an instance coloured otherwise
        than the exemplars, take the parts the photos showed there.

        ``metadata`` (optional, (S, R)) are the samples' own metadata rows measured on the scan
        (``memory.shape_metadata``, laid out as the memory's records; a zero row: none). With
        them the engine reads the antipodal distances on the fitted scan
        (``fields.scan_metadata``) instead of the descriptor matches' expectation."""
        obj = self._object(name)
        if shape is None:
            obj.shape = obj.shape_descriptors = obj.shape_seen = obj.shape_metadata = obj.shape_part_prob = None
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
        obj.shape = ShapeModel(pts, nrm, areas, ok)
        obj.shape_descriptors, obj.shape_seen, obj.shape_metadata = desc, seen, meta
        obj.shape_part_prob = None  # labels of the previous scan's samples

    def set_shape_parts(self, name: str, part_prob: dict[str, Any] | None) -> None:
        """Part labels of the object's scan samples (after :meth:`set_shape`): ``{part name:
        (S,) p[A = part]}`` for every part of the object, each in [0, 1], summing to at most 1
        over the parts at every sample (the remainder is "none of the parts"), e.g.
        ``memory.scribble_parts`` of the parts' scribbles back-projected onto the scan. The
        engine then reads the scan's parts from them instead of from the samples'
        descriptors (``fields.scan_sample_parts``). None removes them; a new
        :meth:`set_shape` drops them, renaming or removing a part carries its row along, and
        a part added later needs labels again (:meth:`arrays` names it)."""
        obj = self._object(name)
        if part_prob is None:
            obj.shape_part_prob = None
            return
        if obj.shape is None:
            raise InputError(f"object {name!r} has no scan: call set_shape before set_shape_parts")
        if not isinstance(part_prob, dict):
            raise InputError(f"object {name!r} scan part labels must be a dict {{part name: (S,) array}}, "
                             f"got {type(part_prob).__name__}")
        unknown = sorted(set(part_prob) - set(obj.parts))
        missing = [p for p in obj.parts if p not in part_prob]
        if unknown or missing:
            raise InputError(f"object {name!r} scan part labels: one (S,) row per part of the object "
                             f"({', '.join(obj.parts) or 'none'}); unknown {unknown}, missing {missing}")
        count = len(obj.shape.valid)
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
        obj.shape_part_prob = rows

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
        when a count exceeds ``capacity`` or objects' memories disagree on R.
        """
        objs = list(self.objects.values())
        mems = [o.memory for o in objs if o.memory is not None]
        rs = {int(m.metadata.shape[1]) for m in mems}
        if len(rs) > 1:
            raise InputError(f"objects' memories have different metadata sizes {sorted(rs)}; they must agree")
        for o in objs:
            if o.shape_metadata is not None and rs and o.shape_metadata.shape[1] not in rs:
                raise InputError(f"object {o.name!r}: its scan's metadata has {o.shape_metadata.shape[1]} value(s) per "
                                 f"sample but the memories have {rs.pop()}; they must agree")
        rs |= {int(o.shape_metadata.shape[1]) for o in objs if o.shape_metadata is not None}
        if len(rs) > 1:
            raise InputError(f"objects' scans have different metadata sizes {sorted(rs)}; they must agree")

        def size(field: str, counts: list[int], default: int | None = None) -> int:
            cap = getattr(capacity, field)
            need = max(counts, default=0)
            if cap is None:
                return max(need, default if default is not None else 1, 1)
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
        s_n = size("shape", [len(o.shape.valid) for o in objs if o.shape is not None])
        d, p = self.dim, self.num_patches

        def pad(rows: np.ndarray, n: int, dtype=np.float32) -> np.ndarray:
            out = np.zeros((n,) + rows.shape[1:], dtype)
            out[: len(rows)] = rows
            return out

        def valid(count: int, n: int) -> np.ndarray:
            return np.arange(n) < count

        def z(*shape: int) -> np.ndarray:
            return np.zeros(shape, np.float32)

        rows = []
        for i in range(o_n):
            o = objs[i] if i < len(objs) else None
            if o is None:
                rows.append((False, 1, z(np_n, d), z(np_n, p, d), valid(0, np_n), z(nn_n, d), z(nn_n, p, d), valid(0, nn_n),
                             np.zeros(e_n, np.int32), valid(0, e_n), z(n_n, d), z(n_n), valid(0, n_n),
                             z(m_n, d), z(m_n, r_n), valid(0, m_n), z(s_n, 3), z(s_n, 3), z(s_n), valid(0, s_n),
                             z(s_n, d), valid(0, s_n), z(s_n, r_n), z(n_n, s_n), False))
                continue
            parts = list(o.parts.values())
            means = np.stack([pt.mean for pt in parts]) if parts else z(0, d)
            mem = o.memory or Memory(z(0, d), z(0, r_n), np.zeros(0, bool))
            shp = o.shape or ShapeModel(z(0, 3), z(0, 3), z(0), np.zeros(0, bool))
            shp_desc = z(0, d) if o.shape_descriptors is None else o.shape_descriptors
            shp_seen = np.zeros(0, bool) if o.shape_seen is None else o.shape_seen
            shp_meta = z(0, r_n) if o.shape_metadata is None else o.shape_metadata
            labels = z(n_n, s_n)
            if o.shape_part_prob is not None:
                for j, pt in enumerate(parts):
                    if pt.name not in o.shape_part_prob:
                        raise InputError(f"object {o.name!r}: its scan's part labels have no row for part {pt.name!r} "
                                         f"(added after set_shape_parts); set them again")
                    labels[j, : len(o.shape.valid)] = o.shape_part_prob[pt.name]
            rows.append((
                True, o.k,
                pad(o.glb, np_n), pad(o.spatial, np_n), valid(len(o.image_names), np_n),
                pad(o.neg_glb, nn_n), pad(o.neg_spatial, nn_n), valid(len(o.negative_names), nn_n),
                pad(np.asarray(o.excluded, np.int32), e_n, np.int32), valid(len(o.excluded), e_n),
                pad(means, n_n), pad(np.asarray([pt.c_A for pt in parts], np.float32), n_n), valid(len(parts), n_n),
                pad(np.asarray(mem.descriptors), m_n), pad(np.asarray(mem.metadata), m_n),
                pad(np.asarray(mem.valid), m_n, bool),
                pad(np.asarray(shp.points), s_n), pad(np.asarray(shp.normals), s_n), pad(np.asarray(shp.areas), s_n),
                pad(np.asarray(shp.valid), s_n, bool),
                pad(shp_desc, s_n), pad(shp_seen, s_n, bool), pad(shp_meta, s_n),
                labels, o.shape_part_prob is not None,
            ))
        cols = [np.stack(c) for c in zip(*rows)]
        return TaskArrays(
            c_mean=np.float32(self.c_mean),
            object_valid=cols[0].astype(bool),
            k=cols[1].astype(np.int32),
            pos_glb=cols[2], pos_spatial=cols[3], pos_valid=cols[4],
            neg_glb=cols[5], neg_spatial=cols[6], neg_valid=cols[7],
            excluded=cols[8], excluded_valid=cols[9],
            parts=PartSet(means=cols[10], c_A=cols[11], valid=cols[12]),
            memory=Memory(descriptors=cols[13], metadata=cols[14], valid=cols[15]),
            shape=ShapeModel(points=cols[16], normals=cols[17], areas=cols[18], valid=cols[19]),
            shape_descriptors=cols[20], shape_seen=cols[21].astype(bool), shape_metadata=cols[22],
            shape_part_prob=cols[23], shape_labelled=cols[24].astype(bool),
        )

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
            if o.shape is not None:
                seen = "" if o.shape_seen is None else f", {int(np.sum(o.shape_seen))} with descriptors"
                if o.shape_metadata is not None:
                    seen += f", {int(np.sum(o.shape_metadata[:, 0] > 0))} with metadata"
                lines.append(f"  scanned shape: {int(np.sum(o.shape.valid))} surface point(s){seen}")
                if o.shape_part_prob is not None:
                    lines.append("  scan part labels (mean p): " + ", ".join(
                        f"{p} {float(np.mean(r)):.2f}" for p, r in o.shape_part_prob.items()))
        return "\n".join(lines)

    # -- saving and loading --------------------------------------------------------------------
    def _array_tree(self) -> dict[str, np.ndarray]:
        """Flat {key: array} of everything array-valued, keys like ``objects.0.parts.1.descriptors``."""
        flat: dict[str, np.ndarray] = {}
        for i, o in enumerate(self.objects.values()):
            pre = f"objects.{i}"
            flat[f"{pre}.glb"], flat[f"{pre}.spatial"] = o.glb, o.spatial
            flat[f"{pre}.neg_glb"], flat[f"{pre}.neg_spatial"] = o.neg_glb, o.neg_spatial
            for j, p in enumerate(o.parts.values()):
                flat[f"{pre}.parts.{j}.descriptors"], flat[f"{pre}.parts.{j}.mean"] = p.descriptors, p.mean
            if o.memory is not None:
                for field in Memory._fields:
                    flat[f"{pre}.memory.{field}"] = np.asarray(getattr(o.memory, field))
            if o.shape is not None:
                for field in ShapeModel._fields:
                    flat[f"{pre}.shape.{field}"] = np.asarray(getattr(o.shape, field))
            if o.shape_descriptors is not None:
                flat[f"{pre}.shape_descriptors"], flat[f"{pre}.shape_seen"] = o.shape_descriptors, o.shape_seen
            if o.shape_metadata is not None:
                flat[f"{pre}.shape_metadata"] = o.shape_metadata
            if o.shape_part_prob:
                flat[f"{pre}.shape_part_prob"] = np.stack(list(o.shape_part_prob.values()))
        return {k: np.ascontiguousarray(v) for k, v in flat.items()}

    def _manifest(self, arrays: dict[str, np.ndarray]) -> dict:
        objects = []
        for o in self.objects.values():
            objects.append({
                "name": o.name,
                "images": list(o.image_names),
                "negatives": dataclasses.asdict(o.negatives) if o.negatives is not None else None,
                "k": o.k,
                "k_curve": [list(x) for x in o.k_curve] if o.k_curve else None,
                "decisions": {str(i): d for i, d in sorted(o.decisions.items())},
                "added_negatives": list(o.negative_names),
                "parts": [{"name": p.name, "num_descriptors": int(len(p.descriptors)), "c_A": float(p.c_A)} for p in o.parts.values()],
                "memory": None if o.memory is None else {"records": int(len(o.memory.valid)), "metadata_dim": int(o.memory.metadata.shape[1])},
                "shape": None if o.shape is None else {"points": int(len(o.shape.valid)),
                                                        "descriptors": o.shape_descriptors is not None,
                                                        "metadata": o.shape_metadata is not None,
                                                        "part_labels": None if o.shape_part_prob is None
                                                        else list(o.shape_part_prob)},
            })
        from vimex_jax import __version__

        return {
            "format": FORMAT,
            "format_version": self.format_version,
            "vimex_jax_version": __version__,
            "featurizer": self.featurizer,
            "descriptor_dim": self.dim,
            "num_patches": self.num_patches,
            "c_mean": self.c_mean,
            "objects": objects,
            "arrays": {k: {"shape": list(v.shape), "dtype": str(v.dtype)} for k, v in arrays.items()},
        }

    def save(self, path: str | Path) -> Path:
        """Write the task atomically to the directory ``path`` (module docstring); returns it.

        Refuses (InputError) to replace a directory that is not a task description.
        """
        path = Path(path)
        if path.exists() and not (path / MANIFEST).is_file():
            raise InputError(f"{path} exists and is not a task description; refusing to replace it")
        with storage.atomic_directory(path) as tmp:
            flat = self._array_tree()
            stored = {k: v for k, v in flat.items() if v.size}  # orbax refuses zero-size arrays
            if stored:
                import orbax.checkpoint as ocp

                tree = {"/".join(k.split(".")): v for k, v in stored.items()}
                with ocp.StandardCheckpointer() as ckpt:
                    ckpt.save((tmp / ARRAYS).resolve(), _nest(tree))
                    ckpt.wait_until_finished()
            manifest = self._manifest(flat)
            manifest["files"] = {rel: v["sha256"] for rel, v in storage.files_table(tmp / ARRAYS, tmp).items()}
            storage.write_manifest(tmp / MANIFEST, manifest)
        return path

    @classmethod
    def load(cls, path: str | Path, expect_featurizer: dict | None = None) -> "TaskDescription":
        """Read a saved task. Refuses another format version, or — given ``expect_featurizer``
        (``Featurizer.identity()``) — another featurizer or descriptor size (MismatchError); a
        missing, corrupt or truncated file raises FileFormatError naming it.
        """
        path = storage.recover(Path(path), MANIFEST)
        mpath = path / MANIFEST
        manifest = storage.read_manifest(path, _MANIFEST)
        saved = manifest["featurizer"]
        if expect_featurizer is not None:
            if int(saved.get("dim", -1)) != int(expect_featurizer.get("dim", -2)):
                raise MismatchError(
                    f"{path}: descriptor size {saved.get('dim')} (featurizer {describe_identity(saved)}) but the "
                    f"current featurizer {describe_identity(expect_featurizer)} gives {expect_featurizer.get('dim')}"
                )
            diff = identity_diff(saved, expect_featurizer)
            if diff:
                raise MismatchError(
                    f"{path}: built with featurizer {describe_identity(saved)}, current is "
                    f"{describe_identity(expect_featurizer)} ({diff})"
                )
        flat = _read_arrays(path, manifest)
        try:
            task = cls(saved, c_mean=float(manifest["c_mean"]))
            for i, om in enumerate(manifest["objects"]):
                pre = f"objects.{i}"
                neg = om["negatives"]
                obj = ObjectDescription(
                    name=om["name"], image_names=list(om["images"]),
                    glb=flat[f"{pre}.glb"], spatial=flat[f"{pre}.spatial"],
                    negatives=NegativeRef(neg["path"], dict(neg["featurizer"]), int(neg["count"])) if neg else None,
                    k=int(om["k"]), k_curve=[(int(a), float(b)) for a, b in om["k_curve"]] if om["k_curve"] else None,
                    decisions={int(i): str(d) for i, d in om["decisions"].items()},
                    negative_names=list(om["added_negatives"]),
                    neg_glb=flat[f"{pre}.neg_glb"], neg_spatial=flat[f"{pre}.neg_spatial"],
                )
                for j, pm in enumerate(om["parts"]):
                    obj.parts[pm["name"]] = Part(pm["name"], flat[f"{pre}.parts.{j}.descriptors"],
                                                 flat[f"{pre}.parts.{j}.mean"], float(pm["c_A"]))
                if om["memory"] is not None:
                    obj.memory = Memory(*(flat[f"{pre}.memory.{f}"] for f in Memory._fields))
                if om.get("shape") is not None:  # absent from tasks saved before scans were kept
                    obj.shape = ShapeModel(*(flat[f"{pre}.shape.{f}"] for f in ShapeModel._fields))
                    if om["shape"].get("descriptors"):  # absent from tasks saved before they were kept
                        obj.shape_descriptors = flat[f"{pre}.shape_descriptors"]
                        obj.shape_seen = flat[f"{pre}.shape_seen"].astype(bool)
                    if om["shape"].get("metadata"):  # absent from tasks saved before it was kept
                        obj.shape_metadata = flat[f"{pre}.shape_metadata"]
                    labels = om["shape"].get("part_labels")  # absent from tasks saved before they were kept
                    if labels is not None:
                        rows = flat[f"{pre}.shape_part_prob"] if labels else np.zeros((0, len(obj.shape.valid)))
                        if len(rows) != len(labels):
                            raise FileFormatError(f"{mpath}: object {obj.name!r} names {len(labels)} scan part "
                                                  f"label row(s) but holds {len(rows)}")
                        obj.shape_part_prob = {str(p): rows[j] for j, p in enumerate(labels)}
                task.objects[obj.name] = obj
        except (KeyError, TypeError, ValueError) as err:
            raise FileFormatError(f"{mpath}: incomplete task manifest ({type(err).__name__}: {err})") from None
        return task


# -- helpers -------------------------------------------------------------------------------------

_IDENTITY_KEYS = ("name", "dim", "patch_size", "stride", "image_size", "grid")


def describe_identity(ident: dict) -> str:
    """A featurizer identity in one readable phrase, for error messages."""
    return f"{ident.get('name')!r} (dim {ident.get('dim')}, stride {ident.get('stride')}, image size {ident.get('image_size')})"


def identity_diff(a: dict, b: dict) -> str:
    """'' when two featurizer identities agree, else which keys differ and how."""
    keys = sorted(set(a) | set(b), key=lambda k: (_IDENTITY_KEYS.index(k) if k in _IDENTITY_KEYS else 99, k))
    diffs = [f"{k}: {a.get(k)!r} vs {b.get(k)!r}" for k in keys if _norm(a.get(k)) != _norm(b.get(k))]
    return "; ".join(diffs)


def _norm(v):
    return list(v) if isinstance(v, tuple) else v


def _nest(flat: dict[str, np.ndarray]) -> dict:
    tree: dict = {}
    for key, v in flat.items():
        node = tree
        *head, last = key.split("/")
        for h in head:
            node = node.setdefault(h, {})
        node[last] = v
    return tree


def _flatten(tree, prefix: str = "") -> dict[str, np.ndarray]:
    out = {}
    for k, v in tree.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        out.update(_flatten(v, key) if isinstance(v, dict) else {key: v})
    return out


def _read_arrays(path: Path, manifest: dict) -> dict[str, np.ndarray]:
    try:
        specs = {k: (tuple(s["shape"]), np.dtype(s["dtype"])) for k, s in manifest["arrays"].items()}
        files = dict(manifest["files"])
    except (KeyError, TypeError, AttributeError) as err:
        raise FileFormatError(f"{path / MANIFEST}: incomplete task manifest ({err})") from None
    storage.check_files(path, {rel: (None, digest) for rel, digest in files.items()}, "task description")
    stored = {k for k, (shape, _) in specs.items() if int(np.prod(shape))}
    flat: dict[str, np.ndarray] = {}
    if stored:
        import orbax.checkpoint as ocp

        try:
            with ocp.StandardCheckpointer() as ckpt:
                flat = {k: np.asarray(v) for k, v in _flatten(ckpt.restore((path / ARRAYS).resolve())).items()}
        except Exception as err:  # orbax/tensorstore raise many types for a damaged checkpoint
            raise FileFormatError(f"{path / ARRAYS}: unreadable array checkpoint ({type(err).__name__}: {err})") from None
    for key, (shape, dtype) in specs.items():
        if key not in stored:
            flat[key] = np.zeros(shape, dtype)
        elif key not in flat or flat[key].shape != shape or flat[key].dtype != dtype:
            got = flat[key].shape if key in flat else "missing"
            raise FileFormatError(f"{path / ARRAYS}: array {key} is {got}, the manifest says {shape} {dtype}")
    return flat
