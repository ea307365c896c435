"""The engine: one compiled RGB-D scene → detections → fields → grasps path (paper Fig. 1, §5).

Everything from the mask proposals to the grasp particles is one pure JAX function
(:func:`infer_arrays`) on padded, fixed shapes sized by a frozen :class:`EngineConfig`, so a new
scene of the same shape never recompiles (:class:`Engine` compiles the built-in proposer apart, so
that scenes with and without caller masks share one compiled recognition-to-grasps function):

1. proposals: the built-in :class:`~vimex_jax.proposals.DepthProposer` (or masks given by the
   caller, e.g. SAM's, padded with :func:`~vimex_jax.proposals.from_sam`);
2. section 4 crops of every proposal slot and the featurizer's :meth:`apply`;
3. any-top-K recognition of every (proposal, task object) pair (section 5.1, DESIGN.md "Where the
   negatives live"): the global descriptors of *all* store negatives are on the device, and the
   spatial descriptors of the positives, the user-added negatives and a per-object *working set*
   of hard negatives (the store negatives nearest to the positives by appearance, chosen when
   the engine is built). On-device candidates are bounded by the appearance bound, tightened by
   the row/column transport bound where that can matter, and the lowest-bound ones are solved
   with distance.py's Sinkhorn: positives first, then negatives only while one can still change
   the decision (a crop is positive iff fewer than K negatives are nearer than its nearest
   positive). Every other negative contributes only its appearance bound
   ``d >= -max(0, g·g')``; ``exact`` says that no negative whose bound could beat that threshold
   was left unsolved (so the label equals the exhaustive search's);
4. each proposal goes to at most one task object (positive, nearest best positive; with shape
   completion, a near tie between two objects goes to the one whose scan fits the view better,
   :func:`stage_register`); the first ``max_detections`` slots (detections first) get an
   :class:`~vimex_jax.fields.ObjectField` with that object's parts and memory (section 5.2,
   5.3) and grasp particles for every part (section 6), masked by validity, so shapes never
   depend on the scene.

Padding costs little: padding proposal slots, padding objects, empty detection slots and padded
parts are skipped with ``lax.cond`` inside ``lax.map`` loops (their outputs are zeros, ``-inf``
log-weights and ``valid`` False). Under an outer ``vmap`` (``infer_batch``, a user's batch) both
sides of each ``cond`` run and the same zeros are selected, so the results agree.

Public API: :class:`EngineConfig`, :class:`Engine` (``infer`` → :class:`EngineResult`, a list of
:class:`Detection`; ``infer_batch``), and the pure :func:`infer_arrays`, which a robot stack can
call inside its own ``jax.jit`` / ``jax.vmap`` (no host callbacks).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from vimex_jax.errors import FileFormatError, InputError, MismatchError
from vimex_jax.features import preprocess
from vimex_jax.features.base import Featurizer
from vimex_jax.fields import (
    FieldConfig,
    ObjectField,
    complete_field,
    object_field,
    scan_metadata,
    scan_parts,
    scan_sample_parts,
)
from vimex_jax.geometry import camera, voxels
from vimex_jax.geometry.register import RegisterConfig, Registration, ShapeModel, register, subsample
from vimex_jax.grasp import GraspConfig, GraspParticles, infer_grasps_all_parts, posed_surface
from vimex_jax.grasp.contacts import cavity_widths
from vimex_jax.proposals import DepthProposerConfig, Proposals, fit_plane, from_sam, propose_masks
from vimex_jax.recognition.distance import SinkhornConfig, d_ot, transport_bound

# Kinds of neighbour in a decision's explanation.
POSITIVE = 0
USER_NEGATIVE = 1
STORE_NEGATIVE = 2
KIND_NAMES = {POSITIVE: "positive", USER_NEGATIVE: "user negative", STORE_NEGATIVE: "store negative"}


# --------------------------------------------------------------------------------------- config


@dataclasses.dataclass(frozen=True)
class EngineConfig:
    """Every size of the compiled path (static: a change recompiles). Metres, pixels.

    image_size:      (H, W) of the scenes.
    crop_size, patch_size, stride: the featurizer's crop and patch grid (checked against it).
    max_proposals:   Q, mask-proposal slots per scene.
    max_detections:  slots that get fields and grasps (detections are packed first); ``None``
                     means every proposal slot.
    max_objects, max_positives, max_user_negatives, max_excluded, max_parts, max_memory,
    metadata_dim:    the padded task sizes (:class:`~vimex_jax.task.TaskCapacity`).
    max_k:           neighbours reported per decision; every object's K must be <= it.
    working_set:     W, store negatives per object whose spatial descriptors live on the device.
    positive_solves, negative_solves: at most this many Sinkhorn solves per (proposal, object)
                     among the positives and among the on-device negatives, lowest bound first;
                     a solve that cannot change the decision is skipped.
    bound_chunk:     candidates whose transport bound is computed together; chunks whose
                     appearance bound already rules them out are skipped.
    slack:           margin for Sinkhorn's marginal error in the pruning tests (as in topk).
    negatives_dtype: storage of the on-device negative descriptors ("float32" or "bfloat16").
    sinkhorn:        the transport solver (distance.py; kernels/sinkhorn.py by default), fixed
                     iteration count: 150 at momentum 1.7 converges to ≤ 1e-5 marginal error on
                     clustered 256- and 961-patch sets (SinkhornConfig's measurements); the
                     decision shortcut keeps the number of solves small.
    voxels:          the object grid (shape, tolerance, margins).
    memory_chunk, surface_block: the metadata softmax streaming (FieldConfig).
    metadata_scale:  β in the metadata softmax ``softmax_i(β z_i·f(x))`` (FieldConfig). 100,
                     not the section's literal 1: on unit descriptors β = 1 gives every surface
                     voxel about the memory's mean antipodal distance (a drill's barrel and its
                     handle the same 4.5 cm), while β = 100 retrieves the nearest records'
                     distances; on the grasp benchmark it turned far-finger collisions on the
                     drill barrel into successes (benchmarks/grasp_sim.py).
    grasp:           particles per detection (one set weighed for each of its parts) and the
                     grasp loss (GraspConfig).
    max_shape:       S, points of an object's scanned surface (``TaskDescription.set_shape``;
                     ``memory.shape_model`` takes 8192).
    shape_completion: how each detection's scan is registered to it (``geometry.register``)
                     to fill in the hidden side of its field (``fields.complete_field``): the
                     far finger is then tested against the far side it will meet, and both
                     contacts on the posed scan against the friction cone
                     (``GraspConfig.scan_contact_weight``, ``grasp.contacts``). ``None``
                     (the default, the paper's one-view fields) turns it off; an object
                     without a scan, or a fit that fails its thresholds (another instance, a
                     bad mask), keeps the one-view field. ``RegisterConfig()`` turns it on: on
                     the grasp benchmark it lifts the annotated instances' success from 75 %
                     to 85 % (seed 0, 4 keys), and costs about 5 s per scene on two CPU cores
                     (0.2 s without). ``RegisterConfig(scale_range=r)`` also fits instances of
                     other proportions than the scan's (about 7 s per scene).
    scan_part_weight: how far a fitted scan's own part readings count (``fields.scan_parts``):
                     where the task gives the scan's samples descriptors (``set_shape``; their
                     parts are its labels where ``set_shape_parts`` gave them), each
                     voxel's part probabilities are multiplied by the scan's near it, raised to
                     this power; 0 leaves the fields to the view alone.
    scan_label_stretch: the most a fit may stretch the scan along any of its axes (``|scale −
                     1|``, :class:`~vimex_jax.geometry.register.Registration`) for the scan's
                     part labels (``set_shape_parts``) to be read on it; a fit stretched further
                     is of another instance, whose parts the labels' borders miss, and reads
                     the samples' descriptors instead. On the grasp benchmark the annotated
                     instance's fits stretch by 1.3 % at most, the second instances' by 9 % or
                     more. A rigid fit (``RegisterConfig.scale_range`` 0) always reads them.
    scan_metadata_weight: where the task gives the scan's samples their own metadata
                     (``set_shape(..., metadata=memory.shape_metadata(...))``), each surface
                     voxel of a fitted detection takes this share of its metadata from the
                     posed scan near it (``fields.scan_metadata``): 0 (the default) keeps the
                     descriptor matches' expectation (section 5.3), 1 reads the antipodal
                     distances off the scanned instance alone. On the grasp benchmark 1 (with
                     ``GraspConfig.scan_pad_margin=0.003``) grasps the blue mug's body across
                     instead of pinching its rim, but closes tighter on the handles, and the
                     mean over 4 keys does not rise (benchmarks/grasp_sim.md).
    scan_part_radius: metres; the reach of a voxel's reading on the scan (a cube), for its
                     parts and its metadata.
    shape_tie_margin: with shape completion on, a proposal whose second-nearest accepting
                     object's best positive lies within this of its nearest one's has both
                     objects' scans registered to it, and the better fit takes it
                     (:func:`stage_register`): a fit that passes beats one that fails, and of
                     two that pass the lower ``(1 − inliers) + violation_weight · violation``
                     wins. The nearest object keeps the proposal when it has no scan, when
                     neither fit passes, or when the margin is 0 (nearest positive always, as
                     without shape completion). Two objects can sit as near one crop by
                     appearance: on the grasp benchmark every object accepts every view, and
                     the drill's nearest positive to a red pan's view was nearer than the pan's
                     by 0.0013, while the pan's scan fitted it with every point explained and
                     the drill's explained none. Costs one more fit per contested detection;
                     under an outer ``vmap`` (``infer_batch``) both sides of the ``cond`` run,
                     so every detection pays it, and 0 leaves it out of the compiled path.
    collision_points: scene points (outside the object, nearest to its box) the gripper avoids;
    collision_stride: pixel stride of the point image they are drawn from;
    collision_reach: metres around the object's box beyond which scene points are ignored.
    proposer:        the built-in DepthProposer (its max_proposals is set to ``max_proposals``).
    featurizer:      the :class:`Featurizer` whose ``apply`` runs inside (set by :class:`Engine`
                     or :meth:`for_featurizer`; compared by identity).
    """

    image_size: tuple[int, int] = (480, 640)
    crop_size: int = 224
    patch_size: int = 14
    stride: int = 14
    max_proposals: int = 8
    max_detections: int | None = None
    max_objects: int = 4
    max_positives: int = 16
    max_user_negatives: int = 8
    max_excluded: int = 64
    max_parts: int = 4
    max_memory: int = 4096
    metadata_dim: int = 1
    max_k: int = 8
    working_set: int = 32
    positive_solves: int = 4
    negative_solves: int = 4
    bound_chunk: int = 8
    slack: float = 1e-3
    negatives_dtype: str = "float32"
    sinkhorn: SinkhornConfig = SinkhornConfig(iterations=150, momentum=1.7)
    voxels: voxels.VoxelConfig = voxels.VoxelConfig()
    memory_chunk: int = 1024
    surface_block: int = 1024
    metadata_scale: float = 100.0
    grasp: GraspConfig = GraspConfig()
    max_shape: int = 8192
    shape_completion: RegisterConfig | None = None
    scan_part_weight: float = 1.0
    scan_metadata_weight: float = 0.0
    scan_part_radius: float = 0.005
    scan_label_stretch: float = 0.05
    shape_tie_margin: float = 0.05
    collision_points: int = 256
    collision_stride: int = 4
    collision_reach: float = 0.12
    proposer: DepthProposerConfig = DepthProposerConfig()
    featurizer: Featurizer | None = dataclasses.field(default=None, repr=False)

    def __post_init__(self):
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            raise InputError(f"EngineConfig.image_size must be (H, W) positive, got {self.image_size}")
        object.__setattr__(self, "image_size", tuple(int(n) for n in self.image_size))
        positive = ("crop_size", "patch_size", "stride", "max_proposals", "max_objects", "max_positives",
                    "max_user_negatives", "max_excluded", "max_parts", "max_memory", "metadata_dim",
                    "max_shape", "max_k", "working_set", "positive_solves", "negative_solves", "bound_chunk", "memory_chunk",
                    "surface_block", "collision_points", "collision_stride")
        for name in positive:
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise InputError(f"EngineConfig.{name} must be a positive integer, got {value!r}")
        if self.max_detections is not None and not 1 <= self.max_detections <= self.max_proposals:
            raise InputError(
                f"EngineConfig.max_detections must be in [1, max_proposals={self.max_proposals}], "
                f"got {self.max_detections}")
        if self.negatives_dtype not in ("float32", "bfloat16", "float16"):
            raise InputError(f"EngineConfig.negatives_dtype must be float32, bfloat16 or float16, got "
                             f"{self.negatives_dtype!r}")
        if not self.metadata_scale > 0:
            raise InputError(f"EngineConfig.metadata_scale must be > 0, got {self.metadata_scale}")
        if not self.scan_part_weight >= 0:
            raise InputError(f"EngineConfig.scan_part_weight must be >= 0, got {self.scan_part_weight}")
        if not 0 <= self.scan_metadata_weight <= 1:
            raise InputError(f"EngineConfig.scan_metadata_weight must be in [0, 1], got {self.scan_metadata_weight}")
        if not self.shape_tie_margin >= 0:
            raise InputError(f"EngineConfig.shape_tie_margin must be >= 0, got {self.shape_tie_margin}")
        if not self.scan_label_stretch >= 0:
            raise InputError(f"EngineConfig.scan_label_stretch must be >= 0, got {self.scan_label_stretch}")
        if not self.scan_part_radius > 0:
            raise InputError(f"EngineConfig.scan_part_radius must be > 0 metres, got {self.scan_part_radius}")
        if not self.slack >= 0:
            raise InputError(f"EngineConfig.slack must be >= 0, got {self.slack}")
        if self.proposer.max_proposals != self.max_proposals:
            object.__setattr__(self, "proposer",
                               dataclasses.replace(self.proposer, max_proposals=self.max_proposals))

    @classmethod
    def for_featurizer(cls, featurizer: Featurizer, **overrides) -> "EngineConfig":
        """A config whose crop and patch grid are the featurizer's (``overrides`` set the rest)."""
        return cls(crop_size=int(featurizer.image_size), patch_size=int(featurizer.patch_size),
                   stride=int(featurizer.stride), featurizer=featurizer, **overrides)

    @property
    def detections(self) -> int:
        """Slots that get fields and grasps (static)."""
        return self.max_proposals if self.max_detections is None else self.max_detections

    @property
    def field_config(self) -> FieldConfig:
        return FieldConfig(self.voxels, self.patch_size, self.stride, self.memory_chunk, self.surface_block,
                           self.metadata_scale)

    def capacity(self):
        """The :class:`~vimex_jax.task.TaskCapacity` the engine pads a task to."""
        from vimex_jax.task import TaskCapacity

        return TaskCapacity(objects=self.max_objects, positives=self.max_positives,
                            negatives=self.max_user_negatives, excluded=self.max_excluded,
                            parts=self.max_parts, memory=self.max_memory, metadata_dim=self.metadata_dim,
                            shape=self.max_shape)


