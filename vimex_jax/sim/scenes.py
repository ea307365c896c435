"""Synthetic table-top scenes, exemplar views, scribbles and the benchmark protocol (section 7).

World frame: metres, the table is the plane z = 0 with z up; objects stand on it upright (or in
a given rest pose, e.g. lying), rotated about the vertical. Cameras look down at the table from
45–60° elevation and 0.6–0.9 m away. Every :class:`Scene` carries its images, intrinsics, the
world→camera pose, per-pixel object and part ids, and the placed meshes in the camera frame — the
ground truth that the recognition, field and grasp stages are tested and benchmarked against.

Exemplar views (the task description's photos) are rendered "away from the scene": the object
alone on another support, with another background, light and pose. Scribbles are sparse strokes
inside a part's visible mask, not the whole mask.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Iterator, NamedTuple, Sequence

import cv2
import numpy as np
from jaxtyping import Bool, Float, Int, UInt8

from vimex_jax.errors import InputError
from vimex_jax.geometry import se3
from vimex_jax.geometry.se3 import transform_points
from vimex_jax.sim.objects import CATALOG, PartStyle, SimObject, instance_names, make_object
from vimex_jax.sim.render import (
    Backdrop,
    Intrinsics,
    Light,
    check_pose,
    default_intrinsics,
    render,
)

#: The support and background of exemplar photos: unlike any scene's table and wall.
EXEMPLAR_BACKDROP = Backdrop(
    table_size=(1.6, 1.6),
    table_style=PartStyle((0.82, 0.84, 0.80), (0.55, 0.60, 0.58), "noise", 30.0, 0.5),
    background=((0.30, 0.36, 0.46), (0.14, 0.16, 0.20)),
    background_noise=0.25,
)

#: The two parts the benchmark asks grasps for, per category (paper section 7).
BENCHMARK_PARTS: dict[str, tuple[str, str]] = {
    "mug": ("body", "handle"),
    "pan": ("body", "handle"),
    "drill": ("handle", "top"),
}


@dataclasses.dataclass(frozen=True, eq=False)
class SceneObject:
    """An object placed in a scene.

    object:           the catalog object (object-frame mesh, part labels, styles).
    object_to_world:  (4, 4) pose on the table.
    object_to_camera: (4, 4) = camera_pose @ object_to_world.
    """

    object: SimObject
    object_to_world: Float[np.ndarray, "4 4"]
    object_to_camera: Float[np.ndarray, "4 4"]

    @property
    def category(self) -> str:
        return self.object.category

    @property
    def name(self) -> str:
        return self.object.name

    @property
    def part_names(self) -> tuple[str, ...]:
        return self.object.part_names

    @property
    def triangles(self) -> Int[np.ndarray, "T 3"]:
        return self.object.triangles

    @property
    def triangle_parts(self) -> Int[np.ndarray, " T"]:
        return self.object.triangle_parts

    @functools.cached_property
    def vertices(self) -> Float[np.ndarray, "V 3"]:
        """Mesh vertices in the camera frame, metres."""
        return transform_points(self.object_to_camera, self.object.vertices)


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """A rendered RGB-D frame with ground truth.

    rgb:         (H, W, 3) uint8.
    depth:       (H, W) float32 metres, 0 where missing.
    intrinsics:  fx, fy, cx, cy, width, height.
    camera_pose: (4, 4) world→camera (OpenCV camera frame).
    object_ids:  (H, W) int32 index into ``objects``, -1 on table/background.
    part_ids:    (H, W) int32 part index of that object, -1 on table/background.
    normals:     (H, W, 3) float32 camera-frame surface normals facing the camera, 0 on misses.
    objects:     the placed objects (meshes in the camera frame via ``SceneObject.vertices``).
    table:       whether the table plane (world z = 0) is present.
    """

    rgb: UInt8[np.ndarray, "H W 3"]
    depth: Float[np.ndarray, "H W"]
    intrinsics: Intrinsics
    camera_pose: Float[np.ndarray, "4 4"]
    object_ids: Int[np.ndarray, "H W"]
    part_ids: Int[np.ndarray, "H W"]
    normals: Float[np.ndarray, "H W 3"]
    objects: tuple[SceneObject, ...]
    table: bool = True

    @property
    def categories(self) -> tuple[str, ...]:
        return tuple(o.category for o in self.objects)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(o.name for o in self.objects)

    def check_object(self, index: int) -> int:
        """``index`` as an int, or InputError when the scene has no such object."""
        if not 0 <= int(index) < len(self.objects):
            raise InputError(f"object index {index} is out of range: the scene has {len(self.objects)} objects")
        return int(index)

    def mask(self, index: int = 0) -> Bool[np.ndarray, "H W"]:
        """Visible pixels of object ``index``."""
        return self.object_ids == self.check_object(index)

    def part_mask(self, index: int, part: int | str) -> Bool[np.ndarray, "H W"]:
        """Visible pixels of one part (name or index) of object ``index``."""
        p = self.objects[self.check_object(index)].object.part_index(part)
        return (self.object_ids == index) & (self.part_ids == p)

    def table_height(self, points: Float[np.ndarray, "N 3"]) -> Float[np.ndarray, " N"]:
        """Signed height (metres) of camera-frame points above the table plane; negative below."""
        world_from_camera = np.linalg.inv(self.camera_pose)
        return transform_points(world_from_camera, np.asarray(points, np.float64))[:, 2]


def look_at(eye: Float[np.ndarray, "3"], target: Float[np.ndarray, "3"]) -> Float[np.ndarray, "4 4"]:
    """World→camera pose (float64) of an OpenCV camera at ``eye`` looking at ``target``, world z up."""
    eye, target = np.asarray(eye, np.float64), np.asarray(target, np.float64)
    forward = (target - eye) / np.linalg.norm(target - eye)
    if abs(forward[2]) > 1 - 1e-6:
        raise InputError("look_at: the camera looks straight down; give it some elevation below 90°")
    camera_to_world = np.asarray(se3.look_at(eye, target), np.float64)
    # Re-orthonormalise the float32 rotation so poses pass the rigidity checks exactly.
    u, _, vt = np.linalg.svd(camera_to_world[:3, :3])
    rot = (u @ vt).T
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = -rot @ eye
    return pose


def yaw_pose(yaw: float, x: float = 0.0, y: float = 0.0) -> Float[np.ndarray, "4 4"]:
    """Object→world pose: a rotation by ``yaw`` radians about z, then a shift on the table."""
    c, s = np.cos(yaw), np.sin(yaw)
    pose = np.eye(4)
    pose[:2, :2] = [[c, -s], [s, c]]
    pose[:2, 3] = x, y
    return pose


def _resolve(obj: str | SimObject) -> SimObject:
    return obj if isinstance(obj, SimObject) else make_object(obj)


def compose_scene(
    objects: Sequence[str | SimObject],
    object_poses: Float[np.ndarray, "N 4 4"],
    camera_pose: Float[np.ndarray, "4 4"],
    intrinsics: Intrinsics | None = None,
    *,
    backdrop: Backdrop = Backdrop(),
    light: Light = Light(),
    table: bool = True,
    seed: int = 0,
) -> Scene:
    """Render given objects at given (N, 4, 4) object→world poses from a world→camera pose.

    The lowest-level way to build a :class:`Scene` (hand-placed test fixtures use it); raises
    InputError for unknown object names or non-rigid poses.
    """
    objs = [_resolve(o) for o in objects]
    intrinsics = intrinsics or default_intrinsics()
    camera_pose = check_pose(camera_pose, "camera_pose")
    poses = np.asarray(object_poses, np.float64).reshape(-1, 4, 4)
    out = render(objs, poses, camera_pose, intrinsics, backdrop=backdrop, light=light, table=table, seed=seed)
    placed = tuple(SceneObject(o, p, camera_pose @ p) for o, p in zip(objs, poses))
    return Scene(
        rgb=out.rgb,
        depth=out.depth,
        intrinsics=intrinsics,
        camera_pose=camera_pose,
        object_ids=out.object_ids,
        part_ids=out.part_ids,
        normals=out.normals,
        objects=placed,
        table=table,
    )


# -- placement ----------------------------------------------------------------------------------

_CELL = 0.004  # metres per cell of the footprint raster used to keep objects apart


def _footprint(obj: SimObject, pose: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Convex hull of the object's table footprint, rasterised as (rows = y, cols = x)."""
    xy = transform_points(pose, obj.vertices)[:, :2]
    pix = np.round((xy + half) / _CELL).astype(np.int32)
    raster = np.zeros(_raster_shape(half), np.uint8)
    cv2.fillConvexPoly(raster, cv2.convexHull(pix), 1)
    return raster.astype(bool)


