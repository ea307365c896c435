"""A task described from synthetic exemplars, run on synthetic scenes and graded (paper sections 4–7).

What a user does with a real robot, done with :mod:`vimex_jax.sim` so it runs anywhere:

1. describe (section 4): for every annotated instance, ``views`` exemplar photos away from the
   scene are the positives; scribbles drawn inside one instance's part labels
   (``sim.scribbles_from_parts``) give the parts; the instance's mesh and the posed photos give
   the memory records (antipodal distances, A.3.1); a small negative store is featurized from
   other synthetic objects and from background crops, and its statistics give ``c_mean`` and
   every part's ``c_A``;
2. infer: :class:`~vimex_jax.engine.Engine` on each scene;
3. grade: detections are matched to the ground-truth objects by mask overlap, and each
   detection's best grasp per part is judged by the sim referee (antipodal, collision-free,
   on the part; ``sim.GraspEvaluator``);
4. write: pictures (detections with their nearest exemplars, part heatmaps, grasps), the grasps
   as JSON and graspnet arrays, and the point cloud with grippers (:func:`write_outputs`).

The task's objects are named by category ("mug"), so a second instance of the category is
found as the same object.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Callable, NamedTuple, Sequence

import numpy as np

from vimex_jax.errors import InputError
from vimex_jax.memory import ANTIPODAL_EDGES

#: Object name → the picture of each exemplar, for thumbnails: {object: {image name: thumbnail}}.
Thumbnails = dict


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """Sizes of the demo (and of the grasp benchmark).

    instances:      annotated catalog instances; the task object is named by the category.
    views:          exemplar photos per instance (positives, scribbles and memory).
    image_size:     (H, W) of exemplar views and scenes.
    negative_instances: instances featurized as store negatives (None: every catalog instance
                    whose category is not in the task).
    backgrounds:    background crops (table, wall) added to the store.
    particles:      grasp particles per detection (weighed once for each of its parts).
    voxels:         the object grid shape.
    max_proposals:  mask slots per scene.
    k:              K of the any-top-K rule.
    seed:           exemplar views, scribbles and negatives.
    category_positives: also add the exemplar views of every other catalog instance of each
                    annotated instance's category as positives of its object; scribbles and
                    the memory still come from the annotated instance only (the paper's
                    real-world protocol, section 7: objects are defined by images, "annotations
                    solely come from the images of one instance"). The engine then holds
                    ``views × instances per category`` positives.
    scan_labels:    also label the scan's samples with their parts from the scribbles
                    (``memory.scribble_parts`` of the strokes back-projected with the views'
                    depth; ``TaskDescription.set_shape_parts``), which the engine then reads
                    instead of the samples' descriptors where a fit barely stretches the scan
                    (``ShapeCompletion.label_stretch``: the annotated instance itself;
                    ``benchmarks/grasp_sim.md`` has its measurements).
    """

    instances: tuple[str, ...] = ("mug_red", "drill_red")
    views: int = 5
    image_size: tuple[int, int] = (480, 640)
    negative_instances: tuple[str, ...] | None = None
    backgrounds: int = 16
    particles: int = 1024
    voxels: tuple[int, int, int] = (32, 32, 32)
    max_proposals: int = 6
    k: int = 3
    seed: int = 0
    category_positives: bool = False
    scan_labels: bool = True

    def __post_init__(self):
        from vimex_jax.sim import CATALOG

        known = {n for names in CATALOG.values() for n in names}
        for name in tuple(self.instances) + tuple(self.negative_instances or ()):
            if name not in known:
                raise InputError(f"unknown sim instance {name!r}; known: {', '.join(sorted(known))}")
        if not self.instances:
            raise InputError("DemoConfig.instances needs at least one instance")
        cats = [category_of(n) for n in self.instances]
        if len(set(cats)) != len(cats):
            raise InputError(f"DemoConfig.instances {self.instances} must be of different categories")
        if self.views < 1 or self.particles < 2 or self.max_proposals < 1 or self.k < 1:
            raise InputError("DemoConfig views, max_proposals and k must be >= 1 and particles >= 2")

    @property
    def intrinsics(self):
        from vimex_jax.sim import default_intrinsics

        h, w = self.image_size
        return default_intrinsics(width=w, height=h, focal=600.0 * w / 640.0)


def category_of(instance: str) -> str:
    """The catalog category of an instance name ("mug_red" → "mug")."""
    from vimex_jax.sim import CATALOG

    for category, names in CATALOG.items():
        if instance in names:
            return category
    raise InputError(f"{instance!r} is not a sim catalog instance")


class DemoTask(NamedTuple):
    """A described task and what was used to describe it.

    task: the :class:`~vimex_jax.task.TaskDescription`; negatives: the in-memory store
    (``recognition.source.ArraySource``) with ids 0..M-1; negative_names: a name per store row;
    views: {object: exemplar scenes}; thumbnails: {object: {image name: (64, 64, 3) uint8}}
    and ``thumbnails["negatives"]``: {store id: thumbnail}.
    """

    task: Any
    negatives: Any
    negative_names: list
    views: dict
    thumbnails: Thumbnails


def _describe(featurizer, rgbs, masks, batch: int = 8):
    """Descriptors of equally sized images in fixed batches (one compilation)."""
    glb, spatial, offset, scale, valid = [], [], [], [], []
    n = len(rgbs)
    for s in range(0, n, batch):
        idx = list(range(s, min(s + batch, n)))
        idx += [idx[-1]] * (batch - len(idx))
        desc, tr = featurizer.describe(np.stack([rgbs[i] for i in idx]), np.stack([masks[i] for i in idx]))
        k = min(batch, n - s)
        glb.append(np.asarray(desc.glb[:k]))
        spatial.append(np.asarray(desc.spatial[:k]))
        offset.append(np.asarray(tr.offset[:k]))
        scale.append(np.asarray(tr.scale[:k]))
        valid.append(np.asarray(tr.valid[:k]))
    from vimex_jax.features.preprocess import CropTransform

    tr = CropTransform(np.concatenate(offset), np.concatenate(scale), np.concatenate(valid))
    return np.concatenate(glb), np.concatenate(spatial), tr


def _background_crops(config: DemoConfig, n: int, seed: int):
    """``n`` square masks over table and wall pixels of object-free parts of synthetic scenes."""
    from vimex_jax.sim import make_scene

    rng = np.random.default_rng([seed, 31])
    rgbs, masks = [], []
    h, w = config.image_size
    scene = None
    for k in range(n):
        if k % 4 == 0:
            scene = make_scene(seed=int(rng.integers(1 << 30)), num_objects=1, intrinsics=config.intrinsics)
        free = scene.object_ids < 0
        for _ in range(50):
            side = int(rng.integers(min(h, w) // 6, min(h, w) // 2))
            y, x = int(rng.integers(0, h - side)), int(rng.integers(0, w - side))
            m = np.zeros((h, w), bool)
            m[y:y + side, x:x + side] = True
            if free[m].mean() > 0.97:
                break
        rgbs.append(scene.rgb)
        masks.append(m & free)
    return rgbs, masks


def negative_instances(config: DemoConfig) -> tuple[str, ...]:
    """The instances featurized as negatives: ``config.negative_instances``, or by default every
    catalog instance whose category is not in the task."""
    from vimex_jax.sim import CATALOG

    if config.negative_instances is not None:
        return tuple(config.negative_instances)
    cats = {category_of(n) for n in config.instances}
    return tuple(n for c, names in CATALOG.items() if c not in cats for n in names)


def negative_store(featurizer, config: DemoConfig, instances: Sequence | None = None, progress: Callable | None = None):
    """The demo's negative store: exemplar-like views of the negative ``instances`` (catalog
    names or ``sim.SimObject`` s; default :func:`negative_instances`) and background crops.
    Returns (ArraySource, NegativeStats, names, thumbnails {id: image})."""
    from vimex_jax import visualize
    from vimex_jax.recognition import stats as stats_mod
    from vimex_jax.recognition.source import ArraySource
    from vimex_jax.sim import exemplar_views

    rgbs, masks, labels = [], [], []
    for instance in negative_instances(config) if instances is None else instances:
        name = instance if isinstance(instance, str) else instance.name
        for k, v in enumerate(exemplar_views(instance, config.views, seed=config.seed + 1000, intrinsics=config.intrinsics)):
            rgbs.append(v.rgb)
            masks.append(v.mask(0))
            labels.append(f"{name}_{k}")
        if progress:
            progress(1)
    brgb, bmask = _background_crops(config, config.backgrounds, config.seed)
    rgbs += brgb
    masks += bmask
    labels += [f"background_{k}" for k in range(len(brgb))]
    glb, spatial, _ = _describe(featurizer, rgbs, masks)
    spatial = spatial.reshape(len(glb), -1, glb.shape[1])
    source = ArraySource(glb, spatial, name="demo negatives")
    stats = stats_mod.accumulate(stats_mod.NegativeStats.empty(glb.shape[1]), spatial)
    thumbs = {i: visualize.thumbnail(r, m) for i, (r, m) in enumerate(zip(rgbs, masks))}
    return source, stats, labels, thumbs


def _posed_views(views, mi, spatial, transforms):
    """The exemplar ``views`` as ``memory.PosedView`` of their instance's mesh (``mi``, its
    ``sim.memory_input``), with the descriptors ``spatial`` and crop ``transforms``."""
    from vimex_jax import memory
    from vimex_jax.features.preprocess import CropTransform

    return [
        memory.PosedView(spatial[k], CropTransform(transforms.offset[k], transforms.scale[k], transforms.valid[k]),
                         v.intrinsics.to_camera(), mi.object_to_camera[k].astype(np.float32), v.depth)
        for k, v in enumerate(views)
    ]


def view_scribbles(views, part: str, seed: int) -> list:
    """The demo's scribbles of ``part`` on its exemplar ``views``: ``(k, mask)`` for each view k
    where the part shows (``sim.scribbles_from_parts``, seeded ``seed + k``)."""
    from vimex_jax.sim import scribbles_from_parts

    return [(k, scribbles_from_parts(v, part, seed=seed + k))
            for k, v in enumerate(views) if v.part_mask(0, part).any()]


def _antipodal_options(mi) -> dict:
    """How the demo measures antipodal distances on an instance's mesh (``mi``, its
    ``sim.memory_input``), for its memory records and its scan's samples alike: across hollows
    within the gripper's opening, stopping at another part, as distance modes."""
    from vimex_jax import memory
    from vimex_jax.grasp.gripper import GripperConfig

    return dict(max_width=GripperConfig().max_opening, triangle_parts=mi.triangle_parts, modes=memory.ANTIPODAL_EDGES)


