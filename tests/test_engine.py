"""The compiled scene → grasps engine: one compilation, embeddable, exact recognition, errors.

One small engine (320×240 scenes, 16³ grids, few particles, classical featurizer) is built once
for the module from synthetic exemplar views of two task objects; every test reuses it.
"""

import copy
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vimex_jax import engine as E
from vimex_jax import sim
from vimex_jax.errors import InputError, MismatchError, VimexError
from vimex_jax.features.classical import ClassicalFeaturizer
from vimex_jax.geometry import camera, voxels
from vimex_jax.geometry.register import RegisterConfig, inside_grid, inside_model
from vimex_jax.geometry.voxels import VoxelConfig
from vimex_jax.grasp import GraspConfig
from vimex_jax.fields import FieldConfig, PartSet, part_softmax
from vimex_jax.memory import PosedView, memory_from_mesh, pool_memories, shape_metadata, shape_model, vertex_descriptors
from vimex_jax.recognition import stats as nstats
from vimex_jax.recognition.distance import SinkhornConfig
from vimex_jax.recognition.source import ArraySource
from vimex_jax.recognition.topk import SearchConfig, brute_force
from vimex_jax.scribbles import make_part, part_descriptors
from vimex_jax.sim.scenes import look_at
from vimex_jax.task import TaskCapacity, TaskDescription

INTR = sim.default_intrinsics(320, 240, 300.0)
OBJECTS = ("mug_red", "pan_black")
SCANNED = "mug_red"  # the object whose mesh the task keeps (the pan has none)
SINKHORN = SinkhornConfig(iterations=50, momentum=1.5)


def _describe(f, views):
    d, t = f.describe(np.stack([v.rgb for v in views]), np.stack([v.mask(0) for v in views]))
    return np.asarray(d.glb), np.asarray(d.spatial), t


def _build_task(f):
    """Two objects with positives, scribbled parts and memories; each object's negatives are the
    other object's and a drill's exemplar views (the user's "other cups")."""
    views = {n: sim.exemplar_views(n, 3, 0, intrinsics=INTR) for n in OBJECTS + ("drill_blue",)}
    desc = {n: _describe(f, v) for n, v in views.items()}
    flat = lambda s: s.reshape(s.shape[0], -1, s.shape[-1])  # noqa: E731
    stats = nstats.accumulate(nstats.NegativeStats.empty(f.dim), np.concatenate([flat(d[1]) for d in desc.values()]))
    task = TaskDescription(f.identity(), c_mean=nstats.c_mean(stats))
    negatives = {}
    for name in OBJECTS:
        glb, spatial, tr = desc[name]
        task.add_object(name, k=2)
        task.add_positive(name, glb, spatial, [f"{name}_{i}" for i in range(len(glb))])
        obj = views[name][0].objects[0].object
        for part in obj.part_names:
            annotations = []
            for i, v in enumerate(views[name]):
                if v.part_mask(0, part).sum() < 50:
                    continue
                t = jax.tree.map(lambda x: np.asarray(x)[i], tr)
                try:
                    annotations.append(part_descriptors(spatial[i], sim.scribbles_from_parts(v, part, seed=i), t, f,
                                                        mask=v.mask(0)))
                except InputError:  # too thin a part in this view to scribble on
                    pass
            if annotations:
                task.add_part(name, make_part(part, annotations, stats))
        posed = [PosedView(spatial[i], jax.tree.map(lambda x: x[i], tr), v.intrinsics.to_camera(),
                           v.objects[0].object_to_camera, v.depth) for i, v in enumerate(views[name])]
        task.set_memory(name, pool_memories([memory_from_mesh((obj.vertices, obj.triangles), posed)], capacity=512))
        if name == SCANNED:
            scan = shape_model((obj.vertices, obj.triangles), 1024)
            task.set_shape(name, scan, vertex_descriptors(scan.points, posed), shape_metadata((obj.vertices, obj.triangles), scan))
        others = [n for n in desc if n != name]
        negatives[name] = ArraySource(np.concatenate([desc[n][0] for n in others]),
                                      np.concatenate([flat(desc[n][1]) for n in others]), name=f"negatives of {name}")
    return task, negatives