def _raster_shape(half: np.ndarray) -> tuple[int, int]:
    return int(np.ceil(2 * half[1] / _CELL)) + 1, int(np.ceil(2 * half[0] / _CELL)) + 1


def _place(
    objs: Sequence[SimObject],
    rng: np.random.Generator,
    table_size: tuple[float, float],
    margin: float,
    tries: int,
    yaws: Sequence[float] | None,
    rests: Sequence[np.ndarray] | None = None,
) -> np.ndarray:
    """Random non-overlapping poses on the table (footprints at least ``margin`` apart).

    Object k is first put in its resting pose ``rests[k]`` (upright, the identity, when ``None``),
    then turned about the vertical and shifted.
    """
    half = np.asarray(table_size, np.float64) / 2
    grow = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * int(margin / _CELL) + 1,) * 2)
    taken = np.zeros(_raster_shape(half), bool)
    # Keep single objects near the middle; groups need room.
    spread = 0.3 * half if len(objs) == 1 else 0.55 * half
    poses = []
    for k, obj in enumerate(objs):
        for _ in range(tries):
            yaw = rng.uniform(0, 2 * np.pi) if yaws is None else yaws[k]
            pose = yaw_pose(yaw, *rng.uniform(-spread, spread))
            if rests is not None:
                pose = pose @ rests[k]
            xy = transform_points(pose, obj.vertices)[:, :2]
            if np.any(np.abs(xy) > half - margin):
                continue
            fp = _footprint(obj, pose, half)
            if not np.any(fp & taken):
                taken |= cv2.dilate(fp.astype(np.uint8), grow).astype(bool)
                poses.append(pose)
                break
        else:
            raise InputError(
                f"could not place {len(objs)} objects apart on a {tuple(table_size)} m table in {tries} tries"
            )
    return np.stack(poses)


