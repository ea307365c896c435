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
the sample spacing. For the same reason each pad can also be swept moved by a few millimetres
either way across its width (``GraspConfig.scan_shift``) and judged by its worst contact: a flat
pad pressed into a concave wall touches with a corner whose angle turns by about 2° per
millimetre the wall sits off the pad's middle, so a contact that holds only where the fit is
exact then does not count as holding.

The same sweep says whether the scan passes through the gripper: a valid sample inside a
finger or the palm (deeper than ``GraspConfig.scan_collision_inset`` from the box's faces, 0 by
default) is a collision the field's voxels can miss (the palm resting a millimetre into a
rim), and :func:`scan_contacts` charges it ``GraspConfig.scan_collision_weight``.

When the scan's samples carry part probabilities (``ContactSurface.part_prob``), the contact
samples also say which part each pad presses on: :func:`scan_contacts` returns them with the
cone term, and :func:`scan_part_term` weighs them for a part. The parts move with the fit, so
an instance painted otherwise than the annotated one still has its parts where the scan has
them.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from vimex_jax.geometry.register import ShapeModel, place
from vimex_jax.grasp.gripper import GripperConfig, gripper_boxes
from vimex_jax.grasp.particles import GraspConfig
from vimex_jax.grasp.visible import log_spread


_BLOCK = 64  # grasps per step of scan_contacts


class ContactSurface(NamedTuple):
    """Surface samples of the registered object, camera frame.

    points:    (M, 3) metres.
    normals:   (M, 3) outward unit normals.
    valid:     (M,) False for padding; all False when there is no registered surface (the terms
               are then 0 for every grasp).
    part_prob: optional (N, M) ``p[A = A_n]`` of each sample: the parts the task's photos gave
               the scan (``TaskDescription.set_shape``), which move with the fit to an instance
               painted otherwise. With them each finger's contact says which part it touches
               (:func:`scan_part_term`); None: no part term.
    cavity:    optional (M,) metres of empty space in front of each sample along its outward
               normal before the scan comes back (:func:`cavity_widths`; ``inf``: open). With it
               a pad whose contact lies in a hollow is charged for the bend
               (``GraspConfig.scan_cavity_weight``); None: no such charge.
    """

    points: Float[Array, "M 3"]
    normals: Float[Array, "M 3"]
    valid: Bool[Array, "M"]
    part_prob: Float[Array, "N M"] | None = None
    cavity: Float[Array, "M"] | None = None


def posed_surface(points, normals, valid, pose, ok, scale=None, part_prob=None, cavity=None) -> ContactSurface:
    """The model-frame samples ``points``/``normals`` placed by a registration
    (:func:`~vimex_jax.geometry.register.place`: stretched by ``scale`` along the model's axes
    when given, then moved by the 4×4 ``pose``, model → camera); ``ok`` False (a refused
    registration) leaves no valid sample. ``part_prob`` (N, M), optional: the samples' part
    probabilities; ``cavity`` (M,), optional: the model's :func:`cavity_widths`, stretched with
    the fit along each sample's normal (:class:`ContactSurface`)."""
    placed, turned = place(ShapeModel(points, normals, jnp.zeros(points.shape[:1]), valid), pose, scale)
    if cavity is not None and scale is not None:
        cavity = cavity * jnp.linalg.norm(normals * scale, axis=1)  # a width along n stretches by ‖scale ⊙ n‖
    return ContactSurface(placed, turned, valid & ok, part_prob, cavity)


