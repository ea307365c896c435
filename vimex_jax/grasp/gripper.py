r"""A two-finger parallel-jaw gripper as three boxes: geometry, collision points, mesh.

Gripper frame, metres. Origin O at the midpoint between the fingertip
pads; x = closing direction (from the -x finger towards the +x finger), z = approach direction
(palm → object), y = z × x. Looking along +y, with z pointing down the page::

          ┌──────────────────────────────────┐  z = tip_extent - finger_length - palm_depth
          │               palm               │
          └───┬───┬──────────────────┬───┬───┘  z = tip_extent - finger_length
              │   │                  │   │
              │   │        O ────────┼───┼──► x
              │   │        │         │   │
              └───┘        ▼ z       └───┘      z = tip_extent (fingertips)
             -x finger               +x finger
                  |<---- width ----->|          inner faces at x = ±width/2
          |<---------- palm_width ---------->|

Each finger is ``finger_thickness`` thick along x, ``finger_width`` wide along y and spans z in
[tip_extent - finger_length, tip_extent]; the palm is ``palm_width`` × ``palm_height`` ×
``palm_depth`` along x, y, z, centred on the z axis behind the fingers. An object held at O
sits between the finger pads, ``tip_extent`` short of the tips.

Configs are frozen dataclasses registered as pytrees: the sample counts are static (they fix
array shapes), the dimensions are traced (changing them does not recompile).
"""

from __future__ import annotations

import dataclasses
import json
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from vimex_jax.errors import InputError

_DIMENSIONS = (
    "max_opening",
    "finger_length",
    "finger_width",
    "finger_thickness",
    "tip_extent",
    "palm_width",
    "palm_height",
    "palm_depth",
)
#: Traced leaves: the dimensions and the grip force (changing them does not recompile).
_LEAVES = _DIMENSIONS + ("grip_force",)


@dataclasses.dataclass(frozen=True)
class GripperConfig:
    """Dimensions of the gripper (metres) and how densely collision points sample it.

    max_opening:      largest distance between the finger inner faces (default 8 cm).
    finger_length:    finger extent along z, palm face to fingertip.
    finger_width:     finger extent along y.
    finger_thickness: finger extent along x.
    tip_extent:       how far the fingertips reach past the origin along +z (the pad centre is
                      ``tip_extent`` behind the tips).
    palm_width:       palm extent along x; ``None`` = ``max_opening + 2 * finger_thickness``.
    palm_height:      palm extent along y.
    palm_depth:       palm extent along z.
    grip_force:       newtons each finger presses with when it closes (what a physics referee
                      closes with; the engine's geometry does not read it).
    finger_samples:   static (nx, ny, nz) lattice per finger; points on its faces are kept.
    palm_samples:     static (nx, ny, nz) lattice of the palm.

    The default spacing (about 5 mm) is finer than a 4 mm-voxel grid's diagonal would let a
    thin wall slip between points only at grazing angles; use denser lattices for finer grids.
    """

    max_opening: float = 0.08
    finger_length: float = 0.045
    finger_width: float = 0.02
    finger_thickness: float = 0.01
    tip_extent: float = 0.01
    palm_width: float | None = None
    palm_height: float = 0.02
    palm_depth: float = 0.02
    grip_force: float = 30.0
    finger_samples: tuple[int, int, int] = (3, 5, 12)
    palm_samples: tuple[int, int, int] = (21, 5, 5)

    def __post_init__(self):
        if self.palm_width is None:
            object.__setattr__(self, "palm_width", self.max_opening + 2 * self.finger_thickness)
        for name in _DIMENSIONS:
            value = getattr(self, name)
            # Traced or placeholder leaves appear when JAX rebuilds the config; only check numbers.
            if isinstance(value, (int, float)) and not value >= 0:
                raise InputError(f"GripperConfig.{name} must be >= 0 metres, got {value}")
        if isinstance(self.grip_force, (int, float)) and not self.grip_force > 0:
            raise InputError(f"GripperConfig.grip_force must be > 0 newtons, got {self.grip_force}")
        for name in ("finger_samples", "palm_samples"):
            counts = getattr(self, name)
            if len(counts) != 3 or any(int(n) != n or n < 2 for n in counts):
                raise InputError(f"GripperConfig.{name} must be three integers >= 2, got {counts}")
            object.__setattr__(self, name, tuple(int(n) for n in counts))

    @classmethod
    def robotiq_2f85(cls) -> GripperConfig:
        """Robotiq 2F-85: 85 mm stroke, 20-235 N grip force (datasheet); pads 22 mm wide.

        The finger and body sizes are the datasheet's outline reduced to boxes; the grip force is
        a moderate setting inside the rated range.
        """
        return cls(max_opening=0.085, finger_length=0.055, finger_width=0.022, finger_thickness=0.012,
                   tip_extent=0.015, palm_width=0.13, palm_height=0.075, palm_depth=0.06, grip_force=100.0,
                   palm_samples=(27, 8, 5))

    @classmethod
    def franka_hand(cls) -> GripperConfig:
        """Franka Hand: 80 mm stroke, 70 N continuous grip force (datasheet); 18 mm fingertips.

        The hand's body is the datasheet's 204 mm × 63 mm outline as one box.
        """
        return cls(max_opening=0.08, finger_length=0.054, finger_width=0.018, finger_thickness=0.014,
                   tip_extent=0.012, palm_width=0.204, palm_height=0.063, palm_depth=0.06, grip_force=70.0,
                   palm_samples=(41, 8, 5))

    @property
    def num_points(self) -> int:
        """P, the number of collision points (static)."""
        return 2 * len(_box_lattice(self.finger_samples)) + len(_box_lattice(self.palm_samples))