# --------------------------------------------------------------------------------------- arrays


class EngineArrays(NamedTuple):
    """Everything of the task the compiled path reads (a pytree; O objects, P patches, D dims).

    task:          the padded :class:`~vimex_jax.task.TaskArrays` (positives, user negatives,
                   K, parts, memory, c_mean).
    neg_glb:       (S, D) global descriptors of every store negative of every object (stores
                   concatenated; at least one row, padding marked in ``neg_candidate``).
    neg_candidate: (O, S) store rows that are negatives of object o and NOT in its working set
                   (excluded rows removed): only their appearance bound is known on the device.
    ws_index:      (O, W) row of ``neg_glb`` of each working-set negative.
    ws_glb:        (O, W, D) and ws_spatial (O, W, P, D) their descriptors; ws_valid (O, W).
    shape_parts:   (O, N, M) each scan sample's part probabilities: the task's labels where it
                   has them (``TaskDescription.set_shape_parts``), else read from the samples'
                   descriptors (:func:`~vimex_jax.fields.scan_sample_parts`; uniform where an
                   object has no scan), for the field's parts from a registered scan and the
                   grasps' contacts on it.
    shape_parts_read: (O, N, M) the descriptors' reading alone, for a fit stretched past
                   ``EngineConfig.scan_label_stretch`` (:func:`scan_sample_parts_of`).
    shape_cavity:  (O, M) each scan sample's empty width in front of it
                   (:func:`~vimex_jax.grasp.contacts.cavity_widths`; ``inf`` where open), for
                   the grasps' pads pressed into its hollows.
    """

    task: Any
    neg_glb: Float[Array, "S D"]
    neg_candidate: Bool[Array, "O S"]
    ws_index: Int[Array, "O W"]
    ws_glb: Float[Array, "O W D"]
    ws_spatial: Float[Array, "O W P D"]
    ws_valid: Bool[Array, "O W"]
    shape_parts: Float[Array, "O N M"]
    shape_parts_read: Float[Array, "O N M"]
    shape_cavity: Float[Array, "O M"]


