"""Part annotations from scribbles over exemplar images (paper sections 4 and 5.2).

The user marks a task-relevant part (a cup's handle, a strawberry's stem) with scribbles on a few
positive exemplars. The spatial descriptors of the patches under the scribbles form the annotation
set ``A = {z_j}``; a part keeps ``A``, its mean (what the part field takes inner products with) and
``c_A = mean(A) · m̄``, the expected inner product with a random negative descriptor.

File layout (shared with the annotation web tool)::

    scribbles/<object>/<part>/<image_stem>.png    nonzero pixels = scribbled; same (H, W) as the image
    scribbles/<object>/<part>/<image_stem>.json   polylines, rasterised at the image's size:
        {"image": "cup_01.png", "part": "handle",
         "strokes": [{"points": [[x, y], ...], "width": 9}, ...]}

``<image_stem>`` is the positive image's file name without extension. ``points`` are continuous
image coordinates in pixels, x right and y down, with the image's top-left corner at (0, 0), so
pixel (row i, col j) has its centre at (j + 0.5, i + 0.5) — the :class:`CropTransform` convention.
``width`` is the stroke's diameter in pixels; strokes have round caps and joins. The optional
``image`` and ``part`` keys, when present, must agree with the file's place in the layout.

Which patches a scribble selects. Patch (r, c) covers crop pixels
``[c·stride, c·stride + patch) × [r·stride, r·stride + patch)`` (``preprocess.crop_to_grid``); through
the crop transform that is a rectangle of the original image. Its *coverage* is the exact fraction
of that rectangle's area covered by scribbled pixels that lie inside the object mask, each pixel
being a unit square (a box filter, so the rule does not depend on the image's resolution and thin
strokes on large photos are not lost to resampling). A patch belongs to the annotation when its
coverage is at least ``min_coverage`` (default 0.1: a 9-pixel stroke across a 640-pixel object
covers about 20 % of each patch it crosses).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import NamedTuple

import numpy as np
from jaxtyping import Bool, Float

from vimex_jax.errors import FileFormatError, InputError

SCRIBBLE_SUFFIXES = (".png", ".json")


class Part(NamedTuple):
    """A task-relevant part (section 4).

    name:        the part's name (its folder in the scribble layout).
    descriptors: (n, D) float32 spatial descriptors under the scribbles, the set A.
    mean:        (D,) float32, mean(A) (not renormalised: the field's ``c_n(x) = mean(A)·f(x)`` is
                 the mean inner product with A).
    c_A:         mean(A)·m̄ over the negative store (0.0 without a store).
    """

    name: str
    descriptors: np.ndarray
    mean: np.ndarray
    c_A: float


@dataclasses.dataclass(frozen=True)
class PatchGeometry:
    """Where the patches of a featurizer's grid lie in its square crop (crop pixels)."""

    patch_size: int
    stride: int
    grid: tuple[int, int]

    @classmethod
    def of(cls, featurizer) -> "PatchGeometry":
        """The geometry of a :class:`vimex_jax.features.base.Featurizer` (or its identity dict)."""
        if isinstance(featurizer, dict):
            return cls(int(featurizer["patch_size"]), int(featurizer["stride"]), tuple(featurizer["grid"]))
        return cls(int(featurizer.patch_size), int(featurizer.stride), tuple(featurizer.grid))


# -- reading scribbles -------------------------------------------------------------------------


def rasterize_strokes(strokes: list[dict], shape: tuple[int, int], *, source: str = "strokes") -> np.ndarray:
    """Polylines → (H, W) bool mask: a pixel is scribbled iff its centre lies within ``width / 2``
    of a stroke (round caps and joins; a one-point stroke is a disc of diameter ``width``).

    strokes: ``[{"points": [[x, y], ...], "width": w}, ...]`` in continuous pixel coordinates
    (module docstring). Raises FileFormatError naming ``source`` for malformed strokes.
    """
    # Exact distance test rather than cv2.polylines: cv2's thick lines come out about two pixels
    # wider than the thickness asked for, and its discs are lopsided by a pixel.
    h, w = int(shape[0]), int(shape[1])
    out = np.zeros((h, w), dtype=bool)
    if not isinstance(strokes, list):
        raise FileFormatError(f"{source}: 'strokes' must be a list of {{'points', 'width'}} objects")
    for k, stroke in enumerate(strokes):
        try:
            pts = np.asarray(stroke["points"], dtype=np.float64)
            width = float(stroke["width"])
        except (KeyError, TypeError, ValueError) as err:
            raise FileFormatError(f"{source}: stroke {k} needs 'points' [[x, y], ...] and 'width' ({err})") from None
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) == 0 or not np.all(np.isfinite(pts)):
            raise FileFormatError(f"{source}: stroke {k} 'points' must be a non-empty list of finite [x, y] pairs")
        if not (np.isfinite(width) and width > 0):
            raise FileFormatError(f"{source}: stroke {k} 'width' must be a positive number of pixels, got {width}")
        r = 0.5 * width
        segments = zip(pts, pts[1:]) if len(pts) > 1 else [(pts[0], pts[0])]
        for a, b in segments:
            x0 = max(int(np.floor(min(a[0], b[0]) - r)), 0)
            x1 = min(int(np.ceil(max(a[0], b[0]) + r)) + 1, w)
            y0 = max(int(np.floor(min(a[1], b[1]) - r)), 0)
            y1 = min(int(np.ceil(max(a[1], b[1]) + r)) + 1, h)
            if x0 >= x1 or y0 >= y1:
                continue
            cx, cy = np.meshgrid(np.arange(x0, x1) + 0.5, np.arange(y0, y1) + 0.5)
            ab = b - a
            t = ((cx - a[0]) * ab[0] + (cy - a[1]) * ab[1]) / max(float(ab @ ab), 1e-12)
            t = np.clip(t, 0.0, 1.0)
            d2 = (cx - a[0] - t * ab[0]) ** 2 + (cy - a[1] - t * ab[1]) ** 2
            out[y0:y1, x0:x1] |= d2 <= r * r
    return out


