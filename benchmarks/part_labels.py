"""Part labels on the scan from the scribbles: the Euclidean rule beside the geodesic one.

Cases: every family's annotated instance of a split (``vimex_jax.sim.protocol``: train seed 0;
heldout seed 1000, the two held-out families included), described as ``demo.describe`` does
with the grasp benchmark's settings: five exemplar views (480 x 640), scribbles on each asked
part where it shows (``sim.scribbles_from_parts``), back-projected with the views' depth
(``memory.scribble_points``), and the scan's 8,192 samples (``memory.shape_model``). A
sample's true part is that of the mesh face it lies on.

A sample is labelled with the largest of its part probabilities and "none of the parts"
(``1 − Σ p``). Per asked part: precision (of the samples labelled the part, the share truly on
it), recall (of the samples truly on it, the share labelled it) and the share of the other
parts' samples labelled it (spill).

- old: ``p_n ∝ exp(−d_n / 1 cm)`` over the Euclidean distance to part n's nearest stroke
  point, with "none" at 3 cm (the rule ``memory.scribble_parts`` used before the surface graph);
- new: ``memory.scribble_parts`` (geodesic distance along the scan's surface graph).

    python benchmarks/part_labels.py                      # train and heldout tables
    python benchmarks/part_labels.py --split train --sweep 15 20 25 30 40 --concave 0 40 100
"""

from __future__ import annotations

import argparse
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

import numpy as np  # noqa: E402


def euclidean_parts(points, scribbled, reach: float = 0.01, none_distance: float = 0.03) -> np.ndarray:
    """The former rule: ``exp(−d_n / reach)`` against ``exp(−none_distance / reach)``, d_n the
    Euclidean distance (metres) to part n's nearest scribbled point."""
    from scipy.spatial import cKDTree

    dist = np.full((len(scribbled), len(points)), np.inf)
    for n, q in enumerate(scribbled):
        if len(q):
            dist[n] = cKDTree(q).query(points)[0]
    shift = np.minimum(dist.min(axis=0), none_distance)
    e = np.exp(-(dist - shift) / reach)
    return e / (e.sum(axis=0) + np.exp(-(none_distance - shift) / reach))


def annotated_scans(split: str, samples: int = 8192):
    """Per family of ``split``: (family, asked part names, part names, scan samples, their true
    part indices, {asked part: (K, 3) scribbled points})."""
    import open3d as o3d

    from vimex_jax import demo, memory
    from vimex_jax.features import preprocess
    from vimex_jax.sim import exemplar_views, memory_input
    from vimex_jax.sim.families import FAMILIES
    from vimex_jax.sim.protocol import annotated_instance, split_families

    config = demo.DemoConfig(negative_instances=())
    for fam in split_families(split):
        instance = annotated_instance(fam, split)
        views = exemplar_views(instance, config.views, seed=config.seed, intrinsics=config.intrinsics)
        scan = memory_input(views)
        # scribble_points reads only the views' depth, intrinsics and pose.
        spatial = np.zeros((len(views), 1, 1, 1), np.float32)
        crops = preprocess.CropTransform(np.zeros((len(views), 2), np.float32), np.ones(len(views), np.float32),
                                         np.ones(len(views), bool))
        posed = demo._posed_views(views, scan, spatial, crops)
        strokes = {}
        for part in FAMILIES[fam].asked_parts:
            strokes[part] = np.concatenate([memory.scribble_points(posed[k], mask)
                                            for k, mask in demo.view_scribbles(views, part, config.seed)])
        surface = memory.shape_model((scan.vertices, scan.triangles), count=samples)
        mesh = o3d.t.geometry.TriangleMesh(o3d.core.Tensor(np.asarray(scan.vertices, np.float32)),
                                           o3d.core.Tensor(np.asarray(scan.triangles, np.int32)))
        rays = o3d.t.geometry.RaycastingScene()
        rays.add_triangles(mesh)
        face = rays.compute_closest_points(o3d.core.Tensor(np.asarray(surface.points, np.float32)))
        truth = np.asarray(scan.triangle_parts)[face["primitive_ids"].numpy()]
        yield fam, tuple(strokes), instance.part_names, surface, truth, strokes