class Recognition(NamedTuple):
    """Decisions of every (proposal, object) pair, (Q, O) unless stated.

    label:          any-top-K positive (False for padding slots and padding objects).
    rank:           negatives found nearer than the nearest positive, capped at K.
    best_positive:  d to the nearest positive (+inf when the object has none).
    exact:          no negative whose bound could beat ``best_positive`` was left unsolved
                    (neither off the device nor beyond the solve budget).
    num_uncertain:  how many such negatives there were (grow ``working_set`` when > 0); 0 when
                    the decision is settled anyway (K solved negatives beat every positive).
    marginal_error: the largest Sinkhorn marginal error of the pair's solves.
    solves:         Sinkhorn solves run for the pair (0 for padding; at most positive_solves +
                    negative_solves; those that could not change the decision are skipped).
    nn_distance:    (Q, O, Kmax) the nearest solved candidates' d, ascending (+inf padding).
    nn_kind:        (Q, O, Kmax) POSITIVE / USER_NEGATIVE / STORE_NEGATIVE.
    nn_index:       (Q, O, Kmax) index in its set (positive, user negative, or row of neg_glb).
    nn_valid:       (Q, O, Kmax) a real neighbour among the object's first K.
    """

    label: Bool[Array, "Q O"]
    rank: Int[Array, "Q O"]
    best_positive: Float[Array, "Q O"]
    exact: Bool[Array, "Q O"]
    num_uncertain: Int[Array, "Q O"]
    marginal_error: Float[Array, "Q O"]
    solves: Int[Array, "Q O"]
    nn_distance: Float[Array, "Q O K"]
    nn_kind: Int[Array, "Q O K"]
    nn_index: Int[Array, "Q O K"]
    nn_valid: Bool[Array, "Q O K"]


class EngineOutput(NamedTuple):
    """The padded result of one scene (a pytree; add a leading batch axis under vmap).

    proposals:   the Q mask proposals (masks (Q, H, W), valid, area).
    crop:        the Q crop transforms (image pixel → crop pixel).
    recognition: the (Q, O) decisions.
    assigned:    (Q,) task object of each proposal, -1 for none.
    slot_proposal: (Dn,) the proposal in each detection slot (detections first, by proposal).
    slot_object: (Dn,) its object (-1 when the slot is empty); slot_valid (Dn,).
    fields:      ObjectField with leading (Dn,) axis; ``valid`` False on empty slots.
    grasps:      GraspParticles with leading (Dn, N) axes (N = max_parts); all ``-inf``
                 log-weights on empty slots and padded parts.
    part_valid:  (Dn, N) whether part n of the slot's object exists.
    shapes:      Registration with leading (Dn,) axis: the scan's pose (model → camera) and
                 fit in each slot; ``ok`` False where the field was not completed.
    shape_chosen: (Dn,) the slot's object is not its proposal's nearest positive: the scans'
                 fits chose it (``EngineConfig.shape_tie_margin``).
    """

    proposals: Proposals
    crop: preprocess.CropTransform
    recognition: Recognition
    assigned: Int[Array, "Q"]
    slot_proposal: Int[Array, "Dn"]
    slot_object: Int[Array, "Dn"]
    slot_valid: Bool[Array, "Dn"]
    fields: ObjectField
    grasps: GraspParticles
    part_valid: Bool[Array, "Dn N"]
    shapes: Registration
    shape_chosen: Bool[Array, "Dn"]


# ---------------------------------------------------------------------------- the pure path


