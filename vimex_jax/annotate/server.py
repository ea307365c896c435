"""A local web app to describe a task: scribble parts, review mined negatives, check the heatmaps.

Paper section 4 and Figure 1: "the user annotates the images with a scribble annotation tool"
and "decides whether the marked images should stay in D_neg, be moved to D_pos, or be
removed". The page (``static/``: plain HTML, JavaScript and CSS, no build step, no CDN) talks
to the JSON endpoints below; every edit is written to disk at once, so closing the browser
loses nothing.

Why the standard library's ``http.server`` (``ThreadingHTTPServer``): the tool runs on the
user's own machine for one user at a time, so it needs no framework's routing, sessions or
scaling, and a web framework would be one more dependency for every install of a library
whose users mostly embed it in robot stacks. It binds 127.0.0.1 by default.

What lives where (a *workspace*)::

    TASK/                          the task description (TaskDescription.save, atomic)
    SCRIBBLES/<object>/<part>/<image_stem>.png   one 8-bit mask per image per part, 255 =
                                   scribbled, same size as the image (the layout of
                                   :mod:`vimex_jax.scribbles`; ``vimex describe --scribbles``
                                   reads it). Default SCRIBBLES: ``TASK/../scribbles``
                                   (TASK itself is replaced as a whole on every save).
    IMAGES/                        the exemplar photos, by the file names the task records;
                                   IMAGES/<object>/ is tried first. Default ``TASK/..``.

Every write goes to SCRIBBLES (a temporary file + ``os.replace``) or through
``TaskDescription.save`` (a temporary directory + rename). Names from the page are checked
against a strict pattern and the resolved path must stay inside SCRIBBLES.

Endpoints (all answer JSON errors ``{"error": message}`` with a 4xx status on bad input):

    GET  /api/state                                   objects, exemplars, parts, colours
    GET  /api/image?object=O&index=I                  an exemplar photo
    GET  /api/scene?index=I                           a scene photo (--scenes)
    GET  /api/scribble?object=O&part=P&index=I        the saved mask as RGBA PNG (alpha = mask)
    POST /api/scribble  {object, part, index, png}    png: "data:image/png;base64,..."; empty = erase
    POST /api/part      {object, action, name, new_name}   action: add | rename | delete
    GET  /api/negatives?object=O[&refresh=1]          mined negatives (recognition.mining)
    GET  /api/negative_image?object=O&index=I         thumbnail (placeholder if the file is gone)
    POST /api/decision  {object, index, decision}     keep | positive | remove
    GET  /api/check?object=O&source=exemplar|scene&index=I[&part=P]
                                                      part-probability overlay, RGBA PNG
"""

from __future__ import annotations

import base64
import binascii
import dataclasses
import http.server
import json
import mimetypes
import os
import re
import struct
import sys
import threading
import urllib.parse
import uuid
from pathlib import Path
from typing import Any, Callable

import numpy as np

from vimex_jax.errors import FileFormatError, InputError, VimexError

# A phone photo of 4000×3000 as a mask PNG is well under 1 MiB; 32 MiB leaves room for noisy
# drawings of large images while refusing accidental multi-gigabyte posts.
MAX_BODY_BYTES = 32 << 20
# Decoded size bound (a small PNG can inflate to gigabytes): 64 megapixels.
MAX_PIXELS = 64_000_000
NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9 _.\-]{0,63}$")
# Part colours, shared by the page (via /api/state) and the heatmap overlays.
PALETTE = ("#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#42d4f4", "#f032e6", "#bfef45",
           "#fabed4", "#469990", "#dcbeff", "#9a6324")
STATIC = Path(__file__).parent / "static"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
DECISIONS = ("keep", "positive", "remove")


class HttpError(Exception):
    """A request the server refuses: ``status`` (4xx) and a message for the page."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


def _safe_name(name: Any, what: str) -> str:
    """A name usable as one path component, or HttpError 400 (no ``/``, ``..``, absolute paths)."""
    if not isinstance(name, str) or not NAME_PATTERN.match(name) or ".." in name:
        raise HttpError(400, f"{what} {name!r} is not allowed: use 1-64 letters, digits, spaces, '_', '-' or '.', "
                             "starting with a letter or digit, without '..'")
    return name


def _write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a hidden temporary file and ``os.replace``."""
    tmp = path.parent / f".{path.name}.tmp-{uuid.uuid4().hex[:8]}"
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _encode_png(image: np.ndarray) -> bytes:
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


