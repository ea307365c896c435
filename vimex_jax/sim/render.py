"""CPU RGB-D renderer with per-pixel ground truth, by Open3D ray casting (paper section 7).

One ray per pixel through a pinhole camera (OpenCV frame: x right, y down, z forward). The hit
distance along the un-normalised direction ``((u - cx)/fx, (v - cy)/fy, 1)`` *is* the z-depth.
The hit triangle gives the object id and part id; its face normal gives Lambertian shading plus
ambient (with a cast shadow from one more ray per pixel); the albedo is the part's colour with a
procedural texture evaluated triplanar in the object frame, so the pattern sticks to the object
when it moves. A textured table plane (world z = 0) sits under the objects; rays that miss
everything see a procedural background and get depth 0 (missing).
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np
import open3d as o3d
from jaxtyping import Float, Int, UInt8

from vimex_jax.errors import InputError
from vimex_jax.geometry.se3 import transform_points
from vimex_jax.sim.objects import TEXTURES, PartStyle, SimObject

class Intrinsics(NamedTuple):
    """Pinhole intrinsics in pixels, host-side numbers.

    OpenCV convention as in ``geometry.camera``: pixel (row i, col j) has its centre at
    ``(u, v) = (j, i)``. ``to_camera()`` gives the JAX :class:`geometry.camera.CameraIntrinsics`.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def matrix(self) -> Float[np.ndarray, "3 3"]:
        """The 3×3 camera matrix K."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], np.float64)

    def to_camera(self):
        """The same intrinsics as ``vimex_jax.geometry.camera.CameraIntrinsics``."""
        from vimex_jax.geometry.camera import intrinsics_from

        return intrinsics_from(**self._asdict())


def default_intrinsics(width: int = 640, height: int = 480, focal: float = 600.0) -> Intrinsics:
    """A 640×480 camera with fx = fy = 600 px and the principal point at the image centre."""
    return Intrinsics(focal, focal, (width - 1) / 2, (height - 1) / 2, width, height)


class Light(NamedTuple):
    """A directional light; ``direction`` points from the light into the scene (world frame)."""

    direction: tuple[float, float, float] = (0.3, 0.2, -1.0)
    ambient: float = 0.35
    diffuse: float = 0.75
    shadows: bool = True


class Backdrop(NamedTuple):
    """The table under the objects and the background behind them.

    table_size:  (x, y) metres of the table rectangle centred on the world origin at z = 0.
    table_style: its appearance (textured in world coordinates).
    background:  top and bottom colours of a vertical gradient, plus a noise texture.
    """

    table_size: tuple[float, float] = (1.2, 0.9)
    table_style: PartStyle = PartStyle((0.62, 0.48, 0.32), (0.45, 0.32, 0.20), "stripes", 25.0, 0.5)
    background: tuple[tuple[float, float, float], tuple[float, float, float]] = (
        (0.78, 0.80, 0.82),
        (0.55, 0.57, 0.60),
    )
    background_noise: float = 0.15


class Rendering(NamedTuple):
    """One rendered RGB-D frame.

    rgb:        (H, W, 3) uint8.
    depth:      (H, W) float32 metres along the optical axis, 0 where a ray hits nothing.
    object_ids: (H, W) int32 index into the rendered objects, -1 on table and background.
    part_ids:   (H, W) int32 part index of the hit object, -1 on table and background.
    normals:    (H, W, 3) float32 unit face normals in the camera frame, facing the camera,
                0 where nothing was hit.
    """

    rgb: UInt8[np.ndarray, "H W 3"]
    depth: Float[np.ndarray, "H W"]
    object_ids: Int[np.ndarray, "H W"]
    part_ids: Int[np.ndarray, "H W"]
    normals: Float[np.ndarray, "H W 3"]


def check_pose(pose, name: str) -> Float[np.ndarray, "4 4"]:
    """A 4×4 rigid transform as float64, or InputError naming ``name`` and what is wrong."""
    pose = np.asarray(pose, np.float64)
    if pose.shape != (4, 4):
        raise InputError(f"{name} must be a 4x4 matrix, got shape {pose.shape}")
    if not np.all(np.isfinite(pose)):
        raise InputError(f"{name} contains NaN or inf")
    rot = pose[:3, :3]
    if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-4) or np.linalg.det(rot) < 0:
        raise InputError(f"{name} must have a rotation (orthonormal, det +1) in its top-left 3x3")
    if not np.allclose(pose[3], [0, 0, 0, 1]):
        raise InputError(f"{name} must have last row [0, 0, 0, 1], got {pose[3].tolist()}")
    return pose


def check_grasps(scene, poses, widths, max_opening: float, target_object: int, target_part, *, zero_width: bool):
    """A referee's inputs checked: (G, 4, 4) poses (one 4×4 taken as G = 1), (G,) or scalar widths
    within [0 or above, ``max_opening``], the target object and part of ``scene`` (by index or
    name). Returns (poses, widths, object index, part index); InputError names what is wrong."""
    poses = np.asarray(poses, np.float64)
    if poses.ndim == 2:
        poses = poses[None]
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
        raise InputError(f"grasp poses must have shape (G, 4, 4) with G >= 1 or (4, 4), got {poses.shape}")
    for k, p in enumerate(poses):
        check_pose(p, f"grasp pose {k}")
    widths = np.asarray(widths, np.float64)
    if widths.ndim > 1 or (widths.ndim == 1 and len(widths) != len(poses)):
        raise InputError(f"grasp widths must have shape ({len(poses)},) to match the poses, got {widths.shape}")
    widths = np.broadcast_to(widths, poses.shape[:1])
    low_ok = widths >= 0 if zero_width else widths > 0
    bad = ~(low_ok & (widths <= max_opening + 1e-9))
    if np.any(bad):
        k = int(np.argmax(bad))
        raise InputError(f"grasp widths must be in {'[' if zero_width else '('}0, {max_opening}] metres (the gripper's "
                         f"max_opening); grasp {k} has {float(widths[k])}")
    target = scene.check_object(target_object)
    part = scene.objects[target].object.part_index(target_part)
    return poses, np.minimum(widths, max_opening), target, part


def pixel_rays(intrinsics: Intrinsics) -> Float[np.ndarray, "H W 3"]:
    """Per-pixel directions ``((u - cx)/fx, (v - cy)/fy, 1)`` through pixel centres (u, v) = (j, i)."""
    u = np.arange(intrinsics.width, dtype=np.float64)
    v = np.arange(intrinsics.height, dtype=np.float64)
    uu, vv = np.meshgrid(u, v)
    return np.stack(
        [(uu - intrinsics.cx) / intrinsics.fx, (vv - intrinsics.cy) / intrinsics.fy, np.ones_like(uu)], -1
    ).astype(np.float32)


# -- procedural textures -------------------------------------------------------------------------


def _hash2(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    # uint32 arithmetic wraps silently, which is what an integer hash wants.
    h = (ix.astype(np.int32).view(np.uint32) * np.uint32(73856093)) ^ (
        iy.astype(np.int32).view(np.uint32) * np.uint32(19349663)
    ) ^ np.uint32((seed * 83492791) & 0xFFFFFFFF)
    h = (h ^ (h >> np.uint32(13))) * np.uint32(1274126177)
    return ((h ^ (h >> np.uint32(16))) & np.uint32(0xFFFF)).astype(np.float32) / np.float32(65535.0)


def _value_noise(u: np.ndarray, v: np.ndarray, seed: int) -> np.ndarray:
    iu, iv = np.floor(u), np.floor(v)
    fu, fv = u - iu, v - iv
    fu, fv = fu * fu * (3 - 2 * fu), fv * fv * (3 - 2 * fv)
    a, b = _hash2(iu, iv, seed), _hash2(iu + 1, iv, seed)
    c, d = _hash2(iu, iv + 1, seed), _hash2(iu + 1, iv + 1, seed)
    return (a * (1 - fu) + b * fu) * (1 - fv) + (c * (1 - fu) + d * fu) * fv


def _pattern2(kind: str, u: np.ndarray, v: np.ndarray, seed: int) -> np.ndarray:
    if kind == "stripes":
        return 0.5 + 0.5 * np.sin(2 * np.pi * (u + 0.5 * v))
    if kind == "checker":
        return ((np.floor(u) + np.floor(v)) % 2).astype(np.float32)
    if kind == "noise":
        return 0.65 * _value_noise(u, v, seed) + 0.35 * _value_noise(2.7 * u, 2.7 * v, seed + 1)
    return np.zeros_like(u)


def albedo(
    style: PartStyle, points: Float[np.ndarray, "N 3"], normals: Float[np.ndarray, "N 3"], seed: int = 0
) -> Float[np.ndarray, "N 3"]:
    """Textured colour in [0, 1] at surface points (object frame) with their normals.

    Triplanar: the 2D pattern is evaluated on the three coordinate planes and blended by how much
    the surface faces each axis, so no UV parameterisation is needed. Raises InputError for an
    unknown texture name.
    """
    if style.texture not in TEXTURES:
        raise InputError(f"unknown texture {style.texture!r}; known: {TEXTURES}")
    p = (points * style.frequency).astype(np.float32)
    w = np.abs(normals.astype(np.float32)) ** 4
    w /= np.maximum(w.sum(1, keepdims=True), 1e-12)
    pat = (
        w[:, 0] * _pattern2(style.texture, p[:, 1], p[:, 2], seed)
        + w[:, 1] * _pattern2(style.texture, p[:, 0], p[:, 2], seed)
        + w[:, 2] * _pattern2(style.texture, p[:, 0], p[:, 1], seed)
    )
    t = (style.amount * pat)[:, None]
    return np.asarray(style.color, np.float32) * (1 - t) + np.asarray(style.color2, np.float32) * t


# -- rendering ---------------------------------------------------------------------------------


def _table_mesh(size: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    sx, sy = size[0] / 2, size[1] / 2
    vertices = np.array([[-sx, -sy, 0], [sx, -sy, 0], [sx, sy, 0], [-sx, sy, 0]], np.float64)
    return vertices, np.array([[0, 1, 2], [0, 2, 3]], np.int32)


def _raycasting_scene(meshes: Sequence[tuple[np.ndarray, np.ndarray]]) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    for vertices, triangles in meshes:
        scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(vertices, np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(triangles, np.uint32)),
        )
    return scene


def render(
    objects: Sequence[SimObject],
    object_poses: Float[np.ndarray, "N 4 4"],
    camera_pose: Float[np.ndarray, "4 4"],
    intrinsics: Intrinsics | None = None,
    *,
    backdrop: Backdrop = Backdrop(),
    light: Light = Light(),
    table: bool = True,
    seed: int = 0,
) -> Rendering:
    """Render objects (object→world ``object_poses``) seen by a camera (world→camera pose).

    Returns a :class:`Rendering`. A 640×480 frame takes a few tenths of a second on one CPU
    core. Raises InputError on a pose that is not rigid or a count mismatch.
    """
    intrinsics = intrinsics or default_intrinsics()
    object_poses = np.asarray(object_poses, np.float64).reshape(-1, 4, 4)
    if len(object_poses) != len(objects):
        raise InputError(f"got {len(objects)} objects but {len(object_poses)} object poses")
    camera_pose = check_pose(camera_pose, "camera_pose")
    to_cam = [camera_pose @ check_pose(p, f"object_poses[{i}]") for i, p in enumerate(object_poses)]

    meshes = [(transform_points(t, o.vertices), o.triangles) for o, t in zip(objects, to_cam)]
    if table:
        tv, tt = _table_mesh(backdrop.table_size)
        meshes.append((transform_points(camera_pose, tv), tt))
    scene = _raycasting_scene(meshes)

    h, w = intrinsics.height, intrinsics.width
    dirs = pixel_rays(intrinsics).reshape(-1, 3)
    rays = np.concatenate([np.zeros_like(dirs), dirs], 1)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    t_hit = hit["t_hit"].numpy()
    geom = hit["geometry_ids"].numpy().astype(np.int64)
    prim = hit["primitive_ids"].numpy().astype(np.int64)
    normal = hit["primitive_normals"].numpy()
    normal = normal / np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    valid = np.isfinite(t_hit)

    n_obj = len(objects)
    object_ids = np.full(h * w, -1, np.int32)
    part_ids = np.full(h * w, -1, np.int32)
    points = dirs * np.where(valid, t_hit, 0)[:, None]
    # Shade both sides: a ray may hit a back face where components interpenetrate.
    normal = np.where((np.einsum("ij,ij->i", normal, dirs) > 0)[:, None], -normal, normal)
    color = np.zeros((h * w, 3), np.float32)

    for i, (obj, t) in enumerate(zip(objects, to_cam)):
        sel = valid & (geom == i)
        if not sel.any():
            continue
        object_ids[sel] = i
        parts = obj.triangle_parts[prim[sel]]
        part_ids[sel] = parts
        inv = np.linalg.inv(t).astype(np.float32)
        local_p = transform_points(inv, points[sel])
        local_n = normal[sel] @ inv[:3, :3].T
        rows = np.flatnonzero(sel)
        for k, style in enumerate(obj.styles):
            m = parts == k
            color[rows[m]] = albedo(style, local_p[m], local_n[m], seed=17 * i + k)
    if table:
        sel = valid & (geom == n_obj)
        inv = np.linalg.inv(camera_pose).astype(np.float32)
        color[sel] = albedo(
            backdrop.table_style,
            transform_points(inv, points[sel]),
            normal[sel] @ inv[:3, :3].T,
            seed=seed,
        )

    light_dir = camera_pose[:3, :3] @ np.asarray(light.direction, np.float64)
    light_dir = (light_dir / np.linalg.norm(light_dir)).astype(np.float32)
    lambert = np.clip(normal @ -light_dir, 0, None)
    if light.shadows and valid.any():
        origins = points[valid] + 1e-3 * normal[valid]
        shadow = scene.cast_rays(
            o3d.core.Tensor(np.concatenate([origins, np.broadcast_to(-light_dir, origins.shape)], 1))
        )
        lambert[valid] *= ~np.isfinite(shadow["t_hit"].numpy())
    shade = light.ambient + light.diffuse * lambert
    color *= shade[:, None]

    miss = np.flatnonzero(~valid)
    if len(miss):
        top, bottom = (np.asarray(c, np.float32) for c in backdrop.background)
        row, col = (miss // w).astype(np.float32), (miss % w).astype(np.float32)
        vfrac = (row / max(h - 1, 1))[:, None]
        # Noise in pixel units (about 23 px per cell), so the background has texture at any size.
        noise = _value_noise(col / 23.0, row / 23.0, seed + 5)[:, None]
        color[miss] = (top * (1 - vfrac) + bottom * vfrac) * (1 - backdrop.background_noise * noise)

    rgb = np.clip(np.rint(color * 255), 0, 255).astype(np.uint8).reshape(h, w, 3)
    depth = np.where(valid, t_hit, 0).astype(np.float32).reshape(h, w)
    normals = np.where(valid[:, None], normal, 0).astype(np.float32).reshape(h, w, 3)
    return Rendering(rgb, depth, object_ids.reshape(h, w), part_ids.reshape(h, w), normals)