def _tighten(config: EngineConfig, qz, s, z, ok, threshold):
    """Bounds of candidates (s (C,), z (C, P, D), ok (C,)) against one crop, tightened lazily.

    Every candidate starts at its appearance bound ``-max(0, s)``; chunks of ``bound_chunk``
    candidates, taken in order of that bound, get the row/column transport bound
    ``max(0, s) * transport_bound`` only while their lowest bound - slack is below
    ``threshold`` (a chunk beyond it cannot change the decision, and the transport bound, one
    P x P x D matmul, costs about half a Sinkhorn solve). Invalid rows are +inf.
    """
    n = s.shape[0]
    c = min(config.bound_chunk, n)
    chunks = -(-n // c)
    app = jnp.where(ok, -jnp.maximum(s, 0.0), jnp.inf)
    order = jnp.argsort(app)
    # Pad the order to whole chunks by repeating the last (highest-bound) candidate.
    order = jnp.concatenate([order, jnp.full((chunks * c - n,), order[-1])])

    def chunk(i, bound):
        idx = jax.lax.dynamic_slice_in_dim(order, i * c, c)

        def tight(b):
            tb = jax.vmap(lambda zc: transport_bound(qz, zc.astype(jnp.float32)))(z[idx])
            return b.at[idx].set(jnp.where(ok[idx], jnp.maximum(s[idx], 0.0) * tb, jnp.inf))

        return jax.lax.cond(app[idx[0]] - config.slack < threshold, tight, lambda b: b, bound)

    return jax.lax.fori_loop(0, chunks, chunk, app)


def _solve_in_order(config: EngineConfig, qz, s, z, bound, n, best, k):
    """Sinkhorn solves of the n lowest-bound candidates, skipping those that cannot matter.

    With ``k`` None (positives) a candidate is solved while its bound - slack is below the best
    distance so far (it could lower it); otherwise (negatives, ``best`` fixed) while it could
    beat ``best`` and fewer than ``k`` solved negatives already do (then the label is settled).
    Returns index (n,), d (n,) (+inf unsolved), solved (C,), the best found, the largest
    marginal error and the number of solves run. A skip is a real branch (``lax.cond``) unless
    an outer ``vmap`` batches it (then every budgeted solve runs and the skipped are masked).
    """
    neg_bound, idx = jax.lax.top_k(-bound, n)
    inf = jnp.float32(jnp.inf)

    def step(j, state):
        d, err, best_now, near, runs = state
        i = idx[j]
        need = jnp.isfinite(neg_bound[j]) & (-neg_bound[j] - config.slack < best_now)
        if k is not None:
            need &= near < k

        def solve(_):
            ot = d_ot(qz, z[i].astype(jnp.float32), config=config.sinkhorn)
            return jnp.maximum(s[i], 0.0) * ot.cost, ot.marginal_error

        dj, ej = jax.lax.cond(need, solve, lambda _: (inf, jnp.float32(0.0)), None)
        near = near + (dj < best).astype(jnp.int32)
        best_now = best_now if k is not None else jnp.minimum(best_now, dj)
        return d.at[j].set(dj), jnp.maximum(err, ej), best_now, near, runs + need.astype(jnp.int32)

    init = (jnp.full((n,), inf), jnp.float32(0.0), best, jnp.int32(0), jnp.int32(0))
    d, err, best_now, _, runs = jax.lax.fori_loop(0, n, step, init)
    solved = jnp.zeros(bound.shape, bool).at[idx].set(jnp.isfinite(d))
    return idx, d, solved, best_now, err, runs


def _recognise_pair(config: EngineConfig, qg, qz, s_store, obj) -> tuple:
    """Any-top-K decision of one crop against one object, on the device (section 5.1).

    qg (D,), qz (P, D): the crop; s_store (S,): its inner products with every store negative;
    obj: that object's slices of :class:`EngineArrays` (positives, user negatives, working set,
    the off-device mask, K). Positives are solved first (lowest bound first, only while one could
    lower the best positive distance), then negatives only while they could change the decision
    (DESIGN.md: positive iff fewer than K negatives are nearer than the nearest positive).
    """
    (pos_glb, pos_z, pos_ok, un_glb, un_z, un_ok, ws_glb, ws_z, ws_ok, ws_index, off_device, k,
     valid_obj) = obj
    slack = config.slack
    inf = jnp.float32(jnp.inf)

    s_pos = pos_glb.astype(jnp.float32) @ qg
    b_pos = _tighten(config, qz, s_pos, pos_z, pos_ok, inf)
    n_pos = min(config.positive_solves, b_pos.shape[0])
    p_idx, d_pos, p_solved, best, err_p, runs_p = _solve_in_order(config, qz, s_pos, pos_z, b_pos, n_pos, inf, None)
    has_pos = jnp.isfinite(best) & valid_obj

    neg_glb = jnp.concatenate([un_glb, ws_glb])
    neg_z = jnp.concatenate([un_z, ws_z])
    neg_ok = jnp.concatenate([un_ok, ws_ok])
    s_neg = neg_glb.astype(jnp.float32) @ qg
    # Without a positive the label is negative whatever the negatives: nothing to tighten or solve.
    threshold = jnp.where(has_pos, best, -inf)
    b_neg = _tighten(config, qz, s_neg, neg_z, neg_ok, threshold)
    n_neg = min(config.negative_solves, b_neg.shape[0])
    n_idx, d_neg, n_solved, _, err_n, runs_n = _solve_in_order(config, qz, s_neg, neg_z, b_neg, n_neg, threshold, k)

    # A candidate "could beat" the threshold when bound - slack < best (topk's pruning rule).
    pos_unsure = jnp.sum(~p_solved & pos_ok & (b_pos - slack < best))
    near = jnp.sum(d_neg < best)
    neg_unsure = jnp.sum(~n_solved & neg_ok & (b_neg - slack < best))
    app_bound = -jnp.maximum(s_store, 0.0)
    off_unsure = jnp.sum(off_device & (app_bound - slack < best))
    uncertain = (pos_unsure + neg_unsure + off_unsure).astype(jnp.int32)
    label = has_pos & (near < k)
    # K solved negatives nearer than the best positive settle the label whatever is unsolved
    # (unsolved positives could only lower `best`, i.e. make those negatives not nearer: the
    # positives count then matters too); so does having no positive at all.
    settled = ((near >= k) & (pos_unsure == 0)) | ~has_pos
    exact = settled | (uncertain == 0)
    uncertain = jnp.where(settled, 0, uncertain)

    kmax = config.max_k
    n_un = un_glb.shape[0]
    pad = max(0, kmax - n_pos - n_neg)
    cand_d = jnp.concatenate([d_pos, d_neg, jnp.full((pad,), inf)])
    cand_kind = jnp.concatenate([
        jnp.full((n_pos,), POSITIVE, jnp.int32),
        jnp.where(n_idx < n_un, USER_NEGATIVE, STORE_NEGATIVE).astype(jnp.int32),
        jnp.full((pad,), -1, jnp.int32),
    ])
    ws_row = ws_index[jnp.clip(n_idx - n_un, 0, ws_index.shape[0] - 1)]
    cand_index = jnp.concatenate([p_idx, jnp.where(n_idx < n_un, n_idx, ws_row), jnp.full((pad,), -1, jnp.int32)])
    # Order by distance; ties: positives first, then by index (topk's fixed candidate order).
    order = jnp.lexsort((cand_index, cand_kind, cand_d))[:kmax]
    nn_d = cand_d[order]
    nn_valid = jnp.isfinite(nn_d) & (jnp.arange(kmax) < k)
    nn_kind = jnp.where(nn_valid, cand_kind[order], -1)
    nn_index = jnp.where(nn_valid, cand_index[order], -1)
    nn_d = jnp.where(nn_valid, nn_d, inf)
    rank = jnp.minimum(near, k).astype(jnp.int32)
    return (label, rank, best, exact, uncertain, jnp.maximum(err_p, err_n), runs_p + runs_n, nn_d, nn_kind,
            nn_index, nn_valid)


def _recognise(config: EngineConfig, arrays: EngineArrays, glb, spatial, valid) -> Recognition:
    """All (Q, O) decisions; glb (Q, D), spatial (Q, P, D), valid (Q,)."""
    t = arrays.task
    q_n, o_n = glb.shape[0], t.object_valid.shape[0]
    s_store = glb @ arrays.neg_glb.astype(jnp.float32).T  # (Q, S): the whole store in one matmul
    obj = (t.pos_glb, t.pos_spatial, t.pos_valid, t.neg_glb, t.neg_spatial, t.neg_valid,
           arrays.ws_glb, arrays.ws_spatial, arrays.ws_valid, arrays.ws_index, arrays.neg_candidate,
           t.k, t.object_valid)
    kmax = config.max_k
    # What a padding slot or padding object reports: no crop, nothing to explain.
    empty = (False, jnp.int32(0), jnp.float32(jnp.inf), True, jnp.int32(0), jnp.float32(0.0), jnp.int32(0),
             jnp.full((kmax,), jnp.inf, jnp.float32), jnp.full((kmax,), -1, jnp.int32),
             jnp.full((kmax,), -1, jnp.int32), jnp.zeros((kmax,), bool))

    def one_pair(i):
        q, o = i // o_n, i % o_n
        pair = functools.partial(_recognise_pair, config, glb[q], spatial[q], s_store[q], _slice(obj, o))
        return jax.lax.cond(valid[q] & t.object_valid[o], pair, lambda: jax.tree.map(jnp.asarray, empty))

    # lax.map, not vmap, over the (proposal, object) pairs: each pair's skips stay real branches
    # (padding slots, settled decisions) and only one pair's cost tensors are alive at a time.
    out = jax.lax.map(one_pair, jnp.arange(q_n * o_n))
    return Recognition(*jax.tree.map(lambda x: x.reshape(q_n, o_n, *x.shape[1:]), out))


def _collision_points(config: EngineConfig, points: camera.PointImage, mask, grid: voxels.VoxelGrid):
    """The scene points nearest to the object's box, outside its mask: (S, 3) and valid (S,)."""
    s = config.collision_stride
    pts = points.points[::s, ::s].reshape(-1, 3)
    ok = (points.valid & ~mask)[::s, ::s].reshape(-1)
    lo = grid.origin
    hi = grid.origin + grid.voxel_size * jnp.asarray(config.voxels.shape, jnp.float32)
    gap = jnp.linalg.norm(jnp.maximum(lo - pts, 0.0) + jnp.maximum(pts - hi, 0.0), axis=-1)
    gap = jnp.where(ok, gap, jnp.inf)
    n = min(config.collision_points, gap.shape[0])
    neg_gap, idx = jax.lax.top_k(-gap, n)
    return pts[idx], (-neg_gap) <= config.collision_reach


def _support_plane(config: EngineConfig, points: camera.PointImage, masks, key) -> Float[Array, "4"]:
    """The plane the objects stand on, as ``(n, offset)`` (``grasp.SceneCollision.support``):
    RANSAC (``proposals.fit_plane``) on the scene points outside every proposal mask, on the
    proposer's coarse grid. A plane holding under a fifth of those points is no support (zero
    normal, offset 1: nothing is below it)."""
    f = 2 * config.proposer.downsample
    pts = points.points[::f, ::f].reshape(-1, 3)
    ok = (points.valid & ~jnp.any(masks, axis=0))[::f, ::f].reshape(-1) & jnp.all(jnp.isfinite(pts), axis=-1)
    pts = jnp.where(ok[:, None], pts, 0.0)
    plane = fit_plane(pts, ok, key, config.proposer.ransac_hypotheses, config.proposer.plane_tolerance)
    inliers = jnp.sum(ok & (jnp.abs(pts @ plane.normal + plane.offset) < config.proposer.plane_tolerance))
    # Fewer than three inliers is no plane (with no point outside the masks the fit is degenerate).
    real = (inliers >= 0.2 * jnp.sum(ok)) & (inliers >= 3)
    return jnp.where(real, jnp.concatenate([plane.normal, plane.offset[None]]), jnp.array([0.0, 0.0, 0.0, 1.0]))


# The stages below are the fused path's pieces, separate so the benchmark can time each.


def stage_proposals(config: EngineConfig, rgb, depth, intr, key) -> tuple[camera.PointImage, Proposals]:
    """Back-projection and the built-in depth proposals of one scene."""
    points = camera.backproject(depth.astype(jnp.float32), intr)
    return points, propose_masks(config.proposer, rgb, points.points, points.valid, key)


def stage_describe(config: EngineConfig, params, rgb, proposals: Proposals):
    """Section 4 crops of every proposal slot and their descriptors: glb (Q, D), spatial
    (Q, h, w, D) float32, the crop transforms and the slot validity (Q,). Padding slots are
    skipped (zero descriptors and transforms)."""

    def describe(i):
        crop, crop_t = preprocess.crop_square(rgb, proposals.masks[i], config.crop_size)
        desc = config.featurizer.apply(params, crop[None])
        return desc.glb[0].astype(jnp.float32), desc.spatial[0].astype(jnp.float32), crop_t

    # One crop at a time (lax.map): a scene fills a few of the slots and empty ones are skipped.
    # On a CPU a crop costs about as much alone as in a batch (DINOv2: 10-15 % more alone, less
    # than running the empty slots would).
    glb, spatial, crop_t = jax.lax.map(lambda i: _only_where(proposals.valid[i], describe, i),
                                       jnp.arange(proposals.valid.shape[0]))
    return glb, spatial, crop_t, proposals.valid & crop_t.valid


def stage_recognise(config: EngineConfig, arrays: EngineArrays, glb, spatial, valid):
    """Decisions of every (proposal, object) and the assignment of proposals to objects."""
    q = glb.shape[0]
    rec = _recognise(config, arrays, glb, spatial.reshape(q, -1, spatial.shape[-1]), valid)
    # Each proposal goes to its nearest positive object among those that accept it.
    score = jnp.where(rec.label, rec.best_positive, jnp.inf)
    assigned = jnp.where(jnp.any(rec.label, axis=1), jnp.argmin(score, axis=1), -1).astype(jnp.int32)
    return rec, assigned


class Slots(NamedTuple):
    """The detection slots: proposal (Dn,), object (Dn,) (-1 empty), valid (Dn,)."""

    proposal: Int[Array, "Dn"]
    object: Int[Array, "Dn"]
    valid: Bool[Array, "Dn"]


def detection_slots(config: EngineConfig, assigned) -> Slots:
    """Pack the assigned proposals first into ``config.detections`` slots."""
    proposal = jnp.argsort(assigned < 0, stable=True)[: config.detections].astype(jnp.int32)
    obj = assigned[proposal]
    return Slots(proposal, obj, obj >= 0)


def _only_where(pred, fn, *args):
    """``fn(*args)`` where ``pred``, else zeros of its output's shapes (a ``lax.cond``).

    Under ``lax.map`` the skipped side costs nothing; under an outer ``vmap`` both sides run and
    the zeros are selected, so batched and single-scene results agree.
    """
    shapes = jax.eval_shape(fn, *args)
    zeros = lambda *_: jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)  # noqa: E731
    return jax.lax.cond(pred, fn, zeros, *args)


