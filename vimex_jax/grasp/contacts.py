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
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from vimex_jax.geometry.register import ShapeModel, place
from vimex_jax.grasp.gripper import GripperConfig
from vimex_jax.grasp.particles import GraspConfig


_BLOCK = 64  # grasps per step of scan_contact_term


class ContactSurface(NamedTuple):
    """Surface samples of the registered object, camera frame.

    points:  (M, 3) metres.
    normals: (M, 3) outward unit normals.
    valid:   (M,) False for padding; all False when there is no registered surface (the term is
             then 0 for every grasp).
    """

    points: Float[Array, "M 3"]
    normals: Float[Array, "M 3"]
    valid: Bool[Array, "M"]


def posed_surface(points, normals, valid, pose, ok, scale=None) -> ContactSurface:
    """The model-frame samples ``points``/``normals`` placed by a registration
    (:func:`~vimex_jax.geometry.register.place`: stretched by ``scale`` along the model's axes
    when given, then moved by the 4×4 ``pose``, model → camera); ``ok`` False (a refused
    registration) leaves no valid sample."""
    placed, turned = place(ShapeModel(points, normals, jnp.zeros(points.shape[:1]), valid), pose, scale)
    return ContactSurface(placed, turned, valid & ok)


def pad_contacts(
    surface: ContactSurface,
    pose: Float[Array, "4 4"],
    width: Float[Array, ""],
    gripper: GripperConfig,
    depth: Float[Array, ""] | float,
) -> tuple[Bool[Array, "2"], Float[Array, "2"]]:
    """Each finger's contact with ``surface`` for one grasp (gripper → camera ``pose``, opening
    ``width``): ``found`` (2,) whether the pad's sweep meets a sample, and ``cos`` (2,) the cosine
    between the finger's closing direction and the inward normal at its contact (-1 where none).
    Finger 0 is the -x finger (closing along +x), finger 1 the +x finger."""
    found, cos = _block_contacts(surface, pose[None], jnp.reshape(width, (1,)), gripper, depth)
    return found[0], cos[0]


def _block_contacts(surface, poses, widths, gripper, depth, margin=0.0):
    """:func:`pad_contacts` of B grasps: found, cos (B, 2)."""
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
    in_pad = (
        surface.valid
        & (jnp.abs(ly) <= 0.5 * gripper.finger_width + margin)
        & (lz >= gripper.tip_extent - gripper.finger_length)
        & (lz <= gripper.tip_extent)
    )
    found, cos = [], []
    for sign in (-1.0, 1.0):
        # Travel of the finger at x = sign·width/2 to each sample, towards the other finger.
        travel = 0.5 * widths[:, None] - sign * lx
        reach = in_pad & (travel >= 0) & (travel <= widths[:, None])
        first = jnp.min(jnp.where(reach, travel, jnp.inf), axis=1)
        patch = reach & (travel <= first[:, None] + depth)
        # Inward normal -n against the closing direction -sign·x̂: cos = sign · n_x.
        hit = jnp.isfinite(first)
        found.append(hit)
        cos.append(jnp.where(hit, jnp.max(jnp.where(patch, sign * n_x, -1.0), axis=1), -1.0))
    return jnp.stack(found, 1), jnp.stack(cos, 1)


def scan_contact_term(
    surface: ContactSurface, poses: Float[Array, "P 4 4"], widths: Float[Array, "P"], config: GraspConfig
) -> Float[Array, "P"]:
    """Log-weight term per grasp, ``-w Σ_fingers max(0, cos(atan(μ) - m) - cos θ_f) / align_temperature``
    with w = ``config.scan_contact_weight``, μ = ``config.friction`` and m =
    ``config.scan_cone_margin``, each pad widened by ``config.scan_pad_margin``; 0 for every grasp
    when ``surface`` has no valid sample."""
    n = poses.shape[0]

    def term():
        blocks = -(-n // _BLOCK)
        pad = blocks * _BLOCK - n
        poses_b = jnp.concatenate([poses, jnp.broadcast_to(jnp.eye(4, dtype=poses.dtype), (pad, 4, 4))])
        widths_b = jnp.concatenate([widths, jnp.zeros((pad,), widths.dtype)])
        # A block of grasps at a time keeps the (grasps, samples) intermediates in cache.
        _, cos = jax.lax.map(
            lambda a: _block_contacts(surface, a[0], a[1], config.gripper, config.scan_contact_depth,
                                      config.scan_pad_margin),
            (poses_b.reshape(blocks, _BLOCK, 4, 4), widths_b.reshape(blocks, _BLOCK)),
        )  # a finger that meets nothing has cos = -1, the worst angle
        cos = cos.reshape(-1, 2)[:n]
        limit = jnp.cos(jnp.maximum(jnp.arctan(config.friction) - config.scan_cone_margin, 0.0))
        return -config.scan_contact_weight * jnp.sum(jnp.maximum(limit - cos, 0.0), axis=1) / config.align_temperature

    # A refused registration (no valid sample) skips the work (under vmap both sides run).
    return jax.lax.cond(jnp.any(surface.valid), term, lambda: jnp.zeros((n,), poses.dtype))
