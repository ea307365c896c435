"""6-DoF grasps as particle filters over part and metadata fields (paper section 6).

Two routines propose and weigh grasps on an :class:`~vimex_jax.fields.ObjectField`:
``visible`` (one contact on the seen surface, closing along its normal, fingertip centre half
an antipodal distance inside) and ``occluded`` (top-down: fingers straddle the unseen body).
:func:`infer_grasps` runs both, mixes them and returns :class:`GraspParticles`. Both routines
are :class:`~vimex_jax.grasp.affordance.Affordance` instances, the generic interface a new task
is written in. Where a scan is registered to the object, :func:`carried_grasps_all_parts`
weighs the scan's own antipodal grasps instead, posed by the fit (:mod:`vimex_jax.grasp.carried`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from vimex_jax.errors import InputError
from vimex_jax.fields import ObjectField
from vimex_jax.grasp.affordance import Affordance, ParticleSet, check_field, draw, run_affordance, weigh
from vimex_jax.grasp.config import GraspConfig
from vimex_jax.grasp.carried import (
    CarriedGrasps,
    antipodal_candidates,
    posed_grasps,
    weigh_carried,
)
from vimex_jax.grasp.contacts import (
    lever_term,
    posed_surface,
    scan_contact_term,
    scan_contacts,
    scan_part_term,
    solid_center,
)
from vimex_jax.grasp.gripper import GripperConfig, gripper_mesh, gripper_points
from vimex_jax.grasp.occluded import OCCLUDED_GRASP, occluded_geometry, occluded_part_score
from vimex_jax.grasp.particles import CARRIED, OCCLUDED, VISIBLE, GraspParticles, mix
from vimex_jax.grasp.terms import ContactSurface, GraspContext, GraspSample, SceneCollision
from vimex_jax.grasp.visible import VISIBLE_GRASP, surface_sums, visible_geometry, visible_part_score

__all__ = [
    "Affordance",
    "CARRIED",
    "CarriedGrasps",
    "ContactSurface",
    "GraspConfig",
    "GraspContext",
    "GraspParticles",
    "GraspSample",
    "GripperConfig",
    "OCCLUDED",
    "OCCLUDED_GRASP",
    "ParticleSet",
    "SceneCollision",
    "VISIBLE",
    "VISIBLE_GRASP",
    "antipodal_candidates",
    "carried_grasps_all_parts",
    "gripper_mesh",
    "gripper_points",
    "infer_grasps",
    "infer_grasps_all_parts",
    "lever_term",
    "posed_grasps",
    "posed_surface",
    "run_affordance",
    "scan_contact_term",
    "scan_part_term",
    "solid_center",
]


def infer_grasps(
    field: ObjectField,
    scene_points: Float[Array, "S 3"],
    scene_valid: Bool[Array, "S"],
    part: Int[Array, ""] | int,
    key: PRNGKeyArray,
    config: GraspConfig = GraspConfig(),
    support_plane: Float[Array, "4"] | None = None,
    surface: ContactSurface | None = None,
) -> GraspParticles:
    """Visible and occluded grasp particles on ``part`` of one object, mixed and normalised.

    field:        the object's part and metadata fields; ``metadata[..., 0]`` is the expected
                  antipodal distance in metres.
    scene_points: (S, 3) camera-frame points outside the object to avoid (e.g. the table);
                  ``scene_valid`` (S,) marks real rows of the padding.
    part:         index into ``field.part_prob`` (a Python int is range-checked; a traced
                  index is not, and JAX clamps it).
    key:          a ``jax.random`` key; the same key gives the same particles.
    support_plane: optional (4,) plane ``(n, offset)`` the object stands on (camera on the
                  positive side, e.g. ``proposals.fit_plane``); no gripper point may come
                  within ``config.support_clearance`` of it or below, also where the
                  object hides it.
    surface:      optional registered scan of the object (:func:`posed_surface`); every
                  particle's two contacts on it are weighed against the friction cone
                  (:func:`~vimex_jax.grasp.contacts.scan_contact_term`) and, when the scan
                  carries part probabilities, for touching the part
                  (:func:`~vimex_jax.grasp.contacts.scan_part_term`).

    Returns ``config.num_visible`` visible then ``config.num_occluded`` occluded particles. A
    field with no surface voxels, ``valid=False`` or no admissible grasp gives all ``-inf``
    log-weights (never NaN). Compiled once per config and array shapes. Raises InputError for
    inconsistent shapes, a part index out of range or metadata without the antipodal channel.
    """
    scene = _checked_scene(field, scene_points, scene_valid, config, support_plane, surface)
    n_parts = field.part_prob.shape[0]
    if isinstance(part, (int, np.integer)) and not 0 <= int(part) < n_parts:
        raise InputError(f"part must index one of the field's {n_parts} parts, got {part}")
    return _infer_grasps(field, scene, jnp.asarray(part, jnp.int32), key, config)


def _checked_scene(field, scene_points, scene_valid, config, support_plane, surface=None) -> SceneCollision:
    """The :class:`SceneCollision` of ``infer_grasps``'s arguments; InputError for bad ones."""
    check_field(field)
    if field.metadata.shape[-1] < 1:
        raise InputError("field.metadata has no channel; the visible grasp needs the antipodal distance in channel 0")
    points = jnp.asarray(scene_points, jnp.float32)
    valid = jnp.asarray(scene_valid)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"scene_points must be (S, 3) metres, got shape {points.shape}")
    if valid.shape != points.shape[:1] or valid.dtype != jnp.bool_:
        raise InputError(f"scene_valid must be a bool array of shape ({points.shape[0]},), got {valid.dtype}{valid.shape}")
    if not isinstance(config, GraspConfig):
        raise InputError(f"config must be a GraspConfig, got {type(config).__name__}")
    if support_plane is not None:
        support_plane = jnp.asarray(support_plane, jnp.float32)
        if support_plane.shape != (4,):
            raise InputError(f"support_plane must be (4,): normal and offset, got shape {support_plane.shape}")
    if surface is not None:
        if not isinstance(surface, ContactSurface):
            raise InputError(f"surface must be a ContactSurface (grasp.posed_surface), got {type(surface).__name__}")
        m = jnp.shape(surface.points)[:1]
        if jnp.shape(surface.points) != (*m, 3) or jnp.shape(surface.normals) != (*m, 3) or jnp.shape(surface.valid) != m:
            raise InputError(
                "surface points and normals must be (M, 3) and valid (M,), got "
                f"{jnp.shape(surface.points)}, {jnp.shape(surface.normals)}, {jnp.shape(surface.valid)}"
            )
        n_parts = field.part_prob.shape[0]
        if surface.part_prob is not None and jnp.shape(surface.part_prob) != (n_parts, *m):
            raise InputError(
                f"surface part_prob must be (parts, M) = ({n_parts}, {m[0]}): one row per part of the field, "
                f"got shape {jnp.shape(surface.part_prob)}"
            )
        if surface.center is not None and jnp.shape(surface.center) != (3,):
            raise InputError(f"surface center must be (3,) metres, got shape {jnp.shape(surface.center)}")
    return SceneCollision(points, valid, support_plane, surface)


