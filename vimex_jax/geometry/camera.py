"""Pinhole cameras and depth images: intrinsics, depth loading, back-projection, normals, boxes.

Conventions (docs/design.md): metres; OpenCV camera frame (x right, y down, z forward). Projection
with K gives OpenCV pixel coordinates ``(u, v)`` in which pixel ``(row i, col j)`` has its centre
at ``(j, i)``; the crop transforms of ``features.preprocess`` use continuous coordinates with
centres at ``(j + 0.5, i + 0.5)``, so :func:`pixel_to_grid` adds the half pixel.

Missing depth: :func:`load_depth` returns NaN for missing pixels. Every function here treats a
depth as missing when it is not finite or not positive, so arrays that use 0 for missing (the
sensor convention) work unchanged.

Host-side functions (``intrinsics_from``, ``load_depth``, ``check_image_size``) validate user
input and raise :mod:`vimex_jax.errors`; the array functions are pure JAX with fixed shapes and
can be jitted and vmapped.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from vimex_jax.errors import FileFormatError, InputError
from vimex_jax.features import preprocess

DEFAULT_PNG_SCALE = 0.001  # uint16 depth PNGs are millimetres unless told otherwise


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics: focal lengths and principal point in pixels (arrays, traceable),
    image size in pixels (static, so it fixes shapes and is part of the compiled signature)."""

    fx: Float[Array, ""]
    fy: Float[Array, ""]
    cx: Float[Array, ""]
    cy: Float[Array, ""]
    width: int = dataclasses.field(metadata=dict(static=True))
    height: int = dataclasses.field(metadata=dict(static=True))


def _from_values(fx, fy, cx, cy, width, height, what: str) -> CameraIntrinsics:
    try:
        vals = [float(v) for v in (fx, fy, cx, cy)]
    except (TypeError, ValueError) as err:
        raise InputError(f"{what}: fx, fy, cx, cy must be numbers ({err})") from None
    if not all(np.isfinite(vals)):
        raise InputError(f"{what}: fx, fy, cx, cy must be finite, got {vals}")
    if vals[0] <= 0 or vals[1] <= 0:
        raise InputError(f"{what}: focal lengths must be positive, got fx={vals[0]}, fy={vals[1]}")
    if width is None or height is None:
        raise InputError(f"{what}: width and height are required")
    if int(width) != width or int(height) != height or int(width) <= 0 or int(height) <= 0:
        raise InputError(f"{what}: width and height must be positive integers, got {width}x{height}")
    f32 = [jnp.asarray(v, jnp.float32) for v in vals]
    return CameraIntrinsics(*f32, width=int(width), height=int(height))


def _from_matrix(K, width, height, what: str) -> CameraIntrinsics:
    K = np.asarray(K, dtype=np.float64)
    if K.shape == (9,):
        K = K.reshape(3, 3)
    if K.shape != (3, 3):
        raise InputError(f"{what}: K must be a 3x3 matrix (or 9 numbers), got shape {K.shape}")
    if abs(K[0, 1]) > 1e-9 or np.any(np.abs(K[2] - [0, 0, 1]) > 1e-9) or abs(K[1, 0]) > 1e-9:
        raise InputError(f"{what}: K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew), got {K.tolist()}")
    return _from_values(K[0, 0], K[1, 1], K[0, 2], K[1, 2], width, height, what)


def _from_dict(d: dict, what: str) -> CameraIntrinsics:
    if "intrinsic_matrix" in d:  # Open3D's JSON: 9 numbers, column-major
        K = np.asarray(d["intrinsic_matrix"], dtype=np.float64)
        if K.size != 9:
            raise InputError(f"{what}: intrinsic_matrix must hold 9 numbers, got {K.size}")
        return _from_matrix(K.reshape(3, 3).T, d.get("width"), d.get("height"), what)
    for key in ("K", "k"):  # ROS CameraInfo (ROS 1 uses K, ROS 2 k), row-major
        if key in d:
            return _from_matrix(d[key], d.get("width"), d.get("height"), what)
    if all(k in d for k in ("fx", "fy", "cx", "cy")):
        return _from_values(d["fx"], d["fy"], d["cx"], d["cy"], d.get("width"), d.get("height"), what)
    raise InputError(
        f"{what}: expected keys fx, fy, cx, cy, width, height, or K/k (ROS CameraInfo), or "
        f"intrinsic_matrix (Open3D); got {sorted(d)}"
    )


