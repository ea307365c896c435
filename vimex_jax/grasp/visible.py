"""The visible grasp (paper section 6): one contact on the seen surface, closing along its normal.

Decision variable: the contact ``x_c`` on the object surface, parametrised by the end-effector
pose T_end. Proposal: ``x_c`` uniform over surface voxels (jittered inside the voxel); the
antipodal distance ``R`` drawn from the metadata's modes at ``x_c`` (``affordance.antipodal_modes``:
with plain ``[R]`` metadata the expected distance ``field.metadata[..., 0]``; with
``memory.antipodal_metadata`` rows one of the modes, by its probability, among those of the
side the contact faces — free space, or the object across a cavity); the fingertip centre
``x_mid ~ N(x_c - R/2 · n_c, MID_SIGMA²)`` with ``n_c`` the outward normal; the closing axis
``-n_c`` slightly perturbed (``TILT_SIGMA``); the approach direction perpendicular to it at an
angle ``α ~ U[0, 2π)`` about it; opening ``min(R + clearance, max_opening)``.

The capitalised scales are ``grasp.config``'s fixed constants; the rest are
:class:`~vimex_jax.grasp.GraspConfig` fields and the gripper's. Log-weight (the section 6 loss, ``-ℓ`` plus log-probabilities, every term ≤ 0 at its best)::

    log p[A(x_c) = A_part]                                     part probability at the contact
  + PART_WEIGHT · clip(log(s / p_hi) / log(p_hi / p_lo), -1, 0)  part mass in a cube around
                                                               x_c (:func:`part_term`)
  + (|ŵ · n_c| - 1) / ALIGN_TEMPERATURE                         closing axis along the normal
  + log Σ_k p_k exp(-‖x_c - R_k/2 · n_c - x_mid‖² / (2 CENTER_SIGMA²))
                                                               midpoint half R inside, under
                                                               the modes (one mode: section
                                                               6's Gaussian penalty)
  + CAVITY_WEIGHT · (cos θ - 1) / ALIGN_TEMPERATURE             no flat pad in a concave spot,
                                                               sin θ = finger_width / L
                                                               (cavity_width)
  -inf unless: x_c is a surface voxel; R > 0 (metadata present) for the mode that explains
  the particle best; width ≤ max_opening and width - R at least a quarter of ``clearance``;
  no gripper point in a SURFACE voxel, no point of the near finger or the palm in an
  OCCLUDED one (no point at all on a completed field); no valid scene point within
  collision_radius of the gripper; every gripper point support_clearance above the scene's
  support plane, if any.

The first four are section 6's. The one after them is ours: the referee judges both fingers'
friction cones, and the empty width in front of the contact says whether a flat pad lands in a
hollow. The first two terms
(:func:`visible_part_score`) depend on the part, the rest (:func:`visible_geometry`) do not,
so one particle set serves every part of an object.

The part mass is averaged over the *seen surface* in V, not over V's volume: a cube centred on
the surface is half empty space (p = 0) and its occluded voxels all carry the same ``c_A``
value, so a volume mean mostly measures how much of the cube is behind the surface and is the
same for every part; the surface mean is the part evidence the descriptors give, comparable
between the two routines (the occluded one uses it too). A cube with no surface voxel falls
back to the volume mean.

``ObjectField`` stores the *expected* metadata, not ``p[R(x) = R_i]`` per record. With plain
``[R]`` metadata the metadata-probability factor is the presence test ``R > 0`` (zero off the
surface, as 5.3 says); with mode rows the expectation is the distribution over the modes, and
the centring term above is its likelihood.
The far finger may pass through OCCLUDED voxels: section 6 forbids only the visible surface,
and the object's unseen back is exactly where that finger has to go; the near finger and the
palm may not (they are on the seen side, where hidden means inside the object). On a
``completed`` field (``fields.complete_field``: the hidden side filled in from the registered
scan) OCCLUDED means solid, and no gripper point may enter one.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from vimex_jax.fields import ObjectField
from vimex_jax.geometry import se3, voxels
from vimex_jax.grasp.affordance import (
    Affordance,
    antipodal_modes,
    metadata_at,
    normal_at,
    occupied_along,
    part_mass,
    part_prob_at,
    sample_state_point,
    state_at,
    states_at,
)
from vimex_jax.grasp.config import ALIGN_TEMPERATURE, CAVITY_WEIGHT, CENTER_SIGMA, MID_SIGMA, PART_WEIGHT, TILT_SIGMA
from vimex_jax.grasp.gripper import collides_with_points, gripper_points_by_axis, transform_by_axis
from vimex_jax.grasp.terms import PROB_FLOOR, GraspContext, GraspSample, below_support, log_spread

NEG_INF = -jnp.inf
# Towards the camera: the normal assumed where none is stored, so the draw stays defined.
_DEFAULT_NORMAL = jnp.array([0.0, 0.0, -1.0])
# The march of cavity_width along the outward normal: from past the contact's own voxels to
# 20 cm (a wider cavity bends a 2 cm pad by under 6°, and counts as none).
_CAVITY_START = 0.008
_CAVITY_REACH = 0.2
_CAVITY_SAMPLES = 40


# The sampler opens the gripper to R + clearance, less where the gripper's opening ends; a
# particle keeps at least this share of the clearance (1/4: 5 mm for the default 2 cm, so a
# 7.2 cm mug still fits an 8 cm gripper) or the far finger would start inside the object.
_MIN_CLEARANCE_SHARE = 0.25


def unit(v: Float[Array, "3"]) -> Float[Array, "3"]:
    """``v / ‖v‖``, and 0 for the zero vector (no NaN)."""
    norm = jnp.linalg.norm(v)
    return jnp.where(norm > 1e-12, v / jnp.maximum(norm, 1e-12), 0.0)


def perpendicular(v: Float[Array, "3"]) -> Float[Array, "3"]:
    """A unit vector perpendicular to the unit vector ``v`` (deterministic, smooth away from
    the switch between reference axes)."""
    ref = jnp.where(jnp.abs(v[0]) < 0.9, jnp.array([1.0, 0.0, 0.0]), jnp.array([0.0, 1.0, 0.0]))
    return unit(ref - jnp.dot(ref, v) * v)


def frame_pose(
    closing: Float[Array, "3"], approach: Float[Array, "3"], origin: Float[Array, "3"]
) -> Float[Array, "4 4"]:
    """Gripper → camera pose with x = ``closing``, z = ``approach`` (orthonormal), y = z × x."""
    rot = jnp.stack([closing, jnp.cross(approach, closing), approach], axis=1)
    return se3.pose(rot, origin)


def stored_normal(field: ObjectField, x: Float[Array, "3"]) -> Float[Array, "3"]:
    """The unit normal at ``x``, or the camera-facing default where the field has none."""
    n = unit(normal_at(field, x))
    return jnp.where(jnp.linalg.norm(n) > 0.5, n, _DEFAULT_NORMAL)


class SurfaceSums(NamedTuple):
    """Summed-area tables of the seen surface, for :func:`surface_part_share` (one per field).

    prob:  (N, X+1, Y+1, Z+1) sums of ``p[A(x) = A_n]`` over SURFACE voxels.
    count: (X+1, Y+1, Z+1) counts of SURFACE voxels.
    """

    prob: Float[Array, "N X1 Y1 Z1"]
    count: Float[Array, "X1 Y1 Z1"]


def surface_sums(field: ObjectField) -> SurfaceSums:
    """The tables of :class:`SurfaceSums`; independent of the particle, so under ``vmap`` over
    particles XLA computes them once."""
    surface = (field.state == voxels.SURFACE).astype(jnp.float32)
    prob = jax.vmap(voxels.summed_area_table)(field.part_prob * surface)
    return SurfaceSums(prob, voxels.summed_area_table(surface))


def surface_part_share(
    field: ObjectField, sums: SurfaceSums, part: Int[Array, ""], center: Float[Array, "3"], half_extent
) -> Float[Array, ""]:
    """Mean ``p[A(x) = A_part]`` over the SURFACE voxels in the cube ``center ± half_extent``;
    a cube with no surface voxel falls back to the mean over its volume (``part_mass``, the
    occluded ``c_A`` evidence), so a grasp deep behind the surface is weaker but admissible
    (section 6's part mass, see the module docstring)."""
    half = jnp.broadcast_to(jnp.asarray(half_extent, jnp.float32), (3,))
    total = voxels.box_sum(sums.prob[part], field.grid, center, half)
    count = voxels.box_sum(sums.count, field.grid, center, half)
    volume_mean = part_mass(field, part, center, half_extent)
    return jnp.where(count > 0.5, total / jnp.maximum(count, 1.0), volume_mean)


def part_term(
    field: ObjectField, sums: SurfaceSums, part: Int[Array, ""], center: Float[Array, "3"], half_extent, weight
) -> Float[Array, ""]:
    """``weight · clip((log s - log p_hi) / (log p_hi - log p_lo), -1, 0)``: the part mass term
    of both routines, with ``s`` the :func:`surface_part_share` at ``center`` and ``p_hi`` /
    ``p_lo`` the largest / smallest ``p[A(x) = A_part]`` over the object's SURFACE voxels.

    Normalising by the field's own spread makes ``weight`` mean the same on a compressed field
    (classical descriptors: 0.38 against 0.33) as on a crisp one, and bounding it by ``weight``
    keeps a heavy weight from outbidding the collision clearance on a crisp field; 0 on the
    best surface patch, ``-weight`` on the worst. A field whose surface voxels all agree has no
    part evidence and the term is 0 everywhere.
    """
    _, hi, spread = log_spread(field.part_prob[part], field.state == voxels.SURFACE)
    share = surface_part_share(field, sums, part, center, half_extent)
    scaled = (jnp.log(jnp.maximum(share, PROB_FLOOR)) - hi) / jnp.maximum(spread, 1e-6)
    return weight * jnp.where(spread > 1e-6, jnp.clip(scaled, -1.0, 0.0), 0.0)


def cavity_width(field: ObjectField, x: Float[Array, "3"], n: Float[Array, "3"]) -> Float[Array, ""]:
    """How far the seen side at ``x`` looks across empty space along its outward normal ``n``
    before the object comes back (metres; ``inf`` when it does not within ``_CAVITY_REACH``:
    no cavity, no bend).

    In front of a convex or flat surface the camera sees empty space; in front of a concave one
    (a mug's inner wall seen through its opening) the object's other side is a cavity's width
    ``L`` away, and a cavity of width ``L`` bends about as a cylinder of radius ``L/2``. A flat
    pad of half width ``a`` pressed there touches at its edges, whose normals are off the
    closing axis by ``asin(2a/L)`` (19° for a 2 cm pad in a 6 cm mug): the visible weight
    charges that like a misaligned closing axis (``CAVITY_WEIGHT``).
    """
    t = jnp.linspace(_CAVITY_START, _CAVITY_REACH, _CAVITY_SAMPLES)
    line = x[:, None] + n[:, None] * t[None, :]
    _, occupied = occupied_along(field, line)
    return jnp.where(jnp.any(occupied), t[jnp.argmax(occupied)], jnp.inf)


def sample_visible(key: PRNGKeyArray, field: ObjectField, context: GraspContext) -> GraspSample:
    """One visible-grasp proposal (section 6). See the module docstring for the distribution."""
    cfg = context.config
    k_pt, k_mid, k_tilt, k_alpha, k_mode = jax.random.split(key, 5)
    x_c = sample_state_point(k_pt, field, voxels.SURFACE)
    n = stored_normal(field, x_c)
    prob, mean = antipodal_modes(metadata_at(field, x_c), jnp.isfinite(cavity_width(field, x_c, n)))
    mode = jax.random.categorical(k_mode, jnp.where(prob > 0, jnp.log(jnp.maximum(prob, 1e-30)), -jnp.inf))
    r = mean[mode]
    x_mid = x_c - 0.5 * r * n + MID_SIGMA * jax.random.normal(k_mid, (3,))
    closing = unit(-n + TILT_SIGMA * jax.random.normal(k_tilt, (3,)))
    alpha = jax.random.uniform(k_alpha, (), maxval=2.0 * jnp.pi)
    approach = se3.rotation_about_axis(closing, alpha) @ perpendicular(closing)
    width = jnp.clip(r + cfg.clearance, 0.0, cfg.gripper.max_opening)
    return GraspSample(frame_pose(closing, approach, x_mid), width, x_c)


def weigh_visible(field: ObjectField, context: GraspContext, particle: GraspSample) -> Float[Array, ""]:
    """Unnormalised log-weight of one visible grasp (section 6); ``-inf`` when a constraint
    fails. Pure in (field, context, particle): a hand-made pose is weighed the same way.

    = :func:`visible_geometry` + :func:`visible_part_score` (the split lets one particle set
    serve every part of an object: the geometry does not depend on the part)."""
    return visible_geometry(field, context, particle) + visible_part_score(
        field, surface_sums(field), context.part, particle, context.config
    )


def visible_part_score(
    field: ObjectField, sums: SurfaceSums, part: Int[Array, ""], particle: GraspSample, cfg
) -> Float[Array, ""]:
    """The part terms of the visible weight: ``log p[A(x_c) = A_part]`` plus the part mass
    around the contact (:func:`part_term`)."""
    x_c = particle.contact
    log_part = jnp.log(part_prob_at(field, part, x_c))
    return log_part + part_term(field, sums, part, x_c, cfg.part_radius, PART_WEIGHT)


def visible_geometry(field: ObjectField, context: GraspContext, particle: GraspSample) -> Float[Array, ""]:
    """The part-independent terms and constraints of the visible weight (``context.part`` is
    not read): alignment, centring, cavity, and ``-inf`` for a violated constraint."""
    cfg = context.config
    grip = cfg.gripper
    x_c, pose, width = particle.contact, particle.pose, particle.width
    n = unit(normal_at(field, x_c))
    x_mid, closing = pose[:3, 3], pose[:3, 0]

    align = (jnp.abs(jnp.dot(closing, n)) - 1.0) / ALIGN_TEMPERATURE
    # Centring on half the antipodal distance: the log-likelihood of the fingertip centre under
    # the metadata's modes, log Σ_k p_k exp(-‖x_c - R_k/2 n - x_mid‖² / 2σ²); with one mode
    # (plain [R] metadata) that is the Gaussian penalty of section 6, 0 at best.
    across = cavity_width(field, x_c, n)
    prob, mean = antipodal_modes(metadata_at(field, x_c), jnp.isfinite(across))
    err = x_c[None, :] - 0.5 * mean[:, None] * n[None, :] - x_mid[None, :]
    log_lik = jnp.where(prob > 0, jnp.log(jnp.maximum(prob, 1e-30)) - jnp.sum(err * err, axis=-1) / (2.0 * CENTER_SIGMA**2), -jnp.inf)
    center = jax.nn.logsumexp(log_lik)
    r = mean[jnp.argmax(log_lik)]  # the mode this particle was drawn from, most likely

    s_bend = jnp.minimum(grip.finger_width / across, 1.0)
    bend = CAVITY_WEIGHT * (jnp.sqrt(1.0 - s_bend * s_bend) - 1.0) / ALIGN_TEMPERATURE

    local = gripper_points_by_axis(grip, width)
    points = transform_by_axis(pose, local)
    states = states_at(field, points)
    hits_surface = jnp.any(states == voxels.SURFACE)
    # The closing axis is -n, so the -x finger is the near one, outside the seen surface: it and
    # the palm must stay out of hidden voxels too (they would sit inside the object); only the
    # far finger has to go behind the surface. On a completed field the hidden voxels left are
    # the object's own far side, which the far finger must not enter either.
    near_or_palm = (local[0] <= -0.5 * width + 1e-6) | (local[2] <= grip.tip_extent - grip.finger_length + 1e-6)
    hits_hidden = jnp.any((near_or_palm | field.completed) & (states == voxels.OCCLUDED))
    hits_scene = collides_with_points(grip, pose, width, context.scene.points, context.scene.valid, cfg.collision_radius)
    ok = (
        (state_at(field, x_c) == voxels.SURFACE)
        & (r > 0)
        & (width <= grip.max_opening)
        & (width - r >= _MIN_CLEARANCE_SHARE * cfg.clearance)
        & ~hits_surface
        & ~hits_hidden
        & ~hits_scene
        & ~below_support(context.scene, points, cfg.support_clearance)
    )
    total = align + center + bend
    return jnp.where(ok, total, NEG_INF)


VISIBLE_GRASP = Affordance(sample_visible, weigh_visible, "visible grasp")
