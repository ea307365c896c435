"""``vimex demo``: describe a task from synthetic exemplars, run it on synthetic scenes, grade it."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vimex_jax.cli import add_gripper_option, gripper_from

HELP = "describe a task from synthetic exemplars and run it on synthetic scenes (no weights, no downloads)"

DESCRIPTION = """\
The whole Vimex loop on a fresh machine, with the weight-free classical featurizer:

1. describe: a mug and a drill are photographed away from the scene (5 exemplar views each);
   scribbles inside one instance's parts (mug: body, handle; drill: handle, top) give the
   parts, its mesh gives the memory (antipodal distances); other synthetic objects and
   background crops make a small negative store;
2. infer: the compiled engine finds the objects in random table-top scenes (the annotated
   instances, their second instances, and distractors), builds the 3D part fields and samples
   6-DoF grasp particles;
3. grade: every recognised object's best grasp per part is judged against the ground-truth
   meshes: antipodal, collision-free, on the part, success.

Writes into --out: task/ and negatives.store/ (reusable with `vimex infer --task OUT/task`),
per scene sceneN_detections.png (outlines, labels, nearest exemplars: green positive, red
negative), sceneN_<det>_<object>_<part>_field.png (part heatmaps), sceneN_grasps.png,
sceneN_grasps.json, sceneN_graspnet.npy (graspnetAPI rows), sceneN_scene.ply (point cloud and
grippers), and summary.json.

The first scene compiles the engine (about 20 s on two cores, then cached on disk for the
next run); later scenes reuse it.

examples:
  vimex demo                          # 3 scenes at 640x480 into ./vimex_demo
  vimex demo --quick --out /tmp/demo  # small images, fewer particles: a fast smoke test
  vimex demo --scenes 10 --seed 3
"""


def register(subparsers) -> None:
    p = subparsers.add_parser("demo", help=HELP, description=DESCRIPTION,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="vimex_demo", metavar="DIR", help="output folder (default ./vimex_demo)")
    p.add_argument("--scenes", type=int, default=None, metavar="N", help="synthetic scenes to run (default 3, quick 2)")
    p.add_argument("--seed", type=int, default=0, help="seed of the scenes and grasp sampling (default 0)")
    p.add_argument("--quick", action="store_true", help="320x240 images, 3 views, 256 particles: a fast smoke test")
    p.add_argument("--no-ply", action="store_true", help="skip the .ply point clouds")
    add_gripper_option(p)
    p.set_defaults(func=run)


def demo_config(quick: bool):
    from vimex_jax.demo import DemoConfig

    if quick:
        return DemoConfig(image_size=(240, 320), views=3, backgrounds=6, particles=256, voxels=(24, 24, 24),
                          max_proposals=4)
    return DemoConfig(particles=512)


def scene_objects(task_instances, rng) -> list[str]:
    """A task instance or its category's other instance, plus up to two distractors."""
    from vimex_jax.demo import category_of
    from vimex_jax.sim import CATALOG

    first = str(rng.choice(CATALOG[category_of(str(rng.choice(list(task_instances))))]))
    others = [n for c, names in CATALOG.items() for n in names if c != category_of(first)]
    extra = int(rng.integers(0, 3))
    return [first] + [str(n) for n in rng.choice(others, extra, replace=False)]


def _tick(ok: bool) -> str:
    return "yes" if ok else "no"


