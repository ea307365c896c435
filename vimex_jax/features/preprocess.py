"""Section 4 preprocessing: background removal, tight square crop, antialiased resize.

Pure JAX with fixed output shapes, so the same code runs on the host path (``Featurizer.describe``)
and inside the compiled engine. The crop is described by a :class:`CropTransform`, which the 3D
fields use to find the patch-grid coordinate of any image pixel (paper section 5.2).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from vimex_jax.errors import InputError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# Black border (pixels) around an image before cropping; exact for downscales up to 1/_PAD.
_PAD = 16


class CropTransform(NamedTuple):
    """Maps continuous image pixel coordinates (x, y) to crop pixel coordinates.

    ``crop = (image - offset) * scale``; pixel centres sit at integer + 0.5 in both frames.
    offset: (2,) the crop's top-left corner (x0, y0) in image pixels.
    scale:  () crop pixels per image pixel.
    valid:  () False when the mask was empty (the crop is black).
    """

    offset: Float[Array, "2"]
    scale: Float[Array, ""]
    valid: Bool[Array, ""]


def image_to_crop(t: CropTransform, xy: Float[Array, "... 2"]) -> Float[Array, "... 2"]:
    """Image pixel coordinates (x, y) → crop pixel coordinates."""
    return (xy - t.offset) * t.scale


def crop_to_grid(xy: Float[Array, "... 2"], patch_size: int, stride: int) -> Float[Array, "... 2"]:
    """Crop pixel coordinates → continuous patch-grid coordinates (col, row).

    Patch ``j`` covers crop pixels ``[j*stride, j*stride + patch_size)``, so its centre
    ``j*stride + patch_size/2`` maps to grid coordinate ``j``.
    """
    return (xy - 0.5 * patch_size) / stride


def mask_box(mask: Bool[Array, "H W"]) -> tuple[Array, Array, Array, Array]:
    """Tight square around a mask: (x0, y0, side, nonempty) in continuous pixel coordinates."""
    h, w = mask.shape
    rows = jnp.any(mask, axis=1)
    cols = jnp.any(mask, axis=0)
    nonempty = jnp.any(rows)
    y_min = jnp.argmax(rows)
    y_max = h - jnp.argmax(rows[::-1])
    x_min = jnp.argmax(cols)
    x_max = w - jnp.argmax(cols[::-1])
    y_min, y_max = jnp.where(nonempty, y_min, 0), jnp.where(nonempty, y_max, h)
    x_min, x_max = jnp.where(nonempty, x_min, 0), jnp.where(nonempty, x_max, w)
    side = jnp.maximum(y_max - y_min, x_max - x_min).astype(jnp.float32)
    x0 = 0.5 * (x_min + x_max) - 0.5 * side
    y0 = 0.5 * (y_min + y_max) - 0.5 * side
    return x0, y0, side, nonempty


def crop_square(
    image: Array, mask: Bool[Array, "H W"], size: int
) -> tuple[Float[Array, "S S 3"], CropTransform]:
    """Background removed, tight square crop around ``mask``, resized to ``size``.

    image: (H, W, 3) uint8 (or float in [0, 1]); mask: (H, W) bool.
    Returns the crop as float32 RGB in [0, 1] (black outside the mask and outside the image) and
    its :class:`CropTransform`. Resizing uses a triangle kernel with antialiasing, so
    downsampling does not alias. An empty mask gives a black crop with ``valid = False``.
    """
    img = image.astype(jnp.float32)
    if image.dtype == jnp.uint8:
        img = img / 255.0
    # A black border, so a crop reaching past the image edge samples black there instead of
    # scale_and_translate renormalising its kernel over the in-image taps.
    img = jnp.pad(img * mask[..., None], ((_PAD, _PAD), (_PAD, _PAD), (0, 0)))
    x0, y0, side, nonempty = mask_box(mask)
    scale = size / jnp.maximum(side, 1.0)
    crop = jax.image.scale_and_translate(
        img,
        (size, size, 3),
        spatial_dims=(0, 1),
        scale=jnp.stack([scale, scale]),
        translation=jnp.stack([-(y0 + _PAD) * scale, -(x0 + _PAD) * scale]),
        method="linear",
        antialias=True,
    )
    crop = jnp.clip(crop, 0.0, 1.0) * nonempty
    return crop, CropTransform(jnp.stack([x0, y0]), scale, nonempty)


def crop_mask(mask: Bool[Array, "H W"], t: CropTransform, size: int) -> Bool[Array, "S S"]:
    """The mask resampled through the same transform (nearest), for foreground weights."""
    m = jax.image.scale_and_translate(
        mask.astype(jnp.float32)[..., None],
        (size, size, 1),
        spatial_dims=(0, 1),
        scale=jnp.stack([t.scale, t.scale]),
        translation=jnp.stack([-t.offset[1] * t.scale, -t.offset[0] * t.scale]),
        method="linear",
        antialias=True,
    )[..., 0]
    return (m > 0.5) & t.valid


def normalize_imagenet(crops: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """[0, 1] RGB → ImageNet mean/std normalised (what DINOv2 was trained on)."""
    return (crops - jnp.asarray(IMAGENET_MEAN)) / jnp.asarray(IMAGENET_STD)


def check_images(images) -> np.ndarray:
    """Validate a batch of images: (B, H, W, 3) uint8, or float in [0, 1]."""
    arr = np.asarray(images)
    if arr.ndim == 3 and arr.shape[-1] == 3:
        raise InputError(f"images must be a batch (B, H, W, 3); got one image {arr.shape}: add a batch axis")
    if arr.ndim != 4 or arr.shape[-1] != 3:
        raise InputError(f"images must have shape (B, H, W, 3) RGB, got {arr.shape}")
    if arr.dtype != np.uint8:
        if not np.issubdtype(arr.dtype, np.floating):
            raise InputError(f"images must be uint8 or float in [0, 1], got dtype {arr.dtype}")
        if arr.size and (np.nanmin(arr) < 0.0 or np.nanmax(arr) > 1.0):
            raise InputError("float images must lie in [0, 1]")
        arr = arr.astype(np.float32)
    return arr


def check_masks(masks, image_shape: tuple) -> np.ndarray:
    """Validate masks against images (B, H, W, 3); ``None`` means the whole image."""
    b, h, w = image_shape[:3]
    if masks is None:
        return np.ones((b, h, w), dtype=bool)
    arr = np.asarray(masks)
    if arr.shape != (b, h, w):
        raise InputError(f"masks must have shape {(b, h, w)} to match the images, got {arr.shape}")
    return arr.astype(bool)