def cavity_widths(points: Float[Array, "M 3"], normals: Float[Array, "M 3"], valid: Bool[Array, "M"],
                  radius: float = 0.003, start: float = 0.008, reach: float = 0.2,
                  chunk: int = 256) -> Float[Array, "M"]:
    """Per sample, how far its outward normal looks across empty space before it meets the
    surface again (metres; ``inf`` when it does not within ``reach``): the nearest other valid
    sample that faces back (normals opposed) within ``radius`` of the ray, from ``start`` out.
    As the visible routine's ``cavity_width`` reads it on the field, on the scan: a mug's inner
    wall looks across its inner diameter, its outer wall into the open. Computed once per scan
    (M² pairs in blocks of ``chunk`` samples)."""
    m = points.shape[0]
    pad = -m % chunk
    blocks = (jnp.pad(points, ((0, pad), (0, 0))).reshape(-1, chunk, 3),
              jnp.pad(normals, ((0, pad), (0, 0))).reshape(-1, chunk, 3))

    def block(pn):
        p, n = pn
        rel = points[None] - p[:, None]  # (chunk, M, 3)
        t = jnp.einsum("bmk,bk->bm", rel, n)
        off = jnp.sum(rel**2, axis=-1) - t**2
        back = jnp.einsum("mk,bk->bm", normals, n) < 0
        hit = valid[None] & back & (t >= start) & (t <= reach) & (off <= radius**2)
        return jnp.min(jnp.where(hit, t, jnp.inf), axis=1)

    return jax.lax.map(block, blocks).reshape(-1)[:m]


def pad_contacts(
    surface: ContactSurface,
    pose: Float[Array, "4 4"],
    width: Float[Array, ""],
    gripper: GripperConfig,
    depth: Float[Array, ""] | float,
    shift: Float[Array, ""] | float = 0.0,
) -> tuple[Bool[Array, "2"], Float[Array, "2"]]:
    """Each finger's contact with ``surface`` for one grasp (gripper → camera ``pose``, opening
    ``width``): ``found`` (2,) whether the pad's sweep meets a sample, and ``cos`` (2,) the cosine
    between the finger's closing direction and the inward normal at its contact (-1 where none).
    Finger 0 is the -x finger (closing along +x), finger 1 the +x finger. ``shift`` > 0: ``cos``
    is each finger's worst over its pad as planned and moved ``±shift`` along y (-1 where one of
    them meets nothing)."""
    found, cos, _, _ = _block_contacts(surface, pose[None], jnp.reshape(width, (1,)), gripper, depth, shift=shift)
    return found[0], cos[0]


