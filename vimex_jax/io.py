"""Reading images, masks and depth maps from files, with errors that name the file.

Everyone reads user files through these helpers so a missing, corrupt or wrong-shaped file gives
the same one-line :class:`~vimex_jax.errors.FileFormatError` or
:class:`~vimex_jax.errors.InputError` everywhere. Images come back as (H, W, 3) uint8 RGB,
masks as (H, W) bool and depth as (H, W) float32 metres (docs/design.md, "Conventions").
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from vimex_jax.errors import FileFormatError, InputError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


def _imread(path: str | os.PathLike, flags: int) -> np.ndarray:
    import cv2

    p = Path(path)
    if not p.exists():
        raise FileFormatError(f"{p}: no such file")
    if p.is_dir():
        raise FileFormatError(f"{p}: is a directory, expected an image file")
    # np.fromfile + imdecode instead of cv2.imread: imread cannot open non-ASCII paths on
    # some platforms and returns None silently instead of saying why.
    data = np.fromfile(str(p), dtype=np.uint8)
    img = cv2.imdecode(data, flags) if data.size else None
    if img is None:
        raise FileFormatError(f"{p}: not a readable image (empty, truncated or unknown format)")
    return img


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """An image file as (H, W, 3) uint8 RGB.

    Grey images are expanded to three channels and an alpha channel is dropped; 16-bit images
    are scaled to 8 bits. Raises FileFormatError for a missing or unreadable file.
    """
    import cv2

    img = _imread(path, cv2.IMREAD_UNCHANGED)
    if img.dtype == np.uint16:
        img = (img.astype(np.float32) / 257.0 + 0.5).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise FileFormatError(f"{path}: image has pixel type {img.dtype}, expected 8- or 16-bit")
    if img.ndim == 2:
        return np.repeat(img[..., None], 3, axis=-1)
    if img.ndim != 3 or img.shape[-1] not in (3, 4):
        raise FileFormatError(f"{path}: image has shape {img.shape}, expected H×W×3 colour")
    code = cv2.COLOR_BGRA2RGB if img.shape[-1] == 4 else cv2.COLOR_BGR2RGB
    return cv2.cvtColor(img, code)


def read_mask(path: str | os.PathLike, shape: tuple[int, int] | None = None) -> np.ndarray:
    """A mask file as (H, W) bool: any non-zero pixel is inside (colour masks: any channel).

    ``shape``: the (H, W) the mask must have (its image's); a different size raises InputError
    naming both sizes. Raises FileFormatError for a missing or unreadable file.
    """
    import cv2

    img = _imread(path, cv2.IMREAD_UNCHANGED)
    mask = img != 0
    if mask.ndim == 3:
        mask = mask.any(axis=-1)
    if shape is not None and mask.shape != tuple(shape[:2]):
        raise InputError(
            f"{path}: mask is {mask.shape[1]}×{mask.shape[0]} (W×H) but its image is "
            f"{shape[1]}×{shape[0]}"
        )
    return mask


def read_depth(path: str | os.PathLike, scale: float | None = None) -> np.ndarray:
    """A depth map as (H, W) float32 metres, NaN where missing.

    ``.npy`` files hold metres (float) unless ``scale`` is given; a 16-bit PNG/TIFF holds
    millimetres unless ``scale`` (metres per unit) says otherwise. Zero means missing.
    """
    import cv2

    p = Path(path)
    if p.suffix.lower() == ".npy":
        if not p.exists():
            raise FileFormatError(f"{p}: no such file")
        try:
            raw = np.load(p, allow_pickle=False)
        except (ValueError, OSError) as err:
            raise FileFormatError(f"{p}: not a readable .npy depth map ({err})") from None
        default = 1.0
    else:
        raw = _imread(p, cv2.IMREAD_UNCHANGED)
        default = 1e-3 if raw.dtype == np.uint16 else 1.0
        if raw.dtype == np.uint8:
            raise FileFormatError(f"{p}: 8-bit image cannot be a depth map (expected 16-bit or float)")
    if raw.ndim != 2:
        raise FileFormatError(f"{p}: depth map has shape {raw.shape}, expected (H, W)")
    if not (np.issubdtype(raw.dtype, np.integer) or np.issubdtype(raw.dtype, np.floating)):
        raise FileFormatError(f"{p}: depth map has dtype {raw.dtype}")
    depth = raw.astype(np.float32) * np.float32(default if scale is None else scale)
    return np.where((depth > 0) & np.isfinite(depth), depth, np.nan).astype(np.float32)


def list_images(directory: str | os.PathLike) -> list[Path]:
    """Image files directly inside ``directory``, sorted by name (hidden files skipped).

    Raises FileFormatError if the directory does not exist or holds no image.
    """
    d = Path(directory)
    if not d.is_dir():
        raise FileFormatError(f"{d}: not a directory")
    files = sorted(
        f for f in d.iterdir() if f.is_file() and not f.name.startswith(".") and f.suffix.lower() in IMAGE_SUFFIXES
    )
    if not files:
        raise FileFormatError(f"{d}: no images ({', '.join(IMAGE_SUFFIXES)}) in this directory")
    return files


def find_mask(mask_dir: str | os.PathLike, image_path: str | os.PathLike) -> Path:
    """The mask with the same stem as ``image_path`` in ``mask_dir`` (any image suffix)."""
    stem = Path(image_path).stem
    for suffix in IMAGE_SUFFIXES:
        for candidate in (Path(mask_dir) / (stem + suffix), Path(mask_dir) / (stem + suffix.upper())):
            if candidate.is_file():
                return candidate
    raise FileFormatError(f"{mask_dir}: no mask named {stem}.* for image {Path(image_path).name}")


def write_npz(path: str | os.PathLike, arrays: dict[str, np.ndarray]) -> Path:
    """Save arrays to ``path`` (.npz) atomically: a temporary file in the same folder, then rename."""
    import tempfile

    p = Path(path).expanduser()
    if p.suffix != ".npz":
        raise InputError(f"{p}: output file must end in .npz")
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, p)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return p
