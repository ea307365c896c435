"""``vimex infer``: run a saved task on RGB-D frames and write pictures and grasp files per frame."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vimex_jax.cli import add_deprecated_alias, add_gripper_option, gripper_from

HELP = "find a task's objects in an RGB-D image and write part fields and 6-DoF grasps"

DESCRIPTION = """\
Run a task description (from `vimex describe` or `vimex demo`) on RGB-D frames: one frame, a
list of frames (--rgb a.png b.png --depth a_d.png b_d.png) or folders of frames (--rgb DIR
--depth DIR, paired in sorted file-name order). The engine compiles once for all frames of one
size (and not again in a later process: compiled programs are cached on disk, see `vimex
--help`), and each frame's time is printed.

Inputs: --rgb an 8-bit colour image; --depth a 16-bit PNG (units of --depth-scale metres,
default millimetres), a float TIFF or a .npy in metres (0 or NaN = missing); --intrinsics a
JSON file: {"fx", "fy", "cx", "cy", "width", "height"}, a ROS CameraInfo ({"K" or "k",
"width", "height"}) or Open3D's {"intrinsic_matrix", "width", "height"}; width and height
must be the image's. --masks (optional; default: the built-in depth proposer) is a folder of
mask images (one object each, non-zero = object) or a JSON file: a list of SAM-style
{"segmentation": ...} entries (a COCO RLE {"size", "counts"}, polygons, or an H x W 0/1 array)
or {"annotations": [...]}; masks are for a single frame.

Writes into --out (STEM = the --rgb file name's stem): STEM_detections.png (outlines, labels,
nearest exemplars when --exemplars is given), STEM_<det>_<object>_<part>_field.png (part
heatmaps), STEM_grasps.png (best grasps drawn), STEM_grasps.json (4x4 gripper->camera pose,
width, score, part, routine), STEM_graspnet.npy (graspnetAPI GraspGroup rows, 17 columns) and
STEM_scene.ply (point cloud and gripper meshes).

When the task keeps an object's scanned mesh (`vimex describe --memory`), every detection of
that object has the scan registered to it, and where the fit passes, the hidden side of its
field is filled in and the grasps' finger contacts are weighed on the scan (about 0.5 s more
per frame on two CPU cores, and a first compile about 20 s longer). --scale-range R lets the
fit stretch the scan by up to 1+R along its own axes, for an instance of other proportions
than the scanned one; --no-shape-completion keeps the one-view fields.

The featurizer is the one the task was built with (DINOv2 tasks need --weights, or converted
weights in the cache); --featurizer picks another one explicitly and is refused when the task
was built with a different featurizer.

examples:
  vimex infer --task cup.task --rgb frame.png --depth frame_depth.png --intrinsics cam.json --out out/
  vimex infer --task vimex_demo/task --rgb s.png --depth s_depth.png --intrinsics cam.json --out out/ --masks sam.json
  vimex infer --task cup.task --rgb frames/rgb/ --depth frames/depth/ --intrinsics cam.json --out out/
  vimex infer --task cup.task --featurizer dinov2_vitb14 --weights ~/w/vitb14 --rgb f.png --depth f.png \\
              --intrinsics cam.json --depth-scale 0.00025 --out out/
