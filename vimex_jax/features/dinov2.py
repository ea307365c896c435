"""The DINOv2 featurizer: global and spatial descriptors of paper section 3.

``glb`` is the CLS token after the final norm and ``spatial`` the patch tokens after the final norm,
both L2-normalised so inner products are cosines. The patch stride sets the density of the spatial
grid (section 3; Table 2 uses strides below 14).
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
from jaxtyping import Array, Float

from vimex_jax.backbone import dinov2
from vimex_jax.backbone.dinov2 import DinoV2Config
from vimex_jax.errors import InputError
from vimex_jax.features import preprocess
from vimex_jax.features.base import Descriptors, Featurizer, l2_normalize

_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16, "bf16": jnp.bfloat16}


class DinoV2Featurizer(Featurizer):
    """DINOv2 descriptors of square crops.

    variant:    torch-hub variant name (``"dinov2_vitb14"``) or the :class:`DinoV2Config` returned by
                :func:`vimex_jax.backbone.convert.convert_state_dict` (which also fixes the
                position-embedding interpolation of the checkpoint's source).
    params:     converted parameters (``convert.convert_state_dict(...)[1]``) or
                ``dinov2.init_params`` for random weights.
    stride:     patch stride in pixels (kernel stays 14); grid side ``1 + (image_size - 14) // stride``.
    image_size: side of the square crops, in pixels.
    dtype:      ``"float32"`` or ``"bfloat16"`` compute (descriptors are float32 either way).

    Raises InputError for an unknown variant or dtype or a crop smaller than a patch.
    """

    def __init__(
        self,
        variant: str | DinoV2Config,
        params: Any,
        stride: int = 14,
        image_size: int = 224,
        dtype: str = "float32",
    ):
        self.config = variant if isinstance(variant, DinoV2Config) else dinov2.config_for(variant)
        if dtype not in _DTYPES:
            raise InputError(f"dtype must be one of {sorted(_DTYPES)}, got {dtype!r}")
        self.dtype = _DTYPES[dtype]
        self.name = self.config.variant
        self.dim = self.config.embed_dim
        self.patch_size = self.config.patch_size
        self.stride = int(stride)
        self.image_size = int(image_size)
        dinov2.check_input(self.config, (1, self.image_size, self.image_size, 3), self.stride)
        # Cast once here so every call does not re-cast (casting again inside apply is a no-op).
        self.params = params if self.dtype == jnp.float32 else dinov2.cast_params(params, self.dtype)

    @property
    def compiler_options(self) -> dict | None:
        """:func:`vimex_jax.backbone.dinov2.compiler_options` (faster attention on the CPU)."""
        return dinov2.compiler_options()

    def apply(self, params: Any, crops: Float[Array, "B S S 3"]) -> Descriptors:
        """Descriptors of [0, 1] RGB crops (B, S, S, 3): ImageNet normalisation, DINOv2, L2.

        Pure (no host callbacks; interpolation matrices are constants), so it can sit inside a
        caller's ``jax.jit`` or ``vmap``.
        """
        out = dinov2.apply(
            self.config, params, preprocess.normalize_imagenet(crops), stride=self.stride, dtype=self.dtype
        )
        return Descriptors(glb=l2_normalize(out.cls), spatial=l2_normalize(out.patches))
