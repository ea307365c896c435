"""``vimex negatives``: build, inspect, verify and extend on-disk negative stores (section 4)."""

from __future__ import annotations

import argparse
import json

from vimex_jax.cli import add_featurizer_options

HELP = "build, inspect, verify and extend negative stores"

DESCRIPTION = """\
A negative store holds the descriptors of a large set of negative images (paper section 4:
~10^6 background-removed, square-cropped instances, e.g. COCO) plus the exact running sums
for the negative-set statistics (c_mean, c_A).

examples:
  vimex negatives build photos/ --out negs.store
  vimex negatives build photos/ --masks masks/ --out negs.store --dtype float32
  vimex negatives build --coco instances_train2017.json --images train2017/ --out coco.store \\
      --featurizer dinov2_vitb14 --weights ~/dinov2_vitb14 --batch 64 --chunk 1024
  vimex negatives info coco.store
  vimex negatives verify coco.store
  vimex negatives add coco.store my_other_cups/
"""

BUILD_HELP = """\
Featurize a folder of images (optionally with masks: same relative path, any image suffix,
non-zero = object) or every instance mask of a COCO annotation file into a store. Each image
is background-removed, cropped to a tight square and resized as in the paper (sections 4, 7).

The build is resumable: chunks are written atomically as they finish, so after an interruption
the same command continues where it stopped and gives the same store as an uninterrupted run.
It uses every local device; for several processes or hosts start one copy per process with
--coordinator/--num-processes/--process-id (jax.distributed), all writing to the same --out.

--from-npz FILE makes a store from descriptors computed elsewhere (no featurizing). The .npz
holds (np.savez):
  global      (M, D) float, unit-norm global descriptors
  spatial     (M, P, D) or (M, h, w, D) float, unit-norm spatial descriptors
  ids         optional (M,) unique integers (default 0..M-1)
  sources     optional (M,) strings naming each image (default "array:i")
  featurizer  optional 0-d string: the JSON identity of what made them
              (Featurizer.identity()); without it the identity is that of --featurizer,
              --weights, --stride, --image-size, whose D and grid must match the arrays
  grid        optional (2,) integers h, w with h*w = P (default: from a 4-D spatial, the
              identity's grid, or the square root of P)
NaN, non-unit descriptors or mismatched sizes are refused, naming the image.

examples:
  vimex negatives build photos/ --out negs.store
  vimex negatives build --coco ann.json --images imgs/ --out coco.store --limit 10000
  vimex negatives build --from-npz my_descriptors.npz --out mine.store
  # two processes on one machine:
  vimex negatives build photos/ --out negs.store --coordinator 127.0.0.1:12345 --num-processes 2 --process-id 0 &
  vimex negatives build photos/ --out negs.store --coordinator 127.0.0.1:12345 --num-processes 2 --process-id 1
"""


