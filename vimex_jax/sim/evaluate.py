"""Grasp evaluation against a synthetic scene's ground-truth meshes (paper section 7).

A grasp (4×4 gripper→camera pose, opening width) succeeds when it is

- antipodal: closing each finger from its inner face at x = ±width/2 along ∓x (gripper frame)
  meets the *target* object first, and at the contact the closing direction lies inside the
  friction cone of half-angle atan(μ) about the inward surface normal, for both fingers;
- collision-free: no gripper sample point (``grasp.gripper.gripper_points`` at the opening
  width) lies inside any object (per closed component, Open3D occupancy) or more than
  ``table_tolerance`` below the table plane;
- on the target part: both contacts carry the target part label.

Contact model. A finger pad is a rectangle sweeping along the closing direction. It can first
touch a face (found by rays from a lattice over the pad, normal = the triangle's) or a mesh
vertex inside the pad's swept prism (normal = the area-weighted vertex normal, which is what
a flat pad pressing on a faceted curved surface feels at a ridge). Everything the pad reaches
within ``contact_depth`` of its first touch is its contact patch (a slightly compliant pad);
the patch point whose normal is nearest the closing direction is the reported contact. A box
edge met at 45° thus stays 45° off (both faces and the corner vertices are), while a faceted
cylinder is judged by its smooth normal. Fingers close independently (each stops at its own
first touch), as a compliant gripper does.

Host-side NumPy and Open3D: this is the benchmark's referee, not part of the compiled engine.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import open3d as o3d
from jaxtyping import Bool, Float, Int

from vimex_jax.errors import InputError
from vimex_jax.geometry.se3 import transform_points
from vimex_jax.grasp.gripper import GripperConfig, gripper_points
from vimex_jax.sim.render import check_grasps
from vimex_jax.sim.scenes import Scene


class GraspEval(NamedTuple):
    """Verdicts and evidence for G grasps (scalars, not (G,) arrays, from :func:`evaluate_grasp`).

    antipodal, collision_free, on_part, success: (G,) bool; success = all three.
    contact_found:   (G, 2) whether the -x / +x finger touched anything within its travel.
    contacts:        (G, 2, 3) camera-frame contact points (0 where none), metres.
    contact_normals: (G, 2, 3) outward unit normals of the contact triangles (0 where none).
    contact_objects: (G, 2) scene object index touched (-1 none).
    contact_parts:   (G, 2) part index of the contact triangle (-1 none).
    cone_angles:     (G, 2) angle (radians) between the finger's closing direction and the inward
                     normal at its contact (π where none); antipodal needs both <= atan(μ).
    colliding_points: (G,) gripper sample points inside an object.
    below_table_points: (G,) gripper sample points below the table plane.
    """

    antipodal: Bool[np.ndarray, " G"]
    collision_free: Bool[np.ndarray, " G"]
    on_part: Bool[np.ndarray, " G"]
    success: Bool[np.ndarray, " G"]
    contact_found: Bool[np.ndarray, "G 2"]
    contacts: Float[np.ndarray, "G 2 3"]
    contact_normals: Float[np.ndarray, "G 2 3"]
    contact_objects: Int[np.ndarray, "G 2"]
    contact_parts: Int[np.ndarray, "G 2"]
    cone_angles: Float[np.ndarray, "G 2"]
    colliding_points: Int[np.ndarray, " G"]
    below_table_points: Int[np.ndarray, " G"]


def _tensor(x: np.ndarray, dtype=np.float32) -> o3d.core.Tensor:
    return o3d.core.Tensor(np.ascontiguousarray(x, dtype))


class GraspEvaluator:
    """Evaluates many grasps on one scene; builds the ray-casting structures once.

    gripper:      the gripper model (``grasp.gripper.GripperConfig``); its finger pads set the
                  contact rays and its sample points the collision test.
    mu:           friction coefficient; the friction cone's half-angle is atan(μ).
    pad_samples:  (ny, nz) contact rays across each finger pad (y) and along it (z).
    contact_depth: metres of pad compliance that make up the contact patch (see module doc).
    table_tolerance: metres a sample point may sit below the table before it counts as a collision.
    chunk:        grasps evaluated per vectorised step (bounds memory at chunk × vertices).
    """

    def __init__(
        self,
        scene: Scene,
        gripper: GripperConfig | None = None,
        mu: float = 0.4,
        *,
        pad_samples: tuple[int, int] = (7, 15),
        contact_depth: float = 1e-3,
        table_tolerance: float = 1e-3,
        chunk: int = 128,
    ):
        if not mu >= 0:
            raise InputError(f"friction coefficient mu must be >= 0, got {mu}")
        if len(pad_samples) != 2 or min(pad_samples) < 1:
            raise InputError(f"pad_samples must be two counts >= 1, got {pad_samples}")
        self.scene = scene
        self.gripper = gripper or GripperConfig()
        self.mu = float(mu)
        self.table_tolerance = float(table_tolerance)
        self.contact_depth = float(contact_depth)
        self.chunk = max(1, int(chunk))
        if not scene.objects:
            raise InputError("the scene has no objects to grasp")
        self._contacts = o3d.t.geometry.RaycastingScene()
        self._solids = []  # one RaycastingScene per closed component, for occupancy
        verts, normals, objs, parts = [], [], [], []
        for i, placed in enumerate(scene.objects):
            o = placed.object
            self._contacts.add_triangles(_tensor(placed.vertices), _tensor(placed.triangles, np.uint32))
            for c in range(o.num_components):
                mesh = o.component(c)
                solid = o3d.t.geometry.RaycastingScene()
                solid.add_triangles(
                    _tensor(transform_points(placed.object_to_camera, mesh.vertices)),
                    _tensor(mesh.triangles, np.uint32),
                )
                self._solids.append(solid)
            vertex_parts = np.zeros(len(o.vertices), np.int64)
            vertex_parts[o.triangles.ravel()] = np.repeat(o.triangle_parts, 3)
            verts.append(placed.vertices)
            normals.append(o.vertex_normals() @ placed.object_to_camera[:3, :3].T)
            objs.append(np.full(len(o.vertices), i))
            parts.append(vertex_parts)
        self._verts = np.concatenate(verts)
        self._vnormals = np.concatenate(normals)
        self._vobjects = np.concatenate(objs)
        self._vparts = np.concatenate(parts)
        g = self.gripper
        ny, nz = pad_samples
        ys = np.linspace(-0.5 * g.finger_width, 0.5 * g.finger_width, ny)
        zs = np.linspace(g.tip_extent - g.finger_length, g.tip_extent, nz)
        yy, zz = np.meshgrid(ys, zs, indexing="ij")
        self._pad = np.stack([yy.ravel(), zz.ravel()], 1)  # (S, 2): y, z on a pad

    def _check(self, poses, widths, target_object, target_part):
        return check_grasps(self.scene, poses, widths, self.gripper.max_opening, target_object, target_part,
                            zero_width=False)

    def _contacts_of(self, poses: np.ndarray, widths: np.ndarray):
        """Per finger: found, contact point, normal, cone angle, object and part (see module doc)."""
        n, s = len(poses), len(self._pad)
        g = self.gripper
        # Finger 0 is the -x finger closing along +x, finger 1 the +x finger closing along -x.
        sign = np.array([-1.0, 1.0])
        rot, trans = poses[:, :3, :3], poses[:, :3, 3]
        dirs = -sign[None, :, None] * rot[:, :, 0][:, None, :]  # (G, 2, 3) closing directions

        local = np.zeros((n, 2, s, 3))
        local[..., 0] = sign[None, :, None] * 0.5 * widths[:, None, None]
        local[..., 1:] = self._pad[None, None]
        origins = np.einsum("gij,gfsj->gfsi", rot, local) + trans[:, None, None]
        rays = np.concatenate([origins, np.broadcast_to(dirs[:, :, None], origins.shape)], -1)
        hit = self._contacts.cast_rays(_tensor(rays.reshape(-1, 6)))
        ray_t = hit["t_hit"].numpy().reshape(n, 2, s).astype(np.float64)
        ray_t = np.where(np.isfinite(ray_t) & (ray_t <= widths[:, None, None]), ray_t, np.inf)
        ray_obj = hit["geometry_ids"].numpy().astype(np.int64).reshape(n, 2, s)
        ray_prim = hit["primitive_ids"].numpy().astype(np.int64).reshape(n, 2, s)
        ray_n = hit["primitive_normals"].numpy().reshape(n, 2, s, 3).astype(np.float64)
        ray_n /= np.maximum(np.linalg.norm(ray_n, axis=-1, keepdims=True), 1e-12)
        ray_part = np.full((n, 2, s), -1, np.int64)
        for i, placed in enumerate(self.scene.objects):
            sel = np.isfinite(ray_t) & (ray_obj == i)
            ray_part[sel] = placed.triangle_parts[ray_prim[sel]]

        # Vertices in each grasp's frame; a vertex the pad sweeps over is a candidate contact.
        v_local = np.einsum("gji,gvj->gvi", rot, self._verts[None] - trans[:, None])  # (G, V, 3)
        in_pad = (np.abs(v_local[..., 1]) <= 0.5 * g.finger_width) & (
            (v_local[..., 2] >= g.tip_extent - g.finger_length) & (v_local[..., 2] <= g.tip_extent)
        )
        travel = 0.5 * widths[:, None, None] - sign[None, :, None] * v_local[:, None, :, 0]  # (G, 2, V)
        ok = in_pad[:, None] & (travel >= 0) & (travel <= widths[:, None, None])
        vert_t = np.where(ok, travel, np.inf)

        cand_t = np.concatenate([ray_t, vert_t], axis=2)
        cand_n = np.concatenate([ray_n, np.broadcast_to(self._vnormals[None, None], vert_t.shape + (3,))], axis=2)
        cand_obj = np.concatenate([ray_obj, np.broadcast_to(self._vobjects, vert_t.shape)], axis=2)
        cand_part = np.concatenate([ray_part, np.broadcast_to(self._vparts, vert_t.shape)], axis=2)
        cand_cos = np.einsum("gfci,gfi->gfc", -cand_n, dirs)
        first_t = cand_t.min(axis=2)
        found = np.isfinite(first_t)
        in_patch = cand_t <= first_t[..., None] + self.contact_depth
        best = np.argmax(np.where(in_patch, cand_cos, -np.inf), axis=2)

        def take(a):
            return np.take_along_axis(a, best.reshape(best.shape + (1,) * (a.ndim - 2)), axis=2)[:, :, 0]

        ray_start = np.concatenate([origins, np.zeros(vert_t.shape + (3,))], axis=2)
        best_t = take(np.where(np.isfinite(cand_t), cand_t, 0.0))
        is_ray = best < s
        contact = np.where(
            is_ray[..., None],
            take(ray_start) + best_t[..., None] * dirs,
            self._verts[np.clip(best - s, 0, None)],
        )
        contact = np.where(found[..., None], contact, 0.0)
        normal = np.where(found[..., None], take(cand_n), 0.0)
        angle = np.where(found, np.arccos(np.clip(take(cand_cos), -1.0, 1.0)), np.pi)
        obj = np.where(found, take(cand_obj), -1)
        part = np.where(found, take(cand_part), -1)
        return found, contact, normal, angle, obj, part

    def evaluate(
        self,
        poses: Float[np.ndarray, "G 4 4"],
        widths: Float[np.ndarray, " G"],
        target_object: int,
        target_part: int | str,
    ) -> GraspEval:
        """Evaluate G grasps (gripper→camera poses, opening widths in metres) on one target part.

        Raises InputError for non-rigid poses, widths outside (0, max_opening], or a target object
        or part the scene does not have.
        """
        poses, widths, target, part = self._check(poses, widths, target_object, target_part)
        pieces = [
            self._contacts_of(poses[k : k + self.chunk], widths[k : k + self.chunk])
            for k in range(0, len(poses), self.chunk)
        ]
        found, contact, n_first, angle, obj, parts = (np.concatenate(f) for f in zip(*pieces))
        n = len(poses)
        rot, trans = poses[:, :3, :3], poses[:, :3, 3]
        on_target = found & (obj == target)
        half_angle = np.arctan(self.mu)
        antipodal = np.all(on_target & (angle <= half_angle + 1e-9), axis=1)
        on_part = np.all(on_target & (parts == part), axis=1)

        points = np.asarray(
            jax.vmap(lambda w: gripper_points(self.gripper, w))(jnp.asarray(widths, jnp.float32)), np.float64
        )
        cam_points = np.einsum("gij,gpj->gpi", rot, points) + trans[:, None]
        flat = cam_points.reshape(-1, 3)
        inside = np.zeros(len(flat), bool)
        for solid in self._solids:
            inside |= solid.compute_occupancy(_tensor(flat), nsamples=3).numpy().astype(bool)
        colliding = inside.reshape(n, -1).sum(1)
        if self.scene.table:
            below = (self.scene.table_height(flat) < -self.table_tolerance).reshape(n, -1).sum(1)
        else:
            below = np.zeros(n, np.int64)
        collision_free = (colliding == 0) & (below == 0)
        return GraspEval(
            antipodal=antipodal,
            collision_free=collision_free,
            on_part=on_part,
            success=antipodal & collision_free & on_part,
            contact_found=found,
            contacts=contact,
            contact_normals=n_first,
            contact_objects=obj.astype(np.int32),
            contact_parts=parts.astype(np.int32),
            cone_angles=angle,
            colliding_points=colliding.astype(np.int32),
            below_table_points=below.astype(np.int32),
        )


def evaluate_grasps(
    scene: Scene,
    poses: Float[np.ndarray, "G 4 4"],
    widths: Float[np.ndarray, " G"],
    target_object: int,
    target_part: int | str,
    gripper: GripperConfig | None = None,
    mu: float = 0.4,
) -> GraspEval:
    """Evaluate G grasps on ``scene``; see :class:`GraspEvaluator` (reuse one for many calls)."""
    return GraspEvaluator(scene, gripper, mu).evaluate(poses, widths, target_object, target_part)


def evaluate_grasp(
    scene: Scene,
    pose: Float[np.ndarray, "4 4"],
    width: float,
    target_object: int,
    target_part: int | str,
    gripper: GripperConfig | None = None,
    mu: float = 0.4,
) -> GraspEval:
    """Evaluate one grasp; the :class:`GraspEval` fields are scalars / per-finger arrays."""
    pose = np.asarray(pose, np.float64)
    if pose.shape != (4, 4):
        raise InputError(f"grasp pose must be a 4x4 matrix, got shape {pose.shape}")
    out = evaluate_grasps(scene, pose[None], np.asarray([width], np.float64), target_object, target_part, gripper, mu)
    return GraspEval(*(np.asarray(field)[0] for field in out))