@pytest.fixture(scope="module")
def setup():
    f = ClassicalFeaturizer()
    task, negatives = _build_task(f)
    config = E.EngineConfig.for_featurizer(
        f, image_size=(240, 320), max_proposals=4,
        capacity=TaskCapacity(objects=2, positives=3, negatives=8, excluded=64, parts=3, memory=512, metadata_dim=1,
                              shape=1024, grasps=256),
        recognition=E.SearchBudget(max_k=4, working_set=6, negative_solves=4, positive_solves=3, sinkhorn=SINKHORN),
        fields=FieldConfig(voxels=VoxelConfig(shape=(16, 16, 16)), metadata_scale=100.0),
        # A lighter registration than the default (96 starts, the best 2 refined): the scanned
        # mug still fits, in a fraction of the time.
        shape=E.ShapeCompletion(register=RegisterConfig(starts=96, rest_starts=64, keep=2)), grasp=GraspConfig(num_particles=32, top_k=4),
        obstacles=E.Obstacles(points=64))
    engine = E.Engine(task, f, config, negatives=negatives)
    return engine, negatives


@pytest.fixture(scope="module")
def two_object_scene():
    return sim.make_scene(list(OBJECTS), seed=3, intrinsics=INTR)


@pytest.fixture(scope="module")
def two_object_result(setup, two_object_scene):
    """The engine's result on the two-object scene (key 0): the checks of one call share it."""
    engine, _ = setup
    scene = two_object_scene
    return engine.infer(scene.rgb, scene.depth, INTR._asdict(), key=0)


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def test_two_task_objects_found_with_right_labels(setup, two_object_scene, two_object_result):
    engine, _ = setup
    scene, result = two_object_scene, two_object_result
    assert {d.object for d in result} == set(OBJECTS)
    for name in OBJECTS:
        truth = scene.mask(scene.names.index(name))
        # The depth proposer may split an object; its biggest piece is recognised as it.
        on_it = [d for d in result if (d.mask & truth).sum() > 0.8 * d.mask.sum()]
        assert max(on_it, key=lambda d: d.mask.sum()).object == name
    biggest = {name: max((d for d in result if d.object == name), key=lambda d: d.mask.sum()) for name in OBJECTS}
    for det in result:
        assert det.label and det.neighbours
        assert not det.shape_chosen  # only the mug has a scan: no tie to settle
        if det is biggest[det.object]:
            # A split-off piece may sit as near a negative as a positive (its votes still carry
            # the label); the object's main detection has a positive nearest neighbour.
            assert det.neighbours[0].is_positive and det.neighbours[0].id.startswith(det.object)
        assert det.field.valid and set(det.part_prob) == set(engine.task.objects[det.object].parts)
        probs = np.stack(list(det.part_prob.values()))
        assert np.all(probs >= 0) and np.all(probs.sum(0) <= 1 + 1e-5)
        for part, grasps in det.best_grasps.items():
            lw = [g.log_weight for g in grasps]
            assert lw == sorted(lw, reverse=True)


