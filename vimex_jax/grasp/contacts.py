"""Finger contacts on a registered scan: both friction cones of a grasp, the hidden one included.

One view shows the near finger's contact; the far finger meets the object's back, which the
camera never saw. Once the task's scan is registered to the detection
(:func:`vimex_jax.geometry.register.register`), its surface samples stand in for that back, and
each finger's contact can be found the way a pad finds it: the pad (``finger_width`` across,
``finger_length`` deep, ending at ``tip_extent``) sweeps along the closing direction from its
start at ``x = ±width/2`` (gripper frame); the samples inside the swept prism are the candidates,
the first it reaches and those within ``depth`` behind it are the contact patch, and the patch
sample whose inward normal is nearest the closing direction is the contact. The contact is
inside the friction cone when that angle is at most ``atan(μ)``.

:func:`pad_contacts` gives, for one grasp, whether each finger touches the scan and the cosine
of its contact angle; :func:`scan_contact_term` turns them into a log-weight term that is 0
when both contacts are inside their cones and falls linearly with how far they are outside,
like the visible routine's alignment term (a finger that meets nothing counts as the worst
angle). The terms are soft: a registration is accurate to a few millimetres and degrees, not to
the sample spacing.

The same sweep says whether the scan passes through the gripper: a valid sample inside a
finger or the palm is a collision the field's voxels can miss (the palm resting a millimetre
into a rim), and :func:`scan_contacts` charges it ``grasp.config.PIERCE_WEIGHT``.

When the scan's samples carry part probabilities (``ContactSurface.part_prob``), the contact
samples also say which part each pad presses on: :func:`scan_contacts` returns them with the
cone term, and :func:`scan_part_term` weighs them for a part. The parts move with the fit, so
an instance painted otherwise than the annotated one still has its parts where the scan has
them.

A parallel gripper holds an object against its weight by the friction of two pads; about the
line through both contacts (the closing axis) only the pads' small torsional friction resists,
so a pinch far from the centre of mass, out along a pan's handle, twists out as the object is
lifted. The scan bounds a solid whose centre of mass (:func:`solid_center`) moves with the fit,
and :func:`lever_term` charges a grasp by gravity's torque about its contact patches against
what the two pads resist: their torsional friction about the closing axis, and about the pad's
other axes the pressure along their patches and the friction across the gap between them.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from vimex_jax.geometry.register import ShapeModel, place
from vimex_jax.grasp.config import (
    ALIGN_TEMPERATURE,
    CONE_WEIGHT,
    CONTACT_DEPTH,
    LEVER_WEIGHT,
    PAD_MARGIN,
    PIERCE_WEIGHT,
    SCAN_PART_WEIGHT,
    GraspConfig,
)
from vimex_jax.grasp.gripper import GripperConfig, gripper_boxes
from vimex_jax.grasp.terms import PROB_FLOOR, ContactSurface, log_spread


_BLOCK = 64  # grasps per step of scan_contacts


def posed_surface(points, normals, valid, pose, ok, scale=None, part_prob=None, areas=None) -> ContactSurface:
    """The model-frame samples ``points``/``normals`` placed by a registration
    (:func:`~vimex_jax.geometry.register.place`: stretched by ``scale`` along the model's axes
    when given, then moved by the 4×4 ``pose``, model → camera); ``ok`` False (a refused
    registration) leaves no valid sample. ``part_prob`` (N, M), optional: the samples' part
    probabilities; ``areas`` (M,), optional: the surface area each sample stands for, which
    gives the surface its centre of mass (:func:`solid_center`, placed with the samples; an
    affine map keeps centroids). Without ``areas`` there is no centre (:class:`ContactSurface`)."""
    placed, turned = place(ShapeModel(points, normals, jnp.zeros(points.shape[:1]), valid), pose, scale)
    center = None
    if areas is not None:
        c = solid_center(points, normals, areas, valid)
        center = pose[:3, :3] @ (c if scale is None else c * scale) + pose[:3, 3]
    return ContactSurface(placed, turned, valid & ok, part_prob, center)


def solid_center(
    points: Float[Array, "M 3"], normals: Float[Array, "M 3"], areas: Float[Array, "M"], valid: Bool[Array, "M"]
) -> Float[Array, "3"]:
    """Centre of mass of the solid a closed surface's samples bound, at uniform density, by the
    divergence theorem: ``∫_V x dV = ¼ ∮ x (x·n) dA`` and ``V = ⅓ ∮ x·n dA`` (``x`` taken from the
    samples' area centroid). A surface that bounds no volume (open, or normals inward) gives
    its area centroid."""
    a = jnp.where(valid, areas, 0.0)
    centroid = jnp.sum(a[:, None] * points, 0) / jnp.maximum(jnp.sum(a), 1e-12)
    x = points - centroid
    h = a * jnp.sum(x * normals, 1)  # Σ h = 3V
    shift = 0.75 * jnp.sum(h[:, None] * x, 0) / jnp.maximum(jnp.sum(h), 1e-12)
    return centroid + jnp.where(jnp.sum(h) > 1e-12, shift, 0.0)


def pad_contacts(
    surface: ContactSurface,
    pose: Float[Array, "4 4"],
    width: Float[Array, ""],
    gripper: GripperConfig,
    depth: Float[Array, ""] | float,
    margin: Float[Array, ""] | float = 0.0,
) -> tuple[Bool[Array, "2"], Float[Array, "2"]]:
    """Each finger's contact with ``surface`` for one grasp (gripper → camera ``pose``, opening
    ``width``), the pad widened by ``margin`` on each side (the scan term's is ``PAD_MARGIN``):
    ``found`` (2,) whether the pad's sweep meets a sample, and ``cos`` (2,) the cosine between
    the finger's closing direction and the inward normal at its contact (-1 where none). Finger
    0 is the -x finger (closing along +x), finger 1 the +x finger."""
    found, cos, *_ = _block_contacts(surface, pose[None], jnp.reshape(width, (1,)), gripper, depth, margin)
    return found[0], cos[0]


def _block_contacts(surface, poses, widths, gripper, depth, margin=0.0):
    """:func:`pad_contacts` of B grasps, each pad widened by ``margin`` on each side: found,
    cos (B, 2), the index of each finger's contact sample (B, 2; 0 where none), ``pierced``
    (B,): whether a valid sample lies inside a finger or the palm
    (:func:`~vimex_jax.grasp.gripper.gripper_boxes`), ``pivot`` (B, 3): the mean of both
    contact patches' centroids, camera frame (the grasp's origin where neither finger touches),
    ``span`` (B, 2, 2): each patch's extent along the gripper's y and z, ``gap`` (B,): the
    distance between the patches' centroids along the closing axis, and ``least`` (B, 2, N):
    each part's least probability over each patch (N = 0 without part probabilities; 0 where
    the pad meets nothing)."""
    m = surface.points.shape[0]
    # Every grasp's gripper-frame sample coordinates Rᵀ(p − t) and normal component along its
    # closing axis, coordinate by coordinate: XLA:CPU fuses these into the sweeps' passes over
    # (B, M), three times faster than a (M, 7) @ (7, 4B) product and argmax.
    rot, trans = poses[:, :3, :3], poses[:, :3, 3]
    d = [surface.points[None, :, j] - trans[:, j, None] for j in range(3)]
    lx, ly, lz = (sum(rot[:, j, a, None] * d[j] for j in range(3)) for a in range(3))
    n_x = sum(rot[:, j, 0, None] * surface.normals[None, :, j] for j in range(3))
    along = surface.valid & (lz >= gripper.tip_extent - gripper.finger_length) & (lz <= gripper.tip_extent)
    column = jnp.arange(m, dtype=jnp.int32)

    def pad_sweep(sign, travel):
        """One finger's pad: found, cos, index (B,)."""
        in_pad = along & (jnp.abs(ly) <= 0.5 * gripper.finger_width + margin)
        reach = in_pad & (travel >= 0) & (travel <= widths[:, None])
        first = jnp.min(jnp.where(reach, travel, jnp.inf), axis=1)
        patch = reach & (travel <= first[:, None] + depth)
        # Inward normal -n against the closing direction -sign·x̂: cos = sign · n_x. The
        # contact is the patch's best-facing sample, the first of equals.
        hit = jnp.isfinite(first)
        facing = jnp.where(patch, sign * n_x, -2.0)
        best = jnp.max(facing, axis=1)
        index = jnp.min(jnp.where(facing == best[:, None], column, m), axis=1)
        count = jnp.maximum(jnp.sum(patch, axis=1), 1)[:, None]
        centroid = jnp.stack([jnp.sum(jnp.where(patch, c, 0.0), axis=1) for c in (lx, ly, lz)], 1) / count
        # The patch's extent along y and z (0 where the pad meets nothing).
        span = jnp.stack([jnp.max(jnp.where(patch, c, -jnp.inf), axis=1) - jnp.min(jnp.where(patch, c, jnp.inf), axis=1)
                          for c in (ly, lz)], 1)
        span = jnp.where(hit[:, None], span, 0.0)
        # Each part's least probability over the patch: whether the whole pad presses on it.
        least = jnp.zeros((hit.shape[0], 0))
        if surface.part_prob is not None:
            least = jnp.stack([jnp.where(hit, jnp.min(jnp.where(patch, row[None], 1.0), axis=1), 0.0)
                               for row in surface.part_prob], 1)
        return hit, jnp.where(hit, best, -1.0), jnp.where(hit, index, 0), centroid, span, least  # gripper frame

    found, cos, index, centroids, spans, leasts = [], [], [], [], [], []
    for sign in (-1.0, 1.0):
        # Travel of the finger at x = sign·width/2 to each sample, towards the other finger.
        travel = 0.5 * widths[:, None] - sign * lx
        hit, c, i, centroid, span, least = pad_sweep(sign, travel)
        found.append(hit)
        cos.append(c)
        index.append(i)
        centroids.append(centroid)
        spans.append(span)
        leasts.append(least)
    pivot_local = 0.5 * (centroids[0] + centroids[1])
    # The gap between the patches along the closing axis.
    gap = jnp.maximum(centroids[1][:, 0] - centroids[0][:, 0], 0.0)
    pivot = jnp.einsum("bij,bj->bi", poses[:, :3, :3], pivot_local) + poses[:, :3, 3]
    boxes = jax.vmap(lambda w: gripper_boxes(gripper, w))(widths)  # lo, hi: (B, 3 boxes, 3 axes)
    pierced = jnp.zeros(lx.shape, bool)
    for b in range(3):
        inside = surface.valid
        for axis, coord in enumerate((lx, ly, lz)):
            inside = inside & (coord > boxes.lo[:, b, axis, None]) & (coord < boxes.hi[:, b, axis, None])
        pierced = pierced | inside
    return (jnp.stack(found, 1), jnp.stack(cos, 1), jnp.stack(index, 1), jnp.any(pierced, axis=1), pivot,
            jnp.stack(spans, 1), gap, jnp.stack(leasts, 1))


