"""``vimex weights``: list, download and convert DINOv2 checkpoints."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "list, download and convert DINOv2 weights (the classical featurizer needs none)"

EPILOG = """\
Converted weights go to the cache ($VIMEX_CACHE/weights, else ~/.cache/vimex_jax/weights)
unless --out says otherwise; `vimex featurize --featurizer NAME` finds them there.

examples:
  vimex weights list
  vimex weights download dinov2_vitb14                  # resumable; rerun after an interruption
  vimex weights download dinov2_vits14_reg --out ~/w/vits14_reg
  vimex weights download dinov2_vitb14 --url http://mirror.local/dinov2_vitb14_pretrain.pth
  vimex weights convert ~/Downloads/dinov2_vitl14_pretrain.pth --out ~/w/vitl14
  vimex weights show ~/w/vitl14
"""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "weights",
        help=HELP,
        description=HELP[0].upper() + HELP[1:] + ".",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="weights_command", metavar="ACTION", required=True)

    ls = sub.add_parser("list", help="the official checkpoints and which are in the cache")
    ls.set_defaults(func=run_list)

    conv = sub.add_parser(
        "convert",
        help="convert a hub .pth/.safetensors file to a weights directory",
        description="Convert a DINOv2 hub checkpoint (.pth or .safetensors) into a vimex weights directory.",
    )
    conv.add_argument("src", metavar="SRC", help="the raw checkpoint file")
    conv.add_argument("--out", required=True, metavar="DIR", help="the weights directory to write")
    conv.add_argument("--variant", metavar="V", help="e.g. dinov2_vitb14_reg (default: inferred from the shapes)")
    conv.set_defaults(func=run_convert)

    dl = sub.add_parser(
        "download",
        help="download an official checkpoint (resumable) and convert it",
        description="Download an official DINOv2 checkpoint into <cache>/raw (resuming a partial "
        "download) and convert it into a weights directory.",
    )
    dl.add_argument("name", metavar="NAME", help="a name from `vimex weights list`, e.g. dinov2_vitb14")
    dl.add_argument("--out", metavar="DIR", help="the weights directory to write (default: <cache>/NAME)")
    dl.add_argument("--url", help="download from this URL instead of the manifest's")
    dl.add_argument("--raw-dir", metavar="DIR", help="where the raw file goes (default: <cache>/raw)")
    dl.add_argument("--no-convert", action="store_true", help="only download the raw file")
    dl.add_argument("--quiet", action="store_true", help="no progress bar")
    dl.set_defaults(func=run_download)

    show = sub.add_parser("show", help="print the metadata of a weights directory")
    show.add_argument("dir", metavar="DIR")
    show.set_defaults(func=run_show)


def run_list(args) -> int:
    from vimex_jax.backbone import checkpoint, download

    cache = download.cache_dir()
    print(f"cache: {cache}")
    for name, entry in download.load_manifest().items():
        if (cache / name / checkpoint.METADATA_FILE).is_file():
            state = "converted"
        elif (cache / "raw" / entry["url"].rsplit("/", 1)[-1]).is_file():
            state = "downloaded"
        else:
            state = "-"
        print(f"{name:22s} {state:10s} {entry['url']}")
    return 0


def convert_file(src, out, variant: str | None = None) -> Path:
    """Raw hub checkpoint → weights directory; returns the directory."""
    from vimex_jax.backbone import checkpoint, convert

    config, params = convert.load(src, variant=variant)
    return checkpoint.save_params(out, config, params, source_path=src)


def run_convert(args) -> int:
    from vimex_jax.backbone import checkpoint

    out = convert_file(args.src, args.out, args.variant)
    meta = checkpoint.read_metadata(out)
    print(f"converted {Path(args.src).name} ({meta['variant']}) to {out}")
    return 0


def run_download(args) -> int:
    from vimex_jax.backbone import download

    raw = download.fetch(args.name, url=args.url, raw_dir=args.raw_dir, progress=not args.quiet)
    print(f"downloaded {raw}")
    if args.no_convert:
        return 0
    out = Path(args.out) if args.out else download.cache_dir() / args.name
    variant = download.load_manifest().get(args.name, {}).get("variant")
    convert_file(raw, out, variant)
    print(f"converted to {out}")
    return 0


def run_show(args) -> int:
    import json

    from vimex_jax.backbone import checkpoint

    meta = checkpoint.read_metadata(args.dir)
    meta = {k: v for k, v in meta.items() if k != "files"} | {"files": len(meta.get("files", {}))}
    print(json.dumps(meta, indent=2))
    return 0