def run(args) -> int:
    from vimex_jax.errors import InputError

    gripper = gripper_from(args)
    n_scenes = args.scenes if args.scenes is not None else (2 if args.quick else 3)
    if n_scenes < 1:
        raise InputError(f"--scenes must be >= 1, got {n_scenes}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a directory")

    import dataclasses
    import json

    import numpy as np
    from tqdm import tqdm

    from vimex_jax import demo
    from vimex_jax.engine import Engine
    from vimex_jax.features.registry import make_featurizer
    from vimex_jax.sim import GraspEvaluator, make_scene

    config = demo_config(args.quick)
    featurizer = make_featurizer("classical")
    out.mkdir(parents=True, exist_ok=True)
    with tqdm(total=len(config.instances) + len(demo.negative_instances(config)), desc="describing the task", unit="object",
              file=sys.stderr, disable=None) as bar:
        described = demo.build_task(featurizer, config, progress=bar.update)
    demo.save_store(out / "negatives.store", described)
    task = described.task
    task.save(out / "task")
    print(task.summary())
    print(f"wrote {out / 'task'} and {out / 'negatives.store'}")

    base = demo.engine_config(featurizer, config, len(task.objects))
    engine = Engine(task, featurizer, base.replace(grasp=dataclasses.replace(base.grasp, gripper=gripper)))
    rng = np.random.default_rng(args.seed)
    verdicts, recog, scenes_doc = [], [], []
    print("running the engine (the first scene compiles it)", file=sys.stderr)
    for s in tqdm(range(n_scenes), desc="scenes", unit="scene", file=sys.stderr, disable=None):
        names = scene_objects(config.instances, rng)
        scene = make_scene(names, seed=int(rng.integers(1 << 30)), intrinsics=config.intrinsics)
        result = engine.infer(scene.rgb, scene.depth, scene.intrinsics.to_camera(), key=args.seed * 1000 + s)
        matches = demo.match_detections(scene, result)
        summary = demo.recognition_summary(scene, result, matches, task.object_names())
        graded = demo.grade_grasps(scene, result, matches, GraspEvaluator(scene, gripper))
        stem = f"scene{s}"
        demo.write_outputs(out, stem, scene.rgb, scene.depth, scene.intrinsics.to_camera(), result,
                           described.thumbnails, gripper=gripper, ply=not args.no_ply)
        tqdm.write(f"scene {s}: {', '.join(names)}", file=sys.stdout)
        for i, (det, gt) in enumerate(zip(result, matches)):
            truth = scene.names[gt] if gt >= 0 else "nothing"
            nearest = det.neighbours[0] if det.neighbours else None
            near_id = nearest and (described.negative_names[nearest.id] if nearest.kind == "store negative"
                                   else nearest.id)
            tqdm.write(f"  detection {i}: {det.object} ({det.rank} of K={det.k} negatives nearer"
                       f"{'' if det.exact else ', inexact'}"
                       + (f"; nearest {nearest.kind} {near_id} d={nearest.distance:+.3f}" if nearest else "")
                       + f"; scan {'fitted' if det.shape.ok else 'not fitted'}"
                       + f") -> ground truth: {truth}", file=sys.stdout)
        for v in graded:
            tqdm.write(f"    grasp {v.object}/{v.part}: antipodal {_tick(v.antipodal)}, collision-free "
                       f"{_tick(v.collision_free)}, on part {_tick(v.on_part)} -> "
                       f"{'SUCCESS' if v.success else 'fail'}", file=sys.stdout)
        recog.append(summary)
        verdicts.extend(v._replace(detection=s) for v in graded)
        scenes_doc.append({"scene": stem, "objects": names, "recognition": summary,
                           "detections": [{"object": d.object, "ground_truth": scene.names[g] if g >= 0 else None,
                                           "exact": d.exact, "rank": d.rank, "k": d.k,
                                           "scan_fitted": bool(d.shape.ok)} for d, g in zip(result, matches)],
                           "grasps": [v._asdict() for v in graded]})

    print("\ngrasp success per object and part (best grasp, judged on the ground truth):")
    keys = sorted({(v.object, v.part) for v in verdicts})
    for obj, part in keys:
        vs = [v for v in verdicts if (v.object, v.part) == (obj, part)]
        print(f"  {obj:8s} {part:8s} {sum(v.success for v in vs)}/{len(vs)}  (antipodal "
              f"{sum(v.antipodal for v in vs)}, collision-free {sum(v.collision_free for v in vs)}, "
              f"on part {sum(v.on_part for v in vs)})")
    total = {k: sum(r[k] for r in recog) for k in ("correct", "false_positive", "missed", "in_scene")}
    print(f"recognition: {total['correct']} correct, {total['false_positive']} wrong or spurious, "
          f"{total['missed']} of {total['in_scene']} task objects missed")
    rate = sum(v.success for v in verdicts) / max(len(verdicts), 1)
    print(f"grasp success: {sum(v.success for v in verdicts)}/{len(verdicts)} ({100 * rate:.0f} %)")
    doc = {"config": {"quick": bool(args.quick), "scenes": n_scenes, "seed": args.seed,
                      "image_size": list(config.image_size), "particles": config.particles,
                      "gripper": args.gripper},
           "recognition": total, "grasp_success": rate, "scenes": scenes_doc}
    (out / "summary.json").write_text(json.dumps(doc, indent=1, default=bool))
    print(f"wrote pictures, grasps (JSON, graspnet .npy, .ply) and summary.json to {out}")
    return 0
