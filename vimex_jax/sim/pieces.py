"""Objects built from convex pieces, so that every referee sees the same exact geometry.

A :class:`Piece` is one convex solid (a box, a cylinder, a capsule or the convex hull of
points) placed in the object frame and carrying one part label. Its triangle mesh (for the
renderer and the analytic referee) and its collision shape (for the physics referee) are made
from the same vertices: the mesh *is* the convex hull of :func:`piece_points`, and a physics
engine that takes a mesh geom as its convex hull sees exactly the rendered solid.

Object frame: metres, z up; :func:`from_pieces` lifts the object so it rests on z = 0.
"""

from __future__ import annotations

import dataclasses
from typing import Literal, Sequence

import numpy as np
from jaxtyping import Float
from scipy.spatial import ConvexHull

from vimex_jax.errors import InputError
from vimex_jax.sim.objects import Mesh, PartStyle, SimObject, assemble

Kind = Literal["box", "cylinder", "capsule", "hull"]
KINDS = ("box", "cylinder", "capsule", "hull")

#: Facets around a cylinder or a capsule; the rendered and the simulated solid share them.
SEGMENTS = 24


@dataclasses.dataclass(frozen=True, eq=False)
class Piece:
    """One convex solid of an object.

    kind:   ``"box"``, ``"cylinder"``, ``"capsule"`` or ``"hull"``.
    size:   box: half-extents (hx, hy, hz); cylinder: (radius, half-height along local z);
            capsule: (radius, half-length of the axis segment along local z); hull: ().
    pose:   (4, 4) rigid piece→object transform.
    part:   index of the object's part this piece belongs to.
    points: hull only, (N, 3) points in the piece frame whose convex hull is the solid.
    """

    kind: Kind
    size: tuple[float, ...]
    pose: Float[np.ndarray, "4 4"]
    part: int
    points: Float[np.ndarray, "N 3"] | None = None

    def __post_init__(self):
        if self.kind not in KINDS:
            raise InputError(f"piece kind must be one of {KINDS}, got {self.kind!r}")
        want = {"box": 3, "cylinder": 2, "capsule": 2, "hull": 0}[self.kind]
        if len(self.size) != want or not all(float(s) > 0 for s in self.size):
            raise InputError(f"a {self.kind} piece takes {want} positive sizes, got {tuple(self.size)}")
        pose = np.asarray(self.pose, np.float64)
        if pose.shape != (4, 4) or not np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-6):
            raise InputError(f"piece pose must be a rigid 4x4 transform, got {pose.tolist()}")
        object.__setattr__(self, "pose", pose)
        if self.kind == "hull":
            pts = None if self.points is None else np.asarray(self.points, np.float64)
            if pts is None or pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 4:
                raise InputError("a hull piece needs points of shape (N >= 4, 3)")
            object.__setattr__(self, "points", pts)
        if int(self.part) < 0:
            raise InputError(f"piece part must be a part index >= 0, got {self.part}")

    def moved(self, transform: Float[np.ndarray, "4 4"]) -> Piece:
        """The same piece after the object-frame ``transform`` (applied on the left)."""
        return dataclasses.replace(self, pose=np.asarray(transform, np.float64) @ self.pose)


