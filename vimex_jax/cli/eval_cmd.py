"""``vimex eval``: the paper's evaluation protocols (section 7, Tables 1–4)."""

from __future__ import annotations

import argparse
import os

from vimex_jax.cli import add_deprecated_alias

HELP = "run the paper's evaluation protocols: COCO recognition, PartImageNet part localization"

COCO_EPILOG = """\
Every COCO instance mask becomes a crop (background removed, tight square, resized; section 7),
featurized once into a negative store (--store, default OUT/store; a later run with the same
--store, featurizer and --limit reuses it). For each category, a fixed held-out test set of
--test positives and as many negatives from other categories; each of --draws draws takes N
random exemplars of the category as positives, and every other-category instance that is not a
test negative as negatives. Accuracy (balanced) of any-top-K and plain K-NN, mean ± std over
the draws. Writes OUT/report.json, OUT/tables.md (Table 1 and Table 3 forms) and
OUT/accuracy_vs_n.png.

examples:
  vimex eval coco --annotations instances_train2017.json --images train2017/ --out eval_coco
  vimex eval coco --annotations ann.json --images imgs/ --limit 2000 --draws 20 --n 1,5,10 --out quick
  vimex eval coco --annotations ann.json --images imgs/ --featurizer dinov2_vitb14 --weights ~/w/vitb14 \\
      --store coco_b14.store --cross-validate --out eval_cv
"""

PART_EPILOG = """\
PartImageNet's COCO-style part annotations (categories are part categories with a
supercategory). For each part, --trials Monte-Carlo trials: N annotation images and one target
image containing the part; the spatial descriptors inside the annotation part masks are pooled,
p[A(p) = A_part] is computed over the target's patch grid with c_mean from the dataset's
statistics, and the trial succeeds iff the arg-max patch centre (in image pixels) lies inside
the target's part mask. Every --n × --strides pair is run. Writes OUT/report.json and
OUT/tables.md (Table 2 and Table 4 forms).

examples:
  vimex eval partimagenet --annotations train.json --images train/ --out eval_parts
  vimex eval partimagenet --annotations train.json --images train/ --limit 500 --trials 100 --out quick
"""


def _ints(text: str) -> tuple[int, ...]:
    try:
        vals = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not vals:
        raise argparse.ArgumentTypeError("expected at least one integer")
    return vals


