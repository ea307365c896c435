"""Procedural objects with labelled parts for synthetic scenes (paper section 7).

Every object is a set of closed triangle meshes ("components"), each carrying one part label and
each watertight on its own, so ray casting gives clean hits and inside/outside tests are exact
per component (components may interpenetrate — a mug handle sinks into the wall — so occupancy
is the union of per-component tests, never a parity count over the whole object).

Object frame: metres, z up, the object rests on the plane z = 0 with its footprint centred on the
origin. Three categories with two instances each (``CATALOG``): a mug (body, handle), a pan
(body, handle) and a drill (handle, top, base). Instances differ in size, shape and colour; every
part has its own colour and procedural texture so a colour/gradient featurizer can tell parts
apart. Graspable parts are narrower than an 8 cm gripper opening.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import numpy as np
from jaxtyping import Float, Int

from vimex_jax.errors import InputError

TEXTURES = ("plain", "stripes", "checker", "noise")


class PartStyle(NamedTuple):
    """Appearance of a part: a texture blends ``color`` towards ``color2``.

    color, color2: RGB in [0, 1].
    texture:       one of ``TEXTURES``; evaluated triplanar in the object frame.
    frequency:     pattern cycles per metre.
    amount:        blend weight of ``color2`` at the pattern's peak, in [0, 1].
    """

    color: tuple[float, float, float]
    color2: tuple[float, float, float]
    texture: str = "plain"
    frequency: float = 60.0
    amount: float = 0.5


class Mesh(NamedTuple):
    """One closed triangle mesh: vertices (V, 3) metres and triangles (T, 3), outward winding."""

    vertices: Float[np.ndarray, "V 3"]
    triangles: Int[np.ndarray, "T 3"]


@dataclasses.dataclass(frozen=True, eq=False)
class SimObject:
    """A procedural object: concatenated closed components, every triangle labelled.

    vertices:            (V, 3) float64, object frame, metres.
    triangles:           (T, 3) int32 indices into ``vertices``, outward (counter-clockwise) winding.
    triangle_parts:      (T,) int32 index into ``part_names``.
    triangle_components: (T,) int32 index of the closed component the triangle belongs to.
    part_names:          names of the parts, e.g. ``("body", "handle")``.
    styles:              one :class:`PartStyle` per part.
    pieces:              the convex :class:`~vimex_jax.sim.pieces.Piece` s the object is made of,
                         one per component in order, in the same frame; empty for objects built
                         from non-convex meshes (a physics referee needs pieces).
    density:             kg/m³ of the pieces (0 when there are none).
    """

    category: str
    name: str
    vertices: Float[np.ndarray, "V 3"]
    triangles: Int[np.ndarray, "T 3"]
    triangle_parts: Int[np.ndarray, " T"]
    triangle_components: Int[np.ndarray, " T"]
    part_names: tuple[str, ...]
    styles: tuple[PartStyle, ...]
    pieces: tuple = ()
    density: float = 0.0

    @property
    def num_components(self) -> int:
        return int(self.triangle_components.max()) + 1

    def component(self, index: int) -> Mesh:
        """The closed mesh of one component (vertices re-indexed)."""
        tri = self.triangles[self.triangle_components == index]
        used, inverse = np.unique(tri, return_inverse=True)
        return Mesh(self.vertices[used], inverse.reshape(-1, 3).astype(np.int32))

    def part_index(self, part: int | str) -> int:
        """Index of ``part`` given by name or index; InputError when the object has no such part."""
        if isinstance(part, str):
            if part not in self.part_names:
                raise InputError(f"object {self.name!r} has no part {part!r}; parts: {self.part_names}")
            return self.part_names.index(part)
        if not 0 <= int(part) < len(self.part_names):
            raise InputError(
                f"part index {part} is out of range for object {self.name!r} "
                f"with {len(self.part_names)} parts {self.part_names}"
            )
        return int(part)

    def vertex_normals(self) -> Float[np.ndarray, "V 3"]:
        """Unit outward vertex normals, face normals weighted by the angle at the vertex.

        Angle weights make the result independent of how faces are split into triangles (a
        box corner gets (±1, ±1, ±1)/√3 whatever the diagonals).
        """
        v, t = self.vertices, self.triangles
        face = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
        face /= np.maximum(np.linalg.norm(face, axis=1, keepdims=True), 1e-300)
        normals = np.zeros_like(v)
        for k in range(3):
            a = v[t[:, (k + 1) % 3]] - v[t[:, k]]
            b = v[t[:, (k + 2) % 3]] - v[t[:, k]]
            cos = np.einsum("ij,ij->i", a, b) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-300)
            np.add.at(normals, t[:, k], face * np.arccos(np.clip(cos, -1, 1))[:, None])
        return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)


# -- mesh builders ------------------------------------------------------------------------------


def _signed_volume(mesh: Mesh) -> float:
    v, t = mesh.vertices, mesh.triangles
    return float(np.einsum("ij,ij->i", v[t[:, 0]], np.cross(v[t[:, 1]], v[t[:, 2]])).sum() / 6.0)


def _outward(mesh: Mesh) -> Mesh:
    """Flip the winding if the mesh encloses negative volume, so normals point outwards."""
    if _signed_volume(mesh) < 0:
        return Mesh(mesh.vertices, mesh.triangles[:, ::-1].copy())
    return mesh


def _ring_strip(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Quads between two closed rings of vertex indices of equal length, as triangles."""
    a1, b1 = np.roll(a, -1), np.roll(b, -1)
    return np.concatenate([np.stack([a, a1, b1], 1), np.stack([a, b1, b], 1)])


