"""The engine: one compiled RGB-D scene → detections → fields → grasps path (paper Fig. 1, §5).

Everything from the mask proposals to the grasp particles is one pure JAX function
(:func:`infer_arrays`) on padded, fixed shapes sized by a frozen :class:`EngineConfig`, so a new
scene of the same shape never recompiles. The package, by stage:

- :mod:`~vimex_jax.engine.config`: :class:`EngineConfig` and its presets
  (:meth:`EngineConfig.paper`, the default; :meth:`EngineConfig.sim_benchmark`);
- :mod:`~vimex_jax.engine.arrays`: the task's device arrays (:func:`build_arrays`);
- :mod:`~vimex_jax.engine.stages`: the stages and :func:`infer_arrays`, the pure path a robot
  stack can call inside its own ``jax.jit`` / ``jax.vmap``;
- :mod:`~vimex_jax.engine.result`: :class:`EngineResult`, a list of :class:`Detection`;
- :mod:`~vimex_jax.engine.core`: :class:`Engine` (``infer``, ``infer_batch``), which validates
  input and compiles the path once (the built-in proposer apart, so scenes with and without
  caller masks share one compiled recognition-to-grasps function).

Recognition on the device is :mod:`vimex_jax.recognition.device`.
"""

from vimex_jax.engine.arrays import EngineArrays, build_arrays
from vimex_jax.engine.config import EngineConfig, Obstacles, ShapeCompletion
from vimex_jax.engine.core import Engine
from vimex_jax.engine.result import Detection, EngineResult, Grasp, Neighbour, build_result
from vimex_jax.engine.stages import (
    EngineOutput,
    SceneKeys,
    Slots,
    detection_slots,
    infer_arrays,
    no_fit,
    scan_sample_parts_of,
    stage_completion,
    stage_describe,
    stage_fields,
    stage_grasps,
    stage_proposals,
    stage_recognise,
    stage_register,
    support_plane,
)
from vimex_jax.recognition.device import (
    KIND_NAMES,
    POSITIVE,
    STORE_NEGATIVE,
    USER_NEGATIVE,
    Recognition,
    SearchBudget,
)

__all__ = [
    "Detection", "Engine", "EngineArrays", "EngineConfig", "EngineOutput", "EngineResult", "Grasp", "KIND_NAMES",
    "Neighbour", "Obstacles", "POSITIVE", "Recognition", "STORE_NEGATIVE", "SceneKeys", "SearchBudget",
    "ShapeCompletion", "Slots", "USER_NEGATIVE", "build_arrays", "build_result", "detection_slots", "infer_arrays",
    "no_fit", "scan_sample_parts_of", "stage_completion", "stage_describe", "stage_fields", "stage_grasps",
    "stage_proposals", "stage_recognise", "stage_register", "support_plane",
]