def _block_contacts(surface, poses, widths, gripper, depth, margin=0.0, shift=0.0, inset=0.0):
    """:func:`pad_contacts` of B grasps: found, cos (B, 2), and the index of each finger's
    contact sample (B, 2; 0 where none). ``shift`` > 0 also sweeps both pads moved by
    ``±shift`` along the gripper's y axis (across the pads' width) and returns, as ``cos``,
    each finger's worst cosine of the three sweeps (-1 where any of them meets nothing);
    ``found`` and the index are the unmoved pads'. Fourth, ``pierced`` (B,): whether a valid
    sample lies inside a finger or the palm shrunk by ``inset`` metres on every side
    (:func:`~vimex_jax.grasp.gripper.gripper_boxes`)."""
    m = surface.points.shape[0]
    # Every grasp's gripper-frame sample coordinates and normal component along its closing
    # axis, as one (M, 7) @ (7, 4B) product: [p, 1, n] against [Rᵀ, -Rᵀt, 0] and [0, 0, x̂].
    rows = jnp.concatenate([surface.points, jnp.ones((m, 1), surface.points.dtype), surface.normals], 1)
    rot_t = jnp.swapaxes(poses[:, :3, :3], 1, 2)  # (B, 3, 3): the gripper axes as rows
    offset = -jnp.einsum("bij,bj->bi", rot_t, poses[:, :3, 3])
    to_local = jnp.concatenate([rot_t, offset[..., None], jnp.zeros_like(rot_t)], 2)  # (B, 3, 7)
    to_nx = jnp.concatenate([jnp.zeros((rot_t.shape[0], 1, 4), rot_t.dtype), rot_t[:, :1]], 2)  # (B, 1, 7)
    local = jnp.einsum("mk,bck->bcm", rows, jnp.concatenate([to_local, to_nx], 1))  # (B, 4, M)
    lx, ly, lz, n_x = local[:, 0], local[:, 1], local[:, 2], local[:, 3]
    along = surface.valid & (lz >= gripper.tip_extent - gripper.finger_length) & (lz <= gripper.tip_extent)

    def pad_sweep(offset, sign, travel):
        """One finger's pad moved by ``offset`` along y: found, cos, index (B,)."""
        in_pad = along & (jnp.abs(ly - offset) <= 0.5 * gripper.finger_width + margin)
        reach = in_pad & (travel >= 0) & (travel <= widths[:, None])
        first = jnp.min(jnp.where(reach, travel, jnp.inf), axis=1)
        patch = reach & (travel <= first[:, None] + depth)
        # Inward normal -n against the closing direction -sign·x̂: cos = sign · n_x.
        hit = jnp.isfinite(first)
        facing = jnp.where(patch, sign * n_x, -2.0)
        return hit, jnp.where(hit, jnp.max(facing, axis=1), -1.0), jnp.where(hit, jnp.argmax(facing, axis=1), 0)

    found, cos, index = [], [], []
    for sign in (-1.0, 1.0):
        # Travel of the finger at x = sign·width/2 to each sample, towards the other finger.
        travel = 0.5 * widths[:, None] - sign * lx
        hit, c, i = pad_sweep(0.0, sign, travel)
        if not (isinstance(shift, (int, float)) and shift == 0):  # an array shift always sweeps
            c = jnp.minimum(c, jnp.minimum(pad_sweep(shift, sign, travel)[1], pad_sweep(-shift, sign, travel)[1]))
        found.append(hit)
        cos.append(c)
        index.append(i)
    boxes = jax.vmap(lambda w: gripper_boxes(gripper, w))(widths)  # lo, hi: (B, 3 boxes, 3 axes)
    pierced = jnp.zeros(lx.shape, bool)
    for b in range(3):
        inside = surface.valid
        for axis, coord in enumerate((lx, ly, lz)):
            lo, hi = boxes.lo[:, b, axis, None] + inset, boxes.hi[:, b, axis, None] - inset
            inside = inside & (coord > lo) & (coord < hi)
        pierced = pierced | inside
    return jnp.stack(found, 1), jnp.stack(cos, 1), jnp.stack(index, 1), jnp.any(pierced, axis=1)


class ScanContacts(NamedTuple):
    """Both fingers' contacts of P grasps on a :class:`ContactSurface` (:func:`scan_contacts`).

    term:    (P,) the friction-cone log-weight term (:func:`scan_contact_term`), less
             ``GraspConfig.scan_collision_weight`` for a pierced grasp.
    index:   (P, 2) each finger's contact sample (0 where it meets nothing).
    found:   (P, 2) whether the finger meets the surface at all.
    pierced: (P,) whether the scan passes through the gripper: a valid sample inside a finger
             or the palm, deeper than ``GraspConfig.scan_collision_inset`` from its faces.
    """

    term: Float[Array, "P"]
    index: Int[Array, "P 2"]
    found: Bool[Array, "P 2"]
    pierced: Bool[Array, "P"]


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
        found, cos, index, pierced = jax.lax.map(
            lambda a: _block_contacts(surface, a[0], a[1], config.gripper, config.scan_contact_depth,
                                      config.scan_pad_margin, config.scan_shift, config.scan_collision_inset),
            (poses_b.reshape(blocks, _BLOCK, 4, 4), widths_b.reshape(blocks, _BLOCK)),
        )  # a finger that meets nothing has cos = -1, the worst angle
        found, cos, index = (a.reshape(-1, 2)[:n] for a in (found, cos, index))
        pierced = pierced.reshape(-1)[:n]
        limit = jnp.cos(jnp.maximum(jnp.arctan(config.friction) - config.scan_cone_margin, 0.0))
        term = -config.scan_contact_weight * jnp.sum(jnp.maximum(limit - cos, 0.0), axis=1) / config.align_temperature
        term = term - jnp.where(pierced, config.scan_collision_weight, 0.0)
        if surface.cavity is not None:  # a pad pressed into a hollow touches with its corners
            term = term + scan_cavity_term(surface, index, found, config)
        return ScanContacts(term, index, found, pierced)

    def none():
        return ScanContacts(jnp.zeros((n,), poses.dtype), jnp.zeros((n, 2), jnp.int32), jnp.zeros((n, 2), bool),
                            jnp.zeros((n,), bool))

    # A refused registration (no valid sample) skips the work (under vmap both sides run).
    return jax.lax.cond(jnp.any(surface.valid), sweep, none)