def scores(prob: np.ndarray, asked, names, truth) -> dict[str, tuple[float, float, float]]:
    """{asked part: (precision, recall, spill)} of the labels ``prob`` (N asked, S)."""
    label = np.argmax(np.concatenate([prob, 1.0 - prob.sum(0, keepdims=True)]), axis=0)
    out = {}
    for n, part in enumerate(asked):
        on, said = truth == names.index(part), label == n
        out[part] = (float(np.mean(on[said])) if said.any() else float("nan"),
                     float(np.mean(said[on])), float(np.mean(said[~on])))
    return out


def memory_defaults() -> tuple[float, float]:
    """``memory.scribble_parts``' default radius and concave cost."""
    from vimex_jax import memory

    return memory.RADIUS, memory.CONCAVE_COST


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--split", choices=("train", "heldout", "both"), default="both")
    parser.add_argument("--samples", type=int, default=8192)
    parser.add_argument("--sweep", type=float, nargs="*", default=None,
                        help="radii (sample spacings) to compare instead of old vs new; mean over families and parts")
    parser.add_argument("--softness", type=float, default=2.0, help="moves no argmax label; for --sweep")
    parser.add_argument("--concave", type=float, nargs="*", default=[memory_defaults()[1]],
                        help="concave costs (spacings per unit of fold) to sweep with --sweep")
    args = parser.parse_args(argv)

    from vimex_jax import memory
    from vimex_jax.geometry.surface_graph import sample_spacing

    splits = ("train", "heldout") if args.split == "both" else (args.split,)
    for split in splits:
        t0 = time.perf_counter()
        cases = list(annotated_scans(split, args.samples))
        print(f"\n## {split} ({len(cases)} families, scans built in {time.perf_counter() - t0:.0f} s)\n")
        if args.sweep is not None:
            print("| radius (spacings) | concave cost | precision | recall | spill | F1 |")
            print("|---|---|---|---|---|---|")
            for radius, concave in [(r, c) for c in args.concave for r in args.sweep]:
                rows = []
                for fam, asked, names, surface, truth, strokes in cases:
                    p = memory.scribble_parts(surface.points, surface.normals, [strokes[a] for a in asked],
                                              radius=radius, softness=args.softness, concave_cost=concave)
                    rows += list(scores(p, asked, names, truth).values())
                prec, rec, spill = (np.nanmean([r[i] for r in rows]) for i in range(3))
                f1 = np.nanmean([2 * p * r / (p + r) if p + r > 0 else 0.0 for p, r, _ in rows])
                print(f"| {radius:g} | {concave:g} | {prec:.3f} | {rec:.3f} | {spill:.3f} | {f1:.3f} |")
            continue
        print("| family | part | spacing (mm) | precision old | new | recall old | new | spill old | new |")
        print("|---|---|---|---|---|---|---|---|---|")
        totals = {"old": [], "new": []}
        for fam, asked, names, surface, truth, strokes in cases:
            q = [strokes[a] for a in asked]
            old = scores(euclidean_parts(surface.points, q), asked, names, truth)
            t1 = time.perf_counter()
            new = scores(memory.scribble_parts(surface.points, surface.normals, q), asked, names, truth)
            seconds = time.perf_counter() - t1
            h = 1000 * sample_spacing(surface.points)
            for part in asked:
                o, n = old[part], new[part]
                totals["old"].append(o)
                totals["new"].append(n)
                print(f"| {fam} | {part} | {h:.1f} | {o[0]:.2f} | {n[0]:.2f} | {o[1]:.2f} | {n[1]:.2f} | "
                      f"{o[2]:.3f} | {n[2]:.3f} |")
            print(f"<!-- {fam}: scribble_parts {seconds * 1000:.0f} ms -->", file=sys.stderr)
        mean = {k: [np.nanmean([r[i] for r in v]) for i in range(3)] for k, v in totals.items()}
        print(f"| **mean** | | | {mean['old'][0]:.2f} | {mean['new'][0]:.2f} | {mean['old'][1]:.2f} | "
              f"{mean['new'][1]:.2f} | {mean['old'][2]:.3f} | {mean['new'][2]:.3f} |")


if __name__ == "__main__":
    main()