def stage_fields(config: EngineConfig, arrays: EngineArrays, depth, intr, masks, spatial, crop_t,
                 slots: Slots) -> ObjectField:
    """Part and metadata fields of every detection slot with its object's parts and memory.

    Empty slots are skipped (all-zero fields, ``valid`` False).
    """
    t = arrays.task
    depth = depth.astype(jnp.float32)

    def field_of(slot):
        q, o = slots.proposal[slot], jnp.maximum(slots.object[slot], 0)
        f = object_field(depth, masks[q], intr, spatial[q], _slice(crop_t, q), _slice(t.parts, o),
                         _slice(t.memory, o), t.c_mean, config.field_config)
        return f._replace(valid=f.valid & slots.valid[slot])

    # lax.map over slots: a scene shows a few objects, and an empty slot's field is never built.
    return jax.lax.map(lambda i: _only_where(slots.valid[i], field_of, i), jnp.arange(config.detections))


def _runner_up(config: EngineConfig, rec: Recognition, assigned) -> Int[Array, "Q"]:
    """(Q,) each proposal's second-nearest accepting object when its best positive lies within
    ``config.shape_tie_margin`` of the assigned object's, else -1."""
    score = jnp.where(rec.label, rec.best_positive, jnp.inf)
    others = jnp.where(jnp.arange(score.shape[1])[None, :] == assigned[:, None], jnp.inf, score)
    gap = jnp.min(others, axis=1) - jnp.min(score, axis=1)
    near = (assigned >= 0) & jnp.isfinite(gap) & (gap <= config.shape_tie_margin)
    return jnp.where(near, jnp.argmin(others, axis=1), -1).astype(jnp.int32)


def _fit_score(config: RegisterConfig, fit: Registration):
    """How badly a fit explains its view: +inf when it fails its thresholds."""
    score = (1.0 - fit.inliers) + config.violation_weight * fit.violation
    return jnp.where(fit.ok, score, jnp.inf)