def _memory_records(featurizer, posed, mi, capacity: int):
    """Memory records of the instance seen in the ``posed`` views (A.3.1; ``mi`` its
    ``sim.memory_input``), compacted to ``capacity``."""
    from vimex_jax import memory

    mem = memory.memory_from_mesh((mi.vertices, mi.triangles), posed, featurizer.patch_size, featurizer.stride,
                                  samples=4 * capacity, **_antipodal_options(mi))
    valid = np.flatnonzero(np.asarray(mem.valid))
    if len(valid) > capacity:  # keep an even spread of the records
        keep = np.zeros(len(mem.valid), bool)
        keep[valid[np.linspace(0, len(valid) - 1, capacity).astype(int)]] = True
        mem = memory.Memory(mem.descriptors, mem.metadata, keep)
    return memory.pool_memories([mem], capacity)


def benchmark_parts(instance: str) -> tuple[str, ...]:
    """The parts a task annotates on ``instance``: the benchmark's two (sim.BENCHMARK_PARTS)."""
    from vimex_jax.sim import BENCHMARK_PARTS

    return BENCHMARK_PARTS[category_of(instance)]


class Annotation(NamedTuple):
    """One task object described from one instance (module doc, step 1).

    name:     the task object's name.
    instance: the annotated instance (a catalog name or a ``sim.SimObject``): its exemplar views
              are the positives, its scribbles the parts, its mesh the memory and the scan.
    parts:    the parts scribbled on it.
    peers:    other instances whose exemplar views are also positives of the object.
    """

    name: str
    instance: Any
    parts: tuple[str, ...]
    peers: tuple = ()


