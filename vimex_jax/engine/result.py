"""What :meth:`Engine.infer <vimex_jax.engine.Engine.infer>` returns: detections with their
explanation, fields and grasps, as NumPy (the padded device output stays on ``.output``)."""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import jax
import numpy as np

from vimex_jax.engine.stages import EngineOutput, take
from vimex_jax.fields import ObjectField
from vimex_jax.geometry.register import Registration
from vimex_jax.recognition.device import KIND_NAMES


@dataclasses.dataclass(frozen=True)
class Neighbour:
    """One of a decision's nearest neighbours: ``kind`` "positive" / "user negative" /
    "store negative", ``index`` in its set, ``id`` (image name of a positive or user negative,
    store id of a store negative), ``distance`` d."""

    kind: str
    index: int
    id: Any
    distance: float

    @property
    def is_positive(self) -> bool:
        return self.kind == "positive"


@dataclasses.dataclass(frozen=True)
class Grasp:
    """One grasp: ``pose`` (4, 4) gripper → camera, ``width`` metres, ``log_weight`` (normalised
    over the part's particles), ``part`` name, ``routine`` "visible" / "occluded" (the particle filter) or "scan" (the fitted
    scan's own candidates, :mod:`vimex_jax.grasp.carried`)."""

    pose: np.ndarray
    width: float
    log_weight: float
    part: str
    routine: str


@dataclasses.dataclass(frozen=True)
class Detection:
    """One recognised object in a scene, with its explanation, fields and grasps.

    object, object_index: the task object; proposal: the mask slot; mask (H, W) bool.
    label, rank, k, best_positive, exact, num_uncertain, marginal_error: the decision (section
    5.1; see :class:`Recognition`); neighbours: its nearest neighbours, nearest first.
    field: the :class:`ObjectField` (NumPy); part_names; part_prob: {part: (X, Y, Z)};
    metadata: (X, Y, Z, R) expected metadata (antipodal distance in channel 0).
    grasps: {part: GraspParticles (NumPy, all particles)}; best_grasps: {part: [Grasp, ...]}
    heaviest first, only grasps with a finite weight.
    shape: the registration of the object's scan (:class:`~vimex_jax.geometry.register.
    Registration`, NumPy); ``shape.ok`` says whether the field's hidden side was filled in.
    shape_chosen: the proposal's nearest positive was another object's, and the scans moved it
    here: within ``ShapeCompletion.tie_margin`` of this one's this object's scan fitted the view
    better, or that object's fit was refused and this one's passed (``ShapeCompletion.refits``).
    """

    object: str
    object_index: int
    proposal: int
    mask: np.ndarray
    label: bool
    rank: int
    k: int
    best_positive: float
    exact: bool
    num_uncertain: int
    marginal_error: float
    neighbours: list
    field: ObjectField
    part_names: list
    part_prob: dict
    metadata: np.ndarray
    grasps: dict
    best_grasps: dict
    shape: Registration | None = None
    shape_chosen: bool = False


class EngineResult(list):
    """The detections of one scene (a list of :class:`Detection`), with the padded
    :class:`EngineOutput` as ``.output`` (NumPy). Empty when nothing of the task is in view."""

    def __init__(self, detections: Sequence[Detection], output: EngineOutput):
        super().__init__(detections)
        self.output = output


def build_result(engine, out: EngineOutput) -> EngineResult:
    """The friendly result of one scene's padded output (``engine`` names the neighbours)."""
    out = jax.tree.map(np.asarray, out)
    task = engine.task
    names = task.object_names()
    rec = out.recognition
    detections = []
    routines = {0: "visible", 1: "occluded", 2: "scan"}
    for slot in range(out.slot_proposal.shape[0]):
        if not out.slot_valid[slot]:
            continue
        q, o = int(out.slot_proposal[slot]), int(out.slot_object[slot])
        obj = task.objects[names[o]]
        neighbours = []
        for j in np.flatnonzero(rec.nn_valid[q, o]):
            kind, index = int(rec.nn_kind[q, o, j]), int(rec.nn_index[q, o, j])
            neighbours.append(Neighbour(KIND_NAMES[kind], index, engine.neighbour_id(o, kind, index),
                                        float(rec.nn_distance[q, o, j])))
        field = take(out.fields, slot)
        part_names = list(obj.parts)
        grasps, best = {}, {}
        for n, part in enumerate(part_names):
            g = take(out.grasps, slot, n)
            grasps[part] = g
            best[part] = [Grasp(g.pose[i], float(g.width[i]), float(g.log_weight[i]), part,
                                routines.get(int(g.routine[i]), str(int(g.routine[i]))))
                          for i in g.best if np.isfinite(g.log_weight[i])]
        detections.append(Detection(
            object=names[o], object_index=o, proposal=q, mask=out.proposals.masks[q],
            label=bool(rec.label[q, o]), rank=int(rec.rank[q, o]), k=int(obj.k),
            best_positive=float(rec.best_positive[q, o]), exact=bool(rec.exact[q, o]),
            num_uncertain=int(rec.num_uncertain[q, o]), marginal_error=float(rec.marginal_error[q, o]),
            neighbours=neighbours, field=field, part_names=part_names,
            part_prob={p: field.part_prob[n] for n, p in enumerate(part_names)},
            metadata=field.metadata, grasps=grasps, best_grasps=best, shape=take(out.shapes, slot),
            shape_chosen=bool(out.shape_chosen[slot]),
        ))
    return EngineResult(detections, out)
