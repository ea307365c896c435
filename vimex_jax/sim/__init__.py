"""Synthetic RGB-D table-top scenes with ground truth, and a grasp referee (paper section 7).

- :mod:`~vimex_jax.sim.objects`: procedural objects (mug, pan, drill; two instances each) whose
  triangles carry part labels.
- :mod:`~vimex_jax.sim.pieces`: objects made of convex pieces, exact for every referee.
- :mod:`~vimex_jax.sim.families`: ten parametric families of such objects, their rest poses.
- :mod:`~vimex_jax.sim.protocol`: the benchmark's splits, scenes, cases and depth noise.
- :mod:`~vimex_jax.sim.render`: Open3D ray-cast RGB-D renderer with per-pixel object/part ids.
- :mod:`~vimex_jax.sim.scenes`: random scenes, exemplar views, scribbles, the benchmark protocol.
- :mod:`~vimex_jax.sim.evaluate`: antipodal / collision / on-part verdicts for grasps.
- :mod:`~vimex_jax.sim.physics`: grasps executed in MuJoCo (the ``sim`` extra): lifted, held,
  on the part.

Host-side NumPy, Open3D and MuJoCo throughout: this package makes the data the engine is tested on.
"""

from vimex_jax.sim.evaluate import GraspEval, GraspEvaluator, evaluate_grasp, evaluate_grasps
from vimex_jax.sim.families import FAMILIES, Family, RestPose, make_instance, rest_poses
from vimex_jax.sim.objects import CATALOG, SimObject, instance_names, make_object
from vimex_jax.sim.physics import PhysicsReferee, PhysicsVerdict
from vimex_jax.sim.protocol import (
    SPLITS,
    DepthNoise,
    SplitCase,
    annotated_instance,
    noisy_depth,
    split_cases,
    split_families,
)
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
    "DepthNoise",
    "FAMILIES",
    "Family",
    "RestPose",
    "SPLITS",
    "SplitCase",
    "BenchmarkCase",
    "GraspEval",
    "GraspEvaluator",
    "Intrinsics",
    "MemoryInput",
    "PhysicsReferee",
    "PhysicsVerdict",
    "Scene",
    "SimObject",
    "annotated_instance",
    "benchmark_scenes",
    "compose_scene",
    "default_intrinsics",
    "evaluate_grasp",
    "evaluate_grasps",
    "exemplar_views",
    "instance_names",
    "make_instance",
    "make_object",
    "make_scene",
    "memory_input",
    "noisy_depth",
    "rest_poses",
    "scribbles_from_parts",
    "split_cases",
    "split_families",
]
