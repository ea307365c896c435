"""Splits, scenes and cases of the grasp benchmark over the object families.

Splits (:data:`SPLITS`):

- ``"train"``: the eight train families, instance seeds below 1000.
- ``"heldout"``: new instances (seeds >= 1000) of the train families, plus the two held-out
  families (scrubbing brush, tool case), which never appear in ``"train"``.

In each split every family has one *annotated* instance (:func:`annotated_instance`: the one a
task is described from, its exemplar views, scribbles and mesh) and *second* instances, never
annotated, drawn per scene.

A scene (:func:`plan_scene`, rendered by :func:`split_cases`) holds 1-4 objects of distinct
families of the split, each the annotated instance or (half the time) a second one, upright or
(half the time, where the family can lie) lying, at random yaws and positions without overlap;
optional distractors that no case asks about; a camera at a uniform azimuth, 30-75° elevation,
moved back until every object is fully in view. Each (object, asked part) whose part shows at
least ``min_part_pixels`` valid depth pixels is a case; placement and camera are redrawn until
all asked parts show, deterministically in the seed.

Depth noise (:class:`DepthNoise`, :func:`noisy_depth`): Gaussian axial noise growing with depth
and missing pixels at grazing angles, as structured-light and active-stereo sensors show.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Iterator, NamedTuple

import numpy as np
from jaxtyping import Float

from vimex_jax.errors import InputError
from vimex_jax.sim.families import (
    FAMILIES,
    HELDOUT_FAMILIES,
    TRAIN_FAMILIES,
    family,
    make_distractor,
    make_instance,
    rest_poses,
)
from vimex_jax.sim.objects import SimObject
from vimex_jax.sim.render import Backdrop, Intrinsics, default_intrinsics, pixel_rays
from vimex_jax.sim.scenes import Scene, make_scene

SPLITS = ("train", "heldout")

#: The annotated instance's seed per split; second instances take seeds in the split's range.
ANNOTATED_SEED = {"train": 0, "heldout": 1000}
SECOND_SEEDS = {"train": (1, 1000), "heldout": (1001, 2000)}

#: A table large enough for four objects and two distractors apart.
TABLE = Backdrop(table_size=(1.4, 1.0))

#: Camera distance (m) to the objects' centre before it is moved back to fit them, and elevation.
CAMERA_DISTANCE = (0.6, 0.9)
CAMERA_ELEVATION_DEG = (30.0, 75.0)


def _check_split(split: str) -> str:
    if split not in SPLITS:
        raise InputError(f"unknown split {split!r}; known: {SPLITS}")
    return split


def split_families(split: str) -> tuple[str, ...]:
    """The families whose objects appear in ``split``."""
    return TRAIN_FAMILIES if _check_split(split) == "train" else TRAIN_FAMILIES + HELDOUT_FAMILIES


def split_of_seed(seed: int) -> str:
    """The split an instance seed belongs to: ``"train"`` below 1000, ``"heldout"`` from 1000."""
    if seed < 0:
        raise InputError(f"instance seed must be >= 0, got {seed}")
    return "train" if seed < ANNOTATED_SEED["heldout"] else "heldout"


def annotated_instance(name: str, split: str) -> SimObject:
    """The instance of family ``name`` a task is described from in ``split``.

    Raises InputError for an unknown family or split, or a family not in the split.
    """
    family(name)
    if name not in split_families(split):
        raise InputError(f"family {name!r} is not in split {split!r}; its families: {split_families(split)}")
    return make_instance(name, ANNOTATED_SEED[split])


# -- depth noise ----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class DepthNoise:
    """A depth-sensor noise model.

    Axial noise: Gaussian with standard deviation ``sigma(z) = a + b (z - z0)²`` metres at depth
    z metres. The defaults are the fit of Nguyen, Izadi and Lovell (3DIMPVT 2012, "Modeling
    Kinect sensor noise for improved 3D reconstruction and tracking") for a Kinect at surface
    angles below 60°: 1.2 mm at 0.4 m, 1.5 mm at 0.8 m, 3.6 mm at 1.5 m; ``z0 = 0`` gives the
    plain ``a + b z²`` form. Active-stereo RealSense D4xx cameras also grow as z².

    Missing pixels: the angle θ between the viewing ray and the surface normal decides whether a
    pixel keeps its depth: below ``drop_start_deg`` always, above ``drop_end_deg`` never, with
    a linear ramp in between (the probability of losing the pixel grows from 0 to 1). Both
    sensors lose returns on surfaces seen nearly edge-on.
    """

    a: float = 0.0012
    b: float = 0.0019
    z0: float = 0.4
    drop_start_deg: float = 70.0
    drop_end_deg: float = 85.0

    def __post_init__(self):
        if self.a < 0 or self.b < 0:
            raise InputError(f"depth noise a and b must be >= 0, got a={self.a}, b={self.b}")
        if not 0 <= self.drop_start_deg < self.drop_end_deg <= 90:
            raise InputError(
                f"depth noise needs 0 <= drop_start_deg < drop_end_deg <= 90, got "
                f"{self.drop_start_deg} and {self.drop_end_deg}"
            )

    def sigma(self, z: np.ndarray) -> np.ndarray:
        """Standard deviation (m) of the axial noise at depth ``z`` (m)."""
        return self.a + self.b * (np.asarray(z) - self.z0) ** 2


def grazing_angle(normals: Float[np.ndarray, "H W 3"], intrinsics: Intrinsics) -> Float[np.ndarray, "H W"]:
    """Degrees between each pixel's viewing ray and its camera-frame surface normal (90 on misses)."""
    rays = pixel_rays(intrinsics).astype(np.float64)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    n = np.asarray(normals, np.float64)
    length = np.linalg.norm(n, axis=-1)
    cos = np.abs(np.einsum("hwc,hwc->hw", rays, n)) / np.maximum(length, 1e-12)
    return np.where(length > 0, np.degrees(np.arccos(np.clip(cos, 0, 1))), 90.0)


def noisy_depth(
    depth: Float[np.ndarray, "H W"],
    normals: Float[np.ndarray, "H W 3"],
    intrinsics: Intrinsics,
    seed: int,
    noise: DepthNoise = DepthNoise(),
) -> Float[np.ndarray, "H W"]:
    """``depth`` (m, 0 = missing) with axial noise and grazing-angle dropouts, deterministic in seed.

    Missing pixels stay missing; noisy values are kept positive.
    """
    depth = np.asarray(depth, np.float32)
    if depth.shape != tuple(normals.shape[:2]) or depth.shape != (intrinsics.height, intrinsics.width):
        raise InputError(
            f"depth {depth.shape} and normals {tuple(normals.shape)} must match the {intrinsics.height}x"
            f"{intrinsics.width} intrinsics"
        )
    rng = np.random.default_rng([seed, 31337])
    valid = depth > 0
    noisy = depth + (noise.sigma(depth) * rng.standard_normal(depth.shape)).astype(np.float32)
    theta = grazing_angle(normals, intrinsics)
    lose = np.clip((theta - noise.drop_start_deg) / (noise.drop_end_deg - noise.drop_start_deg), 0, 1)
    keep = valid & (rng.uniform(size=depth.shape) >= lose) & (noisy > 0)
    return np.where(keep, noisy, 0).astype(np.float32)


# -- scenes and cases -----------------------------------------------------------------------------


class ScenePlan(NamedTuple):
    """What a scene holds, drawn before any placement (redraws keep it).

    families, seeds, annotated, pose_kinds, rests: per benchmark object, in scene order; a rest
    is the (4, 4) transform that puts the object on the table (see ``families.rest_poses``).
    distractor_seeds: seeds of the distractor objects placed after them.
    """

    families: tuple[str, ...]
    seeds: tuple[int, ...]
    annotated: tuple[bool, ...]
    pose_kinds: tuple[str, ...]
    rests: tuple[np.ndarray, ...]
    distractor_seeds: tuple[int, ...]

    def objects(self) -> list[SimObject]:
        """The benchmark objects, then the distractors."""
        objs = [make_instance(f, s) for f, s in zip(self.families, self.seeds)]
        return objs + [make_distractor(s) for s in self.distractor_seeds]

    @property
    def num_asked(self) -> int:
        """Cases the scene gives when every asked part shows."""
        return sum(len(FAMILIES[f].asked_parts) for f in self.families)


def _check_count(value, name: str, low: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise InputError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


def plan_scene(split: str, scene_index: int, seed: int = 0, *, distractors: bool = False) -> ScenePlan:
    """The contents of scene ``scene_index`` of ``split``, deterministic in ``seed``."""
    names = split_families(split)
    scene_index, seed = _check_count(scene_index, "scene_index"), _check_count(seed, "seed")
    rng = np.random.default_rng([seed, SPLITS.index(split), scene_index])
    n = int(rng.integers(1, 5))
    chosen = [names[i] for i in rng.choice(len(names), n, replace=False)]
    seeds, annotated, kinds, rests = [], [], [], []
    for name in chosen:
        second = bool(rng.random() < 0.5)
        s = int(rng.integers(*SECOND_SEEDS[split])) if second else ANNOTATED_SEED[split]
        poses = _rests(name, s)
        lying = [p for p in poses if p.kind == "lying"]
        pick = lying[int(rng.integers(len(lying)))] if lying and rng.random() < 0.5 else poses[0]
        seeds.append(s)
        annotated.append(not second)
        kinds.append(pick.kind)
        rests.append(pick.transform)
    extra = tuple(int(s) for s in rng.integers(0, 1 << 30, int(rng.integers(1, 3)))) if distractors else ()
    return ScenePlan(tuple(chosen), tuple(seeds), tuple(annotated), tuple(kinds), tuple(rests), extra)


@functools.lru_cache(maxsize=1024)
def _rests(name: str, seed: int):
    poses = rest_poses(make_instance(name, seed), lying=FAMILIES[name].can_lie)
    if poses[0].kind != "upright":
        raise InputError(f"instance {seed} of {name!r} cannot stand upright")
    return poses


class SplitCase(NamedTuple):
    """One benchmark query: grasp part ``part`` of object ``target_object`` in ``scene``.

    annotated:   whether the object is the split's annotated instance of its family (else a
                 second instance: category-level generalisation).
    pose_kind:   ``"upright"`` or ``"lying"``.
    """

    scene: Scene
    split: str
    scene_index: int
    target_object: int
    family: str
    instance_seed: int
    annotated: bool
    part: int
    part_name: str
    pose_kind: str


def _visible(scene: Scene, plan: ScenePlan, need: int) -> list[tuple[int, int]]:
    """(object, part) pairs of asked parts with at least ``need`` valid depth pixels."""
    shown = []
    for k, name in enumerate(plan.families):
        obj = scene.objects[k].object
        for part in FAMILIES[name].asked_parts:
            p = obj.part_index(part)
            if int((scene.part_mask(k, p) & (scene.depth > 0)).sum()) >= need:
                shown.append((k, p))
    return shown


def split_cases(
    split: str,
    *,
    scenes: int,
    seed: int = 0,
    intrinsics: Intrinsics | None = None,
    depth_noise: bool | DepthNoise = True,
    distractors: bool = False,
    min_part_pixels: int = 150,
    redraws: int = 20,
) -> Iterator[SplitCase]:
    """The cases of ``scenes`` scenes of ``split``, rendered lazily, deterministic in ``seed``.

    depth_noise:     ``True`` for :class:`DepthNoise` defaults, ``False`` for clean depth, or a
                     model of its own.
    min_part_pixels: pixels (per 640×480, scaled with the image area) an asked part must show
                     with valid depth to make a case.
    redraws:         placements and cameras tried per scene until every asked part shows; after
                     that the try showing the most asked parts is kept and only its shown parts
                     become cases.

    The cases of a scene share one :class:`Scene`. Raises InputError (at the call, not at the
    first case) for an unknown split or a bad count.
    """
    _check_split(split)
    scenes, seed = _check_count(scenes, "scenes"), _check_count(seed, "seed")
    redraws = _check_count(redraws, "redraws", 1)
    _check_count(min_part_pixels, "min_part_pixels", 1)
    intrinsics = intrinsics or default_intrinsics()
    noise = DepthNoise() if depth_noise is True else depth_noise or None
    need = max(1, round(min_part_pixels * intrinsics.width * intrinsics.height / (640 * 480)))
    return _cases(split, scenes, seed, intrinsics, noise, distractors, need, redraws)


def _cases(split, scenes, seed, intrinsics, noise, distractors, need, redraws) -> Iterator[SplitCase]:
    for index in range(scenes):
        plan = plan_scene(split, index, seed, distractors=distractors)
        objs = plan.objects()
        rests = list(plan.rests) + [np.eye(4)] * len(plan.distractor_seeds)
        best, best_shown = None, []
        for attempt in range(redraws):
            scene_seed = int(np.random.SeedSequence([seed, SPLITS.index(split), index, attempt]).generate_state(1)[0])
            try:
                scene = make_scene(
                    objs, seed=scene_seed, intrinsics=intrinsics, distance=CAMERA_DISTANCE,
                    elevation_deg=CAMERA_ELEVATION_DEG, backdrop=TABLE, rests=rests,
                )
            except InputError:  # the objects did not fit apart on the table this time: redraw
                continue
            if noise is not None:
                depth = noisy_depth(scene.depth, scene.normals, intrinsics, scene_seed, noise)
                scene = dataclasses.replace(scene, depth=depth)
            shown = _visible(scene, plan, need)
            if best is None or len(shown) > len(best_shown):
                best, best_shown = scene, shown
            if len(shown) == plan.num_asked:
                break
        for k, p in best_shown:
            yield SplitCase(
                best, split, index, k, plan.families[k], plan.seeds[k], plan.annotated[k], p,
                objs[k].part_names[p], plan.pose_kinds[k],
            )