def scan_contact_term(
    surface: ContactSurface, poses: Float[Array, "P 4 4"], widths: Float[Array, "P"], config: GraspConfig
) -> Float[Array, "P"]:
    """Log-weight term per grasp, ``-w Σ_fingers max(0, cos(atan(μ) - m) - cos θ_f) / align_temperature``
    with w = ``config.scan_contact_weight``, μ = ``config.friction`` and m =
    ``config.scan_cone_margin``, each pad widened by ``config.scan_pad_margin`` and ``θ_f`` the
    worst angle of finger f's pad as planned and moved by ``±config.scan_shift`` across its
    width, less ``config.scan_collision_weight`` where the scan passes through the gripper
    (``ScanContacts.pierced``); 0 for every grasp when ``surface`` has no valid sample."""
    return scan_contacts(surface, poses, widths, config).term


def scan_cavity_term(surface: ContactSurface, index: Int[Array, "P 2"], found: Bool[Array, "P 2"],
                     config: GraspConfig) -> Float[Array, "P"]:
    """Log-weight term per grasp for pads pressed into hollows of the scan:
    ``w Σ_fingers (cos θ_f − 1) / align_temperature`` with ``sin θ_f = min(1, finger_width /
    L_f)``, ``L_f`` the :func:`cavity_widths` at finger f's contact sample and w =
    ``config.scan_cavity_weight``; 0 for a finger that meets nothing or faces the open.

    The field's ``cavity_weight`` charges the near contact, which the camera sees; the far pad
    of a pinch on a mug's wall lands on the inner wall, which it does not. A flat pad there
    touches with its corners, whose normals are off the closing axis by about θ (21.7° for a
    2 cm pad in the blue mug's 54 mm, at the edge of a 21.8° cone) and turn by about 2° per
    millimetre the pad sits off the wall's middle: the friction-cone term reads the corner's
    angle from samples a few millimetres apart and a fit good to a few millimetres."""
    width = jnp.where(found, surface.cavity[index], jnp.inf)
    sin = jnp.minimum(config.gripper.finger_width / width, 1.0)
    return config.scan_cavity_weight * jnp.sum(jnp.sqrt(1.0 - sin**2) - 1.0, axis=1) / config.align_temperature


def scan_part_term(
    surface: ContactSurface, contacts: ScanContacts, part: Int[Array, ""], config: GraspConfig
) -> Float[Array, "P"]:
    """Log-weight term per grasp: whether both fingers touch ``part`` on the scan,
    ``w/2 Σ_fingers clip((log p_f − log p_hi) / (log p_hi − log p_lo), −1, 0)`` with ``p_f`` the
    part's probability at finger f's contact sample, ``p_hi`` / ``p_lo`` the largest / smallest
    over the valid samples and w = ``config.contact_part_weight``; a finger that meets nothing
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
    scaled = jnp.where(contacts.found, (log_p[contacts.index] - hi) / jnp.maximum(spread, 1e-6), -1.0)
    term = 0.5 * config.contact_part_weight * jnp.sum(jnp.clip(scaled, -1.0, 0.0), axis=1)
    return jnp.where(spread > 1e-6, term, 0.0)