def catalog_annotations(config: DemoConfig) -> list[Annotation]:
    """``config.instances`` as annotations: named by category, the benchmark's two parts, and
    with ``config.category_positives`` the category's other instances as peers."""
    return [Annotation(category_of(n), n, benchmark_parts(n), _category_peers(n) if config.category_positives else ())
            for n in config.instances]


def build_task(featurizer, config: DemoConfig = DemoConfig(), max_memory: int = 512,
               progress: Callable | None = None) -> DemoTask:
    """Describe ``config.instances`` from synthetic exemplars (module doc, step 1): the
    :func:`catalog_annotations` with :func:`negative_instances` in the store (:func:`describe`)."""
    return describe(featurizer, config, catalog_annotations(config), negative_instances(config), max_memory, progress)


def describe(featurizer, config: DemoConfig, annotations: Sequence[Annotation], negatives: Sequence,
             max_memory: int = 512, progress: Callable | None = None) -> DemoTask:
    """Describe each annotation's object from synthetic exemplars (module doc, step 1), with a
    store of ``negatives`` (instances) and ``config.backgrounds`` background crops.

    ``config`` gives the sizes (views, image size, K, seed, scan labels); its ``instances`` are
    not read. Scribbles are drawn on each view where the part is visible; a part visible in no
    view, or covered by no patch, raises InputError naming it. With ``config.scan_labels`` the
    scribbles also label the scan's samples (``memory.scribble_parts`` of the strokes
    back-projected with the views' depth). ``progress(n)`` is called as work is done (one unit
    per object and per negative instance).
    """
    from vimex_jax import scribbles, visualize
    from vimex_jax.memory import scribble_parts, scribble_points, shape_metadata, shape_model, vertex_descriptors
    from vimex_jax.sim import exemplar_views, memory_input
    from vimex_jax.task import TaskDescription

    source, stats, neg_names, neg_thumbs = negative_store(featurizer, config, negatives, progress)
    task = TaskDescription(featurizer.identity(), c_mean=float(_c_mean(stats)))
    geometry = scribbles.PatchGeometry.of(featurizer)
    views_of, thumbs = {}, {"negatives": neg_thumbs}
    for name, instance, parts, peers in annotations:
        label = instance if isinstance(instance, str) else instance.name
        views = exemplar_views(instance, config.views, seed=config.seed, intrinsics=config.intrinsics)
        glb, spatial, tr = _describe(featurizer, [v.rgb for v in views], [v.mask(0) for v in views])
        image_names = [f"{label}_view{k}" for k in range(len(views))]
        task.add_object(name, k=config.k)
        task.add_positive(name, glb, spatial, image_names)
        for other in peers:
            peer_views = exemplar_views(other, config.views, seed=config.seed, intrinsics=config.intrinsics)
            peer_glb, peer_spatial, _ = _describe(featurizer, [v.rgb for v in peer_views], [v.mask(0) for v in peer_views])
            peer = other if isinstance(other, str) else other.name
            task.add_positive(name, peer_glb, peer_spatial, [f"{peer}_view{k}" for k in range(len(peer_views))])
        scan = memory_input(views)
        posed = _posed_views(views, scan, spatial, tr)
        strokes = {}  # with config.scan_labels: each part's scribbled points on the scan
        for part in parts:
            descs, strokes[part] = [], []
            for k, s in view_scribbles(views, part, config.seed):
                v = views[k]
                if config.scan_labels:
                    strokes[part].append(scribble_points(posed[k], s))
                t = type(tr)(tr.offset[k], tr.scale[k], tr.valid[k])
                try:
                    descs.append(scribbles.part_descriptors(spatial[k], s, t, geometry, mask=v.mask(0),
                                                            image=image_names[k], part=part))
                except InputError:
                    continue  # a scribble too thin for any patch on this view; others carry the part
            if not descs:
                raise InputError(f"part {part!r} of {label!r} is covered by no patch in any of {len(views)} views")
            task.add_part(name, scribbles.make_part(part, descs, stats))
        task.set_memory(name, _memory_records(featurizer, posed, scan, max_memory))
        surface = shape_model((scan.vertices, scan.triangles))
        task.set_shape(name, surface, vertex_descriptors(surface.points, posed, featurizer.patch_size, featurizer.stride),
                       shape_metadata((scan.vertices, scan.triangles), surface, **_antipodal_options(scan)))
        if config.scan_labels:
            labels = scribble_parts(surface.points, surface.normals, [np.concatenate(strokes[p]) for p in strokes])
            task.set_shape_parts(name, dict(zip(strokes, labels)))
        views_of[name] = views
        thumbs[name] = {n: visualize.thumbnail(v.rgb, v.mask(0)) for n, v in zip(image_names, views)}
        if progress:
            progress(1)
    return DemoTask(task, source, neg_names, views_of, thumbs)


