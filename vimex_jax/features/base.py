"""The featurizer interface shared by DINOv2 and the classical featurizer.

A featurizer maps square crops to one global descriptor and a grid of spatial descriptors, all
L2-normalised so inner products are cosines (paper section 3; docs/design.md, "Descriptors").
"""

from __future__ import annotations

import abc
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, UInt8

from vimex_jax.errors import InputError
from vimex_jax.features import preprocess


class Descriptors(NamedTuple):
    """Descriptors of a batch of crops.

    glb:     (B, D) global descriptors, unit norm.
    spatial: (B, h, w, D) spatial descriptors on the patch grid, unit norm.
    """

    glb: Float[Array, "B D"]
    spatial: Float[Array, "B h w D"]


def grid_size(image_size: int, patch_size: int, stride: int) -> int:
    """Number of patches along a side: ``1 + (image_size - patch_size) // stride``."""
    if image_size < patch_size:
        raise InputError(f"image size {image_size} is smaller than the patch size {patch_size}")
    return 1 + (image_size - patch_size) // stride


def l2_normalize(x: Array, axis: int = -1, eps: float = 1e-12) -> Array:
    """Unit-norm along ``axis``; an all-zero vector stays zero instead of becoming NaN."""
    norm = jnp.sqrt(jnp.sum(x * x, axis=axis, keepdims=True))
    return x / jnp.maximum(norm, eps)


class Featurizer(abc.ABC):
    """Images → (global, spatial) descriptors.

    Subclasses set ``name``, ``dim``, ``patch_size``, ``stride``, ``image_size`` and ``params``
    and implement :meth:`apply`, a pure function of ``(params, crops)`` that can be called inside
    a user's own ``jax.jit``. Everything else (preprocessing, jit, batching) is shared.
    """

    name: str
    dim: int
    patch_size: int = 14
    stride: int = 14
    image_size: int = 224
    params: Any = None

    # -- the pure part -------------------------------------------------------------------------
    @abc.abstractmethod
    def apply(self, params: Any, crops: Float[Array, "B S S 3"]) -> Descriptors:
        """Descriptors of crops in [0, 1] RGB, shape (B, S, S, 3) with S = ``image_size``."""

    # -- derived -------------------------------------------------------------------------------
    @property
    def grid(self) -> tuple[int, int]:
        """(h, w) of the spatial descriptor grid for ``image_size`` crops."""
        g = grid_size(self.image_size, self.patch_size, self.stride)
        return g, g

    def identity(self) -> dict:
        """What a task description records to refuse descriptors from another featurizer."""
        h, w = self.grid
        return {
            "name": self.name,
            "dim": int(self.dim),
            "patch_size": int(self.patch_size),
            "stride": int(self.stride),
            "image_size": int(self.image_size),
            "grid": [int(h), int(w)],
        }

    @property
    def compiler_options(self) -> dict | None:
        """XLA options for jits that run :meth:`apply` (None: XLA's defaults). The featurizer's
        own jits and the engine's use them; pass them to yours, ``jax.jit(f, compiler_options=...)``."""
        return None

    @functools.cached_property
    def _jit_apply(self):
        return jax.jit(self.apply, compiler_options=self.compiler_options)

    def __call__(self, crops: Float[Array, "B S S 3"]) -> Descriptors:
        """Jit-compiled :meth:`apply` on this featurizer's parameters."""
        crops = jnp.asarray(crops)
        s = self.image_size
        if crops.ndim != 4 or crops.shape[1:] != (s, s, 3):
            raise InputError(f"crops must have shape (B, {s}, {s}, 3), got {tuple(crops.shape)}")
        return self._jit_apply(self.params, crops.astype(jnp.float32))

    def describe_apply(
        self, params: Any, images: Array, masks: Bool[Array, "B H W"]
    ) -> tuple[Descriptors, preprocess.CropTransform]:
        """Pure :meth:`describe` on device arrays (no checks, no host copies): crop, then apply."""
        crops, transforms = jax.vmap(
            lambda im, m: preprocess.crop_square(im, m, self.image_size)
        )(images, masks)
        return self.apply(params, crops), transforms

    @functools.cached_property
    def _jit_describe(self):
        return jax.jit(self.describe_apply, compiler_options=self.compiler_options)

    def describe(
        self,
        images: UInt8[Array, "B H W 3"] | np.ndarray,
        masks: Bool[Array, "B H W"] | np.ndarray | None = None,
    ) -> tuple[Descriptors, preprocess.CropTransform]:
        """Section 4 preprocessing then descriptors.

        Removes the background with ``masks`` (all-true when ``None``), crops a tight square
        around each mask, resizes to ``image_size`` with antialiasing and featurizes.
        Returns the descriptors and the crop transforms (image pixel → crop pixel).
        """
        images = preprocess.check_images(images)
        masks = preprocess.check_masks(masks, images.shape)
        return self._jit_describe(self.params, jnp.asarray(images), jnp.asarray(masks))