def infer_grasps_all_parts(
    field: ObjectField,
    scene_points: Float[Array, "S 3"],
    scene_valid: Bool[Array, "S"],
    key: PRNGKeyArray,
    config: GraspConfig = GraspConfig(),
    support_plane: Float[Array, "4"] | None = None,
    surface: ContactSurface | None = None,
) -> GraspParticles:
    """:func:`infer_grasps` for every part of ``field`` at once: a :class:`GraspParticles`
    whose arrays have a leading part axis N (``field.part_prob.shape[0]``).

    Both routines propose without looking at the part (contacts uniform over the seen surface),
    so one particle set serves all parts: the part-independent geometry of the weights (gripper
    against voxels, scene and support, alignment, contacts) is computed once, and only the
    part terms once per part (:func:`~vimex_jax.grasp.visible.visible_part_score`,
    :func:`~vimex_jax.grasp.occluded.occluded_part_score`). Part n's weights equal what
    ``weigh`` gives those particles for part n. Arguments and errors as :func:`infer_grasps`.
    """
    scene = _checked_scene(field, scene_points, scene_valid, config, support_plane, surface)
    return _infer_all_parts(field, scene, key, config)


def _weigh_geometry(aff: Affordance, field: ObjectField, context: GraspContext, samples: GraspSample):
    """``weigh`` plus, when the scene carries a registered scan, both contacts' friction cones
    and gravity's lever about the closing axis; and the contacts on the scan (None without one),
    for :func:`_scan_part`."""
    logw = weigh(aff, field, context, samples)
    scene = context.scene
    if scene.surface is None:
        return logw, None
    contacts = scan_contacts(scene.surface, samples.pose, samples.width, context.config)
    lever = lever_term(scene.surface, contacts, samples.pose, scene.support, context.config)
    return logw + contacts.term + lever, contacts


def _scan_part(context: GraspContext, contacts, part):
    """The scan contacts' part term (:func:`scan_part_term`; 0 without a scan)."""
    if contacts is None:
        return 0.0
    return scan_part_term(context.scene.surface, contacts, part, context.config)


def _weigh(aff: Affordance, field: ObjectField, context: GraspContext, samples: GraspSample):
    """``weigh`` plus, when the scene carries a registered scan, both contacts' friction cones
    and whether they touch ``context.part``."""
    logw, contacts = _weigh_geometry(aff, field, context, samples)
    return logw + _scan_part(context, contacts, context.part)