def _category_peers(instance: str) -> tuple[str, ...]:
    """The other catalog instances of ``instance``'s category."""
    from vimex_jax.sim import CATALOG

    return tuple(n for n in CATALOG[category_of(instance)] if n != instance)


def positives_per_object(config: DemoConfig) -> int:
    """How many positive exemplars the largest object of ``build_task(config)`` holds."""
    if not config.category_positives:
        return config.views
    return config.views * max(1 + len(_category_peers(n)) for n in config.instances)


def _c_mean(stats) -> float:
    from vimex_jax.recognition.stats import c_mean

    return c_mean(stats)


#: Metadata columns of the demo's memory records: ``memory.antipodal_metadata`` with its default
#: edges (each distance interval on each of two sides, a probability and a mean each).
MEMORY_METADATA_DIM = 1 + 4 * len(ANTIPODAL_EDGES)


def engine_config(featurizer, config: DemoConfig, num_objects: int, max_parts: int | None = None,
                  max_memory: int = 512, **overrides):
    """The :class:`~vimex_jax.engine.EngineConfig` the demo and the grasp benchmark run:
    :meth:`~vimex_jax.engine.EngineConfig.sim_benchmark` (shape completion on: the demo's task
    keeps each annotated instance's mesh) sized for the demo's task and scenes.

    ``max_parts`` defaults to the most parts :func:`build_task` annotates on one instance;
    ``overrides`` replace top-level fields of the config (``grasp=...``, ``shape=None``, ...)."""
    import dataclasses

    from vimex_jax.engine import EngineConfig
    from vimex_jax.geometry.voxels import VoxelConfig
    from vimex_jax.grasp import GraspConfig
    from vimex_jax.task import TaskCapacity

    if max_parts is None:
        max_parts = max((len(benchmark_parts(n)) for n in config.instances), default=1)
    base = EngineConfig.sim_benchmark()
    capacity = TaskCapacity(objects=num_objects, positives=positives_per_object(config), negatives=1, excluded=1,
                            parts=max_parts, memory=max_memory, metadata_dim=MEMORY_METADATA_DIM,
                            shape=base.capacity.shape, grasps=base.capacity.grasps)
    kw = dict(image_size=config.image_size, max_proposals=config.max_proposals, capacity=capacity,
              recognition=dataclasses.replace(base.recognition, max_k=max(config.k, 4)),
              fields=dataclasses.replace(base.fields, voxels=VoxelConfig(shape=config.voxels)),
              grasp=GraspConfig(num_particles=config.particles, top_k=min(16, config.particles)))
    kw.update(overrides)
    return base.replace(**kw).with_grid_of(featurizer)