def lathe(profile: np.ndarray, segments: int = 48) -> Mesh:
    """Revolve a profile (K, 2) of (radius, height) about the z axis into a closed mesh.

    The profile starts and ends on the axis (radius 0), which become the two poles.
    """
    profile = np.asarray(profile, np.float64)
    if profile[0, 0] != 0 or profile[-1, 0] != 0:
        raise InputError("a lathe profile must start and end on the axis (radius 0)")
    inner = profile[1:-1]
    ang = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring_xyz = np.stack(
        [
            inner[:, None, 0] * np.cos(ang)[None],
            inner[:, None, 0] * np.sin(ang)[None],
            np.broadcast_to(inner[:, None, 1], (len(inner), segments)),
        ],
        -1,
    ).reshape(-1, 3)
    poles = np.array([[0, 0, profile[0, 1]], [0, 0, profile[-1, 1]]])
    vertices = np.concatenate([poles, ring_xyz])
    rings = 2 + np.arange(len(inner) * segments).reshape(len(inner), segments)
    tris = [np.stack([np.zeros(segments, int), np.roll(rings[0], -1), rings[0]], 1)]
    tris += [_ring_strip(rings[i], rings[i + 1]) for i in range(len(inner) - 1)]
    tris.append(np.stack([np.ones(segments, int), rings[-1], np.roll(rings[-1], -1)], 1))
    return _outward(Mesh(vertices, np.concatenate(tris).astype(np.int32)))


