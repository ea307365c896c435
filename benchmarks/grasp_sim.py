"""Grasp benchmark over procedural object families: a train and a held-out split, two referees.

Protocol (``vimex_jax.sim.protocol``). Each family of the split is one task object, described
from its split's *annotated* instance only, as a user would: 5 exemplar photos of that one
instance, scribbles on its parts, its mesh as the memory and the scan; the classical
featurizer; a store of background negatives. Scenes hold 1-4 objects of the split's families
(each the annotated instance or, half the time, a second instance of its family), upright or
lying, under a random camera with depth noise. For every asked part of every object that shows,
the engine runs on the scene (once per scene), the detection covering the object with the
right family is taken, and its best grasp of the part is judged by

- the physics referee (``sim.physics.PhysicsReferee``, MuJoCo): the gripper opens to the
  planned width, approaches from 5 cm back, closes with its grip force, lifts 15 cm, holds and
  shakes; success = lifted, held and both fingers on the asked part;
- the analytic referee (``sim.GraspEvaluator``): antipodal, collision-free, on the part.

Splits: ``train`` (families 1-8, instance seeds below 1000) is where every setting may be
chosen; ``heldout`` (new instances of those families and two families never used to choose
anything) is reported beside it, and a default chosen on it does not count.

Failures are attributed to the first stage that failed: recognition (no correct detection),
no grasp (no particle with finite weight), then the referee's own reason.

    python benchmarks/grasp_sim.py --split train                 # 48 scenes, both referees
    python benchmarks/grasp_sim.py --split heldout --referee physics
    python benchmarks/grasp_sim.py --split train --gripper robotiq_2f85
    python benchmarks/grasp_sim.py --quick                       # 6 scenes, a smoke test
    python benchmarks/grasp_sim.py --grasp cone_margin=0.05     # one setting against the defaults
    python benchmarks/grasp_sim.py --no-shape-completion         # one-view fields only
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from collections import Counter

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))

import numpy as np  # noqa: E402

from _common import RESULTS, markdown_table, write_json  # noqa: E402

REFEREES = ("physics", "analytic", "both")


def scene_picture(case, det, intrinsics, gripper, top: int = 3):
    """RGB with the asked part's best grasps drawn, beside the part's field heatmap."""
    from vimex_jax import visualize

    rgb = case.scene.rgb
    if det is None:
        return visualize.side_by_side(rgb, visualize.part_heatmap(rgb, np.full(rgb.shape[:2], np.nan), title="not recognised"))
    best = det.best_grasps.get(case.part_name, [])[:top]
    drawn = visualize.draw_grasps(rgb, np.stack([g.pose for g in best]) if best else np.zeros((0, 4, 4)),
                                  [g.width for g in best], intrinsics, gripper)
    grid = det.field.grid
    prob = visualize.part_probability_image(det.part_prob[case.part_name], np.asarray(grid.origin),
                                            np.asarray(grid.voxel_size), case.scene.depth, intrinsics, det.mask)
    return visualize.side_by_side(drawn, visualize.part_heatmap(rgb, prob, title=f"p[{case.part_name}]"))


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--split", default="train", choices=("train", "heldout"),
                    help="train: where settings may be chosen; heldout: new instances and two unseen families")
    ap.add_argument("--referee", default="both", choices=REFEREES, help="who judges the grasps (default both)")
    ap.add_argument("--gripper", default="default", metavar="NAME|JSON",
                    help="gripper preset (default, robotiq_2f85, franka_hand) or a JSON file of GripperConfig fields")
    ap.add_argument("--scenes", type=int, default=None, help="scenes (default 48, quick 6)")
    ap.add_argument("--quick", action="store_true", help="6 scenes: a smoke test")
    ap.add_argument("--particles", type=int, default=1024, help="grasp particles per detection (default 1024)")
    ap.add_argument("--voxels", type=int, default=32, help="voxels per side of each object's grid (default 32)")
    ap.add_argument("--memory", type=int, default=512, help="memory records per object (default 512)")
    ap.add_argument("--seed", type=int, default=0, help="scene, exemplar and PRNG seed (default 0)")
    ap.add_argument("--no-depth-noise", action="store_true", help="clean depth (default: the sensor noise model)")
    ap.add_argument("--distractors", action="store_true", help="add objects no case asks about")
    ap.add_argument("--no-shape-completion", action="store_true",
                    help="grasp from the one-view fields alone (EngineConfig.shape = None)")
    ap.add_argument("--grasp", action="append", default=[], metavar="PATH=VALUE",
                    help="override a GraspConfig number by its dotted path, e.g. --grasp cone_margin=0.05")
    ap.add_argument("--engine", action="append", default=[], metavar="PATH=VALUE",
                    help="override an EngineConfig number by its dotted path, e.g. --engine shape.part_weight=0")
    ap.add_argument("--classical", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a ClassicalConfig number of the featurizer, e.g. --classical weight_thickness=2")
    ap.add_argument("--out", default=None, help="folder for the failures' pictures (default results/grasp_sim_SPLIT)")
    ap.add_argument("--name", default=None, help="results file stem (default grasp_sim_SPLIT)")
    args = ap.parse_args(argv)
    if args.particles < 2 or args.voxels < 2 or args.memory < 1:
        ap.error("--particles must be at least 2, --voxels at least 2 and --memory at least 1")
    args.scenes = args.scenes if args.scenes is not None else (6 if args.quick else 48)
    if args.scenes < 1:
        ap.error("--scenes must be at least 1")
    args.name = args.name or f"grasp_sim_{args.split}"
    args.out = args.out or os.path.join(RESULTS, args.name)
    return ap, args


def configs(ap, args):
    """The gripper, grasp and engine overrides and the featurizer, read before anything is built
    so that a mistyped one fails in seconds."""
    from vimex_jax.configs import number_paths, replace_path
    from vimex_jax.engine import EngineConfig
    from vimex_jax.errors import InputError
    from vimex_jax.features.classical import ClassicalConfig, ClassicalFeaturizer
    from vimex_jax.grasp import GraspConfig
    from vimex_jax.grasp.gripper import load_gripper

    def overridden(base, options, flag):
        try:
            pairs = [o.split("=", 1) for o in options]
            return dataclasses.replace(base, **{k: type(getattr(base, k))(float(v)) for k, v in pairs})
        except InputError as err:
            ap.error(f"{flag}: {err}")
        except AttributeError as err:
            ap.error(f"{flag} names a field {type(base).__name__} does not have ({err})")
        except (ValueError, TypeError) as err:
            ap.error(f"{flag} takes FIELD=VALUE with a {type(base).__name__} number field ({err})")

    def path_overridden(base, options, flag):
        name = type(base).__name__
        numbers = number_paths(base)
        for option in options:
            path, eq, value = option.partition("=")
            if not eq:
                ap.error(f"{flag} takes PATH=VALUE with a number field of {name}, got {option!r}")
            if path not in numbers:
                ap.error(f"{flag} names {path!r}, not a number field of {name}; one of: {', '.join(numbers)}")
            try:
                number = numbers[path](float(value))
            except ValueError as err:
                ap.error(f"{flag} takes PATH=VALUE with a number field of {name} ({err})")
            try:
                base = replace_path(base, path, number)
            except InputError as err:
                ap.error(f"{flag}: {err}")
        return base

    try:
        gripper = load_gripper(args.gripper)
    except InputError as err:
        ap.error(f"--gripper: {err}")
    grasp = path_overridden(GraspConfig(num_particles=args.particles, top_k=min(16, args.particles), gripper=gripper),
                            args.grasp, "--grasp")
    shape = {"shape": None} if args.no_shape_completion else {}
    path_overridden(EngineConfig.sim_benchmark(**shape), args.engine, "--engine")
    try:
        featurizer = ClassicalFeaturizer(overridden(ClassicalConfig(), args.classical, "--classical"))
    except InputError as err:
        ap.error(f"--classical: {err}")
    return gripper, grasp, featurizer, lambda config: path_overridden(config, args.engine, "--engine")


def judge(case, det, referees, gripper):
    """One case's verdicts: {referee: (success, reason)} and the best grasp."""
    best = det.best_grasps.get(case.part_name, []) if det is not None else []
    out = {}
    for name, referee in referees.items():
        if det is None:
            out[name] = (False, "recognition")
            continue
        if not best:
            out[name] = (False, "no grasp")
            continue
        g = best[0]
        width = np.asarray([np.clip(g.width, 1e-4, gripper.max_opening)])
        e = referee.evaluate(np.asarray(g.pose, np.float64)[None], width, case.target_object, case.part_name)
        if name == "physics":
            out[name] = (bool(e.success[0]), str(e.reason[0]))
        else:
            from vimex_jax.sim.verdicts import first_failure

            reason = first_failure(True, True, bool(e.antipodal[0]), bool(e.collision_free[0]), bool(e.on_part[0]))
            out[name] = (bool(e.success[0]), reason)
    return out, best