def test_scanned_object_is_registered_and_its_field_completed(setup, two_object_scene, two_object_result):
    engine, _ = setup
    scene, result = two_object_scene, two_object_result
    mug = max((d for d in result if d.object == SCANNED), key=lambda d: d.mask.sum())
    truth = scene.objects[scene.names.index(SCANNED)].object_to_camera
    assert mug.shape.ok and bool(mug.field.completed)
    # Where the scan sits: its axis (object z) and its origin, as the scene placed them.
    assert np.degrees(np.arccos(np.clip(mug.shape.pose[:3, 2] @ truth[:3, 2], -1, 1))) < 5.0
    assert np.linalg.norm(mug.shape.pose[:3, 3] - truth[:3, 3]) < 0.006
    # The hidden voxels left are inside the registered scan; some behind the seen surface were
    # emptied (one view alone marks everything behind the surface hidden).
    state = mug.field.state
    centres = np.asarray(voxels.voxel_centers(mug.field.grid, state.shape))
    hidden = state == voxels.OCCLUDED
    scan = jax.tree.map(jnp.asarray, engine.task.objects[SCANNED].scan.model)
    grid = jax.tree.map(lambda a: a[engine.task.object_names().index(SCANNED)], engine.arrays.task.scan.inside)
    assert hidden.sum() > 20 and np.all(np.asarray(inside_grid(grid, jnp.asarray(mug.shape.pose), centres[hidden])))
    # The engine's table agrees with the winding number summed over all the scan's samples
    # but for voxels at the surface.
    direct = np.asarray(inside_model(scan, jnp.asarray(mug.shape.pose), centres[hidden]))
    assert direct.mean() > 0.95
    behind = np.cumsum(state == voxels.SURFACE, axis=2) > 0  # deeper than a seen voxel in its column
    assert np.any(behind & (state == voxels.NULL) & (np.cumsum(hidden[:, :, ::-1], axis=2)[:, :, ::-1] > 0))
    # The scan's parts reach the hidden side. One view gives every hidden voxel the c_A prior;
    # where the fitted scan's samples are near, their photos' descriptors move it.
    def prior(name):
        parts = list(engine.task.objects[name].parts.values())
        c_a = jnp.asarray([p.c_A for p in parts], jnp.float32)
        return np.asarray(part_softmax(c_a, PartSet(jnp.zeros((len(parts), 1)), c_a, jnp.ones(len(parts), bool)),
                                       jnp.float32(engine.task.c_mean)))

    moved = np.abs(np.stack(list(mug.part_prob.values()))[:, hidden] - prior(SCANNED)[:, None]).max(0) > 1e-3
    assert moved.mean() > 0.3
    for det in result:
        if det.object != SCANNED:
            assert not det.shape.ok and not bool(det.field.completed)
            other = np.stack(list(det.part_prob.values()))[:, det.field.state == voxels.OCCLUDED]
            np.testing.assert_allclose(other, np.broadcast_to(prior(det.object)[:, None], other.shape), atol=1e-6)


def test_a_fitted_detection_is_grasped_with_its_scans_candidates(setup, two_object_scene, two_object_result):
    """The fitted mug takes its grasps from its scan's candidates (routine "scan"), the best of
    each part closing with both pads inside the friction cone on the posed scan; a detection
    without a fit keeps the particle filter's, and with ``scan_grasps`` off so does the mug."""
    from vimex_jax.grasp.config import CONTACT_DEPTH, PAD_MARGIN
    from vimex_jax.grasp.contacts import pad_contacts, posed_surface

    engine, negatives = setup
    fitted = [d for d in two_object_result if d.shape.ok]
    assert fitted and all(d.object == SCANNED for d in fitted)
    scan = engine.task.objects[SCANNED].scan
    limit = np.cos(np.arctan(engine.config.grasp.friction))
    for det in fitted:
        surface = posed_surface(jnp.asarray(scan.points), jnp.asarray(scan.normals), jnp.asarray(scan.valid),
                                jnp.asarray(det.shape.pose), jnp.bool_(True), jnp.asarray(det.shape.scale))
        for part, grasps in det.best_grasps.items():
            assert grasps and all(g.routine == "scan" for g in grasps), part
            best = grasps[0]
            found, cos = pad_contacts(surface, jnp.asarray(best.pose), jnp.float32(best.width),
                                      engine.config.grasp.gripper, CONTACT_DEPTH, PAD_MARGIN)
            assert np.asarray(found).all() and np.all(np.asarray(cos) >= limit - 0.05), part
    for det in two_object_result:
        if not det.shape.ok:
            assert all(g.routine in ("visible", "occluded") for gs in det.best_grasps.values() for g in gs)
    off = engine.config.replace(shape=dataclasses.replace(engine.config.shape, scan_grasps=False))
    result = E.Engine(engine.task, engine.featurizer, off, negatives=negatives).infer(
        two_object_scene.rgb, two_object_scene.depth, INTR._asdict(), key=0)
    routines = {g.routine for d in result for gs in d.best_grasps.values() for g in gs}
    assert routines and routines <= {"visible", "occluded"}


