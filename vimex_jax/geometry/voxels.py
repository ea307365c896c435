"""Fixed-count voxel grids over an object's box, and O(1) box sums (paper sections 5.2, 6).

A grid has a static shape (X, Y, Z) and a traced origin and voxel size, so every object of a
scene — and every scene — uses the same compiled code. Voxel states follow section 5.2:
``SURFACE`` (takes the scene descriptor), ``OCCLUDED`` (behind the observed surface) and
``NULL`` (in front of it, outside the object mask, or without depth).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int8

from vimex_jax.errors import InputError
from vimex_jax.geometry import camera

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


@dataclasses.dataclass(frozen=True)
class VoxelConfig:
    """How an object's box becomes a voxel grid (paper section 5.2).

    shape:           (X, Y, Z) voxel counts; static (fixes every array shape).
    depth_tolerance: metres; a voxel centre within this of the observed depth is on the surface.
                     ``None`` uses half the voxel's z extent, so every ray through the box has a
                     surface voxel however the box is sized.
    margin:          metres added to the tight box of the visible points on every side.
    depth_margin:    metres added behind the visible surface (+z) for the occluded back.
    """

    shape: tuple[int, int, int] = (32, 32, 32)
    depth_tolerance: float | None = None
    margin: float = 0.01
    depth_margin: float = 0.10

    def __post_init__(self):
        if len(self.shape) != 3 or any(int(n) != n or n < 1 for n in self.shape):
            raise InputError(f"VoxelConfig.shape must be three positive integers, got {self.shape}")
        object.__setattr__(self, "shape", tuple(int(n) for n in self.shape))
        if self.depth_tolerance is not None and not self.depth_tolerance > 0:
            raise InputError(f"VoxelConfig.depth_tolerance must be positive metres, got {self.depth_tolerance}")
        if self.margin < 0 or self.depth_margin < 0:
            raise InputError(
                f"VoxelConfig margins must be >= 0 metres, got margin={self.margin}, "
                f"depth_margin={self.depth_margin}"
            )

    def tolerance(self, grid: VoxelGrid) -> Float[Array, ""]:
        """The depth tolerance in metres for ``grid``."""
        if self.depth_tolerance is None:
            return 0.5 * grid.voxel_size[2]
        return jnp.asarray(self.depth_tolerance, grid.voxel_size.dtype)


def make_grid(box_min: Float[Array, "3"], box_max: Float[Array, "3"], shape: tuple[int, int, int]) -> VoxelGrid:
    """The grid of ``shape`` voxels exactly filling ``[box_min, box_max]`` (metres).

    A degenerate axis (``box_max <= box_min``) gets 1 µm voxels instead of zero-size ones.
    """
    box_min = jnp.asarray(box_min, jnp.float32)
    size = (jnp.asarray(box_max, jnp.float32) - box_min) / jnp.asarray(shape, jnp.float32)
    return VoxelGrid(box_min, jnp.maximum(size, 1e-6))


class VoxelView(NamedTuple):
    """Where each voxel centre lands in the image.

    uv:      (X, Y, Z, 2) OpenCV pixel coordinates of the projected centre.
    z:       (X, Y, Z) depth of the centre (metres).
    depth:   (X, Y, Z) observed depth at the nearest pixel (NaN or 0 when missing/outside).
    row, col: (X, Y, Z) nearest pixel, clipped into the image.
    in_mask: (X, Y, Z) the centre is in front of the camera, inside the image and the mask, and
             that pixel has valid depth.
    """

    uv: Float[Array, "X Y Z 2"]
    z: Float[Array, "X Y Z"]
    depth: Float[Array, "X Y Z"]
    row: Array
    col: Array
    in_mask: Bool[Array, "X Y Z"]


def view_voxels(
    grid: VoxelGrid,
    shape: tuple[int, int, int],
    depth: Float[Array, "H W"],
    mask: Bool[Array, "H W"],
    intr: camera.CameraIntrinsics,
) -> VoxelView:
    """Project every voxel centre of ``grid`` into the (H, W) ``depth`` image seen through
    ``intr`` and look up depth and ``mask`` at the nearest pixel."""
    uv, z = camera.project(intr, voxel_centers(grid, shape))
    row, col, inside = camera.pixel_index(intr, uv)
    d = depth[row, col]
    ok = inside & (z > 0) & mask[row, col] & camera.depth_valid(d)
    return VoxelView(uv, z, d, row, col, ok)


def classify_voxels(
    grid: VoxelGrid,
    shape: tuple[int, int, int],
    depth: Float[Array, "H W"],
    mask: Bool[Array, "H W"],
    intr: camera.CameraIntrinsics,
    tol: Float[Array, ""] | float,
) -> Int8[Array, "X Y Z"]:
    """Section 5.2 voxel states by projecting each centre into the RGB-D image.

    SURFACE: inside the mask with valid depth and ``|z - depth| <= tol``; OCCLUDED: inside the
    mask and ``z > depth + tol``; NULL otherwise (in front of the surface, outside the mask or the
    image, behind the camera, or no depth: 0 and NaN both count as missing). ``tol`` in metres.
    """
    return voxel_states(view_voxels(grid, shape, depth, mask, intr), tol)


def voxel_states(view: VoxelView, tol: Float[Array, ""] | float) -> Int8[Array, "X Y Z"]:
    """The states of :func:`classify_voxels` from an existing :class:`VoxelView`."""
    d = jnp.where(view.in_mask, view.depth, 0.0)
    surface = view.in_mask & (jnp.abs(view.z - d) <= tol)
    occluded = view.in_mask & (view.z > d + tol)
    state = jnp.where(surface, SURFACE, jnp.where(occluded, OCCLUDED, NULL))
    return state.astype(jnp.int8)