# -- grading ---------------------------------------------------------------------------------------


def match_detections(scene, result, min_iou: float = 0.5) -> list[int]:
    """For each detection, the ground-truth object its mask overlaps best (IoU >= ``min_iou``),
    else -1."""
    out = []
    for det in result:
        m = np.asarray(det.mask, bool)
        best, best_iou = -1, min_iou
        for i in range(len(scene.objects)):
            gt = scene.object_ids == i
            inter = np.logical_and(m, gt).sum()
            iou = inter / max(np.logical_or(m, gt).sum(), 1)
            if iou >= best_iou:
                best, best_iou = i, iou
        out.append(best)
    return out


class GraspVerdict(NamedTuple):
    """The referee's verdict on one detection's best grasp of one part (sim ground truth)."""

    detection: int
    object: str
    gt_object: int
    part: str
    found: bool
    antipodal: bool
    collision_free: bool
    on_part: bool
    success: bool


def grade_grasps(scene, result, matches: Sequence[int], evaluator=None) -> list[GraspVerdict]:
    """Each correctly recognised detection's best grasp per part, judged on the ground truth
    (``sim.GraspEvaluator``). A part with no feasible grasp counts as a failure (found False)."""
    from vimex_jax.sim import GraspEvaluator

    evaluator = evaluator or GraspEvaluator(scene)
    out = []
    for i, (det, gt) in enumerate(zip(result, matches)):
        if gt < 0 or scene.objects[gt].category != det.object:
            continue
        for part in det.part_names:
            best = det.best_grasps.get(part, [])
            if not best or part not in scene.objects[gt].part_names:
                out.append(GraspVerdict(i, det.object, gt, part, False, False, False, False, False))
                continue
            g = best[0]
            width = float(np.clip(g.width, 1e-4, evaluator.gripper.max_opening))
            e = evaluator.evaluate(np.asarray(g.pose)[None], np.asarray([width]), gt, part)
            out.append(GraspVerdict(i, det.object, gt, part, True, bool(e.antipodal[0]), bool(e.collision_free[0]),
                                    bool(e.on_part[0]), bool(e.success[0])))
    return out


