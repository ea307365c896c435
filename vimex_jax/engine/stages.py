"""The compiled path's stages, and the whole path as one pure function (paper Fig. 1, §5–6).

:func:`infer_arrays` runs, on padded fixed shapes sized by a frozen
:class:`~vimex_jax.engine.config.EngineConfig`:

1. proposals: the built-in :class:`~vimex_jax.proposals.DepthProposer` (or masks given by the
   caller, e.g. SAM's, padded with :func:`~vimex_jax.proposals.from_sam`);
2. section 4 crops of every proposal slot and the featurizer's ``apply``;
3. any-top-K recognition of every (proposal, task object) pair
   (:mod:`vimex_jax.recognition.device`);
4. each proposal goes to at most one task object (positive, nearest best positive; with shape
   completion a near tie goes to the object whose scan fits the view better); the first
   ``max_detections`` slots (detections first) get an :class:`~vimex_jax.fields.ObjectField`
   with that object's parts and memory (sections 5.2, 5.3), completed by the fitted scan where
   there is one, and grasp particles for every part (section 6).

The support plane the objects stand on is fitted once per scene and shared by the scan fits and
the grasps. Padding costs little: padding slots, objects and parts are skipped with ``lax.cond``
inside ``lax.map`` (their outputs are zeros, ``-inf`` log-weights and ``valid`` False); under an
outer ``vmap`` both sides of each ``cond`` run and the same zeros are selected, so batched and
single-scene results agree. No host callbacks: a robot stack can call :func:`infer_arrays`
inside its own ``jax.jit`` / ``jax.vmap``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from vimex_jax.engine.arrays import EngineArrays
from vimex_jax.engine.config import EngineConfig
from vimex_jax.errors import MismatchError
from vimex_jax.features import preprocess
from vimex_jax.fields import ObjectField, complete_field, object_field, scan_parts
from vimex_jax.geometry import camera, voxels
from vimex_jax.geometry.register import RegisterConfig, Registration, register
from vimex_jax.grasp import (
    GraspParticles,
    carried_grasps_all_parts,
    infer_grasps_all_parts,
    posed_grasps,
    posed_surface,
)
from vimex_jax.proposals import Proposals, fit_plane, propose_masks
from vimex_jax.recognition.device import Recognition, recognise


#: A fitted detection's scan candidates weighed on the posed scan, as a share of
#: ``GraspConfig.num_particles``: the first that the gripper can take, in the task's random
#: order (``benchmarks/engine.md``: the geometry refuses about two thirds of them, and the
#: contacts on the scan are most of the grasp stage's time).
SCAN_WEIGHED_SHARE = 0.5


def take(tree, *idx):
    """Index every leaf of a pytree (``tree[idx]`` leaf by leaf)."""
    return jax.tree.map(lambda x: x[idx], tree)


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
                 fits chose it (``ShapeCompletion.tie_margin``).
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


def _collision_points(config: EngineConfig, points: camera.PointImage, mask, grid: voxels.VoxelGrid):
    """The scene points nearest to the object's box, outside its mask: (S, 3) and valid (S,)."""
    s = config.obstacles.stride
    pts = points.points[::s, ::s].reshape(-1, 3)
    ok = (points.valid & ~mask)[::s, ::s].reshape(-1)
    lo = grid.origin
    hi = grid.origin + grid.voxel_size * jnp.asarray(config.fields.voxels.shape, jnp.float32)
    gap = jnp.linalg.norm(jnp.maximum(lo - pts, 0.0) + jnp.maximum(pts - hi, 0.0), axis=-1)
    gap = jnp.where(ok, gap, jnp.inf)
    n = min(config.obstacles.points, gap.shape[0])
    neg_gap, idx = jax.lax.top_k(-gap, n)
    return pts[idx], (-neg_gap) <= config.obstacles.reach


def pad_particles(g: GraspParticles, count: int) -> GraspParticles:
    """Particles with a leading part axis padded to ``count`` per part with ``-inf``-weighted
    identity grasps (the scan's candidates may be fewer than the particle filter's)."""
    n = g.log_weight.shape[1]
    if n == count:
        return g
    pad = count - n

    def grow(a, fill):
        return jnp.concatenate([a, jnp.broadcast_to(jnp.asarray(fill, a.dtype), a.shape[:1] + (pad,) + a.shape[2:])], 1)

    return g._replace(pose=grow(g.pose, jnp.eye(4)), width=grow(g.width, 0.0), contact=grow(g.contact, 0.0),
                      log_weight=grow(g.log_weight, -jnp.inf), routine=grow(g.routine, g.routine[0, 0]),
                      part=jnp.broadcast_to(g.part[:, :1], (g.part.shape[0], count)))