def read_scribble(path: str | Path, image_shape: tuple[int, int]) -> np.ndarray:
    """A scribble file (PNG mask or JSON polylines) → (H, W) bool at the image's size.

    Raises FileFormatError for unreadable/corrupt files and InputError when a PNG's size differs
    from ``image_shape`` (H, W).
    """
    import cv2

    path = Path(path)
    h, w = int(image_shape[0]), int(image_shape[1])
    if path.suffix.lower() == ".json":
        try:
            doc = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise FileFormatError(f"{path}: not a readable scribble JSON file ({err})") from None
        if not isinstance(doc, dict) or "strokes" not in doc:
            raise FileFormatError(f"{path}: a scribble JSON file is an object with a 'strokes' list")
        if "image" in doc and Path(str(doc["image"])).stem != path.stem:
            raise FileFormatError(f"{path}: names image {doc['image']!r} but its file name says {path.stem!r}")
        if "part" in doc and str(doc["part"]) != path.parent.name:
            raise FileFormatError(f"{path}: names part {doc['part']!r} but lies in folder {path.parent.name!r}")
        return rasterize_strokes(doc["strokes"], (h, w), source=str(path))
    if path.suffix.lower() != ".png":
        raise FileFormatError(f"{path}: scribbles are .png masks or .json polylines")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise FileFormatError(f"{path}: not a readable PNG image (missing, truncated or corrupt)")
    if raw.shape[:2] != (h, w):
        raise InputError(
            f"{path}: scribble is {raw.shape[1]}x{raw.shape[0]} (width x height) but its image is {w}x{h}"
        )
    if raw.ndim == 3:
        # Alpha-only drawings (transparent PNGs from a canvas) count as scribbled where opaque.
        raw = raw[..., 3] if raw.shape[2] == 4 else raw.max(axis=2)
    return raw != 0


