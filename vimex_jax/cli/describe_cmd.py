"""``vimex describe``: build a task description from folders, or show what one holds (section 4)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vimex_jax.cli import add_featurizer_options

# Kept equal to vimex_jax.task.DEFAULT_K (a test checks) so --help need not import JAX.
DEFAULT_K = 5
# Ks tried by --cross-validate (roughly geometric: accuracy changes slowly at large K).
K_CANDIDATES = (1, 2, 3, 5, 8, 13, 21)
HELP = "build a task description from photos, masks, scribbles and a negative store"

DESCRIPTION = """\
Build (or extend) a task description for one object from folders, or show a saved one.

Positives are the images in --images (with the masks of the same file stem in --masks; without
masks the whole image is the object). Parts come from the scribble layout

    SCRIBBLES/<object>/<part>/<image_stem>.png   (nonzero = scribbled, same size as the image)
    SCRIBBLES/<object>/<part>/<image_stem>.json  ({{"strokes": [{{"points": [[x, y], ...], "width": 9}}]}})

c_mean and every part's c_A come from the negative store's statistics (--negatives). Without a
store both are 0 and a warning says so. K defaults to {k}; --cross-validate chooses it on the
positives and the store.

--memory MESH.ply --views DIR adds memory records (antipodal distances, section A.3.1) and keeps
the mesh's surface, which the engine registers to each detection to fill in its hidden side and
to read parts and antipodal distances off (its samples keep their descriptors and distances). DIR holds
the posed photos of the scanned object and a cameras.json:

    {{"intrinsics": {{"fx": .., "fy": .., "cx": .., "cy": .., "width": .., "height": ..}},
     "depth_scale": 0.001,
     "views": [{{"image": "v0.png", "depth": "v0_depth.png", "mask": "v0_mask.png",
                "world_to_camera": [[..4x4..]]}}, ...]}}

("mask" is optional; a view may carry its own "intrinsics"; depth is a 16-bit PNG in units of
depth_scale metres, default millimetres, or a .npy in metres.) With --label-scan, and every
part scribbled on at least one posed photo (the photo also among --images, its scribble under
its file stem), the scribbles also label the scan's samples with their parts
(`memory.scribble_parts`), which the engine then reads instead of the samples' descriptors
where a fit barely stretches the scan (`EngineConfig.scan_label_stretch`).

If --out already holds a task, the object is added to it (or replaced), provided the task was
built with the same featurizer.

examples:
  vimex describe --images photos/cup --masks masks/cup --scribbles scribbles --out cup.task
  vimex describe --images photos/cup --negatives negs.store --cross-validate --object cup --out cup.task
  vimex describe --images photos/cup --memory cup.ply --views scans/cup --out cup.task
  vimex describe --show cup.task