def _in_view(objs, poses, camera_pose, intrinsics: Intrinsics, border: float) -> bool:
    for obj, pose in zip(objs, poses):
        p = transform_points(camera_pose @ pose, obj.vertices)
        if np.any(p[:, 2] < 0.05):
            return False
        u = intrinsics.fx * p[:, 0] / p[:, 2] + intrinsics.cx
        v = intrinsics.fy * p[:, 1] / p[:, 2] + intrinsics.cy
        if u.min() < border or v.min() < border:
            return False
        if u.max() > intrinsics.width - border or v.max() > intrinsics.height - border:
            return False
    return True


def _camera_around(
    target: np.ndarray, rng: np.random.Generator, distance: tuple[float, float], elevation_deg: tuple[float, float],
    azimuth: float | None = None,
) -> np.ndarray:
    az = rng.uniform(0, 2 * np.pi) if azimuth is None else azimuth
    el = np.deg2rad(rng.uniform(*elevation_deg))
    d = rng.uniform(*distance)
    eye = target + d * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return look_at(eye, target)


def _random_light(rng: np.random.Generator) -> Light:
    az, el = rng.uniform(0, 2 * np.pi), np.deg2rad(rng.uniform(40, 75))
    direction = -np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return Light(tuple(direction), ambient=float(rng.uniform(0.3, 0.42)), diffuse=float(rng.uniform(0.6, 0.8)))


def _bbox_center(obj: SimObject, pose: np.ndarray) -> np.ndarray:
    p = transform_points(pose, obj.vertices)
    return 0.5 * (p.min(0) + p.max(0))


