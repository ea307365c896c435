"""The :class:`Engine`: a task, a featurizer and a config compiled into one scene → grasps call."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from vimex_jax import compile_cache as compile_cache_module
from vimex_jax.engine.arrays import build_arrays
from vimex_jax.engine.config import EngineConfig
from vimex_jax.engine.result import EngineResult, build_result
from vimex_jax.engine.stages import EngineOutput, SceneKeys, _infer_scene, check_grid, stage_proposals, take
from vimex_jax.errors import InputError, MismatchError
from vimex_jax.features.base import Featurizer
from vimex_jax.geometry import camera
from vimex_jax.proposals import Proposals, from_sam
from vimex_jax.recognition.device import POSITIVE, USER_NEGATIVE


def _check_identity(task, featurizer: Featurizer) -> None:
    from vimex_jax.task import describe_identity, identity_diff

    diff = identity_diff(task.featurizer, featurizer.identity())
    if diff:
        raise MismatchError(
            f"the task was built with featurizer {describe_identity(task.featurizer)} but the engine was "
            f"given {describe_identity(featurizer.identity())} ({diff}); describe the task again with "
            "this featurizer or pass the one it was built with")


class Engine:
    """A task, a featurizer and a config, compiled into one scene → grasps function.

    ``Engine(task, featurizer, config=None, negatives=None)``: ``config`` defaults to
    :meth:`EngineConfig.paper` with the featurizer's grid; its crop and patch grid must be the
    featurizer's (:meth:`EngineConfig.with_grid_of`). ``negatives`` overrides the stores the task
    references (see :func:`~vimex_jax.engine.arrays.build_arrays`). Edits to the task after
    construction take effect after :meth:`refresh`. ``compile_cache`` (default on) keeps the
    compiled programs on disk for the next process (:mod:`vimex_jax.compile_cache`; a cache the
    caller configured already is kept).

    Raises MismatchError when the task was built with another featurizer (or the config's grid
    disagrees with it), InputError when the task does not fit the config.
    """

    def __init__(self, task, featurizer: Featurizer, config: EngineConfig | None = None, negatives=None,
                 compile_cache: bool = True):
        if not isinstance(featurizer, Featurizer):
            raise InputError(f"featurizer must be a vimex_jax Featurizer, got {type(featurizer).__name__}")
        if config is not None and not isinstance(config, EngineConfig):
            raise InputError(f"config must be an EngineConfig, got {type(config).__name__}")
        _check_identity(task, featurizer)
        config = EngineConfig.for_featurizer(featurizer) if config is None else config
        check_grid(config, featurizer)
        if compile_cache:
            compile_cache_module.enable()
        self.task = task
        self.featurizer = featurizer
        self.config = config
        self._negatives = negatives
        self.traces = 0
        self.refresh()

        def traced(arrays, params, rgb, depth, intr, key, proposals):
            self.traces += 1  # runs only while tracing: counts compilations
            return _infer_scene(self.config, self.featurizer, arrays, params, rgb, depth, intr, key, proposals)

        def propose(rgb, depth, intr, key):
            return stage_proposals(self.config, rgb, depth, intr, SceneKeys.of(key).proposals)[1]

        # The built-in proposer is compiled apart, so scenes with and without given masks share
        # the one compiled recognition-to-grasps function (same keys as infer_arrays).
        self._propose = jax.jit(propose)
        # A batch maps the single-scene path over its scenes inside one compiled call, rather
        # than vmapping it: every stage skips empty slots and unsolvable candidates by a
        # lax.cond, which under vmap runs both branches (three times slower on CPU).
        self._propose_batch = jax.jit(lambda *a: jax.lax.map(lambda s: propose(*s), a))
        # The featurizer's compiler options (DINOv2's faster CPU attention) for the whole scene.
        options = featurizer.compiler_options
        self._infer = jax.jit(traced, compiler_options=options)
        # The same program kept on disk once lowered: a second process skips tracing it.
        static = repr((self.config, type(featurizer).__module__, type(featurizer).__qualname__, featurizer.identity()))
        self._program = compile_cache_module.ExportedProgram(traced, static, options) if compile_cache else None
        self._infer_batch = jax.jit(
            lambda arrays, params, *scenes: jax.lax.map(lambda s: traced(arrays, params, *s), scenes),
            compiler_options=options)

    def refresh(self) -> None:
        """Re-read the task (after edits) and the negative stores into :attr:`arrays`."""
        self.arrays, self._sources = build_arrays(self.task, self.config, self._negatives)

    def neighbour_id(self, o: int, kind: int, index: int):
        """The id of a decision's neighbour: image name of a positive or user negative, store id
        of a store negative."""
        obj = self.task.objects[self.task.object_names()[o]]
        if kind == POSITIVE:
            return obj.image_names[index] if index < len(obj.image_names) else index
        if kind == USER_NEGATIVE:
            return obj.negative_names[index] if index < len(obj.negative_names) else index
        for src, start in self._sources:
            if start <= index < start + len(src):
                return int(np.asarray(src.ids)[index - start])
        return index

    # -- input checks ----------------------------------------------------------------------------
    def _check_scene(self, rgb, depth, intrinsics):
        h, w = self.config.image_size
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[-1] != 3:
            raise InputError(f"rgb must be an (H, W, 3) RGB image, got shape {rgb.shape}")
        if rgb.dtype != np.uint8:
            raise InputError(f"rgb must be uint8 (0..255), got dtype {rgb.dtype}")
        if rgb.shape[:2] != (h, w):
            raise InputError(f"rgb is {rgb.shape[1]}x{rgb.shape[0]} (width x height) but the engine is "
                             f"configured for {w}x{h} images (EngineConfig.image_size)")
        depth = np.asarray(depth)
        if depth.ndim != 2 or depth.shape != (h, w):
            raise InputError(f"depth has shape {depth.shape} but the rgb image is {(h, w)}")
        depth = camera.load_depth(depth)
        if not np.isfinite(depth).any():
            raise InputError("depth has no valid pixel (all missing, zero or NaN)")
        if isinstance(intrinsics, (list, tuple, np.ndarray)) and np.shape(intrinsics) in ((3, 3), (9,)):
            intr = camera.intrinsics_from(intrinsics, width=w, height=h)
        else:
            intr = camera.intrinsics_from(intrinsics)
        camera.check_image_size(intr, rgb, "rgb")
        return jnp.asarray(rgb), jnp.asarray(depth), intr

    def _proposals(self, masks):
        if masks is None:
            return None
        if isinstance(masks, Proposals):
            if masks.masks.shape != (self.config.max_proposals, *self.config.image_size):
                raise InputError(f"proposals must hold {self.config.max_proposals} masks of "
                                 f"{self.config.image_size}, got {masks.masks.shape}")
            return masks
        return from_sam(masks, self.config.image_size, self.config.max_proposals)

    @staticmethod
    def _key(key):
        if key is None:
            return jax.random.key(0)
        if isinstance(key, (int, np.integer)):
            return jax.random.key(int(key))
        return key

    # -- inference -------------------------------------------------------------------------------
    def infer_output(self, rgb, depth, intrinsics, masks=None, key=None) -> EngineOutput:
        """The padded :class:`EngineOutput` of one scene (validated input, compiled once)."""
        rgb, depth, intr = self._check_scene(rgb, depth, intrinsics)
        key = self._key(key)
        props = self._propose(rgb, depth, intr, key) if masks is None else self._proposals(masks)
        run = self._infer if self._program is None else self._program
        return run(self.arrays, self.featurizer.params, rgb, depth, intr, key, props)

    def infer(self, rgb, depth, intrinsics, masks=None, key=None) -> EngineResult:
        """Detections of the task's objects in one RGB-D scene, with fields and grasps.

        rgb (H, W, 3) uint8; depth (H, W) metres (float; 0/NaN missing) or uint16 millimetres;
        intrinsics: anything ``camera.intrinsics_from`` accepts (a 3×3 K uses the image size);
        masks: None (built-in depth proposer), SAM's list of dicts, a list of (H, W) masks, a
        (K, H, W) array, or :class:`Proposals`; key: a PRNG key or int seed (default 0).
        Returns an :class:`EngineResult` (empty list when no task object is in view).
        Raises InputError for a wrong image shape or dtype, a depth of another shape or with no
        valid pixel, intrinsics for another image size, malformed masks.
        """
        return build_result(self, self.infer_output(rgb, depth, intrinsics, masks, key))

    def infer_batch(self, rgbs, depths, intrinsics, masks=None, key=None) -> list[EngineResult]:
        """:meth:`infer` for B scenes of one shape in one compiled call, which maps the
        single-scene path over them (``lax.map``, not ``vmap``: the path skips empty slots by
        ``lax.cond``, whose both branches a vmap would run).

        rgbs (B, H, W, 3), depths (B, H, W); intrinsics one for all or a list of B; masks None or
        a list of B per-scene mask sets; key one key (split per scene) or None.
        """
        rgbs, depths = list(rgbs), list(depths)
        b = len(rgbs)
        if len(depths) != b:
            raise InputError(f"infer_batch got {b} rgb images but {len(depths)} depth images")
        if b == 0:
            return []
        intrs = list(intrinsics) if isinstance(intrinsics, (list, tuple)) else [intrinsics] * b
        if len(intrs) != b:
            raise InputError(f"infer_batch got {b} scenes but {len(intrs)} intrinsics")
        checked = [self._check_scene(r, d, i) for r, d, i in zip(rgbs, depths, intrs)]
        if masks is not None and len(masks) != b:
            raise InputError(f"infer_batch got {b} scenes but {len(masks)} mask sets")
        stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
        keys = jax.random.split(self._key(key), b)
        rgb, depth, intr = (stack([c[i] for c in checked]) for i in range(3))
        if masks is None:
            props = self._propose_batch(rgb, depth, intr, keys)
        else:
            props = stack([self._proposals(m) for m in masks])
        out = self._infer_batch(self.arrays, self.featurizer.params, rgb, depth, intr, keys, props)
        return [build_result(self, take(out, i)) for i in range(b)]

    def cache_size(self) -> int:
        """Compiled variants of the single-scene function (1 after any number of same-shape scenes)."""
        return self._infer._cache_size() if self._program is None else self._program.cache_size()