@pytest.mark.slow
def test_near_tie_goes_to_the_object_whose_scan_fits(setup, two_object_scene):
    """Both objects accept a proposal, the pan's positive nearer by less than the margin: the
    mug's scan fits the mug's view and takes it; on the pan's view neither scan fits (the pan's
    is a drill's) and the nearest keeps it; a nearest without a scan is never contested."""
    engine, negatives = setup
    scene = two_object_scene
    config = engine.config
    names = engine.task.object_names()
    mug, pan = names.index(SCANNED), names.index("pan_black")
    out = engine.infer_output(scene.rgb, scene.depth, INTR._asdict(), key=0)
    masks = np.asarray(out.proposals.masks)
    q_of = {o: int(np.argmax([_iou(m, scene.mask(scene.names.index(names[o]))) for m in masks])) for o in (mug, pan)}
    label = np.zeros(out.recognition.label.shape, bool)
    best = np.full(label.shape, np.inf, np.float32)
    for q in q_of.values():
        label[q] = True
        best[q, pan], best[q, mug] = -0.50, -0.50 + 0.5 * config.shape.tie_margin
    rec = out.recognition._replace(label=jnp.asarray(label), best_positive=jnp.asarray(best))
    assigned = jnp.asarray(np.where(label.any(1), pan, -1), jnp.int32)
    slots = E.detection_slots(config, assigned)

    task = copy.deepcopy(engine.task)
    drill = sim.make_object("drill_blue")
    task.set_shape("pan_black", shape_model((drill.vertices, drill.triangles), config.capacity.shape))
    both, _ = E.build_arrays(task, config, negatives)
    rgb, depth, intr = engine._check_scene(scene.rgb, scene.depth, INTR._asdict())
    points = camera.backproject(depth.astype(jnp.float32), intr)
    support = E.support_plane(config, points, out.proposals.masks, jax.random.PRNGKey(1))
    settle = jax.jit(lambda arrays: E.stage_register(config, arrays, depth, intr, out.proposals.masks, support, rec,
                                                     slots, jax.random.PRNGKey(0)))
    for arrays, contested in ((both, True), (engine.arrays, False)):
        settled, fits, moved = jax.tree.map(np.asarray, settle(arrays))
        slot = {o: int(np.flatnonzero(np.asarray(slots.proposal) == q)[0]) for o, q in q_of.items()}
        assert settled.object[slot[pan]] == pan and not moved[slot[pan]]
        if contested:
            assert settled.object[slot[mug]] == mug and moved[slot[mug]] and fits.ok[slot[mug]]
            truth = scene.objects[scene.names.index(SCANNED)].object_to_camera
            assert np.linalg.norm(fits.pose[slot[mug], :3, 3] - truth[:3, 3]) < 0.006
            assert not fits.ok[slot[pan]]  # a drill's scan on a pan
        else:  # the pan has no scan: its near win stands, and nothing is fitted to its views
            assert settled.object[slot[mug]] == pan and not moved.any() and not fits.ok.any()
    # Only a runner-up within the margin is contested; margin 0 (without refits) never contests.
    far = rec._replace(best_positive=rec.best_positive.at[q_of[mug], mug].add(config.shape.tie_margin))
    assert np.asarray(E.stages._runner_up(config, far, assigned))[q_of[mug]] == -1
    assert np.asarray(E.stages._runner_up(config, rec, assigned))[q_of[mug]] == mug
    exact = config.replace(shape=dataclasses.replace(config.shape, tie_margin=0.0, refits=0))
    assert np.all(np.asarray(E.stages._runner_up(exact, rec, assigned)) == -1)
    settled, fits, moved = jax.tree.map(np.asarray, jax.jit(lambda arrays: E.stage_register(
        exact, arrays, depth, intr, out.proposals.masks, support, rec, slots, jax.random.PRNGKey(0)))(both))
    assert np.array_equal(settled.object, np.asarray(slots.object)) and not moved.any() and not fits.ok.any()
    # With refits, a refused fit tries the next accepting object's scan, margin or not: the mug's
    # view goes to the mug; on the pan's view the mug's scan is refused too and the pan keeps it.
    retry = exact.replace(shape=dataclasses.replace(exact.shape, refits=1))
    settled, fits, moved = jax.tree.map(np.asarray, jax.jit(lambda arrays: E.stage_register(
        retry, arrays, depth, intr, out.proposals.masks, support, rec, slots, jax.random.PRNGKey(0)))(both))
    assert settled.object[slot[mug]] == mug and moved[slot[mug]] and fits.ok[slot[mug]]
    assert settled.object[slot[pan]] == pan and not moved[slot[pan]] and not fits.ok[slot[pan]]
    with pytest.raises(InputError, match="ShapeCompletion.refits must be an integer >= 0"):
        dataclasses.replace(exact.shape, refits=-1)