def _check_rests(objs: Sequence[SimObject], rests) -> list[np.ndarray]:
    if len(rests) != len(objs):
        raise InputError(f"got {len(rests)} rests for {len(objs)} objects")
    checked = []
    for k, (obj, rest) in enumerate(zip(objs, rests)):
        rest = check_pose(rest, f"rests[{k}]")
        low = float(transform_points(rest, obj.vertices)[:, 2].min())
        if abs(low) > 1e-6:
            raise InputError(f"rests[{k}] puts {obj.name!r} with its lowest point at z = {low:.4g} m, not on z = 0")
        checked.append(rest)
    return checked


def make_scene(
    objects: Sequence[str | SimObject] | None = None,
    seed: int = 0,
    num_objects: int | None = None,
    *,
    intrinsics: Intrinsics | None = None,
    distance: tuple[float, float] = (0.6, 0.9),
    elevation_deg: tuple[float, float] = (45.0, 60.0),
    backdrop: Backdrop = Backdrop(),
    margin: float = 0.02,
    tries: int = 200,
    yaws: Sequence[float] | None = None,
    rests: Sequence[Float[np.ndarray, "4 4"]] | None = None,
) -> Scene:
    """A random table-top scene, deterministic in ``seed``.

    objects:     catalog names or :class:`SimObject` s to place; ``None`` draws ``num_objects``
                 distinct catalog instances (``num_objects`` itself drawn from 1..3 when ``None``).
    distance, elevation_deg: ranges of the camera's distance (m) to the objects' centre and of its
                 elevation above the table (degrees); the azimuth is uniform. The camera is redrawn
                 (and moved back if needed) until every object is fully in view.
    margin:      minimum gap (m) between object footprints.
    yaws:        fixed rotations (radians, about the vertical) of the objects, in order; random
                 when ``None``. Positions are random either way.
    rests:       per object, a rigid (4, 4) rest transform applied before the yaw: the object
                 frame → a frame where the object lies on z = 0 (e.g. ``families.rest_poses``);
                 ``None`` stands every object upright as built.

    Raises InputError for unknown objects, an impossible count, a rest that does not put its
    object on the table, or objects that do not fit.
    """
    rng = np.random.default_rng(seed)
    intrinsics = intrinsics or default_intrinsics()
    if objects is None:
        names = instance_names()
        n = int(rng.integers(1, 4)) if num_objects is None else int(num_objects)
        if not 1 <= n <= len(names):
            raise InputError(f"num_objects must be in 1..{len(names)}, got {num_objects}")
        objects = [names[i] for i in rng.choice(len(names), n, replace=False)]
    elif num_objects is not None and num_objects != len(objects):
        raise InputError(f"num_objects={num_objects} but {len(objects)} objects were given")
    if len(objects) == 0:
        raise InputError("make_scene needs at least one object")
    objs = [_resolve(o) for o in objects]
    if yaws is not None and len(yaws) != len(objs):
        raise InputError(f"got {len(yaws)} yaws for {len(objs)} objects")
    if rests is not None:
        rests = _check_rests(objs, rests)
    poses = _place(objs, rng, backdrop.table_size, margin, tries, yaws, rests)
    target = np.mean([_bbox_center(o, p) for o, p in zip(objs, poses)], axis=0)
    dist = tuple(distance)
    for _ in range(200):
        camera_pose = _camera_around(target, rng, dist, elevation_deg)
        if _in_view(objs, poses, camera_pose, intrinsics, border=8):
            break
        dist = (dist[0] * 1.01, dist[1] * 1.01)
    else:
        raise InputError(f"could not fit the objects {[o.name for o in objs]} in the camera's view")
    return compose_scene(
        objs, poses, camera_pose, intrinsics, backdrop=backdrop, light=_random_light(rng), seed=seed
    )


