"""Synthetic RGB-D table-top scenes with ground truth, and a grasp referee (paper section 7).

- :mod:`~vimex_jax.sim.objects`: procedural objects (mug, pan, drill; two instances each) whose
  triangles carry part labels.
- :mod:`~vimex_jax.sim.render`: Open3D ray-cast RGB-D renderer with per-pixel object/part ids.
- :mod:`~vimex_jax.sim.scenes`: random scenes, exemplar views, scribbles, the benchmark protocol.
- :mod:`~vimex_jax.sim.evaluate`: antipodal / collision / on-part verdicts for grasps.

Host-side NumPy and Open3D throughout: this package makes the data the engine is tested on.
"""

from vimex_jax.sim.evaluate import GraspEval, GraspEvaluator, evaluate_grasp, evaluate_grasps
from vimex_jax.sim.objects import CATALOG, SimObject, instance_names, make_object
from vimex_jax.sim.render import Intrinsics, default_intrinsics
from vimex_jax.sim.scenes import (
    BENCHMARK_PARTS,
    BenchmarkCase,
    MemoryInput,
    Scene,
    benchmark_scenes,
    compose_scene,
    exemplar_views,
    make_scene,
    memory_input,
    scribbles_from_parts,
)

__all__ = [
    "BENCHMARK_PARTS",
    "CATALOG",
    "BenchmarkCase",
    "GraspEval",
    "GraspEvaluator",
    "Intrinsics",
    "MemoryInput",
    "Scene",
    "SimObject",
    "benchmark_scenes",
    "compose_scene",
    "default_intrinsics",
    "evaluate_grasp",
    "evaluate_grasps",
    "exemplar_views",
    "instance_names",
    "make_object",
    "make_scene",
    "memory_input",
    "scribbles_from_parts",
]