def stage_register(config: EngineConfig, arrays: EngineArrays, depth, intr, points: camera.PointImage, masks,
                   rec: Recognition, slots: Slots, key) -> tuple[Slots, Registration, Bool[Array, "Dn"]]:
    """Register every detection's scanned shape to its mask, settling near ties on the way.

    A slot whose proposal another accepting object nearly claims as well (within
    ``config.shape_tie_margin``, both objects with a scan) has both scans fitted; the better
    fit takes the slot (:func:`_fit_score`; the nearest positive keeps it when neither passes).
    Returns the slots with their objects settled, each slot's fit (``ok`` False where the field
    must stay one view's) and (Dn,) whether the fits moved the slot to another object.
    ``points``: the scene's back-projection, for the table plane the fits stand on. Without
    ``shape_completion`` nothing is fitted and the slots stay as they are.
    """
    depth = depth.astype(jnp.float32)
    dn = slots.valid.shape[0]
    if config.shape_completion is None:
        return slots, jax.tree.map(lambda a: jnp.broadcast_to(a, (dn,) + a.shape), _no_fit()), jnp.zeros(dn, bool)
    k_plane, key = jax.random.split(key)
    keys = jax.random.split(key, dn)
    # The objects stand on the table: a fit is held to touch it (RegisterConfig.support_weight).
    support = _support_plane(config, points, masks, k_plane)
    t = arrays.task
    scanned = jnp.any(t.shape.valid, axis=1)  # (O,)
    assigned = jnp.full(rec.label.shape[0], -1, jnp.int32).at[slots.proposal].set(slots.object)
    rival = _runner_up(config, rec, assigned)[slots.proposal]

    def fit(o, slot, k):
        return register(_slice(t.shape, o), depth, masks[slots.proposal[slot]], intr, k, config.shape_completion,
                        support)

    def settle(slot):
        own = slots.object[slot]
        if config.shape_tie_margin == 0:  # static: nothing is contested
            return own, fit(own, slot, keys[slot]), jnp.zeros((), bool)
        # The slot's object with the key it had before ties were settled, then the runner-up
        # where it is contested: one fit in the compiled loop, run once or twice.
        r = jnp.maximum(rival[slot], 0)
        objects = jnp.stack([own, r])
        active = jnp.stack([jnp.ones((), bool), (rival[slot] >= 0) & scanned[r]])
        ks = jnp.stack([keys[slot], jax.random.fold_in(keys[slot], 1)])
        fits = jax.lax.map(lambda c: jax.lax.cond(active[c], lambda: fit(objects[c], slot, ks[c]), _no_fit),
                           jnp.arange(2))
        moved = _fit_score(config.shape_completion, _slice(fits, 1)) < _fit_score(config.shape_completion,
                                                                                  _slice(fits, 0))
        return objects[moved.astype(jnp.int32)], _slice(fits, moved.astype(jnp.int32)), moved

    # Empty slots and objects without a scan skip the search (their fit is the identity, not ok).
    has_scan = scanned[jnp.maximum(slots.object, 0)] & slots.valid
    objects, fits, moved = jax.lax.map(
        lambda i: jax.lax.cond(has_scan[i], settle, lambda j: (slots.object[j], _no_fit(), jnp.zeros((), bool)), i),
        jnp.arange(dn))
    return slots._replace(object=objects), fits, moved


def stage_completion(config: EngineConfig, arrays: EngineArrays, fields: ObjectField, slots: Slots,
                     shapes: Registration) -> ObjectField:
    """Complete every fitted detection's field with its scan (:func:`stage_register`'s
    ``shapes``): the hidden side, and the scan's parts and metadata where the config asks for
    them. Slots whose fit failed keep their one-view field."""
    if config.shape_completion is None:
        return fields
    t = arrays.task

    def complete(slot):
        o = jnp.maximum(slots.object[slot], 0)
        model = _slice(t.shape, o)
        fit = _slice(shapes, slot)
        inside = subsample(model, config.shape_completion.inside_points)
        field = complete_field(_slice(fields, slot), inside, fit)
        if config.scan_part_weight > 0:  # the scan's parts, where its samples carry descriptors
            parts = scan_sample_parts_of(config, arrays, o, fit)
            field = scan_parts(field, model, parts.T, t.shape_seen[o], fit, config.scan_part_radius,
                               config.scan_part_weight)
        if config.scan_metadata_weight > 0:  # the scan's own antipodal distances, where it carries them
            field = scan_metadata(field, model, t.shape_metadata[o], fit, config.scan_part_radius,
                                  config.scan_metadata_weight)
        return field

    has_scan = jnp.any(t.shape.valid[jnp.maximum(slots.object, 0)], axis=1) & slots.valid
    return jax.lax.map(lambda i: jax.lax.cond(has_scan[i], complete, lambda j: _slice(fields, j), i), jnp.arange(
        slots.valid.shape[0]))


def scan_sample_parts_of(config: EngineConfig, arrays: EngineArrays, o, fit: Registration) -> Float[Array, "N M"]:
    """Object ``o``'s scan samples' parts as they ride ``fit``: its labels while the fit
    stretches the scan by at most ``config.scan_label_stretch`` along every axis, the
    descriptors' reading beyond (and for an object without labels)."""
    near = jnp.max(jnp.abs(fit.scale - 1.0)) <= config.scan_label_stretch
    return jnp.where(near, arrays.shape_parts[o], arrays.shape_parts_read[o])


def _no_fit() -> Registration:
    return Registration(jnp.eye(4), jnp.zeros(()), jnp.zeros(()), jnp.zeros((), bool), jnp.ones(3))


def stage_grasps(config: EngineConfig, arrays: EngineArrays, points: camera.PointImage, masks, fields: ObjectField,
                 slots: Slots, key, shapes: Registration | None = None) -> tuple[GraspParticles, Bool[Array, "Dn N"]]:
    """Grasp particles of every (detection slot, part); padded parts and empty slots get -inf
    log-weights (and zeros elsewhere: they are never sampled). A slot whose scan registered
    (``shapes``, from :func:`stage_completion`) has both fingers' contacts weighed on it."""
    part_valid = arrays.task.parts.valid[jnp.maximum(slots.object, 0)] & slots.valid[:, None]
    dn = part_valid.shape[0]
    k_plane, key = jax.random.split(key)
    support = _support_plane(config, points, masks, k_plane)
    keys = jax.random.split(key, dn)

    def grasps_of(slot):
        field = _slice(fields, slot)
        scene_pts, scene_ok = _collision_points(config, points, masks[slots.proposal[slot]], field.grid)
        # One particle set per detection, weighed for each of its parts (the proposals and the
        # geometry do not depend on the part); an empty slot is skipped.
        surface = None
        if shapes is not None and config.shape_completion is not None:
            o = jnp.maximum(slots.object[slot], 0)
            model = _slice(arrays.task.shape, o)
            fit = _slice(shapes, slot)
            # The scan's parts ride with the fit: each finger's contact says which part it is on.
            surface = posed_surface(model.points, model.normals, model.valid, fit.pose, fit.ok, fit.scale,
                                    scan_sample_parts_of(config, arrays, o, fit), arrays.shape_cavity[o])
        g = _only_where(slots.valid[slot], lambda: infer_grasps_all_parts(field, scene_pts, scene_ok, keys[slot],
                                                                          config.grasp, support, surface))
        return g._replace(log_weight=jnp.where(part_valid[slot][:, None], g.log_weight, -jnp.inf))

    return jax.lax.map(grasps_of, jnp.arange(dn)), part_valid


def _proposal_key(key):
    """The RANSAC key of a scene key (the grasp key is the other half of the split)."""
    return jax.random.split(key)[0]


def _infer_scene(config: EngineConfig, arrays: EngineArrays, params, rgb, depth, intr, key, proposals):
    """One scene → :class:`EngineOutput` (pure; ``proposals`` None → DepthProposer)."""
    k_grasp = jax.random.split(key)[1]
    if proposals is None:
        points, proposals = stage_proposals(config, rgb, depth, intr, _proposal_key(key))
    else:
        points = camera.backproject(depth.astype(jnp.float32), intr)
    glb, spatial, crop_t, valid = stage_describe(config, params, rgb, proposals)
    rec, assigned = stage_recognise(config, arrays, glb, spatial, valid)
    slots = detection_slots(config, assigned)
    k_shape = jax.random.fold_in(key, 2)  # the grasp key stays what it was before completion
    slots, shapes, chosen = stage_register(config, arrays, depth, intr, points, proposals.masks, rec, slots, k_shape)
    assigned = assigned.at[slots.proposal].set(jnp.where(slots.valid, slots.object, assigned[slots.proposal]))
    fields = stage_fields(config, arrays, depth, intr, proposals.masks, spatial, crop_t, slots)
    fields = stage_completion(config, arrays, fields, slots, shapes)
    grasps, part_valid = stage_grasps(config, arrays, points, proposals.masks, fields, slots, k_grasp, shapes)
    return EngineOutput(proposals, crop_t, rec, assigned, slots.proposal, slots.object, slots.valid,
                        fields, grasps, part_valid, shapes, chosen)