def exemplar_views(
    instance: str | SimObject,
    n: int = 5,
    seed: int = 0,
    *,
    intrinsics: Intrinsics | None = None,
    elevation_deg: tuple[float, float] = (25.0, 65.0),
) -> tuple[Scene, ...]:
    """``n`` photos of one object alone, away from any benchmark scene (paper section 7).

    Each view is a one-object :class:`Scene` on :data:`EXEMPLAR_BACKDROP` (another support and
    background) with its own light; cameras spread evenly in azimuth around the object, close enough that it fills a good part of the frame. The mask is ``view.mask(0)``.
    """
    if n < 1:
        raise InputError(f"exemplar_views needs n >= 1, got {n}")
    obj = _resolve(instance)
    rng = np.random.default_rng([seed, 7919])
    intrinsics = intrinsics or default_intrinsics()
    views = []
    # One yaw for all views so the evenly spread cameras see the object from all sides.
    pose = yaw_pose(rng.uniform(0, 2 * np.pi))
    center = _bbox_center(obj, pose)
    radius = 0.5 * np.linalg.norm(np.ptp(obj.vertices, axis=0))
    base = max(0.35, 2.9 * radius)
    for k in range(n):
        az = 2 * np.pi * k / n + rng.uniform(-0.3, 0.3)
        dist = (base, 1.1 * base)
        for _ in range(100):
            camera_pose = _camera_around(center, rng, dist, elevation_deg, azimuth=az)
            if _in_view([obj], pose[None], camera_pose, intrinsics, border=4):
                break
            dist = (dist[0] * 1.03, dist[1] * 1.03)
        else:
            raise InputError(f"could not fit {obj.name!r} in an exemplar view")
        views.append(
            compose_scene(
                [obj], pose[None], camera_pose, intrinsics,
                backdrop=EXEMPLAR_BACKDROP, light=_random_light(rng), seed=seed * 101 + k,
            )
        )
    return tuple(views)


def scribbles_from_parts(
    view: Scene,
    part: int | str,
    *,
    object_index: int = 0,
    erosion: float = 0.4,
    num_strokes: int = 2,
    points_per_stroke: int = 4,
    thickness: int = 3,
    seed: int = 0,
) -> Bool[np.ndarray, "H W"]:
    """A sparse scribble inside one part of one object, as a user would draw it.

    The part's visible mask is eroded to its core (pixels at least ``erosion`` × the part's
    largest inscribed radius from its border); ``num_strokes`` polylines of
    ``points_per_stroke`` random core points, ordered along the core's main axis, are drawn
    ``thickness`` pixels wide and clipped to the core. The result is a strict subset of the part
    mask. Raises InputError when the part is not visible in ``view``.
    """
    mask = view.part_mask(object_index, part).astype(np.uint8)
    obj = view.objects[object_index].object
    if not mask.any():
        raise InputError(f"part {part!r} of object {object_index} ({obj.name!r}) is not visible in this view")
    if not 0 <= erosion < 1:
        raise InputError(f"erosion must be in [0, 1), got {erosion}")
    dist = cv2.distanceTransform(mask, cv2.DIST_L2, 5)
    core = dist >= max(1.0, erosion * float(dist.max()))
    if not core.any():
        core = dist >= float(dist.max())
    ys, xs = np.nonzero(core)
    pts = np.stack([xs, ys], 1).astype(np.float64)
    centred = pts - pts.mean(0)
    axis = np.linalg.svd(centred, full_matrices=False)[2][0] if len(pts) > 1 else np.array([1.0, 0.0])
    rng = np.random.default_rng([seed, object_index, obj.part_index(part)])
    canvas = np.zeros(mask.shape, np.uint8)
    for _ in range(num_strokes):
        pick = pts[rng.choice(len(pts), min(points_per_stroke, len(pts)), replace=False)]
        pick = pick[np.argsort(pick @ axis)]
        cv2.polylines(canvas, [np.round(pick).astype(np.int32)], False, 1, thickness)
    return (canvas > 0) & core


