"""The task being described in ``vimex annotate``: its photos, scribbles and mined negatives.

Paper section 4 and Figure 1: "the user annotates the images with a scribble annotation tool"
and "decides whether the marked images should stay in D_neg, be moved to D_pos, or be
removed". :class:`Workspace` answers every request of the page (JSON-able dicts or PNG bytes)
and writes every edit to disk at once, so closing the browser loses nothing; the HTTP side is
in :mod:`vimex_jax.annotate.server`.

What lives where::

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
"""

from __future__ import annotations

import dataclasses
import mimetypes
import os
import re
import sys
import threading
import uuid
from pathlib import Path
from typing import Any, Callable

import numpy as np

from vimex_jax.annotate.common import MAX_BODY_BYTES, NAME_PATTERN, HttpError, safe_name, write_atomic
from vimex_jax.annotate.pictures import decode_mask_data_url, encode_png, image_size, part_overlay, placeholder_png
from vimex_jax.errors import FileFormatError, InputError, VimexError

# Part colours, shared by the page (via /api/state) and the heatmap overlays.
PALETTE = ("#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#42d4f4", "#f032e6", "#bfef45",
           "#fabed4", "#469990", "#dcbeff", "#9a6324")
DECISIONS = ("keep", "positive", "remove")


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
        obj_name = safe_name(obj_name, "object name")
        part = safe_name(part, "part name")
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
                        shape = img.image.shape[:2] if img else image_size(p, cv2)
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
            mask = scribbles.read_scribble(f, image_size(path, cv2))
        rgba = np.zeros(mask.shape + (4,), np.uint8)
        rgba[mask] = 255
        return encode_png(rgba)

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
            mask = decode_mask_data_url(body.get("png"), image_size(path, cv2), f"scribble of {path.name}")
            d.mkdir(parents=True, exist_ok=True)
            target = d / f"{path.stem}.png"
            if mask.any():
                write_atomic(target, encode_png(mask.astype(np.uint8) * 255))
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
        return placeholder_png(), "image/png"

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
        return encode_png(overlay)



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