def _labelled_scan_arrays(engine, negatives):
    """The engine's arrays with the scanned mug's samples labelled (upper half its first part,
    lower half its second, 0.8 each)."""
    task = copy.deepcopy(engine.task)
    scan = task.objects[SCANNED].scan.model
    parts = list(task.objects[SCANNED].parts)
    upper = (np.asarray(scan.points)[:, 2] > np.median(np.asarray(scan.points)[:, 2])).astype(np.float32)
    labels = {p: (0.8 * upper if j == 0 else 0.8 * (1.0 - upper)) for j, p in enumerate(parts)}
    task.set_shape_parts(SCANNED, labels)
    arrays, _ = E.build_arrays(task, engine.config, negatives)
    return arrays, scan, parts, labels


def test_the_scans_part_labels_replace_its_descriptors_reading(setup):
    engine, negatives = setup
    names = engine.task.object_names()
    mug, pan = names.index(SCANNED), names.index("pan_black")
    arrays, scan, parts, labels = _labelled_scan_arrays(engine, negatives)
    got, read = np.asarray(arrays.shape_parts), np.asarray(engine.arrays.shape_parts)
    s, n = len(scan.valid), len(parts)
    np.testing.assert_array_equal(got[mug, :n, :s], np.stack([labels[p] for p in parts]))
    assert np.abs(read[mug, :n, :s] - got[mug, :n, :s]).max() > 0.3  # the descriptors read otherwise
    np.testing.assert_array_equal(got[pan], read[pan])  # an object without labels keeps its reading
    np.testing.assert_array_equal(np.asarray(arrays.shape_parts_read), read)  # the reading is kept beside


def test_the_scans_labels_ride_only_a_fit_that_barely_stretches_it(setup):
    engine, negatives = setup
    names = engine.task.object_names()
    mug, pan = names.index(SCANNED), names.index("pan_black")
    arrays, _, _, _ = _labelled_scan_arrays(engine, negatives)
    config = engine.config.replace(shape=dataclasses.replace(engine.config.shape, label_stretch=0.05))
    fit = E.no_fit()

    def parts_of(o, scale):
        return np.asarray(E.scan_sample_parts_of(config, arrays, o, fit._replace(scale=jnp.asarray(scale))))

    labels, read = np.asarray(arrays.shape_parts[mug]), np.asarray(arrays.shape_parts_read[mug])
    assert np.abs(labels - read).max() > 0.3
    np.testing.assert_array_equal(parts_of(mug, [1.0, 1.0, 1.0]), labels)  # a rigid fit: the scanned instance
    np.testing.assert_array_equal(parts_of(mug, [1.04, 0.97, 1.0]), labels)
    np.testing.assert_array_equal(parts_of(mug, [1.0, 1.0, 0.93]), read)  # stretched 7 %: another instance
    np.testing.assert_array_equal(parts_of(mug, [1.2, 1.0, 1.0]), read)
    np.testing.assert_array_equal(parts_of(pan, [1.0, 1.0, 1.0]), np.asarray(arrays.shape_parts_read[pan]))
    rigid_only = config.replace(shape=dataclasses.replace(config.shape, label_stretch=0.0))
    assert np.array_equal(np.asarray(E.scan_sample_parts_of(rigid_only, arrays, mug, fit)), labels)
    assert np.array_equal(np.asarray(E.scan_sample_parts_of(rigid_only, arrays, mug, fit._replace(
        scale=jnp.asarray([1.01, 1.0, 1.0])))), read)