def _placeholder_png(side: int = 96) -> bytes:
    """A grey square with a diagonal cross: the thumbnail of a negative whose file is gone."""
    img = np.full((side, side, 3), 200, np.uint8)
    idx = np.arange(side)
    for d in (-1, 0, 1):
        j = np.clip(idx + d, 0, side - 1)
        img[idx, j] = img[idx, side - 1 - j] = 120
    return _encode_png(img)


@dataclasses.dataclass
class _Described:
    """One featurized image: the photo, its mask, (h, w, D) spatial descriptors, crop transform."""

    image: np.ndarray
    mask: np.ndarray
    spatial: np.ndarray
    transform: Any


class Workspace:
    """A task being described, its photos and its scribbles; shared by the server's threads.

    One lock serialises every read and edit (single user: no contention worth avoiding). Public
    methods return JSON-able dicts or PNG bytes and raise :class:`HttpError` for bad requests;
    library errors (:class:`VimexError`) become 400 in the handler. ``search`` is the
    :class:`~vimex_jax.recognition.topk.SearchConfig` mining runs with.
    """

    def __init__(self, task_path: str | os.PathLike, *, images: str | os.PathLike | None = None,
                 masks: str | os.PathLike | None = None, scribbles: str | os.PathLike | None = None,
                 scenes: str | os.PathLike | None = None, negative_images: str | os.PathLike | None = None,
                 featurizer=None, weights: str | None = None, search=None):
        from vimex_jax.recognition.topk import SearchConfig
        from vimex_jax.task import TaskDescription

        self.task_path = Path(task_path).resolve()
        self.task = TaskDescription.load(self.task_path)
        self.images = Path(images).resolve() if images else self.task_path.parent
        self.masks = Path(masks).resolve() if masks else None
        self.scribbles = Path(scribbles).resolve() if scribbles else self.task_path.parent / "scribbles"
        self.scenes = Path(scenes).resolve() if scenes else None
        self.negative_images = Path(negative_images).resolve() if negative_images else None
        for flag, d in (("--images", self.images), ("--masks", self.masks), ("--scenes", self.scenes)):
            if d is not None and not d.is_dir():
                raise InputError(f"{flag} {d}: not a directory")
        if self.scribbles == self.task_path or self.task_path in self.scribbles.parents:
            raise InputError(f"--scribbles {self.scribbles} lies inside the task {self.task_path}, which every save replaces")
        self._featurizer = featurizer
        self._weights = weights
        self.search = search if search is not None else SearchConfig()
        self._lock = threading.RLock()
        self._described: dict[tuple, _Described] = {}
        self._stores: dict[str, Any] = {}
        self._mined: dict[str, Any] = {}

    # -- lookups -------------------------------------------------------------------------------
    @property
    def featurizer(self):
        """The task's featurizer, made on first use (refused if it differs from the task's)."""
        if self._featurizer is None:
            from vimex_jax.features.registry import make_featurizer

            f = self.task.featurizer
            self._featurizer = make_featurizer(f["name"], weights=self._weights, stride=int(f["stride"]),
                                               image_size=int(f["image_size"]))
        from vimex_jax.errors import MismatchError
        from vimex_jax.task import identity_diff

        diff = identity_diff(self._featurizer.identity(), self.task.featurizer)
        if diff:
            raise MismatchError(f"{self.task_path}: built with another featurizer than the one given ({diff})")
        return self._featurizer

    def _object(self, name: Any):
        if not isinstance(name, str) or name not in self.task.objects:
            raise HttpError(404, f"unknown object {name!r} (objects: {', '.join(self.task.objects) or 'none'})")
        return self.task.objects[name]

    def _images_dir(self, obj_name: str) -> Path:
        sub = self.images / obj_name
        return sub if NAME_PATTERN.match(obj_name) and sub.is_dir() else self.images

    def exemplars(self, obj_name: str) -> list[str]:
        """Image names of the object's photographed positives (not those moved from the store)."""
        return [n for n in self._object(obj_name).image_names if not n.startswith("store:")]

    def _index(self, value: Any, count: int, what: str) -> int:
        if isinstance(value, bool) or not isinstance(value, (int, str)) or not re.fullmatch(r"\d{1,9}", str(value)):
            raise HttpError(400, f"{what} must be a non-negative integer, got {value!r}")
        i = int(value)
        if i >= count:
            raise HttpError(404, f"{what} {i} is out of range ({count} available)")
        return i

    def _exemplar_path(self, obj_name: str, index: Any) -> tuple[int, Path]:
        names = self.exemplars(obj_name)
        i = self._index(index, len(names), f"image index of object {obj_name!r}")
        path = self._images_dir(obj_name) / names[i]
        if not path.is_file():
            raise HttpError(404, f"image {names[i]!r} of object {obj_name!r} is not in {self._images_dir(obj_name)} (pass --images)")
        return i, path

    def _scene_paths(self) -> list[Path]:
        if self.scenes is None:
            return []
        from vimex_jax import io

        try:
            return io.list_images(self.scenes)
        except FileFormatError:
            return []

    def _part_dir(self, obj_name: str, part: Any, *, must_exist: bool) -> Path:
        obj_name = _safe_name(obj_name, "object name")
        part = _safe_name(part, "part name")
        root = self.scribbles.resolve()
        d = (root / obj_name / part).resolve()
        if d.parent.parent != root:
            raise HttpError(400, f"part {part!r} resolves outside the scribble folder")
        if must_exist and not (d.is_dir() or part in self._object(obj_name).parts):
            raise HttpError(404, f"object {obj_name!r} has no part {part!r} (parts: {', '.join(self.part_names(obj_name)) or 'none'})")
        return d

    def part_names(self, obj_name: str) -> list[str]:
        """Parts of an object: those in the task, in order, then scribble folders not built yet."""
        names = list(self._object(obj_name).parts)
        d = self.scribbles / obj_name
        if NAME_PATTERN.match(obj_name) and d.is_dir():
            names += sorted(p.name for p in d.iterdir() if p.is_dir() and not p.name.startswith(".") and p.name not in names)
        return names

    def _scribble_file(self, part_dir: Path, stem: str) -> Path | None:
        for suffix in (".png", ".json"):
            f = part_dir / (stem + suffix)
            if f.is_file():
                return f
        return None

    def _describe(self, key: tuple, path: Path, mask_path: Path | None) -> _Described:
        from vimex_jax import io

        if key not in self._described:
            image = io.read_rgb(path)
            mask = io.read_mask(mask_path, image.shape[:2]) if mask_path else np.ones(image.shape[:2], bool)
            desc, tr = self.featurizer.describe(image[None], mask[None])
            self._described[key] = _Described(image, mask, np.asarray(desc.spatial[0]),
                                              type(tr)(*(np.asarray(x[0]) for x in tr)))
        return self._described[key]

    def _describe_exemplar(self, obj_name: str, index: int) -> _Described:
        from vimex_jax import io

        _, path = self._exemplar_path(obj_name, index)
        mask_path = None
        if self.masks is not None:
            try:
                mask_path = io.find_mask(self.masks, path)
            except FileFormatError:
                mask_path = None
        return self._describe(("exemplar", obj_name, path.name), path, mask_path)

    def _store(self, obj_name: str):
        obj = self._object(obj_name)
        if obj.negatives is None:
            raise HttpError(409, f"object {obj_name!r} has no negative store (build one with `vimex negatives build` "
                                 "and attach it with `vimex describe --negatives`)")
        if obj_name not in self._stores:
            from vimex_jax.recognition.store import NegativeStore

            self._stores[obj_name] = NegativeStore.open(obj.negatives.path)
        return self._stores[obj_name]

    def _stats(self, obj_name: str):
        try:
            return self._store(obj_name).stats
        except (HttpError, VimexError):
            return None

    # -- reading -------------------------------------------------------------------------------
    def state(self) -> dict:
        """Everything the page shows at start: objects, exemplars (with sizes), parts, colours."""
        import cv2

        with self._lock:
            objects = []
            for name, obj in self.task.objects.items():
                images = []
                for i, n in enumerate(self.exemplars(name)):
                    p = self._images_dir(name) / n
                    shape = None
                    if p.is_file():
                        img = self._described.get(("exemplar", name, n))
                        shape = img.image.shape[:2] if img else _image_size(p, cv2)
                    images.append({"index": i, "name": n, "width": shape[1] if shape else None,
                                   "height": shape[0] if shape else None, "available": shape is not None})
                parts = []
                for k, part in enumerate(self.part_names(name)):
                    d = self.scribbles / name / part
                    stems = {f.stem for f in d.iterdir() if f.suffix in (".png", ".json") and not f.name.startswith(".")} if d.is_dir() else set()
                    built = obj.parts.get(part)
                    parts.append({"name": part, "colour": PALETTE[k % len(PALETTE)],
                                  "scribbled": [im["index"] for im in images if Path(im["name"]).stem in stems],
                                  "descriptors": int(len(built.descriptors)) if built is not None else 0})
                objects.append({"name": name, "images": images, "parts": parts, "k": obj.k,
                                "negatives": None if obj.negatives is None else {"path": obj.negatives.path, "count": obj.negatives.count},
                                "decisions": {str(i): d for i, d in sorted(obj.decisions.items())}})
            return {"task": str(self.task_path), "scribbles": str(self.scribbles), "featurizer": self.task.featurizer,
                    "objects": objects, "scenes": [{"index": i, "name": p.name} for i, p in enumerate(self._scene_paths())],
                    "max_body_bytes": MAX_BODY_BYTES}

    def image_bytes(self, obj_name: Any, index: Any) -> tuple[bytes, str]:
        """An exemplar photo's file bytes and content type."""
        with self._lock:
            self._object(obj_name)
            _, path = self._exemplar_path(obj_name, index)
        return path.read_bytes(), mimetypes.guess_type(path.name)[0] or "application/octet-stream"

    def scene_bytes(self, index: Any) -> tuple[bytes, str]:
        """A scene photo's file bytes and content type."""
        paths = self._scene_paths()
        path = paths[self._index(index, len(paths), "scene index")]
        return path.read_bytes(), mimetypes.guess_type(path.name)[0] or "application/octet-stream"

    def scribble_png(self, obj_name: Any, part: Any, index: Any) -> bytes | None:
        """The saved scribble of a part on an exemplar as RGBA PNG (white, alpha = mask), or None."""
        import cv2

        from vimex_jax import scribbles

        with self._lock:
            self._object(obj_name)
            d = self._part_dir(obj_name, part, must_exist=True)
            _, path = self._exemplar_path(obj_name, index)
            f = self._scribble_file(d, path.stem)
            if f is None:
                return None
            mask = scribbles.read_scribble(f, _image_size(path, cv2))
        rgba = np.zeros(mask.shape + (4,), np.uint8)
        rgba[mask] = 255
        return _encode_png(rgba)

    # -- editing scribbles and parts -----------------------------------------------------------
    def save_scribble(self, body: dict) -> dict:
        """Write one part's mask on one exemplar (an all-empty mask deletes it), rebuild the part
        in the task from all its scribbles and save the task. Scribbles that select no patch are
        kept on disk and reported in ``warnings``."""
        import cv2

        with self._lock:
            obj_name = body.get("object")
            self._object(obj_name)
            d = self._part_dir(obj_name, body.get("part"), must_exist=True)
            _, path = self._exemplar_path(obj_name, body.get("index"))
            mask = decode_mask_data_url(body.get("png"), _image_size(path, cv2), f"scribble of {path.name}")
            d.mkdir(parents=True, exist_ok=True)
            target = d / f"{path.stem}.png"
            if mask.any():
                _write_atomic(target, _encode_png(mask.astype(np.uint8) * 255))
            else:
                target.unlink(missing_ok=True)
            # A PNG now stands for this image; an older polyline file would be read twice.
            (d / f"{path.stem}.json").unlink(missing_ok=True)
            warnings = self._rebuild_part(obj_name, d.name)
            return {"saved": True, "pixels": int(mask.sum()), "file": str(target) if mask.any() else None,
                    "descriptors": int(len(self.task.objects[obj_name].parts[d.name].descriptors))
                    if d.name in self.task.objects[obj_name].parts else 0,
                    "warnings": warnings}

    def _rebuild_part(self, obj_name: str, part: str) -> list[str]:
        """Recompute a part from its scribble files (section 4) and save the task atomically."""
        from vimex_jax import scribbles

        obj = self.task.objects[obj_name]
        d = self.scribbles / obj_name / part
        by_stem = {Path(n).stem: i for i, n in enumerate(self.exemplars(obj_name))}
        geometry = scribbles.PatchGeometry.of(self.task.featurizer)
        descs, warnings = [], []
        files = sorted(f for f in d.iterdir() if f.suffix in (".png", ".json") and not f.name.startswith(".")) if d.is_dir() else []
        for f in files:
            if f.stem not in by_stem:
                warnings.append(f"{f.name}: no exemplar image with stem {f.stem!r}; ignored")
                continue
            try:
                ex = self._describe_exemplar(obj_name, by_stem[f.stem])
                s = scribbles.read_scribble(f, ex.image.shape[:2])
                descs.append(scribbles.part_descriptors(ex.spatial, s, ex.transform, geometry, mask=ex.mask,
                                                        image=f.stem, part=part))
            except (InputError, FileFormatError, HttpError) as err:
                warnings.append(str(err))
        order = list(obj.parts)
        if part in obj.parts:
            self.task.remove_part(obj_name, part)
        if descs:
            self.task.add_part(obj_name, scribbles.make_part(part, descs, self._stats(obj_name)))
            if part in order:
                obj.parts = {k: obj.parts[k] for k in order + [part] if k in obj.parts}
        self.task.save(self.task_path)
        return warnings

    def part_action(self, body: dict) -> dict:
        """Add, rename or delete a part (its scribble folder and its entry in the task)."""
        import shutil

        with self._lock:
            obj_name = body.get("object")
            obj = self._object(obj_name)
            action = body.get("action")
            if action == "add":
                d = self._part_dir(obj_name, body.get("name"), must_exist=False)
                if d.is_dir() or d.name in obj.parts:
                    raise HttpError(409, f"object {obj_name!r} already has a part {d.name!r}")
                d.mkdir(parents=True)
            elif action == "rename":
                d = self._part_dir(obj_name, body.get("name"), must_exist=True)
                new = self._part_dir(obj_name, body.get("new_name"), must_exist=False)
                if new.name == d.name:
                    return {"parts": self.part_names(obj_name)}
                if new.exists() or new.name in obj.parts:
                    raise HttpError(409, f"object {obj_name!r} already has a part {new.name!r}")
                if d.is_dir():
                    os.rename(d, new)
                if d.name in obj.parts:
                    self.task.rename_part(obj_name, d.name, new.name)
                    self.task.save(self.task_path)
            elif action == "delete":
                d = self._part_dir(obj_name, body.get("name"), must_exist=True)
                if d.name in obj.parts:
                    self.task.remove_part(obj_name, d.name)
                    self.task.save(self.task_path)
                if d.is_dir():
                    # Renamed aside first so a half-deleted folder is never read as a part.
                    aside = d.parent / f".{d.name}.deleted-{uuid.uuid4().hex[:8]}"
                    os.rename(d, aside)
                    shutil.rmtree(aside, ignore_errors=True)
            else:
                raise HttpError(400, f"part action must be 'add', 'rename' or 'delete', got {action!r}")
            return {"parts": self.part_names(obj_name)}

    # -- mined negatives -----------------------------------------------------------------------
    def negatives(self, obj_name: Any, refresh: bool = False) -> dict:
        """Negatives marked by mining (nearest first) with their distance and the user's decision.

        Mining runs once per session (``refresh`` reruns it) against the positives as they are;
        decisions already taken are listed with the rest.
        """
        from vimex_jax.recognition.mining import mine_negatives
        from vimex_jax.recognition.source import ArraySource

        with self._lock:
            obj = self._object(obj_name)
            store = self._store(obj_name)
            if refresh or obj_name not in self._mined:
                photos = [i for i, n in enumerate(obj.image_names) if not n.startswith("store:")]
                if len(photos) < 2:
                    raise HttpError(409, f"object {obj_name!r}: mining needs at least two positive photos")
                mined = mine_negatives(
                    ArraySource(obj.glb[photos], obj.spatial[photos], name=f"positives of {obj_name}"), store, self.search)
                self._mined[obj_name] = (mined, [obj.image_names[i] for i in photos])
            mined, photo_names = self._mined[obj_name]
            sources = store.sources
            items = [{"index": int(i), "id": int(mined.ids[k]), "distance": float(mined.distance[k]),
                      "nearest_positive": photo_names[int(mined.nearest_positive[k])],
                      "source": sources[int(i)], "decision": obj.decisions.get(int(i))}
                     for k, i in enumerate(mined.index)]
            return {"object": obj_name, "threshold": float(mined.threshold), "items": items}

    def negative_image(self, obj_name: Any, index: Any) -> tuple[bytes, str]:
        """The photo a store entry came from if the file still exists, else a placeholder PNG."""
        from vimex_jax.io import IMAGE_SUFFIXES

        with self._lock:
            store = self._store(obj_name)
            i = self._index(index, len(store), f"negative index of object {obj_name!r}")
            src = store.sources[i]
            roots = [self.negative_images] if self.negative_images else []
            desc = str(store.manifest.get("source", ""))
            if desc.startswith("folder "):
                roots.append(Path(desc[len("folder "):].split(" with masks ")[0]))
            candidates = [Path(src)] if os.path.isabs(src) else [r / src for r in roots]
            for c in candidates:
                if c.suffix.lower() in IMAGE_SUFFIXES and c.is_file():
                    return c.read_bytes(), mimetypes.guess_type(c.name)[0] or "application/octet-stream"
        return _placeholder_png(), "image/png"

    def decide(self, body: dict) -> dict:
        """Record keep / positive / remove on a mined negative and save the task at once."""
        with self._lock:
            obj_name = body.get("object")
            obj = self._object(obj_name)
            store = self._store(obj_name)
            index = self._index(body.get("index"), len(store), f"negative index of object {obj_name!r}")
            decision = body.get("decision")
            if decision not in DECISIONS:
                raise HttpError(400, f"decision must be one of {', '.join(DECISIONS)}, got {decision!r}")
            self.task.set_decision(obj_name, index, decision, store=store)
            self.task.save(self.task_path)
            return {"object": obj_name, "index": index, "decision": decision, "positives": len(obj.image_names)}

    # -- check view ----------------------------------------------------------------------------
    def check_png(self, obj_name: Any, source: Any, index: Any, part: Any = None) -> bytes:
        """Part-probability overlay (``fields.part_probability_2d``) of an exemplar or scene image
        for the parts the current scribbles give; RGBA PNG of the image's size. ``part`` picks one
        part (still normalised against all parts and ``c_mean``), otherwise all are mixed."""
        import jax.numpy as jnp

        from vimex_jax.fields import PartSet, part_probability_2d

        with self._lock:
            obj = self._object(obj_name)
            if not obj.parts:
                raise HttpError(409, f"object {obj_name!r} has no part with scribbles yet: scribble one first")
            names = list(obj.parts)
            if part not in (None, ""):
                if part not in obj.parts:
                    raise HttpError(404, f"object {obj_name!r} has no part {part!r} with scribbles (parts: {', '.join(names)})")
            if source == "exemplar":
                ex = self._describe_exemplar(obj_name, index)
            elif source == "scene":
                paths = self._scene_paths()
                path = paths[self._index(index, len(paths), "scene index")]
                ex = self._describe(("scene", path.name), path, None)
            else:
                raise HttpError(400, f"source must be 'exemplar' or 'scene', got {source!r}")
            parts = PartSet(jnp.asarray(np.stack([p.mean for p in obj.parts.values()])),
                            jnp.asarray([p.c_A for p in obj.parts.values()], jnp.float32),
                            jnp.ones(len(names), bool))
            prob = np.asarray(part_probability_2d(jnp.asarray(ex.spatial), parts, jnp.float32(self.task.c_mean)))
            all_names = self.part_names(obj_name)
            colours = [PALETTE[all_names.index(n) % len(PALETTE)] for n in names]
            if part not in (None, ""):
                k = names.index(part)
                prob, colours = prob[k:k + 1], colours[k:k + 1]
            f = self.task.featurizer
            overlay = part_overlay(prob, ex.transform, ex.image.shape[:2], int(f["patch_size"]), int(f["stride"]),
                                   colours, mask=ex.mask)
        return _encode_png(overlay)