def recognition_summary(scene, result, matches: Sequence[int], task_objects: Sequence[str]) -> dict:
    """Counts of correct detections, wrong or spurious ones and misses of task categories."""
    correct = sum(1 for det, gt in zip(result, matches) if gt >= 0 and scene.objects[gt].category == det.object)
    found = {gt for det, gt in zip(result, matches) if gt >= 0 and scene.objects[gt].category == det.object}
    wanted = [i for i, o in enumerate(scene.objects) if o.category in task_objects]
    return {"correct": correct, "false_positive": len(result) - correct,
            "missed": sum(1 for i in wanted if i not in found), "in_scene": len(wanted)}


# -- writing ----------------------------------------------------------------------------------------


def neighbour_tiles(det, thumbs: Thumbnails) -> list[tuple]:
    """(thumbnail or None, caption, is_positive) for a detection's nearest neighbours."""
    tiles = []
    for nb in det.neighbours:
        if nb.kind == "positive":
            image = thumbs.get(det.object, {}).get(nb.id)
        elif nb.kind == "store negative":
            image = thumbs.get("negatives", {}).get(nb.id)
        else:
            image = None
        tiles.append((image, f"{nb.distance:+.3f}", nb.is_positive))
    return tiles


def write_outputs(out_dir: str | Path, stem: str, rgb, depth, intrinsics, result, thumbs: Thumbnails | None = None,
                  gripper=None, top: int = 5, ply: bool = True) -> dict[str, Path]:
    """Every output of one scene into ``out_dir``; returns {kind: path}.

    ``STEM_detections.png`` (outlines, labels, nearest exemplars), ``STEM_<det>_<object>_<part>
    _field.png`` (part heatmaps), ``STEM_grasps.png`` (the ``top`` best grasps per part drawn),
    ``STEM_grasps.json``, ``STEM_graspnet.npy`` (graspnetAPI rows, object_id = detection),
    ``STEM_scene.ply`` (point cloud and grippers; skipped when ``ply`` is False).
    """
    from vimex_jax import outputs, visualize

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    thumbs = thumbs or {}
    paths: dict[str, Path] = {}
    labels = [f"{d.object}{'' if d.exact else ' (inexact)'}" for d in result]
    tiles = [neighbour_tiles(d, thumbs) for d in result]
    paths["detections"] = visualize.write_png(
        out / f"{stem}_detections.png", visualize.detections_image(rgb, [d.mask for d in result], labels, tiles))
    for i, det in enumerate(result):
        grid = det.field.grid
        for part in det.part_names:
            p = visualize.part_probability_image(det.part_prob[part], np.asarray(grid.origin),
                                                 np.asarray(grid.voxel_size), depth, intrinsics, det.mask)
            img = visualize.part_heatmap(rgb, p, title=f"{det.object}: p[{part}]")
            paths[f"field_{i}_{part}"] = visualize.write_png(out / f"{stem}_{i}_{det.object}_{part}_field.png", img)
    records = outputs.records_from_result(result, top)
    drawn = visualize.draw_grasps(rgb, np.stack([r.pose for r in records]) if records else np.zeros((0, 4, 4)),
                                  [r.width for r in records], intrinsics, gripper)
    paths["grasps_png"] = visualize.write_png(out / f"{stem}_grasps.png", drawn)
    paths["json"] = outputs.write_grasps_json(out / f"{stem}_grasps.json", records, {"scene": stem})
    paths["graspnet"] = outputs.write_graspnet_npy(out / f"{stem}_graspnet.npy",
                                                   outputs.records_to_graspnet(records, gripper))
    if ply:
        paths["ply"] = outputs.write_scene_ply(out / f"{stem}_scene.ply", rgb, depth, intrinsics, records, gripper)
    return paths


