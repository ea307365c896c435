"""Scan: an object's scanned surface with everything measured on its samples, as one pytree.

A scan is S surface samples (``memory.shape_model``) in the scan's own frame, metres. Each sample
carries its outward unit normal and the area it stands for, and optionally what the scan's posed
photos saw there (a spatial descriptor), its own metadata row (antipodal distances, laid out as
the memory's records) and labelled part probabilities. The task keeps one :class:`Scan` per
scanned object (:attr:`vimex_jax.task.ObjectDescription.scan`) and hands the engine a padded
one with a leading (O,) object axis (:attr:`vimex_jax.task.TaskArrays.scan`); registration and
completion take its surface alone (:attr:`Scan.model`, a
:class:`~vimex_jax.geometry.register.ShapeModel`).
"""

from __future__ import annotations

from typing import Any, NamedTuple

from jaxtyping import Array, Bool, Float

from vimex_jax.geometry.register import ShapeModel


class Scan(NamedTuple):
    """One object's scan (S samples, D descriptor size, N parts, R metadata values).

    points:      (S, 3) surface points, metres, in the scan's frame.
    normals:     (S, 3) outward unit normals.
    areas:       (S,) surface area each sample stands for, m².
    valid:       (S,) False for padding.
    descriptors: (S, D) each sample's spatial descriptor from the scan's posed photos, zero
                 where no photo saw it; None on the host when the scan came without them.
    seen:        (S,) a posed photo saw the sample (its descriptor says its part); None with
                 ``descriptors``.
    parts:       labelled part probabilities p[A = part] of each sample. On the host
                 (:attr:`ObjectDescription.scan <vimex_jax.task.ObjectDescription>`) a dict
                 ``{part name: (S,)}`` (None: no labels), so that renaming or removing a part
                 carries its row along; padded for the engine an (N, S) array in the object's
                 part order (zero rows where unlabelled).
    labelled:    () the scan carries part labels (``TaskDescription.set_shape_parts``); on the
                 host ``parts is not None``.
    metadata:    (S, R) each sample's own metadata row (a zero row: none); None on the host
                 when the scan came without it.
    grasps:      antipodal grasp candidates on the scan, in its frame
                 (:class:`~vimex_jax.grasp.carried.CarriedGrasps`, G rows), which the engine
                 poses with a fit; None on the host before they are sampled.
    inside:      the scan's winding number on a grid in its frame
                 (:class:`~vimex_jax.geometry.register.InsideGrid`), which says which voxels
                 of a fitted detection's field lie inside it; None on the host before it is
                 computed.
    rests:       the sides the scan can stand on
                 (:class:`~vimex_jax.geometry.starts.RestSides`), where a fit resting on a
                 table starts; None on the host, where the task's arrays compute them.
    """

    points: Float[Array, "S 3"]
    normals: Float[Array, "S 3"]
    areas: Float[Array, "S"]
    valid: Bool[Array, "S"]
    descriptors: Float[Array, "S D"] | None = None
    seen: Bool[Array, "S"] | None = None
    parts: Any = None
    labelled: Any = False
    metadata: Float[Array, "S R"] | None = None
    grasps: Any = None
    inside: Any = None
    rests: Any = None

    @property
    def model(self) -> ShapeModel:
        """The surface alone, as ``geometry.register`` (register, subsample, inside_model) takes it;
        with a leading (O,) axis when the scan has one."""
        return ShapeModel(self.points, self.normals, self.areas, self.valid)

    @classmethod
    def of(cls, model: ShapeModel, descriptors=None, seen=None, metadata=None) -> "Scan":
        """A scan of ``model``'s surface with the given optional per-sample arrays, unlabelled."""
        return cls(model.points, model.normals, model.areas, model.valid, descriptors, seen, None, False, metadata, None,
                   None)
