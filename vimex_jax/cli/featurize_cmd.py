"""``vimex featurize``: descriptors of a folder of images, saved to one .npz."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from vimex_jax.cli import add_featurizer_options

HELP = "featurize a folder of images (optionally masked) into global and spatial descriptors"

EPILOG = """\
Each image (masks: same stem in --masks, non-zero = object) is background-removed, cropped to a
tight square around its mask, resized to --image-size and featurized (paper section 4). The .npz
holds: global (N, D), spatial (N, h, w, D), names (N,), valid (N,) (False: empty mask),
crop_offset (N, 2) and crop_scale (N,) (image pixel -> crop pixel), and featurizer (JSON).

examples:
  vimex featurize photos/ --out photos.npz
  vimex featurize photos/ --masks photos_masks/ --out photos.npz --stride 7
  vimex featurize photos/ --featurizer dinov2_vitb14 --weights ~/w/vitb14 --out photos.npz
  vimex featurize demo_imgs/ --synthetic 6 --out demo.npz   # writes 6 generated images (and
                                                            # masks in demo_imgs/masks) first
"""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "featurize",
        help=HELP,
        description=HELP[0].upper() + HELP[1:] + ".",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("images", metavar="IMAGES_DIR", help="folder of images (.png, .jpg, ...)")
    p.add_argument("--out", required=True, metavar="FILE.npz", help="where to save the descriptors")
    p.add_argument("--masks", metavar="DIR", help="folder of masks with the images' stems (default: whole image)")
    add_featurizer_options(p)
    p.add_argument("--batch", type=int, default=8, help="images per compiled batch (default 8)")
    p.add_argument(
        "--synthetic",
        type=int,
        default=0,
        metavar="N",
        help="first write N generated object images into IMAGES_DIR (masks in IMAGES_DIR/masks)",
    )
    p.add_argument("--quiet", action="store_true", help="no per-image summary or progress bar")
    p.set_defaults(func=run)


def write_synthetic(directory: str | Path, n: int, seed: int = 0, size: tuple[int, int] = (240, 320)) -> list[Path]:
    """Write ``n`` images of coloured, striped shapes on clutter, and their masks in ``masks/``."""
    import cv2
    import numpy as np

    d = Path(directory)
    (d / "masks").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    h, w = size
    paths = []
    for i in range(n):
        img = (rng.random((h, w, 3)) * 80 + 60).astype(np.uint8)
        mask = np.zeros((h, w), np.uint8)
        centre = (int(rng.integers(w // 3, 2 * w // 3)), int(rng.integers(h // 3, 2 * h // 3)))
        axes = (int(rng.integers(w // 10, w // 4)), int(rng.integers(h // 8, h // 3)))
        if i % 2:
            cv2.ellipse(mask, centre, axes, float(rng.uniform(0, 180)), 0, 360, 255, -1)
        else:
            cv2.rectangle(mask, (centre[0] - axes[0], centre[1] - axes[1]), (centre[0] + axes[0], centre[1] + axes[1]), 255, -1)
        colour = rng.integers(0, 256, 3)
        stripes = ((np.arange(w)[None, :] + np.arange(h)[:, None]) // int(rng.integers(4, 12))) % 2
        obj = np.where(stripes[..., None] == 1, colour, 255 - colour).astype(np.uint8)
        img = np.where(mask[..., None] > 0, obj, img)
        name = f"synthetic_{i:03d}.png"
        cv2.imwrite(str(d / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(d / "masks" / name), mask)
        paths.append(d / name)
    return paths


def featurize_files(featurizer, image_paths, mask_paths=None, batch: int = 8, progress: bool = True) -> dict:
    """Descriptors of image files, grouped by image size and run in fixed-size batches.

    Returns numpy arrays ``global``, ``spatial``, ``valid``, ``crop_offset``, ``crop_scale`` in
    the order of ``image_paths``. Files are read as their batch fills, so memory holds at most
    ``batch`` images per distinct size. Each size compiles once; a size's last batch is padded
    by repetition to reuse the compiled shape. Unreadable files and masks of the wrong size
    raise FileFormatError / InputError naming the file.
    """
    import numpy as np
    from tqdm import tqdm

    from vimex_jax import io

    n = len(image_paths)
    h, w = featurizer.grid
    out = {
        "global": np.zeros((n, featurizer.dim), np.float32),
        "spatial": np.zeros((n, h, w, featurizer.dim), np.float32),
        "valid": np.zeros((n,), bool),
        "crop_offset": np.zeros((n, 2), np.float32),
        "crop_scale": np.zeros((n,), np.float32),
    }
    pending: dict[tuple, list] = {}  # image shape -> [(index, image, mask)]

    def flush(items, bar):
        idx = [i for i, _, _ in items]
        items = items + [items[-1]] * (batch - len(items))
        desc, tf = featurizer.describe(np.stack([im for _, im, _ in items]), np.stack([m for _, _, m in items]))
        k = len(idx)
        out["global"][idx] = np.asarray(desc.glb[:k], np.float32)
        out["spatial"][idx] = np.asarray(desc.spatial[:k], np.float32)
        out["valid"][idx] = np.asarray(tf.valid[:k])
        out["crop_offset"][idx] = np.asarray(tf.offset[:k])
        out["crop_scale"][idx] = np.asarray(tf.scale[:k])
        bar.update(k)

    with tqdm(total=n, unit="img", disable=not progress, desc="featurize", file=sys.stderr) as bar:
        for i, path in enumerate(image_paths):
            image = io.read_rgb(path)
            mask = (
                io.read_mask(mask_paths[i], shape=image.shape[:2])
                if mask_paths is not None
                else np.ones(image.shape[:2], bool)
            )
            bucket = pending.setdefault(image.shape, [])
            bucket.append((i, image, mask))
            if len(bucket) == batch:
                flush(pending.pop(image.shape), bar)
        for items in pending.values():
            flush(items, bar)
    return out


def run(args) -> int:
    import numpy as np

    from vimex_jax import io
    from vimex_jax.errors import InputError
    from vimex_jax.features.registry import make_featurizer

    if args.batch < 1:
        raise InputError(f"--batch must be at least 1, got {args.batch}")
    if not str(args.out).endswith(".npz"):
        raise InputError(f"--out {args.out}: the output file must end in .npz")
    if args.synthetic < 0:
        raise InputError(f"--synthetic must be a count >= 0, got {args.synthetic}")
    if args.synthetic:
        write_synthetic(args.images, args.synthetic)
        if args.masks is None:
            args.masks = str(Path(args.images) / "masks")
    paths = io.list_images(args.images)
    mask_paths = [io.find_mask(args.masks, p) for p in paths] if args.masks else None
    featurizer = make_featurizer(args.featurizer, weights=args.weights, stride=args.stride, image_size=args.image_size)
    out = featurize_files(featurizer, paths, mask_paths, batch=args.batch, progress=not args.quiet)
    identity = featurizer.identity()
    if not args.quiet:
        h, w = featurizer.grid
        for p, g, ok in zip(paths, out["global"], out["valid"]):
            head = " ".join(f"{v:+.3f}" for v in g[:4])
            note = "" if ok else "  (empty mask: black crop)"
            print(f"{p.name}: grid {h}x{w}, D={featurizer.dim}, |global|={np.linalg.norm(g):.3f}, global[:4]=[{head}]{note}")
    out["names"] = np.array([p.name for p in paths])
    out["featurizer"] = np.array(json.dumps(identity))
    dest = io.write_npz(args.out, out)
    if not args.quiet:
        print(f"saved {len(paths)} images ({identity['name']}) to {dest}")
    return 0
