"""Image collections for negative stores: a folder of images (optional masks) or COCO instances.

Paper section 4 builds the negative set from a large dataset processed like the positives
(background removed, tight square crop, resize); section 7 turns every COCO instance mask into
such a crop. A collection lists its items cheaply up front (ids, source strings) and decodes an
item on demand, so a build can plan chunks, resume, and split the list across processes.

The crop itself is ``preprocess.crop_square`` inside ``Featurizer.describe``. To batch images
of different sizes at one compiled shape, :func:`to_canvas` first cuts each image to its mask's
bounding box (no resampling), zeroes the background and centres it on a fixed black canvas;
the tight square around the mask is then the same square ``crop_square`` would take on the full
image. Boxes larger than the canvas are first shrunk to fit with area averaging (antialiased).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import functools
import hashlib
import io
import os
from typing import Iterator, NamedTuple, Protocol, Sequence

import cv2
import numpy as np
from jaxtyping import Bool, Int, UInt8

from vimex_jax.errors import FileFormatError, InputError
from vimex_jax.io import IMAGE_SUFFIXES, read_mask, read_rgb



class ImageCollection(Protocol):
    """What a store build reads: M items with ids and source strings, decoded on demand."""

    ids: np.ndarray  # (M,) int64
    sources: list[str]
    description: str

    def __len__(self) -> int: ...

    def load(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Item ``i`` as (H, W, 3) uint8 RGB and its (H, W) bool mask."""
        ...


class Batch(NamedTuple):
    """A fixed-size batch on a square canvas; rows past ``valid`` are padding (all zero).

    images: (B, C, C, 3) uint8 RGB, background zeroed.
    masks:  (B, C, C) bool.
    ids:    (B,) int64 (-1 for padding).
    sources: B strings ("" for padding).
    valid:  (B,) bool.
    """

    images: UInt8[np.ndarray, "B C C 3"]
    masks: Bool[np.ndarray, "B C C"]
    ids: Int[np.ndarray, " B"]
    sources: tuple[str, ...]
    valid: Bool[np.ndarray, " B"]