class MemoryInput(NamedTuple):
    """What the memory builder needs for one instance (paper section 4, A.3.1).

    vertices, normals:  (V, 3) object frame, metres / unit outward normals.
    triangles:          (T, 3) int32; triangle_parts (T,) int32 part labels.
    views:              the exemplar views (images, depth, masks, intrinsics).
    object_to_camera:   (n, 4, 4) pose of the object frame in each view's camera frame.
    """

    vertices: Float[np.ndarray, "V 3"]
    normals: Float[np.ndarray, "V 3"]
    triangles: Int[np.ndarray, "T 3"]
    triangle_parts: Int[np.ndarray, " T"]
    views: tuple[Scene, ...]
    object_to_camera: Float[np.ndarray, "n 4 4"]


def memory_input(views: Sequence[Scene], object_index: int = 0) -> MemoryInput:
    """The mesh of the object shown in ``views`` and its pose in each view.

    Raises InputError when the views do not all show the same object at ``object_index``.
    """
    if not views:
        raise InputError("memory_input needs at least one view")
    obj = views[0].objects[views[0].check_object(object_index)].object
    for i, v in enumerate(views):
        if v.objects[v.check_object(object_index)].object is not obj:
            raise InputError(f"view {i} shows {v.names[object_index]!r}, view 0 shows {obj.name!r}")
    return MemoryInput(
        vertices=obj.vertices,
        normals=obj.vertex_normals(),
        triangles=obj.triangles,
        triangle_parts=obj.triangle_parts,
        views=tuple(views),
        object_to_camera=np.stack([v.objects[object_index].object_to_camera for v in views]),
    )


class BenchmarkCase(NamedTuple):
    """One grasp query of the benchmark: grasp ``part`` of object 0 in ``scene``.

    annotated_instance: the instance whose exemplar views describe the task (the category's first);
    when it differs from ``instance`` the case tests category-level generalisation.
    """

    scene: Scene
    category: str
    instance: str
    annotated_instance: str
    pose_index: int
    target_object: int
    part: int
    part_name: str


def benchmark_scenes(
    seed: int = 0,
    *,
    poses: int = 4,
    second_instance: bool = True,
    intrinsics: Intrinsics | None = None,
    min_part_pixels: int = 200,
) -> Iterator[BenchmarkCase]:
    """The affordance benchmark (paper section 7), deterministic in ``seed``.

    For each of the 3 categories, its first (annotated) instance alone on the table in ``poses``
    poses, each asked for the category's two ``BENCHMARK_PARTS`` (3 × 4 × 2 = 24 cases on 12
    scenes), then the same for the category's second instance (another 24 cases on 12 scenes)
    when ``second_instance``. Pose k turns the object by a yaw drawn from the k-th of ``poses``
    equal sectors, so the poses differ; a scene is redrawn until both benchmark parts show at
    least ``min_part_pixels`` pixels (per 640×480; scaled with the image area). Scenes are
    rendered lazily (default 640×480 ``intrinsics``); the two cases of a scene share it.
    Exemplar views for the task: ``exemplar_views(case.annotated_instance, 5, seed)``.
    """
    intrinsics = intrinsics or default_intrinsics()
    need = max(1, round(min_part_pixels * intrinsics.width * intrinsics.height / (640 * 480)))
    for c, (category, names) in enumerate(CATALOG.items()):
        for i, name in enumerate(names[: 2 if second_instance else 1]):
            obj = make_object(name)
            parts = [obj.part_index(p) for p in BENCHMARK_PARTS[category]]
            for k in range(poses):
                for attempt in range(50):
                    sub = np.random.SeedSequence([seed, c, i, k, attempt])
                    scene_seed = int(sub.generate_state(1)[0])
                    yaw = 2 * np.pi * (k + np.random.default_rng(sub).uniform()) / poses
                    scene = make_scene([obj], seed=scene_seed, intrinsics=intrinsics, yaws=[yaw])
                    if all(scene.part_mask(0, p).sum() >= need for p in parts):
                        break
                else:
                    raise InputError(f"no view of {name!r} in pose {k} shows both benchmark parts")
                for p in parts:
                    yield BenchmarkCase(scene, category, name, names[0], k, 0, p, obj.part_names[p])
