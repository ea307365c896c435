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


def posed_surface(points, normals, valid, pose, ok) -> ContactSurface:
    """The model-frame samples ``points``/``normals`` moved by the 4×4 ``pose`` (model → camera);
    ``ok`` False (a refused registration) leaves no valid sample."""
    rot, trans = pose[:3, :3], pose[:3, 3]
    return ContactSurface(points @ rot.T + trans, normals @ rot.T, valid & ok)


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
    rot, trans = pose[:3, :3], pose[:3, 3]
    local = (surface.points - trans) @ rot  # (M, 3) in the gripper frame
    n_x = surface.normals @ rot[:, 0]  # (M,) normal component along the closing axis
    in_pad = (
        surface.valid
        & (jnp.abs(local[:, 1]) <= 0.5 * gripper.finger_width)
        & (local[:, 2] >= gripper.tip_extent - gripper.finger_length)
        & (local[:, 2] <= gripper.tip_extent)
    )
    sign = jnp.array([-1.0, 1.0])
    # Travel of each finger to each sample: from x = sign·width/2 towards the other finger.
    travel = 0.5 * width - sign[:, None] * local[None, :, 0]  # (2, M)
    reach = in_pad[None] & (travel >= 0) & (travel <= width)
    first = jnp.min(jnp.where(reach, travel, jnp.inf), axis=1)  # (2,)
    found = jnp.isfinite(first)
    patch = reach & (travel <= first[:, None] + depth)
    # Inward normal -n against closing direction -sign·x: cos = sign · n_x.
    cos = jnp.max(jnp.where(patch, sign[:, None] * n_x[None], -1.0), axis=1)
    return found, jnp.where(found, cos, -1.0)


def scan_contact_term(
    surface: ContactSurface, poses: Float[Array, "P 4 4"], widths: Float[Array, "P"], config: GraspConfig
) -> Float[Array, "P"]:
    """Log-weight term per grasp, ``-w Σ_fingers max(0, cos atan(μ) - cos θ_f) / align_temperature``
    with w = ``config.scan_contact_weight`` and μ = ``config.friction``; 0 for every grasp when
    ``surface`` has no valid sample."""
    # A block of grasps at a time keeps the (grasps, fingers, samples) intermediates in cache.
    _, cos = jax.lax.map(
        lambda a: pad_contacts(surface, a[0], a[1], config.gripper, config.scan_contact_depth),
        (poses, widths), batch_size=_BLOCK,
    )  # a finger that meets nothing has cos = -1, the worst angle
    limit = 1.0 / jnp.sqrt(1.0 + jnp.square(config.friction))
    term = -config.scan_contact_weight * jnp.sum(jnp.maximum(limit - cos, 0.0), axis=1) / config.align_temperature
    return jnp.where(jnp.any(surface.valid), term, 0.0)
