"""Timings of the synthetic-data path: ``python -m vimex_jax.sim.bench [--repeats N]``.

Prints one table row per stage: a 640×480 scene (1 and 3 objects), five exemplar views, a
scribble, the 48-case benchmark generator, and the grasp referee on 1 and 1000 grasps.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def _time(fn, repeats: int) -> tuple[float, float]:
    fn()  # warm-up: imports, JAX compilation of the gripper points
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), float(np.min(times))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per stage (median reported)")
    args = parser.parse_args(argv)

    from vimex_jax.sim import evaluate, scenes

    scene = scenes.make_scene(["pan_black"], seed=0)
    view = scenes.exemplar_views("drill_red", n=1, seed=0)[0]
    rng = np.random.default_rng(0)
    rot = np.linalg.qr(rng.normal(size=(1000, 3, 3)))[0]
    rot *= np.sign(np.linalg.det(rot))[:, None, None]
    poses = np.tile(np.eye(4), (1000, 1, 1))
    poses[:, :3, :3] = rot
    poses[:, :3, 3] = scene.objects[0].vertices.mean(0) + rng.normal(scale=0.05, size=(1000, 3))
    widths = rng.uniform(0.02, 0.08, 1000)
    referee = evaluate.GraspEvaluator(scene)

    stages = [
        ("make_scene 640x480, 1 object", lambda: scenes.make_scene(["mug_red"], seed=1)),
        ("make_scene 640x480, 3 objects", lambda: scenes.make_scene(seed=2, num_objects=3)),
        ("exemplar_views n=5", lambda: scenes.exemplar_views("mug_red", n=5, seed=0)),
        ("scribbles_from_parts", lambda: scenes.scribbles_from_parts(view, "handle")),
        ("benchmark_scenes (48 cases)", lambda: sum(1 for _ in scenes.benchmark_scenes(0))),
        ("evaluate 1 grasp", lambda: referee.evaluate(poses[:1], widths[:1], 0, "handle")),
        ("evaluate 1000 grasps", lambda: referee.evaluate(poses, widths, 0, "handle")),
    ]
    print(f"{'stage':34s} {'median s':>10s} {'min s':>10s}")
    for name, fn in stages:
        reps = 1 if name.startswith("benchmark") else args.repeats
        med, best = _time(fn, reps)
        print(f"{name:34s} {med:10.3f} {best:10.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