# The second scene costs one more engine call and the brute-force search; it runs with -m slow.
@pytest.mark.parametrize("objects", [OBJECTS, pytest.param(("drill_blue", "mug_red"), marks=pytest.mark.slow)])
def test_recognition_equals_exhaustive_search(setup, two_object_scene, two_object_result, objects):
    """Where the engine says exact, its label and nearest-positive distance are brute force's
    over every positive and negative (same solver), with solves skipped where the bounds decide
    (the drill is every object's negative: its decisions settle on K nearer negatives)."""
    engine, negatives = setup
    if objects == OBJECTS:
        scene, out = two_object_scene, two_object_result.output
    else:
        scene = sim.make_scene(list(objects), seed=4, intrinsics=INTR)
        out = engine.infer_output(scene.rgb, scene.depth, INTR._asdict(), key=0)
    out = jax.tree.map(np.asarray, out)
    feats = engine.featurizer.describe(scene.rgb[None].repeat(out.proposals.masks.shape[0], 0), out.proposals.masks)[0]
    search = SearchConfig(sinkhorn=SINKHORN, chunk=8)
    rec = out.recognition
    checked = 0
    for q in np.flatnonzero(out.proposals.valid):
        qz = np.asarray(feats.spatial[q]).reshape(-1, engine.featurizer.dim)
        for o, name in enumerate(OBJECTS):
            obj = engine.task.objects[name]
            pos = ArraySource(obj.glb, obj.spatial)
            ref = brute_force(np.asarray(feats.glb[q]), qz, pos, negatives[name], obj.k, search)
            d_pos = ref.distances[ref.is_positive]
            assert bool(rec.label[q, o]) == (ref.rank < obj.k) or not rec.exact[q, o]
            if rec.exact[q, o]:
                assert bool(rec.label[q, o]) == ref.label
                # brute force's K list may not reach the nearest positive; only compare when it does
                if len(d_pos):
                    np.testing.assert_allclose(rec.best_positive[q, o], d_pos[0], atol=2e-4)
                checked += 1
    assert checked > 0
    cfg = engine.config
    valid = out.proposals.valid
    assert np.all(rec.solves[~valid] == 0) and np.all(rec.solves[valid] >= 1)
    assert rec.solves.max() <= cfg.recognition.positive_solves + cfg.recognition.negative_solves
    # The decision shortcut leaves part of the solve budget unused.
    assert rec.solves.sum() < (cfg.recognition.positive_solves + cfg.recognition.negative_solves) * rec.solves[valid].size


def test_scenes_of_one_shape_compile_once(setup):
    """Scenes of one and of three objects, of the task's and others: one compiled function."""
    engine, _ = setup
    engine.traces = 0
    before = engine.cache_size()
    names = sim.instance_names()
    for seed in (0, 2):
        objects = [names[(seed + j) % len(names)] for j in range(1 + seed % 3)]
        scene = sim.make_scene(objects, seed=seed, intrinsics=INTR)
        result = engine.infer(scene.rgb, scene.depth, INTR._asdict(), key=seed)
        assert all(d.object in OBJECTS for d in result)
    assert engine.traces <= (1 if before == 0 else 0)
    assert engine.cache_size() == 1