"""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "describe",
        help=HELP,
        description=DESCRIPTION.format(k=DEFAULT_K),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--images", metavar="DIR", help="positive exemplar photos of the object")
    p.add_argument("--masks", metavar="DIR", help="object masks, same file stems as the images")
    p.add_argument("--scribbles", metavar="DIR", help="scribble folder: DIR/<object>/<part>/<image_stem>.png|.json")
    p.add_argument("--negatives", metavar="STORE", help="negative store (from `vimex negatives build`)")
    p.add_argument("--memory", metavar="MESH", help="scanned mesh of the object (.ply/.obj) for memory records")
    p.add_argument("--views", metavar="DIR", help="posed photos of the scanned object (with cameras.json)")
    p.add_argument("--label-scan", action="store_true",
                   help="label the scan's samples with their parts from the scribbles on the posed photos")
    add_featurizer_options(p)
    p.add_argument("--object", metavar="NAME", help="object name (default: the --images folder's name)")
    p.add_argument("--k", type=int, help=f"K of the any-top-K rule (default {DEFAULT_K})")
    p.add_argument("--cross-validate", action="store_true", help="choose K by cross-validation (needs --negatives)")
    p.add_argument("--min-coverage", type=float, default=0.1,
                   help="fraction of a patch a scribble must cover to select it (default 0.1)")
    p.add_argument("--out", metavar="TASK", help="task description directory to write")
    p.add_argument("--show", metavar="TASK", help="print what a saved task description holds, then exit")
    p.set_defaults(func=run)


def run(args) -> int:
    from vimex_jax.errors import InputError

    if args.show:
        from vimex_jax.task import TaskDescription

        print(TaskDescription.load(args.show).summary())
        return 0
    if not args.images:
        raise InputError("--images DIR is required (or --show TASK)")
    if not args.out:
        raise InputError("--out TASK is required")
    if bool(args.memory) != bool(args.views):
        raise InputError("--memory MESH and --views DIR go together")
    if args.label_scan and not (args.memory and args.scribbles):
        raise InputError("--label-scan needs --memory MESH --views DIR and --scribbles DIR")
    if args.cross_validate and not args.negatives:
        raise InputError("--cross-validate needs a negative store (--negatives STORE)")
    if args.cross_validate and args.k is not None:
        raise InputError("give either --k or --cross-validate, not both")
    if not 0.0 < args.min_coverage <= 1.0:
        raise InputError(f"--min-coverage must lie in (0, 1], got {args.min_coverage}")
    build(args)
    return 0


def _warn(msg: str) -> None:
    print(f"vimex describe: warning: {msg}", file=sys.stderr)


def _featurize(featurizer, paths, masks_dir, what: str):
    """Descriptors of each image (one at a time: photos may differ in size) with a progress bar."""
    import numpy as np
    from tqdm import tqdm

    from vimex_jax import io

    rows = []
    for path in tqdm(paths, desc=f"featurizing {what}", unit="img", file=sys.stderr, disable=None):
        image = io.read_rgb(path)
        mask = io.read_mask(io.find_mask(masks_dir, path), image.shape[:2]) if masks_dir else np.ones(image.shape[:2], bool)
        desc, tr = featurizer.describe(image[None], mask[None])
        rows.append((path, image, mask, np.asarray(desc.glb[0]), np.asarray(desc.spatial[0]),
                     type(tr)(*(np.asarray(x[0]) for x in tr))))
    return rows


def build(args) -> None:
    import numpy as np

    from vimex_jax import io, scribbles
    from vimex_jax.errors import InputError, MismatchError
    from vimex_jax.features.registry import make_featurizer
    from vimex_jax.task import NegativeRef, TaskDescription, identity_diff

    images_dir = Path(args.images)
    if not images_dir.is_dir():
        raise InputError(f"--images {images_dir}: not a directory")
    if args.masks and not Path(args.masks).is_dir():
        raise InputError(f"--masks {args.masks}: not a directory")
    name = args.object or images_dir.resolve().name
    featurizer = make_featurizer(args.featurizer, weights=args.weights, stride=args.stride, image_size=args.image_size)
    identity = featurizer.identity()

    store = stats = None
    if args.negatives:
        from vimex_jax.recognition.store import NegativeStore

        store = NegativeStore.open(args.negatives)
        diff = identity_diff(store.featurizer_identity, identity)
        if diff:
            raise MismatchError(f"--negatives {args.negatives}: store was built with another featurizer ({diff})")
        stats = store.stats

    out = Path(args.out)
    if (out / "manifest.json").is_file():
        task = TaskDescription.load(out, expect_featurizer=identity)
        if name in task.objects:
            task.remove_object(name)
    else:
        task = TaskDescription(identity)
    if store is not None:
        task.c_mean = float(store.c_mean)

    # Image files first, so a bad scribble folder fails before minutes of featurization.
    paths = io.list_images(images_dir)
    stems = [p.stem for p in paths]
    if len(set(stems)) != len(stems):
        raise InputError(f"--images {images_dir}: two images share a file stem; stems name the scribbles")
    layout = {}
    if args.scribbles:
        layout = scribbles.find_scribbles(args.scribbles, name)
        for part, files in layout.items():
            for stem, f in files.items():
                if stem not in stems:
                    raise InputError(f"{f}: scribble for image {stem!r}, which is not among the images in {images_dir}")

    rows = _featurize(featurizer, paths, args.masks, name)
    task.add_object(name, NegativeRef.of(store, args.negatives) if store is not None else None)
    task.add_positive(name, np.stack([r[3] for r in rows]), np.stack([r[4] for r in rows]), [r[0].name for r in rows])

    if args.k is not None:
        task.set_k(name, args.k)
    elif args.cross_validate:
        from vimex_jax.recognition import topk
        from vimex_jax.recognition.source import ArraySource

        obj = task.objects[name]
        curve = topk.choose_k(ArraySource(obj.glb, obj.spatial, name=f"positives of {name}"), store, K_CANDIDATES)
        task.set_k(name, int(curve.best_k), list(zip(curve.ks.tolist(), curve.accuracy.tolist())))

    geometry = scribbles.PatchGeometry.of(featurizer)
    by_stem = {r[0].stem: r for r in rows}
    for part, files in layout.items():
        descs = []
        for stem, f in files.items():
            path, image, mask, _, spatial, tr = by_stem[stem]
            s = scribbles.read_scribble(f, image.shape[:2])
            descs.append(scribbles.part_descriptors(spatial, s, tr, geometry, mask=mask,
                                                    min_coverage=args.min_coverage, image=path.name, part=part))
        task.add_part(name, scribbles.make_part(part, descs, stats))

    if args.memory:
        records, scan, scan_descriptors, scan_metadata, posed = _memory(featurizer, Path(args.memory), Path(args.views))
        task.set_memory(name, records)
        task.set_shape(name, scan, scan_descriptors, scan_metadata)
        if args.label_scan:
            task.set_shape_parts(name, _scan_labels(layout, posed, scan, args.views))

    task.save(out)
    obj = task.objects[name]
    print(f"wrote {out}: object {name!r} with {len(obj.image_names)} positive(s), {len(obj.parts)} part(s), "
          f"K = {obj.k}" + (f", {int(np.sum(obj.memory.valid))} memory record(s)" if obj.memory is not None else ""))
    if store is None:
        _warn(f"no --negatives store: c_mean = {task.c_mean:g} and every part's c_A = 0")


def _memory(featurizer, mesh_path: Path, views_dir: Path):
    """Memory records of a scanned mesh from posed photos (A.3.1), the mesh's surface for
    completing the hidden side at grasp time, its samples' descriptors from the same photos
    (the parts on the fitted scan) and their antipodal distances measured as the records' are
    (the metadata on the fitted scan); layout in --help."""
    import json

    import numpy as np

    from vimex_jax import io, memory
    from vimex_jax.errors import FileFormatError, InputError
    from vimex_jax.geometry import camera

    if not mesh_path.is_file():
        raise InputError(f"--memory {mesh_path}: no such mesh file")
    cams = views_dir / "cameras.json"
    try:
        doc = json.loads(cams.read_text())
        entries = doc["views"]
    except FileNotFoundError:
        raise InputError(f"--views {views_dir}: no cameras.json (see `vimex describe --help`)") from None
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise FileFormatError(f"{cams}: not a readable camera file ({err})") from None
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(mesh_path))
    if len(mesh.vertices) == 0 or len(mesh.triangles) == 0:
        raise FileFormatError(f"{mesh_path}: not a readable triangle mesh (no vertices or faces)")
    views = []
    for k, e in enumerate(entries):
        try:
            image = io.read_rgb(views_dir / e["image"])
            mask = io.read_mask(views_dir / e["mask"], image.shape[:2]) if e.get("mask") else np.ones(image.shape[:2], bool)
            depth = io.read_depth(views_dir / e["depth"], doc.get("depth_scale"))
            intr = camera.intrinsics_from(e.get("intrinsics", doc.get("intrinsics")))
            pose = np.asarray(e["world_to_camera"], np.float32)
        except (KeyError, TypeError, ValueError) as err:
            raise FileFormatError(f"{cams}: view {k} needs image, depth, world_to_camera and intrinsics ({err})") from None
        desc, tr = featurizer.describe(image[None], mask[None])
        views.append(memory.PosedView(np.asarray(desc.spatial[0]), type(tr)(*(x[0] for x in tr)), intr, pose, depth))
    scan = memory.shape_model(mesh)
    return (memory.memory_from_mesh(mesh, views, featurizer.patch_size, featurizer.stride), scan,
            memory.vertex_descriptors(scan.points, views, featurizer.patch_size, featurizer.stride),
            memory.shape_metadata(mesh, scan), {Path(e["image"]).stem: v for e, v in zip(entries, views)})


def _scan_labels(layout: dict, posed: dict, scan, views_dir) -> dict:
    """The scan samples' part labels from the scribbles drawn on posed photos (a scribble whose
    image stem is a --views photo's: its strokes are back-projected with that photo's depth,
    ``memory.scribble_parts``). Raises InputError naming the parts scribbled on no posed photo."""
    import numpy as np

    from vimex_jax import memory, scribbles
    from vimex_jax.errors import InputError

    unposed = [p for p, files in layout.items() if not set(files) & set(posed)]
    if unposed:
        raise InputError(f"--label-scan: part(s) {', '.join(unposed)} are scribbled on no posed photo in "
                         f"{views_dir} (a scribble labels the scan when its image stem is a view's)")
    strokes = {}
    for part, files in layout.items():
        strokes[part] = np.concatenate([
            memory.scribble_points(posed[stem], scribbles.read_scribble(f, np.shape(posed[stem].depth)))
            for stem, f in files.items() if stem in posed])
    return dict(zip(strokes, memory.scribble_parts(scan.points, scan.normals, list(strokes.values()))))