def _image_size(path: Path, cv2) -> tuple[int, int]:
    """(H, W) of an image file."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FileFormatError(f"{path}: not a readable image")
    return img.shape[:2]


# -- opening a workspace -------------------------------------------------------------------------


def open_workspace(path: str | os.PathLike, *, task: str | os.PathLike | None = None,
                   images: str | os.PathLike | None = None, masks: str | os.PathLike | None = None,
                   scribbles: str | os.PathLike | None = None, scenes: str | os.PathLike | None = None,
                   negatives: str | os.PathLike | None = None, negative_images: str | os.PathLike | None = None,
                   featurizer: str = "classical", weights: str | None = None, search=None,
                   log: Callable[[str], None] = lambda m: print(m, file=sys.stderr)) -> Workspace:
    """A :class:`Workspace` for ``path``: a task description, or a folder of exemplar photos.

    For a photo folder IMAGES the task is ``task`` (default IMAGES/task) and the scribbles go to
    IMAGES/scribbles; if the task does not exist yet it is created with one object named after
    the folder, its photos as positives (``featurizer``, classical by default) and, given
    ``negatives``, that store attached (c_mean from its statistics). ``search``: mining's
    SearchConfig. Raises InputError for a path that is neither.
    """
    from vimex_jax import io
    from vimex_jax.task import MANIFEST, TaskDescription

    p = Path(path)
    if (p / MANIFEST).is_file() or any(p.parent.glob(f".{p.name}.old-*")):
        if task is not None or negatives is not None:
            raise InputError(f"{p} is a task description already; --task and --negatives are for a folder of photos "
                             "(attach a store to a task with `vimex describe --negatives`)")
        return Workspace(p, images=images, masks=masks, scribbles=scribbles, scenes=scenes,
                         negative_images=negative_images, weights=weights, search=search)
    if not p.is_dir():
        raise InputError(f"{p}: neither a task description (no {MANIFEST}) nor a folder of photos")
    paths = io.list_images(p)
    task_path = Path(task) if task is not None else p / "task"
    scribbles = scribbles if scribbles is not None else p / "scribbles"
    made = None
    if not (task_path / MANIFEST).is_file():
        from vimex_jax.features.registry import make_featurizer

        made = make_featurizer(featurizer, weights=weights)
        t = TaskDescription(made.identity())
        name = p.resolve().name
        ref = None
        if negatives is not None:
            from vimex_jax.recognition.store import NegativeStore
            from vimex_jax.task import NegativeRef

            store = NegativeStore.open(negatives)
            ref = NegativeRef.of(store, negatives)
            t.c_mean = float(store.c_mean)
        t.add_object(name, ref)
        log(f"creating {task_path}: object {name!r} from {len(paths)} photo(s) with the {made.name} featurizer")
        rows = []
        for f in paths:
            image = io.read_rgb(f)
            mask = io.read_mask(io.find_mask(masks, f), image.shape[:2]) if masks else np.ones(image.shape[:2], bool)
            desc, _ = made.describe(image[None], mask[None])
            rows.append((np.asarray(desc.glb[0]), np.asarray(desc.spatial[0])))
        t.add_positive(name, np.stack([r[0] for r in rows]), np.stack([r[1] for r in rows]), [f.name for f in paths])
        t.save(task_path)
    return Workspace(task_path, images=images or p, masks=masks, scribbles=scribbles, scenes=scenes,
                     negative_images=negative_images, featurizer=made, weights=weights, search=search)


# -- HTTP ----------------------------------------------------------------------------------------


class _Handler(http.server.BaseHTTPRequestHandler):
    server_version = "vimex-annotate"
    protocol_version = "HTTP/1.1"

    @property
    def ws(self) -> Workspace:
        return self.server.workspace  # type: ignore[attr-defined]

    def log_message(self, format, *args):  # noqa: A002 - the base class's signature
        if getattr(self.server, "verbose", False):
            super().log_message(format, *args)

    def _send(self, status: int, body: bytes, ctype: str) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, status: int, obj: Any) -> None:
        self._send(status, json.dumps(obj).encode(), "application/json")

    def _query(self) -> dict[str, str]:
        q = urllib.parse.parse_qs(urllib.parse.urlsplit(self.path).query, keep_blank_values=True)
        for k, v in q.items():
            if len(v) != 1:
                raise HttpError(400, f"query parameter {k!r} given {len(v)} times")
        return {k: v[0] for k, v in q.items()}

    def _body(self) -> dict:
        ctype = self.headers.get("Content-Type", "")
        if ctype.split(";")[0].strip().lower() != "application/json":
            raise HttpError(415, f"request body must be application/json, got {ctype or 'no Content-Type'!r}")
        length = self.headers.get("Content-Length")
        if length is None or not length.isdigit():
            raise HttpError(411, "request needs a Content-Length header")
        if int(length) > MAX_BODY_BYTES:
            raise HttpError(413, f"request body of {int(length)} bytes is larger than the limit of {MAX_BODY_BYTES}")
        raw = self.rfile.read(int(length))
        self._body_read = True
        try:
            body = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise HttpError(400, f"request body is not valid JSON ({err})") from None
        if not isinstance(body, dict):
            raise HttpError(400, "request body must be a JSON object")
        return body

    def _dispatch(self, routes: dict[str, Callable[[], None]]) -> None:
        route = urllib.parse.urlsplit(self.path).path
        try:
            handler = routes.get(route)
            if handler is None:
                raise HttpError(404, f"no such endpoint {route!r}")
            handler()
        except HttpError as err:
            self._discard_body()
            self._json(err.status, {"error": str(err)})
        except VimexError as err:
            self._json(400, {"error": str(err)})
        except FileNotFoundError as err:  # a photo or scribble removed while the page was open
            self._json(404, {"error": f"{err.strerror}: {err.filename}"})
        except Exception as err:  # a bug: still answer JSON so the page can show it
            import traceback

            traceback.print_exc()
            self._json(500, {"error": f"internal error: {type(err).__name__}: {err}"})

    def _discard_body(self) -> None:
        # An unread body would be parsed as the next request on this keep-alive connection.
        if self.command == "POST" and not self._body_read:
            self.close_connection = True

    def do_GET(self) -> None:  # noqa: N802 - http.server's naming
        q = self._query
        ws = self.ws

        def static(name: str) -> Callable[[], None]:
            def serve() -> None:
                data = (STATIC / name).read_bytes()
                self._send(200, data, mimetypes.guess_type(name)[0] or "application/octet-stream")
            return serve

        def png_or_404(data: bytes | None, what: str) -> None:
            if data is None:
                raise HttpError(404, f"no saved {what}")
            self._send(200, data, "image/png")

        routes = {"/": static("index.html"), "/index.html": static("index.html")}
        routes.update({f"/static/{n}": static(n) for n in os.listdir(STATIC) if not n.startswith(".")})
        routes.update({
            "/api/state": lambda: self._json(200, ws.state()),
            "/api/image": lambda: self._send(200, *ws.image_bytes(q().get("object"), q().get("index"))),
            "/api/scene": lambda: self._send(200, *ws.scene_bytes(q().get("index"))),
            "/api/scribble": lambda: png_or_404(ws.scribble_png(q().get("object"), q().get("part"), q().get("index")), "scribble"),
            "/api/negatives": lambda: self._json(200, ws.negatives(q().get("object"), q().get("refresh") in ("1", "true"))),
            "/api/negative_image": lambda: self._send(200, *ws.negative_image(q().get("object"), q().get("index"))),
            "/api/check": lambda: self._send(200, ws.check_png(q().get("object"), q().get("source"), q().get("index"), q().get("part")), "image/png"),
        })
        self._dispatch(routes)

    do_HEAD = do_GET

    def do_POST(self) -> None:  # noqa: N802
        ws = self.ws
        self._body_read = False

        def post(fn: Callable[[dict], dict]) -> Callable[[], None]:
            def run() -> None:
                self._json(200, fn(self._body()))
            return run

        self._dispatch({"/api/scribble": post(ws.save_scribble), "/api/part": post(ws.part_action),
                        "/api/decision": post(ws.decide)})


class AnnotateServer(http.server.ThreadingHTTPServer):
    """``ThreadingHTTPServer`` holding the :class:`Workspace` its handlers serve."""

    daemon_threads = True

    def __init__(self, address: tuple[str, int], workspace: Workspace, verbose: bool = False):
        super().__init__(address, _Handler)
        self.workspace = workspace
        self.verbose = verbose

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        return f"http://{host}:{port}/"


def make_server(workspace: Workspace, host: str = "127.0.0.1", port: int = 8765, verbose: bool = False) -> AnnotateServer:
    """A server for ``workspace`` bound to ``host:port`` (port 0: a free one); call ``serve_forever``.

    Raises InputError when the address is taken or cannot be bound.
    """
    try:
        return AnnotateServer((host, int(port)), workspace, verbose)
    except OSError as err:
        raise InputError(f"cannot listen on {host}:{port}: {err.strerror or err}") from None