class ImageFolder:
    """Every image under ``root`` (recursive, sorted by relative path), optional masks.

    With ``masks``, the mask of ``root/a/b.jpg`` is ``masks/a/b.<any image extension>``; a
    missing or empty mask is an InputError naming it. Without, the whole image is the object.
    ids are 0..M-1 in sorted order; sources are the relative paths.
    """

    def __init__(self, root: str | os.PathLike, masks: str | os.PathLike | None = None, limit: int | None = None):
        self.root = os.fspath(root)
        self.mask_root = None if masks is None else os.fspath(masks)
        if not os.path.isdir(self.root):
            raise InputError(f"image folder {self.root!r} does not exist or is not a directory")
        if self.mask_root is not None and not os.path.isdir(self.mask_root):
            raise InputError(f"mask folder {self.mask_root!r} does not exist or is not a directory")
        rel = []
        for dirpath, dirnames, files in os.walk(self.root):
            dirnames.sort()
            for f in files:
                if f.lower().endswith(IMAGE_SUFFIXES) and not f.startswith("."):
                    rel.append(os.path.relpath(os.path.join(dirpath, f), self.root))
        rel.sort()
        if limit is not None:
            rel = rel[: max(0, int(limit))]
        if not rel:
            raise InputError(f"no images ({', '.join(IMAGE_SUFFIXES)}) found in {self.root!r}")
        self.sources = rel
        self.ids = np.arange(len(rel), dtype=np.int64)
        self._mask_index = self._index_masks() if self.mask_root is not None else None
        self.description = f"folder {self.root}" + (f" with masks {self.mask_root}" if self.mask_root else "")

    def _index_masks(self) -> dict[str, str]:
        found: dict[str, str] = {}
        for dirpath, _, files in os.walk(self.mask_root):
            for f in files:
                if f.lower().endswith(IMAGE_SUFFIXES):
                    p = os.path.join(dirpath, f)
                    found[os.path.splitext(os.path.relpath(p, self.mask_root))[0]] = p
        return found

    def __len__(self) -> int:
        return len(self.sources)

    def load(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        rel = self.sources[i]
        image = read_rgb(os.path.join(self.root, rel))
        if self._mask_index is None:
            return image, np.ones(image.shape[:2], bool)
        path = self._mask_index.get(os.path.splitext(rel)[0])
        if path is None:
            raise InputError(f"no mask for image {rel!r} in {self.mask_root!r} (expected {os.path.splitext(rel)[0]}.png)")
        mask = read_mask(path, image.shape[:2])
        if not mask.any():
            raise InputError(f"{path}: mask of image {rel!r} is empty")
        return image, mask


class CocoInstances:
    """Every instance mask of a COCO-style annotation file (paper section 7).

    Items follow image id, then annotation id. Crowd annotations and instances smaller than
    ``min_area`` pixels are skipped. ids are the annotation ids; sources are
    ``"<file_name>#<annotation id>"``. An annotation whose decoded mask is empty falls back to
    its bounding box.
    """

    def __init__(
        self,
        annotations: str | os.PathLike,
        images: str | os.PathLike,
        limit: int | None = None,
        min_area: float = 1.0,
        include_crowd: bool = False,
    ):
        from pycocotools.coco import COCO

        self.annotations = os.fspath(annotations)
        self.image_root = os.fspath(images)
        if not os.path.isfile(self.annotations):
            raise InputError(f"COCO annotation file {self.annotations!r} does not exist")
        if not os.path.isdir(self.image_root):
            raise InputError(f"COCO image folder {self.image_root!r} does not exist or is not a directory")
        try:
            with contextlib.redirect_stdout(io.StringIO()):  # pycocotools prints progress
                self.coco = COCO(self.annotations)
        except (ValueError, KeyError, TypeError, AssertionError) as err:
            raise FileFormatError(f"{self.annotations}: not a COCO annotation file ({err!r})") from None
        anns = []
        for img_id in sorted(self.coco.getImgIds()):
            for ann_id in sorted(self.coco.getAnnIds(imgIds=[img_id])):
                ann = self.coco.anns[ann_id]
                if (ann.get("iscrowd", 0) and not include_crowd) or ann.get("area", 1.0) < min_area:
                    continue
                anns.append(ann_id)
        if limit is not None:
            anns = anns[: max(0, int(limit))]
        if not anns:
            raise InputError(f"{self.annotations}: no instance annotations to use")
        self._anns = anns
        self.ids = np.asarray(anns, np.int64)
        self.sources = [f"{self.coco.imgs[self.coco.anns[a]['image_id']]['file_name']}#{a}" for a in anns]
        self.description = f"COCO {self.annotations} images {self.image_root}"
        # Instances of one image are consecutive; a few decoded images serve all loader threads.
        self._image = functools.lru_cache(maxsize=16)(
            lambda image_id: read_rgb(os.path.join(self.image_root, self.coco.imgs[image_id]["file_name"]))
        )

    def __len__(self) -> int:
        return len(self._anns)

    def load(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        ann = self.coco.anns[self._anns[i]]
        info = self.coco.imgs[ann["image_id"]]
        image = self._image(ann["image_id"])
        if image.shape[:2] != (info["height"], info["width"]):
            raise FileFormatError(
                f"{os.path.join(self.image_root, info['file_name'])}: image is {image.shape[1]}x{image.shape[0]}, "
                f"the annotations say {info['width']}x{info['height']}"
            )
        mask = self.coco.annToMask(ann).astype(bool)
        if not mask.any():
            x, y, w, h = ann["bbox"]
            mask[int(y) : int(np.ceil(y + h)) or 1, int(x) : int(np.ceil(x + w)) or 1] = True
        return image, mask


def to_canvas(
    image: UInt8[np.ndarray, "H W 3"], mask: Bool[np.ndarray, "H W"], size: int
) -> tuple[UInt8[np.ndarray, "C C 3"], Bool[np.ndarray, "C C"]]:
    """The masked object centred on a black (size, size) canvas at its own resolution.

    Boxes larger than ``size`` are shrunk with area averaging. An empty mask gives an empty
    canvas (``crop_square`` then marks the crop invalid).
    """
    rows, cols = np.any(mask, axis=1), np.any(mask, axis=0)
    out_img = np.zeros((size, size, 3), np.uint8)
    out_mask = np.zeros((size, size), bool)
    if not rows.any():
        return out_img, out_mask
    y0, y1 = np.argmax(rows), len(rows) - np.argmax(rows[::-1])
    x0, x1 = np.argmax(cols), len(cols) - np.argmax(cols[::-1])
    m = mask[y0:y1, x0:x1]
    img = image[y0:y1, x0:x1] * m[..., None]
    h, w = m.shape
    if max(h, w) > size:
        s = size / max(h, w)
        new = (min(size, max(1, round(w * s))), min(size, max(1, round(h * s))))
        img = cv2.resize(img, new, interpolation=cv2.INTER_AREA)
        m = cv2.resize(m.astype(np.uint8) * 255, new, interpolation=cv2.INTER_AREA) >= 128
        img = img * m[..., None]
        h, w = m.shape
    oy, ox = (size - h) // 2, (size - w) // 2
    out_img[oy : oy + h, ox : ox + w] = img
    out_mask[oy : oy + h, ox : ox + w] = m
    return out_img, out_mask


def iter_batches(
    items: ImageCollection,
    indices: Sequence[int],
    batch_size: int,
    canvas: int,
    workers: int = 4,
) -> Iterator[Batch]:
    """Batches of ``batch_size`` (the last one padded) of ``items[indices]`` on a canvas.

    Decoding runs on ``workers`` threads (OpenCV releases the GIL) one batch ahead of the caller.
    """
    if batch_size < 1:
        raise InputError(f"batch size must be >= 1, got {batch_size}")

    def load(i: int):
        return to_canvas(*items.load(int(i)), canvas)

    groups = [list(indices[s : s + batch_size]) for s in range(0, len(indices), batch_size)]
    with concurrent.futures.ThreadPoolExecutor(max(1, workers)) as pool:
        pending = [pool.map(load, g) for g in groups[:2]]
        for n, group in enumerate(groups):
            loaded = list(pending[n])
            if n + 2 < len(groups):
                pending.append(pool.map(load, groups[n + 2]))
            images = np.zeros((batch_size, canvas, canvas, 3), np.uint8)
            masks = np.zeros((batch_size, canvas, canvas), bool)
            ids = np.full(batch_size, -1, np.int64)
            valid = np.zeros(batch_size, bool)
            for j, (img, m) in enumerate(loaded):
                images[j], masks[j], valid[j] = img, m, True
            ids[: len(group)] = items.ids[group]
            sources = tuple(items.sources[i] for i in group) + ("",) * (batch_size - len(group))
            yield Batch(images, masks, ids, sources, valid)


def fingerprint(items: ImageCollection) -> str:
    """sha256 of the ids and source strings: a resumed build must read the same list."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(items.ids, np.int64).tobytes())
    for s in items.sources:
        h.update(s.encode("utf-8", "surrogateescape") + b"\0")
    return h.hexdigest()


class ArrayImages:
    """In-memory images (e.g. a user's photos of other cups) as a collection for appending."""

    def __init__(self, images: Sequence[np.ndarray], masks: Sequence[np.ndarray] | None = None, sources: Sequence[str] | None = None):
        if len(images) == 0:
            raise InputError("no images given")
        self._images = [np.asarray(im) for im in images]
        for k, im in enumerate(self._images):
            if im.ndim != 3 or im.shape[2] != 3 or im.dtype != np.uint8:
                raise InputError(f"image {k} must be (H, W, 3) uint8 RGB, got {im.dtype} {im.shape}")
        if masks is not None and len(masks) != len(images):
            raise InputError(f"{len(masks)} masks for {len(images)} images")
        self._masks = None if masks is None else [np.asarray(m, bool) for m in masks]
        if self._masks is not None:
            for k, (im, m) in enumerate(zip(self._images, self._masks)):
                if m.shape != im.shape[:2]:
                    raise InputError(f"mask {k} has shape {m.shape}, its image {im.shape[:2]}")
        self.sources = list(sources) if sources is not None else [f"array#{k}" for k in range(len(images))]
        self.ids = np.arange(len(images), dtype=np.int64)
        self.description = f"{len(images)} in-memory images"

    def __len__(self) -> int:
        return len(self._images)

    def load(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        im = self._images[i]
        return im, (np.ones(im.shape[:2], bool) if self._masks is None else self._masks[i])