def rate(cases, referee, field="success"):
    hits = [c["verdicts"][referee]["success"] for c in cases] if field == "success" else [c[field] for c in cases]
    return (sum(hits) / len(hits), len(hits)) if hits else (float("nan"), 0)


def pct(x, n):
    return f"{100 * x:.1f} % ({round(x * n)}/{n})" if n else "-"


def tables(cases_doc, referees):
    """Markdown: the summary by instance kind, then per family and part."""
    first = [c for c in cases_doc if c["annotated"]]
    second = [c for c in cases_doc if not c["annotated"]]
    second_seen = [c for c in second if c["recognised"]]
    rows = []
    for label, sel in (("first instances (annotated)", first), ("second instances", second),
                       ("second instances, recognised", second_seen), ("all", cases_doc)):
        rows.append([label, len(sel), pct(*rate(sel, None, "recognised")) if sel else "-",
                     *(pct(*rate(sel, r)) for r in referees)])
    summary = markdown_table(["cases", "n", "recognised", *referees], rows)
    per = []
    keys = sorted({(c["family"], c["part"]) for c in cases_doc})
    for fam, part in keys:
        sel = [c for c in cases_doc if (c["family"], c["part"]) == (fam, part)]
        f = [c for c in sel if c["annotated"]]
        s = [c for c in sel if not c["annotated"]]
        per.append([fam, part, *(pct(*rate(x, r)) for r in referees for x in (f, s))])
    family_table = markdown_table(["family", "part", *(f"{r}, {k}" for r in referees for k in ("first", "second"))], per)
    return summary, family_table


