"""PartImageNet part localization, the Monte-Carlo protocol of paper section 7, Tables 2 and 4.

Annotation format: PartImageNet's COCO-style JSON (``images``, ``annotations`` with polygon or
RLE ``segmentation``, ``categories`` = part categories ``{"id", "name": "Bird Head",
"supercategory": "Bird"}``), read with pycocotools. An image's mask of a part is the union of
its annotations of that part.

Crops. PartImageNet images are object-centric ImageNet photos, so each image is the object crop
as the dataset gives it: the whole image (no background removal) goes through the section 4
path — ``datasets.to_canvas`` with an all-true mask, then ``preprocess.crop_square`` inside
``Featurizer.describe``: the tight square around the image, resized. Patch ``(row, col)``'s
centre ``(col*stride + patch/2, row*stride + patch/2)`` in crop pixels is mapped back through
the crop transform and the canvas placement to image pixels. Patches whose centre falls
outside the image (the black bands of a non-square photo) are not candidates.

A trial for part category P (all images that contain P, all distinct): sample N annotation
images and one target. ``A_part`` pools the spatial descriptors of the annotation images'
patches whose centre lies in the part mask (a part too small to hold any patch centre gives
the patch whose centre is nearest to it). ``p[A(p) = A_part]`` is ``fields.part_probability_2d``
over the target's grid with ``c_mean`` from the statistics of the whole evaluated dataset
(``stats.accumulate`` over every image's patches); the trial succeeds iff the arg-max patch
centre lies inside the target's part mask. (With a single part the arg-max does not depend on
``c_mean``: p is increasing in ``mean(A)·z``; it is computed as the paper states anyway.)

Cost: the dataset is featurized once per stride and held in memory as float16 (images × h × w
× D × 2 bytes: about 6.5 GB for the 16 540 train images with ViT-B/14 at stride 14, 24 GB at
stride 7 — use ``--limit`` on small machines); the trials are then cheap (one compiled, vmapped
scoring call per ``trial_batch`` trials).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import io
import os
import time
from typing import NamedTuple

import numpy as np
from jaxtyping import Bool, Float, Int

from vimex_jax import datasets
from vimex_jax.errors import FileFormatError, InputError
from vimex_jax.io import read_rgb
from vimex_jax.recognition import stats as stats_lib

PAPER_NS = (2, 5)
PAPER_STRIDES = (14, 7)


@dataclasses.dataclass(frozen=True)
class PartEvalConfig:
    """Settings: ``ns`` annotation-image counts, ``strides`` patch strides (every pair is run),
    ``trials`` Monte-Carlo trials per part and setting (paper: 1000), ``seed``; ``batch``
    images per featurizer call and ``trial_batch`` trials per compiled scoring call."""

    ns: tuple[int, ...] = PAPER_NS
    strides: tuple[int, ...] = PAPER_STRIDES
    trials: int = 1000
    seed: int = 0
    batch: int = 8
    trial_batch: int = 128

    def __post_init__(self):
        if not self.ns or min(self.ns) < 1:
            raise InputError(f"--n must list positive annotation-image counts, got {list(self.ns)}")
        if not self.strides or min(self.strides) < 1:
            raise InputError(f"--strides must list positive strides, got {list(self.strides)}")
        for name in ("trials", "batch", "trial_batch"):
            if getattr(self, name) < 1:
                raise InputError(f"{name} must be >= 1, got {getattr(self, name)}")


class PartDataset:
    """A PartImageNet annotation file and its image folder.

    ``image_ids`` (sorted, the first ``limit`` images that have any part annotation), ``parts``
    (category dicts, in file order), ``part_mask(image_id, part_id)`` the union mask.
    Raises InputError for missing paths, FileFormatError for a file that is not COCO-style.
    """

    def __init__(self, annotations: str | os.PathLike, images: str | os.PathLike, limit: int | None = None):
        from pycocotools.coco import COCO

        self.annotations, self.image_root = os.fspath(annotations), os.fspath(images)
        if not os.path.isfile(self.annotations):
            raise InputError(f"PartImageNet annotation file {self.annotations!r} does not exist")
        if not os.path.isdir(self.image_root):
            raise InputError(f"PartImageNet image folder {self.image_root!r} does not exist or is not a directory")
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                self.coco = COCO(self.annotations)
        except (ValueError, KeyError, TypeError, AssertionError) as err:
            raise FileFormatError(f"{self.annotations}: not a COCO-style annotation file ({err!r})") from None
        if not self.coco.dataset.get("categories"):
            raise FileFormatError(f"{self.annotations}: no part categories")
        self.parts = [dict(c) for c in self.coco.dataset["categories"]]
        ids = sorted(i for i in self.coco.getImgIds() if self.coco.getAnnIds(imgIds=[i], iscrowd=None))
        if limit is not None:
            ids = ids[: max(0, int(limit))]
        if not ids:
            raise InputError(f"{self.annotations}: no annotated images to use")
        self.image_ids = ids

    def image(self, image_id: int) -> np.ndarray:
        info = self.coco.imgs[image_id]
        img = read_rgb(os.path.join(self.image_root, info["file_name"]))
        if img.shape[:2] != (info["height"], info["width"]):
            raise FileFormatError(
                f"{os.path.join(self.image_root, info['file_name'])}: image is {img.shape[1]}x{img.shape[0]}, "
                f"the annotations say {info['width']}x{info['height']}"
            )
        return img

    def part_masks(self, image_id: int) -> dict[int, np.ndarray]:
        """part id → (H, W) bool union of the image's annotations of that part (non-empty only)."""
        out: dict[int, np.ndarray] = {}
        for ann in self.coco.loadAnns(self.coco.getAnnIds(imgIds=[image_id], iscrowd=None)):
            m = self.coco.annToMask(ann).astype(bool)
            if m.any():
                cid = int(ann["category_id"])
                out[cid] = out[cid] | m if cid in out else m
        return out