def intrinsics_from(
    source: Any = None,
    *,
    fx: float | None = None,
    fy: float | None = None,
    cx: float | None = None,
    cy: float | None = None,
    width: int | None = None,
    height: int | None = None,
) -> CameraIntrinsics:
    """Intrinsics from whatever a user has at hand.

    ``source`` may be: ``None`` (then give ``fx, fy, cx, cy, width, height``); a 3x3 K (or 9
    numbers, row-major) with ``width``/``height``; an Open3D ``PinholeCameraIntrinsic``; a ROS
    ``CameraInfo``-like dict (``K`` or ``k``, ``width``, ``height``) or a dict of the six values;
    a path to a JSON file holding either dict (Open3D's ``intrinsic_matrix`` JSON works too);
    a :class:`CameraIntrinsics` (returned as is).
    Raises ``InputError`` for a non-3x3 K, non-positive focal lengths or size, missing keys, and
    ``FileFormatError`` for an unreadable JSON file.
    """
    if isinstance(source, CameraIntrinsics):
        return source
    if source is None:
        return _from_values(fx, fy, cx, cy, width, height, "intrinsics")
    if isinstance(source, (str, os.PathLike)):
        path = Path(source)
        try:
            d = json.loads(path.read_text())
        except FileNotFoundError:
            raise FileFormatError(f"intrinsics file {path} does not exist") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise FileFormatError(f"intrinsics file {path} is not valid JSON: {err}") from None
        if not isinstance(d, dict):
            raise FileFormatError(f"intrinsics file {path} must hold a JSON object")
        return _from_dict(d, f"intrinsics file {path}")
    if isinstance(source, dict):
        return _from_dict(source, "intrinsics dict")
    if hasattr(source, "intrinsic_matrix") and hasattr(source, "width"):  # Open3D pinhole
        return _from_matrix(source.intrinsic_matrix, source.width, source.height, "Open3D intrinsics")
    return _from_matrix(source, width, height, "intrinsics K")


def intrinsics_matrix(intr: CameraIntrinsics) -> Float[Array, "3 3"]:
    """The 3x3 K of ``intr``."""
    z = jnp.zeros_like(intr.fx)
    return jnp.stack(
        [jnp.stack([intr.fx, z, intr.cx]), jnp.stack([z, intr.fy, intr.cy]), jnp.stack([z, z, z + 1])]
    )


def check_image_size(intr: CameraIntrinsics, image, name: str = "image") -> None:
    """Raise ``InputError`` unless ``image`` (H, W, ...) is ``intr.height`` x ``intr.width``."""
    shape = tuple(np.shape(image))
    if len(shape) < 2 or shape[:2] != (intr.height, intr.width):
        raise InputError(
            f"{name} has shape {shape} but the camera intrinsics are for "
            f"{intr.width}x{intr.height} (width x height) images"
        )