jax.tree_util.register_dataclass(
    GripperConfig, data_fields=list(_LEAVES), meta_fields=["finger_samples", "palm_samples"]
)


class Boxes(NamedTuple):
    """Axis-aligned boxes in the gripper frame: ``lo``, ``hi`` (B, 3) metres, B = 3
    (the -x finger, the +x finger, the palm)."""

    lo: Float[Array, "B 3"]
    hi: Float[Array, "B 3"]


def gripper_boxes(config: GripperConfig, width: Float[Array, ""] | float) -> Boxes:
    """The two fingers and the palm at opening ``width`` (metres, inner face to inner face)."""
    c = config
    half = 0.5 * jnp.asarray(width, jnp.float32)
    z_tip = c.tip_extent
    z_base = c.tip_extent - c.finger_length
    fy = 0.5 * c.finger_width
    lo = jnp.stack(
        [
            jnp.stack([-half - c.finger_thickness, -fy, z_base]),
            jnp.stack([half, -fy, z_base]),
            jnp.stack([-0.5 * c.palm_width, -0.5 * c.palm_height, z_base - c.palm_depth]),
        ]
    )
    hi = jnp.stack(
        [
            jnp.stack([-half, fy, z_tip]),
            jnp.stack([half + c.finger_thickness, fy, z_tip]),
            jnp.stack([0.5 * c.palm_width, 0.5 * c.palm_height, z_base]),
        ]
    )
    return Boxes(lo.astype(jnp.float32), hi.astype(jnp.float32))


def _box_lattice(counts: tuple[int, int, int]) -> np.ndarray:
    """Points of a unit-cube lattice with ``counts`` per axis that lie on the cube's faces."""
    axes = [np.linspace(0.0, 1.0, n) for n in counts]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    on_face = np.any((grid == 0.0) | (grid == 1.0), axis=1)
    return grid[on_face].astype(np.float32)


def gripper_points_by_axis(config: GripperConfig, width: Float[Array, ""] | float) -> Float[Array, "3 P"]:
    """:func:`gripper_points` laid out axis-major, (3, P): the grasp weights transform and
    index these per axis, as (P,) rows that vectorise on CPU where (P, 3) rows do not."""
    boxes = gripper_boxes(config, width)
    pieces = []
    for b, counts in enumerate((config.finger_samples, config.finger_samples, config.palm_samples)):
        unit = jnp.asarray(_box_lattice(counts).T)
        pieces.append(boxes.lo[b][:, None] + unit * (boxes.hi[b] - boxes.lo[b])[:, None])
    return jnp.concatenate(pieces, axis=1)


