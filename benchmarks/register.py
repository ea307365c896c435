"""Registration of a scan to one view: the current fit beside a baseline revision's, same cases.

Cases: every benchmark object of the first scenes of a split (``vimex_jax.sim.protocol``, the
grasp benchmark's scenes: noisy depth, 1-4 objects, upright or lying). Each object's family
scan is its split's annotated instance (the scan a task holds, 8,192 samples), fitted to the
object's ground-truth mask with the table as the support plane and the register settings of
``EngineConfig.sim_benchmark()`` (every start tried rigid and stretched). A second instance is
another shape than its scan, so its pose error says little; the surface error judges every
case alike: the mean distance, both ways, between the fitted scan's samples and the true
object's samples in their true pose (mm; a bottle turned about its axis is not penalised).

The baseline is ``vimex_jax/geometry/register.py`` of a git revision (default: the last one
before the seeded coarse search), loaded from ``git show`` beside the current module, with the
same settings. Both fits are timed warm (one compile each), back to back on every case; the
table gives median and 90th-percentile errors, the share of fits accepted, and the median
milliseconds per fit.

    python benchmarks/register.py                   # 30 objects of the train split, both fits
    python benchmarks/register.py --objects 8 --baseline none
    python benchmarks/register.py --baseline HEAD --variant starts=384   # the working tree, two settings
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

import numpy as np  # noqa: E402

BASELINE = "1987ef8"  # 768 blind starts, each rigid and stretched, 8 coarse iterations


def load_baseline(rev: str):
    """The register module of revision ``rev`` as a module of its own."""
    root = os.path.dirname(HERE)
    source = subprocess.run(["git", "show", f"{rev}:vimex_jax/geometry/register.py"], cwd=root, check=True,
                            capture_output=True, text=True).stdout
    path = os.path.join(tempfile.mkdtemp(), "register_baseline.py")
    with open(path, "w") as f:
        f.write(source)
    spec = importlib.util.spec_from_file_location("register_baseline", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def cases(split: str, count: int, seed: int):
    """(scene, object index, family, annotated) of the first ``count`` benchmark objects."""
    from vimex_jax.sim.protocol import split_cases

    seen = set()
    for case in split_cases(split, scenes=10 * count, seed=seed):
        if (case.scene_index, case.target_object) in seen:
            continue
        seen.add((case.scene_index, case.target_object))
        yield case.scene, case.target_object, case.family, case.annotated
        if len(seen) == count:
            return


def errors(model, pose, scale, truth_pose, truth_points):
    """(rotation error deg, translation error mm, surface error mm) of a fit."""
    from scipy.spatial import cKDTree

    fitted = (np.asarray(model.points) * scale) @ pose[:3, :3].T + pose[:3, 3]
    true = truth_points @ truth_pose[:3, :3].T + truth_pose[:3, 3]
    surface = 0.5 * (cKDTree(true).query(fitted)[0].mean() + cKDTree(fitted).query(true)[0].mean())
    cos = (np.trace(pose[:3, :3].T @ truth_pose[:3, :3]) - 1) / 2
    return (float(np.degrees(np.arccos(np.clip(cos, -1, 1)))), 1000 * float(np.linalg.norm(pose[:3, 3] - truth_pose[:3, 3])),
            1000 * float(surface))


def summary(rows, label):
    """One table row: median / p90 of each error, success rate, ms per fit."""
    a = np.asarray([r["rot"] for r in rows if r["annotated"]])
    t = np.asarray([r["trans"] for r in rows if r["annotated"]])
    s = np.asarray([r["surface"] for r in rows])
    ok = np.mean([r["ok"] for r in rows])
    ms = np.median([r["ms"] for r in rows])

    def mp(x):
        return f"{np.median(x):.2f} / {np.percentile(x, 90):.2f}" if len(x) else "-"

    return f"| {label} | {mp(a)} | {mp(t)} | {mp(s)} | {100 * ok:.0f} % | {ms:.0f} |"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--split", default="train", choices=("train", "heldout"))
    ap.add_argument("--objects", type=int, default=30, help="objects fitted (default 30)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip", type=int, default=0, help="leave out the first SKIP objects")
    ap.add_argument("--baseline", default=BASELINE, help="git revision of the baseline fit, or 'none'")
    ap.add_argument("--variant", action="append", default=[], metavar="FIELD=V[,FIELD=V]",
                    help="also fit with these RegisterConfig fields changed (repeatable; one row each)")
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp

    from vimex_jax.engine import EngineConfig
    from vimex_jax.geometry import register as reg
    from vimex_jax.geometry.starts import scan_rest_sides
    from vimex_jax.memory import shape_model
    from vimex_jax.sim.protocol import annotated_instance

    config = EngineConfig.sim_benchmark().shape.register
    fits = {"current": (reg, config)}
    for text in args.variant:
        changes = dict(item.split("=", 1) for item in text.split(","))
        typed = {k: float(v) if isinstance(getattr(config, k), float) else int(v) for k, v in changes.items()}
        fits[text] = (reg, dataclasses.replace(config, **typed))
    if args.baseline != "none":
        old = load_baseline(args.baseline)
        fits = {f"baseline {args.baseline}": (old, old.RegisterConfig(scale_range=config.scale_range)), **fits}
    jitted = {name: jax.jit(mod.register, static_argnames=("config",)) for name, (mod, _) in fits.items()}
    scans, rests, rows = {}, {}, {name: [] for name in fits}
    for i, (scene, k, family, annotated) in enumerate(cases(args.split, args.objects, args.seed)):
        if i < args.skip:
            continue
        if family not in scans:
            obj = annotated_instance(family, args.split)
            scans[family] = jax.tree.map(jnp.asarray, shape_model((obj.vertices, obj.triangles)))
            rests[family] = scan_rest_sides(scans[family])
        model = scans[family]
        truth = scene.objects[k]
        true_points = shape_model((truth.object.vertices, truth.object.triangles), 4096).points
        intr = scene.intrinsics.to_camera()
        depth = jnp.asarray(scene.depth, jnp.float32)
        mask = jnp.asarray(scene.object_ids == k)
        plane = jnp.asarray(np.linalg.inv(scene.camera_pose)[2], jnp.float32)
        for name, (mod, cfg) in fits.items():
            extra = (rests[family],) if mod is reg else ()  # the sides the task's arrays keep
            call = lambda: jitted[name](model, depth, mask, intr, jax.random.key(0), cfg, plane, *extra)  # noqa: E731
            if not rows[name]:
                jax.block_until_ready(call())  # every case has the same shapes: one compile, then warm
            t0 = time.perf_counter()
            fit = jax.tree.map(np.asarray, jax.block_until_ready(call()))
            ms = 1000 * (time.perf_counter() - t0)
            rot, trans, surface = errors(model, fit.pose, fit.scale, truth.object_to_camera, true_points)
            rows[name].append(dict(rot=rot, trans=trans, surface=surface, ok=bool(fit.ok), ms=ms, annotated=annotated))
            print(f"{name:>20}: {family:>12} {'annotated' if annotated else 'second':>9}  ok {bool(fit.ok)!s:>5}  "
                  f"rot {rot:6.2f} deg  trans {trans:6.1f} mm  surface {surface:5.2f} mm  {ms:6.0f} ms", flush=True)
    n = len(next(iter(rows.values())))
    print(f"\n{n} objects of split {args.split} (seed {args.seed}), {sum(r['annotated'] for r in rows['current'])} "
          f"of them annotated instances\n")
    print("| fit | rotation error, deg (annotated; median / p90) | translation error, mm (annotated) "
          "| surface error, mm (all) | ok | ms per fit (median) |")
    print("|---|---|---|---|---|---|")
    for name, r in rows.items():
        print(summary(r, name))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
