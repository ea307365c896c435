"""Grasp particles: both routines' particles mixed, normalised, and the best k (paper section 6).

A grasp is a 4×4 pose (gripper → camera, the frame of :mod:`~vimex_jax.grasp.gripper`), an opening width, a
log-weight, the routine that proposed it and the part it targets.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from vimex_jax.grasp.affordance import best_indices, normalize_log_weights
from vimex_jax.grasp.terms import GraspSample

VISIBLE = 0
OCCLUDED = 1
CARRIED = 2  # the registered scan's own candidates (grasp.carried)


class GraspParticles(NamedTuple):
    """Every grasp particle of both routines, mixed and normalised (section 6).

    pose:       (P, 4, 4) gripper → camera.
    width:      (P,) opening, metres.
    contact:    (P, 3) sampled surface point, metres.
    log_weight: (P,) normalised log-weights; ``-inf`` marks violated constraints; all ``-inf``
                when no grasp is admissible (never NaN).
    routine:    (P,) int32, ``VISIBLE`` (0), ``OCCLUDED`` (1) or ``CARRIED`` (2: the
                registered scan's own grasps, :mod:`vimex_jax.grasp.carried`).
    part:       (P,) int32, the targeted part.
    best:       (K,) indices into P sorted by weight, heaviest first.
    """

    pose: Float[Array, "P 4 4"]
    width: Float[Array, "P"]
    contact: Float[Array, "P 3"]
    log_weight: Float[Array, "P"]
    routine: Int[Array, "P"]
    part: Int[Array, "P"]
    best: Int[Array, "K"]

    @property
    def any_feasible(self) -> Bool[Array, ""]:
        """Whether at least one particle has non-zero weight."""
        return jnp.any(jnp.isfinite(self.log_weight))


def mix(
    sets: dict[int, tuple[GraspSample, Float[Array, "Pr"]]],
    part: Int[Array, ""],
    top_k: int,
) -> GraspParticles:
    """Concatenate per-routine particles ``{routine: (samples, unnormalised log-weights)}`` and
    normalise them jointly (section 6: "the two particle filters ... are then mixed").

    The routines' shares of the particles are fixed by the config; weights are normalised over
    the union, so a routine whose particles satisfy the loss better carries more of the mass.
    A routine with no admissible particle contributes only ``-inf``; all ``-inf`` stays ``-inf``.
    """
    pieces = [(routine, s, w) for routine, (s, w) in sorted(sets.items()) if w.shape[0] > 0]
    pose = jnp.concatenate([s.pose for _, s, _ in pieces])
    width = jnp.concatenate([s.width for _, s, _ in pieces])
    contact = jnp.concatenate([s.contact for _, s, _ in pieces])
    logw = normalize_log_weights(jnp.concatenate([w for _, _, w in pieces]))
    routine = jnp.concatenate([jnp.full(w.shape, r, jnp.int32) for r, _, w in pieces])
    part_ids = jnp.full(logw.shape, part, jnp.int32)
    return GraspParticles(pose, width, contact, logw, routine, part_ids, best_indices(logw, top_k))