class ScanContacts(NamedTuple):
    """Both fingers' contacts of P grasps on a :class:`ContactSurface` (:func:`scan_contacts`).

    term:    (P,) the friction-cone log-weight term (:func:`scan_contact_term`), less
             ``PIERCE_WEIGHT`` for a pierced grasp.
    index:   (P, 2) each finger's contact sample (0 where it meets nothing).
    found:   (P, 2) whether the finger meets the surface at all.
    pierced: (P,) whether the scan passes through the gripper: a valid sample inside a finger
             or the palm.
    pivot:   (P, 3) the midpoint of both contact patches' centroids, camera frame: the point
             gravity's torque is taken about (:func:`lever_term`).
    span:    (P, 2, 2) each finger's contact patch extent along the gripper's y and z, metres.
    gap:     (P,) the distance between the two patches' centroids along the closing axis.
    least:   (P, 2, N) each part's least probability over each finger's contact patch (N = 0
             when the surface has no part probabilities; 0 where the finger meets nothing).
    """

    term: Float[Array, "P"]
    index: Int[Array, "P 2"]
    found: Bool[Array, "P 2"]
    pierced: Bool[Array, "P"]
    pivot: Float[Array, "P 3"]
    span: Float[Array, "P 2 2"]
    gap: Float[Array, "P"]
    least: Float[Array, "P 2 N"]