def load_depth(path_or_array, scale: float | None = None) -> np.ndarray:
    """A depth image as float32 metres, (H, W), NaN where missing.

    Accepts a path (16-bit PNG or TIFF via OpenCV, float TIFF/EXR, or ``.npy``) or an array.
    Integer depth is multiplied by ``scale`` (default 0.001: millimetres → metres); float depth
    by ``scale`` (default 1: already metres). Zero, negative, and non-finite values are missing.
    Raises ``FileFormatError`` for an unreadable file, ``InputError`` for a non-2-D array or a
    non-positive scale.
    """
    what = "depth"
    if isinstance(path_or_array, (str, os.PathLike)):
        path = Path(path_or_array)
        what = f"depth file {path}"
        if not path.is_file():
            raise FileFormatError(f"{what} does not exist")
        if path.suffix.lower() == ".npy":
            try:
                arr = np.load(path, allow_pickle=False)
            except (ValueError, OSError) as err:
                raise FileFormatError(f"{what} is not a readable .npy array: {err}") from None
        else:
            import cv2

            arr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if arr is None:
                raise FileFormatError(f"{what} could not be decoded as an image")
    else:
        arr = np.asarray(path_or_array)
    if arr.ndim == 3 and arr.shape[-1] == 1:
        arr = arr[..., 0]
    if arr.ndim != 2:
        raise InputError(f"{what} must be a single-channel (H, W) image, got shape {arr.shape}")
    if np.issubdtype(arr.dtype, np.integer) or arr.dtype == np.bool_:
        scale = DEFAULT_PNG_SCALE if scale is None else scale
    elif np.issubdtype(arr.dtype, np.floating):
        scale = 1.0 if scale is None else scale
    else:
        raise InputError(f"{what} must be integer or float, got dtype {arr.dtype}")
    if not (np.isfinite(scale) and scale > 0):
        raise InputError(f"depth scale must be a positive number, got {scale}")
    depth = arr.astype(np.float64) * scale
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, np.nan)
    return depth.astype(np.float32)


def depth_valid(depth: Float[Array, "H W"]) -> Bool[Array, "H W"]:
    """Where the depth is present: finite and positive (0 and NaN both mean missing)."""
    return jnp.isfinite(depth) & (depth > 0)


class PointImage(NamedTuple):
    """Back-projected depth: points (H, W, 3) metres, camera frame (0 where invalid); valid (H, W)."""

    points: Float[Array, "H W 3"]
    valid: Bool[Array, "H W"]


def backproject(
    depth: Float[Array, "H W"], intr: CameraIntrinsics, mask: Bool[Array, "H W"] | None = None
) -> PointImage:
    """Every pixel's 3D point ``z * K^-1 (u, v, 1)``; invalid where depth is missing or ``mask``
    is False. Fixed shape (H, W, 3); jit-able."""
    h, w = depth.shape
    valid = depth_valid(depth)
    if mask is not None:
        valid = valid & mask
    z = jnp.where(valid, depth, 0.0)
    v, u = jnp.meshgrid(jnp.arange(h, dtype=z.dtype), jnp.arange(w, dtype=z.dtype), indexing="ij")
    pts = jnp.stack([(u - intr.cx) * z / intr.fx, (v - intr.cy) * z / intr.fy, z], axis=-1)
    return PointImage(pts, valid)


def project(
    intr: CameraIntrinsics, points: Float[Array, "... 3"]
) -> tuple[Float[Array, "... 2"], Float[Array, "..."]]:
    """Camera-frame points → OpenCV pixel coordinates (u, v) and depth z.

    Points at or behind the camera (z ≤ 0) get finite but meaningless (u, v); test ``z > 0``.
    """
    z = points[..., 2]
    safe = jnp.where(z > 0, z, 1.0)
    u = intr.fx * points[..., 0] / safe + intr.cx
    v = intr.fy * points[..., 1] / safe + intr.cy
    return jnp.stack([u, v], axis=-1), z


def pixel_index(
    intr: CameraIntrinsics, uv: Float[Array, "... 2"]
) -> tuple[Array, Array, Bool[Array, "..."]]:
    """Nearest pixel (row, col) of OpenCV coordinates and whether it is inside the image.
    Indices are clipped into the image so they can always be used for gathers."""
    col = jnp.round(uv[..., 0]).astype(jnp.int32)
    row = jnp.round(uv[..., 1]).astype(jnp.int32)
    inside = (col >= 0) & (col < intr.width) & (row >= 0) & (row < intr.height)
    return jnp.clip(row, 0, intr.height - 1), jnp.clip(col, 0, intr.width - 1), inside


