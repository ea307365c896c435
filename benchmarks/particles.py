"""Grasp particle throughput: particles/s of the weighting of each routine, and of the whole
``infer_grasps`` (sampling, weighting, mixing, best k), for 1k, 4k and 16k particles on a 32³
grid with 1024 scene collision points (paper section 6). A "weigh" column weighs n particles of
that one routine; ``infer_grasps`` with n particles draws n/2 of each (the default mix).

The scene is the box-on-a-table fixture of ``tests/test_grasp.py``. Timings are the median of
``--repeats`` runs after a warm-up (compilation excluded). Prints a Markdown table and writes
``benchmarks/results/particles.json``::

    PYTHONPATH=. python benchmarks/particles.py
    PYTHONPATH=. python benchmarks/particles.py --sizes 1024 4096 --repeats 5
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import pathlib
import platform
import statistics
import time

import jax
import jax.numpy as jnp

from vimex_jax.grasp import OCCLUDED_GRASP, VISIBLE_GRASP, GraspConfig, GraspContext, SceneCollision, infer_grasps
from vimex_jax.grasp.affordance import draw, weigh

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _fixture():
    spec = importlib.util.spec_from_file_location("grasp_fixture", ROOT / "tests" / "test_grasp.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.box_field(32), module.table_points(1024)


def _median_seconds(fn, repeats):
    jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1024, 4096, 16384], help="particle counts")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per measurement (median)")
    parser.add_argument("--out", type=pathlib.Path, default=ROOT / "benchmarks" / "results" / "particles.json")
    args = parser.parse_args(argv)

    field, (points, valid) = _fixture()
    scene = SceneCollision(points, valid)
    draw_jit = jax.jit(draw, static_argnums=(0, 4))
    weigh_jit = jax.jit(weigh, static_argnums=0)
    rows = []
    for n in args.sizes:
        cfg = GraspConfig(num_particles=n, top_k=16)
        ctx = GraspContext(scene, jnp.int32(0), cfg)
        row = {"particles": n, "grid": list(field.state.shape), "scene_points": int(points.shape[0])}
        for name, aff in (("visible", VISIBLE_GRASP), ("occluded", OCCLUDED_GRASP)):
            samples = draw_jit(aff, field, ctx, jax.random.key(0), n)
            sec = _median_seconds(lambda: weigh_jit(aff, field, ctx, samples), args.repeats)
            row[f"{name}_weigh_s"] = sec
            row[f"{name}_particles_per_s"] = n / sec
        sec = _median_seconds(lambda: infer_grasps(field, points, valid, 0, jax.random.key(1), cfg).log_weight, args.repeats)
        row["infer_s"] = sec
        row["infer_particles_per_s"] = n / sec
        rows.append(row)

    device = jax.devices()[0]
    meta = {
        "device": f"{device.platform}:{device.device_kind}",
        "jax": jax.__version__,
        "machine": platform.machine(),
        "cpus": __import__("os").cpu_count(),
        "repeats": args.repeats,
    }
    print(f"Grasp particle throughput on {meta['device']} (jax {meta['jax']}, {meta['cpus']} CPUs), 32³ grid, 1024 scene points\n")
    print("| particles | visible weigh (particles/s) | occluded weigh (particles/s) | infer_grasps (particles/s) | infer_grasps (ms) |")
    print("|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['particles']} | {r['visible_particles_per_s']:,.0f} | {r['occluded_particles_per_s']:,.0f} "
            f"| {r['infer_particles_per_s']:,.0f} | {1e3 * r['infer_s']:.1f} |"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