def test_empty_table_gives_empty_result(setup):
    engine, _ = setup
    scene = sim.compose_scene([], np.zeros((0, 4, 4)), look_at(np.array([0.6, 0.0, 0.5]), np.zeros(3)), INTR)
    result = engine.infer(scene.rgb, scene.depth, INTR._asdict())
    assert len(result) == 0
    assert not result.output.slot_valid.any()
    assert not result.output.recognition.solves.any()  # padding slots cost no Sinkhorn solve
    assert np.all(result.output.grasps.log_weight == -np.inf)


@pytest.mark.slow
def test_user_jit_and_vmap_equal_engine(setup, two_object_scene):
    engine, _ = setup
    scenes = [two_object_scene, sim.make_scene(["pan_black"], seed=5, intrinsics=INTR)]
    cfg, arrays, params = engine.config, engine.arrays, engine.featurizer.params
    intr = INTR.to_camera()
    keys = jnp.stack([jax.random.key(0), jax.random.key(1)])

    @jax.jit
    def robot_step(x, rgbs, depths, ks):
        def one(rgb, depth, k):
            return E.infer_arrays(cfg, engine.featurizer, arrays, params, rgb, depth, intr, k)

        return jnp.sin(x) * 2.0, jax.vmap(one)(rgbs, depths, ks)

    mine, out = robot_step(jnp.arange(3.0), jnp.stack([s.rgb for s in scenes]),
                           jnp.stack([jnp.asarray(s.depth) for s in scenes]), keys)
    np.testing.assert_allclose(mine, np.sin(np.arange(3.0)) * 2.0, rtol=1e-6)
    for i, s in enumerate(scenes):
        ref = jax.tree.map(np.asarray, engine.infer_output(s.rgb, s.depth, INTR._asdict(), key=i))
        got = jax.tree.map(lambda x: np.asarray(x)[i], out)
        np.testing.assert_array_equal(got.proposals.masks, ref.proposals.masks)
        np.testing.assert_array_equal(got.assigned, ref.assigned)
        np.testing.assert_array_equal(got.recognition.label, ref.recognition.label)
        np.testing.assert_allclose(got.recognition.best_positive, ref.recognition.best_positive, atol=1e-4)
        # The scan's registration is multi-start ICP. Batched, its float sums round differently,
        # and where the view leaves the fit ambiguous (a mug whose handle is out of sight turns
        # about its axis) it may settle on another accepted pose. Same verdicts and the same
        # axis and origin then; everything else must agree exactly on every slot whose fits do.
        np.testing.assert_array_equal(got.shapes.ok, ref.shapes.ok)
        rot_cos = np.einsum("sij,sij->s", got.shapes.pose[:, :3, :3], ref.shapes.pose[:, :3, :3])  # trace(AᵀB)
        shift = np.linalg.norm(got.shapes.pose[:, :3, 3] - ref.shapes.pose[:, :3, 3], axis=1)
        for slot in np.flatnonzero(ref.shapes.ok):
            assert shift[slot] < 0.003 and got.shapes.pose[slot, :3, 2] @ ref.shapes.pose[slot, :3, 2] > np.cos(np.radians(3))
        same_fit = ~ref.shapes.ok | ((shift < 1e-3) & (rot_cos > 1 + 2 * np.cos(np.radians(1.0))))
        assert same_fit[ref.slot_valid].sum() >= 1  # something is compared exactly
        # The scan's parts (fields.scan_parts) are read from its samples binned into voxels: a
        # sample on a voxel face may fall on the other side when the fits differ in their last
        # digits, and move that voxel's reading. Everywhere else the parts agree.
        diff = np.abs(got.fields.part_prob[same_fit] - ref.fields.part_prob[same_fit])
        assert (diff > 1e-4).mean() < 0.01 and diff.mean() < 1e-3
        assert (got.fields.state == ref.fields.state).mean() > 0.99
        # A slot's particles are drawn on its field, which another fit completes otherwise (a
        # contact's normal and antipodal distance, hence its fingertip centre, are read on the
        # completed field): they are compared where the fits agree.
        np.testing.assert_allclose(got.grasps.pose[same_fit], ref.grasps.pose[same_fit], atol=1e-4)
        lw_got, lw_ref = got.grasps.log_weight[same_fit], ref.grasps.log_weight[same_fit]
        fin = np.isfinite(lw_ref)
        assert (np.isfinite(lw_got) == fin).mean() > 0.99
        both = fin & np.isfinite(lw_got)
        # Alignment terms divide cosines by ALIGN_TEMPERATURE (0.05), so float reassociation
        # under vmap shows in the log-weights at about 1e-2 relative; the poses agree to 1e-4.
        np.testing.assert_allclose(lw_got[both], lw_ref[both], atol=1e-3, rtol=1e-2)