class PartFeatures(NamedTuple):
    """The dataset featurized at one stride.

    spatial:   (I, h, w, D) float16 spatial descriptors.
    centres:   (I, h, w, 2) patch centres in image pixels (x, y).
    inside:    (I, h, w) patch centre inside the image.
    hits:      part id → (images (n,) row indices into the arrays above, (n, h, w) bool
               "centre inside the part mask", (n, h, w) bool annotation patches).
    stats:     running sums over every image's patches (``c_mean``).
    """

    spatial: Float[np.ndarray, "I h w D"]
    centres: Float[np.ndarray, "I h w 2"]
    inside: Bool[np.ndarray, "I h w"]
    hits: dict
    stats: stats_lib.NegativeStats


def patch_centres(featurizer, transform, footprint: tuple[int, int, int, int], shape: tuple[int, int]) -> np.ndarray:
    """(h, w, 2) image-pixel (x, y) centres of the patches of a canvas-placed image.

    transform: the CropTransform from canvas pixels (offset (2,), scale); footprint: the
    image's (x0, y0, width, height) on the canvas; shape: the image's (H, W).
    """
    h, w = featurizer.grid
    j = np.arange(w) * featurizer.stride + 0.5 * featurizer.patch_size
    i = np.arange(h) * featurizer.stride + 0.5 * featurizer.patch_size
    crop = np.stack(np.meshgrid(j, i), axis=-1)  # (h, w, 2) crop pixels, (x, y)
    canvas = crop / float(transform[1]) + np.asarray(transform[0], np.float64)
    x0, y0, fw, fh = footprint
    return (canvas - [x0, y0]) * [shape[1] / fw, shape[0] / fh]


def _footprint(mask: np.ndarray) -> tuple[int, int, int, int]:
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    return int(cols[0]), int(rows[0]), int(cols[-1] + 1 - cols[0]), int(rows[-1] + 1 - rows[0])