def depth_normals(points: PointImage) -> tuple[Float[Array, "H W 3"], Bool[Array, "H W"]]:
    """Unit surface normals from a point image, oriented towards the camera.

    ``n = (P[i, j+1] - P[i, j-1]) x (P[i+1, j] - P[i-1, j])``, flipped so ``n · P < 0``. Invalid
    (zero) where the pixel or any of its four neighbours is invalid, on the image border, or where
    the cross product vanishes.
    """
    p, ok = points.points, points.valid
    pad_p = jnp.pad(p, ((1, 1), (1, 1), (0, 0)))
    pad_ok = jnp.pad(ok, 1)
    dx = pad_p[1:-1, 2:] - pad_p[1:-1, :-2]
    dy = pad_p[2:, 1:-1] - pad_p[:-2, 1:-1]
    valid = ok & pad_ok[1:-1, 2:] & pad_ok[1:-1, :-2] & pad_ok[2:, 1:-1] & pad_ok[:-2, 1:-1]
    n = jnp.cross(dx, dy)
    norm = jnp.linalg.norm(n, axis=-1, keepdims=True)
    valid = valid & (norm[..., 0] > 1e-12)
    n = n / jnp.maximum(norm, 1e-12)
    n = jnp.where(jnp.sum(n * p, axis=-1, keepdims=True) > 0, -n, n)
    return jnp.where(valid[..., None], n, 0.0), valid


class Box(NamedTuple):
    """Axis-aligned box in the camera frame (metres); ``nonempty`` False when no point was valid
    (then the box is the unit cube at z ∈ [1, 2], so downstream grids stay finite)."""

    lo: Float[Array, "3"]
    hi: Float[Array, "3"]
    nonempty: Bool[Array, ""]


def object_box(points: PointImage, depth_margin: float | Array, margin: float | Array) -> Box:
    """Tight box of the valid points, grown by ``margin`` on every side and by ``depth_margin``
    more behind the visible surface (+z), since the visible points say nothing about the
    object's hidden back (paper section 5.2)."""
    ok = points.valid[..., None]
    big = jnp.finfo(points.points.dtype).max
    lo = jnp.min(jnp.where(ok, points.points, big), axis=(0, 1))
    hi = jnp.max(jnp.where(ok, points.points, -big), axis=(0, 1))
    nonempty = jnp.any(points.valid)
    lo = jnp.where(nonempty, lo - margin, jnp.array([-0.5, -0.5, 1.0]))
    hi = jnp.where(nonempty, hi + margin + jnp.array([0.0, 0.0, 1.0]) * depth_margin, jnp.array([0.5, 0.5, 2.0]))
    return Box(lo, hi, nonempty)


def pixel_to_grid(
    t: preprocess.CropTransform, uv: Float[Array, "... 2"], patch_size: int, stride: int
) -> Float[Array, "... 2"]:
    """OpenCV pixel coordinates → continuous patch-grid coordinates (col, row) of the crop the
    featurizer saw, through the same transform the recognition step used."""
    return preprocess.crop_to_grid(preprocess.image_to_crop(t, uv + 0.5), patch_size, stride)


def sample_grid(values: Float[Array, "h w C"], xy: Float[Array, "... 2"]) -> Float[Array, "... C"]:
    """Bilinear sample of a (h, w, C) grid at continuous (col, row) coordinates, clamped to the
    outermost cell centres. No renormalisation: the result is linear in ``values``, so inner
    products with sampled descriptors equal sampled inner products (which the fields rely on)."""
    h, w = values.shape[:2]
    x = jnp.clip(xy[..., 0], 0.0, w - 1.0)
    y = jnp.clip(xy[..., 1], 0.0, h - 1.0)
    x0 = jnp.clip(jnp.floor(x).astype(jnp.int32), 0, max(w - 2, 0))
    y0 = jnp.clip(jnp.floor(y).astype(jnp.int32), 0, max(h - 2, 0))
    x1 = jnp.minimum(x0 + 1, w - 1)
    y1 = jnp.minimum(y0 + 1, h - 1)
    ax = (x - x0)[..., None]
    ay = (y - y0)[..., None]
    top = values[y0, x0] * (1 - ax) + values[y0, x1] * ax
    bottom = values[y1, x0] * (1 - ax) + values[y1, x1] * ax
    return top * (1 - ay) + bottom * ay