def tube(path: np.ndarray, section: np.ndarray, up: tuple[float, float, float] = (0, 0, 1)) -> Mesh:
    """Sweep a closed 2D cross-section (M, 2) along a polyline (K, 3), capped at both ends.

    The section's first coordinate runs along ``up`` projected off the path tangent, the second
    along ``tangent × up``; frames are parallel-transported so the tube does not twist.
    """
    path = np.asarray(path, np.float64)
    section = np.asarray(section, np.float64)
    tangents = np.gradient(path, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    normal = np.asarray(up, np.float64) - tangents[0] * np.dot(up, tangents[0])
    if np.linalg.norm(normal) < 1e-6:
        raise InputError(f"tube: the up vector {up} is parallel to the path's first tangent")
    normal /= np.linalg.norm(normal)
    rings = []
    for t in tangents:
        normal = normal - t * np.dot(normal, t)
        normal /= np.linalg.norm(normal)
        binormal = np.cross(t, normal)
        rings.append(section[:, :1] * normal + section[:, 1:] * binormal)
    ring_xyz = np.stack(rings) + path[:, None, :]
    k, m = ring_xyz.shape[:2]
    vertices = np.concatenate([ring_xyz.reshape(-1, 3), path[[0, -1]]])
    idx = np.arange(k * m).reshape(k, m)
    tris = [_ring_strip(idx[i], idx[i + 1]) for i in range(k - 1)]
    start, end = k * m, k * m + 1
    tris.append(np.stack([np.full(m, start), np.roll(idx[0], -1), idx[0]], 1))
    tris.append(np.stack([np.full(m, end), idx[-1], np.roll(idx[-1], -1)], 1))
    return _outward(Mesh(vertices, np.concatenate(tris).astype(np.int32)))


def box(size: tuple[float, float, float], center: tuple[float, float, float]) -> Mesh:
    """Axis-aligned closed box of edge lengths ``size`` centred at ``center``."""
    corners = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    vertices = corners * np.asarray(size) + np.asarray(center)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tris = [(a, b, c) for a, b, c, d in quads] + [(a, c, d) for a, b, c, d in quads]
    return _outward(Mesh(vertices, np.asarray(tris, np.int32)))


def ellipse(a: float, b: float, n: int = 16) -> np.ndarray:
    """Closed cross-section: an ellipse with semi-axes a (along ``up``) and b, (n, 2)."""
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([a * np.cos(ang), b * np.sin(ang)], 1)


def rounded_rect(a: float, b: float, r: float, n: int = 4) -> np.ndarray:
    """Closed cross-section: a rectangle of half-sizes a, b with corner radius r, (4n, 2)."""
    pts = []
    for k, (sx, sy) in enumerate(((1, 1), (-1, 1), (-1, -1), (1, -1))):
        ang = np.linspace(0, np.pi / 2, n) + k * np.pi / 2
        pts.append(np.stack([sx * (a - r) + r * np.cos(ang), sy * (b - r) + r * np.sin(ang)], 1))
    return np.concatenate(pts)


def assemble(
    category: str,
    name: str,
    parts: tuple[str, ...],
    styles: tuple[PartStyle, ...],
    components: list[tuple[int, Mesh]],
) -> SimObject:
    """Concatenate (part index, closed mesh) components into one labelled object."""
    vertices, triangles, tparts, tcomps, offset = [], [], [], [], 0
    for c, (part, mesh) in enumerate(components):
        vertices.append(mesh.vertices)
        triangles.append(mesh.triangles + offset)
        tparts.append(np.full(len(mesh.triangles), part, np.int32))
        tcomps.append(np.full(len(mesh.triangles), c, np.int32))
        offset += len(mesh.vertices)
    vertices = np.concatenate(vertices)
    vertices[:, 2] -= vertices[:, 2].min()
    return SimObject(
        category=category,
        name=name,
        vertices=vertices,
        triangles=np.concatenate(triangles).astype(np.int32),
        triangle_parts=np.concatenate(tparts),
        triangle_components=np.concatenate(tcomps),
        part_names=parts,
        styles=styles,
    )


# -- the catalog -------------------------------------------------------------------------------


def _arc(center: tuple[float, float], radius: tuple[float, float], a0: float, a1: float, n: int):
    """Points of an elliptic arc in the x-z plane (y = 0), angles in radians."""
    ang = np.linspace(a0, a1, n)
    return np.stack(
        [center[0] + radius[0] * np.cos(ang), np.zeros(n), center[1] + radius[1] * np.sin(ang)], 1
    )


def _mug(name: str, radius: float, height: float, wall: float, handle_square: bool, styles) -> SimObject:
    bottom = 0.008
    body = lathe(
        [(0, 0), (radius, 0), (radius, height), (radius - wall, height), (radius - wall, bottom), (0, bottom)]
    )
    reach, span = 0.032, 0.55 * height
    zc = 0.52 * height
    if handle_square:
        # A D-shaped handle: straight grip parallel to the wall, rounded corners.
        corner = _arc((radius + reach - 0.01, zc + span / 2 - 0.01), (0.01, 0.01), np.pi / 2, 0, 5)
        lower = _arc((radius + reach - 0.01, zc - span / 2 + 0.01), (0.01, 0.01), 0, -np.pi / 2, 5)
        path = np.concatenate(
            [[[radius - wall / 2, 0, zc + span / 2]], corner, lower, [[radius - wall / 2, 0, zc - span / 2]]]
        )
        section = rounded_rect(0.009, 0.006, 0.003)
    else:
        path = _arc((radius - wall / 2, zc), (reach + wall / 2, span / 2), np.pi / 2, -np.pi / 2, 17)
        section = ellipse(0.008, 0.005)
    # The section's first axis runs across the handle (y), the second in the handle's plane.
    handle = tube(path, section, up=(0, 1, 0))
    return assemble("mug", name, ("body", "handle"), styles, [(0, body), (1, handle)])


def _pan(name: str, r_bottom: float, r_top: float, height: float, handle_len: float, round_handle: bool, styles):
    wall, floor = 0.004, 0.005
    body = lathe(
        [
            (0, 0),
            (r_bottom, 0),
            (r_top, height),
            (r_top - wall, height),
            (r_bottom - wall, floor),
            (0, floor),
        ],
        segments=64,
    )
    start = np.array([r_top - 0.6 * wall, 0, height - 0.012])
    direction = np.array([np.cos(0.12), 0, np.sin(0.12)])
    path = start + np.linspace(0, handle_len, 8)[:, None] * direction
    section = ellipse(0.008, 0.011) if round_handle else rounded_rect(0.0075, 0.0125, 0.004)
    handle = tube(path, section, up=(0, 0, 1))
    return assemble("pan", name, ("body", "handle"), styles, [(0, body), (1, handle)])


def _drill(name: str, grip: tuple[float, float], grip_len: float, barrel_r: float, barrel_len: float, square: bool, styles):
    base_h = 0.035
    base = box((0.075, 0.065, base_h), (0, 0, base_h / 2))
    tilt = np.array([np.sin(0.2), 0, np.cos(0.2)])
    grip_path = np.array([0, 0, base_h - 0.005]) + np.linspace(0, grip_len, 6)[:, None] * tilt
    grip_mesh = tube(grip_path, rounded_rect(grip[0], grip[1], 0.006), up=(1, 0, 0))
    top_z = grip_path[-1, 2] + barrel_r * 0.6
    back, front = grip_path[-1, 0] - 0.06, grip_path[-1, 0] - 0.06 + barrel_len
    barrel_path = np.stack([np.linspace(back, front, 6), np.zeros(6), np.full(6, top_z)], 1)
    section = rounded_rect(barrel_r, barrel_r * 0.9, 0.01) if square else ellipse(barrel_r, barrel_r, 20)
    barrel = tube(barrel_path, section, up=(0, 0, 1))
    chuck_path = np.stack([np.linspace(front - 0.005, front + 0.045, 4), np.zeros(4), np.full(4, top_z)], 1)
    chuck = tube(chuck_path, ellipse(0.014, 0.014, 16), up=(0, 0, 1))
    return assemble(
        "drill",
        name,
        ("handle", "top", "base"),
        styles,
        [(2, base), (0, grip_mesh), (1, barrel), (1, chuck)],
    )


_BUILDERS: dict[str, Callable[[], SimObject]] = {
    "mug_red": lambda: _mug(
        "mug_red", 0.036, 0.095, 0.005, False,
        (
            PartStyle((0.80, 0.12, 0.10), (0.95, 0.85, 0.80), "stripes", 70.0, 0.45),
            PartStyle((0.12, 0.12, 0.14), (0.45, 0.45, 0.50), "noise", 150.0, 0.6),
        ),
    ),
    "mug_blue": lambda: _mug(
        "mug_blue", 0.033, 0.115, 0.006, True,
        (
            PartStyle((0.15, 0.30, 0.75), (0.85, 0.90, 0.95), "checker", 45.0, 0.4),
            PartStyle((0.95, 0.80, 0.20), (0.60, 0.45, 0.05), "stripes", 120.0, 0.5),
        ),
    ),
    "pan_black": lambda: _pan(
        "pan_black", 0.095, 0.115, 0.045, 0.17, False,
        (
            PartStyle((0.10, 0.10, 0.11), (0.35, 0.33, 0.32), "noise", 90.0, 0.5),
            PartStyle((0.55, 0.33, 0.15), (0.30, 0.17, 0.07), "stripes", 150.0, 0.6),
        ),
    ),
    "pan_red": lambda: _pan(
        "pan_red", 0.080, 0.100, 0.050, 0.14, True,
        (
            PartStyle((0.75, 0.15, 0.12), (0.95, 0.55, 0.45), "noise", 60.0, 0.4),
            PartStyle((0.08, 0.08, 0.08), (0.40, 0.40, 0.40), "checker", 160.0, 0.5),
        ),
    ),
    "drill_red": lambda: _drill(
        "drill_red", (0.018, 0.014), 0.11, 0.030, 0.17, False,
        (
            PartStyle((0.08, 0.08, 0.08), (0.35, 0.10, 0.08), "noise", 200.0, 0.6),
            PartStyle((0.80, 0.10, 0.08), (1.00, 0.60, 0.50), "stripes", 60.0, 0.4),
            PartStyle((0.25, 0.25, 0.27), (0.05, 0.05, 0.05), "checker", 80.0, 0.5),
        ),
    ),
    "drill_blue": lambda: _drill(
        "drill_blue", (0.020, 0.016), 0.10, 0.027, 0.15, True,
        (
            PartStyle((0.15, 0.15, 0.15), (0.10, 0.30, 0.60), "stripes", 180.0, 0.5),
            PartStyle((0.10, 0.35, 0.80), (0.70, 0.85, 1.00), "checker", 50.0, 0.45),
            PartStyle((0.30, 0.30, 0.30), (0.55, 0.55, 0.55), "noise", 100.0, 0.5),
        ),
    ),
}

#: category → its instance names; the first instance is the one a benchmark annotates.
CATALOG: dict[str, tuple[str, ...]] = {
    "mug": ("mug_red", "mug_blue"),
    "pan": ("pan_black", "pan_red"),
    "drill": ("drill_red", "drill_blue"),
}

_CACHE: dict[str, SimObject] = {}


def make_object(name: str) -> SimObject:
    """The catalog object ``name`` (see ``CATALOG``); built once and cached (treat as read-only).

    Raises InputError for an unknown name.
    """
    if name not in _BUILDERS:
        raise InputError(f"unknown sim object {name!r}; known: {sorted(_BUILDERS)}")
    if name not in _CACHE:
        _CACHE[name] = _BUILDERS[name]()
    return _CACHE[name]


def instance_names() -> tuple[str, ...]:
    """All catalog instances, category by category."""
    return tuple(n for names in CATALOG.values() for n in names)
