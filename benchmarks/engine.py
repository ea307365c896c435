"""Engine throughput: scenes/s and latency per stage for one RGB-D scene (paper Fig. 1).

Each stage of the compiled path (proposals, crops + featurizer, any-top-K, fields, grasps) is
jitted on its own and timed warm, then the fused whole (``Engine``'s two compiled functions: the
proposer, then recognition to grasps), for the classical featurizer and DINOv2 ViT-S/14 and
ViT-B/14 with random weights (speed only).
The task is built from synthetic exemplar views (vimex_jax.sim); the negative store is a
synthetic set of random unit descriptors (global on the device, a working set's spatial too).

    python benchmarks/engine.py                      # 640x480, the demo's sizes, all featurizers
    python benchmarks/engine.py --quick              # 320x240, 256 particles, classical only
    python benchmarks/engine.py --featurizers classical dinov2_vits14 --particles 4096

Fields and grasps are timed on the scene's detection slots (the fused path skips empty slots);
``--full-slots`` adds their cost with every proposal the proposer found taken as a detection.

The demo's configuration (shape completion on: each object's scan registered to its detection,
the hidden side filled in, the grasps' contacts weighed on the scan) runs beside the one-view
engine in the same run, with the registration and the scan-contact grasps as their own stages;
``--batch N`` times ``Engine.infer_batch`` of N scenes against N single calls.

Writes a Markdown table to stdout and benchmarks/results/engine.json.
Goals (warm, 2 CPU cores): <= 0.3 s per scene classical, <= 1.5 s ViT-S/14.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
# The repository root, so a source checkout finds `kernels` (installed as vimex_jax.kernels).
sys.path.insert(1, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from _common import markdown_table, time_alternating, write_json  # noqa: E402

GOALS = {"classical": 0.3, "dinov2_vits14": 1.5}


class SyntheticNegatives:
    """M random unit global descriptors; spatial descriptors drawn per index on demand."""

    def __init__(self, m: int, p: int, d: int, seed: int = 0):
        rng = np.random.default_rng(seed)
        g = rng.normal(size=(m, d)).astype(np.float32)
        self._glb = g / np.linalg.norm(g, axis=1, keepdims=True)
        self.dim, self.num_patches = d, p
        self.ids = np.arange(m, dtype=np.int64)
        self.seed = seed

    def __len__(self):
        return len(self._glb)

    def global_chunk(self, start, stop):
        return self._glb[start:stop]

    def spatial(self, idx):
        out = np.stack([np.random.default_rng([self.seed, int(i)]).normal(size=(self.num_patches, self.dim))
                        for i in idx]).astype(np.float32)
        return out / np.linalg.norm(out, axis=-1, keepdims=True)


def make_featurizer(name: str):
    from vimex_jax.features.classical import ClassicalFeaturizer

    if name == "classical":
        return ClassicalFeaturizer()
    from vimex_jax.backbone import dinov2
    from vimex_jax.features.dinov2 import DinoV2Featurizer

    cfg = dinov2.config_for(name)
    return DinoV2Featurizer(cfg, dinov2.init_params(cfg, jax.random.key(0)))


def build_task(featurizer, intr, objects, views_per_object, scans: bool = False):
    """Positives, one scribbled part per object part and a memory from the mesh (as vimex demo);
    with ``scans`` also each object's scanned surface with its samples' descriptors."""
    from vimex_jax import sim
    from vimex_jax.memory import PosedView, memory_from_mesh, pool_memories, shape_model, vertex_descriptors
    from vimex_jax.scribbles import make_part, part_descriptors
    from vimex_jax.task import TaskDescription

    task = TaskDescription(featurizer.identity(), c_mean=0.1)
    for name in objects:
        views = sim.exemplar_views(name, views_per_object, 0, intrinsics=intr)
        desc, tr = featurizer.describe(np.stack([v.rgb for v in views]), np.stack([v.mask(0) for v in views]))
        task.add_object(name, k=3)
        task.add_positive(name, np.asarray(desc.glb), np.asarray(desc.spatial), [f"{name}_{i}" for i in range(len(views))])
        obj = views[0].objects[0].object
        t0 = jax.tree.map(lambda x: np.asarray(x)[0], tr)
        for part in obj.part_names:
            if views[0].part_mask(0, part).sum() < 30:
                continue
            try:
                a = part_descriptors(np.asarray(desc.spatial[0]), sim.scribbles_from_parts(views[0], part), t0,
                                     featurizer, mask=views[0].mask(0))
            except Exception:  # a part too thin to scribble on in this view: skip it
                continue
            task.add_part(name, make_part(part, a))
        pvs = [PosedView(desc.spatial[i], jax.tree.map(lambda x: x[i], tr), v.intrinsics.to_camera(),
                         v.objects[0].object_to_camera, v.depth) for i, v in enumerate(views)]
        task.set_memory(name, pool_memories([memory_from_mesh((obj.vertices, obj.triangles), pvs,
                                                              featurizer.patch_size, featurizer.stride)]))
        if scans:
            scan = shape_model((obj.vertices, obj.triangles))
            task.set_shape(name, scan, vertex_descriptors(scan.points, pvs, featurizer.patch_size, featurizer.stride))
    return task


def bench_one(name: str, args) -> list[dict]:
    from vimex_jax import engine as eng_mod
    from vimex_jax import sim
    from vimex_jax.geometry.voxels import VoxelConfig
    from vimex_jax.grasp import GraspConfig

    w, h = args.size
    intr = sim.default_intrinsics(w, h, 600.0 * w / 640)
    featurizer = make_featurizer(name)
    t0 = time.perf_counter()
    task = build_task(featurizer, intr, args.objects, args.views, scans=args.completion)
    negs = SyntheticNegatives(args.negatives, featurizer.grid[0] * featurizer.grid[1], featurizer.dim)
    # Pad the memory to what the task holds (rounded up), as a user sizing the engine would: the
    # metadata softmax streams over every padded record.
    records = max([int(np.asarray(o.memory.valid).sum()) for o in task.objects.values() if o.memory is not None],
                  default=1)
    base = eng_mod.EngineConfig()
    capacity = dataclasses.replace(base.capacity, objects=len(args.objects), positives=args.views, parts=3,
                                   memory=args.max_memory or -(-records // 256) * 256)
    config = base.replace(
        image_size=(h, w), max_proposals=args.proposals, capacity=capacity,
        recognition=dataclasses.replace(base.recognition, working_set=args.working_set, negatives_dtype=args.dtype),
        fields=dataclasses.replace(base.fields, voxels=VoxelConfig(shape=(args.grid,) * 3)),
        grasp=GraspConfig(num_particles=args.particles)).with_grid_of(featurizer)
    engine = eng_mod.Engine(task, featurizer, config, negatives=negs)
    build_s = time.perf_counter() - t0
    scene = sim.make_scene(list(args.objects), seed=1, intrinsics=intr)
    rgb, depth, intr_c = engine._check_scene(scene.rgb, scene.depth, intr._asdict())
    key = jax.random.key(0)
    cfg, arrays, params = engine.config, engine.arrays, featurizer.params

    # Each stage alone, fed the previous stage's (precomputed) outputs.
    # The proposer gets the half of the scene key the Engine gives it, so the slots match.
    keys = eng_mod.SceneKeys.of(key)
    f_prop = jax.jit(lambda r, d, k: eng_mod.stage_proposals(cfg, r, d, intr_c, eng_mod.SceneKeys.of(k).proposals))
    points, props = f_prop(rgb, depth, key)
    f_desc = jax.jit(lambda p, r, pr: eng_mod.stage_describe(cfg, featurizer, p, r, pr),
                     compiler_options=featurizer.compiler_options)
    glb, spatial, crop_t, valid = f_desc(params, rgb, props)
    f_rec = jax.jit(lambda a, g, s, v: eng_mod.stage_recognise(cfg, a, g, s, v))
    rec, assigned = f_rec(arrays, glb, spatial, valid)
    # Fields and grasps on this scene's detection slots, as in the fused path (empty slots are
    # skipped there); `full` times them as if every found proposal were a detection.
    slots = eng_mod.detection_slots(cfg, assigned)
    full = eng_mod.Slots(jnp.arange(cfg.detections, dtype=jnp.int32),
                         jnp.zeros(cfg.detections, jnp.int32), props.valid[: cfg.detections])
    n_det = int(slots.valid.sum())
    f_fields = jax.jit(lambda a, d, m, s, t, sl: eng_mod.stage_fields(cfg, a, d, intr_c, m, s, t, sl))
    fields = f_fields(arrays, depth, props.masks, spatial, crop_t, slots)
    support = jax.jit(lambda pt, m, k: eng_mod.support_plane(cfg, pt, m, k))(points, props.masks, keys.plane)
    f_grasps = jax.jit(lambda a, pt, m, f, sl, k: eng_mod.stage_grasps(cfg, a, pt, m, f, sl, support, k))
    t0 = time.perf_counter()
    jax.block_until_ready(engine.infer_output(scene.rgb, scene.depth, intr._asdict(), key=0))
    compile_s = time.perf_counter() - t0
    props0 = engine._propose(rgb, depth, intr_c, key)
    hlo_lines = len(engine._infer.lower(arrays, params, rgb, depth, intr_c, key, props0).as_text().splitlines())
    fns = {
        "proposals": lambda: f_prop(rgb, depth, key),
        "crops+featurize": lambda: f_desc(params, rgb, props),
        "any-top-K": lambda: f_rec(arrays, glb, spatial, valid),
        f"fields ({n_det} detections)": lambda: f_fields(arrays, depth, props.masks, spatial, crop_t, slots),
        f"grasps ({n_det} detections)": lambda: f_grasps(arrays, points, props.masks, fields, slots, keys.particles),
        "fused (Engine)": lambda: engine._infer(arrays, params, rgb, depth, intr_c, key,
                                                engine._propose(rgb, depth, intr_c, key)),
    }
    if args.full_slots:
        n_found = int(props.valid.sum())
        fields_full = f_fields(arrays, depth, props.masks, spatial, crop_t, full)
        fns[f"fields (all {n_found} proposals)"] = lambda: f_fields(arrays, depth, props.masks, spatial, crop_t,
                                                                    full)
        fns[f"grasps (all {n_found} proposals)"] = lambda: f_grasps(arrays, points, props.masks, fields_full,
                                                                    full, keys.particles)
    times = time_alternating(fns, repeats=args.repeats, warmup=1)
    out = engine.infer(scene.rgb, scene.depth, intr._asdict(), key=0)
    rows = []
    for stage, sec in times.items():
        rows.append({"featurizer": name, "stage": stage, "seconds": sec,
                     "scenes_per_s": 1.0 / sec if stage.startswith("fused") else None})
    # The grasp stage is tuned for grasp quality elsewhere; this shows what the rest costs.
    rest = times["fused (Engine)"] - times[f"grasps ({n_det} detections)"]
    rows.append({"featurizer": name, "stage": "fused minus grasps (derived)", "seconds": rest,
                 "scenes_per_s": None})
    rows.append({"featurizer": name, "stage": "build engine (host)", "seconds": build_s, "scenes_per_s": None})
    rows.append({"featurizer": name, "stage": "first call (compile)", "seconds": compile_s, "scenes_per_s": None,
                 "stablehlo_lines": hlo_lines})
    print(f"{name}: {len(out)} detection(s): {[d.object for d in out]}; recognition-to-grasps function: "
          f"{hlo_lines} StableHLO lines", file=sys.stderr)
    if args.completion:
        rows += bench_completion(name, args, engine, negs, scene, intr)
    if args.batch:
        rows += bench_batch(name, args, engine, intr)
    return rows


def bench_completion(name, args, one_view, negs, scene, intr) -> list[dict]:
    """The demo's configuration (shape completion on, ``EngineConfig.sim_benchmark().shape``)
    beside the one-view engine, in one run: the fused call of each, and the registration and
    the grasps with the scan's contacts as their own stages."""
    from vimex_jax import engine as eng_mod

    config = one_view.config.replace(shape=eng_mod.EngineConfig.sim_benchmark().shape)
    t0 = time.perf_counter()
    engine = eng_mod.Engine(one_view.task, one_view.featurizer, config, negatives=negs)
    jax.block_until_ready(engine.infer_output(scene.rgb, scene.depth, intr._asdict(), key=0))
    compile_s = time.perf_counter() - t0
    rgb, depth, intr_c = engine._check_scene(scene.rgb, scene.depth, intr._asdict())
    key = jax.random.key(0)
    keys = eng_mod.SceneKeys.of(key)
    cfg, arrays, params = engine.config, engine.arrays, engine.featurizer.params
    props = engine._propose(rgb, depth, intr_c, key)
    out = engine._infer(arrays, params, rgb, depth, intr_c, key, props)
    points = jax.jit(lambda d: eng_mod.stage_proposals(cfg, rgb, d, intr_c, keys.proposals)[0])(depth)
    support = jax.jit(lambda pt, m, k: eng_mod.support_plane(cfg, pt, m, k))(points, props.masks, keys.plane)
    slots = eng_mod.detection_slots(cfg, out.assigned)
    f_register = jax.jit(lambda a: eng_mod.stage_register(cfg, a, depth, intr_c, props.masks, support, out.recognition,
                                                          slots, keys.fits))
    f_grasps = jax.jit(lambda a, f, sl, sh: eng_mod.stage_grasps(cfg, a, points, props.masks, f, sl, support,
                                                                 keys.particles, sh))
    fitted_slots = eng_mod.Slots(out.slot_proposal, out.slot_object, out.slot_valid)
    n_det = int(out.slot_valid.sum())
    fns = {
        "fused, one-view fields": lambda: one_view._infer(one_view.arrays, params, rgb, depth, intr_c, key,
                                                          one_view._propose(rgb, depth, intr_c, key)),
        "fused, shape completion": lambda: engine._infer(arrays, params, rgb, depth, intr_c, key,
                                                         engine._propose(rgb, depth, intr_c, key)),
        f"registration ({n_det} detections)": lambda: f_register(arrays),
        f"grasps with scan contacts ({n_det} detections)": lambda: f_grasps(arrays, out.fields, fitted_slots,
                                                                            out.shapes),
    }
    times = time_alternating(fns, repeats=args.repeats, warmup=1)
    rows = [{"featurizer": name, "stage": stage, "seconds": sec,
             "scenes_per_s": 1.0 / sec if stage.startswith("fused") else None} for stage, sec in times.items()]
    ratio = times["fused, shape completion"] / times["fused, one-view fields"]
    rows.append({"featurizer": name, "stage": "shape completion / one view (derived)", "seconds": ratio,
                 "scenes_per_s": None})
    rows.append({"featurizer": name, "stage": "first call, shape completion (compile)", "seconds": compile_s,
                 "scenes_per_s": None})
    print(f"{name}: shape completion {times['fused, shape completion']:.3f} s per scene, {ratio:.1f}x the one-view "
          f"engine; scans fitted in {int(np.asarray(out.shapes.ok).sum())} of {n_det} detections", file=sys.stderr)
    return rows