def _object_points(config: EngineConfig, points: camera.PointImage, mask):
    """Up to ``config.obstacles.points`` of the object's own seen points (inside its mask, on
    the obstacles' pixel stride): (S, 3) and valid (S,)."""
    s = config.obstacles.stride
    pts = points.points[::s, ::s].reshape(-1, 3)
    ok = (points.valid & mask)[::s, ::s].reshape(-1)
    n = min(config.obstacles.points, ok.shape[0])
    # Spread over the mask: every k-th of its pixels, k from the mask's size.
    rank = jnp.cumsum(ok) - 1
    step = jnp.maximum(jnp.sum(ok) // n, 1)
    keep = ok & (rank % step == 0) & (rank // step < n)
    idx = jnp.argsort(~keep, stable=True)[:n]
    return pts[idx], keep[idx]


def support_plane(config: EngineConfig, points: camera.PointImage, masks, key) -> Float[Array, "4"]:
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


def stage_describe(config: EngineConfig, featurizer, params, rgb, proposals: Proposals):
    """Section 4 crops of every proposal slot and their descriptors: glb (Q, D), spatial
    (Q, h, w, D) float32, the crop transforms and the slot validity (Q,). Padding slots are
    skipped (zero descriptors and transforms)."""

    def describe(i):
        crop, crop_t = preprocess.crop_square(rgb, proposals.masks[i], config.crop_size)
        desc = featurizer.apply(params, crop[None])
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
    rec = recognise(config.recognition, arrays.candidates(), arrays.store_glb, glb,
                    spatial.reshape(q, -1, spatial.shape[-1]), valid)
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
        f = object_field(depth, masks[q], intr, spatial[q], take(crop_t, q), take(t.parts, o),
                         take(t.memory, o), t.c_mean, config.fields)
        return f._replace(valid=f.valid & slots.valid[slot])

    # lax.map over slots: a scene shows a few objects, and an empty slot's field is never built.
    return jax.lax.map(lambda i: _only_where(slots.valid[i], field_of, i), jnp.arange(config.detections))



def _runner_up(config: EngineConfig, rec: Recognition, assigned) -> Int[Array, "Q"]:
    """(Q,) each proposal's second-nearest accepting object when its best positive lies within
    ``ShapeCompletion.tie_margin`` of the assigned object's, else -1."""
    score = jnp.where(rec.label, rec.best_positive, jnp.inf)
    others = jnp.where(jnp.arange(score.shape[1])[None, :] == assigned[:, None], jnp.inf, score)
    gap = jnp.min(others, axis=1) - jnp.min(score, axis=1)
    near = (assigned >= 0) & jnp.isfinite(gap) & (gap <= config.shape.tie_margin)
    return jnp.where(near, jnp.argmin(others, axis=1), -1).astype(jnp.int32)


def _fit_score(config: RegisterConfig, fit: Registration):
    """How badly a fit explains its view: +inf when it fails its thresholds."""
    score = (1.0 - fit.inliers) + config.violation_weight * fit.violation
    return jnp.where(fit.ok, score, jnp.inf)


def no_fit() -> Registration:
    """The registration of a slot without a fitted scan: identity pose, ``ok`` False."""
    return Registration(jnp.eye(4), jnp.zeros(()), jnp.zeros(()), jnp.zeros((), bool), jnp.ones(3))


def stage_register(config: EngineConfig, arrays: EngineArrays, depth, intr, masks, support, rec: Recognition,
                   slots: Slots, key) -> tuple[Slots, Registration, Bool[Array, "Dn"]]:
    """Register every detection's scanned shape to its mask, settling near ties on the way.

    A slot whose proposal another accepting object nearly claims as well (within
    ``ShapeCompletion.tie_margin``, both objects with a scan) has both scans fitted; the better
    fit takes the slot (:func:`_fit_score`; the nearest positive keeps it when neither passes).
    A slot whose fit is still refused tries up to ``ShapeCompletion.refits`` more accepting
    objects' scans, nearest positive first, and the first that passes takes it.
    ``support``: the table plane (:func:`support_plane`), which a fit is held to touch.
    Returns the slots with their objects settled, each slot's fit (``ok`` False where the field
    must stay one view's) and (Dn,) whether the fits moved the slot to another object. Without
    shape completion nothing is fitted and the slots stay as they are.
    """
    depth = depth.astype(jnp.float32)
    dn = slots.valid.shape[0]
    if config.shape is None:
        return slots, jax.tree.map(lambda a: jnp.broadcast_to(a, (dn,) + a.shape), no_fit()), jnp.zeros(dn, bool)
    reg = config.shape.register
    keys = jax.random.split(key, dn)
    t = arrays.task
    scanned = jnp.any(t.scan.valid, axis=1)  # (O,)
    assigned = jnp.full(rec.label.shape[0], -1, jnp.int32).at[slots.proposal].set(slots.object)
    rival = _runner_up(config, rec, assigned)[slots.proposal]

    def fit(o, slot, k):
        return register(take(t.scan.model, o), depth, masks[slots.proposal[slot]], intr, k, reg, support,
                        take(t.scan.rests, o))

    def settle(slot):
        """The slot's object and fit. Candidates in turn: its own object; the runner-up where
        the slot is contested (the better fit wins); then, while the kept fit is refused, the
        next accepting objects with a scan, nearest positive first, up to ``refits`` of them
        (the first that passes wins). One fit in one loop: the engine compiles it once."""
        own, p = slots.object[slot], slots.proposal[slot]
        r = jnp.maximum(rival[slot], 0)
        contested = (rival[slot] >= 0) & scanned[r] & (config.shape.tie_margin > 0)
        score = jnp.where(rec.label[p] & scanned, rec.best_positive[p], jnp.inf).at[own].set(jnp.inf)
        score = jnp.where(contested, score.at[r].set(jnp.inf), score)
        order = jnp.argsort(score)[: config.shape.refits]
        objects = jnp.concatenate([jnp.stack([own, r]), order.astype(own.dtype)])
        usable = jnp.concatenate([jnp.stack([jnp.ones((), bool), contested]), jnp.isfinite(score[order])])

        def more(carry):
            j, _, kept = carry
            return (j < objects.shape[0]) & ((j < 2) | (~kept.ok & usable[jnp.minimum(j, objects.shape[0] - 1)]))

        def step(carry):
            j, chosen, kept = carry
            k = jnp.where(j == 0, keys[slot], jax.random.fold_in(keys[slot], j))
            f = jax.lax.cond(usable[j], lambda: fit(objects[j], slot, k), no_fit)
            # The own fit is always kept first; a later one must score better (a refused fit
            # scores +inf, so a refit replaces the kept fit only when it passes).
            take_it = (j == 0) | (_fit_score(reg, f) < _fit_score(reg, kept))
            return (j + 1, jnp.where(take_it, objects[j], chosen),
                    jax.tree.map(lambda a, b: jnp.where(take_it, a, b), f, kept))

        _, chosen, kept = jax.lax.while_loop(more, step, (jnp.zeros((), jnp.int32), own, no_fit()))
        return chosen, kept, chosen != own

    # Empty slots and objects without a scan skip the search (their fit is the identity, not ok).
    has_scan = scanned[jnp.maximum(slots.object, 0)] & slots.valid
    objects, fits, moved = jax.lax.map(
        lambda i: jax.lax.cond(has_scan[i], settle, lambda j: (slots.object[j], no_fit(), jnp.zeros((), bool)), i),
        jnp.arange(dn))
    return slots._replace(object=objects), fits, moved


def scan_sample_parts_of(config: EngineConfig, arrays: EngineArrays, o, fit: Registration) -> Float[Array, "N M"]:
    """Object ``o``'s scan samples' parts as they ride ``fit``: its labels while the fit
    stretches the scan by at most ``ShapeCompletion.label_stretch`` along every axis, the
    descriptors' reading beyond (and for an object without labels)."""
    near = jnp.max(jnp.abs(fit.scale - 1.0)) <= config.shape.label_stretch
    return jnp.where(near, arrays.shape_parts[o], arrays.shape_parts_read[o])


def stage_completion(config: EngineConfig, arrays: EngineArrays, fields: ObjectField, slots: Slots,
                     shapes: Registration) -> ObjectField:
    """Complete every fitted detection's field with its scan (:func:`stage_register`'s
    ``shapes``): the hidden side, and the scan's parts where ``ShapeCompletion.part_weight`` asks
    for them. Slots whose fit failed keep their one-view field."""
    if config.shape is None:
        return fields
    t = arrays.task
    shape = config.shape

    def complete(slot):
        o = jnp.maximum(slots.object[slot], 0)
        model = take(t.scan.model, o)
        fit = take(shapes, slot)
        field = complete_field(take(fields, slot), take(t.scan.inside, o), fit)
        if shape.part_weight > 0:  # the scan's parts, where its samples carry descriptors
            parts = scan_sample_parts_of(config, arrays, o, fit)
            field = scan_parts(field, model, parts.T, t.scan.seen[o], fit, shape.part_radius, shape.part_weight)
        return field

    has_scan = jnp.any(t.scan.valid[jnp.maximum(slots.object, 0)], axis=1) & slots.valid
    return jax.lax.map(lambda i: jax.lax.cond(has_scan[i], complete, lambda j: take(fields, j), i),
                       jnp.arange(slots.valid.shape[0]))


def stage_grasps(config: EngineConfig, arrays: EngineArrays, points: camera.PointImage, masks, fields: ObjectField,
                 slots: Slots, support, key, shapes: Registration | None = None
                 ) -> tuple[GraspParticles, Bool[Array, "Dn N"]]:
    """Grasp particles of every (detection slot, part); padded parts and empty slots get -inf
    log-weights (and zeros elsewhere: they are never sampled). ``support``: the table plane
    (:func:`support_plane`), below which no gripper point may reach. A slot whose scan
    registered (``shapes``, from :func:`stage_register`) has both fingers' contacts weighed on it."""
    part_valid = arrays.task.parts.valid[jnp.maximum(slots.object, 0)] & slots.valid[:, None]
    dn = part_valid.shape[0]
    keys = jax.random.split(key, dn)

    def grasps_of(slot):
        field = take(fields, slot)
        scene_pts, scene_ok = _collision_points(config, points, masks[slots.proposal[slot]], field.grid)
        # One particle set per detection, weighed for each of its parts (the proposals and the
        # geometry do not depend on the part); an empty slot is skipped.
        surface = None
        if shapes is not None and config.shape is not None:
            o = jnp.maximum(slots.object[slot], 0)
            model = take(arrays.task.scan.model, o)
            fit = take(shapes, slot)
            # The scan's parts ride with the fit: each finger's contact says which part it is on.
            surface = posed_surface(model.points, model.normals, model.valid, fit.pose, fit.ok, fit.scale,
                                    scan_sample_parts_of(config, arrays, o, fit), model.areas)

        def particle_filter():
            return infer_grasps_all_parts(field, scene_pts, scene_ok, keys[slot], config.grasp, support, surface)

        search = particle_filter
        # (A task with fewer candidates than top_k grasps keeps the particle filter.)
        if surface is not None and config.shape.scan_grasps and config.capacity.grasps >= config.grasp.top_k:
            candidates = take(arrays.task.scan.grasps, o)

            def carried():
                # Every candidate is posed and checked against the scene; the first that pass,
                # up to half the particles, are weighed on the posed scan (SCAN_WEIGHED_SHARE).
                samples, real = posed_grasps(candidates, fit.pose, fit.scale, fit.ok, config.grasp)
                # The object's own seen points too: the posed scan stands for it, but not exactly.
                own_pts, own_ok = _object_points(config, points, masks[slots.proposal[slot]])
                weighed = max(int(SCAN_WEIGHED_SHARE * config.grasp.num_particles), config.grasp.top_k)
                return carried_grasps_all_parts(field, jnp.concatenate([scene_pts, own_pts]),
                                                jnp.concatenate([scene_ok, own_ok]), samples, real, config.grasp,
                                                support, surface, weighed)

            def scan_first():
                g = pad_particles(carried(), config.grasp.num_particles)
                return g, jnp.any(jnp.isfinite(g.log_weight) & part_valid[slot][:, None])

            def search():
                # A passing fit is grasped with its scan's candidates, the particle filter where
                # none fits or none of its candidates is usable (one particle filter in the
                # program: each branch that holds one compiles it anew).
                g, usable = _only_where(fit.ok & jnp.any(candidates.valid), scan_first)
                return jax.lax.cond(usable, lambda: g, particle_filter)
        g = _only_where(slots.valid[slot], search)
        return g._replace(log_weight=jnp.where(part_valid[slot][:, None], g.log_weight, -jnp.inf))

    return jax.lax.map(grasps_of, jnp.arange(dn)), part_valid


class SceneKeys(NamedTuple):
    """The keys one scene key is split into (the same for :class:`~vimex_jax.engine.Engine` and
    :func:`infer_arrays`)."""

    proposals: PRNGKeyArray  # the depth proposer's RANSAC
    plane: PRNGKeyArray  # the support plane's RANSAC
    particles: PRNGKeyArray  # the grasp particles
    fits: PRNGKeyArray  # the scan fits' starts

    @classmethod
    def of(cls, key) -> "SceneKeys":
        k_proposals, k_grasp = jax.random.split(key)
        k_plane, k_particles = jax.random.split(k_grasp)
        return cls(k_proposals, k_plane, k_particles, jax.random.split(jax.random.fold_in(key, 2))[1])


def _infer_scene(config: EngineConfig, featurizer, arrays: EngineArrays, params, rgb, depth, intr, key, proposals):
    """One scene → :class:`EngineOutput` (pure; ``proposals`` None → DepthProposer)."""
    keys = SceneKeys.of(key)
    if proposals is None:
        points, proposals = stage_proposals(config, rgb, depth, intr, keys.proposals)
    else:
        points = camera.backproject(depth.astype(jnp.float32), intr)
    glb, spatial, crop_t, valid = stage_describe(config, featurizer, params, rgb, proposals)
    rec, assigned = stage_recognise(config, arrays, glb, spatial, valid)
    slots = detection_slots(config, assigned)
    support = support_plane(config, points, proposals.masks, keys.plane)
    slots, shapes, chosen = stage_register(config, arrays, depth, intr, proposals.masks, support, rec, slots,
                                           keys.fits)
    assigned = assigned.at[slots.proposal].set(jnp.where(slots.valid, slots.object, assigned[slots.proposal]))
    fields = stage_fields(config, arrays, depth, intr, proposals.masks, spatial, crop_t, slots)
    fields = stage_completion(config, arrays, fields, slots, shapes)
    grasps, part_valid = stage_grasps(config, arrays, points, proposals.masks, fields, slots, support,
                                      keys.particles, shapes)
    return EngineOutput(proposals, crop_t, rec, assigned, slots.proposal, slots.object, slots.valid,
                        fields, grasps, part_valid, shapes, chosen)


def infer_arrays(
    config: EngineConfig,
    featurizer,
    task_arrays: EngineArrays,
    featurizer_params: Any,
    rgb: Array,
    depth: Float[Array, "H W"],
    intrinsics_arrays: camera.CameraIntrinsics,
    key: PRNGKeyArray,
    masks: Proposals | Bool[Array, "Q H W"] | None = None,
) -> EngineOutput:
    """The whole scene → grasps path as a pure function of arrays (paper Fig. 1, sections 5–6).

    config: static (hashable; close over it or pass it as a static argument). featurizer: the
    :class:`~vimex_jax.features.base.Featurizer` whose ``apply`` runs inside (static too), its
    grid equal to the config's. task_arrays: :attr:`Engine.arrays`. rgb (H, W, 3) uint8; depth
    (H, W) metres (0 or NaN missing); intrinsics_arrays: ``camera.CameraIntrinsics``; key: a PRNG
    key (RANSAC and grasp sampling). masks: None (built-in depth proposer), a :class:`Proposals`
    of ``max_proposals`` slots, or a (Q, H, W) bool array (all slots with a pixel are valid).
    No host callbacks and no checks on values: call it inside your own ``jax.jit`` or
    ``jax.vmap``; :class:`~vimex_jax.engine.Engine` validates user input before calling it.
    """
    check_grid(config, featurizer)
    if masks is not None and not isinstance(masks, Proposals):
        masks = jnp.asarray(masks, bool)
        area = masks.sum((1, 2)).astype(jnp.float32)
        masks = Proposals(masks, area > 0, area)
    return _infer_scene(config, featurizer, task_arrays, featurizer_params, rgb, depth, intrinsics_arrays, key, masks)


def check_grid(config: EngineConfig, featurizer) -> None:
    """Raise MismatchError unless the config's crop and patch grid are the featurizer's."""
    want = (int(featurizer.image_size), int(featurizer.patch_size), int(featurizer.stride))
    if config.grid != want:
        raise MismatchError(
            f"EngineConfig (crop_size, fields.patch_size, fields.stride) = {config.grid} but the featurizer "
            f"{featurizer.name!r} uses {want}; build the config with EngineConfig.for_featurizer or "
            "config.with_grid_of(featurizer)")