def gripper_points(config: GripperConfig, width: Float[Array, ""] | float) -> Float[Array, "P 3"]:
    """Collision sample points on the faces of fingers and palm, gripper frame, metres.

    P = ``config.num_points`` is fixed by the static sample counts; ``width`` only moves them.
    """
    return gripper_points_by_axis(config, width).T


def transform_by_axis(pose: Float[Array, "4 4"], local: Float[Array, "3 P"]) -> Float[Array, "3 P"]:
    """``R p + t`` for axis-major points (see :func:`gripper_points_by_axis`)."""
    rot, t = pose[:3, :3], pose[:3, 3]
    return jnp.stack([rot[k, 0] * local[0] + rot[k, 1] * local[1] + rot[k, 2] * local[2] + t[k] for k in range(3)])


def box_distance(boxes: Boxes, points: Float[Array, "S 3"]) -> Float[Array, "S"]:
    """Euclidean distance (metres) from each point to the nearest box (0 inside a box)."""
    gap = jnp.maximum(boxes.lo[None] - points[:, None], 0.0) + jnp.maximum(points[:, None] - boxes.hi[None], 0.0)
    return jnp.min(jnp.linalg.norm(gap, axis=-1), axis=1)


def collides_with_points(
    config: GripperConfig,
    pose: Float[Array, "4 4"],
    width: Float[Array, ""],
    points: Float[Array, "S 3"],
    valid: Bool[Array, "S"],
    radius: Float[Array, ""] | float,
    sweep: Float[Array, ""] | float = 0.0,
) -> Bool[Array, ""]:
    """Whether any valid camera-frame point lies within ``radius`` metres of the gripper solid,
    or, with ``sweep`` > 0, of the volume it sweeps coming in along its approach (+z) from
    ``sweep`` metres back (each box extended by that much along -z).

    Exact against the three boxes (not their sample points), O(S) per pose. This is the hot
    loop of the grasp weights (S scene points for every particle), so it compares squared gaps
    with ``radius²`` (no square root), rotates the points with the transposed rotation instead
    of inverting the pose, and works on per-axis (S,) rows, which vectorise on CPU where
    (S, 3) rows do not; the result is :func:`box_distance` ``<= radius``.
    """
    rot, origin = pose[:3, :3], pose[:3, 3]
    # Under vmap over poses ``points`` is shared, so the transpose is done once.
    rel = points.T - origin[:, None]
    lx, ly, lz = (rot[0, a] * rel[0] + rot[1, a] * rel[1] + rot[2, a] * rel[2] for a in range(3))
    boxes = gripper_boxes(config, width)
    boxes = boxes._replace(lo=boxes.lo.at[:, 2].add(-jnp.asarray(sweep, jnp.float32)))
    radius = jnp.asarray(radius, jnp.float32)
    # A negative radius reaches nothing, not even points inside a box (as ``distance <= r``).
    r2 = jnp.where(radius >= 0, radius * radius, -1.0)

    def gap2(b):
        gx = jnp.maximum(boxes.lo[b, 0] - lx, 0.0) + jnp.maximum(lx - boxes.hi[b, 0], 0.0)
        gy = jnp.maximum(boxes.lo[b, 1] - ly, 0.0) + jnp.maximum(ly - boxes.hi[b, 1], 0.0)
        gz = jnp.maximum(boxes.lo[b, 2] - lz, 0.0) + jnp.maximum(lz - boxes.hi[b, 2], 0.0)
        return gx * gx + gy * gy + gz * gz

    near = (gap2(0) <= r2) | (gap2(1) <= r2) | (gap2(2) <= r2)
    return jnp.any(near & valid)