def test_masks_from_sam_format(setup, two_object_scene):
    engine, _ = setup
    scene = two_object_scene
    sam = [{"segmentation": scene.mask(i), "area": int(scene.mask(i).sum())} for i in range(len(scene.objects))]
    result = engine.infer(scene.rgb, scene.depth, INTR._asdict(), masks=sam)
    by_object = {d.object: d for d in result}
    assert set(by_object) == set(OBJECTS)
    for name, det in by_object.items():
        assert _iou(det.mask, scene.mask(scene.names.index(name))) == 1.0


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda s: dict(rgb=s.rgb[..., 0]), "rgb must be an"),
        (lambda s: dict(rgb=s.rgb.astype(np.float32)), "uint8"),
        (lambda s: dict(depth=s.depth[:-1]), "depth has shape"),
        (lambda s: dict(depth=np.full_like(s.depth, np.nan)), "no valid pixel"),
        (lambda s: dict(intrinsics=sim.default_intrinsics(640, 480)._asdict()), "intrinsics"),
        (lambda s: dict(masks=[np.ones((10, 10), bool)]), "mask proposal 0"),
    ],
)
def test_input_errors(setup, two_object_scene, change, match):
    engine, _ = setup
    s = two_object_scene
    args = dict(rgb=s.rgb, depth=s.depth, intrinsics=INTR._asdict(), masks=None)
    args.update(change(s))
    with pytest.raises(VimexError, match=match):
        engine.infer(**args)


def test_task_of_another_featurizer_is_refused(setup):
    engine, negatives = setup
    with pytest.raises(MismatchError, match="featurizer"):
        E.Engine(engine.task, ClassicalFeaturizer(stride=7), negatives=negatives)


def test_config_checks():
    with pytest.raises(InputError, match="max_detections"):
        E.EngineConfig(max_proposals=4, max_detections=5)
    with pytest.raises(InputError, match="working_set"):
        E.SearchBudget(working_set=0)
    with pytest.raises(InputError, match="label_stretch"):
        E.ShapeCompletion(label_stretch=-0.1)
    with pytest.raises(InputError, match="capacity.parts"):
        E.EngineConfig(capacity=dataclasses.replace(E.EngineConfig().capacity, parts=None))


@pytest.mark.slow
def test_infer_batch_equals_infer(setup, two_object_scene):
    engine, _ = setup
    scenes = [two_object_scene, sim.make_scene(["mug_red"], seed=7, intrinsics=INTR)]
    batch = engine.infer_batch([s.rgb for s in scenes], [s.depth for s in scenes], INTR._asdict(), key=jax.random.key(3))
    keys = jax.random.split(jax.random.key(3), 2)
    for s, k, res in zip(scenes, keys, batch):
        ref = engine.infer(s.rgb, s.depth, INTR._asdict(), key=k)
        assert [d.object for d in res] == [d.object for d in ref]
        np.testing.assert_allclose(res.output.recognition.best_positive, ref.output.recognition.best_positive, atol=1e-4)
