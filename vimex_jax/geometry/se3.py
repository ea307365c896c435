"""Thin SE(3) helpers on 4x4 matrices; jaxlie does the group math.

Poses are 4x4 homogeneous matrices ``T_a_b`` mapping points in frame b to frame a (e.g. a
``world_to_camera`` matrix maps world points into the OpenCV camera frame). All functions are
pure JAX, jit-able and broadcast over leading batch axes only where noted.
"""

from __future__ import annotations

import jax.numpy as jnp
import jaxlie
from jaxtyping import Array, Float


def pose(rotation: Float[Array, "3 3"] | jaxlie.SO3, translation: Float[Array, "3"]) -> Float[Array, "4 4"]:
    """The 4x4 pose with rotation ``rotation`` (3x3 matrix or ``jaxlie.SO3``) and ``translation``."""
    rot = rotation if isinstance(rotation, jaxlie.SO3) else jaxlie.SO3.from_matrix(jnp.asarray(rotation))
    return jaxlie.SE3.from_rotation_and_translation(rot, jnp.asarray(translation, rot.wxyz.dtype)).as_matrix()


def inverse(T: Float[Array, "4 4"]) -> Float[Array, "4 4"]:
    """The inverse pose (``T_b_a`` from ``T_a_b``)."""
    return jaxlie.SE3.from_matrix(T).inverse().as_matrix()


def transform_points(T: Float[Array, "4 4"], points: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """``R p + t`` for points of any leading shape."""
    return points @ T[:3, :3].T + T[:3, 3]


def rotation_about_axis(axis: Float[Array, "3"], angle: Float[Array, ""]) -> Float[Array, "3 3"]:
    """Rotation by ``angle`` radians (right hand) about ``axis`` (any non-zero length)."""
    axis = jnp.asarray(axis, jnp.float32)
    unit = axis / jnp.maximum(jnp.linalg.norm(axis), 1e-12)
    return jaxlie.SO3.exp(unit * angle).as_matrix()


def look_at(
    eye: Float[Array, "3"], target: Float[Array, "3"], up: Float[Array, "3"] = (0.0, 0.0, 1.0)
) -> Float[Array, "4 4"]:
    """``camera_to_world`` pose of an OpenCV camera at ``eye`` looking at ``target``.

    Camera z points at the target, x to the right and y down in the image, with world ``up``
    appearing up. ``up`` must not be parallel to the viewing direction (the result is then
    undefined); invert the result for the ``world_to_camera`` matrix.
    """
    eye = jnp.asarray(eye, jnp.float32)
    z = jnp.asarray(target, jnp.float32) - eye
    z = z / jnp.linalg.norm(z)
    x = jnp.cross(z, jnp.asarray(up, jnp.float32))
    x = x / jnp.linalg.norm(x)
    y = jnp.cross(z, x)
    return pose(jnp.stack([x, y, z], axis=1), eye)


def camera_center(world_to_camera: Float[Array, "4 4"]) -> Float[Array, "3"]:
    """Position of the camera in the world frame: ``-R^T t``."""
    return -world_to_camera[:3, :3].T @ world_to_camera[:3, 3]
