"""The occluded (top-down) grasp (paper section 6): both contacts unseen, fingers straddling.

Decision variable: the fingertip centre ``x_mid``, parametrised by T_end. Proposal, following
the paper ("samples points x_mid within m_obj, samples a rotation axis ŵ with ŵ·n_mid > 0 and
an angle α"):

* a surface point ``x_s`` uniform over the surface voxels (jittered), with outward normal ``n``;
* the axis ``ŵ ~ normalise(n + AXIS_SIGMA · ε)``, reflected across the tangent plane when it
  points inwards, so ``ŵ · n > 0``; the approach is ``z = -ŵ`` (from the seen side, into the
  object) and ``α ~ U[0, π)`` turns the closing axis about it (the gripper is symmetric under
  a half turn);
* ``x_mid = x_s + d · z`` with ``d ~ U[0, insert_depth]``: the fingertips go
  past the seen surface so that the fingers straddle the object's unseen body — a top-down grasp
  holds the object between two faces the camera does not see;
* the opening (:func:`planned_opening`): the occupied span on the closing line through ``x_mid``
  plus ``clearance``, at most ``max_opening``, with ``x_mid`` moved to the span's middle. Opening
  no wider than the object keeps the far finger off a neighbouring part (a mug's body beside its
  handle) and the gripper out of clutter.

Log-weight (every term ≤ 0 at its best; CAP is ``DISTANCE_CAP``, the capitalised scales are
``grasp.config``'s fixed constants)::

    PART_WEIGHT · mean_f clip(log(s_f / p_hi) / log(p_hi / p_lo), -1, 0)
                                                                part mass in a cube around
                                                                each finger's predicted
                                                                contact (visible.part_term)
  + (min(d_occ, CAP) - CAP) / DISTANCE_TEMPERATURE            clearance from the occluded body
  + Σ_fingers (min(cos_f, 1) - 1) / ALIGN_TEMPERATURE           contacts square to the closing
                                                                axis (contact_cosines)
  -inf unless: x_s is a surface voxel, ŵ · n > 0, width ≤ max_opening, every gripper point lies
  in a NULL voxel (or outside the grid), no valid scene point is within collision_radius, every
  gripper point is support_clearance above the support plane (if any), and something lies
  between the fingers on the closing line.

The contact term is ours: section 6 asks the fingers to keep away from the occluded body but
not to close on it squarely. Along the closing line each finger's first occupied voxel is where
it will touch, and the occupancy's own gradient gives a normal there, also on the hidden sides
where occluded voxels border space the camera saw empty (:func:`occupancy_normals`).

The part mass is the visible routine's (:func:`~vimex_jax.grasp.visible.part_term`), read
around each finger's predicted contact (the first occupied point on the closing line from its
side) rather than the fingertip centre: a centre on a handle can have one finger close on the
body beside it. Occluded voxels all carry ``c_A``, so the seen surface near the contacts says
which part the fingers close on.

``d_occ`` is the smallest distance from a gripper point to an occluded voxel centre, read from an
exact Euclidean distance transform of the occluded voxels (:func:`occluded_distance`), computed
once per field even under ``vmap`` because it does not depend on the particle.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from vimex_jax.fields import ObjectField
from vimex_jax.geometry import se3, voxels
from vimex_jax.grasp.affordance import (
    Affordance,
    blur,
    flat_voxel_index,
    occupied_along,
    sample_state_point,
    state_at,
)
from vimex_jax.grasp.config import ALIGN_TEMPERATURE, AXIS_SIGMA, DISTANCE_CAP, DISTANCE_TEMPERATURE, PART_WEIGHT
from vimex_jax.grasp.gripper import collides_with_points, gripper_points_by_axis, transform_by_axis
from vimex_jax.grasp.terms import GraspContext, GraspSample, below_support
from vimex_jax.grasp.visible import (
    frame_pose,
    perpendicular,
    part_term,
    stored_normal,
    surface_sums,
    unit,
)

NEG_INF = -jnp.inf
# Squared distance standing for "no occluded voxel": 100 m, far beyond any cap, still finite.
_FAR2 = 1e4
# Points along the closing axis where the fingers' contacts are predicted (about one per voxel
# across the full opening of a 32-voxel grid over a 10-15 cm box).
_CLOSING_SAMPLES = 24


def _min_plus_along(f: Float[Array, "X Y Z"], axis: int, spacing: Float[Array, ""]) -> Float[Array, "X Y Z"]:
    """``g[i] = min_j f[j] + ((i - j) · spacing)²`` along ``axis`` (one pass of the separable
    squared-distance transform; O(n²) per line, fine for the grid sizes used here)."""
    f = jnp.moveaxis(f, axis, 0)
    n = f.shape[0]
    i = jnp.arange(n, dtype=jnp.float32)
    step2 = ((i[:, None] - i[None, :]) * spacing) ** 2
    g = jnp.min(f[None] + step2.reshape(n, n, *([1] * (f.ndim - 1))), axis=1)
    return jnp.moveaxis(g, 0, axis)


def occluded_distance(field: ObjectField) -> Float[Array, "X Y Z"]:
    """Distance (metres) from each voxel centre to the nearest OCCLUDED voxel centre.

    Exact Euclidean (the squared distance is separable over axes, so three 1D min-plus passes
    give it), anisotropic voxels allowed. 100 m everywhere when no voxel is occluded.
    """
    f = jnp.where(field.state == voxels.OCCLUDED, 0.0, _FAR2).astype(jnp.float32)
    for axis in range(3):
        f = _min_plus_along(f, axis, field.grid.voxel_size[axis])
    return jnp.sqrt(jnp.minimum(f, _FAR2))


def distance_at(field: ObjectField, dist: Float[Array, "X Y Z"], x: Float[Array, "3"]) -> Float[Array, ""]:
    """Distance from ``x`` to the occluded voxels, from the transform ``dist``, at voxel
    resolution (never more than half a voxel diagonal above the true distance).

    Inside the grid: the value at ``x``'s voxel. Outside: with ``q`` the projection of ``x`` on
    the grid box, ``sqrt(dist(q)² + ‖x - q‖²)``: every occluded centre lies in the convex box, so
    the angle at ``q`` is obtuse and this does not overestimate, and it tends to the truth far
    from the grid.
    """
    points = x[:, None]
    return _min_distance(field, dist, points, flat_voxel_index(field, points)[0])


def _min_distance(
    field: ObjectField, dist: Float[Array, "X Y Z"], points: Float[Array, "3 P"], flat: Int[Array, "P"]
) -> Float[Array, ""]:
    """``min`` of :func:`distance_at` over the axis-major ``points`` whose clipped flat voxel
    indices are ``flat``: squared distances are compared and one square root taken at the end."""
    lo = field.grid.origin
    hi = lo + jnp.asarray(field.state.shape, jnp.float32) * field.grid.voxel_size
    # Per-axis (P,) rows summed explicitly: the (3, P) form with (3, 1) bounds and a sum over the
    # length-3 axis vectorises poorly once vmapped over particles on XLA CPU.
    outside2 = sum(jnp.square(points[a] - jnp.clip(points[a], lo[a], hi[a])) for a in range(3))
    d_q = jnp.take(dist.reshape(-1), flat, mode="clip")
    return jnp.sqrt(min_nonnegative(d_q * d_q + outside2))


def min_nonnegative(v: Float[Array, "P"]) -> Float[Array, ""]:
    """``jnp.min`` of non-negative floats, taken on their int32 bit patterns (which order
    non-negative IEEE floats the same way). Same result; under ``vmap`` over particles XLA's CPU
    backend hands a float min-reduction of this shape to a YNNPACK fusion that runs 2-3x slower
    than its own integer loop (jax 0.10: 22 ms against 9.7 ms for 2048 particles × 654 points)."""
    bits = jnp.min(jax.lax.bitcast_convert_type(v, jnp.int32))
    return jax.lax.bitcast_convert_type(bits, jnp.float32)


def occupancy_normals(field: ObjectField) -> Float[Array, "X Y Z 3"]:
    """Outward unit normals of the object's occupied region (SURFACE or OCCLUDED voxels): minus
    the gradient of the smoothed occupancy, 0 where it is flat.

    Unlike the stored normals, which exist only on the seen surface, these also exist on the
    hidden sides where occluded voxels border space the camera saw empty (beside the
    silhouette), which is where an occluded grasp's fingers touch. Computed once per field.
    """
    occ = ((field.state == voxels.SURFACE) | (field.state == voxels.OCCLUDED)).astype(jnp.float32)
    smooth = blur(occ)
    grad = jnp.stack([jnp.gradient(smooth, axis=a) / field.grid.voxel_size[a] for a in range(3)], axis=-1)
    norm = jnp.linalg.norm(grad, axis=-1, keepdims=True)
    return jnp.where(norm > 1e-6, -grad / jnp.maximum(norm, 1e-6), 0.0)


def _closing_line(field: ObjectField, origin, closing, width, samples: int):
    """``samples`` points on the closing line through ``origin``, from ``-width/2`` to
    ``+width/2`` along ``closing``: their offsets t (samples,), flat voxel indices, and the
    first and last occupied sample (each finger's first touch from its side) and whether any
    is occupied."""
    t = jnp.linspace(-0.5, 0.5, samples) * width
    flat, occupied = occupied_along(field, origin[:, None] + closing[:, None] * t[None, :])
    return t, flat, jnp.argmax(occupied), samples - 1 - jnp.argmax(occupied[::-1]), jnp.any(occupied)


def contact_cosines(
    field: ObjectField, normals: Float[Array, "X Y Z 3"], pose: Float[Array, "4 4"], width: Float[Array, ""], samples: int
) -> tuple[Float[Array, "2"], Bool[Array, ""]]:
    """Where the fingers of ``pose`` would first touch the occupied region, and how well.

    ``samples`` points along the closing axis through the fingertip centre, from the -x
    finger's pad to the +x finger's: each finger's predicted contact is the first occupied
    point from its side. Returns, per finger, the cosine between its closing direction and
    the inward occupancy normal there (1 = squarely antipodal), and whether any point between
    the fingers is occupied (an empty closing line holds nothing).
    """
    closing = pose[:3, 0]
    _, flat, first, last, hit = _closing_line(field, pose[:3, 3], closing, width, samples)
    table = normals.reshape(-1, 3)
    n_first = jnp.take(table, flat[first], axis=0, mode="clip")
    n_last = jnp.take(table, flat[last], axis=0, mode="clip")
    # The -x finger closes along +x: squarely antipodal where the outward normal is -x.
    cos = jnp.stack([-jnp.dot(n_first, closing), jnp.dot(n_last, closing)])
    return cos, hit


def sample_occluded(key: PRNGKeyArray, field: ObjectField, context: GraspContext) -> GraspSample:
    """One occluded-grasp proposal (section 6). See the module docstring for the distribution."""
    cfg = context.config
    k_pt, k_axis, k_depth, k_alpha = jax.random.split(key, 4)
    x_s = sample_state_point(k_pt, field, voxels.SURFACE)
    n = stored_normal(field, x_s)
    w = unit(n + AXIS_SIGMA * jax.random.normal(k_axis, (3,)))
    w = jnp.where(jnp.dot(w, n) > 0, w, unit(w - 2.0 * jnp.dot(w, n) * n))
    # A draw exactly in the tangent plane (probability 0) would stay there; fall back to n.
    w = jnp.where(jnp.dot(w, n) > 1e-6, w, n)
    approach = -w
    depth = jax.random.uniform(k_depth, (), minval=0.0, maxval=cfg.insert_depth)
    alpha = jax.random.uniform(k_alpha, (), maxval=jnp.pi)
    closing = se3.rotation_about_axis(approach, alpha) @ perpendicular(approach)
    x_mid, width = planned_opening(field, x_s + depth * approach, closing, cfg)
    return GraspSample(frame_pose(closing, approach, x_mid), width, x_s)


def planned_opening(
    field: ObjectField, x_mid: Float[Array, "3"], closing: Float[Array, "3"], cfg
) -> tuple[Float[Array, "3"], Float[Array, ""]]:
    """Centre the fingers on what they will close on, and open them only as far as needed.

    Marches the closing line through ``x_mid`` across the full opening: the occupied span on it
    (first to last occupied sample, plus one sample) is the predicted contact width. Returns the
    fingertip centre moved along ``closing`` to the span's middle and the opening ``span +
    clearance``, at most ``max_opening``. An empty line keeps ``x_mid`` and the full opening (the
    weight rejects it: nothing lies between the fingers).
    """
    full = jnp.asarray(cfg.gripper.max_opening, jnp.float32)
    t, _, i, j, hit = _closing_line(field, x_mid, closing, full, _CLOSING_SAMPLES)
    first, last = t[i], t[j]
    step = full / (_CLOSING_SAMPLES - 1)
    centre = jnp.where(hit, x_mid + 0.5 * (first + last) * closing, x_mid)
    width = jnp.where(hit, jnp.minimum(last - first + step + cfg.clearance, full), full)
    return centre, width


def weigh_occluded(field: ObjectField, context: GraspContext, particle: GraspSample) -> Float[Array, ""]:
    """Unnormalised log-weight of one occluded grasp (section 6); ``-inf`` when a constraint
    fails. Pure in (field, context, particle).

    = :func:`occluded_geometry` + :func:`occluded_part_score`."""
    return occluded_geometry(field, context, particle) + occluded_part_score(
        field, surface_sums(field), context.part, particle, context.config
    )


def occluded_part_score(field: ObjectField, sums, part: Int[Array, ""], particle: GraspSample, cfg) -> Float[Array, ""]:
    """The part term of the occluded weight: the mean of the part mass around each finger's
    predicted contact (:func:`predicted_contacts`), where the pads will press, not around the
    fingertip centre between them."""
    a, b = predicted_contacts(field, particle.pose, particle.width)
    return 0.5 * (part_term(field, sums, part, a, cfg.part_radius, PART_WEIGHT)
                  + part_term(field, sums, part, b, cfg.part_radius, PART_WEIGHT))


def predicted_contacts(
    field: ObjectField, pose: Float[Array, "4 4"], width: Float[Array, ""]
) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
    """The first occupied point from each finger's side on the closing line between the pads
    (``_CLOSING_SAMPLES`` along it, as :func:`contact_cosines`): the -x finger's contact, then
    the +x finger's. Both are the fingertip centre when the line holds nothing."""
    closing, origin = pose[:3, 0], pose[:3, 3]
    t, _, i, j, hit = _closing_line(field, origin, closing, width, _CLOSING_SAMPLES)
    return origin + jnp.where(hit, t[i], 0.0) * closing, origin + jnp.where(hit, t[j], 0.0) * closing


def occluded_geometry(field: ObjectField, context: GraspContext, particle: GraspSample) -> Float[Array, ""]:
    """The part-independent terms and constraints of the occluded weight (``context.part`` is
    not read): clearance, contact cosines, and ``-inf`` for a violated constraint."""
    cfg = context.config
    grip = cfg.gripper
    pose, width, x_s = particle.pose, particle.width, particle.contact
    approach = pose[:3, 2]
    n = stored_normal(field, x_s)

    points = transform_by_axis(pose, gripper_points_by_axis(grip, width))
    # One flat index per point serves both tables: the clipped voxel of a point is the voxel
    # of its projection on the grid box, which is where distance_at reads.
    flat, inside = flat_voxel_index(field, points)
    states = jnp.take(field.state.reshape(-1), flat, mode="clip")
    all_empty = jnp.all(~inside | (states == voxels.NULL))
    hits_scene = collides_with_points(grip, pose, width, context.scene.points, context.scene.valid, cfg.collision_radius)

    d_occ = _min_distance(field, occluded_distance(field), points, flat)
    clearance = (jnp.minimum(d_occ, DISTANCE_CAP) - DISTANCE_CAP) / DISTANCE_TEMPERATURE

    cos, holds = contact_cosines(field, occupancy_normals(field), pose, width, _CLOSING_SAMPLES)
    antipodal = jnp.sum(jnp.minimum(cos, 1.0) - 1.0) / ALIGN_TEMPERATURE

    ok = (
        (state_at(field, x_s) == voxels.SURFACE)
        & holds
        & (jnp.dot(-approach, n) > 0)
        & (width <= grip.max_opening)
        & all_empty
        & ~hits_scene
        & ~below_support(context.scene, points, cfg.support_clearance)
    )
    return jnp.where(ok, clearance + antipodal, NEG_INF)


OCCLUDED_GRASP = Affordance(sample_occluded, weigh_occluded, "occluded grasp")