"""


def register(subparsers) -> None:
    p = subparsers.add_parser("infer", help=HELP, description=DESCRIPTION,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True, metavar="TASK", help="task description directory")
    p.add_argument("--rgb", required=True, nargs="+", metavar="IMAGE",
                   help="colour images (.png, .jpg, ...) or one folder of them")
    p.add_argument("--depth", required=True, nargs="+", metavar="DEPTH",
                   help="depth images (16-bit PNG, float TIFF, or .npy metres), one per --rgb, or one folder")
    p.add_argument("--intrinsics", required=True, metavar="JSON", help="camera intrinsics JSON (see above)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--masks", metavar="DIR_or_JSON", help="object masks instead of the built-in depth proposer")
    p.add_argument("--featurizer", metavar="NAME", help="'classical' or a DINOv2 variant (default: the task's)")
    add_deprecated_alias(p, "--backbone", "--featurizer", dest="featurizer")
    p.add_argument("--weights", metavar="DIR", help="DINOv2 weights (from `vimex weights convert`, or a .pth)")
    p.add_argument("--depth-scale", type=float, default=None, metavar="M",
                   help="metres per depth unit for integer depth images (default 0.001, millimetres)")
    p.add_argument("--exemplars", metavar="DIR", help="the task's positive photos, for thumbnails of the nearest exemplars")
    add_gripper_option(p)
    p.add_argument("--particles", type=int, default=1024, help="grasp particles per object part (default 1024)")
    p.add_argument("--max-proposals", type=int, default=8, help="mask slots (default 8)")
    p.add_argument("--top", type=int, default=5, help="best grasps per part written and drawn (default 5)")
    p.add_argument("--seed", type=int, default=0, help="seed of the proposer and grasp sampling (default 0)")
    p.add_argument("--no-ply", action="store_true", help="skip the .ply point cloud")
    p.add_argument("--no-shape-completion", action="store_true",
                   help="do not register the task's scanned meshes to the detections")
    p.add_argument("--scale-range", type=float, default=0.0, metavar="R",
                   help="let the scan stretch by up to 1+R along each of its axes (default 0: rigid)")
    p.set_defaults(func=run)


def capacity_config(task, featurizer, image_size, **overrides):
    """An :class:`~vimex_jax.engine.EngineConfig` just large enough for ``task`` (every padded
    task size the task's largest count, at least 1; the recognition budget's ``max_k`` the
    largest K)."""
    import dataclasses

    from vimex_jax.engine import EngineConfig
    from vimex_jax.task import TaskCapacity

    objs = list(task.objects.values())
    mems = [o.memory for o in objs if o.memory is not None]
    scans = [o.scan for o in objs if o.scan is not None]
    capacity = TaskCapacity(
        objects=max(len(objs), 1),
        positives=max([len(o.image_names) for o in objs] + [1]),
        negatives=max([len(o.negative_names) for o in objs] + [1]),
        excluded=max([len(o.excluded) for o in objs] + [1]),
        parts=max([len(o.parts) for o in objs] + [1]),
        memory=max([len(m.valid) for m in mems] + [1]),
        metadata_dim=max([int(m.metadata.shape[1]) for m in mems] + [1]),
        shape=max([len(s.valid) for s in scans] + [1]),
        grasps=max([len(s.grasps.valid) for s in scans if s.grasps is not None] + [1]),
    )
    base = EngineConfig()
    kw = dict(image_size=tuple(image_size), capacity=capacity,
              recognition=dataclasses.replace(base.recognition, max_k=max([o.k for o in objs] + [1])))
    kw.update(overrides)
    return base.replace(**kw).with_grid_of(featurizer)


def read_masks(source: str, shape: tuple[int, int]) -> list:
    """Masks from a folder of mask images or a JSON file (formats in --help), as (H, W) bool."""
    import json

    import numpy as np

    from vimex_jax import io
    from vimex_jax.errors import FileFormatError, InputError

    p = Path(source)
    if p.is_dir():
        return [io.read_mask(f, shape) for f in io.list_images(p)]
    if not p.is_file():
        raise FileFormatError(f"--masks {p}: no such file or directory")
    try:
        doc = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise FileFormatError(f"--masks {p}: not a readable JSON file ({err})") from None
    entries = doc.get("annotations") if isinstance(doc, dict) else doc
    if not isinstance(entries, list):
        raise FileFormatError(f"--masks {p}: expected a list of {{'segmentation': ...}} or {{'annotations': [...]}}")
    from pycocotools import mask as coco_mask

    h, w = shape
    out = []
    for k, e in enumerate(entries):
        seg = e.get("segmentation") if isinstance(e, dict) else None
        try:
            if isinstance(seg, dict):  # COCO RLE (SAM's output_mode="coco_rle")
                if list(seg.get("size", [])) != [h, w]:
                    raise InputError(f"--masks {p}: mask {k} is for {seg.get('size')} (H, W) images, the rgb is {[h, w]}")
                rle = dict(seg, counts=seg["counts"].encode() if isinstance(seg["counts"], str) else seg["counts"])
                if isinstance(rle["counts"], list):
                    rle = coco_mask.frPyObjects(rle, h, w)
                m = coco_mask.decode(rle).astype(bool)
            elif isinstance(seg, list) and seg and isinstance(seg[0], list) and np.asarray(seg).ndim == 2 \
                    and np.asarray(seg).shape == (h, w):
                m = np.asarray(seg, bool)
            elif isinstance(seg, list):  # polygons [[x0, y0, x1, y1, ...], ...]
                m = coco_mask.decode(coco_mask.merge(coco_mask.frPyObjects(seg, h, w))).astype(bool)
            else:
                raise FileFormatError(f"--masks {p}: entry {k} has no 'segmentation' (RLE, polygons or an HxW array)")
        except (KeyError, TypeError, ValueError) as err:
            raise FileFormatError(f"--masks {p}: entry {k} is not a readable mask ({err})") from None
        if m.shape != (h, w):
            raise InputError(f"--masks {p}: mask {k} has shape {m.shape}, the rgb image is {(h, w)}")
        out.append(m)
    if not out:
        raise InputError(f"--masks {p}: holds no mask")
    return out


def _featurizer(args, task):
    from vimex_jax.features.registry import make_featurizer

    ident = task.featurizer
    name = args.featurizer or ident.get("name", "classical")
    return make_featurizer(name, weights=args.weights, stride=int(ident.get("stride", 14)),
                           image_size=int(ident.get("image_size", 224)))


DEPTH_SUFFIXES = (".png", ".tif", ".tiff", ".npy")


def frames(rgb: list[str], depth: list[str]) -> list[tuple[Path, Path]]:
    """(rgb, depth) file pairs: files given one by one, or one folder each (sorted by name)."""
    from vimex_jax import io
    from vimex_jax.errors import InputError

    def files(given: list[str], flag: str, suffixes) -> list[Path]:
        if len(given) == 1 and Path(given[0]).is_dir():
            d = Path(given[0])
            found = sorted(f for f in d.iterdir()
                           if f.is_file() and not f.name.startswith(".") and f.suffix.lower() in suffixes)
            if not found:
                raise InputError(f"{flag} {d}: no files ({', '.join(suffixes)}) in this folder")
            return found
        for g in given:
            if Path(g).is_dir():
                raise InputError(f"{flag} {g}: is a folder; give one folder alone, or files")
        return [Path(g) for g in given]

    rgbs = files(rgb, "--rgb", io.IMAGE_SUFFIXES)
    depths = files(depth, "--depth", DEPTH_SUFFIXES)
    if len(rgbs) != len(depths):
        raise InputError(f"--rgb gives {len(rgbs)} frame(s) but --depth gives {len(depths)}; they pair one to one")
    stems = [r.stem for r in rgbs]
    if len(set(stems)) != len(stems):
        raise InputError("--rgb: two frames share a file name stem; their outputs would overwrite each other")
    return list(zip(rgbs, depths))


def _read_frame(args, rgb_path: Path, depth_path: Path, intr):
    import numpy as np

    from vimex_jax import io
    from vimex_jax.errors import InputError

    rgb = io.read_rgb(rgb_path)
    depth = io.read_depth(depth_path, args.depth_scale)
    if depth.shape != rgb.shape[:2]:
        raise InputError(f"--depth {depth_path}: is {depth.shape[1]}x{depth.shape[0]} (W x H) but --rgb {rgb_path} "
                         f"is {rgb.shape[1]}x{rgb.shape[0]}")
    if not np.isfinite(depth).any():
        raise InputError(f"--depth {depth_path}: has no valid pixel (all zero or missing)")
    if (intr.width, intr.height) != (rgb.shape[1], rgb.shape[0]):
        raise InputError(f"--intrinsics {args.intrinsics}: are for {intr.width}x{intr.height} images but --rgb "
                         f"{rgb_path} is {rgb.shape[1]}x{rgb.shape[0]}")
    return rgb, depth


def run(args) -> int:
    import time

    from vimex_jax.errors import InputError
    from vimex_jax.geometry import camera
    from vimex_jax.geometry.register import RegisterConfig
    from vimex_jax.grasp import GraspConfig
    from vimex_jax.task import TaskDescription

    if args.particles < 2 or args.max_proposals < 1 or args.top < 1:
        raise InputError("--particles must be >= 2, --max-proposals and --top >= 1")
    try:
        register_config = RegisterConfig(scale_range=args.scale_range)
    except InputError as err:
        raise InputError(f"--scale-range: {err}") from None
    gripper = gripper_from(args)
    if args.depth_scale is not None and not args.depth_scale > 0:
        raise InputError(f"--depth-scale must be a positive number of metres per unit, got {args.depth_scale}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a directory")
    pairs = frames(args.rgb, args.depth)
    if args.masks and len(pairs) > 1:
        raise InputError(f"--masks is for a single frame, but {len(pairs)} frames were given")
    intr = camera.intrinsics_from(args.intrinsics)
    rgb, depth = _read_frame(args, *pairs[0], intr)  # checked before the task is loaded
    masks = read_masks(args.masks, rgb.shape[:2]) if args.masks else None
    task = TaskDescription.load(args.task)
    if not task.objects:
        raise InputError(f"--task {args.task}: describes no object")
    featurizer = _featurizer(args, task)

    from vimex_jax.engine import Engine, ShapeCompletion

    scanned = any(o.scan is not None for o in task.objects.values())
    completion = register_config if scanned and not args.no_shape_completion else None
    config = capacity_config(task, featurizer, rgb.shape[:2], max_proposals=args.max_proposals,
                             grasp=GraspConfig(num_particles=args.particles, top_k=min(16, args.particles),
                                               gripper=gripper),
                             shape=None if completion is None else ShapeCompletion(register=completion))
    engine = Engine(task, featurizer, config)
    thumbs = _thumbnails(task, args.exemplars) if args.exemplars else None
    print(f"running the engine on {len(pairs)} frame(s) (compiles once per image size)", file=sys.stderr)
    for i, (rgb_path, depth_path) in enumerate(pairs):
        if i:
            rgb, depth = _read_frame(args, rgb_path, depth_path, intr)
        t0 = time.perf_counter()
        result = engine.infer(rgb, depth, intr, masks=masks, key=args.seed)
        seconds = time.perf_counter() - t0
        print(f"frame {i + 1}/{len(pairs)} {rgb_path.name}: {len(result)} detection(s) in {seconds:.2f} s"
              + (" (including compilation)" if i == 0 else ""))
        _report(args, task, engine, completion, out, rgb_path, rgb, depth, intr, result, thumbs)
    return 0


def _report(args, task, engine, completion, out, rgb_path, rgb, depth, intr, result, thumbs) -> None:
    """Print one frame's detections and best grasps, and write its files."""
    import numpy as np

    from vimex_jax import demo

    paths = demo.write_outputs(out, rgb_path.stem, rgb, depth, intr, result, thumbs, gripper=engine.config.grasp.gripper,
                               top=args.top, ply=not args.no_ply)
    if not result:
        print(f"no object of the task found in {rgb_path}")
    for i, det in enumerate(result):
        near = ", ".join(f"{n.kind} {n.id} ({n.distance:+.3f})" for n in det.neighbours[:3])
        print(f"detection {i}: {det.object}, {det.rank} of K={det.k} negatives nearer than the nearest positive"
              f"{'' if det.exact else ' (inexact: grow the working set)'}; nearest: {near or 'none'}"
              + ("" if completion is None or task.objects[det.object].scan is None else
                 f"; scan {'fitted' if det.shape.ok else 'not fitted'}"
                 + (f" (stretched {np.round(det.shape.scale, 2).tolist()})" if det.shape.ok and completion.scale_range else "")
                 + ("; taken from a nearer object, whose scan fitted worse" if det.shape_chosen else "")))
        for part in det.part_names:
            best = det.best_grasps.get(part, [])
            if best:
                g = best[0]
                print(f"  {part}: best grasp at {np.round(g.pose[:3, 3], 3).tolist()} m, width {g.width * 100:.1f} cm, "
                      f"{g.routine}, weight {np.exp(g.log_weight):.3g}")
            else:
                print(f"  {part}: no feasible grasp")
    print(f"wrote {', '.join(sorted(p.name for p in paths.values()))} to {out}")


def _thumbnails(task, directory: str) -> dict:
    """{object: {image name: thumbnail}} of the positives found in ``directory`` by file name."""
    from vimex_jax import io, visualize
    from vimex_jax.errors import InputError

    d = Path(directory)
    if not d.is_dir():
        raise InputError(f"--exemplars {d}: not a directory")
    out = {}
    for name, obj in task.objects.items():
        out[name] = {n: visualize.thumbnail(io.read_rgb(d / n)) for n in obj.image_names if (d / n).is_file()}
    return out
