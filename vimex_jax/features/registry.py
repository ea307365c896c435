"""Build a featurizer from a name: ``classical`` or a DINOv2 variant plus its weights."""

from __future__ import annotations

import os
from pathlib import Path

from vimex_jax.errors import FileFormatError, InputError, MismatchError
from vimex_jax.features.base import Featurizer

CLASSICAL_NAMES = ("classical", "classical-v2", "classical-v1")
RAW_SUFFIXES = (".pth", ".pt", ".safetensors")


def _load_dinov2_params(name: str, weights: str | os.PathLike | None):
    """(config, params) of DINOv2 ``name`` from a weights dir, a raw checkpoint, or the cache."""
    from vimex_jax.backbone import checkpoint, download

    if weights is None:
        weights = download.cache_dir() / name
        if not weights.exists():
            raise FileFormatError(
                f"no converted weights for {name} in {weights}; run `vimex weights download {name}` "
                f"or pass --weights DIR (a converted directory or a .pth/.safetensors file)"
            )
    path = Path(weights).expanduser()
    if path.is_file() and path.suffix.lower() in RAW_SUFFIXES:
        from vimex_jax.backbone import convert

        return convert.load(path, variant=name)
    if path.is_file():
        raise InputError(f"{path}: weights must be a converted directory or a {'/'.join(RAW_SUFFIXES)} file")
    config, params, _ = checkpoint.load_params(path)
    if getattr(config, "variant", name) != name:
        raise MismatchError(f"{path}: holds weights for {config.variant}, not the requested {name}")
    return config, params


def make_featurizer(
    name: str = "classical",
    weights: str | os.PathLike | None = None,
    stride: int = 14,
    image_size: int = 224,
    dtype: str = "float32",
) -> Featurizer:
    """A featurizer by name.

    name: ``"classical"`` (weight-free, :class:`~vimex_jax.features.classical.ClassicalFeaturizer`;
        the same as ``"classical-v2"``; ``"classical-v1"`` is its earlier layout without the
        local-thickness block, for stores built with it) or a DINOv2 variant such as ``"dinov2_vitb14"`` / ``"dinov2_vitb14_reg"``.
    weights: for DINOv2, a directory written by ``vimex weights convert`` or a raw hub
        ``.pth``/``.safetensors`` file (converted in memory); ``None`` looks in the weights cache.
    stride, image_size: the patch grid (pixels); dtype: compute/output dtype.
    Raises InputError for an unknown name or weights given to the classical featurizer,
    FileFormatError for missing or damaged weights, MismatchError for another variant's weights.
    """
    if name in CLASSICAL_NAMES:
        if weights is not None:
            raise InputError("the classical featurizer takes no weights; drop --weights or choose a DINOv2 variant")
        from vimex_jax.features.classical import ClassicalFeaturizer

        extra = {"thickness_radii": ()} if name == "classical-v1" else {}
        return ClassicalFeaturizer(stride=stride, image_size=image_size, dtype=dtype, **extra)
    from vimex_jax.backbone import dinov2

    try:
        dinov2.config_for(name)
    except (KeyError, ValueError) as err:
        raise InputError(f"unknown featurizer {name!r}: use 'classical' or a DINOv2 variant ({err})") from None
    config, params = _load_dinov2_params(name, weights)
    from vimex_jax.features.dinov2 import DinoV2Featurizer

    return DinoV2Featurizer(config, params, stride=stride, image_size=image_size, dtype=dtype)