def find_scribbles(root: str | Path, object_name: str) -> dict[str, dict[str, Path]]:
    """The layout ``root/<object_name>/<part>/<image_stem>.{png,json}`` → {part: {stem: file}}.

    Parts and stems come back sorted. Raises InputError when the object's folder is missing or
    holds no scribbles, or when a stem has both a .png and a .json file; FileFormatError for
    files of another type.
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"--scribbles {root}: not a directory")
    obj_dir = root / object_name
    if not obj_dir.is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir())
        raise InputError(
            f"no scribbles for object {object_name!r}: expected {obj_dir}/<part>/<image_stem>.png"
            + (f" (found folders: {', '.join(found)})" if found else "")
        )
    parts: dict[str, dict[str, Path]] = {}
    for part_dir in sorted(p for p in obj_dir.iterdir() if p.is_dir() and not p.name.startswith(".")):
        files: dict[str, Path] = {}
        for f in sorted(part_dir.iterdir()):
            if f.name.startswith(".") or f.is_dir():
                continue
            if f.suffix.lower() not in SCRIBBLE_SUFFIXES:
                raise FileFormatError(f"{f}: scribbles are .png masks or .json polylines")
            if f.stem in files:
                raise InputError(f"{part_dir}: image {f.stem!r} has two scribble files ({files[f.stem].name}, {f.name})")
            files[f.stem] = f
        if files:
            parts[part_dir.name] = files
    if not parts:
        raise InputError(f"{obj_dir}: no scribbles found (expected <part>/<image_stem>.png or .json)")
    return parts


# -- scribbles → patches → descriptors --------------------------------------------------------


def _overlap_matrix(lo: np.ndarray, hi: np.ndarray, n_pixels: int) -> np.ndarray:
    """(G, n_pixels): length of [lo_g, hi_g) ∩ [p, p+1) for every grid cell g and pixel p."""
    p = np.arange(n_pixels, dtype=np.float64)
    return np.clip(np.minimum(hi[:, None], p + 1.0) - np.maximum(lo[:, None], p), 0.0, None)


def patch_coverage(
    scribble: Bool[np.ndarray, "H W"],
    crop_transform,
    geometry: PatchGeometry,
) -> Float[np.ndarray, "h w"]:
    """Fraction of each patch's image-space footprint covered by scribbled pixels, (h, w) in [0, 1].

    ``crop_transform`` is one image's :class:`vimex_jax.features.preprocess.CropTransform`
    (offset (2,), scale ()); pixels outside the image count as unscribbled.
    """
    s = np.asarray(scribble, dtype=np.float64)
    offset = np.asarray(crop_transform.offset, dtype=np.float64).reshape(2)
    scale = float(np.asarray(crop_transform.scale))
    gh, gw = geometry.grid
    side = geometry.patch_size / scale
    cols = offset[0] + np.arange(gw) * geometry.stride / scale
    rows = offset[1] + np.arange(gh) * geometry.stride / scale
    wx = _overlap_matrix(cols, cols + side, s.shape[1])
    wy = _overlap_matrix(rows, rows + side, s.shape[0])
    return (wy @ s @ wx.T) / (side * side)


def part_descriptors(
    spatial: Float[np.ndarray, "h w D"],
    scribble: Bool[np.ndarray, "H W"],
    crop_transform,
    geometry,
    *,
    mask: Bool[np.ndarray, "H W"] | None = None,
    min_coverage: float = 0.1,
    image: str = "image",
    part: str = "part",
) -> Float[np.ndarray, "n D"]:
    """Spatial descriptors of the patches a scribble covers (section 4), (n, D) in row-major order.

    spatial: one image's (h, w, D) descriptors from ``featurizer.describe``; crop_transform: that
    image's transform; geometry: a :class:`PatchGeometry` or the featurizer itself; mask: the object mask the crop was made with (scribbled pixels outside it
    are ignored, since the crop removed that background). Coverage rule: module docstring.
    Raises InputError naming ``image`` and ``part`` when the scribble's size differs from the
    mask's, when it lies entirely outside the mask or crop, or when it covers no patch enough.
    """
    if not isinstance(geometry, PatchGeometry):
        geometry = PatchGeometry.of(geometry)
    scribble = np.asarray(scribble)
    spatial = np.asarray(spatial)
    where = f"scribble for part {part!r} on image {image!r}"
    if scribble.ndim != 2:
        raise InputError(f"{where}: must be a (H, W) mask, got shape {scribble.shape}")
    if spatial.ndim != 3 or spatial.shape[:2] != tuple(geometry.grid):
        raise InputError(f"{where}: spatial descriptors must be {tuple(geometry.grid)} x D, got {spatial.shape}")
    scribble = scribble.astype(bool)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != scribble.shape:
            raise InputError(
                f"{where}: scribble is {scribble.shape[1]}x{scribble.shape[0]} (width x height) "
                f"but the image/mask is {mask.shape[1]}x{mask.shape[0]}"
            )
        scribble = scribble & mask
    if not bool(np.asarray(crop_transform.valid)):
        raise InputError(f"{where}: the image's object mask is empty, so there is no crop to annotate")
    if not scribble.any():
        raise InputError(f"{where}: lies entirely outside the object mask (nothing scribbled on the object)")
    coverage = patch_coverage(scribble, crop_transform, geometry)
    selected = coverage >= min_coverage
    if not selected.any():
        raise InputError(
            f"{where}: covers no patch of the crop by at least {min_coverage:.0%} "
            f"(largest coverage {coverage.max():.0%}); draw a wider stroke or lower min_coverage"
        )
    return spatial[selected].astype(np.float32)


def make_part(name: str, descriptors: list[np.ndarray] | np.ndarray, stats=None) -> Part:
    """A :class:`Part` from its annotation descriptors (n, D) (or a list of per-image arrays).

    ``stats``: the negative store's ``NegativeStats``; ``c_A = c_part(stats, A)``. Without stats
    c_A is 0.0 (the caller warns). Raises InputError for an empty annotation.
    """
    if isinstance(descriptors, (list, tuple)):
        descriptors = np.concatenate([np.asarray(d, dtype=np.float32) for d in descriptors], axis=0) if descriptors else np.zeros((0, 0), np.float32)
    descriptors = np.asarray(descriptors, dtype=np.float32)
    if descriptors.ndim != 2 or descriptors.shape[0] == 0:
        raise InputError(f"part {name!r}: needs at least one annotated descriptor, got shape {descriptors.shape}")
    mean = descriptors.mean(axis=0)
    c_a = 0.0
    if stats is not None:
        from vimex_jax.recognition.stats import c_part

        c_a = float(c_part(stats, descriptors))
    return Part(str(name), descriptors, mean.astype(np.float32), c_a)