def scan_contacts(
    surface: ContactSurface, poses: Float[Array, "P 4 4"], widths: Float[Array, "P"], config: GraspConfig
) -> ScanContacts:
    """The contacts of P grasps on ``surface`` and their friction-cone term, in one sweep
    (:func:`scan_contact_term`); no contact and a zero term for every grasp when ``surface`` has
    no valid sample."""
    n = poses.shape[0]

    def sweep():
        blocks = -(-n // _BLOCK)
        pad = blocks * _BLOCK - n
        poses_b = jnp.concatenate([poses, jnp.broadcast_to(jnp.eye(4, dtype=poses.dtype), (pad, 4, 4))])
        widths_b = jnp.concatenate([widths, jnp.zeros((pad,), widths.dtype)])
        # A block of grasps at a time keeps the (grasps, samples) intermediates in cache.
        found, cos, index, pierced, pivot, span, gap, least = jax.lax.map(
            lambda a: _block_contacts(surface, a[0], a[1], config.gripper, CONTACT_DEPTH, PAD_MARGIN),
            (poses_b.reshape(blocks, _BLOCK, 4, 4), widths_b.reshape(blocks, _BLOCK)),
        )  # a finger that meets nothing has cos = -1, the worst angle
        found, cos, index = (a.reshape(-1, 2)[:n] for a in (found, cos, index))
        pierced, pivot = pierced.reshape(-1)[:n], pivot.reshape(-1, 3)[:n]
        span, gap = span.reshape(-1, 2, 2)[:n], gap.reshape(-1)[:n]
        least = least.reshape(blocks * _BLOCK, 2, least.shape[-1])[:n]
        limit = jnp.cos(jnp.maximum(jnp.arctan(config.friction) - config.cone_margin, 0.0))
        term = -CONE_WEIGHT * jnp.sum(jnp.maximum(limit - cos, 0.0), axis=1) / ALIGN_TEMPERATURE
        term = term - jnp.where(pierced, PIERCE_WEIGHT, 0.0)
        return ScanContacts(term, index, found, pierced, pivot, span, gap, least)

    def none():
        parts = 0 if surface.part_prob is None else surface.part_prob.shape[0]
        return ScanContacts(jnp.zeros((n,), poses.dtype), jnp.zeros((n, 2), jnp.int32), jnp.zeros((n, 2), bool),
                            jnp.zeros((n,), bool), poses[:, :3, 3], jnp.zeros((n, 2, 2), poses.dtype),
                            jnp.zeros((n,), poses.dtype), jnp.zeros((n, 2, parts), poses.dtype))

    # A refused registration (no valid sample) skips the work (under vmap both sides run).
    return jax.lax.cond(jnp.any(surface.valid), sweep, none)


def scan_contact_term(
    surface: ContactSurface, poses: Float[Array, "P 4 4"], widths: Float[Array, "P"], config: GraspConfig
) -> Float[Array, "P"]:
    """Log-weight term per grasp, ``-w Σ_fingers max(0, cos(atan(μ) - m) - cos θ_f) / ALIGN_TEMPERATURE``
    with w = ``CONE_WEIGHT``, μ = ``config.friction``, m = ``config.cone_margin`` and ``θ_f``
    the angle of finger f's contact, each pad widened by ``PAD_MARGIN``, less ``PIERCE_WEIGHT``
    where the scan passes through the gripper (``ScanContacts.pierced``); 0 for every grasp
    when ``surface`` has no valid sample."""
    return scan_contacts(surface, poses, widths, config).term


def lever_term(
    surface: ContactSurface,
    contacts: ScanContacts,
    poses: Float[Array, "P 4 4"],
    support: Float[Array, "4"] | None,
    config: GraspConfig,
) -> Float[Array, "P"]:
    """Log-weight term per grasp, ``-w D`` with w = ``LEVER_WEIGHT`` and ``D`` how
    far gravity's torque on the held object exceeds what the two pads resist, per unit of the
    weight over the grip force. With ``t = up × (c − pivot)`` (the torque of a unit weight at the
    centre of mass ``c`` about the patches' midpoint, "up" ``support``'s normal) in the gripper
    frame, x the closing axis::

        D = |t_x| / (4/3 μ a) + |t_y| / (e_z + μ g) + |t_z| / (e_y + μ g)

    - about the closing axis only the patches' torsional friction resists, ``2 · 2/3 μ N a`` for
      two discs of radius ``a`` (here ``a = ½ √(e_y e_z)`` of the patches' mean extents, and at
      least ``PAD_MARGIN``);
    - about y and z the pads resist by shifting their pressure along their patches (``N e``,
      ``e`` the patches' mean extent along z or y) and by opposite friction across their gap
      ``g`` (``μ N g``).

    A pinch far out along a pan's handle twists out about the closing axis; one on a thin rim,
    its patches short, tips about the pad's other axes. 0 for a grasp without both contacts (the
    cone term charges it), and for every grasp without a centre, a support plane or a valid
    sample."""
    n = poses.shape[0]
    if surface.center is None or support is None:
        return jnp.zeros((n,), poses.dtype)
    up = support[:3] / jnp.maximum(jnp.linalg.norm(support[:3]), 1e-12)  # a zero normal: no plane
    torque = jnp.cross(up, surface.center - contacts.pivot)
    t = jnp.einsum("pji,pj->pi", poses[:, :3, :3], torque)  # in the gripper frame
    e = jnp.mean(contacts.span, axis=1)  # (P, 2): mean extent along y, z
    mu = config.friction
    a = jnp.maximum(0.5 * jnp.sqrt(e[:, 0] * e[:, 1]), PAD_MARGIN)
    resist_g = mu * contacts.gap
    demand = (jnp.abs(t[:, 0]) / (4.0 / 3.0 * mu * a)
              + jnp.abs(t[:, 1]) / (e[:, 1] + resist_g + PAD_MARGIN)
              + jnp.abs(t[:, 2]) / (e[:, 0] + resist_g + PAD_MARGIN))
    return jnp.where(jnp.all(contacts.found, axis=1), -LEVER_WEIGHT * demand, 0.0)


def scan_part_term(
    surface: ContactSurface, contacts: ScanContacts, part: Int[Array, ""], config: GraspConfig
) -> Float[Array, "P"]:
    """Log-weight term per grasp: whether both fingers touch ``part`` on the scan,
    ``w/2 Σ_fingers clip((log p_f − log p_hi) / (log p_hi − log p_lo), −1, 0)`` with ``p_f`` the
    part's least probability over finger f's contact patch (``ScanContacts.least``: the whole
    pad on the part), ``p_hi`` / ``p_lo`` the largest / smallest
    over the valid samples and w = ``SCAN_PART_WEIGHT``; a finger that meets nothing
    counts as the worst sample. 0 for every grasp when the surface has no valid sample, no part
    probabilities, or no spread in them (no evidence), as the field's part mass term
    (:func:`~vimex_jax.grasp.visible.part_term`) is normalised.

    The field's part mass is read on the seen surface near the fingertip centre; a top-down grasp
    can have that centre at one part while its fingers close on another. The contacts on the
    scan say where the pads actually press."""
    n = contacts.term.shape[0]
    if surface.part_prob is None:
        return jnp.zeros((n,), contacts.term.dtype)
    # No valid sample (a refused fit) gives a negative spread: no evidence, as a flat scan.
    log_p, hi, spread = log_spread(surface.part_prob[part], surface.valid)
    least = jnp.log(jnp.maximum(jnp.take(contacts.least, part, axis=2), PROB_FLOOR))
    scaled = jnp.where(contacts.found, (least - hi) / jnp.maximum(spread, 1e-6), -1.0)
    term = 0.5 * SCAN_PART_WEIGHT * jnp.sum(jnp.clip(scaled, -1.0, 0.0), axis=1)
    return jnp.where(spread > 1e-6, term, 0.0)
