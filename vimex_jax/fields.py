"""Part and metadata probability fields over an object's voxel box (paper sections 5.2, 5.3).

:class:`ObjectField` is what the grasp routines read; the functions that build it from an RGB-D
scene follow below.
"""

from __future__ import annotations

from typing import NamedTuple

from jaxtyping import Array, Bool, Float, Int8

from vimex_jax.geometry.voxels import VoxelGrid


class ObjectField(NamedTuple):
    """Everything the affordance routines need about one object, on a fixed (X, Y, Z) grid.

    grid:      the voxel grid (camera frame, metres).
    state:     (X, Y, Z) int8, ``voxels.NULL`` / ``SURFACE`` / ``OCCLUDED``.
    normals:   (X, Y, Z, 3) unit outward surface normals (towards the camera side) at surface
               voxels, zero elsewhere.
    part_prob: (N, X, Y, Z) ``p[A(x) = A_n]`` for the N parts (section 5.2); 0 on null voxels.
    part_sat:  (N, X+1, Y+1, Z+1) summed-area tables of ``part_prob * voxel volume``, so
               ``voxels.box_sum`` gives ``∫_V p dx`` in m³.
    metadata:  (X, Y, Z, R) expected metadata under ``p[R(x) = R_i]`` (section 5.3) on surface
               voxels, 0 elsewhere; for grasping R = 1, the antipodal distance in metres.
    valid:     () whether this slot holds an object (False for padding in the engine).
    """

    grid: VoxelGrid
    state: Int8[Array, "X Y Z"]
    normals: Float[Array, "X Y Z 3"]
    part_prob: Float[Array, "N X Y Z"]
    part_sat: Float[Array, "N X1 Y1 Z1"]
    metadata: Float[Array, "X Y Z R"]
    valid: Bool[Array, ""]