def _patch_hits(mask: np.ndarray, centres: np.ndarray, inside: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(hit, annotation) patch masks of one part mask: centre inside the mask; else nearest."""
    import cv2

    hgt, wid = mask.shape
    px = np.clip(np.floor(centres).astype(np.int64), 0, [wid - 1, hgt - 1])
    dist = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 3)
    d = np.where(inside, dist[px[..., 1], px[..., 0]], np.inf)
    hit = inside & (d == 0)
    if hit.any():
        return hit, hit
    ann = np.zeros_like(hit)
    ann.flat[int(np.argmin(d))] = True
    return hit, ann


def featurize_dataset(dataset: PartDataset, featurizer, batch: int = 8, progress: bool = True) -> PartFeatures:
    """Descriptors, patch centres and per-part patch masks of every image (see module docstring)."""
    from tqdm import tqdm

    canvas = 2 * featurizer.image_size
    h, w = featurizer.grid
    n = len(dataset.image_ids)
    spatial = np.zeros((n, h, w, featurizer.dim), np.float16)
    centres = np.zeros((n, h, w, 2), np.float64)
    inside = np.zeros((n, h, w), bool)
    hits: dict[int, list] = {}
    stats = stats_lib.NegativeStats.empty(featurizer.dim)
    with tqdm(total=n, unit="img", desc=f"featurize (stride {featurizer.stride})", disable=not progress) as bar:
        for start in range(0, n, batch):
            ids = dataset.image_ids[start : start + batch]
            raw = [dataset.image(i) for i in ids]
            placed = [datasets.to_canvas(im, np.ones(im.shape[:2], bool), canvas) for im in raw]
            imgs = np.stack([p[0] for p in placed] + [placed[-1][0]] * (batch - len(ids)))
            masks = np.stack([p[1] for p in placed] + [placed[-1][1]] * (batch - len(ids)))
            desc, tf = featurizer.describe(imgs, masks)
            z = np.asarray(desc.spatial, np.float32)[: len(ids)]
            stats = stats_lib.accumulate(stats, z.reshape(len(ids), h * w, -1))
            offsets, scales = np.asarray(tf.offset), np.asarray(tf.scale)
            for b, (image_id, im, (_, m)) in enumerate(zip(ids, raw, placed)):
                row = start + b
                spatial[row] = z[b]
                c = patch_centres(featurizer, (offsets[b], scales[b]), _footprint(m), im.shape[:2])
                centres[row] = c
                inside[row] = (c[..., 0] >= 0) & (c[..., 1] >= 0) & (c[..., 0] < im.shape[1]) & (c[..., 1] < im.shape[0])
                for pid, pm in dataset.part_masks(image_id).items():
                    hit, ann = _patch_hits(pm, c, inside[row])
                    hits.setdefault(pid, []).append((row, hit, ann))
            bar.update(len(ids))
    packed = {pid: (np.asarray([r for r, _, _ in v], np.int64), np.stack([x for _, x, _ in v]),
                    np.stack([a for _, _, a in v])) for pid, v in hits.items()}
    return PartFeatures(spatial, centres, inside, packed, stats)


@functools.cache
def _score_fn():
    import jax
    import jax.numpy as jnp

    from vimex_jax import fields

    @jax.jit
    def best_patch(spatial, means, c_a, inside, c_mean):
        """Flat index of the arg-max of p[A(p) = A_part] over valid patches, for B trials."""
        parts = fields.PartSet(means[:, None, :], c_a[:, None], jnp.ones((means.shape[0], 1), bool))
        prob = jax.vmap(fields.part_probability_2d, in_axes=(0, 0, None))(spatial.astype(jnp.float32), parts, c_mean)
        # Probabilities are >= 0, so -1 rules a patch out without any NaN.
        prob = jnp.where(inside, prob[:, 0], -1.0)
        return jnp.argmax(prob.reshape(prob.shape[0], -1), axis=1)

    return best_patch


class TrialResult(NamedTuple):
    """Monte-Carlo trials of one part: counts, and per trial the target's row in the features
    and the flat index of the chosen patch."""

    successes: int
    trials: int
    targets: Int[np.ndarray, " T"]
    best: Int[np.ndarray, " T"]


def run_trials(
    features: PartFeatures, part_id: int, n: int, trials: int, rng: np.random.Generator, trial_batch: int = 128
) -> TrialResult | None:
    """The Monte-Carlo protocol for one part (module docstring); None with fewer than n + 1
    images containing the part."""
    rows, hit, ann = features.hits.get(part_id, (np.zeros(0, np.int64), None, None))
    if len(rows) < n + 1:
        return None
    spatial = features.spatial
    sums = np.einsum("nhw,nhwd->nd", ann.astype(np.float32), spatial[rows].astype(np.float32))
    counts = ann.reshape(len(rows), -1).sum(1).astype(np.float64)
    m_bar = stats_lib.m_bar(features.stats)
    c_mean = np.float32(stats_lib.c_mean(features.stats))
    picks = np.stack([rng.choice(len(rows), size=n + 1, replace=False) for _ in range(trials)])
    means = (sums[picks[:, :n]].sum(1) / counts[picks[:, :n]].sum(1)[:, None]).astype(np.float32)
    c_a = (means.astype(np.float64) @ m_bar).astype(np.float32)  # c_A = mean(A)·m̄ (stats.c_part)
    target = picks[:, n]
    best_patch = _score_fn()
    best = np.empty(trials, np.int64)
    for s in range(0, trials, trial_batch):
        sel = np.arange(s, min(s + trial_batch, trials))
        pad = np.concatenate([sel, np.full(trial_batch - len(sel), sel[-1])])
        tr = rows[target[pad]]
        best[sel] = np.asarray(best_patch(spatial[tr], means[pad], c_a[pad], features.inside[tr], c_mean))[: len(sel)]
    success = hit[target].reshape(trials, -1)[np.arange(trials), best]
    return TrialResult(int(success.sum()), trials, rows[target], best)


class PartReport(NamedTuple):
    """All settings' results; ``to_json()`` is what ``report.json`` holds."""

    config: PartEvalConfig
    parts: list  # [{"id", "name", "supercategory", "images", "results": {key: {...}}}]
    images: int
    seconds: float
    extra: dict

    def to_json(self) -> dict:
        cfg = self.config
        settings = {}
        for n in cfg.ns:
            for stride in cfg.strides:
                key = f"n{n}_s{stride}"
                rates = [p["results"][key]["success_rate"] for p in self.parts if p["results"].get(key)]
                settings[key] = {"n": n, "stride": stride, "parts_evaluated": len(rates),
                                 "average": float(np.mean(rates)) if rates else None}
        return {
            "protocol": "partimagenet-localization",
            "paper": "section 7, Tables 2 and 4",
            "config": {"ns": list(cfg.ns), "strides": list(cfg.strides), "trials": cfg.trials, "seed": cfg.seed},
            "dataset": {"images": self.images, "part_categories": len(self.parts)},
            "settings": settings,
            "parts": self.parts,
            "seconds": self.seconds,
            **self.extra,
        }


def evaluate(
    dataset: PartDataset,
    make_featurizer,
    config: PartEvalConfig = PartEvalConfig(),
    progress: bool = True,
    extra: dict | None = None,
) -> PartReport:
    """Every part category × N × stride of the protocol (section 7, Tables 2, 4).

    make_featurizer(stride) returns the featurizer for a stride; the dataset is featurized once
    per stride. Parts with fewer than N + 1 images are reported with ``null`` and a reason.
    """
    t0 = time.perf_counter()
    parts = [{"id": int(p["id"]), "name": p["name"], "supercategory": p.get("supercategory", ""),
              "images": 0, "results": {}, "skipped": {}} for p in dataset.parts]
    for stride in config.strides:
        features = featurize_dataset(dataset, make_featurizer(stride), config.batch, progress)
        if features.stats.count < 2:
            raise InputError("the dataset statistics (c_mean) need at least 2 images")
        for p in parts:
            p["images"] = int(len(features.hits[p["id"]][0])) if p["id"] in features.hits else 0
            for n in config.ns:
                key = f"n{n}_s{stride}"
                rng = np.random.default_rng(np.random.SeedSequence([config.seed, p["id"] & 0x7FFFFFFF, n, stride]))
                out = run_trials(features, p["id"], n, config.trials, rng, config.trial_batch)
                if out is None:
                    p["results"][key] = None
                    p["skipped"][key] = f"{p['images']} images contain the part, a trial needs {n + 1}"
                else:
                    p["results"][key] = {"successes": out.successes, "trials": out.trials,
                                         "success_rate": out.successes / out.trials}
    return PartReport(config, parts, len(dataset.image_ids), time.perf_counter() - t0, dict(extra or {}))