def main(argv=None) -> int:
    ap, args = parse_args(argv)
    gripper, grasp, featurizer, engine_overrides = configs(ap, args)

    from tqdm import tqdm

    from vimex_jax import demo, visualize
    from vimex_jax.engine import Engine
    from vimex_jax.sim import GraspEvaluator
    from vimex_jax.sim.families import FAMILIES
    from vimex_jax.sim import PhysicsReferee
    from vimex_jax.sim.protocol import annotated_instance, split_cases, split_families

    referee_names = ("physics", "analytic") if args.referee == "both" else (args.referee,)
    families = split_families(args.split)
    config = demo.DemoConfig(negative_instances=(), backgrounds=24, particles=args.particles, max_proposals=6,
                             seed=args.seed, voxels=(args.voxels,) * 3)
    intrinsics = config.intrinsics.to_camera()
    annotations = [demo.Annotation(f, annotated_instance(f, args.split), FAMILIES[f].asked_parts) for f in families]
    t0 = time.perf_counter()
    described = demo.describe(featurizer, config, annotations, (), max_memory=args.memory)
    t_describe = time.perf_counter() - t0
    shape = {"shape": None} if args.no_shape_completion else {}
    max_parts = max(len(a.parts) for a in annotations)
    engine_config = engine_overrides(demo.engine_config(featurizer, config, len(families), max_parts=max_parts,
                                                        max_memory=args.memory, grasp=grasp, **shape))
    engine = Engine(described.task, featurizer, engine_config)

    os.makedirs(args.out, exist_ok=True)
    cases = list(split_cases(args.split, scenes=args.scenes, seed=args.seed, intrinsics=config.intrinsics,
                             depth_noise=not args.no_depth_noise, distractors=args.distractors))
    by_scene: dict[int, list] = {}
    for case in cases:
        by_scene.setdefault(case.scene_index, []).append(case)
    cases_doc, infer_times, judge_times = [], [], Counter()
    for index, group in tqdm(by_scene.items(), desc="scenes", unit="scene", file=sys.stderr, disable=None):
        scene = group[0].scene
        t1 = time.perf_counter()
        result = engine.infer(scene.rgb, scene.depth, intrinsics, key=args.seed * 1000 + index)
        infer_times.append(time.perf_counter() - t1)
        matches = demo.match_detections(scene, result)
        referees = {}
        for name in referee_names:
            t2 = time.perf_counter()
            referees[name] = PhysicsReferee(scene, gripper) if name == "physics" else GraspEvaluator(scene, gripper)
            judge_times[name] += time.perf_counter() - t2
        for case in group:
            det = next((d for d, gt in zip(result, matches) if gt == case.target_object and d.object == case.family), None)
            t2 = time.perf_counter()
            verdicts, best = judge(case, det, referees, gripper)
            judge_times["judging"] += time.perf_counter() - t2
            stem = f"scene{index}_{case.target_object}_{case.family}_{case.part_name}"
            failed = not all(ok for ok, _ in verdicts.values())
            if failed:
                visualize.write_png(os.path.join(args.out, f"{stem}.png"), scene_picture(case, det, intrinsics, gripper))
            cases_doc.append({
                "scene": index, "object": case.target_object, "family": case.family, "instance_seed": case.instance_seed,
                "annotated": case.annotated, "pose": case.pose_kind, "part": case.part_name,
                "recognised": det is not None, "scan_fitted": det is not None and bool(det.shape.ok),
                "verdicts": {r: {"success": ok, "reason": why} for r, (ok, why) in verdicts.items()},
                "best_grasp": None if not best else {"pose": np.asarray(best[0].pose).tolist(),
                                                     "width": float(best[0].width), "routine": best[0].routine},
                "picture": f"{stem}.png" if failed else None})

    summary, family_table = tables(cases_doc, referee_names)
    agreement = None
    if len(referee_names) == 2:
        agreement = float(np.mean([c["verdicts"]["physics"]["success"] == c["verdicts"]["analytic"]["success"]
                                   for c in cases_doc]))
    failures = {r: dict(Counter(c["verdicts"][r]["reason"] for c in cases_doc if not c["verdicts"][r]["success"]))
                for r in referee_names}
    med = float(np.median(infer_times[1:])) if len(infer_times) > 1 else float("nan")
    print(f"split {args.split}: {len(cases_doc)} cases on {len(by_scene)} scenes, families {', '.join(families)}; "
          f"gripper {args.gripper}, {args.particles} particles, shape completion {'off' if args.no_shape_completion else 'on'}")
    print()
    print(summary)
    print()
    print(family_table)
    print()
    if agreement is not None:
        print(f"referees agree on {100 * agreement:.1f} % of the cases")
    for r, causes in failures.items():
        print(f"{r} failures by first failing stage: " + (", ".join(f"{k} {v}" for k, v in sorted(causes.items())) or "none"))
    print(f"describe {t_describe:.1f} s; engine per scene: first (compile) {infer_times[0]:.1f} s, then median {med:.2f} s; "
          + ", ".join(f"{k} {v:.1f} s in all" for k, v in judge_times.items()))
    print(f"pictures of the failures in {args.out}")
    os.makedirs(RESULTS, exist_ok=True)
    md_path = os.path.join(RESULTS, f"{args.name}.md")
    with open(md_path, "w") as f:
        f.write(f"# Grasp benchmark, split {args.split} (classical featurizer, gripper {args.gripper})\n\n"
                + summary + "\n\n" + family_table + "\n")
    path = write_json(args.name, {
        "config": {"split": args.split, "referees": list(referee_names), "gripper": args.gripper,
                   "gripper_config": dataclasses.asdict(gripper), "scenes": args.scenes, "particles": args.particles,
                   "voxels": args.voxels, "memory": args.memory, "seed": args.seed,
                   "depth_noise": not args.no_depth_noise, "distractors": args.distractors,
                   "shape_completion": not args.no_shape_completion, "grasp_overrides": args.grasp,
                   "engine_overrides": args.engine, "classical_overrides": args.classical,
                   "image_size": list(config.image_size), "views": config.views, "featurizer": featurizer.identity()},
        "families": list(families),
        "rates": {r: {"first_instance": rate([c for c in cases_doc if c["annotated"]], r)[0],
                      "second_instance": rate([c for c in cases_doc if not c["annotated"]], r)[0],
                      "second_recognised": rate([c for c in cases_doc if not c["annotated"] and c["recognised"]], r)[0]}
                  for r in referee_names},
        "agreement": agreement,
        "failures": failures,
        "seconds": {"describe": t_describe, "first_scene": infer_times[0], "median_scene": med, **judge_times},
        "cases": cases_doc,
    })
    print(f"wrote {path} and {md_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
