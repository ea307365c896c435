"""Fixed-count voxel grids over an object's box, and O(1) box sums (paper sections 5.2, 6).

A grid has a static shape (X, Y, Z) and a traced origin and voxel size, so every object of a
scene — and every scene — uses the same compiled code. Voxel states follow section 5.2:
``SURFACE`` (takes the scene descriptor), ``OCCLUDED`` (behind the observed surface) and
``NULL`` (in front of it, outside the object mask, or without depth).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jaxtyping import Array, Float

NULL = 0
SURFACE = 1
OCCLUDED = 2


class VoxelGrid(NamedTuple):
    """An axis-aligned grid in the camera frame.

    origin:     (3,) metres, the minimum corner of the box.
    voxel_size: (3,) metres, edge lengths along x, y, z.
    The shape (X, Y, Z) is carried by the arrays defined on the grid.
    """

    origin: Float[Array, "3"]
    voxel_size: Float[Array, "3"]


def voxel_centers(grid: VoxelGrid, shape: tuple[int, int, int]) -> Float[Array, "X Y Z 3"]:
    """Centres of all voxels, (X, Y, Z, 3) metres."""
    idx = jnp.stack(jnp.meshgrid(*(jnp.arange(n) for n in shape), indexing="ij"), axis=-1)
    return grid.origin + (idx + 0.5) * grid.voxel_size


def summed_area_table(values: Float[Array, "X Y Z"]) -> Float[Array, "X+1 Y+1 Z+1"]:
    """Inclusive 3D prefix sums with a zero border: ``sat[i, j, k] = values[:i, :j, :k].sum()``."""
    sat = jnp.cumsum(jnp.cumsum(jnp.cumsum(values, axis=0), axis=1), axis=2)
    return jnp.pad(sat, ((1, 0), (1, 0), (1, 0)))


def box_sum(
    sat: Float[Array, "X+1 Y+1 Z+1"],
    grid: VoxelGrid,
    center: Float[Array, "3"],
    half_extent: Float[Array, "3"],
) -> Float[Array, ""]:
    """Sum of the values whose voxel centres lie in the box ``center ± half_extent``. O(1).

    Eight reads of the summed-area table; a box outside the grid sums to 0. Vmappable over
    ``center`` (and ``half_extent``).
    """
    shape = jnp.asarray(sat.shape[:3]) - 1
    # voxel i has centre origin + (i + 0.5) * size; it is inside iff lo <= i <= hi.
    lo = jnp.ceil((center - half_extent - grid.origin) / grid.voxel_size - 0.5)
    hi = jnp.floor((center + half_extent - grid.origin) / grid.voxel_size - 0.5)
    lo = jnp.clip(lo, 0, shape).astype(jnp.int32)
    hi1 = jnp.clip(hi + 1, 0, shape).astype(jnp.int32)
    empty = jnp.any(hi1 <= lo)
    x0, y0, z0 = lo
    x1, y1, z1 = hi1
    total = (
        sat[x1, y1, z1]
        - sat[x0, y1, z1]
        - sat[x1, y0, z1]
        - sat[x1, y1, z0]
        + sat[x0, y0, z1]
        + sat[x0, y1, z0]
        + sat[x1, y0, z0]
        - sat[x0, y0, z0]
    )
    return jnp.where(empty, 0.0, total)
