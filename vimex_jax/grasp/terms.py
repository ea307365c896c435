"""What both grasp routines and the scan contacts share: the scene, one particle, shared terms.

The modules of ``vimex_jax.grasp`` import this one and :mod:`~vimex_jax.grasp.config`, never
each other in a circle: ``terms`` ← ``contacts``, ``visible`` ← ``occluded``, ``carried``, ``particles``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from vimex_jax.grasp.config import GraspConfig

# Part probabilities below this count as this, so logs stay finite.
PROB_FLOOR = 1e-6


class ContactSurface(NamedTuple):
    """Surface samples of the registered object, camera frame.

    points:    (M, 3) metres.
    normals:   (M, 3) outward unit normals.
    valid:     (M,) False for padding; all False when there is no registered surface (the terms
               are then 0 for every grasp).
    part_prob: optional (N, M) ``p[A = A_n]`` of each sample: the parts the task's photos gave
               the scan (``TaskDescription.set_shape``), which move with the fit to an instance
               painted otherwise. With them each finger's contact says which part it touches
               (:func:`~vimex_jax.grasp.contacts.scan_part_term`); None: no part term.
    center:    optional (3,) the object's centre of mass, metres, the solid the samples bound at
               uniform density (:func:`~vimex_jax.grasp.contacts.solid_center`); with it gravity's
               lever about a grasp's closing axis is weighed
               (:func:`~vimex_jax.grasp.contacts.lever_term`); None: no lever term.
    """

    points: Float[Array, "M 3"]
    normals: Float[Array, "M 3"]
    valid: Bool[Array, "M"]
    part_prob: Float[Array, "N M"] | None = None
    center: Float[Array, "3"] | None = None


class SceneCollision(NamedTuple):
    """What of the scene outside the object the gripper must not touch.

    points:  (S, 3) observed points (e.g. the table around the object), metres, camera frame,
             padded; valid: (S,) which rows are real points.
    support: optional (4,) plane ``(n, offset)`` the object stands on, ``n · x + offset`` the
             height above it with the camera on the positive side (``proposals.Plane``). Every
             gripper point must stay ``GraspConfig.support_clearance`` above it,
             including under the object, where the camera sees no table points. None: no plane
             test; a zero normal with a positive offset is a plane nothing is below.
    surface: optional :class:`ContactSurface`, the object's registered scan; both fingers'
             contacts on it are weighed (``GraspConfig.scan``). None: no scan term.
    """

    points: Float[Array, "S 3"]
    valid: Bool[Array, "S"]
    support: Float[Array, "4"] | None = None
    surface: ContactSurface | None = None


class GraspContext(NamedTuple):
    """What a grasp log-density reads besides the field: the scene, the targeted part index and
    the config (a pytree, so its traced numbers do not recompile)."""

    scene: SceneCollision
    part: Int[Array, ""]
    config: GraspConfig


class GraspSample(NamedTuple):
    """One grasp particle's decision variables.

    pose:    (4, 4) gripper → camera.
    width:   () opening, metres.
    contact: (3,) the sampled surface point (visible: the contact x_c; occluded: the surface
             point the approach passes through).
    """

    pose: Float[Array, "4 4"]
    width: Float[Array, ""]
    contact: Float[Array, "3"]


def below_support(scene: SceneCollision, points: Float[Array, "3 P"], clearance) -> Bool[Array, ""]:
    """Whether any of the axis-major camera-frame ``points`` lies less than ``clearance`` above
    ``scene.support`` (False without a plane)."""
    if scene.support is None:
        return jnp.bool_(False)
    n, offset = scene.support[:3], scene.support[3]
    height = n[0] * points[0] + n[1] * points[1] + n[2] * points[2] + offset
    return jnp.any(height < clearance)


def log_spread(prob: Array, where: Bool[Array, "..."]) -> tuple[Array, Float[Array, ""], Float[Array, ""]]:
    """``log p`` (floored at ``PROB_FLOOR``), and over the ``where`` entries its largest value
    ``log p_hi`` and its spread ``log p_hi − log p_lo`` (negative when none is selected): the
    normalisation of the part terms (``visible.part_term``, ``contacts.scan_part_term``)."""
    log_p = jnp.log(jnp.maximum(prob, PROB_FLOOR))
    hi = jnp.max(jnp.where(where, log_p, jnp.log(PROB_FLOOR)))
    lo = jnp.min(jnp.where(where, log_p, 0.0))
    return log_p, hi, hi - lo
