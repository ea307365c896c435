"""PNG in and out for the annotation page: the scribble masks it posts, the overlays it shows.

Everything here works on numpy arrays and PNG bytes (OpenCV, imported on first use). A bad
upload is refused with :class:`~vimex_jax.annotate.common.HttpError` 400, one whose header
claims more than ``MAX_PIXELS`` with 413 before it is decoded.
"""

from __future__ import annotations

import base64
import binascii
import struct
from pathlib import Path
from typing import Any

import numpy as np

from vimex_jax.annotate.common import HttpError
from vimex_jax.errors import FileFormatError

# Decoded size bound (a small PNG can inflate to gigabytes): 64 megapixels.
MAX_PIXELS = 64_000_000
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def encode_png(image: np.ndarray) -> bytes:
    """uint8 (H, W), (H, W, 3) RGB or (H, W, 4) RGBA → PNG bytes."""
    import cv2

    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR if image.shape[2] == 3 else cv2.COLOR_RGBA2BGRA)
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise FileFormatError("could not encode a PNG image")
    return buf.tobytes()


def decode_mask_data_url(data_url: Any, shape: tuple[int, int], what: str) -> np.ndarray:
    """``data:image/png;base64,...`` → (H, W) bool mask, required to be ``shape`` (H, W).

    RGBA drawings count as scribbled where alpha ≥ 128 (canvas strokes are antialiased);
    grey or RGB images where nonzero. Raises HttpError 400 for anything else.
    """
    import cv2

    prefix = "data:image/png;base64,"
    if not isinstance(data_url, str) or not data_url.startswith(prefix):
        raise HttpError(400, f"{what}: 'png' must be a string 'data:image/png;base64,...'")
    try:
        raw = base64.b64decode(data_url[len(prefix):], validate=True)
    except (binascii.Error, ValueError):
        raise HttpError(400, f"{what}: 'png' is not valid base64") from None
    if len(raw) < 24 or not raw.startswith(PNG_SIGNATURE) or raw[12:16] != b"IHDR":
        raise HttpError(400, f"{what}: 'png' does not hold a PNG image")
    width, height = struct.unpack(">II", raw[16:24])
    if width * height > MAX_PIXELS:
        raise HttpError(413, f"{what}: PNG of {width}x{height} pixels is larger than the limit of {MAX_PIXELS}")
    if (height, width) != tuple(shape):
        raise HttpError(400, f"{what}: PNG is {width}x{height} but its image is {shape[1]}x{shape[0]} (width x height)")
    img = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.shape[:2] != tuple(shape):
        raise HttpError(400, f"{what}: 'png' is a truncated or corrupt PNG")
    if img.ndim == 3 and img.shape[2] == 4:
        return img[..., 3] >= 128
    return (img.max(axis=2) if img.ndim == 3 else img) != 0


def _hex_rgb(colour: str) -> np.ndarray:
    return np.asarray([int(colour[i:i + 2], 16) for i in (1, 3, 5)], np.float32)


def part_overlay(
    prob: np.ndarray, transform, image_shape: tuple[int, int], patch_size: int, stride: int,
    colours: list[str], mask: np.ndarray | None = None,
) -> np.ndarray:
    """(N, h, w) part probabilities on a patch grid → (H, W, 4) uint8 RGBA overlay of the image.

    Each image pixel centre goes through the crop transform to continuous grid coordinates
    (``preprocess.crop_to_grid``) and reads the probabilities bilinearly, so the value at a
    patch centre is that patch's probability exactly. Colour: the probability-weighted mix of
    the parts' colours; alpha: 255 × the summed probability. Pixels outside the crop, or
    outside ``mask``, are transparent.
    """
    import cv2

    h_img, w_img = image_shape
    offset = np.asarray(transform.offset, np.float32).reshape(2)
    scale = float(np.asarray(transform.scale))
    xs, ys = np.meshgrid(np.arange(w_img, dtype=np.float32) + 0.5, np.arange(h_img, dtype=np.float32) + 0.5)
    cx, cy = (xs - offset[0]) * scale, (ys - offset[1]) * scale
    gx, gy = (cx - 0.5 * patch_size) / stride, (cy - 0.5 * patch_size) / stride
    size = (prob.shape[1] - 1) * stride + patch_size
    inside = (cx >= 0) & (cy >= 0) & (cx < size) & (cy < size) & bool(np.asarray(transform.valid))
    if mask is not None:
        inside &= mask
    maps = np.stack([cv2.remap(p.astype(np.float32), gx, gy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                     for p in prob])
    total = np.clip(maps.sum(axis=0), 0.0, 1.0)
    rgb = np.einsum("nhw,nc->hwc", maps, np.stack([_hex_rgb(c) for c in colours])) / np.maximum(maps.sum(0), 1e-12)[..., None]
    out = np.zeros((h_img, w_img, 4), np.uint8)
    out[..., :3] = np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
    out[..., 3] = np.where(inside, np.rint(255.0 * total), 0).astype(np.uint8)
    return out


def placeholder_png(side: int = 96) -> bytes:
    """A grey square with a diagonal cross: the thumbnail of a negative whose file is gone."""
    img = np.full((side, side, 3), 200, np.uint8)
    idx = np.arange(side)
    for d in (-1, 0, 1):
        j = np.clip(idx + d, 0, side - 1)
        img[idx, j] = img[idx, side - 1 - j] = 120
    return encode_png(img)


def image_size(path: Path, cv2) -> tuple[int, int]:
    """(H, W) of an image file."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FileFormatError(f"{path}: not a readable image")
    return img.shape[:2]