def translation(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> Float[np.ndarray, "4 4"]:
    pose = np.eye(4)
    pose[:3, 3] = (x, y, z)
    return pose


def rotation(axis: Sequence[float], angle: float, at: Sequence[float] = (0.0, 0.0, 0.0)) -> Float[np.ndarray, "4 4"]:
    """Rotation by ``angle`` (radians) about ``axis`` through the point ``at`` (Rodrigues)."""
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    pose = np.eye(4)
    pose[:3, :3] = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
    pose[:3, 3] = np.asarray(at, np.float64) - pose[:3, :3] @ np.asarray(at, np.float64)
    return pose


def align_z(direction: Sequence[float], center: Sequence[float]) -> Float[np.ndarray, "4 4"]:
    """A pose whose local z runs along ``direction`` and whose origin is ``center``."""
    z = np.asarray(direction, np.float64)
    z = z / np.linalg.norm(z)
    helper = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    pose[:3, 3] = center
    return pose


def piece_points(piece: Piece) -> Float[np.ndarray, "N 3"]:
    """Points in the piece frame whose convex hull is the piece."""
    if piece.kind == "box":
        hx, hy, hz = piece.size
        return np.array([[x, y, z] for x in (-hx, hx) for y in (-hy, hy) for z in (-hz, hz)], np.float64)
    if piece.kind == "hull":
        return piece.points
    ang = np.linspace(0, 2 * np.pi, SEGMENTS, endpoint=False)
    circle = np.stack([np.cos(ang), np.sin(ang)], 1)
    r, h = piece.size
    if piece.kind == "cylinder":
        return np.concatenate([np.c_[r * circle, np.full(SEGMENTS, z)] for z in (-h, h)])
    if piece.kind == "capsule":
        rings = []
        for end in (-1.0, 1.0):
            for phi in np.linspace(0, np.pi / 2, 5)[:-1]:  # the equator and three rings towards the pole
                rings.append(np.c_[r * np.cos(phi) * circle, np.full(SEGMENTS, end * (h + r * np.sin(phi)))])
            rings.append(np.array([[0.0, 0.0, end * (h + r)]]))
    return np.concatenate(rings)


def _hull_mesh(points: np.ndarray) -> Mesh:
    hull = ConvexHull(points)
    used, inverse = np.unique(hull.simplices, return_inverse=True)
    vertices, triangles = points[used], inverse.reshape(-1, 3)
    # Qhull's facet order is arbitrary: turn every triangle to face away from the centroid.
    centroid = vertices.mean(0)
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    outward = np.einsum("ij,ij->i", np.cross(b - a, c - a), a - centroid) > 0
    triangles = np.where(outward[:, None], triangles, triangles[:, ::-1])
    return Mesh(vertices, triangles.astype(np.int32))


def piece_mesh(piece: Piece) -> Mesh:
    """The piece's closed convex triangle mesh in the object frame, outward winding."""
    local = _hull_mesh(piece_points(piece))
    return Mesh(local.vertices @ piece.pose[:3, :3].T + piece.pose[:3, 3], local.triangles)


def mesh_volume(mesh: Mesh) -> tuple[float, Float[np.ndarray, "3"]]:
    """Volume (m³) and centroid (m) of a closed outward-wound mesh."""
    v, t = mesh.vertices, mesh.triangles
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    six = np.einsum("ij,ij->i", a, np.cross(b, c))
    volume = six.sum() / 6.0
    centroid = (six[:, None] * (a + b + c)).sum(0) / (24.0 * volume)
    return float(volume), centroid


def mass(obj: SimObject) -> float:
    """kg of an object made of pieces; overlapping pieces count twice, as a physics engine's geoms do."""
    if not obj.pieces:
        raise InputError(f"object {obj.name!r} is not made of convex pieces, so it has no mass")
    return obj.density * sum(mesh_volume(piece_mesh(p))[0] for p in obj.pieces)


def center_of_mass(obj: SimObject) -> Float[np.ndarray, "3"]:
    """Object-frame centre of mass (m) of an object made of pieces of one density."""
    if not obj.pieces:
        raise InputError(f"object {obj.name!r} is not made of convex pieces, so it has no centre of mass")
    stats = [mesh_volume(piece_mesh(p)) for p in obj.pieces]
    weights = np.array([v for v, _ in stats])
    return (weights[:, None] * np.stack([c for _, c in stats])).sum(0) / weights.sum()


def from_pieces(
    category: str,
    name: str,
    part_names: tuple[str, ...],
    styles: tuple[PartStyle, ...],
    pieces: Sequence[Piece],
    density: float,
) -> SimObject:
    """Assemble pieces into a labelled object resting on z = 0, its pieces lifted with it."""
    if not pieces:
        raise InputError(f"object {name!r} needs at least one piece")
    if len(styles) != len(part_names):
        raise InputError(f"object {name!r}: {len(styles)} styles for {len(part_names)} parts")
    if not density > 0:
        raise InputError(f"object {name!r}: density must be > 0 kg/m³, got {density}")
    for p in pieces:
        if p.part >= len(part_names):
            raise InputError(f"object {name!r}: a piece names part {p.part}, but the parts are {part_names}")
    meshes = [piece_mesh(p) for p in pieces]
    lift = translation(z=-min(float(m.vertices[:, 2].min()) for m in meshes))
    obj = assemble(category, name, tuple(part_names), tuple(styles), [(p.part, m) for p, m in zip(pieces, meshes)])
    return dataclasses.replace(obj, pieces=tuple(p.moved(lift) for p in pieces), density=float(density))