def _add_batching_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--batch", type=int, default=32, help="images per featurizer call (default: %(default)s)")
    p.add_argument("--workers", type=int, default=4, help="image-decoding threads (default: %(default)s)")
    p.add_argument("--masks", metavar="DIR", help="mask images, same relative paths as the images")


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "negatives", help=HELP, description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="negatives_command", metavar="ACTION")
    parser.set_defaults(func=lambda args: (parser.print_help(), 2)[1])

    b = sub.add_parser(
        "build", help="featurize images into a new store (resumable)", description=BUILD_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    b.add_argument("source", nargs="?", metavar="SOURCE", help="folder of images (searched recursively)")
    b.add_argument("--out", required=True, metavar="STORE", help="store directory to create or resume")
    b.add_argument("--coco", metavar="ANNOTATIONS.json", help="COCO-style annotation file: one crop per instance mask")
    b.add_argument("--images", metavar="DIR", help="image folder of --coco (default: SOURCE)")
    b.add_argument("--from-npz", metavar="FILE", help="descriptors computed elsewhere (keys: see above)")
    add_featurizer_options(b)
    _add_batching_args(b)
    b.add_argument("--chunk", type=int, default=1024, help="images per chunk file (default: %(default)s)")
    b.add_argument("--dtype", default="float16", choices=("float16", "float32"), help="global descriptor dtype")
    b.add_argument("--limit", type=int, metavar="N", help="use only the first N images / instances")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.add_argument("--coordinator", metavar="HOST:PORT", help="jax.distributed coordinator (multi-process builds)")
    b.add_argument("--num-processes", type=int, default=1, help="processes in a multi-process build")
    b.add_argument("--process-id", type=int, default=0, help="this process's index in a multi-process build")
    b.set_defaults(func=_build)

    i = sub.add_parser("info", help="count, dims, featurizer, c_mean, size on disk",
                       description="Summarise a store (cheap: no hashing).\n\nexample:\n  vimex negatives info negs.store",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    i.add_argument("store", metavar="STORE")
    i.add_argument("--json", action="store_true", help="print the summary as JSON")
    i.set_defaults(func=_info)

    v = sub.add_parser("verify", help="check every chunk's sha256",
                       description="Hash every chunk file against the manifest; exit 2 naming the first damaged one.\n\n"
                       "example:\n  vimex negatives verify negs.store",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    v.add_argument("store", metavar="STORE")
    v.set_defaults(func=_verify)

    a = sub.add_parser("add", help="append user negatives (e.g. other cups) to a store",
                       description="Featurize a folder of your own negative photos and append them to a complete "
                       "store as new chunks, without rebuilding it. The featurizer must be the store's.\n\n"
                       "example:\n  vimex negatives add negs.store other_cups/ --masks other_cups_masks/",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    a.add_argument("store", metavar="STORE")
    a.add_argument("source", metavar="IMAGES", help="folder of images to add")
    add_featurizer_options(a, None, grid=False)
    _add_batching_args(a)
    a.set_defaults(func=_add)


def _featurizer(name: str, weights, stride: int, image_size: int):
    from vimex_jax.features.registry import make_featurizer

    return make_featurizer(name, weights, stride=stride, image_size=image_size)


def _build(args) -> int:
    from vimex_jax import datasets
    from vimex_jax.errors import InputError
    from vimex_jax.recognition import build, sharding

    if args.from_npz:
        if args.source or args.coco:
            raise InputError("--from-npz takes no SOURCE folder or --coco: the file holds the descriptors")
        return _build_from_npz(args)
    if args.coordinator:
        sharding.initialize_distributed(args.coordinator, args.num_processes, args.process_id)
    elif args.num_processes != 1:
        raise InputError("--num-processes needs --coordinator HOST:PORT")
    if args.coco:
        images = args.images or args.source
        if images is None:
            raise InputError("--coco needs the image folder: --images DIR (or SOURCE)")
        items = datasets.CocoInstances(args.coco, images, limit=args.limit)
        if args.masks:
            raise InputError("--masks does not apply to --coco (the annotations hold the masks)")
    else:
        if args.source is None:
            raise InputError("give a SOURCE folder of images, or --coco ANNOTATIONS.json --images DIR")
        items = datasets.ImageFolder(args.source, masks=args.masks, limit=args.limit)
    featurizer = _featurizer(args.featurizer, args.weights, args.stride, args.image_size)
    config = build.BuildConfig(chunk=args.chunk, batch=args.batch, dtype=args.dtype, workers=args.workers)
    result = build.build_store(items, featurizer, args.out, config, progress=not args.quiet)
    info = sharding.process_info()
    where = f" (process {info.index}/{info.count})" if info.count > 1 else ""
    print(
        f"{result.path}{where}: {result.count} images, {result.chunks_written} chunks written, "
        f"{result.chunks_skipped} already done, {result.images_per_second:.1f} images/s"
    )
    return 0


_NPZ_KEYS = ("global", "spatial", "ids", "sources", "featurizer", "grid")


def _build_from_npz(args) -> int:
    import numpy as np

    from vimex_jax.errors import FileFormatError, InputError, MismatchError
    from vimex_jax.recognition.store import NegativeStore

    try:
        with np.load(args.from_npz, allow_pickle=False) as npz:
            data = {k: npz[k] for k in npz.files}
    except (OSError, ValueError, EOFError) as err:
        raise FileFormatError(f"{args.from_npz}: not a readable .npz file ({err})") from None
    missing = [k for k in ("global", "spatial") if k not in data]
    unknown = sorted(set(data) - set(_NPZ_KEYS))
    if missing or unknown:
        raise InputError(f"{args.from_npz}: " + "; ".join(
            ([f"missing key(s) {missing}"] if missing else []) + ([f"unknown key(s) {unknown}"] if unknown else []))
            + f" (keys: {', '.join(_NPZ_KEYS)})")
    glb, spatial = data["global"], data["spatial"]
    if "featurizer" in data:
        try:
            ident = json.loads(str(data["featurizer"]))
        except ValueError as err:
            raise InputError(f"{args.from_npz}: 'featurizer' is not a JSON identity ({err})") from None
    else:
        featurizer = _featurizer(args.featurizer, args.weights, args.stride, args.image_size)
        ident = featurizer.identity()
        p = spatial.shape[1] * (spatial.shape[2] if spatial.ndim == 4 else 1)
        if glb.ndim != 2 or glb.shape[1] != featurizer.dim or p != featurizer.grid[0] * featurizer.grid[1]:
            raise MismatchError(
                f"{args.from_npz}: descriptors {glb.shape} / {spatial.shape} do not come from featurizer "
                f"{ident.get('name')!r} (D = {featurizer.dim}, grid {featurizer.grid}); store the identity "
                "under the 'featurizer' key or pass the matching --featurizer/--stride/--image-size"
            )
    s = NegativeStore.from_arrays(
        args.out, glb, spatial, featurizer=ident,
        grid=tuple(int(v) for v in data["grid"]) if "grid" in data else None,
        ids=data.get("ids"), sources=[str(x) for x in data["sources"]] if "sources" in data else None,
        dtype=args.dtype, chunk_size=args.chunk,
    )
    print(f"{s.root}: {len(s)} images from {args.from_npz}, {len(s.manifest['chunks'])} chunks")
    return 0


def _summary(s) -> dict:
    ident = s.featurizer_identity
    return {
        "path": s.root,
        "count": len(s),
        "dim": s.dim,
        "grid": list(s.grid),
        "num_patches": s.num_patches,
        "global_dtype": str(s.global_dtype),
        "featurizer": ident.get("name"),
        "featurizer_identity": ident,
        "chunks": len(s.manifest["chunks"]),
        "appended": s.manifest.get("appended", 0),
        "c_mean": s.c_mean if len(s) >= 2 else None,
        "size_bytes": s.size_on_disk(),
    }


def _info(args) -> int:
    from vimex_jax.recognition.store import NegativeStore

    info = _summary(NegativeStore.open(args.store))
    if args.json:
        print(json.dumps(info, indent=1))
        return 0
    print(f"store:       {info['path']}")
    print(f"images:      {info['count']} ({info['appended']} appended) in {info['chunks']} chunks")
    print(f"descriptors: D={info['dim']}, grid {info['grid'][0]}x{info['grid'][1]} (P={info['num_patches']}), "
          f"global {info['global_dtype']}, spatial float16")
    ident = info["featurizer_identity"]
    print(f"featurizer:  {ident.get('name')} (patch {ident.get('patch_size')}, stride {ident.get('stride')}, "
          f"image {ident.get('image_size')})")
    cm = "n/a (fewer than 2 images)" if info["c_mean"] is None else f"{info['c_mean']:.6f}"
    print(f"c_mean:      {cm}")
    print(f"size:        {info['size_bytes'] / 2**20:.1f} MiB")
    return 0


def _verify(args) -> int:
    from vimex_jax.recognition.store import NegativeStore

    s = NegativeStore.open(args.store, verify=True)
    print(f"{args.store}: ok, {len(s)} images in {len(s.manifest['chunks'])} chunks, all checksums match")
    return 0


def _add(args) -> int:
    from vimex_jax import datasets
    from vimex_jax.recognition import build, store

    man = store.read_manifest(args.store)
    ident = man["featurizer"]
    name = args.featurizer or ident.get("name")
    featurizer = _featurizer(name, args.weights, ident.get("stride", 14), ident.get("image_size", 224))
    items = datasets.ImageFolder(args.source, masks=args.masks)
    config = build.BuildConfig(chunk=man["chunk_size"], batch=args.batch, dtype=man["global_dtype"], workers=args.workers)
    s = build.append_images(args.store, items, featurizer, config)
    print(f"{args.store}: added {len(items)} images, now {len(s)}")
    return 0