@jax.jit
def _infer_all_parts(field, scene, key, config):
    n_parts = field.part_prob.shape[0]
    parts = jnp.arange(n_parts, dtype=jnp.int32)
    context = GraspContext(scene, jnp.int32(0), config)
    sums = surface_sums(field)
    k_vis, k_occ = jax.random.split(key)
    sets = {}
    for routine, aff, geometry, score, k, n in (
        (VISIBLE, VISIBLE_GRASP, visible_geometry, visible_part_score, k_vis, config.num_visible),
        (OCCLUDED, OCCLUDED_GRASP, occluded_geometry, occluded_part_score, k_occ, config.num_occluded),
    ):
        if n:
            geometry_aff = Affordance(aff.sample, geometry, aff.name)

            def part_weights(samples, geo, contacts, a, score=score):
                return geo + jax.vmap(lambda p: score(field, sums, a, p, config))(samples) + _scan_part(
                    context, contacts, a)

            samples = draw(aff, field, context, k, n)
            geo, contacts = _weigh_geometry(geometry_aff, field, context, samples)
            per_part = jax.vmap(part_weights, in_axes=(None, None, None, 0))(samples, geo, contacts, parts)
            sets[routine] = (samples, per_part)
    return jax.vmap(lambda a: mix({r: (smp, w[a]) for r, (smp, w) in sets.items()}, a, config.top_k))(parts)


@jax.jit
def _infer_grasps(field, scene, part, key, config):
    context = GraspContext(scene, part, config)
    k_vis, k_occ = jax.random.split(key)
    sets = {}
    for routine, aff, k, n in (
        (VISIBLE, VISIBLE_GRASP, k_vis, config.num_visible),
        (OCCLUDED, OCCLUDED_GRASP, k_occ, config.num_occluded),
    ):
        if n:
            samples = draw(aff, field, context, k, n)
            sets[routine] = (samples, _weigh(aff, field, context, samples))
    return mix(sets, part, config.top_k)


def carried_grasps_all_parts(
    field: ObjectField,
    scene_points: Float[Array, "S 3"],
    scene_valid: Bool[Array, "S"],
    samples: GraspSample,
    real: Bool[Array, "P"],
    config: GraspConfig = GraspConfig(),
    support_plane: Float[Array, "4"] | None = None,
    surface: ContactSurface | None = None,
    weighed: int | None = None,
) -> GraspParticles:
    """The scan's own grasp candidates, posed by its registration (:func:`posed_grasps`: P
    ``samples``, ``real`` marking those that exist), weighed for every part of ``field`` like
    :func:`infer_grasps_all_parts`'s particles: a :class:`GraspParticles` with a leading part
    axis N, every particle of routine ``CARRIED``. The weight is the candidate's geometry
    (:func:`~vimex_jax.grasp.carried.carried_geometry`: ``-inf`` where the gripper meets a
    ``scene_points`` point, which should include the object's own seen points, or the support
    plane, or cannot open that far) plus, on the posed scan ``surface``, both pads' friction
    cones, gravity's torque against what the pads resist and the part under both pads; ``-inf``
    where the scan passes through the gripper. Without a surface only the geometry ranks them.

    ``weighed`` (static): with a surface, only the first this many candidates the gripper can
    take (in their order) are weighed on it and returned, as ``weighed`` particles per part:
    the contacts on the scan are most of the cost, and the geometry refuses most candidates.
    None: all P. Arguments and errors otherwise as :func:`infer_grasps_all_parts`."""
    scene = _checked_scene(field, scene_points, scene_valid, config, support_plane, surface)
    if weighed is not None and (int(weighed) != weighed or weighed < config.top_k):
        raise InputError(f"weighed must be an integer >= config.top_k = {config.top_k}, got {weighed}")
    return _carried_all_parts(field, scene, samples, real, config, None if weighed is None else int(weighed))


@functools.partial(jax.jit, static_argnums=5)
def _carried_all_parts(field, scene, samples, real, config, weighed):
    n_parts = field.part_prob.shape[0]
    context = GraspContext(scene, jnp.int32(0), config)
    geo = weigh_carried(field, context, samples, real)
    contacts = None
    if scene.surface is not None:
        if weighed is not None and weighed < geo.shape[0]:
            keep = jnp.argsort(~jnp.isfinite(geo), stable=True)[:weighed]  # the admissible first
            samples, geo = jax.tree.map(lambda a: a[keep], samples), geo[keep]
        contacts = scan_contacts(scene.surface, samples.pose, samples.width, config)
        geo = geo + contacts.term + lever_term(scene.surface, contacts, samples.pose, scene.support, config)
        geo = jnp.where(contacts.pierced, -jnp.inf, geo)  # the scan is the object's solid here
    parts = jnp.arange(n_parts, dtype=jnp.int32)
    return jax.vmap(lambda a: mix({CARRIED: (samples, geo + _scan_part(context, contacts, a))}, a, config.top_k))(parts)