def _featurizer_args(p) -> None:
    p.add_argument("--featurizer", default=None, metavar="NAME",
                   help="featurizer name: 'classical' (weight-free, the default) or a DINOv2 variant")
    add_deprecated_alias(p, "--backbone", "--featurizer", dest="featurizer")
    p.add_argument("--weights", metavar="DIR", help="converted DINOv2 weights dir or raw .pth (default: the cache)")
    p.add_argument("--image-size", type=int, default=224, help="crop side in pixels (default: %(default)s)")
    p.add_argument("--batch", type=int, default=8, help="images per featurizer call (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of every random choice (default: %(default)s)")
    p.add_argument("--limit", type=int, metavar="N", help="quick run: use only the first N instances / images")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (created)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def register(subparsers) -> None:
    p = subparsers.add_parser("eval", help=HELP, description=HELP[0].upper() + HELP[1:] + ".")
    sub = p.add_subparsers(dest="protocol", metavar="PROTOCOL")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])

    c = sub.add_parser("coco", help="object recognition on COCO: any-top-K vs K-NN (Tables 1 and 3)",
                       description="COCO object recognition, paper section 7 (Tables 1 and 3).",
                       epilog=COCO_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    c.add_argument("--annotations", required=True, metavar="FILE.json", help="COCO instances file")
    c.add_argument("--images", required=True, metavar="DIR", help="the COCO image folder")
    _featurizer_args(c)
    c.add_argument("--stride", type=int, default=14, help="patch stride in pixels (default: %(default)s)")
    c.add_argument("--store", metavar="DIR", help="negative store of the crops, built once and reused (default: OUT/store)")
    c.add_argument("--draws", type=int, default=1000, help="random draws of the N exemplars (paper: 1000)")
    c.add_argument("--n", type=_ints, default=(1, 5, 10, 25, 50, 100), metavar="N,N,...",
                   help="exemplar counts (default: 1,5,10,25,50,100)")
    kk = c.add_mutually_exclusive_group()
    kk.add_argument("--k", type=int, default=100, help="K of any-top-K (default: %(default)s, as in Table 3)")
    kk.add_argument("--cross-validate", action="store_true",
                    help="choose K per draw by cross-validation inside (D_pos, D_neg) (slow; N >= 2)")
    c.add_argument("--k-grid", type=_ints, default=(1, 2, 5, 10, 25, 50, 100, 200), metavar="K,K,...",
                   help="Ks tried by --cross-validate (default: 1,2,5,10,25,50,100,200)")
    c.add_argument("--knn-k", type=int, default=1, help="K of the plain K-NN majority vote (default: %(default)s)")
    c.add_argument("--test", type=int, default=100,
                   help="held-out test positives per category, and as many negatives (default: %(default)s)")
    c.set_defaults(func=_coco)

    q = sub.add_parser("partimagenet", help="part localization on PartImageNet (Tables 2 and 4)",
                       description="PartImageNet part localization, paper section 7 (Tables 2 and 4).",
                       epilog=PART_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    q.add_argument("--annotations", required=True, metavar="FILE.json", help="PartImageNet part annotation file")
    q.add_argument("--images", required=True, metavar="DIR", help="the image folder of that split")
    _featurizer_args(q)
    q.add_argument("--trials", type=int, default=1000, help="Monte-Carlo trials per part and setting (paper: 1000)")
    q.add_argument("--n", type=_ints, default=(2, 5), metavar="N,N,...", help="annotation images per trial (default: 2,5)")
    q.add_argument("--strides", type=_ints, default=(14, 7), metavar="S,S,...", help="patch strides (default: 14,7)")
    q.set_defaults(func=_partimagenet)


def _name(args) -> str:
    return args.featurizer or "classical"


def _make(args, stride: int):
    from vimex_jax.errors import InputError
    from vimex_jax.features.registry import make_featurizer

    if args.batch < 1:
        raise InputError(f"--batch must be >= 1, got {args.batch}")
    return make_featurizer(_name(args), args.weights, stride=stride, image_size=args.image_size)


def _prepare_out(path: str) -> str:
    from vimex_jax.errors import InputError

    if os.path.exists(path) and not os.path.isdir(path):
        raise InputError(f"--out {path!r} exists and is not a directory")
    os.makedirs(path, exist_ok=True)
    return path


def _coco(args) -> int:
    from vimex_jax.evaluation import coco, tables

    config = coco.CocoEvalConfig(
        ns=coco.check_ns(args.n), draws=args.draws, k=args.k, knn_k=args.knn_k,
        cross_validate=args.cross_validate, k_grid=tuple(sorted(set(args.k_grid))),
        test_per_category=args.test, seed=args.seed,
    )
    out = _prepare_out(args.out)
    featurizer = _make(args, args.stride)
    store_dir = args.store or os.path.join(out, "store")
    store, labels, names, _ = coco.open_or_build_store(
        args.annotations, args.images, featurizer, store_dir, args.limit, args.batch, progress=not args.quiet)
    extra = {"store": os.path.abspath(store_dir), "featurizer": featurizer.identity(),
             "annotations": os.path.abspath(args.annotations), "limit": args.limit}
    report = coco.evaluate(store, labels, names, config, progress=not args.quiet, extra=extra).to_json()
    tables.write_json(os.path.join(out, "report.json"), report)
    tables.write_text(os.path.join(out, "tables.md"), tables.coco_markdown(report))
    if report["categories"] and any(c["results"] for c in report["categories"]):
        tables.plot_accuracy(report, os.path.join(out, "accuracy_vs_n.png"))
    if not args.quiet:
        print(tables.coco_table1(report))
    print(f"wrote {os.path.join(out, 'report.json')}, tables.md and accuracy_vs_n.png "
          f"({len(report['categories'])} categories, {config.draws} draws each)")
    return 0


def _partimagenet(args) -> int:
    from vimex_jax.evaluation import partimagenet, tables

    config = partimagenet.PartEvalConfig(
        ns=tuple(sorted(set(args.n))), strides=tuple(dict.fromkeys(args.strides)), trials=args.trials,
        seed=args.seed, batch=args.batch,
    )
    out = _prepare_out(args.out)
    dataset = partimagenet.PartDataset(args.annotations, args.images, limit=args.limit)
    _make(args, config.strides[0])  # fail fast on a bad featurizer before any work
    extra = {"featurizer": _name(args), "annotations": os.path.abspath(args.annotations), "limit": args.limit}
    report = partimagenet.evaluate(dataset, lambda s: _make(args, s), config, progress=not args.quiet,
                                   extra=extra).to_json()
    tables.write_json(os.path.join(out, "report.json"), report)
    tables.write_text(os.path.join(out, "tables.md"), tables.part_markdown(report))
    if not args.quiet:
        print(tables.part_table2(report))
    print(f"wrote {os.path.join(out, 'report.json')} and tables.md "
          f"({len(report['parts'])} part categories, {config.trials} trials each)")
    return 0