def bench_batch(name, args, engine, intr) -> list[dict]:
    """Scenes/s of ``Engine.infer_batch`` over ``args.batch`` scenes of one shape (one vmapped
    call) against as many single ``infer`` calls."""
    from vimex_jax import sim

    scenes = [sim.make_scene(list(args.objects), seed=10 + i, intrinsics=intr) for i in range(args.batch)]
    rgbs, depths = [s.rgb for s in scenes], [s.depth for s in scenes]
    fns = {
        f"{args.batch} single infer calls": lambda: [engine.infer_output(r, d, intr._asdict(), key=i)
                                                     for i, (r, d) in enumerate(zip(rgbs, depths))],
        f"infer_batch of {args.batch}": lambda: engine.infer_batch(rgbs, depths, intr._asdict(), key=0),
    }
    times = time_alternating(fns, repeats=args.repeats, warmup=1)
    rows = [{"featurizer": name, "stage": stage, "seconds": sec, "scenes_per_s": args.batch / sec}
            for stage, sec in times.items()]
    single, batch = (times[k] for k in fns)
    rows.append({"featurizer": name, "stage": "infer_batch / single calls, scenes/s (derived)",
                 "seconds": single / batch, "scenes_per_s": None})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--featurizers", nargs="+", default=["classical", "dinov2_vits14", "dinov2_vitb14"])
    ap.add_argument("--size", nargs=2, type=int, default=(640, 480), metavar=("W", "H"))
    ap.add_argument("--particles", type=int, default=1024,
                    help="grasp particles per detection, shared by its parts (default: the demo's, %(default)s)")
    ap.add_argument("--proposals", type=int, default=6, help="proposal slots (default: the demo's, %(default)s)")
    ap.add_argument("--grid", type=int, default=32)
    ap.add_argument("--working-set", type=int, default=32)
    ap.add_argument("--negatives", type=int, default=10000)
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--objects", nargs="+", default=["mug_red", "pan_black"])
    ap.add_argument("--dtype", default="float32", help="on-device negatives dtype")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--max-memory", type=int, default=0,
                    help="memory records per object on the device (default: the task's, rounded up to 256)")
    ap.add_argument("--full-slots", action="store_true",
                    help="also time fields and grasps with every found proposal taken as a detection")
    ap.add_argument("--no-completion", dest="completion", action="store_false",
                    help="skip the shape-completion engine (the demo's configuration) beside the one-view one")
    ap.add_argument("--batch", type=int, default=8, help="scenes per infer_batch call timed against single calls "
                    "(0: skip; default %(default)s)")
    ap.add_argument("--quick", action="store_true", help="320x240, 256 particles, 16^3 grid, classical only")
    args = ap.parse_args(argv)
    if args.quick:
        args.size, args.particles, args.grid, args.featurizers = (320, 240), 256, 16, ["classical"]
        args.negatives, args.repeats = 2000, 2
    rows = []
    for name in args.featurizers:
        rows.extend(bench_one(name, args))
    table = markdown_table(
        ["featurizer", "stage", "seconds", "scenes/s"],
        [[r["featurizer"], r["stage"], r["seconds"], "" if r["scenes_per_s"] is None else r["scenes_per_s"]]
         for r in rows])
    print(f"Engine, {args.size[0]}x{args.size[1]}, {args.proposals} proposal slots, {args.particles} particles "
          f"per detection (shared by its parts), {args.grid}^3 grid, {args.negatives} negatives, working set {args.working_set}\n")
    print(table)
    for name, goal in GOALS.items():
        fused = [r["seconds"] for r in rows if r["featurizer"] == name and r["stage"].startswith("fused")]
        if fused:
            print(f"\n{name}: {fused[0]:.3f} s per scene (goal <= {goal} s): {'met' if fused[0] <= goal else 'NOT met'}")
    path = write_json("engine", {"args": {k: v for k, v in vars(args).items()}, "rows": rows, "goals_s": GOALS})
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
