"""A scanned surface's signed distance on a regular grid, for registration by lookup.

Registering a scan to a view pairs every seen point with the scan's surface many times over
(:mod:`vimex_jax.geometry.register`). A nearest-neighbour search among thousands of samples per
pairing is what such a fit spends its time on; a distance transform of the scan, computed once,
turns each pairing into one lookup (Fitzgibbon 2003, "Robust registration of 2D and 3D point
sets", section 4: LM-ICP on a precomputed distance transform).

:func:`build_field` samples, at every node of a grid over the scan's bounding box plus a margin,
the signed distance to the surface and the outward normal of the closest sample (host side,
NumPy and a k-d tree). :func:`lookup` reads it at any point: each of the 8 surrounding nodes
extrapolates its distance to the point along its own normal, ``d_c + (x − x_c)·n_c`` (exact for
a plane), and the 8 are blended trilinearly. Extrapolating, not interpolating the distances,
keeps a thin wall's two faces apart: nodes on either side of a 2 mm wall carry opposite normals,
and ``view`` lets the lookup keep only the nodes whose surface faces the viewer, which is what
a camera can have seen.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float
from scipy import ndimage
from scipy.spatial import cKDTree

from vimex_jax.errors import InputError

#: The distance of an empty field (metres): far beyond any trim, and finite so blends stay finite.
FAR = 1e3

#: The 8 corners of a grid cell as (8, 3) index offsets.
_CORNERS = np.stack(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij"), -1).reshape(8, 3)


class DistanceField(NamedTuple):
    """A surface's signed distance on a (G, G, G) grid in the surface's own frame (metres).

    origin:   (3,) position of node (0, 0, 0).
    spacing:  (3,) node spacing along x, y, z (the box is covered by G nodes per axis).
    distance: (G, G, G) signed distance of each node to the surface: positive outside (on the
              side the normals point to), negative inside.
    normal:   (G, G, G, 3) outward unit normal of the sample closest to each node.
    """

    origin: Float[Array, "3"]
    spacing: Float[Array, "3"]
    distance: Float[Array, "G G G"]
    normal: Float[Array, "G G G 3"]


def build_field(points, normals, areas, valid, size: int = 48, margin: float = 0.03, neighbours: int = 8) -> DistanceField:
    """The :class:`DistanceField` of the surface samples (host NumPy arrays, a
    :class:`~vimex_jax.geometry.register.ShapeModel`'s fields), ``size`` nodes per axis over
    their bounding box grown by ``margin`` on every side.

    Each sample stands for a disc of its own area about it, in its tangent plane. A node's
    distance is the least distance to the ``neighbours`` nearest samples' discs, signed by the
    side of the nearby discs' planes it lies on (outward normal: positive; :func:`_disc_distance`),
    and farther out by whether the node is walled off from the grid's boundary (inside) or not. Without any valid sample the field is :data:`FAR` everywhere (nothing matches).
    Raises InputError for a size below 2, a negative margin or mismatched inputs.
    """
    size, neighbours = int(size), int(neighbours)
    if size < 2 or neighbours < 1 or not margin >= 0:
        raise InputError(f"build_field needs size >= 2, neighbours >= 1 and margin >= 0, got {size}, {neighbours}, {margin}")
    points, normals = np.asarray(points, np.float64), np.asarray(normals, np.float64)
    areas, valid = np.asarray(areas, np.float64), np.asarray(valid, bool)
    if points.ndim != 2 or points.shape[1] != 3 or normals.shape != points.shape or areas.shape != valid.shape \
            or areas.shape != points.shape[:1]:
        raise InputError(f"build_field needs (M, 3) points and normals and (M,) areas and valid, got "
                         f"{points.shape}, {normals.shape}, {areas.shape}, {valid.shape}")
    if not valid.any():
        return DistanceField(np.zeros(3, np.float32), np.ones(3, np.float32),
                             np.full((size,) * 3, FAR, np.float32), np.zeros((size,) * 3 + (3,), np.float32))
    p, n, a = points[valid], normals[valid], areas[valid]
    lo, hi = p.min(0) - margin, p.max(0) + margin
    spacing = np.maximum(hi - lo, 1e-6) / (size - 1)
    axes = [lo[i] + spacing[i] * np.arange(size) for i in range(3)]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    # Far from the surface an eighth of the samples (each for 8 times the area) measures the
    # distance well enough (it only decides what the fit trims); within ``band`` every
    # sample is searched. The k-d tree query is what the build spends its time on, and a
    # bounded query of the near nodes costs a fraction of an unbounded one of all.
    step = max(1, len(p) // 1024)
    distance, normal = _disc_distance(nodes, p[::step], n[::step], a[::step] * step, min(4, len(p[::step])))
    band = max(2.0 * float(np.max(spacing)), 4.0 * float(np.sqrt(np.median(a))))
    near = np.abs(distance) < band + 2.0 * float(np.sqrt(np.max(a) * step / np.pi))
    if near.any():
        d_near, n_near = _disc_distance(nodes[near], p, n, a, min(neighbours, len(p)))
        distance[near], normal[near] = d_near, n_near
    # Far from a thin wall the discs' vote is a near tie (the outer face and the inner one lie
    # at about the same distance), so far nodes take their sign from where they lie: the band
    # of near nodes walls the inside off from the outside, and the far nodes connected to the
    # grid's boundary are outside.
    far = ~near.reshape((size,) * 3)
    labels, _ = ndimage.label(far)
    rim = np.unique(np.concatenate([labels[[0, -1]].ravel(), labels[:, [0, -1]].ravel(), labels[:, :, [0, -1]].ravel()]))
    outside = np.isin(labels, rim[rim > 0]).reshape(-1)
    distance = np.where(near, distance, np.where(outside, 1.0, -1.0) * np.abs(distance))
    return DistanceField(lo.astype(np.float32), spacing.astype(np.float32),
                         distance.reshape((size,) * 3).astype(np.float32), normal.reshape((size,) * 3 + (3,)).astype(np.float32))


def _disc_distance(nodes, p, n, a, k: int):
    """(signed distance, normal) of every node to the nearest of its ``k`` nearest samples'
    discs (radius √(a/π) in the sample's tangent plane) and that disc's normal.

    The sign is a vote of the ``k`` discs' planes, each weighed by the inverse square of its
    distance: the nearest disc's plane alone misjudges a point beyond a convex edge (level with
    one face, far out beside it), where the other face's discs outvote it; across a thin wall
    the near face's discs are nearer, so they carry the vote."""
    _, idx = cKDTree(p).query(nodes, k=k)
    idx = idx.reshape(len(nodes), k)
    offset = nodes[:, None, :] - p[idx]  # (V, k, 3)
    plane = np.einsum("vkc,vkc->vk", offset, n[idx])
    radius = np.sqrt(a[idx] / np.pi)
    lateral = np.linalg.norm(offset - plane[..., None] * n[idx], axis=-1)
    disc = np.sqrt(plane**2 + np.maximum(lateral - radius, 0.0) ** 2)
    best = np.argmin(disc, axis=1)
    rows = np.arange(len(nodes))
    vote = np.sum(plane / (disc + radius) ** 2, axis=1)
    return np.where(vote < 0, -1.0, 1.0) * disc[rows, best], n[idx[rows, best]]


def lookup(field: DistanceField, points: Float[Array, "N 3"], view: Float[Array, "N 3"] | None = None
           ) -> tuple[Float[Array, "N"], Float[Array, "N 3"], Bool[Array, "N"]]:
    """The field at ``points`` (the field's frame): (distance, unit normal, found).

    Each of the 8 nodes around a point extrapolates its distance along its normal to the point;
    the 8 are blended trilinearly, and so are their normals. ``view``: each point's viewing
    direction (from the camera towards the point, in the field's frame, any length); only
    nodes whose normal faces back along it count (a camera sees the faces turned to it), and
    ``found`` is False where none does (the blend then takes all 8). A point outside the grid
    reads the field at the nearest point of the grid's box plus its distance to the box, so a
    fit drifting off is pulled back, and is not ``found``. Jittable; fixed shapes.
    """
    g = jnp.asarray(field.distance.shape, jnp.float32)
    u = (points - field.origin) / field.spacing
    inside = jnp.all((u >= 0) & (u <= g - 1), axis=1)
    u_box = jnp.clip(u, 0.0, g - 1)
    off = jnp.sum(((u - u_box) * field.spacing) ** 2, axis=1)
    beyond = jnp.where(off > 0, jnp.sqrt(jnp.where(off > 0, off, 1.0)), 0.0)  # no NaN gradient on the grid
    base = jnp.clip(jnp.floor(u_box), 0, g - 2).astype(jnp.int32)
    frac = u_box - base  # (N, 3) in [0, 1]
    idx = base[:, None, :] + jnp.asarray(_CORNERS)[None]  # (N, 8, 3)
    d_c = field.distance[idx[..., 0], idx[..., 1], idx[..., 2]]
    n_c = field.normal[idx[..., 0], idx[..., 1], idx[..., 2]]
    # (x − x_c) in metres: the point's offset from each corner.
    rel = (frac[:, None, :] - jnp.asarray(_CORNERS, jnp.float32)[None]) * field.spacing
    extrapolated = d_c + jnp.sum(rel * n_c, axis=-1)
    w = jnp.prod(jnp.where(jnp.asarray(_CORNERS, bool)[None], frac[:, None, :], 1.0 - frac[:, None, :]), axis=-1)
    found = inside
    if view is not None:
        facing = jnp.sum(n_c * view[:, None, :], axis=-1) < 0.0
        some = jnp.any(facing, axis=1)
        # A facing corner of zero trilinear weight still extrapolates its face to the point.
        w = jnp.where(some[:, None], (w + 1e-6) * facing, w)
        found = found & some
    w = w / jnp.maximum(jnp.sum(w, axis=1, keepdims=True), 1e-12)
    distance = jnp.sum(w * extrapolated, axis=1) + beyond
    normal = jnp.sum(w[..., None] * n_c, axis=1)
    normal = normal / jnp.maximum(jnp.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    return distance, normal, found