def save_store(path: str | Path, demo_task: DemoTask):
    """Write the demo's negatives as an on-disk negative store at ``path`` and point every task
    object at it (so a saved task works with ``vimex infer``). Returns the opened store."""
    import shutil

    from vimex_jax.recognition import stats as stats_mod
    from vimex_jax.recognition import store as store_mod
    from vimex_jax.recognition.store import NegativeStore
    from vimex_jax.task import NegativeRef

    src, task = demo_task.negatives, demo_task.task
    root = str(Path(path))
    if Path(root).exists():
        shutil.rmtree(root)
    glb = np.asarray(src.global_chunk(0, len(src)), np.float32)
    spatial = np.asarray(src.spatial(np.arange(len(src))), np.float32)
    plan = store_mod.plan_manifest(
        featurizer_identity=task.featurizer, dim=task.dim, grid=tuple(task.featurizer["grid"]),
        global_dtype="float32", chunk_size=len(src), planned_count=len(src),
        source_fingerprint=f"vimex-demo:{len(src)}", source_description="vimex demo synthetic negatives")
    Path(root).mkdir(parents=True)
    store_mod.write_json_atomic(str(Path(root) / store_mod.MANIFEST), plan)
    stats = stats_mod.accumulate(stats_mod.NegativeStats.empty(task.dim), spatial)
    store_mod.write_chunk(root, 0, 0, glb, spatial, np.arange(len(src), dtype=np.int64),
                          list(demo_task.negative_names), stats, "float32")
    store_mod.finalize(root)
    store = NegativeStore.open(root)
    for name in task.object_names():
        task.set_negatives(name, NegativeRef.of(store, root))
    return store
