"""Grasp files: JSON records, the graspnetAPI array, and a point cloud with gripper meshes (.ply).

JSON (``grasps.json``): ``{"format": "vimex-grasps", "version": 1, "grasps": [...]}``, one
record per grasp, heaviest first per part::

    {"object": "mug", "detection": 0, "part": "handle", "routine": "visible",
     "pose": [[4x4 gripper -> camera, metres]], "width": 0.034,
     "log_weight": -2.1, "score": 0.12}

``score = exp(log_weight)``: the grasp's share of its part's particle mass (section 6).

graspnetAPI (``GraspGroup.grasp_group_array``, one row of 17 float64 per grasp)::

    [score, width, height, depth, rotation (9, row-major), translation (3), object_id]

Their gripper frame differs from ours (docs/design.md, "Conventions"): graspnet's approach axis is x and its
closing axis y (``plot_gripper_pro_max``: fingers at y = ±width/2, fingertips at x = depth,
palm behind x = 0), while ours approaches along z and closes along x. So the axes map
``x_gn = z_ours, y_gn = x_ours, z_gn = y_ours`` — a cyclic permutation, a proper rotation::

    R_gn = R_ours @ P,  P = [e_z | e_x | e_y] = [[0, 1, 0], [0, 0, 1], [1, 0, 0]]

The translation is the same point: our origin is the midpoint between the finger pads, and
graspnet's ``translation`` is the point the fingertips reach ``depth`` beyond along the
approach, so ``depth = gripper.tip_extent``. ``height`` (the finger's extent along z_gn = our
y) is ``gripper.finger_width``. ``object_id`` is the detection index.

Every writer is atomic (temporary file in the same folder, then rename).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Iterable, NamedTuple, Sequence

import numpy as np
from jaxtyping import Float

from vimex_jax.errors import FileFormatError, InputError

GRASPS_FORMAT = "vimex-grasps"
GRASPS_VERSION = 1
GRASPNET_COLUMNS = 17
#: Our gripper axes expressed in graspnet's: columns are graspnet's x, y, z in our frame.
OURS_TO_GRASPNET = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


class GraspRecord(NamedTuple):
    """One grasp as written to / read from the files.

    pose: (4, 4) gripper → camera (the gripper frame of docs/design.md, "Conventions"), metres; width: opening, metres;
    log_weight: normalised log-weight over the part's particles; part: part name; routine:
    "visible" / "occluded" / "scan"; object: the task object's name; detection: index of the detection
    in its scene's result.
    """

    pose: Float[np.ndarray, "4 4"]
    width: float
    log_weight: float
    part: str
    routine: str
    object: str
    detection: int

    @property
    def score(self) -> float:
        """``exp(log_weight)``, the grasp's share of its part's particle mass."""
        return float(math.exp(self.log_weight)) if np.isfinite(self.log_weight) else 0.0


def records_from_result(result: Iterable[Any], top: int | None = None) -> list[GraspRecord]:
    """The best grasps of every detection of an :class:`~vimex_jax.engine.EngineResult`
    (``top`` per part, heaviest first; all finite-weight best grasps when None)."""
    out = []
    for i, det in enumerate(result):
        for part in det.part_names:
            for g in det.best_grasps.get(part, [])[:top]:
                out.append(GraspRecord(np.asarray(g.pose, np.float64), float(g.width), float(g.log_weight),
                                       str(g.part), str(g.routine), str(det.object), i))
    return out


# -- the frame conversion ------------------------------------------------------------------------


def _check_poses(poses, what: str = "poses") -> np.ndarray:
    p = np.asarray(poses, np.float64)
    if p.ndim == 2:
        p = p[None]
    if p.ndim != 3 or p.shape[1:] != (4, 4):
        raise InputError(f"{what} must have shape (n, 4, 4), got {np.shape(poses)}")
    if not np.all(np.isfinite(p)):
        raise InputError(f"{what} contain NaN or infinite values")
    return p


def to_graspnet(
    poses: Float[np.ndarray, "n 4 4"],
    widths: Float[np.ndarray, " n"],
    scores: Float[np.ndarray, " n"],
    object_ids: Sequence[int] | np.ndarray,
    gripper=None,
) -> Float[np.ndarray, "n 17"]:
    """Our gripper → camera poses as graspnetAPI's (n, 17) ``grasp_group_array`` (module doc).

    gripper: the :class:`~vimex_jax.grasp.gripper.GripperConfig` (height = finger_width,
    depth = tip_extent). Raises InputError for mismatched lengths or non-4×4 poses.
    """
    from vimex_jax.grasp.gripper import GripperConfig

    gripper = gripper or GripperConfig()
    p = _check_poses(poses)
    n = len(p)
    cols = [np.broadcast_to(np.asarray(v, np.float64), (n,)) if np.ndim(v) == 0 else np.asarray(v, np.float64)
            for v in (widths, scores, object_ids)]
    for name, c in zip(("widths", "scores", "object_ids"), cols):
        if c.shape != (n,):
            raise InputError(f"{name} must have shape ({n},) to match the poses, got {c.shape}")
    rot = p[:, :3, :3] @ OURS_TO_GRASPNET
    out = np.zeros((n, GRASPNET_COLUMNS), np.float64)
    out[:, 0] = cols[1]
    out[:, 1] = cols[0]
    out[:, 2] = float(gripper.finger_width)
    out[:, 3] = float(gripper.tip_extent)
    out[:, 4:13] = rot.reshape(n, 9)
    out[:, 13:16] = p[:, :3, 3]
    out[:, 16] = cols[2]
    return out


class GraspnetGrasps(NamedTuple):
    """graspnet rows read back into our frame: poses (n, 4, 4), widths, scores, object_ids (n,)."""

    poses: np.ndarray
    widths: np.ndarray
    scores: np.ndarray
    object_ids: np.ndarray


def from_graspnet(array: Float[np.ndarray, "n 17"]) -> GraspnetGrasps:
    """The inverse of :func:`to_graspnet` (height and depth are the gripper's, not read).

    Raises InputError unless ``array`` is (n, 17) with rotations that are rotations.
    """
    a = np.asarray(array, np.float64)
    if a.ndim != 2 or a.shape[1] != GRASPNET_COLUMNS:
        raise InputError(f"a graspnet grasp array must have shape (n, {GRASPNET_COLUMNS}), got {a.shape}")
    n = len(a)
    rot_gn = a[:, 4:13].reshape(n, 3, 3)
    err = np.abs(np.einsum("nji,njk->nik", rot_gn, rot_gn) - np.eye(3)).max() if n else 0.0
    if err > 1e-4:
        raise InputError(f"graspnet rotations are not orthonormal (largest error {err:.2g})")
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = rot_gn @ OURS_TO_GRASPNET.T
    poses[:, :3, 3] = a[:, 13:16]
    return GraspnetGrasps(poses, a[:, 1].copy(), a[:, 0].copy(), a[:, 16].astype(np.int64))


def records_to_graspnet(records: Sequence[GraspRecord], gripper=None) -> Float[np.ndarray, "n 17"]:
    """:func:`to_graspnet` of grasp records (score = exp(log_weight), object_id = detection)."""
    if not records:
        return np.zeros((0, GRASPNET_COLUMNS), np.float64)
    return to_graspnet(np.stack([r.pose for r in records]), [r.width for r in records],
                       [r.score for r in records], [r.detection for r in records], gripper)


# -- files ---------------------------------------------------------------------------------------


def _atomic_write(path: str | os.PathLike, write) -> Path:
    p = Path(path).expanduser()
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, p)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return p


def _finite_or_none(x: float):
    return float(x) if np.isfinite(x) else None


def write_grasps_json(path: str | os.PathLike, records: Sequence[GraspRecord], extra: dict | None = None) -> Path:
    """Write grasp records as JSON (module doc); ``extra`` adds top-level keys (e.g. the scene)."""
    doc = {"format": GRASPS_FORMAT, "version": GRASPS_VERSION, **(extra or {}), "grasps": [
        {"object": r.object, "detection": int(r.detection), "part": r.part, "routine": r.routine,
         "pose": np.asarray(r.pose, np.float64).tolist(), "width": float(r.width),
         "log_weight": _finite_or_none(r.log_weight), "score": r.score}
        for r in records
    ]}

    def write(tmp):
        with open(tmp, "w") as f:
            json.dump(doc, f, indent=1)

    return _atomic_write(path, write)


def read_grasps_json(path: str | os.PathLike) -> list[GraspRecord]:
    """Grasp records from :func:`write_grasps_json`'s file. Raises FileFormatError naming the
    file when it is missing, not JSON, of another format or a record is incomplete."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except FileNotFoundError:
        raise FileFormatError(f"{p}: no such grasp file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise FileFormatError(f"{p}: not a readable JSON grasp file ({err})") from None
    if not isinstance(doc, dict) or doc.get("format") != GRASPS_FORMAT:
        raise FileFormatError(f"{p}: not a {GRASPS_FORMAT} file")
    if doc.get("version") != GRASPS_VERSION:
        raise FileFormatError(f"{p}: grasp file version {doc.get('version')}, this reads {GRASPS_VERSION}")
    out = []
    for k, g in enumerate(doc.get("grasps", [])):
        try:
            pose = np.asarray(g["pose"], np.float64)
            if pose.shape != (4, 4):
                raise ValueError(f"pose has shape {pose.shape}")
            lw = g["log_weight"]
            out.append(GraspRecord(pose, float(g["width"]), -math.inf if lw is None else float(lw),
                                   str(g["part"]), str(g["routine"]), str(g["object"]), int(g["detection"])))
        except (KeyError, TypeError, ValueError) as err:
            raise FileFormatError(f"{p}: grasp {k} is incomplete ({type(err).__name__}: {err})") from None
    return out


def write_graspnet_npy(path: str | os.PathLike, array: np.ndarray) -> Path:
    """Save a (n, 17) graspnet array as ``.npy`` (``GraspGroup().from_npy(path)`` reads it)."""
    a = np.asarray(array, np.float64)
    if a.ndim != 2 or a.shape[1] != GRASPNET_COLUMNS:
        raise InputError(f"graspnet array must have shape (n, {GRASPNET_COLUMNS}), got {a.shape}")

    def write(tmp):
        with open(tmp, "wb") as f:
            np.save(f, a)

    return _atomic_write(path, write)


def scene_cloud(
    rgb, depth, intrinsics, stride: int = 2
) -> tuple[Float[np.ndarray, "n 3"], Float[np.ndarray, "n 3"]]:
    """Coloured camera-frame points of an RGB-D image: (n, 3) metres and (n, 3) colours in
    [0, 1], every ``stride``-th pixel with valid depth. ``intrinsics``: anything
    ``camera.intrinsics_from`` accepts."""
    from vimex_jax.geometry import camera

    intr = camera.intrinsics_from(intrinsics)
    d = np.asarray(depth, np.float32)[::stride, ::stride]
    rows, cols = np.nonzero(np.isfinite(d) & (d > 0))
    z = d[rows, cols].astype(np.float64)
    u, v = cols * stride, rows * stride
    pts = np.stack([(u - float(intr.cx)) * z / float(intr.fx), (v - float(intr.cy)) * z / float(intr.fy), z], 1)
    colours = np.asarray(rgb)[v, u].astype(np.float64) / 255.0
    return pts, colours


def grasp_colour(rank: int, total: int) -> tuple[float, float, float]:
    """Colour (RGB in [0, 1]) of the rank-th best of ``total`` grasps: green (best) to red."""
    t = 0.0 if total <= 1 else rank / (total - 1)
    return (t, 1.0 - t, 0.1)


def write_scene_ply(
    path: str | os.PathLike,
    rgb,
    depth,
    intrinsics,
    records: Sequence[GraspRecord],
    gripper=None,
    stride: int = 2,
) -> Path:
    """One .ply with the scene's coloured point cloud and a gripper mesh per grasp (camera frame).

    The file is a triangle mesh whose first n vertices are the cloud's points (no faces) and
    whose other vertices and faces are the grippers (24 vertices, 36 faces each), coloured
    green (best) to red; point-cloud viewers show the points, mesh viewers both.
    """
    import open3d as o3d

    from vimex_jax.grasp.gripper import GripperConfig, gripper_mesh

    gripper = gripper or GripperConfig()
    pts, cols = scene_cloud(rgb, depth, intrinsics, stride)
    verts, colours, tris = [pts], [cols], []
    offset = len(pts)
    for k, r in enumerate(records):
        m = gripper_mesh(gripper, min(float(r.width), float(gripper.max_opening)), np.asarray(r.pose))
        verts.append(m.vertices.astype(np.float64))
        colours.append(np.tile(grasp_colour(k, len(records)), (len(m.vertices), 1)))
        tris.append(m.triangles + offset)
        offset += len(m.vertices)
    mesh = o3d.geometry.TriangleMesh()
    mesh.vertices = o3d.utility.Vector3dVector(np.concatenate(verts))
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.concatenate(colours))
    mesh.triangles = o3d.utility.Vector3iVector(np.concatenate(tris) if tris else np.zeros((0, 3), np.int32))

    def write(tmp):
        # open3d picks the writer by suffix; the temporary name must keep ".ply".
        target = tmp + ".ply"
        try:
            if not o3d.io.write_triangle_mesh(target, mesh, write_ascii=False, write_vertex_normals=False):
                raise FileFormatError(f"{path}: open3d could not write the .ply")
            os.replace(target, tmp)
        finally:
            if os.path.exists(target):
                os.unlink(target)

    return _atomic_write(path, write)