def infer_arrays(
    config: EngineConfig,
    task_arrays: EngineArrays,
    featurizer_params: Any,
    rgb: Array,
    depth: Float[Array, "H W"],
    intrinsics_arrays: camera.CameraIntrinsics,
    key: PRNGKeyArray,
    masks: Proposals | Bool[Array, "Q H W"] | None = None,
) -> EngineOutput:
    """The whole scene → grasps path as a pure function of arrays (paper Fig. 1, sections 5–6).

    config: static (hashable; close over it or pass it as a static argument); its ``featurizer``
    supplies ``apply``. task_arrays: :attr:`Engine.arrays`. rgb (H, W, 3) uint8; depth (H, W)
    metres (0 or NaN missing); intrinsics_arrays: ``camera.CameraIntrinsics``; key: a PRNG key
    (RANSAC and grasp sampling). masks: None (built-in depth proposer), a :class:`Proposals` of
    ``max_proposals`` slots, or a (Q, H, W) bool array (all slots with a pixel are valid).
    No host callbacks and no Python checks on values: call it inside your own ``jax.jit`` or
    ``jax.vmap``; :class:`Engine` validates user input before calling it.
    """
    if config.featurizer is None:
        raise InputError("EngineConfig.featurizer is not set: build the config with "
                         "EngineConfig.for_featurizer(featurizer) or use Engine")
    if masks is not None and not isinstance(masks, Proposals):
        masks = jnp.asarray(masks, bool)
        area = masks.sum((1, 2)).astype(jnp.float32)
        masks = Proposals(masks, area > 0, area)
    return _infer_scene(config, task_arrays, featurizer_params, rgb, depth, intrinsics_arrays, key, masks)


# ------------------------------------------------------------------------ building the arrays


def _open_store(path: str):
    from vimex_jax.recognition.store import NegativeStore

    return NegativeStore.open(path)


def build_arrays(task, config: EngineConfig, negatives=None) -> tuple[EngineArrays, list]:
    """Pad ``task`` to ``config`` and choose each object's working set (host side, NumPy).

    negatives: None (open each object's referenced store), one ``DescriptorSource`` for every
    object, or a dict {object name: source or None}. Returns the arrays and a list of
    ``(source, start)``, one per concatenated store, to map rows of ``neg_glb`` back to ids.
    Raises InputError when the task does not fit the config, FileFormatError when a store is
    missing, MismatchError when a store's descriptors do not match the task's.
    """
    from vimex_jax.recognition.topk import appearance_scores

    ta = task.arrays(config.capacity())
    names = task.object_names()
    for name in names:
        if task.objects[name].k > config.max_k:
            raise InputError(f"object {name!r} has K = {task.objects[name].k} but EngineConfig.max_k is "
                             f"{config.max_k}; raise max_k")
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
    dtype = jnp.dtype(config.negatives_dtype)
    d, p = task.dim, task.num_patches
    neg_glb = np.zeros((s_rows, d), np.float32)
    for src, start in sources:
        for c in range(0, len(src), 65536):
            stop = min(c + 65536, len(src))
            neg_glb[start + c: start + stop] = np.asarray(src.global_chunk(c, stop), np.float32)
    o_n, w = ta.object_valid.shape[0], config.working_set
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
        task_arrays.shape, task_arrays.shape_descriptors, task_arrays.shape_seen, task_arrays.parts)
    shape_parts = jnp.where(task_arrays.shape_labelled[:, None, None], task_arrays.shape_part_prob, read)
    arrays = EngineArrays(
        task=task_arrays,
        neg_glb=jnp.asarray(neg_glb, dtype),
        neg_candidate=jnp.asarray(candidate),
        ws_index=jnp.asarray(ws_index),
        ws_glb=jnp.asarray(ws_glb, dtype),
        ws_spatial=jnp.asarray(ws_spatial, dtype),
        ws_valid=jnp.asarray(ws_valid),
        shape_parts=shape_parts,
        shape_parts_read=read,
        shape_cavity=_shape_cavities(config, task_arrays.shape),
    )
    return arrays, sources


def _shape_cavities(config: EngineConfig, shapes: ShapeModel) -> Float[Array, "O S"]:
    """Each scan sample's empty width in front of it (``cavity_widths``, an O(S²) pass of about
    2 s per 8192-sample scan on two cores), or all open (``inf``) where no scan is fitted."""
    if config.shape_completion is None:
        return jnp.full(shapes.valid.shape, jnp.inf, jnp.float32)
    return jax.jit(jax.vmap(lambda m: cavity_widths(m.points, m.normals, m.valid)))(shapes)


# ------------------------------------------------------------------------ the friendly result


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
    over the part's particles), ``part`` name, ``routine`` "visible" / "occluded"."""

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
    shape_chosen: the proposal's nearest positive was another object's, within
    ``EngineConfig.shape_tie_margin`` of this one's, and this object's scan fitted the view
    better.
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


def _slice(tree, *idx):
    return jax.tree.map(lambda x: x[idx], tree)


def _build_result(engine: "Engine", out: EngineOutput) -> EngineResult:
    out = jax.tree.map(np.asarray, out)
    task = engine.task
    names = task.object_names()
    rec = out.recognition
    detections = []
    routines = {0: "visible", 1: "occluded"}
    for slot in range(out.slot_proposal.shape[0]):
        if not out.slot_valid[slot]:
            continue
        q, o = int(out.slot_proposal[slot]), int(out.slot_object[slot])
        obj = task.objects[names[o]]
        neighbours = []
        for j in np.flatnonzero(rec.nn_valid[q, o]):
            kind, index = int(rec.nn_kind[q, o, j]), int(rec.nn_index[q, o, j])
            neighbours.append(Neighbour(KIND_NAMES[kind], index, engine._neighbour_id(o, kind, index),
                                        float(rec.nn_distance[q, o, j])))
        field = _slice(out.fields, slot)
        part_names = list(obj.parts)
        grasps, best = {}, {}
        for n, part in enumerate(part_names):
            g = _slice(out.grasps, slot, n)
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
            metadata=field.metadata, grasps=grasps, best_grasps=best, shape=_slice(out.shapes, slot),
            shape_chosen=bool(out.shape_chosen[slot]),
        ))
    return EngineResult(detections, out)


# ---------------------------------------------------------------------------------- the class


def _check_identity(task, featurizer: Featurizer) -> None:
    from vimex_jax.task import describe_identity, identity_diff

    diff = identity_diff(task.featurizer, featurizer.identity())
    if diff:
        raise MismatchError(
            f"the task was built with featurizer {describe_identity(task.featurizer)} but the engine was "
            f"given {describe_identity(featurizer.identity())} ({diff}); describe the task again with "
            "this featurizer or pass the one it was built with")


