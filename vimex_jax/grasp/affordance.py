"""Affordances as a sampler plus a log-density, run as a weighted particle set (paper 5.4, A.4).

A task is written as two pure functions over one particle:

* ``sample(key, field, context) -> x``: a Monte-Carlo proposal for the decision variables ``x``
  (any pytree of arrays: 3D points, poses, widths ...), task-specific as section 5.4 says;
* ``log_density(field, context, x) -> ()``: ``-ℓ(x)`` plus the log part and metadata
  probabilities of the events the task asks for. A violated constraint returns ``-inf``.

:func:`run_affordance` draws ``num_particles`` samples with ``jax.vmap``, weighs them, and
normalises the weights (a particle filter in the sense of Thrun, 2002). The grasp routines of
``vimex_jax.grasp.visible`` and ``.occluded`` are instances; ``examples/jam_spreading.py`` is the
A.4.2 example written this way.

The field helpers below (:func:`state_at`, :func:`part_prob_at`, :func:`surface_point` ...) are
what a new task needs to read an :class:`~vimex_jax.fields.ObjectField` at a 3D point.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from vimex_jax.errors import InputError
from vimex_jax.fields import ObjectField
from vimex_jax.geometry import voxels

NEG_INF = -jnp.inf


# --------------------------------------------------------------------------- field reads


def voxel_index(field: ObjectField, x: Float[Array, "3"]) -> tuple[Int[Array, "3"], Bool[Array, ""]]:
    """Index of the voxel containing ``x`` (metres, camera frame), clipped into the grid, and
    whether ``x`` lies inside the grid at all."""
    shape = jnp.asarray(field.state.shape)
    rel = (x - field.grid.origin) / field.grid.voxel_size
    idx = jnp.floor(rel).astype(jnp.int32)
    inside = jnp.all((idx >= 0) & (idx < shape))
    return jnp.clip(idx, 0, shape - 1), inside


def flat_voxel_index(field: ObjectField, points: Float[Array, "3 P"]) -> tuple[Int[Array, "P"], Bool[Array, "P"]]:
    """Row-major flat index of the voxel containing each of the axis-major ``points`` (3, P),
    clipped into the grid (the clipped index of :func:`voxel_index`), and whether the point
    lies inside the grid.

    One index per point lets a caller read several per-voxel tables with one ``take`` each
    instead of three-coordinate gathers per point (the grasp weights read 654 points each);
    the axis-major layout keeps the arithmetic on (P,) rows.
    """
    dims = field.state.shape
    idx, inside = [], True
    for a in range(3):
        i = jnp.floor((points[a] - field.grid.origin[a]) / field.grid.voxel_size[a]).astype(jnp.int32)
        inside = inside & (i >= 0) & (i < dims[a])
        idx.append(jnp.clip(i, 0, dims[a] - 1))
    return (idx[0] * dims[1] + idx[1]) * dims[2] + idx[2], inside


def states_at(field: ObjectField, points: Float[Array, "3 P"]) -> Int[Array, "P"]:
    """:func:`state_at` for axis-major ``points`` (3, P), one flat gather; NULL outside."""
    flat, inside = flat_voxel_index(field, points)
    states = jnp.take(field.state.reshape(-1), flat, mode="clip").astype(jnp.int32)
    return jnp.where(inside, states, voxels.NULL)


def blur(f: Float[Array, "X Y Z"]) -> Float[Array, "X Y Z"]:
    """Separable [1, 2, 1] / 4 smoothing along each axis, edges replicated."""
    for axis in range(3):
        pad = [(0, 0)] * 3
        pad[axis] = (1, 1)
        g = jnp.pad(f, pad, mode="edge")
        n = f.shape[axis]
        lo = jax.lax.slice_in_dim(g, 0, n, axis=axis)
        mid = jax.lax.slice_in_dim(g, 1, n + 1, axis=axis)
        hi = jax.lax.slice_in_dim(g, 2, n + 2, axis=axis)
        f = 0.25 * lo + 0.5 * mid + 0.25 * hi
    return f


def occupied_along(field: ObjectField, points: Float[Array, "3 P"]) -> tuple[Int[Array, "P"], Bool[Array, "P"]]:
    """The clipped flat voxel index of each axis-major point (:func:`flat_voxel_index`) and
    whether the point lies in the object's occupied region (a SURFACE or OCCLUDED voxel;
    never outside the grid): what the grasp weights march along lines through the object."""
    flat, inside = flat_voxel_index(field, points)
    state = jnp.take(field.state.reshape(-1), flat, mode="clip")
    return flat, inside & ((state == voxels.SURFACE) | (state == voxels.OCCLUDED))


def state_at(field: ObjectField, x: Float[Array, "3"]) -> Int[Array, ""]:
    """Voxel state (``voxels.NULL`` / ``SURFACE`` / ``OCCLUDED``) at ``x``; NULL outside the grid."""
    idx, inside = voxel_index(field, x)
    return jnp.where(inside, field.state[idx[0], idx[1], idx[2]].astype(jnp.int32), voxels.NULL)


def part_prob_at(field: ObjectField, part: Int[Array, ""] | int, x: Float[Array, "3"]) -> Float[Array, ""]:
    """``p[A(x) = A_part]`` at the voxel of ``x`` (section 5.2); 0 outside the grid."""
    idx, inside = voxel_index(field, x)
    return jnp.where(inside, field.part_prob[part, idx[0], idx[1], idx[2]], 0.0)


def normal_at(field: ObjectField, x: Float[Array, "3"]) -> Float[Array, "3"]:
    """Outward unit normal stored at the voxel of ``x``; zero off the surface or outside."""
    idx, inside = voxel_index(field, x)
    return jnp.where(inside, field.normals[idx[0], idx[1], idx[2]], 0.0)


def metadata_at(field: ObjectField, x: Float[Array, "3"]) -> Float[Array, "R"]:
    """Expected metadata (section 5.3) at the voxel of ``x``; zero off the surface or outside."""
    idx, inside = voxel_index(field, x)
    return jnp.where(inside, field.metadata[idx[0], idx[1], idx[2]], 0.0)


def antipodal_modes(
    meta: Float[Array, "R"], facing: Bool[Array, ""] | None = None
) -> tuple[Float[Array, "M"], Float[Array, "M"]]:
    """The antipodal-distance modes in one voxel's expected metadata: probabilities (M,) and
    mean distances (M,).

    Metadata laid out as :func:`vimex_jax.memory.antipodal_metadata` (``R = 1 + 2M`` columns,
    M even: the first half of the modes from records facing free space, the second from
    records facing the object) gives its M modes; with ``facing`` only that side's modes are
    kept and renormalised, unless that side has none. Plain metadata (any other width) is one
    mode of probability 1 at ``meta[0]``. A voxel without records (all zero, e.g. off the
    surface) has the single mode 0 with probability 1, as the plain field reads 0 there.
    """
    width = meta.shape[-1]
    if width >= 5 and width % 4 == 1:
        m = (width - 1) // 2
        prob = meta[1 : 1 + m]
        mean = jnp.where(prob > 1e-6, meta[1 + m :] / jnp.maximum(prob, 1e-12), 0.0)
        prob = jnp.where(prob > 1e-6, prob, 0.0)
        if facing is not None:
            side = (jnp.arange(m) >= m // 2) == facing
            kept = jnp.where(side, prob, 0.0)
            total = jnp.sum(kept)
            prob = jnp.where(total > 1e-6, kept / jnp.maximum(total, 1e-12), prob)
        empty = ~jnp.any(prob > 0)
        prob = jnp.where(empty, jnp.arange(m) == 0, prob).astype(meta.dtype)
        return prob, mean
    return jnp.ones((1,), meta.dtype), meta[:1]


def part_mass(
    field: ObjectField, part: Int[Array, ""] | int, center: Float[Array, "3"], half_extent: Float[Array, ""] | float
) -> Float[Array, ""]:
    """Mean of ``p[A(x) = A_part]`` over the cube ``center ± half_extent`` (metres), in [0, 1].

    This is ``∫_V p dx / |V|`` of section 6 from the summed-area table (O(1)); dividing by the
    cube's volume makes it independent of the box size. Voxels outside the grid count as 0.
    """
    half = jnp.broadcast_to(jnp.asarray(half_extent, jnp.float32), (3,))
    mass = voxels.box_sum(field.part_sat[part], field.grid, center, half)
    return mass / jnp.prod(2.0 * half)


def sample_state_point(
    key: PRNGKeyArray, field: ObjectField, state: int = voxels.SURFACE
) -> Float[Array, "3"]:
    """A point drawn uniformly from the voxels in ``state`` (uniform voxel, uniform inside it).

    Inverse-CDF sampling: the running count of matching voxels depends on the field only, so
    under ``vmap`` over keys it is computed once and each particle costs one binary search
    (a categorical over all voxels would draw X·Y·Z Gumbel numbers per particle). With no such
    voxel the point is arbitrary (a voxel of another state); callers check ``state_at`` in their
    log-density, which then gives ``-inf``.
    """
    k_cat, k_jit = jax.random.split(key)
    shape = field.state.shape
    # float32 counts are exact up to 2^24 voxels, far beyond any grid used here.
    cdf = jnp.cumsum((field.state.reshape(-1) == state).astype(jnp.float32))
    u = jax.random.uniform(k_cat, ()) * cdf[-1]
    flat = jnp.minimum(jnp.searchsorted(cdf, u, side="right"), cdf.shape[0] - 1)
    idx = jnp.stack(jnp.unravel_index(flat, shape)).astype(jnp.float32)
    jitter = jax.random.uniform(k_jit, (3,))
    return field.grid.origin + (idx + jitter) * field.grid.voxel_size


# --------------------------------------------------------------------------- particle sets


def normalize_log_weights(log_weight: Float[Array, "P"]) -> Float[Array, "P"]:
    """Log-softmax that stays finite-or-``-inf``: all ``-inf`` in gives all ``-inf`` out, not NaN.

    NaN entries (a user's log-density dividing 0 by 0) count as ``-inf``.
    """
    log_weight = jnp.where(jnp.isnan(log_weight), NEG_INF, log_weight)
    top = jnp.max(log_weight)
    ok = jnp.isfinite(top)
    shift = jnp.where(ok, top, 0.0)
    lse = shift + jnp.log(jnp.sum(jnp.exp(log_weight - shift)))
    return jnp.where(ok, log_weight - jnp.where(ok, lse, 0.0), NEG_INF)


def best_indices(log_weight: Float[Array, "P"], k: int) -> Int[Array, "K"]:
    """Indices of the ``k`` heaviest particles, heaviest first (ties: lower index first)."""
    if not 1 <= k <= log_weight.shape[0]:
        raise InputError(f"top_k must be in [1, {log_weight.shape[0]}] (the particle count), got {k}")
    return jax.lax.top_k(log_weight, k)[1]


class ParticleSet(NamedTuple):
    """A weighted particle set.

    particles:  the decision-variable pytree with a leading particle axis P.
    log_weight: (P,) normalised log-weights (``logsumexp == 0`` unless every particle is
                ``-inf``, then all ``-inf``).
    best:       (K,) indices into P, heaviest first.
    """

    particles: Any
    log_weight: Float[Array, "P"]
    best: Int[Array, "K"]


@dataclasses.dataclass(frozen=True)
class Affordance:
    """A task as a proposal and a log-density over one particle (paper sections 5.4, A.4.2).

    sample:      ``(key, field, context) -> x`` with ``x`` a pytree of fixed-shape arrays.
    log_density: ``(field, context, x) -> ()``; ``-inf`` for violated constraints. NaN is read as
                 ``-inf``. The field's ``valid`` flag is applied by :func:`run_affordance`.
    name:        for messages and benchmark tables.

    Both functions are closed over nothing traced: hyperparameters travel in ``context`` (a
    pytree), so changing a temperature does not recompile.
    """

    sample: Callable[[PRNGKeyArray, ObjectField, Any], Any]
    log_density: Callable[[ObjectField, Any, Any], Float[Array, ""]]
    name: str = "affordance"


def weigh(aff: Affordance, field: ObjectField, context: Any, particles: Any) -> Float[Array, "P"]:
    """Unnormalised log-weights of ``particles`` (leading axis P): ``log_density`` vmapped, with
    NaN read as ``-inf`` and every weight ``-inf`` when ``field.valid`` is False."""
    logw = jax.vmap(aff.log_density, in_axes=(None, None, 0))(field, context, particles)
    logw = jnp.where(jnp.isnan(logw), NEG_INF, logw)
    return jnp.where(field.valid, logw, NEG_INF)


def draw(aff: Affordance, field: ObjectField, context: Any, key: PRNGKeyArray, num_particles: int) -> Any:
    """``num_particles`` proposals from ``aff.sample``, one key each (vmapped)."""
    keys = jax.random.split(key, num_particles)
    return jax.vmap(aff.sample, in_axes=(0, None, None))(keys, field, context)


def check_field(field: ObjectField, name: str = "field") -> None:
    """Raise InputError unless ``field``'s arrays have mutually consistent shapes
    (state (X, Y, Z); normals (X, Y, Z, 3); part_prob (N, X, Y, Z); part_sat (N, X+1, Y+1, Z+1);
    metadata (X, Y, Z, R); grid origin and voxel_size (3,); valid ())."""
    if not isinstance(field, ObjectField):
        raise InputError(f"{name} must be a vimex_jax.fields.ObjectField, got {type(field).__name__}")
    state = jnp.shape(field.state)
    if len(state) != 3:
        raise InputError(f"{name}.state must be (X, Y, Z), got shape {state}")
    n_parts = jnp.shape(field.part_prob)[0] if jnp.ndim(field.part_prob) == 4 else None
    expected = {
        "normals": (*state, 3),
        "part_prob": (n_parts, *state),
        "part_sat": (n_parts, *(s + 1 for s in state)),
        "grid.origin": (3,),
        "grid.voxel_size": (3,),
        "valid": (),
    }
    actual = {
        "normals": jnp.shape(field.normals),
        "part_prob": jnp.shape(field.part_prob),
        "part_sat": jnp.shape(field.part_sat),
        "grid.origin": jnp.shape(field.grid.origin),
        "grid.voxel_size": jnp.shape(field.grid.voxel_size),
        "valid": jnp.shape(field.valid),
    }
    for key, want in expected.items():
        if n_parts is None and key.startswith("part"):
            raise InputError(f"{name}.part_prob must be (N, X, Y, Z), got shape {jnp.shape(field.part_prob)}")
        if actual[key] != want:
            raise InputError(f"{name}.{key} must have shape {want} for a {state} grid, got {actual[key]}")
    meta = jnp.shape(field.metadata)
    if len(meta) != 4 or meta[:3] != state:
        raise InputError(f"{name}.metadata must be (X, Y, Z, R) with (X, Y, Z) = {state}, got {meta}")


def run_affordance(
    aff: Affordance,
    field: ObjectField,
    context: Any,
    key: PRNGKeyArray,
    num_particles: int,
    top_k: int = 1,
) -> ParticleSet:
    """Sample, weigh and normalise ``num_particles`` particles of ``aff`` (section 5.4).

    Compiled once per (affordance, particle count, top_k, field shape); a new field or context of
    the same shapes reuses the compilation. Raises InputError for an inconsistent field, a
    non-positive particle count or ``top_k`` outside [1, num_particles]. An object with no
    admissible particle gives all ``-inf`` weights (no NaN).
    """
    check_field(field)
    if int(num_particles) != num_particles or num_particles < 1:
        raise InputError(f"num_particles must be a positive integer, got {num_particles}")
    if int(top_k) != top_k or not 1 <= top_k <= num_particles:
        raise InputError(f"top_k must be an integer in [1, num_particles={num_particles}], got {top_k}")
    return _run(aff, field, context, key, int(num_particles), int(top_k))


@functools.partial(jax.jit, static_argnames=("aff", "num_particles", "top_k"))
def _run(aff, field, context, key, num_particles, top_k):
    particles = draw(aff, field, context, key, num_particles)
    logw = normalize_log_weights(weigh(aff, field, context, particles))
    return ParticleSet(particles, logw, best_indices(logw, top_k))