class GripperMesh(NamedTuple):
    """Triangle mesh of the gripper: ``vertices`` (24, 3) metres, ``triangles`` (36, 3) int32,
    outward-facing (counter-clockwise seen from outside)."""

    vertices: np.ndarray
    triangles: np.ndarray


# Corner i of a box has bits (x, y, z) = (i & 1, i >> 1 & 1, i >> 2 & 1).
_CUBE_TRIANGLES = np.array(
    [
        [0, 2, 1], [1, 2, 3],  # -z
        [4, 5, 6], [5, 7, 6],  # +z
        [0, 1, 4], [1, 5, 4],  # -y
        [2, 6, 3], [3, 6, 7],  # +y
        [0, 4, 2], [2, 4, 6],  # -x
        [1, 3, 5], [3, 7, 5],  # +x
    ],
    dtype=np.int32,
)


def gripper_mesh(config: GripperConfig, width: float, pose: np.ndarray | None = None) -> GripperMesh:
    """The gripper at opening ``width`` as a triangle mesh, in the gripper frame or, given a 4×4
    ``pose`` (gripper → camera), in the camera frame. NumPy in, NumPy out (for .ply writing).

    Raises InputError for a width outside [0, max_opening] or a pose that is not 4×4.
    """
    if not 0.0 <= float(width) <= float(config.max_opening) + 1e-9:
        raise InputError(f"gripper width must be in [0, {config.max_opening}] metres, got {width}")
    boxes = gripper_boxes(config, float(width))
    lo, hi = np.asarray(boxes.lo), np.asarray(boxes.hi)
    bits = np.array([[(i >> a) & 1 for a in range(3)] for i in range(8)], dtype=np.float32)
    verts = np.concatenate([lo[b] + bits * (hi[b] - lo[b]) for b in range(len(lo))])
    tris = np.concatenate([_CUBE_TRIANGLES + 8 * b for b in range(len(lo))])
    if pose is not None:
        pose = np.asarray(pose, dtype=np.float32)
        if pose.shape != (4, 4):
            raise InputError(f"gripper pose must be a 4x4 matrix, got shape {pose.shape}")
        verts = verts @ pose[:3, :3].T + pose[:3, 3]
    return GripperMesh(verts.astype(np.float32), tris)


def to_open3d(mesh: GripperMesh):
    """The mesh as an ``open3d.geometry.TriangleMesh`` with vertex normals (imports open3d)."""
    import open3d as o3d

    out = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(mesh.vertices.astype(np.float64)),
        o3d.utility.Vector3iVector(mesh.triangles),
    )
    out.compute_vertex_normals()
    return out


#: The named grippers: the engine's default and the published ones.
GRIPPERS = {
    "default": GripperConfig,
    "robotiq_2f85": GripperConfig.robotiq_2f85,
    "franka_hand": GripperConfig.franka_hand,
}


def load_gripper(spec: str) -> GripperConfig:
    """A gripper by preset name (``GRIPPERS``) or from a JSON file of ``GripperConfig`` fields.

    Raises InputError for an unknown name, an unreadable file, or fields the config refuses.
    """
    if spec in GRIPPERS:
        return GRIPPERS[spec]()
    if not spec.endswith(".json"):
        raise InputError(f"unknown gripper {spec!r}: give one of {sorted(GRIPPERS)} or a .json file of GripperConfig fields")
    try:
        with open(spec) as f:
            fields = json.load(f)
    except (OSError, json.JSONDecodeError) as err:
        raise InputError(f"cannot read the gripper file {spec}: {err}") from None
    known = {f.name for f in dataclasses.fields(GripperConfig)}
    if not isinstance(fields, dict) or set(fields) - known:
        extra = sorted(set(fields) - known) if isinstance(fields, dict) else "not an object"
        raise InputError(f"gripper file {spec}: fields must be GripperConfig's {sorted(known)}, got {extra}")
    for name in ("finger_samples", "palm_samples"):
        if name in fields:
            fields[name] = tuple(fields[name])
    try:
        return GripperConfig(**fields)
    except TypeError as err:
        raise InputError(f"gripper file {spec}: {err}") from None