class Engine:
    """A task, a featurizer and a config, compiled into one scene → grasps function.

    ``Engine(task, featurizer, config=None, negatives=None)``: ``config`` defaults to
    :meth:`EngineConfig.for_featurizer`; its crop and patch grid must be the featurizer's.
    ``negatives`` overrides the stores the task references (see :func:`build_arrays`).
    Edits to the task after construction take effect after :meth:`refresh`.

    Raises MismatchError when the task was built with another featurizer (or the config's grid
    disagrees with it), InputError when the task does not fit the config.
    """

    def __init__(self, task, featurizer: Featurizer, config: EngineConfig | None = None, negatives=None):
        if not isinstance(featurizer, Featurizer):
            raise InputError(f"featurizer must be a vimex_jax Featurizer, got {type(featurizer).__name__}")
        _check_identity(task, featurizer)
        config = EngineConfig.for_featurizer(featurizer) if config is None else config
        grid = (config.crop_size, config.patch_size, config.stride)
        want = (int(featurizer.image_size), int(featurizer.patch_size), int(featurizer.stride))
        if grid != want:
            raise MismatchError(
                f"EngineConfig (crop_size, patch_size, stride) = {grid} but the featurizer "
                f"{featurizer.name!r} uses {want}; build the config with EngineConfig.for_featurizer")
        if config.featurizer is not featurizer:
            config = dataclasses.replace(config, featurizer=featurizer)
        self.task = task
        self.featurizer = featurizer
        self.config = config
        self._negatives = negatives
        self.traces = 0
        self.refresh()

        def traced(arrays, params, rgb, depth, intr, key, proposals):
            self.traces += 1  # runs only while tracing: counts compilations
            return _infer_scene(self.config, arrays, params, rgb, depth, intr, key, proposals)

        def propose(rgb, depth, intr, key):
            return stage_proposals(self.config, rgb, depth, intr, _proposal_key(key))[1]

        # The built-in proposer is compiled apart, so scenes with and without given masks share
        # the one compiled recognition-to-grasps function (same keys as infer_arrays).
        self._propose = jax.jit(propose)
        self._propose_batch = jax.jit(jax.vmap(propose))
        # The featurizer's compiler options (DINOv2's faster CPU attention) for the whole scene.
        options = featurizer.compiler_options
        self._infer = jax.jit(traced, compiler_options=options)
        self._infer_batch = jax.jit(jax.vmap(traced, in_axes=(None, None, 0, 0, 0, 0, 0)), compiler_options=options)

    def refresh(self) -> None:
        """Re-read the task (after edits) and the negative stores into :attr:`arrays`."""
        self.arrays, self._sources = build_arrays(self.task, self.config, self._negatives)

    def _neighbour_id(self, o: int, kind: int, index: int):
        obj = self.task.objects[self.task.object_names()[o]]
        if kind == POSITIVE:
            return obj.image_names[index] if index < len(obj.image_names) else index
        if kind == USER_NEGATIVE:
            return obj.negative_names[index] if index < len(obj.negative_names) else index
        for src, start in self._sources:
            if start <= index < start + len(src):
                return int(np.asarray(src.ids)[index - start])
        return index

    # -- input checks ----------------------------------------------------------------------------
    def _check_scene(self, rgb, depth, intrinsics):
        h, w = self.config.image_size
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[-1] != 3:
            raise InputError(f"rgb must be an (H, W, 3) RGB image, got shape {rgb.shape}")
        if rgb.dtype != np.uint8:
            raise InputError(f"rgb must be uint8 (0..255), got dtype {rgb.dtype}")
        if rgb.shape[:2] != (h, w):
            raise InputError(f"rgb is {rgb.shape[1]}x{rgb.shape[0]} (width x height) but the engine is "
                             f"configured for {w}x{h} images (EngineConfig.image_size)")
        depth = np.asarray(depth)
        if depth.ndim != 2 or depth.shape != (h, w):
            raise InputError(f"depth has shape {depth.shape} but the rgb image is {(h, w)}")
        depth = camera.load_depth(depth)
        if not np.isfinite(depth).any():
            raise InputError("depth has no valid pixel (all missing, zero or NaN)")
        if isinstance(intrinsics, (list, tuple, np.ndarray)) and np.shape(intrinsics) in ((3, 3), (9,)):
            intr = camera.intrinsics_from(intrinsics, width=w, height=h)
        else:
            intr = camera.intrinsics_from(intrinsics)
        camera.check_image_size(intr, rgb, "rgb")
        return jnp.asarray(rgb), jnp.asarray(depth), intr

    def _proposals(self, masks):
        if masks is None:
            return None
        if isinstance(masks, Proposals):
            if masks.masks.shape != (self.config.max_proposals, *self.config.image_size):
                raise InputError(f"proposals must hold {self.config.max_proposals} masks of "
                                 f"{self.config.image_size}, got {masks.masks.shape}")
            return masks
        return from_sam(masks, self.config.image_size, self.config.max_proposals)

    @staticmethod
    def _key(key):
        if key is None:
            return jax.random.key(0)
        if isinstance(key, (int, np.integer)):
            return jax.random.key(int(key))
        return key

    # -- inference -------------------------------------------------------------------------------
    def infer_output(self, rgb, depth, intrinsics, masks=None, key=None) -> EngineOutput:
        """The padded :class:`EngineOutput` of one scene (validated input, compiled once)."""
        rgb, depth, intr = self._check_scene(rgb, depth, intrinsics)
        key = self._key(key)
        props = self._propose(rgb, depth, intr, key) if masks is None else self._proposals(masks)
        return self._infer(self.arrays, self.featurizer.params, rgb, depth, intr, key, props)

    def infer(self, rgb, depth, intrinsics, masks=None, key=None) -> EngineResult:
        """Detections of the task's objects in one RGB-D scene, with fields and grasps.

        rgb (H, W, 3) uint8; depth (H, W) metres (float; 0/NaN missing) or uint16 millimetres;
        intrinsics: anything ``camera.intrinsics_from`` accepts (a 3×3 K uses the image size);
        masks: None (built-in depth proposer), SAM's list of dicts, a list of (H, W) masks, a
        (K, H, W) array, or :class:`Proposals`; key: a PRNG key or int seed (default 0).
        Returns an :class:`EngineResult` (empty list when no task object is in view).
        Raises InputError for a wrong image shape or dtype, a depth of another shape or with no
        valid pixel, intrinsics for another image size, malformed masks.
        """
        return _build_result(self, self.infer_output(rgb, depth, intrinsics, masks, key))

    def infer_batch(self, rgbs, depths, intrinsics, masks=None, key=None) -> list[EngineResult]:
        """:meth:`infer` for B scenes of one shape at once (``jax.vmap`` of the pure path).

        rgbs (B, H, W, 3), depths (B, H, W); intrinsics one for all or a list of B; masks None or
        a list of B per-scene mask sets; key one key (split per scene) or None.
        """
        rgbs, depths = list(rgbs), list(depths)
        b = len(rgbs)
        if len(depths) != b:
            raise InputError(f"infer_batch got {b} rgb images but {len(depths)} depth images")
        if b == 0:
            return []
        intrs = list(intrinsics) if isinstance(intrinsics, (list, tuple)) else [intrinsics] * b
        if len(intrs) != b:
            raise InputError(f"infer_batch got {b} scenes but {len(intrs)} intrinsics")
        checked = [self._check_scene(r, d, i) for r, d, i in zip(rgbs, depths, intrs)]
        if masks is not None and len(masks) != b:
            raise InputError(f"infer_batch got {b} scenes but {len(masks)} mask sets")
        stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
        keys = jax.random.split(self._key(key), b)
        rgb, depth, intr = (stack([c[i] for c in checked]) for i in range(3))
        if masks is None:
            props = self._propose_batch(rgb, depth, intr, keys)
        else:
            props = stack([self._proposals(m) for m in masks])
        out = self._infer_batch(self.arrays, self.featurizer.params, rgb, depth, intr, keys, props)
        return [_build_result(self, _slice(out, i)) for i in range(b)]

    def cache_size(self) -> int:
        """Compiled variants of the single-scene function (1 after any number of same-shape scenes)."""
        return self._infer._cache_size()
