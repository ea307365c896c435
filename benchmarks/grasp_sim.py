"""Affordance benchmark (paper section 7): grasp a named part, end to end, on synthetic scenes.

Protocol (``sim.benchmark_scenes``): 3 categories (mug, pan, drill) x 4 poses x 2 parts of the
category's first instance, plus the same for its second instance. The task is described from
the FIRST instance only (5 exemplar views, scribbles from its part labels, memory from its
mesh), with the weight-free classical featurizer and a small store of background negatives;
the three categories are three objects of one task. For each case the engine runs on the
scene, the detection that covers the object (IoU >= 0.5) with the right category is taken, and
its best grasp of the asked part is judged by the referee (``sim.GraspEvaluator``):
antipodal, collision-free, on the part; success = all three. The paper reports 12/12.

Objects are defined as in the paper's real-world protocol ("All objects are defined using 10
RGBD images ... annotations solely come from the images of one instance"): by default the
exemplar views of BOTH instances of a category are the object's positives (recognition), while
the part scribbles and the memory come from the first instance only, so grasping the second
instance still generalises the annotations. ``--single-instance-positives`` defines each object
by its first instance's views alone (the stricter variant; the classical featurizer is colour-
driven, so it rarely recognises a differently coloured second instance then).

Failures are attributed to the first stage that failed: recognition (no correct detection),
no grasp (no particle with finite weight), then antipodal / collision / off-part.

    python benchmarks/grasp_sim.py                 # 48 cases at 640x480
    python benchmarks/grasp_sim.py --quick         # first instances only, 2 poses
    python benchmarks/grasp_sim.py --out /tmp/g    # pictures elsewhere
    python benchmarks/grasp_sim.py --grasp part_mass.weight=6 --classical weight_thickness=2
                                                   # one config against the defaults
    python benchmarks/grasp_sim.py --voxels 48 --memory 2048   # finer grids, more records
    python benchmarks/grasp_sim.py --ceilings      # what better ranking could reach
    python benchmarks/grasp_sim.py --no-shape-completion   # one-view fields only
    python benchmarks/grasp_sim.py --engine shape.register.scale_range=0   # rigid scan fits
    python benchmarks/grasp_sim.py --engine shape.part_weight=0   # no parts read on the scan
    python benchmarks/grasp_sim.py --no-scan-labels   # scan parts from the descriptors alone

Shape completion (``EngineConfig.shape``, on here as in the demo: ``EngineConfig.sim_benchmark``): the task keeps the
annotated instance's mesh, the engine registers it to each detection and, where the fit passes,
fills in the field's hidden side, so the far finger is tested against the far side it will meet,
weighs both fingers' contacts on the posed scan against the friction cone (``grasp.contacts``;
``--grasp scan.contact_weight=0`` turns that term off) and charges a grasp the posed scan passes
through (``--grasp scan.collision_weight=0`` turns that off). The fit may stretch the scan by up
to 20 % along each of its axes (``RegisterConfig.scale_range``, the demo's
``EngineConfig.sim_benchmark``), so a second instance of other proportions can be fitted too;
``--engine shape.register.scale_range=0`` keeps it rigid. The "scan fitted" column says where a fit passed;
elsewhere the detection keeps the one-view field. The scan's samples carry part labels from the
scribbles (``DemoConfig.scan_labels``), which the engine reads where a fit barely stretches the
scan (``ShapeCompletion.label_stretch``: the annotated instance) and the samples' descriptors
elsewhere.

``--ceilings`` asks where the misses come from. For the first key it judges every particle with a
finite weight, heaviest first, and reports three rates besides the real one:
  - known geometry: the heaviest particle that is antipodal and collision-free, as if the weights
    knew the hidden side of the object;
  - known part: the heaviest particle on the asked part, as if the part field were exact;
  - any particle: some particle succeeds (the particle set's own limit).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))

import numpy as np  # noqa: E402

from _common import RESULTS, markdown_table, write_json  # noqa: E402

from vimex_jax.sim.verdicts import ceiling_verdicts, first_failure, judged_widths  # noqa: E402


def scene_picture(case, det, intrinsics, top: int = 3):
    """RGB with the asked part's best grasps drawn, beside the part's field heatmap."""
    from vimex_jax import visualize

    rgb = case.scene.rgb
    if det is None:
        return visualize.side_by_side(rgb, visualize.part_heatmap(rgb, np.full(rgb.shape[:2], np.nan), title="not recognised"))
    best = det.best_grasps.get(case.part_name, [])[:top]
    drawn = visualize.draw_grasps(rgb, np.stack([g.pose for g in best]) if best else np.zeros((0, 4, 4)),
                                  [g.width for g in best], intrinsics)
    grid = det.field.grid
    prob = visualize.part_probability_image(det.part_prob[case.part_name], np.asarray(grid.origin),
                                            np.asarray(grid.voxel_size), case.scene.depth, intrinsics, det.mask)
    return visualize.side_by_side(drawn, visualize.part_heatmap(rgb, prob, title=f"p[{case.part_name}]"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--single-instance-positives", action="store_true",
                    help="define each object by its annotated instance's views only (default: the "
                         "exemplar views of both instances of the category are positives)")
    ap.add_argument("--quick", action="store_true", help="first instances only, 2 poses (12 cases)")
    ap.add_argument("--poses", type=int, default=None, help="poses per instance (default 4, quick 2)")
    ap.add_argument("--no-second-instance", action="store_true", help="skip the second instances")
    ap.add_argument("--particles", type=int, default=4096,
                    help="grasp particles per detection, shared by its parts (default 4096)")
    ap.add_argument("--voxels", type=int, default=32, help="voxels per side of each object's grid (default 32)")
    ap.add_argument("--memory", type=int, default=512, help="memory records per object (default 512)")
    ap.add_argument("--seed", type=int, default=0, help="benchmark and exemplar seed (default 0)")
    ap.add_argument("--keys", type=int, default=1,
                    help="run the engine on every scene with this many PRNG keys and also report the "
                         "mean success over them (the best particle varies with the key; default 1)")
    ap.add_argument("--ceilings", action="store_true",
                    help="also judge every particle of the first key and report the success of better "
                         "rankings: known geometry, known part, any particle (module docstring)")
    ap.add_argument("--out", default=os.path.join(RESULTS, "grasp_sim"), help="folder for the per-scene pictures")
    ap.add_argument("--grasp", action="append", default=[], metavar="PATH=VALUE",
                    help="override a GraspConfig number by its dotted path into the nested configs, "
                         "e.g. --grasp scan.contact_weight=0 or --grasp part_mass.weight=4 (repeatable)")
    ap.add_argument("--classical", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a ClassicalConfig number of the featurizer, e.g. --classical "
                         "weight_thickness=2 (repeatable)")
    ap.add_argument("--engine", action="append", default=[], metavar="PATH=VALUE",
                    help="override an EngineConfig number by its dotted path, e.g. --engine "
                         "shape.part_weight=0 to leave the part fields to the view alone, --engine "
                         "shape.register.scale_range=0 for rigid scan fits (repeatable)")
    ap.add_argument("--no-shape-completion", action="store_true",
                    help="grasp from the one-view fields alone: do not register the annotated "
                         "instance's scan to the detections (EngineConfig.shape = None)")
    ap.add_argument("--scan-labels", action=argparse.BooleanOptionalAction, default=True,
                    help="label the scans' samples with their parts from the scribbles (DemoConfig.scan_labels, "
                         "the default); --no-scan-labels reads them from their descriptors everywhere")
    ap.add_argument("--name", default="grasp_sim", help="results file stem (default grasp_sim)")
    args = ap.parse_args(argv)
    if args.keys < 1:
        ap.error("--keys must be at least 1")
    if args.particles < 1:
        ap.error("--particles must be at least 1")
    if args.voxels < 2 or args.memory < 1:
        ap.error("--voxels must be at least 2 and --memory at least 1")

    # The overrides first, so a mistyped one fails before anything is built.
    from vimex_jax.errors import InputError
    from vimex_jax.features.classical import ClassicalConfig, ClassicalFeaturizer
    from vimex_jax.configs import number_paths, replace_path
    from vimex_jax.grasp import GraspConfig

    def overridden(base, options, flag):
        """``base`` with ``--flag FIELD=VALUE`` numbers replaced, each cast to the field's type."""
        try:
            pairs = [o.split("=", 1) for o in options]
            return dataclasses.replace(base, **{k: type(getattr(base, k))(float(v)) for k, v in pairs})
        except InputError as err:  # a value the config refuses
            ap.error(f"{flag}: {err}")
        except AttributeError as err:
            ap.error(f"{flag} names a field {type(base).__name__} does not have ({err})")
        except (ValueError, TypeError) as err:
            ap.error(f"{flag} takes FIELD=VALUE with a {type(base).__name__} number field ({err})")

    def path_overridden(base, options, flag):
        """``base`` with ``--flag PATH=VALUE`` numbers replaced, PATH dotted into the nested
        configs (``scan.contact_weight``), each value cast to the field's type."""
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
            except InputError as err:  # a value the config refuses
                ap.error(f"{flag}: {err}")
        return base

    grasp = path_overridden(GraspConfig(num_particles=args.particles, top_k=min(16, args.particles)), args.grasp,
                            "--grasp")
    from vimex_jax.engine import EngineConfig

    base = EngineConfig.sim_benchmark(shape=None) if args.no_shape_completion else EngineConfig.sim_benchmark()
    path_overridden(base, args.engine, "--engine")  # a mistyped path fails here, before anything is built
    try:  # without overrides, the default classical featurizer
        featurizer = ClassicalFeaturizer(overridden(ClassicalConfig(), args.classical, "--classical"))
    except InputError as err:
        ap.error(f"--classical: {err}")

    from tqdm import tqdm

    from vimex_jax import demo, visualize
    from vimex_jax.engine import Engine
    from vimex_jax.sim import CATALOG, GraspEvaluator, benchmark_scenes

    poses = args.poses or (2 if args.quick else 4)
    second = not (args.quick or args.no_second_instance)
    instances = tuple(names[0] for names in CATALOG.values())
    config = demo.DemoConfig(instances=instances, negative_instances=(), backgrounds=24,
                             particles=args.particles, max_proposals=4, seed=args.seed,
                             voxels=(args.voxels,) * 3,
                             category_positives=not args.single_instance_positives, scan_labels=args.scan_labels)
    intrinsics = config.intrinsics.to_camera()
    t0 = time.perf_counter()
    described = demo.build_task(featurizer, config, max_memory=args.memory)
    t_describe = time.perf_counter() - t0
    completion = {"shape": None} if args.no_shape_completion else {}
    engine_config = path_overridden(demo.engine_config(featurizer, config, len(instances), max_memory=args.memory,
                                                       grasp=grasp, **completion), args.engine, "--engine")
    engine = Engine(described.task, featurizer, engine_config)

    os.makedirs(args.out, exist_ok=True)
    rows, cases_doc, infer_times = [], [], []
    cache: dict[int, tuple] = {}
    cases = list(benchmark_scenes(args.seed, poses=poses, second_instance=second, intrinsics=config.intrinsics))
    for case in tqdm(cases, desc="cases", unit="case", file=sys.stderr, disable=None):
        key = id(case.scene)
        if key not in cache:
            runs = []
            for k in range(args.keys):
                t1 = time.perf_counter()
                result = engine.infer(case.scene.rgb, case.scene.depth, intrinsics, key=args.seed + 1000 * k)
                infer_times.append(time.perf_counter() - t1)
                runs.append((result, demo.match_detections(case.scene, result)))
            cache.clear()
            cache[key] = (runs, GraspEvaluator(case.scene))
        runs, referee = cache[key]

        def judge(result, matches):
            det = next((d for d, gt in zip(result, matches) if gt == case.target_object and d.object == case.category), None)
            best = det.best_grasps.get(case.part_name, []) if det is not None else []
            verdict = dict(antipodal=False, collision_free=False, on_part=False, success=False)
            if best:
                g = best[0]
                e = referee.evaluate(np.asarray(g.pose)[None], judged_widths(referee, [g.width]),
                                     case.target_object, case.part_name)
                verdict = {k: bool(getattr(e, k)[0]) for k in verdict}
            return det, best, verdict

        judged = [judge(*run) for run in runs]
        det, best, verdict = judged[0]
        ceilings = ceiling_verdicts(referee, det, case) if args.ceilings else {}
        over_keys = float(np.mean([v["success"] for _, _, v in judged]))
        result = runs[0][0]
        labels = [d.object for d in result]
        failure = first_failure(det is not None, bool(best), verdict["antipodal"], verdict["collision_free"], verdict["on_part"])
        second_inst = case.instance != case.annotated_instance
        stem = f"{case.instance}_pose{case.pose_index}_{case.part_name}"
        visualize.write_png(os.path.join(args.out, f"{stem}.png"), scene_picture(case, det, intrinsics))
        fitted = det is not None and bool(det.shape.ok)
        rows.append([case.category, case.instance, case.pose_index, case.part_name, "yes" if det is not None else "no",
                     "yes" if fitted else "no", *("yes" if verdict[k] else "no" for k in ("antipodal", "collision_free", "on_part", "success")),
                     failure or "-", *([f"{over_keys:.2f}"] if args.keys > 1 else [])])
        cases_doc.append({"category": case.category, "instance": case.instance, "second_instance": second_inst,
                          "pose": case.pose_index, "part": case.part_name, "recognised": det is not None,
                          "detections": labels, "exact": bool(det.exact) if det is not None else None,
                          "scan_fitted": fitted, "shape_chosen": det is not None and bool(det.shape_chosen),
                          "scan_fit": None if det is None else {"scale": np.asarray(det.shape.scale).tolist(),
                                                                "inliers": float(det.shape.inliers),
                                                                "violation": float(det.shape.violation)},
                          **verdict, **ceilings, "failure": failure or None, "success_over_keys": over_keys,
                          "best_grasp": None if not best else {"pose": np.asarray(best[0].pose).tolist(),
                                                               "width": float(best[0].width),
                                                               "routine": best[0].routine,
                                                               "log_weight": float(best[0].log_weight)},
                          "picture": f"{stem}.png"})

    def rate(sel, field="success"):
        n = len(sel)
        return (sum(c[field] for c in sel) / n if n else float("nan")), n

    first_cases = [c for c in cases_doc if not c["second_instance"]]
    second_cases = [c for c in cases_doc if c["second_instance"]]
    first_rate, n1 = rate(first_cases)
    second_rate, n2 = rate(second_cases)
    all_rate, n = rate(cases_doc)
    mean_rates = [rate(sel, "success_over_keys")[0] for sel in (first_cases, second_cases)]
    mean_all = rate(cases_doc, "success_over_keys")[0]
    causes = {}
    for c in cases_doc:
        if c["failure"]:
            causes[c["failure"]] = causes.get(c["failure"], 0) + 1
    headers = ["category", "instance", "pose", "part", "recognised", "scan fitted", "antipodal", "collision-free", "on-part",
               "success", "first failure"] + ([f"success over {args.keys} keys"] if args.keys > 1 else [])
    table = markdown_table(headers, rows)

    def pct(x, present=True):
        return f"{100 * x:.1f} %" if present else "-"

    summary_headers = ["set", "cases", "success rate"] + ([f"mean over {args.keys} keys"] if args.keys > 1 else [])
    summary = markdown_table(summary_headers, [
        ["first instance (annotated)", n1, pct(first_rate)] + ([pct(mean_rates[0])] if args.keys > 1 else []),
        ["second instance", n2, pct(second_rate, n2)] + ([pct(mean_rates[1], n2)] if args.keys > 1 else []),
        ["all", n, pct(all_rate)] + ([pct(mean_all)] if args.keys > 1 else []),
    ])
    ceiling_table = ""
    if args.ceilings:
        sets = [("first instance (annotated)", first_cases), ("second instance", second_cases), ("all", cases_doc)]
        ceiling_table = markdown_table(
            ["set (first key)", "best grasp", "known geometry", "known part", "any particle"],
            [[name, *(pct(rate(sel, k)[0], bool(sel)) for k in ("success", "known_geometry", "known_part", "any_particle"))]
             for name, sel in sets])
    med = float(np.median(infer_times[1:])) if len(infer_times) > 1 else float("nan")
    print(table)
    print()
    print(summary)
    print()
    if ceiling_table:
        print(ceiling_table)
        print()
    fits = [f"{name} {sum(c['scan_fitted'] for c in sel)}/{len(sel)}" for name, sel in
            (("first instance", first_cases), ("second instance", second_cases)) if sel]
    print("scan fitted (first key): " + ("off" if args.no_shape_completion else ", ".join(fits)))
    print("failures by first failing stage: " + (", ".join(f"{k} {v}" for k, v in sorted(causes.items())) or "none"))
    print(f"describe {t_describe:.1f} s; engine per scene: first (compile) {infer_times[0]:.1f} s, then median {med:.2f} s")
    print(f"pictures in {args.out}")
    os.makedirs(RESULTS, exist_ok=True)
    md_path = os.path.join(RESULTS, f"{args.name}.md")
    with open(md_path, "w") as f:
        f.write("# Affordance benchmark (synthetic, classical featurizer)\n\n" + summary + "\n\n"
                + (ceiling_table + "\n\n" if ceiling_table else "") + table + "\n")
    path = write_json(args.name, {
        "config": {"grasp_overrides": args.grasp, "engine_overrides": args.engine, "classical_overrides": args.classical, "category_positives": config.category_positives, "scan_labels": args.scan_labels, "poses": poses, "second_instance": second, "particles": args.particles, "voxels": args.voxels, "memory": args.memory, "seed": args.seed, "keys": args.keys, "ceilings": args.ceilings, "shape_completion": not args.no_shape_completion,
                   "image_size": list(config.image_size), "views": config.views, "featurizer": featurizer.identity()},
        "rates": {"first_instance": first_rate, "second_instance": second_rate if n2 else None, "all": all_rate},
        "mean_rates_over_keys": {"first_instance": mean_rates[0], "second_instance": mean_rates[1] if n2 else None,
                                 "all": mean_all},
        "failures": causes,
        "seconds": {"describe": t_describe, "first_scene": infer_times[0], "median_scene": med},
        "cases": cases_doc,
    })
    print(f"wrote {path} and {md_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
