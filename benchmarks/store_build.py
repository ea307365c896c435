"""Negative-store build throughput with the classical featurizer, and its scaling over devices.

Writes synthetic images (smooth colour blobs with elliptic masks, mixed sizes) to a temporary
folder, then for each device count runs one subprocess with
``XLA_FLAGS=--xla_force_host_platform_device_count=N`` that builds the store twice (a warm-up
build compiles; the second build is timed, end to end: decoding, cropping, featurizing, fp16
conversion, hashing and atomic chunk writes, statistics, final merge). Also times opening the
store and a full ``verify``. Prints a Markdown table and writes
``benchmarks/results/store_build.json``.

Forced host devices split one CPU's cores, so on a small machine they show the sharding
overhead rather than a speed-up; on a GPU/TPU host pass ``--devices`` up to the device count.

    python benchmarks/store_build.py                   # 512 images, 224 px crops, 1/2/4 devices
    python benchmarks/store_build.py --images 2048 --batch 64 --devices 1,2,4,8
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)


def write_images(folder: str, n: int, seed: int = 0) -> None:
    import cv2
    import numpy as np

    rng = np.random.default_rng(seed)
    os.makedirs(os.path.join(folder, "images"))
    os.makedirs(os.path.join(folder, "masks"))
    sizes = [(240, 320), (320, 240), (300, 300), (180, 260)]
    for i in range(n):
        h, w = sizes[i % len(sizes)]
        small = rng.integers(0, 256, (h // 16, w // 16, 3), dtype=np.uint8)
        img = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
        yy, xx = np.mgrid[:h, :w]
        cy, cx = rng.uniform(0.35, 0.65) * h, rng.uniform(0.35, 0.65) * w
        ry, rx = rng.uniform(0.15, 0.3) * h, rng.uniform(0.15, 0.3) * w
        mask = ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 <= 1.0
        cv2.imwrite(os.path.join(folder, "images", f"{i:06d}.jpg"), img)
        cv2.imwrite(os.path.join(folder, "masks", f"{i:06d}.png"), mask.astype(np.uint8) * 255)


def worker(args) -> None:
    """One device count: warm-up build, timed build, open and verify; prints one JSON line."""
    import jax

    from vimex_jax import datasets
    from vimex_jax.features.classical import ClassicalFeaturizer
    from vimex_jax.recognition import build
    from vimex_jax.recognition.store import NegativeStore

    featurizer = ClassicalFeaturizer(image_size=args.image_size)
    config = build.BuildConfig(chunk=args.chunk, batch=args.batch, dtype=args.dtype, workers=args.workers)
    folder = os.path.join(args.data, "images")
    masks = os.path.join(args.data, "masks")
    warm = datasets.ImageFolder(folder, masks=masks, limit=min(args.images, 2 * args.batch))
    build.build_store(warm, featurizer, os.path.join(args.out, "warm"), config, progress=False)
    items = datasets.ImageFolder(folder, masks=masks, limit=args.images)
    out = os.path.join(args.out, "store")
    result = build.build_store(items, featurizer, out, config, progress=False)
    t0 = time.perf_counter()
    store = NegativeStore.open(out)
    t_open = time.perf_counter() - t0
    t0 = time.perf_counter()
    store.verify()
    t_verify = time.perf_counter() - t0
    size = store.size_on_disk()
    print(
        "RESULT "
        + json.dumps(
            {
                "devices": len(jax.local_devices()),
                "images": result.count,
                "seconds": result.seconds,
                "images_per_s": result.images_per_second,
                "open_ms": 1e3 * t_open,
                "verify_mb_per_s": size / 2**20 / t_verify,
                "store_mib": size / 2**20,
            }
        ),
        flush=True,
    )


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--images", type=int, default=512)
    p.add_argument("--image-size", type=int, default=224)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--chunk", type=int, default=256)
    p.add_argument("--dtype", default="float16", choices=("float16", "float32"))
    p.add_argument("--workers", type=int, default=4)
    p.add_argument("--devices", default="1,2,4", help="comma-separated forced host device counts")
    p.add_argument("--json", default=os.path.join(HERE, "results", "store_build.json"))
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--data", help=argparse.SUPPRESS)
    p.add_argument("--out", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        worker(args)
        return 0

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        data = os.path.join(tmp, "data")
        t0 = time.perf_counter()
        write_images(data, args.images)
        print(f"wrote {args.images} synthetic images in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
        for n in [int(x) for x in args.devices.split(",")]:
            out = os.path.join(tmp, f"out{n}")
            env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={n}", JAX_PLATFORMS="cpu",
                       PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""))
            cmd = [sys.executable, os.path.abspath(__file__), "--worker", "--data", data, "--out", out,
                   "--images", str(args.images), "--image-size", str(args.image_size), "--batch", str(args.batch),
                   "--chunk", str(args.chunk), "--dtype", args.dtype, "--workers", str(args.workers)]
            proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
            line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")), None)
            if proc.returncode != 0 or line is None:
                print(proc.stdout + proc.stderr, file=sys.stderr)
                return 1
            rows.append(json.loads(line[len("RESULT "):]))
            print(f"{n} device(s): {rows[-1]['images_per_s']:.1f} images/s", file=sys.stderr)

    base = rows[0]["images_per_s"]
    print(f"\nStore build, classical featurizer, {args.image_size} px crops, batch {args.batch}, chunk "
          f"{args.chunk}, {args.dtype} globals, {args.images} images ({platform.node()}, {os.cpu_count()} CPUs)\n")
    print("| devices | images/s | speed-up | build s | open ms | verify MiB/s | store MiB |")
    print("|--------:|---------:|---------:|--------:|--------:|-------------:|----------:|")
    for r in rows:
        print(f"| {r['devices']} | {r['images_per_s']:.1f} | {r['images_per_s'] / base:.2f} | {r['seconds']:.2f} | "
              f"{r['open_ms']:.1f} | {r['verify_mb_per_s']:.0f} | {r['store_mib']:.1f} |")
    os.makedirs(os.path.dirname(args.json), exist_ok=True)
    with open(args.json, "w") as f:
        json.dump({"benchmark": "store_build", "config": {k: v for k, v in vars(args).items()
                                                          if k not in ("worker", "data", "out", "json")},
                   "cpus": os.cpu_count(), "results": rows}, f, indent=1)
    print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
